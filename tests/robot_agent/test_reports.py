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


# ---------------------------------------------------------------- neighbours' paths in lockstep

import numpy as np  # noqa: E402

from fleet.messages import RobotStatus  # noqa: E402
from robot_agent.node import missing_paths, neighbour_paths  # noqa: E402


def _status(rid: int, tick: int, path_tick: int) -> RobotStatus:
    return RobotStatus(stamp=tick * 0.1, seq=tick, robot_id=rid, tick=tick, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0,
                       phase="moving", task_id=1, set_index=0, map_version=0, priority=0, rejected=0,
                       path_tick=path_tick)


def test_lockstep_uses_the_path_the_status_names_not_a_newer_one() -> None:
    old, new = np.zeros((2, 2)), np.ones((2, 2))
    paths = {2: {30: old, 41: new}, 3: {12: old}}  # robot 2 replanned at 41 and that path came early
    statuses = [_status(2, 40, 30), _status(3, 40, 12), _status(4, 40, -1)]
    used = neighbour_paths(statuses, paths, lockstep=True)
    assert set(used) == {2, 3} and used[2] is old and used[3] is old
    assert neighbour_paths(statuses, paths, lockstep=False)[2] is new  # realtime: the newest
    assert missing_paths(statuses, paths) == []
    # A status naming a path not yet received: lockstep waits for it, and does not use another.
    late = [_status(2, 41, 41), _status(3, 41, 12)]
    assert missing_paths(late, {2: {30: old}, 3: {12: old}}) == [(2, 41)]
    assert 2 not in neighbour_paths(late, {2: {30: old}, 3: {12: old}}, lockstep=True)
