"""The robots' states as rows of the clock (issue 17 item 2): every reader of a log gives the
same figures from a log of today's world (states in the clock) as from a log recorded before,
when each state was a message of its own on ``world/robot/N/state``.

Both logs are the same made-up run (tests/fleet/synthetic_log.py), written twice.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fleet.launch.montecarlo import goal_distances
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.report import collect
from fleet.logs.summary import summarize
from fleet.mapio import read_ros_map
from tests.fleet.synthetic_log import MOTION, SyntheticRun, build_run

TICKS = 40


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[SyntheticRun, SyntheticRun]:
    d = tmp_path_factory.mktemp("clock_states")
    return build_run(d / "own", ticks=TICKS), build_run(d / "rows", ticks=TICKS, states_in_clock=True)


def test_the_new_log_has_no_state_messages(runs: tuple[SyntheticRun, SyntheticRun]) -> None:
    own, rows = runs
    assert sum(n for k, n in own.counts.items() if k.endswith("/state")) == TICKS * len(MOTION)
    assert not [k for k in rows.counts if k.endswith("/state")]
    # The control: the two logs differ by exactly those messages.
    assert sum(own.counts.values()) - sum(rows.counts.values()) == TICKS * len(MOTION)


def test_the_summary_reads_the_same_figures(runs: tuple[SyntheticRun, SyntheticRun]) -> None:
    own, rows = runs
    a, b = (summarize(iter_messages(r.mcap), read_metadata(r.mcap), read_ros_map(r.map_yaml)) for r in runs)
    for key in ("collisions", "min_inter_robot_distance_m", "min_obstacle_clearance_m", "per_robot", "tasks",
                "task_log", "late_commands", "sim_time_s"):
        assert a[key] == b[key], key
    assert a["min_inter_robot_distance_m"] is not None and a["per_robot"]  # figures that come from the states
    assert a["messages_logged"] - b["messages_logged"] == TICKS * len(MOTION)


def test_the_report_and_the_monte_carlo_read_the_same_states(runs: tuple[SyntheticRun, SyntheticRun]) -> None:
    own, rows = runs
    a, b = (collect(iter_messages(r.mcap), "fleet") for r in runs)
    assert sorted(a.states) == sorted(b.states) == sorted(MOTION)
    for rid in MOTION:
        assert a.states[rid].shape == (TICKS, 7)
        assert np.array_equal(a.states[rid], b.states[rid])
    ga, gb = (goal_distances(iter_messages(r.mcap)) for r in runs)
    assert ga.final and ga.final == gb.final and ga.arrival == gb.arrival and gb.error is None


def test_the_ros2_bag_and_the_foxglove_export_are_the_same(runs: tuple[SyntheticRun, SyntheticRun],
                                                           tmp_path: Path) -> None:
    pytest.importorskip("rosbags", reason="the ros2 extra is not installed")
    pytest.importorskip("foxglove", reason="foxglove-sdk is not installed")
    from fleet.logs.foxglove import export_foxglove
    from fleet.logs.ros2bag import export_ros2_bag

    bags = [export_ros2_bag(r.mcap, tmp_path / f"bag{i}") for i, r in enumerate(runs)]
    assert bags[0].error is None and bags[0].counts == bags[1].counts
    assert bags[0].counts["/tf"] == TICKS * len(MOTION) and bags[0].counts["/robot_1/odom"] == TICKS
    fox = [export_foxglove(r.mcap, tmp_path / f"fox{i}.mcap") for i, r in enumerate(runs)]
    assert fox[0].counts == fox[1].counts and fox[0].counts["/tf"] == TICKS * len(MOTION)
