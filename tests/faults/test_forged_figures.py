"""Issue 12, item 3, on a whole fleet: figures that robot 1's own credential cannot forge.

The red-team pass's forgery, without the floods of ``test_floods.py`` (which run with
``FLEET_SLOW=1``): an attacker holding robot 1's keys sends 100 "arrived" statuses and 100
reports with task ids 1 to 100, and stats in the world's name on robot 1's stats key, while
the real fleet (three robots on the TurtleBot3 world, recorder, router with the limits
``fleet up`` writes) runs in real time. Before: ``summary.json`` counted 100 completed tasks
of 3 assigned, and the stats counted as the world's. Now, from the log, a forged arrival
completes nothing (a task never issued to robot 1 is an unissued report; one that was
issued is checked against the world's ground truth), and the stats are robot 1's.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from fleet.launch.up import router_json5_text
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.summary import summarize
from tests.faults.harness import FleetRig
from tests.faults.test_floods import SCENARIO, attack, claimed_arrivals, start_attacker, stop_fleet

pytestmark = [pytest.mark.process, pytest.mark.timeout(150)]


def test_forged_arrivals_and_stats_count_nothing(tmp_path: Path, design_cache: Path) -> None:
    with FleetRig(tmp_path, cache_dir=design_cache, scenario=str(SCENARIO), max_wall_s=140, name="forge",
                  sets=["robot.model=\"turtlebot3_burger\""]) as rig:
        ids = rig.robot_ids()
        rig.router(zenoh_json5=router_json5_text(ids, rig.namespace))
        mcap = rig.root / "run.mcap"
        rig.fleet(realtime=True, recorder=mcap)
        attacker = start_attacker(rig)
        time.sleep(4.0)  # robots planning and driving: real tasks under way
        popen = attack(attacker, "forge")
        assert popen.stdout is not None
        sent = json.loads(popen.stdout.readline())
        time.sleep(3.0)  # the forged reports reach the scheduler and the log; real trips go on
        stop_fleet(rig, attacker, ids)

        summary = summarize(iter_messages(str(mcap)), read_metadata(str(mcap)))
        claimed = claimed_arrivals(mcap)
        tasks = summary["tasks"]
        r1 = summary["per_robot"]["1"]
        print("measured:", json.dumps({"sent": sent, "claimed_arrivals": len(claimed),
                                       "tasks": {k: v for k, v in tasks.items() if not isinstance(v, dict)},
                                       "robot1": {k: r1[k] for k in ("tasks_assigned", "tasks_completed") if k in r1},
                                       "published_by_process": summary.get("published_by_process")}))
        assert len(claimed) >= 50, claimed  # what of the forgery got past the router's rate rule
        assert tasks["completed"] <= tasks["assigned"], tasks
        # Robot 1 may truly complete the tasks it was given; nothing beyond them.
        assert r1["tasks_completed"] <= r1["tasks_assigned"], r1
        assert tasks["unissued_reports"] >= len(claimed) - r1["tasks_assigned"], (tasks, r1, len(claimed))
        # Stats in the world's name on robot 1's key are robot 1's.
        assert summary["published_by_process"].get("world", 0) < 10**6, summary["published_by_process"]
        assert summary["published_by_process"].get("robot1", 0) >= 10**6
