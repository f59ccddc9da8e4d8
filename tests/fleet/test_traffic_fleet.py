"""A deadlock case through the real multi-process fleet: two robots head-on in one lane."""

from __future__ import annotations

from pathlib import Path

import pytest

from .test_up import fleet_up

pytestmark = [pytest.mark.process, pytest.mark.timeout(300)]

SCENARIOS = Path(__file__).resolve().parents[2] / "fleet" / "data" / "scenarios"


def test_head_on_in_a_single_lane_corridor_finishes(tmp_path: Path) -> None:
    s = fleet_up(tmp_path / "run", "--scenario", str(SCENARIOS / "traffic_corridor.toml"), "--duration", "150")
    assert (s["tasks"]["assigned"], s["tasks"]["completed"]) == (2, 2), s["tasks"]
    assert s["collisions"] == {"robot_robot": 0, "robot_obstacle": 0, "walker_into_stopped_robot": 0}
    assert s["min_inter_robot_distance_m"] > 2 * 0.21
    assert s["lost_processes"] == []


def test_crossing_of_single_lanes_finishes(tmp_path: Path) -> None:
    """Issue 15's four-way crossing of single lanes through the real fleet with space-time
    planning (the reactive rule leaves two robots short of their goals after 230 s): every
    robot arrives and none comes too close."""
    s = fleet_up(tmp_path / "run", "--scenario", str(SCENARIOS / "traffic_single_lane.toml"), "--duration", "200",
                 "--set", "traffic.planner=spacetime")
    assert (s["tasks"]["assigned"], s["tasks"]["completed"]) == (4, 4), s["tasks"]
    assert s["collisions"] == {"robot_robot": 0, "robot_obstacle": 0, "walker_into_stopped_robot": 0}
    assert s["min_inter_robot_distance_m"] > 2 * 0.21
    assert s["lost_processes"] == []
