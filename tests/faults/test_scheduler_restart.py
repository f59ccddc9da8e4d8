"""A scheduler killed mid-run and started again (issue 11 item 4).

The first scheduler is SIGKILLed after it has issued a few tasks; a new one is started with
``fleet scheduler --connect ... --namespace ...`` and nothing else (no state kept: the ids
must continue from the robots' reports). From the MCAP log: every robot gets tasks after the
restart, no task id is handed out for two different pieces of work, and the summary counts
only trips the world's ground truth confirms (before the fix, lockstep credited the new tasks
1-3 one tick after they were issued, and realtime robots ignored the reused ids and idled).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest

from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.summary import summarize
from fleet.mapio import read_ros_map
from fleet.messages import Task
from fleet.scenario import load_scenario
from fleet.launch.options import scenario_path
from tests.faults.harness import FleetRig, decode_all, wait_for


def _tasks_in_log(mcap: Path, namespace: str) -> list[tuple[int, Task]]:
    """(log time ns, Task) of every task message of the log, in log order."""
    out = []
    for m in iter_messages(str(mcap)):
        if m.key.startswith(f"{namespace}/scheduler/task/"):
            out.append((m.log_time_ns, Task.decode(m.payload)))
    return out


@pytest.mark.timeout(300)
@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
def test_restarted_scheduler_continues_task_ids(make_rig: Callable[..., FleetRig], tmp_path: Path,
                                               realtime: bool) -> None:
    rig = make_rig("sched_restart", max_wall_s=280.0)
    mcap = tmp_path / "run.mcap"
    # Lockstep runs ~10x faster than real time: long enough that the new scheduler (seconds to
    # start on a loaded machine) meets a fleet still running, with trips left to make.
    duration = 70.0 if realtime else 500.0
    rig.router()
    tap = rig.tap("scheduler/task/*")
    rig.fleet(recorder=mcap, duration_s=duration, realtime=realtime)
    ids = rig.robot_ids()
    # Kill it once a robot is on its second task (a task completed, new ones issued).
    wait_for(lambda: len({t.task_id for _, t in decode_all(Task, tap.items())}) > len(ids), 120.0,
             what="a robot's second task")
    before = {t.task_id: (t.robot_id, t.zone) for _, t in decode_all(Task, tap.items())}
    rig.kill("scheduler")
    killed_at = time.monotonic()
    rig.wait_alive(["scheduler"], 10.0, alive=False)
    time.sleep(1.0)
    rig.scheduler()
    rig.wait_alive(["scheduler"], 60.0)
    tap.clear()
    wait_for(lambda: any(t.task_id > max(before) for _, t in decode_all(Task, tap.items())), 60.0,
             what="a task of the new scheduler")
    # Run on until the new scheduler has handed out a task more than there are robots (one
    # robot at least served twice by it), then end the run: the checks below hold at any end.
    world = rig.proc("world")

    def new_tasks() -> int:
        return len({t.task_id for _, t in decode_all(Task, tap.items()) if t.task_id > max(before)})

    end_by = killed_at + 250.0
    while new_tasks() <= len(ids) and world.alive() and time.monotonic() < end_by:
        time.sleep(0.2)
    assert new_tasks() > len(ids) or not world.alive(), f"the new scheduler issued {new_tasks()} tasks"
    rig.stop(["world"], timeout_s=30.0)
    rig.stop(["scheduler", *(f"robot{r}" for r in ids), "map_server"])
    time.sleep(0.5)
    rig.stop(["recorder"], timeout_s=30.0)

    log = _tasks_in_log(mcap, rig.namespace)
    work: dict[int, tuple[int, str]] = {}
    for _, t in log:
        assert work.setdefault(t.task_id, (t.robot_id, t.zone)) == (t.robot_id, t.zone), \
            f"task id {t.task_id} handed out for two pieces of work"
    old_max = max(before)
    scenario = load_scenario(scenario_path(rig.scenario))
    summary = summarize(iter_messages(str(mcap)), read_metadata(str(mcap)), occupancy=read_ros_map(scenario.map_yaml))
    end_s = summary["sim_time_s"]
    killed_sim_s = max(t["assigned_s"] for t in summary["task_log"] if t["task_id"] <= old_max)
    by_robot: dict[int, list[dict]] = {}
    for t in summary["task_log"]:
        by_robot.setdefault(t["robot"], []).append(t)
    # While no scheduler runs, a robot that finishes waits; the new one serves it at its first decision.
    back_s = min(t["assigned_s"] for t in summary["task_log"] if t["task_id"] > old_max)
    for rid in ids:
        # Every robot keeps getting tasks: after the restart it either gets a new one or is
        # still on the one it had (adopted), and each task it finishes is followed by another.
        mine = by_robot.get(rid, [])
        assert any(t["task_id"] > old_max for t in mine) or mine[-1]["outcome"] == "in_progress", \
            f"robot {rid} was left without work after the restart: {mine}"
        for a, b in zip(mine, mine[1:]):
            if a["arrived_s"] is not None:
                assert b["assigned_s"] - max(a["arrived_s"], back_s) < 3.0, (a, b)
        if mine[-1]["arrived_s"] is not None:
            assert end_s - mine[-1]["arrived_s"] < 3.0, f"robot {rid} idled from {mine[-1]['arrived_s']} s"

    tasks = summary["tasks"]
    assert tasks["id_conflicts"] == 0
    tol = tasks["arrival_tolerance_m"]
    completed = [t for t in summary["task_log"] if t["outcome"] == "completed"]
    assert completed, "no task was completed at all"
    for t in completed:
        # a real trip: at its zone by the world's state, and not credited right after its issue
        assert t["arrival_distance_m"] <= tol
        assert t["arrived_s"] - t["assigned_s"] > 1.0, t
    assert tasks["missed"] == 0
    assert summary["messages_logged"] >= summary["messages_published"] > 0
    new_log = (rig.root / "logs" / "scheduler.1.log").read_text()
    assert "Traceback" not in new_log
    new_ids = sorted(t["task_id"] for t in summary["task_log"] if t["task_id"] > old_max)
    print(f"measured: {'realtime' if realtime else 'lockstep'}: killed after task {old_max}; the new scheduler "
          f"issued {new_ids[:1]}..{new_ids[-1:]} ({len(new_ids)} tasks), {tasks['completed']} completed "
          f"({sum(1 for t in completed if t['task_id'] <= old_max)} of them issued before the kill), "
          f"{tasks['in_progress']} in progress, 0 id conflicts; last task of the first scheduler at {killed_sim_s:.1f} s, first of the new one at {back_s:.1f} s")
