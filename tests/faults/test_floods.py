"""Issue 12, item 2, on a whole fleet: the red-team pass's floods on a robot's own keys,
measured again in one realtime run against a baseline of the same run.

Three robots on the TurtleBot3 world (small, so that tasks complete within seconds), a
recorder, the router with the limits ``fleet up`` writes (size, and 1000/s per robot key),
and an attacker process (:mod:`tests.faults.flood_client`) holding robot 1's keys while
the real robot 1 runs too. Phases of ``PHASE_S`` each: no attack (the baseline); "walls
everywhere" (360 rays of 30 m from robot 1's own pose, all hits, at 20 Hz); a status flood
(the pass's 24.6k/s); an empty ray-batch flood (the pass's 29.5k/s); and 100 forged
"arrived" statuses and reports (task ids 1 to 100) with stats in the world's name.

Before (docs/security.md): the walls put the map server at 63-69 % CPU and 621 MB with 0-1
tasks done instead of 3; the floods stopped every robot through the command watchdog (2.6
m travelled in 40 s instead of ~10 m) and grew the recorder to 563 MB; 100 forged arrivals
counted as 100 completed tasks. Here robots 2 and 3 keep their baseline speed under the
walls, and under the two floods taken together keep moving (watchdog share, commands per
second and distance against bounds the run without the router's rate rule fails), tasks
complete, the map server's and the recorder's resident memory stay within a bound over the
baseline, the log grows at a bounded rate, and the summary counts no forged figure.
"""

from __future__ import annotations

import json
import math
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fleet.access.policy import ROBOT_KEY_RATE_HZ
from fleet.launch.up import router_json5_text
from fleet.logs.reader import iter_messages, read_metadata
from fleet.logs.summary import summarize
from fleet.messages import Clock, Command, ProcessStats, Report, RobotState, RobotStatus
from tests.faults.harness import REPO, FleetRig, Proc, _die_with_parent, decode_all, robot_states

pytestmark = [pytest.mark.process, pytest.mark.slow, pytest.mark.timeout(150),
              pytest.mark.skipif(os.environ.get("FLEET_SLOW") != "1", reason="FLEET_SLOW=1 runs the flood battery "
                                 "(about 50 s; the victims' watchdog stops vary with the host's load: docs/security.md)")]

SCENARIO = REPO / "tests" / "data" / "scenarios" / "turtlebot3_world.toml"
PHASE_S = 6.0
VICTIMS = (2, 3)
#: The attack phases: (name, attacker command). Rates as the red-team pass measured them.
ATTACKS = (("walls", f"walls {PHASE_S} 20"), ("status", f"status {PHASE_S} 24600"),
           ("empty", f"empty {PHASE_S} 29500"))
#: Resident memory a process may gain over its baseline peak during an attack (bytes). The
#: pass saw +500 MB; what the limits leave is the inbox (10 000 items) and the recorder's
#: FIFO drained at once, a few MB each.
RSS_SLACK_B = 60 * 1024 * 1024


def rss_b(pid: int) -> int:
    """Resident memory of ``pid`` (VmRSS), bytes; 0 when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` so far."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


class Watch:
    """Samples the map server's and recorder's memory, CPU and the log's size per phase."""

    def __init__(self, rig: FleetRig, mcap: Path) -> None:
        self.pids = {"map_server": rig.proc("map_server").pid, "recorder": rig.proc("recorder").pid}
        #: Whose CPU share is reported too (where a flood's cost lands on a shared host).
        self.cpu_pids = {**self.pids, **{n: rig.proc(n).pid for n in ("router", "attacker", "robot2", "world")}}
        self.mcap = mcap
        self.phases: dict[str, dict[str, float]] = {}

    def during(self, name: str, wait: callable) -> None:  # type: ignore[valid-type]
        """Sample every 0.2 s until ``wait()`` is true."""
        t0 = time.monotonic()
        cpu0 = {k: cpu_s(p) for k, p in self.cpu_pids.items()}
        size0 = self.mcap.stat().st_size if self.mcap.exists() else 0
        peak = {k: 0 for k in self.pids}
        while True:
            for k, p in self.pids.items():
                peak[k] = max(peak[k], rss_b(p))
            if wait():
                break
            time.sleep(0.2)
        wall = time.monotonic() - t0
        size1 = self.mcap.stat().st_size
        out: dict[str, float] = {"start": t0, "end": time.monotonic(), "wall_s": wall,
                                 "log_Bps": (size1 - size0) / wall}
        for k, p in self.pids.items():
            out[f"{k}_rss"] = peak[k]
        for k, p in self.cpu_pids.items():
            out[f"{k}_cpu"] = (cpu_s(p) - cpu0[k]) / wall
        self.phases[name] = out


