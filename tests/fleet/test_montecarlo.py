"""Tests of ``fleet montecarlo``: seeds, goal distances, rows and totals, the trial runner
(with a stand-in trial script: crashes, time-outs, Ctrl-C) and one small real experiment."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.errors import ConfigError, LogError
from fleet.messages import RobotState, RobotStatus
from fleet.launch.montecarlo import (COLLISION_KINDS, GoalDistances, MonteCarloOptions, goal_distances, parse_seeds,
                              run_montecarlo, totals, trial_row)

REPO = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- seeds


def test_parse_seeds_examples() -> None:
    assert parse_seeds("0,1,5-9") == (0, 1, 5, 6, 7, 8, 9)
    assert parse_seeds(" 3 ") == (3,)
    assert parse_seeds("4-4,2,4") == (4, 2)


@pytest.mark.parametrize("bad", ["", " ", "a", "1,,2", "5-3", "-1", "1-", "1.5", "2-3-4"])
def test_parse_seeds_refuses(bad: str) -> None:
    with pytest.raises(ConfigError) as e:
        parse_seeds(bad)
    assert e.value.field == "--seeds"


@settings(max_examples=60, deadline=None)
@given(st.sets(st.integers(0, 300), min_size=1, max_size=60))
def test_parse_seeds_round_trips_runs(seeds: set[int]) -> None:
    # Oracle: write the set as maximal runs "a-b" and singletons; parsing gives it back in order.
    ordered = sorted(seeds)
    parts, start = [], ordered[0]
    for prev, cur in zip(ordered, ordered[1:] + [None]):
        if cur is None or cur != prev + 1:
            parts.append(str(start) if start == prev else f"{start}-{prev}")
            start = cur
    assert parse_seeds(",".join(parts)) == tuple(ordered)


# ----------------------------------------------------------------------------- goal distances


class Msg(NamedTuple):
    key: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


def _make(cls: type, **given: Any) -> Any:
    """A message with the given fields; every other required field at the low end of its range
    (the message set grows; these tests only care about positions, tasks and goals)."""
    import dataclasses

    for f in dataclasses.fields(cls):
        if f.name in given or f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
            continue
        lo = f.metadata.get("lo")
        given[f.name] = max(lo, -1) if isinstance(lo, int) else (0.0 if lo is not None else "")
    return cls(**given)


def _state(ns: str, rid: int, tick: int, x: float, y: float) -> Msg:
    m = _make(RobotState, stamp=tick * 0.1, seq=tick, robot_id=rid, tick=tick, x=x, y=y)
    return Msg(f"{ns}/world/robot/{rid}/state", tick, tick, m.encode())


def _status(ns: str, rid: int, tick: int, x: float, y: float, task: int, goal: tuple[float, float],
            phase: str = "moving") -> Msg:
    m = _make(RobotStatus, stamp=tick * 0.1, seq=tick, robot_id=rid, tick=tick, x=x, y=y, phase=phase, task_id=task,
              goal=np.asarray(goal, float))
    return Msg(f"{ns}/robot/{rid}/status/0/0", tick, tick, m.encode())


coord = st.floats(-15, 15, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(coord, coord, coord, coord, coord, coord), min_size=1, max_size=4))
def test_goal_distances_last_position_to_last_goal(robots: list[tuple[float, ...]]) -> None:
    """Each robot drives from a start, gets task 0 (goal g0) then task 1 (goal g1), arrives
    somewhere near g0 at tick 3; the final distance is |last position - g1| (closed form)."""
    msgs: list[Msg] = []
    expect_final, expect_arrival = {}, {}
    for i, (x0, y0, gx, gy, xe, ye) in enumerate(robots):
        rid = i + 1
        g0 = (gx * 0.5, gy * 0.5)
        for tick in range(6):
            x = x0 + (xe - x0) * tick / 5
            y = y0 + (ye - y0) * tick / 5
            msgs.append(_state("mc_x_1", rid, tick, x, y))
            if tick == 0:
                msgs.append(_status("mc_x_1", rid, tick, x, y, -1, (x, y), "idle"))  # no task: ignored
            elif tick <= 3:
                # The status position is made wrong on purpose: the world's state must win.
                msgs.append(_status("mc_x_1", rid, tick, x + 7, y, 0, g0, "arrived" if tick == 3 else "moving"))
            else:
                msgs.append(_status("mc_x_1", rid, tick, x, y, 1, (gx, gy)))
        expect_final[rid] = math.hypot(xe - gx, ye - gy)
        x3, y3 = x0 + (xe - x0) * 0.6, y0 + (ye - y0) * 0.6
        expect_arrival[rid] = math.hypot(x3 - g0[0], y3 - g0[1])
    # Received in reverse order: the last *tick* counts, not the last message.
    msgs = msgs[::-1]
    got = goal_distances(msgs)
    assert got.error is None
    assert got.final.keys() == expect_final.keys()
    for rid in expect_final:
        assert got.final[rid] == pytest.approx(expect_final[rid], abs=1e-9)
        assert got.arrival[rid] == pytest.approx(expect_arrival[rid], abs=1e-9)


def test_goal_distances_skip_exactly_what_decode_refuses() -> None:
    """goal_distances reads states and statuses with decode_fields: payloads the full decode
    refuses are skipped, the others are used, as with decode itself."""
    from fleet.errors import DecodeError
    from tests.faults.garbage import garbage_for

    def with_decode(msgs: list[Msg]) -> GoalDistances:
        """The goal distances computed with the full decode, from the decoded messages only."""
        kept = []
        for m in msgs:
            cls = RobotState if m.key.endswith("/state") else RobotStatus
            try:
                msg = cls.decode(m.payload)
            except DecodeError:
                continue
            kept.append(Msg(m.key, m.log_time_ns, m.publish_time_ns, msg.encode()))
        return goal_distances(kept)

    rng = np.random.default_rng(5)
    clean = [_state("n", 1, 0, 0.0, 0.0), _status("n", 1, 0, 0.0, 0.0, 4, (3.0, 4.0)),
             _state("n", 1, 1, 1.0, 0.0), _status("n", 1, 1, 1.0, 0.0, 4, (3.0, 4.0), "arrived")]
    garbage = [Msg("n/world/robot/1/state", 2, 2, p) for _, p in garbage_for(RobotState, rng, 200)]
    garbage += [Msg("n/robot/1/status/0/0", 2, 2, p) for _, p in garbage_for(RobotStatus, rng, 200)]
    for i in range(0, len(garbage), 25):  # a few at a time: each decodable one may move the answer
        msgs = clean + garbage[i:i + 25]
        assert goal_distances(msgs) == with_decode(msgs)


def test_goal_distances_stop_at_damage_and_skip_robots_without_tasks() -> None:
    def damaged() -> Iterator[Msg]:
        yield _state("n", 1, 0, 0.0, 0.0)
        yield _status("n", 1, 0, 0.0, 0.0, 4, (3.0, 4.0))
        yield _state("n", 2, 0, 1.0, 1.0)  # robot 2 never has a task
        yield Msg("n/robot/1/status/0/0", 0, 0, b"\x00garbage")  # undecodable: skipped
        raise LogError("byte 99: truncated", file="run.mcap")
        yield _state("n", 1, 1, 3.0, 4.0)  # never reached

    got = goal_distances(damaged())
    assert got.final == {1: pytest.approx(5.0)}
    assert got.arrival == {}
    assert got.error is not None and "truncated" in got.error


# ----------------------------------------------------------------------------- rows and totals


def _summary(rng: np.random.Generator) -> dict[str, Any]:
    sim = float(rng.choice([15.0, 60.0, 300.0]))
    return {"sim_time_s": sim, "rtf": float(rng.uniform(1, 9)), "robots": 3, "mode": "lockstep",
            "collisions": {k: int(rng.integers(0, 3)) for k in COLLISION_KINDS},
            "min_inter_robot_distance_m": float(rng.uniform(0.3, 2.0)) if rng.random() > 0.1 else None,
            "min_obstacle_clearance_m": float(rng.uniform(0.05, 1.0)),
            "tasks": {"assigned": int(rng.integers(0, 30)), "completed": int(rng.integers(0, 20))},
            "cmd_bound_violations": int(rng.integers(0, 2)), "lost_processes": ["robot2"] if rng.random() < 0.2 else [],
            "late_commands": {"late": int(rng.integers(0, 50)), "of": 9000, "fraction": None}}


def test_trial_row_flattens_and_names_failures() -> None:
    s = {"sim_time_s": 300.0, "collisions": {"robot_robot": 1, "robot_obstacle": 2, "walker_into_stopped_robot": 4},
         "tasks": {"assigned": 12, "completed": 10, "failed": 1, "in_progress": 1,
                   "arrival_distance_m": {"max": 0.09, "p95": 0.08}},
         "min_inter_robot_distance_m": 0.6, "cmd_bound_violations": 0, "lost_processes": [],
         "late_commands": {"late": 4, "of": 9000, "fraction": 4 / 9000}}
    row = trial_row(7, summary=s, exit_code=0, wall_time_s=61.23456,
                    goals=GoalDistances(final={1: 0.2, 2: 3.5}, arrival={1: 0.04}))
    assert row["seed"] == 7 and row["dir"] == "trial_7" and row["error"] is None
    assert row["collisions_robot_caused"] == 3 and row["collisions"] == 7
    assert row["tasks_per_hour"] == pytest.approx(10 / 300 * 3600)
    assert (row["tasks_failed"], row["tasks_in_progress"]) == (1, 1)
    assert (row["task_arrival_distance_max_m"], row["task_arrival_distance_p95_m"]) == (0.09, 0.08)
    assert row["max_final_goal_distance_m"] == 3.5 and row["max_arrival_goal_distance_m"] == 0.04
    assert row["wall_time_s"] == pytest.approx(61.235) and row["late_commands"] == 4
    assert all(not isinstance(v, dict) for v in row.values())  # flat
    assert "code 3" in trial_row(1, summary=None, exit_code=3, wall_time_s=1.0)["error"]
    assert trial_row(1, summary={**s, "failed": "the world exited with code 1"}, exit_code=1,
                     wall_time_s=1.0)["error"] == "the world exited with code 1"
    assert trial_row(1, summary=s, exit_code=0, wall_time_s=1.0, error="timed out")["error"] == "timed out"
    empty = trial_row(2, summary=None, exit_code=None, wall_time_s=0.5, error="killed")
    assert empty["collisions"] is None and empty["tasks_per_hour"] is None


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 12))
def test_totals_match_a_recount_of_the_rows(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        kind = rng.integers(0, 4)
        if kind == 0:  # crashed before writing a summary
            rows.append(trial_row(i, summary=None, exit_code=2, wall_time_s=float(rng.uniform(1, 5))))
        else:
            s = _summary(rng)
            code = 1 if kind == 1 else 0
            if code:
                s["failed"] = "the world exited with code 1"
            g = GoalDistances(final={1: float(rng.uniform(0, 9))}) if rng.random() < 0.7 else None
            rows.append(trial_row(i, summary=s, exit_code=code, wall_time_s=float(rng.uniform(10, 90)), goals=g))
    t = totals(rows)
    failed = [r for r in rows if r["error"] is not None]
    ok = [r for r in rows if r["error"] is None]
    assert t["trials"] == n and t["trials_failed"] == len(failed) and t["trials_ok"] == len(ok)
    assert t["failed_seeds"] == [r["seed"] for r in failed]
    with_data = [r for r in rows if r["collisions"] is not None]
    for k in COLLISION_KINDS:
        assert t[f"collisions_{k}"] == sum(r[f"collisions_{k}"] for r in with_data)
    assert t["collisions_robot_caused"] == sum(r["collisions_robot_robot"] + r["collisions_robot_obstacle"]
                                               for r in with_data)
    assert t["collisions"] == sum(t[f"collisions_{k}"] for k in COLLISION_KINDS)
    for key in ("min_inter_robot_distance_m", "min_obstacle_clearance_m"):
        vals = [r[key] for r in rows if r[key] is not None]
        assert t[key] == (min(vals) if vals else None)
    assert t["late_commands"] == sum(r["late_commands"] for r in with_data)
    finals = [r["max_final_goal_distance_m"] for r in rows if r["max_final_goal_distance_m"] is not None]
    assert t["max_final_goal_distance_m"] == (max(finals) if finals else None)
    tph = [r["tasks_completed"] / r["sim_time_s"] * 3600 for r in ok]
    if tph:
        assert t["tasks_per_hour"]["mean"] == pytest.approx(sum(tph) / len(tph))
        assert t["tasks_per_hour"]["min"] == pytest.approx(min(tph))
        assert t["tasks_per_hour"]["max"] == pytest.approx(max(tph))
    else:
        assert t["tasks_per_hour"] == {"mean": None, "min": None, "max": None}
    assert t["total_wall_time_s"] == pytest.approx(sum(r["wall_time_s"] for r in rows), abs=1e-6)
    assert t["trials_with_lost_processes"] == sum(1 for r in rows if r["lost_processes"])


# ----------------------------------------------------------------------------- the runner, with a stand-in trial

FAKE_TRIAL = textwrap.dedent("""
    # A stand-in for `fleet up`: behaves as plan.json says for its seed, writes summary.json.
    import json, os, signal, sys, time
    seed, out = int(sys.argv[1]), sys.argv[2]
    plan = json.load(open(sys.argv[3])).get(str(seed), {})
    os.makedirs(out, exist_ok=True)
    start = time.time()
    with open(os.path.join(out, "times.json"), "w") as fh:
        json.dump({"start": start, "pid": os.getpid()}, fh)
    if plan.get("ignore_sigint"):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    print("fleet up: 0.0 / 10 s simulated", file=sys.stderr, flush=True)
    try:
        time.sleep(plan.get("sleep", 0.3))
    except KeyboardInterrupt:
        with open(os.path.join(out, "sigint.json"), "w") as fh:
            json.dump({"pid": os.getpid()}, fh)
        sys.exit(130)
    if plan.get("crash"):
        print("Traceback: boom", file=sys.stderr)
        sys.exit(3)
    s = {"sim_time_s": 10.0, "rtf": 5.0, "robots": 3, "mode": "lockstep", "min_inter_robot_distance_m": 1.0 + seed,
         "min_obstacle_clearance_m": 0.5, "collisions": {"robot_robot": 0, "robot_obstacle": seed % 2,
         "walker_into_stopped_robot": 1}, "tasks": {"assigned": 2, "completed": seed}, "cmd_bound_violations": 0,
         "lost_processes": []}
    json.dump(s, open(os.path.join(out, "summary.json"), "w"))
    with open(os.path.join(out, "times.json"), "w") as fh:
        json.dump({"start": start, "pid": os.getpid(), "end": time.time()}, fh)
