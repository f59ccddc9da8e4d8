"""``fleet montecarlo``: the paper's Monte Carlo experiment, many independent whole-fleet trials.

Each trial is one ``fleet up`` run as a subprocess with its own seed, namespace
(``mc_<runid>_<seed>``) and folder (``OUT/trial_<seed>``); ``--jobs`` of them run at a
time. When a trial ends, its ``summary.json`` is flattened into one row and the robots'
final distances to their goals are computed from its MCAP log; ``OUT/summary.json`` holds
the rows and their totals and is rewritten after every trial, so that an interrupted
experiment (Ctrl-C, SIGTERM) still leaves the summary of the trials that finished.

The pure part (:func:`parse_seeds`, :func:`goal_distances`, :func:`trial_row`,
:func:`totals`) opens no files and starts nothing; :func:`run_montecarlo` does the
processes and the files, and :func:`register` adds the command to the ``fleet`` app.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, UTC
from pathlib import Path
from typing import IO, Any, Protocol

from fleet.errors import ConfigError, DecodeError, LogError
from fleet.logs.reader import iter_messages, until_damage
from fleet.messages import (ANY, EVERY_STATUS, Clock, RobotState, RobotStatus, key_of, key_suffix, message_type_for_key,
                            state_positions)

#: Collision kinds a robot causes; a walker running into a robot that stands still is not one.
ROBOT_CAUSED = ("robot_robot", "robot_obstacle")
#: Every kind the summary reports (``fleet.logs.summary.COLLISION_KINDS``), so rows have fixed columns.
COLLISION_KINDS = ("robot_robot", "robot_obstacle", "walker_into_stopped_robot")
#: How long a trial gets to stop after SIGINT before its process group is killed (s).
STOP_GRACE_S = 15.0
_PROGRESS_LINE = re.compile(rb"fleet up: ([0-9.]+) / ([0-9.]+) s simulated")


# ============================================================================ pure core


def parse_seeds(text: str) -> tuple[int, ...]:
    """Seeds from ``"0,1,5-9"``: comma-separated non-negative integers and inclusive ranges
    ``a-b`` (a <= b), in the order given, duplicates dropped. Raises :class:`ConfigError`."""
    seeds: list[int] = []
    seen: set[int] = set()
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise ConfigError(f"not a seed list: {text!r} (use e.g. 0,1,5-9)", field="--seeds")
    for part in parts:
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if m is None:
            raise ConfigError(f"not a seed or a range a-b: {part!r}", field="--seeds")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise ConfigError(f"range {part!r} runs backwards", field="--seeds")
        if hi - lo > 1_000_000:
            raise ConfigError(f"range {part!r} is too long", field="--seeds")
        for s in range(lo, hi + 1):
            if s not in seen:
                seen.add(s)
                seeds.append(s)
    return tuple(seeds)


class LogMessageLike(Protocol):
    key: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


@dataclass
class GoalDistances:
    """Per robot: the distance (m) from its last recorded position to the goal of its last
    task (``final``), and the largest distance to the goal at the ticks it reported
    arriving (``arrival``); robots that never had a task are absent. ``error`` is the
    reason reading stopped early (a damaged log), else None."""

    final: dict[int, float] = field(default_factory=dict)
    arrival: dict[int, float] = field(default_factory=dict)
    error: str | None = None


def goal_distances(messages: Iterable[LogMessageLike]) -> GoalDistances:
    """Final and arrival goal distances from a run's messages (any namespace).

    The position is the world's ground truth (the clock's row of the robot) at its last
    tick; the goal is the one its last ``robot/N/status`` with a task (``task_id >= 0``)
    names. An arrival is a status with ``phase == "arrived"``; its distance uses the state
    of the same tick when recorded, else the status's own position. A log that ends in
    damage gives the distances up to the damage, with ``error`` set.
    """

    last_state: dict[int, tuple[int, float, float]] = {}  # robot -> (tick, x, y)
    state_at: dict[tuple[int, int], tuple[float, float]] = {}
    goal: dict[int, tuple[int, float, float]] = {}  # robot -> (tick, gx, gy)
    arrivals: list[tuple[int, int, float, float, float, float]] = []  # robot, tick, x, y, gx, gy
    out = GoalDistances()
    damage: list[LogError] = []
    kinds: dict[str, type | None] = {}  # key -> Clock, RobotState, RobotStatus or None, worked out once per key
    for m in until_damage(messages, damage):
        cls = kinds.get(m.key, _UNSEEN)
        if cls is _UNSEEN:
            cls = kinds[m.key] = _goal_kind(m.key)
        if cls is None:
            continue
        # decode_fields: decode's checks, only the fields used (a rejected payload is skipped as before)
        if cls is Clock or cls is RobotState:
            try:
                if cls is Clock:  # the robots' states are rows of the clock
                    tick, rows, ids = Clock.decode_fields(m.payload, ("tick", "states", "state_info"))
                    found = [(rid, tick, x, y) for rid, x, y in state_positions(rows, ids)]
                else:  # a log recorded before that
                    found = [RobotState.decode_fields(m.payload, ("robot_id", "tick", "x", "y"))]
            except DecodeError:
                continue
            for rid, tick, x, y in found:
                state_at[(rid, tick)] = (x, y)
                if rid not in last_state or tick >= last_state[rid][0]:
                    last_state[rid] = (tick, x, y)
        else:
            try:
                rid, tick, task_id, (gx, gy), phase, sx, sy = RobotStatus.decode_fields(
                    m.payload, ("robot_id", "tick", "task_id", "goal", "phase", "x", "y"))
            except DecodeError:
                continue
            if task_id < 0:
                continue
            gx, gy = float(gx), float(gy)
            if rid not in goal or tick >= goal[rid][0]:
                goal[rid] = (tick, gx, gy)
            if phase == "arrived":
                arrivals.append((rid, tick, sx, sy, gx, gy))
    if damage:
        out.error = damage[0].one_line()
    for rid, (_, gx, gy) in goal.items():
        if rid in last_state:
            _, x, y = last_state[rid]
            out.final[rid] = math.hypot(x - gx, y - gy)
    for rid, tick, sx, sy, gx, gy in arrivals:
        x, y = state_at.get((rid, tick), (sx, sy))
        out.arrival[rid] = max(out.arrival.get(rid, 0.0), math.hypot(x - gx, y - gy))
    return out


_UNSEEN = object()


def _goal_kind(key: str) -> type | None:
    """The type :func:`goal_distances` reads a message on ``key`` as: the world's robot states
    (the clock, or the states of their own in older logs) and the robots' statuses, under any
    namespace; None for every other key."""
    suffix = key_suffix(key)
    kind = message_type_for_key(suffix) if suffix is not None else None
    return kind if kind in (Clock, RobotState, RobotStatus) else None


def _num(value: Any) -> float | int | None:
    """A finite number, or None (bools and NaN are not numbers here)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return value if math.isfinite(value) else None