def start_attacker(rig: FleetRig) -> Proc:
    log = rig.root / "logs" / "attacker.log"
    err = open(log, "wb")
    popen = subprocess.Popen([sys.executable, "-m", "tests.faults.flood_client", rig.endpoint, rig.namespace, "1"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, start_new_session=True,
                             cwd=str(REPO), preexec_fn=_die_with_parent, text=True,
                             env=dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO)))
    proc = Proc("attacker", popen, log, time.monotonic())  # type: ignore[arg-type]
    rig.procs.append(proc)
    assert popen.stdout is not None
    line = popen.stdout.readline().strip()
    assert line == "ready", (line, proc.tail())
    return proc


def attack(proc: Proc, command: str) -> subprocess.Popen:  # type: ignore[type-arg]
    assert proc.popen.stdin is not None
    proc.popen.stdin.write(command + "\n")
    proc.popen.stdin.flush()
    return proc.popen


def stop_fleet(rig: FleetRig, attacker: Proc, ids: list[int]) -> None:
    """Check every fleet process outlived the attack, quit the attacker, and stop the fleet
    in order (world, then robots, scheduler and map server, then the recorder): all exit 0."""
    rig.check_running(["world", "map_server", "scheduler", "recorder", *(f"robot{r}" for r in ids)])
    attack(attacker, "quit")
    codes = rig.stop(["world"])
    codes.update(rig.stop([*(f"robot{r}" for r in ids), "scheduler", "map_server"]))
    codes.update(rig.stop(["recorder"], timeout_s=30))
    assert all(c == 0 for c in codes.values()), codes


def claimed_arrivals(mcap: Path, robot_id: int = 1) -> set[int]:
    """Task ids that ``robot_id``'s keys claimed "arrived" for (statuses and reports), as recorded."""
    claimed: set[int] = set()
    for m in iter_messages(str(mcap)):
        if f"robot/{robot_id}/status/" in m.key or m.key.endswith(f"robot/{robot_id}/report"):
            msg = (Report if m.key.endswith("report") else RobotStatus).decode(m.payload)
            if msg.phase == "arrived":
                claimed.add(msg.task_id)
    return claimed


def victim_motion(states: list[tuple[float, RobotState]], cmds: list[tuple[float, Command]],
                  t0: float, t1: float) -> dict[str, float]:
    """Robots 2 and 3 between wall times t0 and t1: distance per second (both), commands per
    second and robot, the share of commands with |v| > 0, and of states the watchdog holds."""
    dist = 0.0
    held = n_states = 0
    for rid in VICTIMS:
        pts = [(s.x, s.y) for w, s in states if t0 <= w < t1 and s.robot_id == rid]
        dist += sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:]))
        mine = [s for w, s in states if t0 <= w < t1 and s.robot_id == rid]
        held += sum(1 for s in mine if s.watchdog)
        n_states += len(mine)
    window = [c for w, c in cmds if t0 <= w < t1 and c.robot_id in VICTIMS]
    moving = sum(1 for c in window if abs(c.v) > 1e-3)
    span = t1 - t0
    return {"m_per_s": dist / span, "cmd_hz": len(window) / span / len(VICTIMS),
            "moving": moving / max(1, len(window)), "held": held / max(1, n_states)}


