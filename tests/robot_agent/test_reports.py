"""When a robot reports to the scheduler (robot_agent.node.report_due)."""

from __future__ import annotations

from robot_agent.node import report_due


def test_first_tick_changes_and_shared_heartbeats() -> None:
    idle, task3, arrived3 = (-1, False), (3, False), (3, True)
    assert report_due(None, 7, idle, 10)  # the first tick this robot processes
    assert not report_due((7, idle), 8, idle, 10)  # nothing new
    assert report_due((7, idle), 8, task3, 10)  # a new task: at once
    assert report_due((8, task3), 9, arrived3, 10)  # an arrival: at once
    assert report_due((9, arrived3), 10, arrived3, 10)  # the heartbeat: on multiples of the period
    assert not report_due((10, arrived3), 10, arrived3, 10)  # once per tick
    assert not report_due((10, arrived3), 19, arrived3, 10)
    assert report_due((10, arrived3), 20, arrived3, 10)


def test_every_robot_heartbeats_on_the_same_ticks() -> None:
    """Robots whose last changes came at different ticks still report together."""
    beats: dict[int, list[int]] = {}
    for rid, changed_at in ((1, 3), (2, 7), (3, 12)):
        seen = (rid, True)
        last = (changed_at, seen)
        beats[rid] = []
        for k in range(changed_at + 1, 60):
            if report_due(last, k, seen, 10):
                beats[rid].append(k)
                last = (k, seen)
    assert beats[1] == [10, 20, 30, 40, 50] and beats[2] == beats[1] and beats[3] == [20, 30, 40, 50]
