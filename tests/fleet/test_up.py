"""Whole-fleet runs: ``fleet up`` starts every process over Zenoh on loopback.

Each run uses its own namespace and router port (``fleet up`` picks both); every child is
killed with its process group on the way out.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from fleet.logs.reader import iter_messages
from fleet.messages import Clock, Command, Report, Task
from fleet.runtime.loopback import session_config
from fleet.runtime.transport import open_session

pytestmark = [pytest.mark.process, pytest.mark.timeout(240)]

#: Wall seconds for `fleet up` to start its router and processes: seconds on a quiet machine,
#: but the design and the preload take much longer on a loaded one.
START_TIMEOUT_S = 120.0


def fleet_up(out: Path, *args: str, timeout_s: float = 200.0) -> dict:
    """Run ``fleet up`` to the end and return its summary."""
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--out", str(out), "--no-progress", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, stderr.decode(errors="replace")[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary == json.loads(stdout)
    return summary


def states(path: Path) -> list[tuple[int, int, float, float, float]]:
    out = []
    for m in iter_messages(str(path), topics=["*/world/clock"]):
        out += [(s.robot_id, s.tick, s.x, s.y, s.theta) for s in Clock.decode(m.payload).robot_states()]
    return sorted(out)


def test_three_robots_sixty_seconds_lockstep(tmp_path: Path) -> None:
    s = fleet_up(tmp_path / "run", "--duration", "60", "--seed", "1")
    assert s["robots"] == 3 and s["mode"] == "lockstep"
    assert s["sim_time_s"] == pytest.approx(60.0)
    assert s["collisions"] == {"robot_robot": 0, "robot_obstacle": 0, "walker_into_stopped_robot": 0}
    assert s["tasks"]["completed"] >= 1
    assert s["cmd_bound_violations"] == 0
    # The recorder loses nothing: every message any process says it sent is in the log.
    assert s["messages_published"] == s["messages_logged"] > 0
    # Robots keep their footprints apart and away from obstacles.
    assert s["min_inter_robot_distance_m"] > 2 * 0.21
    assert s["min_obstacle_clearance_m"] > 0.0
    for r in s["per_robot"].values():
        assert r["distance_m"] > 5.0  # each robot drove
    # Every scan's rays came back merged to their robot (300 LiDAR ticks of 3 robots), and
    # lockstep waits for them within the tick.
    lag = s["map_lag"]
    assert lag["scans"] == 3 * 300 and lag["missed"] == 0, lag
    assert 0.0 < lag["p50_ms"] <= lag["p99_ms"] <= lag["max_ms"] < 60_000.0, lag
    # Each report names the highest task id its robot received, at least its current one and
    # at most the highest the scheduler issued it (a restarted scheduler moves past it).
    issued: dict[int, int] = {}
    reports: list[Report] = []
    for m in iter_messages(str(tmp_path / "run" / "run.mcap")):
        if "/scheduler/task/" in m.key:
            t = Task.decode(m.payload)
            issued[t.robot_id] = max(issued.get(t.robot_id, -1), t.task_id)
        elif m.key.endswith("/report"):
            reports.append(Report.decode(m.payload))
    assert reports and issued
    for rep in reports:
        assert rep.task_id <= rep.latest_task_id <= issued.get(rep.robot_id, -1), rep
    assert {rep.robot_id for rep in reports if rep.latest_task_id >= 0} == set(issued)


def test_same_seed_same_run_bit_for_bit(tmp_path: Path) -> None:
    a = fleet_up(tmp_path / "a", "--duration", "15", "--seed", "7")
    # Forked from the preloaded server or started fresh, the processes do the same thing.
    b = fleet_up(tmp_path / "b", "--duration", "15", "--seed", "7", "--no-preload")
    sa, sb = states(tmp_path / "a" / "run.mcap"), states(tmp_path / "b" / "run.mcap")
    assert len(sa) == 3 * 150
    assert sa == sb  # floats compared exactly
    assert a["tasks"] == b["tasks"]
    c = fleet_up(tmp_path / "c", "--duration", "15", "--seed", "8")
    assert states(tmp_path / "c" / "run.mcap") != sa  # the seed matters: the test can fail
    assert c["robots"] == 3


def heard_statuses(out: Path) -> dict[str, int]:
    """Per robot, the statuses of others it says it heard (its last log line)."""
    heard = {}
    for log in sorted((out / "logs").glob("robot*.log")):
        for line in log.read_text().splitlines():
            if " heard " in line and " statuses of other robots" in line:
                heard[log.stem] = int(line.split(" heard ", 1)[1].split()[0])
    return heard


@pytest.mark.slow
def test_tiled_statuses_change_nothing_but_what_robots_hear(tmp_path: Path) -> None:
    """Issue 17 item 1: hearing only the tiles round it, each robot takes the same decisions
    as hearing every robot (the run is the same bit for bit) and is delivered fewer
    statuses. A small R_C (3 m, 3.6 m tiles) so that the robots leave each other's tiles
    within 20 s."""
    small = ("--set", "traffic.comm_radius_m=3.0", "--set", "traffic.tile_side_m=3.6")
    a = fleet_up(tmp_path / "tiles", "--duration", "20", "--seed", "3", *small)
    b = fleet_up(tmp_path / "all", "--duration", "20", "--seed", "3", *small, "--set", "traffic.hear_every_robot=true")
    assert states(tmp_path / "tiles" / "run.mcap") == states(tmp_path / "all" / "run.mcap")
    assert a["tasks"] == b["tasks"]
    tiles, every = heard_statuses(tmp_path / "tiles"), heard_statuses(tmp_path / "all")
    assert set(tiles) == set(every) == {"robot1", "robot2", "robot3"}
    assert all(n == 2 * 200 for n in every.values())  # two others, 200 ticks
    assert all(tiles[r] < every[r] for r in tiles), (tiles, every)
    assert sum(tiles.values()) < 0.85 * sum(every.values()), (tiles, every)
    for out in ("tiles", "all"):  # no robot waited out a lockstep wait for a status it could not hear
        for log in (tmp_path / out / "logs").glob("robot*.log"):
            assert "going on without" not in log.read_text(), log


def test_killed_robot_is_seen_gone_and_the_fleet_goes_on(tmp_path: Path) -> None:
    namespace = f"kill_{os.getpid()}"
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--out", str(out), "--no-progress",
                             "--duration", "60", "--namespace", namespace], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        endpoint = _wait_router_endpoint(out)
        gone_at: dict[str, float] = {}
        alive: set[str] = set()
        with open_session(session_config("client", connect=(endpoint,))) as session:
            def on_token(sample: zenoh.Sample) -> None:
                if sample.kind == zenoh.SampleKind.DELETE:
                    gone_at.setdefault(str(sample.key_expr), time.monotonic())
                else:
                    alive.add(str(sample.key_expr))

            sub = session.liveliness().declare_subscriber(f"{namespace}/alive/**", on_token, history=True)
            pid = _wait_pid(out, "robot2")
            deadline = time.monotonic() + 60
            while f"{namespace}/alive/world" not in alive and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(2.0)  # let the run get going
            assert f"{namespace}/alive/robot/2" not in gone_at, "robot 2 ended before it was killed"
            os.kill(pid, signal.SIGKILL)
            killed = time.monotonic()
            deadline = killed + 5
            while time.monotonic() < deadline and f"{namespace}/alive/robot/2" not in gone_at:
                time.sleep(0.02)
            sub.undeclare()
        stdout, stderr = proc.communicate(timeout=200)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    seen = gone_at.get(f"{namespace}/alive/robot/2")
    assert seen is not None and seen - killed < 2.0
    # The world ran to the end without it, and fleet up says which process was lost.
    assert proc.returncode == 0, stderr.decode(errors="replace")[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["lost_processes"] == ["robot2"]
    assert s["sim_time_s"] == pytest.approx(60.0)
    assert s["collisions"]["robot_robot"] == 0
    sched = (out / "logs" / "scheduler.log").read_text()
    assert "robot 2 went away" in sched
    for rid in ("1", "3"):  # the others kept driving, and the world waited for their every command
        assert s["per_robot"][rid]["distance_m"] > 3.0
        assert s["per_robot"][rid]["late_commands"] == 0
    # The world stepped on without robot 2 from its last command to the end (ticks 0..599; the
    # last tick has no next clock to say what it stepped with).
    last_cmd = max(Command.decode(m.payload).tick for m in iter_messages(str(out / "run.mcap"), topics=["*/robot/2/cmd"]))
    assert last_cmd < 590 and s["per_robot"]["2"]["late_commands"] == 598 - last_cmd
    assert s["late_commands"]["late"] == s["per_robot"]["2"]["late_commands"]
    assert "warning" not in stderr.decode(errors="replace")  # lockstep: the world's log says it, tick by tick


def test_a_realtime_robot_that_falls_behind_is_counted_and_named(tmp_path: Path) -> None:
    """A robot frozen for 3 s of a 12 s realtime run: the summary counts its late ticks (the
    world stepped without its command), and ``fleet up`` warns that real time was not kept."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--out", str(out), "--no-progress",
                             "--realtime", "--duration", "12"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        pid = _wait_pid(out, "robot3")
        deadline = time.monotonic() + START_TIMEOUT_S
        world_log = out / "logs" / "world.log"
        while time.monotonic() < deadline and not (world_log.exists() and "real time from" in world_log.read_text()):
            time.sleep(0.05)
        time.sleep(2.0)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(pid, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=200)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, stderr.decode(errors="replace")[-3000:]
    s = json.loads(stdout)
    late = s["per_robot"]["3"]["late_commands"]
    assert 25 <= late <= 60, s["per_robot"]  # 30 ticks frozen, and the catch-up after
    assert s["late_commands"]["late"] >= late and s["late_commands"]["of"] > 3 * 100
    text = stderr.decode(errors="replace")
    assert "fleet up: warning: the world stepped" in text and "(robot 3:" in text, text[-2000:]


