"""Issue 6, items 1-3: a robot killed, a robot frozen, and no restart after a watchdog stop.

One realtime fleet (router, map server, scheduler, robots 1-3, world) serves the module:
robot 3 is frozen (SIGSTOP/SIGCONT), robot 2 killed, replayed and restarted, robot 1's id
claimed twice. Criteria and what was measured: docs/reliability.md.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fleet.messages import Command, ProcessStats, RobotState, RobotStatus, Task
from tests.faults.harness import FleetRig, decode_all, robot_states, load_factor, log_times, wait_for

pytestmark = [pytest.mark.process, pytest.mark.timeout(120)]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory, design_cache: Path) -> Iterator[FleetRig]:
    rig = FleetRig(tmp_path_factory.mktemp("robot_faults"), cache_dir=design_cache, max_wall_s=300,
                   name="robotfaults")
    try:
        rig.router()
        rig.taps = rig.tap("world/clock", "robot/*/cmd", "robot/*/status/*/*", "scheduler/task/*",  # type: ignore[attr-defined]
                           "stats/world")
        rig.fleet(realtime=True)
        # Every robot has a task and drives.
        wait_for(lambda: {s.robot_id for s in statuses(rig) if s.task_id >= 0 and abs(s.v) > 0} >= {1, 2, 3},
                 40, what="every robot driving a task")
        # Past the start barrier, whose ticks wait for every live robot: the faults here are
        # those of a fleet running in real time.
        past = rig.cfg.world.start_barrier_ticks + 5
        wait_for(lambda: any(s.tick >= past for _, s in states(rig, 1)), 30, what=f"the world at tick {past}")
        yield rig
    finally:
        rig.close()


def states(rig: FleetRig, rid: int, since: float = -math.inf) -> list[tuple[float, RobotState]]:
    return [(w, s) for w, s in robot_states(rig.taps.items(lambda k: k == "world/clock"), rid)  # type: ignore[attr-defined]
            if w >= since]


def commands(rig: FleetRig, rid: int, since: float = -math.inf) -> list[tuple[float, Command]]:
    return [(w, c) for w, c in decode_all(Command, rig.taps.items(lambda k: k == f"robot/{rid}/cmd"))  # type: ignore[attr-defined]
            if w >= since]


def statuses(rig: FleetRig) -> list[RobotStatus]:
    return [s for _, s in decode_all(RobotStatus, rig.taps.items(lambda k: "/status/" in k))]  # type: ignore[attr-defined]


# ------------------------------------------------------------------------------------ item 2

def test_frozen_robot_is_stopped_by_the_watchdog_and_resumes(fleet: FleetRig) -> None:
    """SIGSTOP robot 3 for 3 s (longer than the 1 s lease): the world's watchdog stops it at
    the state of tick c + ceil(cmd_timeout_s / T_s) + 1 (c: its last command's tick), within
    (ceil(cmd_timeout_s / T_s) + 1) T_s of wall time plus the world's measured lateness; its velocity never exceeds what its last command allows on the
    way down and is exactly zero after the bound; robots 1 and 2 go on; after SIGCONT the same
    process drives again (its Zenoh session reconnects by itself and its token comes back)."""
    rig, cfg = fleet, fleet.cfg
    dt = cfg.controller.sample_time_s
    n_timeout = max(1, math.ceil(cfg.world.cmd_timeout_s / dt - 1e-9))
    pid = rig.proc("robot3").pid
    t_stop = rig.signal("robot3", signal.SIGSTOP)
    time.sleep(3.0)
    t_cont = rig.signal("robot3", signal.SIGCONT)
    # It drives again, without a restart: accepted commands (watchdog off) and a moving state.
    t_moving = wait_for(lambda: any(not s.watchdog and (abs(s.v) > 0 or abs(s.w) > 0)
                                    for _, s in states(rig, 3, t_cont)), 15, what="robot 3 moving after SIGCONT")
    assert rig.proc("robot3").pid == pid and rig.proc("robot3").alive()

    # Its last command: the newest heard before the thaw (a frozen process sends nothing, and
    # on a loaded machine the tap may hear a command sent just before the SIGSTOP after it).
    last_cmd_w, last_cmd = [(w, c) for w, c in commands(rig, 3) if w < t_cont][-1]
    frozen = [(w, s) for w, s in states(rig, 3) if t_stop <= w < t_cont]
    assert frozen, "no state of robot 3 while it was frozen"
    stop_tick = last_cmd.tick + n_timeout + 1  # the first tick whose state the watchdog has zeroed
    held = [s for _, s in frozen if s.tick < stop_tick]
    stopped = [(w, s) for w, s in frozen if s.tick >= stop_tick]
    # On the way down: never faster than the last command allows under the disturbance bound.
    v_cap = (1 + cfg.disturbance.eps_v) * abs(last_cmd.v) + 1e-6
    w_cap = (1 + cfg.disturbance.eps_w) * abs(last_cmd.w) + 1e-6
    for s in held:
        assert abs(s.v) <= v_cap and abs(s.w) <= w_cap, (s.tick, s.v, s.w, last_cmd)
    # After the bound: exactly zero, flagged, until it is thawed.
    assert len(stopped) >= 15
    for _, s in stopped:
        assert s.v == 0.0 and s.w == 0.0 and s.watchdog, (s.tick, s.v, s.w, s.watchdog)
    # ... and in wall time, by a bound that follows from the configuration. The watchdog
    # counts ticks of commands; neither wall time nor liveliness enters it (the lease plays
    # no part: the token goes one lease after the freeze, long after the stop). The last
    # command is for tick c and was computed after the state of tick c was published, so
    # SIGSTOP came after t0 + c dt (t0 + k dt: when the realtime world is due to publish
    # tick k; a_k >= 0: how late it is). The watchdog trips at the step of tick c + n,
    # n = ceil(cmd_timeout_s / dt), so the first zeroed state is that of tick c + n + 1,
    # published at t0 + (c + n + 1) dt + a and seen by the observer l later:
    #     first_zero - t_stop <= (n + 1) dt + a + l        (0.6 s + a + l at the defaults).
    # SIGSTOP lands anywhere within a period, so the stop comes n dt to (n + 1) dt after it,
    # plus a + l. a + l of that state is measured against the world's schedule as the
    # observer sees it: t0 is estimated as the earliest w - k dt over robot 3's states,
    # which errs late by the smallest delivery latency (milliseconds; 20 ms allowed).
    first_zero = stopped[0][0]
    bound_s = (n_timeout + 1) * dt
    t0 = min(w - s.tick * dt for w, s in states(rig, 3) if w < t_stop)
    late_s = max(0.0, first_zero - (t0 + stop_tick * dt))
    # The premise, a world running in real time, holds: that state was less than a timeout late.
    assert late_s < cfg.world.cmd_timeout_s, late_s
    assert first_zero - t_stop <= bound_s + late_s + 0.02, (first_zero - t_stop, bound_s, late_s)
    assert "watchdog: robot 3 has no command" in rig.proc("world").text()

    # The others go on: a command of every tick while robot 3 is frozen.
    for r in (1, 2):
        ticks = sorted({c.tick for w, c in commands(rig, r) if t_stop + 0.2 <= w < t_cont})
        assert len(ticks) >= 25 and ticks[-1] - ticks[0] <= len(ticks) + 3, (r, ticks[:5], len(ticks))
        assert not any(s.watchdog for w, s in states(rig, r) if t_stop <= w < t_cont)

    # Frozen longer than the lease: the token went and came back by itself (same process).
    events = [(w, alive) for w, _, alive in rig.alive_events("robot/3") if w > t_stop]
    assert events and events[0][1] is False and events[0][0] - t_stop <= cfg.zenoh.lease_ms / 1000 + 1.5, events
    assert any(alive for w, alive in events if w > t_cont), events
    assert t_moving - t_cont < 10
    print(f"measured: frozen robot stopped {first_zero - t_stop:.3f} s after SIGSTOP (bound (n + 1) dt "
          f"{bound_s:.2f} s + lateness {late_s:.3f} s = {bound_s + late_s:.3f} s), "
          f"token gone after {events[0][0] - t_stop:.3f} s, "
          f"moving {t_moving - t_cont:.3f} s after SIGCONT")


# ------------------------------------------------------------------------------- items 1 + 3

def test_killed_robot_old_commands_replayed_then_restarted(fleet: FleetRig) -> None:
    rig = fleet
    # Robot 2 drives a task when it is killed, with a stream of commands behind it to replay
    # (on a loaded machine it can be moving after fewer than the 20 the replay below needs).
    wait_for(lambda: any(s.robot_id == 2 and s.task_id >= 0 and s.phase == "moving" for s in statuses(rig)[-30:])
             and len(commands(rig, 2)) >= 20, 40, what="robot 2 moving on a task, 20 commands sent")
    t_kill_epoch = time.time()
    t_kill = rig.kill("robot2")

    # Item 1: its token is gone within 1 s for everyone; the map server and the scheduler say so.
    t_gone = rig.wait_alive(["robot/2"], 5.0, alive=False)
    assert t_gone - t_kill < 1.0, t_gone - t_kill
    wait_for(lambda: "robot 2 went away" in rig.proc("scheduler").text()
             and "robot 2 is gone" in rig.proc("map_server").text(), 5, what="scheduler and map server logs")
    for proc, needle in (("scheduler", "robot 2 went away"), ("map_server", "robot 2 is gone")):
        seen = [t for t in log_times(rig.proc(proc).text(), needle) if t >= t_kill_epoch - 0.01]
        assert seen and seen[0] - t_kill_epoch < 1.0, (proc, seen, t_kill_epoch)
    # Its task goes back to the scheduler and is handed out again.
    line = next(ln for ln in rig.proc("scheduler").text().splitlines() if "robot 2 went away" in ln)
    assert "returned" in line, line
    zone = line.split("(")[-1].split(")")[0]
    returned_id = int(line.split("task ")[1].split()[0])

    # Item 3: the watchdog stopped it; its own old command stream, replayed, moves nothing.
    wait_for(lambda: any(s.watchdog for _, s in states(rig, 2, t_kill)), 3, what="robot 2 stopped by the watchdog")
    old = commands(rig, 2)
    assert len(old) >= 20
    still = states(rig, 2)[-1][1]
    t_replay = time.monotonic()
    replayed = 0
    for _, c in old[-30:]:
        rig.put("robot/2/cmd", c.encode())
        replayed += 1
        time.sleep(0.02)
    time.sleep(1.0)
    during = [s for w, s in states(rig, 2, t_replay)]
    assert len(during) >= 8
    for s in during:
        assert s.watchdog and s.v == 0.0 and s.w == 0.0 and (s.x, s.y, s.theta) == (still.x, still.y, still.theta), s
    # Each replayed command was refused and counted (the world's stats, every ~5 s).
    def counted() -> bool:
        st = [m for _, m in decode_all(ProcessStats, rig.taps.items(lambda k: k == "stats/world"))  # type: ignore[attr-defined]
              ]
        return bool(st) and st[-1].rejected.get("robot/2/cmd", 0) >= replayed
    wait_for(counted, 8, what="the world's stats counting every replayed command as rejected")

    # Item 1: restarted with the same id, it rejoins within 3 s from a map snapshot and moves
    # again: a fresh stream (ticks newer than every old one) lifts the watchdog.
    t_restart = rig.robot(2).started_wall
    t_alive = rig.wait_alive(["robot/2"], 10)
    t_move = wait_for(lambda: any(not s.watchdog for _, s in states(rig, 2, t_restart)), 10,
                      what="robot 2 accepted again")
    # 3 s, of which a Python process importing numpy, scipy, tcod and zenoh takes ~1 s on an
    # idle core. On a loaded machine a process gets about a core over the load per core, so
    # the bound grows by that factor (said in docs/reliability.md): 7 s were measured at load
    # 13 on two cores.
    budget = 3.0 * load_factor()
    assert t_alive - t_restart < budget, (t_alive - t_restart, os.getloadavg())
    assert t_move - t_restart < budget + 0.5, (t_move - t_restart, os.getloadavg())
    print(f"measured: killed robot's token gone after {t_gone - t_kill:.3f} s; restarted robot alive after "
          f"{t_alive - t_restart:.3f} s, accepted after {t_move - t_restart:.3f} s")
    up = next(ln for ln in rig.proc("robot2").text().splitlines() if "up: map version" in ln)
    assert int(up.split("map version ")[1].split(",")[0]) > 0, up  # from the server's snapshot, not G_0
    fresh = commands(rig, 2, t_restart)
    assert fresh and min(c.tick for _, c in fresh) > max(c.tick for _, c in old)
    # The returned task's zone was handed out again (to any robot) after the kill.
    def reassigned() -> bool:
        tasks = [(w, t) for w, t in decode_all(Task, rig.taps.items(lambda k: k.startswith("scheduler/task/")))]  # type: ignore[attr-defined]
        return any(w > t_kill and t.zone == zone and t.task_id > returned_id for w, t in tasks)
    wait_for(reassigned, 10, what=f"zone {zone} handed out again")
    rig.check_running(["world", "map_server", "scheduler", "robot1"])


# ------------------------------------------------------------------------------------ item 1

def test_second_robot_with_a_live_id_refuses_to_start(fleet: FleetRig) -> None:
    rig = fleet
    assert rig.alive("robot/1")
    res = subprocess.run([sys.executable, "-m", "fleet.cli", "robot", "--id", "1", "--connect", rig.endpoint,
                          "--namespace", rig.namespace, "--config", str(rig.config_path), "--cache-dir",
                          str(rig.cache_dir)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, (res.returncode, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--id" in lines[0] and "already running" in lines[0], res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    # The live robot is untouched.
    time.sleep(0.5)
    assert rig.alive("robot/1") and rig.proc("robot1").alive()
    t = time.monotonic()
    wait_for(lambda: bool(commands(rig, 1, t)), 3, what="robot 1 still commanding")