def trial_row(seed: int, *, summary: Mapping[str, Any] | None, exit_code: int | None, wall_time_s: float,
              error: str | None = None, goals: GoalDistances | None = None, directory: str | None = None,
              namespace: str | None = None) -> dict[str, Any]:
    """One flat row of the experiment's table for the trial of ``seed``.

    ``summary`` is the trial's ``summary.json`` (None when it wrote none), ``exit_code``
    that of ``fleet up`` (None when it was killed), ``wall_time_s`` the trial's wall time
    from start to exit (s). The row's ``error`` is ``error`` if given, else the reason
    the trial counts as failed (a non-zero exit, no summary, the summary's ``failed``),
    else None. Missing values are None.
    """
    s: Mapping[str, Any] = summary or {}
    collisions = s.get("collisions") if isinstance(s.get("collisions"), Mapping) else None
    tasks = s.get("tasks") if isinstance(s.get("tasks"), Mapping) else {}
    sim = _num(s.get("sim_time_s"))
    completed = _num(tasks.get("completed"))
    if error is None:
        if summary is None:
            error = f"no summary.json (fleet up exited with code {exit_code})"
        elif exit_code != 0:
            error = str(s.get("failed") or f"fleet up exited with code {exit_code}")
        elif s.get("failed"):
            error = str(s["failed"])
    row: dict[str, Any] = {
        "seed": seed,
        "dir": directory if directory is not None else f"trial_{seed}",
        "namespace": namespace,
        "exit_code": exit_code,
        "error": error,
        "wall_time_s": round(float(wall_time_s), 3),
        "sim_time_s": sim,
        "rtf": _num(s.get("rtf")),
        "robots": _num(s.get("robots")),
        "mode": s.get("mode"),
    }
    kinds = list(COLLISION_KINDS) + sorted(set(collisions or {}) - set(COLLISION_KINDS))
    for kind in kinds:
        row[f"collisions_{kind}"] = int(collisions.get(kind, 0)) if collisions is not None else None
    row["collisions_robot_caused"] = (sum(int(collisions.get(k, 0)) for k in ROBOT_CAUSED)
                                      if collisions is not None else None)
    row["collisions"] = sum(int(v) for v in collisions.values()) if collisions is not None else None
    row["min_inter_robot_distance_m"] = _num(s.get("min_inter_robot_distance_m"))
    row["min_obstacle_clearance_m"] = _num(s.get("min_obstacle_clearance_m"))
    row["tasks_assigned"] = _num(tasks.get("assigned"))
    row["tasks_completed"] = completed
    row["tasks_failed"] = _num(tasks.get("failed"))
    row["tasks_in_progress"] = _num(tasks.get("in_progress"))
    arrival = tasks.get("arrival_distance_m") if isinstance(tasks.get("arrival_distance_m"), Mapping) else {}
    row["task_arrival_distance_max_m"] = _num(arrival.get("max"))
    row["task_arrival_distance_p95_m"] = _num(arrival.get("p95"))
    row["tasks_per_hour"] = completed / sim * 3600.0 if completed is not None and sim else None
    row["cmd_bound_violations"] = _num(s.get("cmd_bound_violations"))
    late = s.get("late_commands") if isinstance(s.get("late_commands"), Mapping) else {}
    row["late_commands"] = _num(late.get("late"))
    row["max_final_goal_distance_m"] = max(goals.final.values()) if goals is not None and goals.final else None
    row["max_arrival_goal_distance_m"] = max(goals.arrival.values()) if goals is not None and goals.arrival else None
    if goals is not None and goals.error:
        row["goal_distance_error"] = goals.error
    row["lost_processes"] = list(s.get("lost_processes") or [])
    if s.get("log_error"):
        row["log_error"] = s["log_error"]
    return row