def _wait_router_endpoint(out: Path, timeout_s: float = START_TIMEOUT_S) -> str:
    """The router endpoint that ``fleet up`` writes to OUT/fleet.json, once the router listens."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        info = out / "fleet.json"
        if info.exists() and (out / "logs" / "recorder.log").exists():
            return json.loads(info.read_text())["endpoint"]
        time.sleep(0.1)
    raise AssertionError("fleet up did not start its router")


def _wait_pid(out: Path, name: str, timeout_s: float = START_TIMEOUT_S) -> int:
    """The pid of process ``name`` that ``fleet up`` lists in OUT/fleet.json."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pid = json.loads((out / "fleet.json").read_text())["processes"].get(name)
        except (OSError, ValueError):
            pid = None
        if pid is not None:
            return int(pid)
        time.sleep(0.1)
    raise AssertionError(f"fleet up did not list {name} in fleet.json")


def test_a_killed_fleet_up_leaves_no_process_behind(tmp_path: Path) -> None:
    """SIGKILL to ``fleet up``: its fork server gets SIGTERM as it dies and passes it on."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--out", str(out), "--no-progress",
                             "--duration", "60"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        _wait_pid(out, "world")
        pids = list(json.loads((out / "fleet.json").read_text())["processes"].values())
        assert len(pids) == 8  # router, recorder, map server, scheduler, 3 robots, world
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and any(_running(p) for p in pids):
            time.sleep(0.1)
        assert [p for p in pids if _running(p)] == []
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _running(pid: int) -> bool:
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


def test_native_stacks_need_py_spy_and_say_nothing_when_it_fails(tmp_path: Path) -> None:
    from fleet.runtime.signals import native_stacks

    assert native_stacks(os.getpid(), which=lambda name: None) is None  # not installed
    failing = tmp_path / "py-spy"
    failing.write_text("#!/bin/sh\necho 'Permission denied' >&2; exit 1\n")
    failing.chmod(0o755)
    assert native_stacks(os.getpid(), which=lambda name: str(failing)) is None
    hanging = tmp_path / "py-spy-hangs"
    hanging.write_text("#!/bin/sh\nexec sleep 30\n")
    hanging.chmod(0o755)
    t0 = time.monotonic()
    assert native_stacks(os.getpid(), timeout_s=0.5, which=lambda name: str(hanging)) is None
    assert time.monotonic() - t0 < 5.0


def test_a_child_that_ignores_sigint_is_killed_counted_and_warned_of(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    from fleet.launch.up import Child, Fleet, killed_warning

    # A stand-in py-spy on the PATH: the native stacks of a child about to be killed go to its log.
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "py-spy").write_text("#!/bin/sh\necho \"py-spy $*\"; echo '    fake_native_call (libc.so.6)'\n")
    (bin_dir / "py-spy").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    fleet = Fleet(tmp_path, "info", preload=False)
    try:
        log = tmp_path / "logs" / "stubborn.log"
        # Ignores SIGINT and the stacks signal: only SIGKILL ends it.
        code = "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); " \
               "signal.signal(signal.SIGUSR1, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
        with open(log, "wb") as fh:
            proc = subprocess.Popen([sys.executable, "-c", code], stdout=fh, stderr=subprocess.STDOUT,
                                    process_group=0)
        polite_log = tmp_path / "logs" / "polite.log"
        with open(polite_log, "wb") as fh:
            # Its own SIGINT handler: a child inherits an ignored SIGINT (a suite run as a
            # background job of a script), and Python then installs none.
            polite = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGINT, "
                                       "signal.default_int_handler); print('up', flush=True); time.sleep(60)"],
                                      stdout=fh, stderr=subprocess.STDOUT, process_group=0)
        fleet.children += [Child("stubborn", proc, log), Child("polite", polite, polite_log)]
        # Both up before the SIGINT: an interpreter still starting exits 1 on it, not by the signal.
        deadline = time.monotonic() + 30
        while not (b"up" in log.read_bytes() and b"up" in polite_log.read_bytes()) and time.monotonic() < deadline:
            time.sleep(0.05)
        t0 = time.monotonic()
        fleet.stop(["stubborn", "polite"], timeout_s=2.0)
        assert proc.returncode == -signal.SIGKILL and polite.returncode == -signal.SIGINT, \
            (proc.returncode, polite.returncode)
        assert time.monotonic() - t0 < 6.0  # the wait, a second for the stacks, the kill
        assert fleet.killed == ["stubborn"]
        stacks = log.read_text()
        assert f"py-spy dump --native --pid {proc.pid}" in stacks and "fake_native_call" in stacks
        assert "native stacks" in stacks and "stubborn did not stop" in stacks
    finally:
        fleet.kill_all()
    text = killed_warning({"killed_at_stop": fleet.killed, "messages_published": 10, "messages_logged": 12},
                          tmp_path / "logs")
    assert text is not None and "stubborn" in text and "stubborn.log" in text and "(10)" in text
    assert killed_warning({"killed_at_stop": []}, tmp_path) is None
