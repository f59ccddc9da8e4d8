"""Done-when runs of issue 14 on a map nobody here drew: ROBOTIS' TurtleBot3 world.

* Three TurtleBot3 Burgers (the scenario's ``[config]`` table, auto inflation 0.28 m):
  0 collisions, published = logged, and every completed task within the arrival tolerance
  of its zone, measured here from the log's own messages (the world's RobotState at the
  tick the robot reported its arrival), not from the summary's figures.
* The same map and zones with the default robot (a Waffle, auto inflation 0.39 m): refused
  before the run, with exit code 2 and one line.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import pytest

from tests.fleet.fleet_runs import measured_outcomes, run_fleet

pytestmark = [pytest.mark.process, pytest.mark.timeout(300)]

SCENARIO = Path(__file__).resolve().parents[1] / "data" / "scenarios" / "turtlebot3_world.toml"


def test_three_burgers_on_the_turtlebot3_world(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = run_fleet(["up", "--scenario", str(SCENARIO), "--duration", "90", "--out", str(out), "--no-progress"], 280.0)
    assert res.returncode == 0, res.stderr.decode(errors="replace")[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["collisions"] == {"robot_robot": 0, "robot_obstacle": 0, "walker_into_stopped_robot": 0}
    assert s["messages_published"] == s["messages_logged"] > 0
    assert s["cmd_bound_violations"] == 0
    tol = s["tasks"]["arrival_tolerance_m"]
    assert tol == pytest.approx(1.5 * math.sqrt(2) * 0.05)

    # From the log itself: the tasks issued, the robots' arrival reports, the world's states.
    zones = tomllib.loads(SCENARIO.read_text())["zones"]
    n_issued, outcomes = measured_outcomes(out / "run.mcap", zones)
    completed = 0
    for o in outcomes:
        if o.phase == "arrived":
            assert o.distance_m <= tol + 1e-9, f"task {o.task_id} counted arrived {o.distance_m:.3f} m from zone {o.zone}"
            completed += 1
        else:
            assert o.distance_m > tol, f"task {o.task_id} reported unreachable {o.distance_m:.3f} m from zone {o.zone}"
    assert completed >= 6  # three robots make trips
    assert s["tasks"]["completed"] == completed
    assert s["tasks"]["assigned"] == n_issued
    assert s["tasks"]["arrival_distance_m"]["max"] <= tol
    # The process logs hold INFO lines at fleet up's default level: start, tasks, plans.
    robot_log = (out / "logs" / "robot1.log").read_text()
    assert "robot 1 up" in robot_log and "task" in robot_log and "planned" in robot_log
    assert "-> robot 1" in (out / "logs" / "scheduler.log").read_text()
    assert "starting: 3 robots" in (out / "logs" / "world.log").read_text()


def test_the_default_robot_is_refused_before_the_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = run_fleet(["up", "--scenario", str(SCENARIO), "--set", 'robot.model="turtlebot3_waffle"', "--duration", "10",
                "--out", str(out), "--no-progress"], 120.0)
    err = res.stderr.decode()
    assert res.returncode == 2, err
    lines = [ln for ln in err.splitlines() if ln.startswith("fleet: error:")]
    assert len(lines) == 1 and "Traceback" not in err
    assert "zones.G" in lines[0] and "smallest safe value for this robot is 0.39 m" in lines[0]
    assert not (out / "run.mcap").exists()  # nothing started