""")


@pytest.fixture
def fake(tmp_path: Path) -> tuple[Path, Path]:
    script = tmp_path / "fake_trial.py"
    script.write_text(FAKE_TRIAL)
    return script, tmp_path / "plan.json"


def _command(script: Path, plan: Path):  # type: ignore[no-untyped-def]
    def command(opts: MonteCarloOptions, seed: int, namespace: str, out: Path) -> list[str]:
        return [sys.executable, str(script), str(seed), str(out), str(plan)]
    return command


class Quiet:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.max_running = 0

    def started(self, seed: int) -> None:
        self.lines.append(f"start {seed}")

    def progress(self, fraction_done: float, running: dict[int, float]) -> None:
        self.max_running = max(self.max_running, len(running))

    def finished(self, row: Any, done: int, total: int) -> None:
        self.lines.append(f"done {row['seed']}")

    def message(self, text: str) -> None:
        self.lines.append(text)

    def close(self) -> None:
        pass


def test_runner_keeps_going_after_a_crash_and_a_time_out(fake: tuple[Path, Path], tmp_path: Path) -> None:
    script, plan = fake
    plan.write_text(json.dumps({"1": {"crash": True}, "3": {"sleep": 30, "ignore_sigint": True}}))
    out = tmp_path / "mc"
    (out / "trial_1").mkdir(parents=True)
    (out / "trial_1" / "summary.json").write_text(json.dumps({"sim_time_s": 10.0}))  # an earlier run's
    rep = Quiet()
    import fleet.launch.montecarlo as mc

    old = mc.STOP_GRACE_S
    mc.STOP_GRACE_S = 0.5
    try:
        t0 = time.monotonic()
        result = run_montecarlo(MonteCarloOptions(out=out, seeds=(0, 1, 2, 3, 4), jobs=2, trial_timeout_s=3.0),
                                rep, command=_command(script, plan), poll_s=0.05)
        elapsed = time.monotonic() - t0
    finally:
        mc.STOP_GRACE_S = old
    assert elapsed < 20
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["trials"] == result["trials"] and not on_disk["interrupted"]
    rows = {r["seed"]: r for r in result["trials"]}
    assert [r["seed"] for r in result["trials"]] == [0, 1, 2, 3, 4]
    assert rows[1]["error"] is not None and "code 3" in rows[1]["error"] and "boom" in rows[1]["error"]
    assert rows[1]["sim_time_s"] is None  # the stale summary was not taken for this trial's
    assert rows[3]["error"] is not None and "timed out" in rows[3]["error"]
    assert rows[3]["exit_code"] is None  # killed
    assert all(rows[s]["error"] is None for s in (0, 2, 4))
    assert result["totals"]["failed_seeds"] == [1, 3]
    assert result["totals"]["collisions_robot_obstacle"] == 0 + 0 + 0  # seeds 0, 2, 4 are even
    assert result["totals"]["collisions_walker_into_stopped_robot"] == 3
    assert result["totals"]["min_inter_robot_distance_m"] == 1.0
    assert 1 <= rep.max_running <= 2
    for s in range(5):
        assert (out / f"trial_{s}" / "fleet_up.log").is_file()
    pid = json.loads((out / "trial_3" / "times.json").read_text())["pid"]
    assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()


@pytest.mark.parametrize("jobs", [1, 3])
def test_jobs_bound_the_trials_running_at_once(fake: tuple[Path, Path], tmp_path: Path, jobs: int) -> None:
    script, plan = fake
    plan.write_text(json.dumps({str(s): {"sleep": 0.5} for s in range(5)}))
    out = tmp_path / "mc"
    run_montecarlo(MonteCarloOptions(out=out, seeds=(4, 0, 1, 2, 3), jobs=jobs), Quiet(),
                   command=_command(script, plan), poll_s=0.02)
    # Oracle: the stand-ins' own start and end times; at no instant do more than `jobs` overlap.
    spans = [json.loads((out / f"trial_{s}" / "times.json").read_text()) for s in range(5)]
    events = sorted([(t["start"], 1) for t in spans] + [(t["end"], -1) for t in spans])
    level = peak = 0
    for _, step in events:
        level += step
        peak = max(peak, level)
    assert peak <= jobs
    if jobs > 1:
        assert peak >= 2  # they did run side by side
    data = json.loads((out / "summary.json").read_text())
    assert [r["seed"] for r in data["trials"]] == [4, 0, 1, 2, 3]  # the order asked for


DRIVER = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import fleet.launch.montecarlo as mc
    import signal
    mc.STOP_GRACE_S = 1.0
    script, plan, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    def on_term(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_term)
    if sys.argv[4:] == ["sigint"]:
        # As `fleet montecarlo` does: Ctrl-C handled explicitly, also when this process was
        # started with SIGINT ignored (pytest itself run in the background of a script).
        signal.signal(signal.SIGINT, on_term)
    def command(opts, seed, ns, tdir):
        return [sys.executable, script, str(seed), str(tdir), plan]
    try:
        mc.run_montecarlo(mc.MonteCarloOptions(out=out, seeds=(0, 1, 2, 3), jobs=2), mc.PlainReporter(sys.stderr),
                          command=command, poll_s=0.05)
    except KeyboardInterrupt:
        sys.exit(130)
""")


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("how", ["sigint", "sigterm_in_background"])
def test_ctrl_c_stops_the_trials_and_keeps_the_finished(fake: tuple[Path, Path], tmp_path: Path, how: str) -> None:
    """Ctrl-C, or SIGTERM to an experiment started as a background job (SIGINT ignored, which
    its children would inherit): the trials are stopped, the finished one is kept."""
    script, plan = fake
    # Seed 0 finishes at once; 1 and 2 sleep (2 even ignores SIGINT, so it must be killed); 3 never starts.
    plan.write_text(json.dumps({"0": {"sleep": 0.1}, "1": {"sleep": 60}, "2": {"sleep": 60, "ignore_sigint": True}}))
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    out = tmp_path / "mc"
    proc = subprocess.Popen([sys.executable, str(driver), str(script), str(plan), str(out), how], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True, cwd=REPO,
                            preexec_fn=_ignore_sigint if how != "sigint" else None)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                data = json.loads((out / "summary.json").read_text())
            except (OSError, ValueError):
                data = {"trials": []}
            if len(data["trials"]) == 1 and (out / "trial_2" / "times.json").is_file():
                break
            time.sleep(0.05)
        else:
            pytest.fail("the first trial never finished")
        time.sleep(0.3)  # let seed 2 install its SIGINT handler
        proc.send_signal(signal.SIGINT if how == "sigint" else signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err.decode()
    data = json.loads((out / "summary.json").read_text())
    assert data["interrupted"] is True
    assert [r["seed"] for r in data["trials"]] == [0]
    assert data["interrupted_seeds"] == [1, 2] and data["not_run_seeds"] == [3]
    assert data["totals"]["trials"] == 1
    for s in (1, 2):
        pid = json.loads((out / f"trial_{s}" / "times.json").read_text())["pid"]
        status = Path(f"/proc/{pid}/status")
        assert not status.exists() or "zombie" in status.read_text(), f"trial {s} still runs"
    assert not (out / "trial_3").exists()
    assert (out / "trial_1" / "sigint.json").is_file()  # stopped by SIGINT, not killed


# ----------------------------------------------------------------------------- a real experiment


@pytest.mark.process
@pytest.mark.timeout(300)
def test_two_real_trials(tmp_path: Path) -> None:
    out = tmp_path / "mc"
    proc = subprocess.run([sys.executable, "-m", "fleet.cli", "montecarlo", "--scenario", "default", "--trials", "2",
                           "--duration", "15", "--jobs", "2", "--out", str(out), "--no-progress"],
                          capture_output=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-3000:]
    data = json.loads((out / "summary.json").read_text())
    assert json.loads(proc.stdout) == data["totals"]
    rows = data["trials"]
    assert [r["seed"] for r in rows] == [0, 1]
    assert len({r["namespace"] for r in rows}) == 2 and all(r["namespace"].startswith("mc_") for r in rows)
    for r in rows:
        d = out / r["dir"]
        assert d.name == f"trial_{r['seed']}"
        for f in ("run.mcap", "summary.json", "fleet_up.log", "logs"):
            assert (d / f).exists(), f"{d / f} is missing"
        own = json.loads((d / "summary.json").read_text())
        assert own["seed"] == r["seed"]
        assert r["sim_time_s"] == pytest.approx(15.0)
        assert r["collisions"] == sum(own["collisions"].values())
        assert r["min_inter_robot_distance_m"] == own["min_inter_robot_distance_m"]
        assert r["tasks_completed"] == own["tasks"]["completed"]
        assert r["tasks_failed"] == own["tasks"]["failed"] and r["tasks_in_progress"] == own["tasks"]["in_progress"]
        assert r["task_arrival_distance_max_m"] == own["tasks"]["arrival_distance_m"]["max"]
        assert r["error"] is None and r["exit_code"] == 0
        assert r["max_final_goal_distance_m"] is not None and r["max_final_goal_distance_m"] >= 0
    t = data["totals"]
    assert t["trials"] == 2 and t["trials_failed"] == 0
    assert t["collisions_robot_caused"] == sum(r["collisions_robot_caused"] for r in rows) == 0
    assert t["min_inter_robot_distance_m"] == min(r["min_inter_robot_distance_m"] for r in rows)
    assert t["min_obstacle_clearance_m"] == min(r["min_obstacle_clearance_m"] for r in rows)
    assert t["tasks_completed"] == sum(r["tasks_completed"] for r in rows)
    assert t["tasks_failed"] == sum(r["tasks_failed"] for r in rows)
    arrivals = [r["task_arrival_distance_max_m"] for r in rows if r["task_arrival_distance_max_m"] is not None]
    assert t["task_arrival_distance_max_m"] == (max(arrivals) if arrivals else None)  # short trials: maybe none
    tph = [r["tasks_per_hour"] for r in rows]
    assert t["tasks_per_hour"]["mean"] == pytest.approx(sum(tph) / 2)
    assert t["total_wall_time_s"] == pytest.approx(sum(r["wall_time_s"] for r in rows), abs=1e-3)