def test_floods_on_a_robots_own_keys_leave_the_fleet_running(tmp_path: Path, design_cache: Path) -> None:
    with FleetRig(tmp_path, cache_dir=design_cache, scenario=str(SCENARIO), max_wall_s=140, name="floods",
                  sets=["robot.model=\"turtlebot3_burger\""]) as rig:
        ids = rig.robot_ids()
        rig.router(zenoh_json5=router_json5_text(ids, rig.namespace))  # as fleet up writes it
        tap = rig.tap("world/clock", *(f"robot/{r}/cmd" for r in VICTIMS))
        flood_tap = rig.tap("robot/1/status/*/*", "robot/1/rays")
        mcap = rig.root / "run.mcap"
        rig.fleet(realtime=True, recorder=mcap)
        attacker = start_attacker(rig)
        watch = Watch(rig, mcap)
        time.sleep(2.0)  # past the first plans and the attacker's start
        until = time.monotonic() + PHASE_S
        watch.during("baseline", lambda: time.monotonic() >= until)
        replies: dict[str, dict[str, float]] = {}
        for name, command in [*ATTACKS, ("forge", "forge")]:
            popen = attack(attacker, command)
            got: list[str] = []

            def ready() -> bool:  # the attacker answers when its phase is over
                assert popen.stdout is not None
                if not got and select.select([popen.stdout], [], [], 0)[0]:
                    got.append(popen.stdout.readline())
                return bool(got)

            watch.during(name, ready)
            replies[name] = json.loads(got[0])
        time.sleep(1.5)  # let the last phase's reports reach the scheduler and the log
        stop_fleet(rig, attacker, ids)

        states = robot_states(tap.items(lambda k: k == "world/clock"))
        cmds = decode_all(Command, tap.items(lambda k: k.endswith("/cmd")))
        clocks = decode_all(Clock, tap.items(lambda k: k == "world/clock"))
        meta = read_metadata(str(mcap))
        summary = summarize(iter_messages(str(mcap)), meta)
        dt = rig.cfg.controller.sample_time_s

        def tick_at(wall: float) -> int:
            before = [c.tick for w, c in clocks if w <= wall]
            return before[-1] if before else 0

        report: dict[str, dict[str, float]] = {}
        for name, ph in watch.phases.items():
            row = victim_motion(states, cmds, ph["start"], ph["end"])
            k0, k1 = tick_at(ph["start"]), tick_at(ph["end"])
            row["tasks"] = sum(1 for t in summary["task_log"] if t["robot"] in VICTIMS and t["outcome"] == "completed"
                               and t["arrived_s"] is not None and k0 * dt <= t["arrived_s"] < k1 * dt)
            # A status key is robot/1/status/TX/TY: counted over every tile.
            delivered = {k: sum(1 for s in flood_tap.items(lambda key, k=k: key == k or key.startswith(k + "/"))
                                if ph["start"] <= s.wall < ph["end"]) / ph["wall_s"]
                         for k in ("robot/1/status", "robot/1/rays")}
            row.update({f"{k} Hz": v for k, v in delivered.items()})
            row.update({k: v for k, v in ph.items() if k not in ("start", "end")})
            report[name] = row
        map_stats = []
        claimed = claimed_arrivals(mcap)
        for m in iter_messages(str(mcap)):
            if m.key.endswith("stats/map_server"):
                map_stats.append(ProcessStats.decode(m.payload))
        rejected = map_stats[-1].rejected if map_stats else {}
        measured = {"phases": report, "sent": replies, "map_server_rejected": rejected, "claimed_arrivals": len(claimed),
                    "tasks": {k: v for k, v in summary["tasks"].items() if not isinstance(v, dict)},
                    "published_by_process": summary.get("published_by_process")}
        (rig.root / "measured.json").write_text(json.dumps(measured, indent=1))
        print("measured:", json.dumps(measured))

        base = report["baseline"]
        assert base["m_per_s"] > 0.1 and base["held"] <= 0.25, base  # the baseline itself moves
        attacks = [n for n, _ in ATTACKS]
        for name in attacks:
            row = report[name]
            sent_hz = replies[name]["sent"] / (replies[name]["end"] - replies[name]["start"])
            assert sent_hz > 0.8 * float(dict(ATTACKS)[name].split()[-1]), (name, sent_hz)  # the attack ran
            for proc in ("map_server", "recorder"):
                assert row[f"{proc}_rss"] <= base[f"{proc}_rss"] + RSS_SLACK_B, (name, proc, row, base)
        # The walls reach nobody but the map server (and the log).
        walls = report["walls"]
        assert walls["held"] <= 0.25 and walls["m_per_s"] >= 0.6 * base["m_per_s"], (walls, base)
        # The floods, taken together (one 6 s phase on a loaded 2-core host can dip on its own:
        # the attacker and the router take a third of a core, and a realtime robot that misses
        # 0.5 s of ticks is stopped). Before: every robot watchdog-stopped, a quarter of the
        # distance; without the router's rate rule this run measures 60 % held, 1.7 commands
        # per robot and second and 15 % of the distance.
        floods = {k: sum(report[n][k] for n in ("status", "empty")) / 2 for k in ("m_per_s", "held", "cmd_hz")}
        assert floods["held"] <= 0.45, (floods, base)
        assert floods["cmd_hz"] >= 0.5 / dt, (floods, base)
        assert floods["m_per_s"] >= 0.35 * base["m_per_s"], (floods, base)
        # The router passes at most ROBOT_KEY_RATE_HZ per robot key and client (+ the real robot's own).
        assert report["status"]["robot/1/status Hz"] < 1.2 * ROBOT_KEY_RATE_HZ + 20
        assert report["empty"]["robot/1/rays Hz"] < 1.2 * ROBOT_KEY_RATE_HZ + 20
        # The log grows at most by what the router lets through of the flooded key (a status
        # is ~300 bytes, an empty batch ~60, before compression).
        assert report["status"]["log_Bps"] <= base["log_Bps"] + 1.2 * ROBOT_KEY_RATE_HZ * 400
        assert report["empty"]["log_Bps"] <= base["log_Bps"] + 1.2 * ROBOT_KEY_RATE_HZ * 100
        # Tasks still complete while robot 1 attacks.
        assert sum(report[n]["tasks"] for n in attacks) >= 1, report
        # Every wall batch is refused at the map server (each is counted, with the empty flood's).
        assert rejected.get("robot/1/rays", 0) >= replies["walls"]["sent"], rejected
        # 100 forged arrivals count no completion: each is either a report of a task never
        # issued to robot 1 or, for the tasks the scheduler did issue it (it believes robot 1
        # about itself), a miss by the ground truth.
        k0, k1 = tick_at(watch.phases["forge"]["start"]), tick_at(watch.phases["forge"]["end"] + 1.5)
        forged_counted = sum(1 for t in summary["task_log"] if t["robot"] == 1 and t["outcome"] == "completed"
                             and t["arrived_s"] is not None and k0 * dt <= t["arrived_s"] <= k1 * dt)
        tasks = summary["tasks"]
        r1_assigned = summary["per_robot"]["1"]["tasks_assigned"]
        assert forged_counted <= 1, forged_counted  # robot 1 may truly arrive meanwhile, once
        assert tasks["completed"] <= tasks["assigned"], tasks
        assert len(claimed) >= 50, claimed  # what of the forgery got past the router's rate rule
        assert tasks["unissued_reports"] >= len(claimed) - r1_assigned, (tasks, r1_assigned, len(claimed))
        # Stats in the world's name on robot 1's key are robot 1's.
        assert summary["published_by_process"].get("world", 0) < 10**6, summary["published_by_process"]
        assert summary["published_by_process"].get("robot1", 0) >= 10**6
