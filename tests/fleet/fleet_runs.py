"""Helpers of the done-when runs of issue 14: ``fleet up`` in its own process group, and the
arrivals measured from the log's own messages (not from the summary's figures)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from fleet.logs.reader import iter_messages
from fleet.messages import Clock, RobotStatus, Task, key_of


def run_fleet(args: list[str], timeout_s: float) -> subprocess.CompletedProcess[bytes]:
    """``python -m fleet.cli ARGS``; its whole process group is killed on the way out."""
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@dataclass(frozen=True)
class Outcome:
    """One issued task's first report by its robot: ``phase`` (arrived | unreachable) and the
    robot's distance (m) to its zone in the world's state of that tick (its row of the clock)."""

    task_id: int
    robot_id: int
    zone: str
    phase: str
    distance_m: float


def measured_outcomes(mcap: Path, zones: Mapping[str, tuple[float, float]]) -> tuple[int, list[Outcome]]:
    """(tasks issued, the outcomes reported) of a run's log."""
    issued: dict[int, tuple[int, str]] = {}
    first_done: dict[int, tuple[int, str]] = {}  # task id -> (tick, phase) of its robot's first report
    states: dict[tuple[int, int], tuple[float, float]] = {}
    for m in iter_messages(str(mcap)):
        key = m.key.split("/", 1)[1]
        if key.startswith("scheduler/task/"):
            t = Task.decode(m.payload)
            issued.setdefault(t.task_id, (t.robot_id, t.zone))
        elif key == key_of(Clock):
            for row in Clock.decode(m.payload).robot_states():
                states[(row.robot_id, row.tick)] = (row.x, row.y)
        elif key.startswith("robot/") and "/status/" in key:
            st = RobotStatus.decode(m.payload)
            if st.phase in ("arrived", "unreachable") and st.task_id in issued and issued[st.task_id][0] == st.robot_id:
                first_done.setdefault(st.task_id, (st.tick, st.phase))
    out = []
    for task_id, (tick, phase) in sorted(first_done.items()):
        rid, zone = issued[task_id]
        x, y = states[(rid, tick)]
        out.append(Outcome(task_id, rid, zone, phase, math.hypot(x - zones[zone][0], y - zones[zone][1])))
    return len(issued), out
