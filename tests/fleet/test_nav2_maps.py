"""Done-when runs of issue 14 on Nav2's depot and warehouse (the warehouse a 0.03 m map read
on the fleet's 0.05 m cells): three robots of the default model each, 0 collisions, published
= logged, and every completed task within the arrival tolerance of its zone, measured from the
log's own messages (the world's RobotState at the tick the robot reported its arrival).
About 30 s of wall time each."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import pytest

from tests.fleet.fleet_runs import measured_outcomes, run_fleet

pytestmark = [pytest.mark.process, pytest.mark.slow, pytest.mark.timeout(300)]

SCENARIOS = Path(__file__).resolve().parents[1] / "data" / "scenarios"


@pytest.mark.parametrize("name", ["nav2_warehouse", "nav2_depot"])
def test_three_robots_on_a_nav2_map(tmp_path: Path, name: str) -> None:
    scenario = SCENARIOS / f"{name}.toml"
    out = tmp_path / "run"
    res = run_fleet(["up", "--scenario", str(scenario), "--duration", "60", "--out", str(out), "--no-progress"], 280.0)
    assert res.returncode == 0, res.stderr.decode(errors="replace")[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["robots"] == 3
    assert s["collisions"] == {"robot_robot": 0, "robot_obstacle": 0, "walker_into_stopped_robot": 0}
    assert s["messages_published"] == s["messages_logged"] > 0
    assert s["cmd_bound_violations"] == 0
    tol = s["tasks"]["arrival_tolerance_m"]
    assert tol == pytest.approx(1.5 * math.sqrt(2) * 0.05)  # the design's bound at grid.resolution_m, not 0.03
    zones = {k: tuple(v) for k, v in tomllib.loads(scenario.read_text())["zones"].items()}
    issued, outcomes = measured_outcomes(out / "run.mcap", zones)
    completed = [o for o in outcomes if o.phase == "arrived"]
    for o in outcomes:
        if o.phase == "arrived":
            assert o.distance_m <= tol + 1e-9, f"task {o.task_id} counted arrived {o.distance_m:.3f} m from {o.zone}"
        else:
            assert o.distance_m > tol, f"task {o.task_id} reported unreachable {o.distance_m:.3f} m from {o.zone}"
    assert len(completed) >= 4  # each robot makes at least one trip (6 seen on each map)
    assert {o.robot_id for o in completed} == {1, 2, 3}
    assert s["tasks"]["completed"] == len(completed)
    assert s["tasks"]["assigned"] == issued
    assert s["tasks"]["arrival_distance_m"]["max"] <= tol