def _values(rows: Sequence[Mapping[str, Any]], key: str) -> list[float]:
    return [v for v in (_num(r.get(key)) for r in rows) if v is not None]


def totals(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Totals over the rows of :func:`trial_row`.

    Safety figures (collision sums, minimum distances, bound violations, goal distances)
    take every row that has the value, failed trials included: a collision that happened
    in a trial that later crashed still happened. Throughput (tasks per hour) takes the
    trials that did not fail only. Wall time is the sum over trials (s).
    """
    ok = [r for r in rows if r.get("error") is None]
    seen = {k[len("collisions_"):] for r in rows for k in r if k.startswith("collisions_")} - {"robot_caused"}
    kinds = list(COLLISION_KINDS) + sorted(seen - set(COLLISION_KINDS))

    def total(key: str) -> int:
        return int(sum(_values(rows, key)))

    tph = _values(ok, "tasks_per_hour")
    out: dict[str, Any] = {
        "trials": len(rows),
        "trials_ok": len(ok),
        "trials_failed": len(rows) - len(ok),
        "failed_seeds": [r["seed"] for r in rows if r.get("error") is not None],
        "trials_with_lost_processes": sum(1 for r in rows if r.get("lost_processes")),
    }
    for kind in kinds:
        out[f"collisions_{kind}"] = total(f"collisions_{kind}")
    out["collisions_robot_caused"] = total("collisions_robot_caused")
    out["collisions"] = total("collisions")
    for key in ("min_inter_robot_distance_m", "min_obstacle_clearance_m"):
        vals = _values(rows, key)
        out[key] = min(vals) if vals else None
    out["tasks_assigned"] = total("tasks_assigned")
    out["tasks_completed"] = total("tasks_completed")
    out["tasks_failed"] = total("tasks_failed")
    out["tasks_in_progress"] = total("tasks_in_progress")
    # The worst trial's figure: every completion of every trial lies within the max.
    for key in ("task_arrival_distance_max_m", "task_arrival_distance_p95_m"):
        vals = _values(rows, key)
        out[key] = max(vals) if vals else None
    out["tasks_per_hour"] = {"mean": sum(tph) / len(tph) if tph else None, "min": min(tph) if tph else None,
                             "max": max(tph) if tph else None}
    out["cmd_bound_violations"] = total("cmd_bound_violations")
    out["late_commands"] = total("late_commands")
    for key in ("max_final_goal_distance_m", "max_arrival_goal_distance_m"):
        vals = _values(rows, key)
        out[key] = max(vals) if vals else None
    out["sim_time_s"] = sum(_values(rows, "sim_time_s"))
    out["total_wall_time_s"] = round(sum(_values(rows, "wall_time_s")), 3)
    return out


# ============================================================================ running trials


@dataclass(frozen=True)
class MonteCarloOptions:
    """What ``fleet montecarlo`` was asked to do."""

    out: Path
    seeds: tuple[int, ...]
    scenario: str = "paper"
    duration_s: float = 300.0
    jobs: int = 2
    robots: int | None = None
    config: Path | None = None
    sets: tuple[str, ...] = ()
    realtime: bool = False
    log_level: str = "warning"
    #: Wall seconds a trial may take before it is stopped and counted failed; None: 120 + 10 x duration.
    trial_timeout_s: float | None = None
    run_id: str | None = None

    def timeout_s(self) -> float:
        return self.trial_timeout_s if self.trial_timeout_s is not None else 120.0 + 10.0 * self.duration_s


def trial_command(opts: MonteCarloOptions, seed: int, namespace: str, out: Path) -> list[str]:
    """The ``fleet up`` command line of one trial."""
    cmd = [sys.executable, "-m", "fleet.cli", "up", "--scenario", opts.scenario, "--seed", str(seed),
           "--duration", repr(float(opts.duration_s)), "--out", str(out), "--namespace", namespace, "--no-progress",
           "--log-level", opts.log_level, "--realtime" if opts.realtime else "--lockstep",
           "--design-cache", str(out.parent / "design_cache")]
    if opts.robots is not None:
        cmd += ["--robots", str(opts.robots)]
    if opts.config is not None:
        cmd += ["--config", str(opts.config)]
    for s in opts.sets:
        cmd += ["--set", s]
    return cmd


class Reporter(Protocol):
    """Where progress goes: a rich bar or plain lines."""

    def started(self, seed: int) -> None: ...

    def progress(self, fraction_done: float, running: dict[int, float]) -> None: ...

    def finished(self, row: Mapping[str, Any], done: int, total: int) -> None: ...

    def message(self, text: str) -> None: ...

    def close(self) -> None: ...


class PlainReporter:
    """One line per started and finished trial (for logs and pipes)."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def started(self, seed: int) -> None:
        self.message(f"trial {seed}: started")

    def progress(self, fraction_done: float, running: dict[int, float]) -> None:
        pass

    def finished(self, row: Mapping[str, Any], done: int, total: int) -> None:
        self.message(f"trial {row['seed']}: {_describe(row)} ({done}/{total} done)")

    def message(self, text: str) -> None:
        print(f"fleet montecarlo: {text}", file=self.stream, flush=True)

    def close(self) -> None:
        pass


class RichReporter:
    """A rich progress bar over the trials (running trials count by simulated time)."""

    def __init__(self, total: int, stream: IO[str]) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.console = Console(file=stream)
        self.bar = Progress(TextColumn("[bold]montecarlo"), BarColumn(), TextColumn("{task.fields[done]}/{task.total:.0f}"),
                            TextColumn("{task.fields[running]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                            console=self.console)
        self.total = total
        self.done = 0
        self.task = self.bar.add_task("trials", total=total, done=0, running="")
        self.bar.start()

    def started(self, seed: int) -> None:
        pass

    def progress(self, fraction_done: float, running: dict[int, float]) -> None:
        text = " ".join(f"#{s}:{f * 100:.0f}%" for s, f in sorted(running.items()))
        self.bar.update(self.task, completed=fraction_done, done=self.done, running=text)

    def finished(self, row: Mapping[str, Any], done: int, total: int) -> None:
        self.done = done
        self.bar.console.print(f"trial {row['seed']}: {_describe(row)}")
        self.bar.update(self.task, done=done)

    def message(self, text: str) -> None:
        self.bar.console.print(text)

    def close(self) -> None:
        self.bar.update(self.task, completed=self.done, done=self.done, running="")
        self.bar.stop()


def _describe(row: Mapping[str, Any]) -> str:
    if row.get("error") is not None and row.get("collisions") is None:
        return f"FAILED: {row['error']}"
    dmin = row.get("min_inter_robot_distance_m")
    text = (f"{row.get('collisions')} collisions ({row.get('collisions_robot_caused')} robot-caused), "
            f"min distance {dmin:.3f} m, " if dmin is not None else f"{row.get('collisions')} collisions, ")
    text += (f"{row.get('tasks_completed')} tasks done, {row.get('tasks_failed')} failed, "
             f"{row['wall_time_s']:.0f} s wall")
    if row.get("error") is not None:
        text += f"; FAILED: {row['error']}"
    return text


@dataclass
class _Running:
    seed: int
    proc: subprocess.Popen[bytes]
    out: Path
    log_path: Path
    namespace: str
    t0: float
    deadline: float
    timed_out: bool = False


def _tail(path: Path, n: int = 4) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 4000))
            lines = fh.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(line.strip() for line in lines[-n:])


def _sim_fraction(path: Path) -> float:
    """How far a trial is, from the last progress line ``fleet up`` wrote to its log (0..1)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - 2000))
            found = _PROGRESS_LINE.findall(fh.read())
    except OSError:
        return 0.0
    if not found:
        return 0.0
    done, total = (float(x) for x in found[-1])
    return min(1.0, done / total) if total > 0 else 0.0


def _trial_preexec(libc: Any) -> Callable[[], None]:
    """What the trial runs before exec: get SIGTERM if ``fleet montecarlo`` dies, so a killed
    experiment leaves nothing running; and take SIGINT again even when this process was
    started with it ignored (a background job), since SIGINT is how a trial is stopped.
    ``libc`` is loaded in the parent: nothing is imported or loaded between fork and exec."""

    def preexec() -> None:
        if libc is not None:
            libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    return preexec


def _libc() -> Any:
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6", use_errno=True)
    except OSError:
        return None


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # the trial runs in its own session: its group id is its pid
    except (ProcessLookupError, PermissionError):
        pass


def _write_json(path: Path, data: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def _analyse(r: _Running, exit_code: int | None, wall: float, error: str | None) -> dict[str, Any]:
    """The row of a trial that has ended: its summary and the goal distances from its log."""
    summary: dict[str, Any] | None = None
    spath = r.out / "summary.json"
    if spath.is_file():
        try:
            loaded = json.loads(spath.read_text())
            summary = loaded if isinstance(loaded, dict) else None
        except (OSError, ValueError) as exc:
            error = error or f"unreadable summary.json: {exc}"
    goals = None
    mcap = r.out / "run.mcap"
    if summary is not None and mcap.is_file():
        try:
            topics = [f"*/{key_of(Clock)}", f"*/{key_of(RobotState, id=ANY)}", f"*/{EVERY_STATUS}"]
            goals = goal_distances(iter_messages(str(mcap), topics=topics))
        except LogError as exc:  # cannot even open it
            goals = GoalDistances(error=exc.one_line())
    if error is None and summary is None and exit_code != 0:
        tail = _tail(r.log_path)
        error = f"fleet up exited with code {exit_code}" + (f": {tail}" if tail else "")
    return trial_row(r.seed, summary=summary, exit_code=exit_code, wall_time_s=wall, error=error, goals=goals,
                     directory=r.out.name, namespace=r.namespace)


def run_montecarlo(opts: MonteCarloOptions, reporter: Reporter | None = None,
                   command: Callable[[MonteCarloOptions, int, str, Path], list[str]] = trial_command,
                   poll_s: float = 0.2) -> dict[str, Any]:
    """Run the trials, ``opts.jobs`` at a time, and return (and write) ``OUT/summary.json``.

    ``command(opts, seed, namespace, out)`` gives a trial's command line (``fleet up`` by
    default; tests pass a stand-in). A KeyboardInterrupt (Ctrl-C, or SIGTERM turned into
    one by the CLI) stops the running trials (SIGINT to each trial's process group, then
    SIGKILL after :data:`STOP_GRACE_S`), writes the summary of the finished trials with
    ``interrupted`` set, and is raised again.
    """
    if opts.jobs < 1:
        raise ConfigError(f"must be at least 1, got {opts.jobs}", field="--jobs")
    if not opts.seeds:
        raise ConfigError("no trials to run", field="--trials")
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    reporter = reporter or PlainReporter(sys.stderr)
    run_id = opts.run_id or uuid.uuid4().hex[:6]
    t_start = time.monotonic()
    experiment = {
        "scenario": opts.scenario, "robots": opts.robots, "duration_s": opts.duration_s, "jobs": opts.jobs,
        "seeds": list(opts.seeds), "mode": "realtime" if opts.realtime else "lockstep", "sets": list(opts.sets),
        "config": str(opts.config) if opts.config is not None else None, "run_id": run_id,
        "trial_timeout_s": opts.timeout_s(), "started": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    rows: dict[int, dict[str, Any]] = {}
    pending = list(opts.seeds)
    running: dict[int, _Running] = {}
    interrupted: list[int] = []
    state = {"interrupted": False}
    preexec = _trial_preexec(_libc())

    def write() -> dict[str, Any]:
        ordered = [rows[s] for s in opts.seeds if s in rows]
        data = {"experiment": {**experiment, "elapsed_wall_time_s": round(time.monotonic() - t_start, 3)},
                "totals": totals(ordered), "trials": ordered, "interrupted": state["interrupted"],
                "interrupted_seeds": sorted(interrupted), "not_run_seeds": [s for s in opts.seeds if s not in rows
                                                                            and s not in interrupted]}
        _write_json(out / "summary.json", data)
        return data

    def start(seed: int) -> None:
        tdir = out / f"trial_{seed}"
        tdir.mkdir(parents=True, exist_ok=True)
        for stale in ("summary.json", "run.mcap"):
            # A rerun into the same folder: never read an earlier run's results as this trial's.
            (tdir / stale).unlink(missing_ok=True)
        log_path = tdir / "fleet_up.log"
        namespace = f"mc_{run_id}_{seed}"
        with open(log_path, "wb") as fh:
            proc = subprocess.Popen(command(opts, seed, namespace, tdir), stdin=subprocess.DEVNULL, stdout=fh,
                                    stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=preexec,
                                    env=dict(os.environ, PYTHONUNBUFFERED="1"))
        now = time.monotonic()
        running[seed] = _Running(seed, proc, tdir, log_path, namespace, now, now + opts.timeout_s())
        reporter.started(seed)

    def stop_all() -> None:
        for r in running.values():
            _signal_group(r.proc, signal.SIGINT)
        deadline = time.monotonic() + STOP_GRACE_S
        try:
            for r in running.values():
                try:
                    r.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        except KeyboardInterrupt:
            pass  # a second Ctrl-C: no more waiting
        for r in running.values():
            if r.proc.poll() is None:
                _signal_group(r.proc, signal.SIGKILL)
            r.proc.wait()

    write()
    try:
        while pending or running:
            while pending and len(running) < opts.jobs:
                start(pending.pop(0))
            ended: list[_Running] = []
            for r in list(running.values()):
                if r.proc.poll() is not None:
                    ended.append(running.pop(r.seed))
                elif time.monotonic() > r.deadline and not r.timed_out:
                    r.timed_out = True
                    reporter.message(f"trial {r.seed}: no end after {opts.timeout_s():.0f} s wall; stopping it")
                    _signal_group(r.proc, signal.SIGINT)
                    r.deadline = time.monotonic() + STOP_GRACE_S
                elif r.timed_out and time.monotonic() > r.deadline:
                    _signal_group(r.proc, signal.SIGKILL)
            # Start the next trials before reading the finished ones' logs, so no core idles.
            while pending and len(running) < opts.jobs:
                start(pending.pop(0))
            for r in ended:
                wall = time.monotonic() - r.t0
                code = r.proc.returncode
                error = f"timed out after {opts.timeout_s():.0f} s wall" if r.timed_out else None
                rows[r.seed] = _analyse(r, code if code is not None and code >= 0 else None, wall, error)
                write()
                reporter.finished(rows[r.seed], len(rows), len(opts.seeds))
            if not ended:
                done = len(rows) + sum(_sim_fraction(r.log_path) for r in running.values())
                reporter.progress(done, {s: _sim_fraction(r.log_path) for s, r in running.items()})
                time.sleep(poll_s)
    except KeyboardInterrupt:
        state["interrupted"] = True
        interrupted.extend(running)
        reporter.message(f"interrupted: stopping trials {', '.join(map(str, sorted(running))) or '(none)'}")
        stop_all()
        running.clear()
        write()
        reporter.close()
        raise
    except BaseException:
        stop_all()
        running.clear()
        write()
        reporter.close()
        raise
    reporter.close()
    return write()


__all__ = ["GoalDistances", "MonteCarloOptions", "PlainReporter", "RichReporter", "goal_distances", "parse_seeds",
           "run_montecarlo", "totals", "trial_command", "trial_row"]
