"""The run summary, computed from the recorded messages only (so ``fleet report`` on the MCAP
gives the same numbers as the run printed). Pure: messages in, a JSON-ready dict out.

Conventions (also in ``docs/scheduler.md``, "The run summary"):

* ``sim_time_s`` = (last Clock tick + 1) * dt: the world steps every tick whose clock it
  published, so a run of ticks 0..N-1 covers N * dt simulated seconds;
* ``wall_time_s`` = span of the recorder's receive times over every message;
* ``min_inter_robot_distance_m`` is centre to centre, over every tick with two or more
  robot states, pairwise;
* ``min_obstacle_clearance_m``: per robot state, the distance from the robot's centre to
  the nearest obstacle minus the footprint radius (negative: overlap). Obstacles are the
  prior map's occupied cells (as squares of side R; unknown cells too unless told otherwise)
  and the ground-truth extra obstacles present at that tick (``world/obstacles``: axis-aligned
  boxes, disks, walkers);
* ``messages_logged`` counts every message except the ``stats/*`` ones; ``messages_published``
  sums, over the last ProcessStats of each process instance (its final one when there is
  one), the published counts of every key except ``stats/*``. The two agree when nothing was
  lost. A process is the key its stats arrive on (``stats/world``), never the ``process``
  field inside the message; a restarted process (its sequence numbers or counts start over,
  or stats follow its final ones) adds its counts to the earlier instance's;
* tasks (``docs/scheduler.md``, "Task outcomes"): a task is a ``scheduler/task/N`` message of
  the scheduler to robot N. It is ``completed`` when robot N reported it ``arrived`` on its own
  key and the world's RobotState of that tick puts the robot's centre within
  ``tasks.arrival_tolerance_m`` of the zone's position; ``missed`` when it reported arrived but
  was farther; ``unreachable`` when it reported so; ``abandoned`` when it got a later task
  first; else ``in_progress``. failed = missed + unreachable. A report is a status or a
  Report (``robot/N/report``, the scheduler's copy). Reports of tasks the scheduler did not
  issue to that robot count for nothing (``tasks.unissued_reports``);
* ``late_commands``: a robot's tick k is late when the world stepped k without the robot's
  command of tick k (the clock of k + 1 does not name it in ``robots``: in realtime its
  command came after the tick's wall-clock end, and the world held the last one; in
  lockstep the world gave up waiting for it). Counted over the ticks k with the robot's
  state and the clock of k + 1, per robot in ``per_robot.late_commands``. A realtime run
  with more than 1 % late was not a real-time fleet: the machine did not keep up.
* ``map_lag``: how soon a robot's replica holds the merge of its own rays, from the robots'
  stats (``ProcessStats.map_lag_s``): per scan, the wall time from the scan reaching the
  robot to the first ``map/delta`` naming its batch reaching it, each on the robot's own
  clock; ``scans`` counted, ``p50_ms``, ``p99_ms``, ``max_ms``, and ``missed``, the scans
  whose rays no delta named within ``robot_agent.node.MAP_LAG_GIVE_UP_S``. The recorder's
  receipt times are no measure of this: it stamps a message when it writes it, up to its
  batch time later.
"""

from __future__ import annotations

import bisect
import json
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy import ndimage

from fleet.config import FleetConfig, from_dict, load_config
from fleet.errors import ConfigError, DecodeError, LogError
from fleet.logs.reader import until_damage
from fleet.messages import (is_stats_key, state_positions, Clock, Collision, Command, Message, Obstacles, ProcessStats, Report, RobotState,
                            RobotStatus, Task, key_suffix, message_type_for_key)

COLLISION_KINDS = ("robot_robot", "robot_obstacle", "walker_into_stopped_robot")
#: Input bounds are checked with this slack (floating-point noise of the controller).
BOUND_TOL = 1e-9
_HALF_DIAG = math.sqrt(0.5)


class LogMessageLike(Protocol):
    key: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


class OccupancyLike(Protocol):
    data: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]


#: The message types the summary decodes; everything else is only counted.
_NEEDED: tuple[type[Message], ...] = (Clock, RobotState, Collision, Obstacles, Task, RobotStatus, Report, Command,
                                      ProcessStats)
#: The fields the summary reads of each type it decodes with ``decode_fields``.
_STATE_FIELDS = ("tick", "robot_id", "x", "y")
_COMMAND_FIELDS = ("v", "w")
_STATUS_FIELDS = ("phase", "task_id", "robot_id", "tick", "arrival_distance_m")
_CLOCK_FIELDS = ("tick", "dt_s", "lockstep", "robots", "states", "state_info")
_COLLISION_FIELDS = ("kind", "robot_id")
_TASK_FIELDS = ("task_id", "robot_id", "tick", "zone", "goal")
#: The phases of a status that end a task.
_DONE_PHASES = ("arrived", "unreachable")

#: Which figure comes from where (written into the summary as ``sources``).
SOURCES: dict[str, list[str]] = {
    "ground_truth": [
        "collisions", "min_inter_robot_distance_m", "min_obstacle_clearance_m", "per_robot.distance_m",
        "per_robot.collisions", "sim_time_s", "tasks.arrival_distance_m", "task_log.arrival_distance_m",
        "tasks.completed (an arrival the world's RobotState confirms within tasks.arrival_tolerance_m)",
        "tasks.failed (missed: an arrival the world's RobotState refutes)",
    ],
    "robot_reports": [
        "tasks.failed (unreachable: the robot's report)", "task_log.reported_distance_m",
        "task_log.arrived_s (the tick of the robot's report)", "cmd_bound_violations (the robots' commands)",
    ],
    "scheduler": ["tasks.assigned", "tasks.in_progress", "tasks.abandoned", "task_log.assigned_s"],
    "process_stats": ["messages_published", "published_by_process",
                      "map_lag (each robot's own wall clock: its scan's receipt to the merged delta's)"],
    "recorder": ["messages_logged", "wall_time_s"],
    "world": ["late_commands (the clock's robots: whose command of the last tick the world stepped with)"],
}


def summarize(messages: Iterable[LogMessageLike], meta: Mapping[str, Any], occupancy: OccupancyLike | None = None,
              *, unknown_is_obstacle: bool | None = None) -> dict[str, Any]:
    """The run's summary from its recorded ``messages`` and ``meta``.

    ``meta`` is the log's metadata: either :func:`fleet.logs.reader.read_metadata`'s dict of
    records or its ``"fleet"`` record (strings: ``config`` and ``scenario`` TOML, ``seed``,
    optionally ``mode`` and ``namespace``), or the same keys with parsed values (``config``
    may be a dict). ``occupancy`` (the prior map, a :class:`fleet.mapio.OccupancyMap`) adds the map's
    obstacle cells to the clearance; ``unknown_is_obstacle`` defaults to the scenario's
    ``map.unknown_is_open`` negated (unknown cells are solid in the world by default).
    """
    info = _meta(meta)
    cfg = info["config"]
    v_max, w_max, footprint = cfg.robot.v_max_mps, cfg.robot.w_max_radps, cfg.robot.footprint_radius_m
    if unknown_is_obstacle is None:
        unknown_is_obstacle = not info["unknown_is_open"]

    route: dict[str, tuple[bool, type[Message] | None]] = {}  # key -> (counted as logged, type to decode)
    logged = 0
    undecodable = 0
    t_min: int | None = None
    t_max: int | None = None
    last_clock: tuple[int, float, bool] | None = None  # tick, dt_s, lockstep
    # (tick, receipt ns) of the first clock after the start barrier and of the latest: in
    # realtime the barrier's ticks wait for every robot, so they are not real time.
    pace_first: tuple[int, int] | None = None
    pace_last: tuple[int, int] | None = None
    pace_from = cfg.world.start_barrier_ticks
    stepped_with: dict[int, tuple[int, ...]] = {}  # tick k + 1 -> the robots whose command of k the world used
    collisions: dict[str, int] = {k: 0 for k in COLLISION_KINDS}
    robot_collisions: dict[int, int] = {}
    states: dict[int, dict[int, tuple[float, float]]] = {}  # tick -> robot -> (x, y)
    obstacles: dict[int, Obstacles] = {}
    ledger = _TaskLedger()
    violations = 0
    stats = _StatsByKey()
    # A log cut short (recorder killed): summarize what was read, and say so.
    damage: list[LogError] = []
    for m in until_damage(messages, damage):
        t = m.log_time_ns
        if t_min is None or t_max is None:
            t_min = t_max = t
        elif t < t_min:
            t_min = t
        elif t > t_max:
            t_max = t
        # What a key means is worked out once per key: there are a few dozen keys and
        # tens of thousands of messages.
        kind = route.get(m.key)
        if kind is None:
            kind = route[m.key] = _route(m.key, info["namespace"])
        counted, cls, key_id = kind
        if counted:
            logged += 1
        if cls is None:
            continue
        # The frequent types give only the fields used (decode_fields: decode's checks, no
        # message object); a payload they refuse counts as undecodable, as one decode refuses.
        try:
            if cls is RobotState:
                tick, rid, x, y = RobotState.decode_fields(m.payload, _STATE_FIELDS)
                states.setdefault(tick, {})[rid] = (x, y)
            elif cls is Command:
                v, w = Command.decode_fields(m.payload, _COMMAND_FIELDS)
                if abs(v) > v_max + BOUND_TOL or abs(w) > w_max + BOUND_TOL:
                    violations += 1
            elif cls is RobotStatus or cls is Report:
                # A Report is the status the scheduler acts on: a claim made only there (its
                # status lost, or never sent by a forger) is still a claim.
                phase, task_id, rid, tick, reported = cls.decode_fields(m.payload, _STATUS_FIELDS)
                if phase in _DONE_PHASES and task_id >= 0:
                    ledger.report(key_id, rid, task_id, phase, tick, reported)
            elif cls is Clock:
                tick, dt_s, lockstep, clock_robots, rows, ids = Clock.decode_fields(m.payload, _CLOCK_FIELDS)
                if ids:  # the robots' states
                    per_tick = states.setdefault(tick, {})
                    for rid, x, y in state_positions(rows, ids):
                        per_tick[rid] = (x, y)
                stepped_with[tick] = clock_robots
                if last_clock is None or tick >= last_clock[0]:
                    last_clock = (tick, dt_s, lockstep)
                    if tick >= pace_from:
                        pace_last = (tick, m.log_time_ns)
                        pace_first = pace_first or pace_last
            elif cls is Collision:
                kind_name, rid = Collision.decode_fields(m.payload, _COLLISION_FIELDS)
                collisions[kind_name] = collisions.get(kind_name, 0) + 1
                robot_collisions[rid] = robot_collisions.get(rid, 0) + 1
            elif cls is Task:
                task_id, rid, tick, zone, goal = Task.decode_fields(m.payload, _TASK_FIELDS)
                ledger.issue(key_id, rid, task_id, tick, zone, (float(goal[0]), float(goal[1])))
            elif cls is Obstacles:  # rare, and the clearance wants its arrays
                obs = Obstacles.decode(m.payload)
                obstacles[obs.tick] = obs
            elif cls is ProcessStats:  # rare
                stats.add(_key_name(m.key, info["namespace"]), ProcessStats.decode(m.payload))
        except DecodeError:
            undecodable += 1

    by_process = stats.published()
    published = sum(by_process.values())
    sim_time = (last_clock[0] + 1) * last_clock[1] if last_clock is not None else 0.0
    wall_time = (t_max - t_min) / 1e9 if t_min is not None and t_max is not None else 0.0
    robot_ids = sorted({rid for per_tick in states.values() for rid in per_tick})
    mode = info["mode"] or (("lockstep" if last_clock[2] else "realtime") if last_clock is not None else None)
    clearance = _Clearance(occupancy, bool(unknown_is_obstacle)) if occupancy is not None else None

    min_pair = _min_pair_distance(states)
    min_clear: float | None = None
    travelled = {rid: 0.0 for rid in robot_ids}
    last_xy: dict[int, tuple[float, float]] = {}
    obstacle_ticks = sorted(obstacles)
    shapes_of: dict[int, list[_Shape]] = {}  # obstacle tick -> its present shapes, as plain floats
    # In tick order: the distances add up in that order, and the clearance's bound is the
    # minimum so far. Plain floats throughout: numpy scalars cost more and give the same values.
    for tick in sorted(states):
        per = states[tick]
        i = bisect.bisect_right(obstacle_ticks, tick) - 1
        shapes: list[_Shape] | None = None
        if i >= 0:
            shapes = shapes_of.get(obstacle_ticks[i])
            if shapes is None:
                shapes = shapes_of[obstacle_ticks[i]] = _obstacle_shapes(obstacles[obstacle_ticks[i]])
        for rid in sorted(per):
            x, y = per[rid]
            if rid in last_xy:
                travelled[rid] += math.hypot(x - last_xy[rid][0], y - last_xy[rid][1])
            last_xy[rid] = (x, y)
            bound = math.inf if min_clear is None else min_clear + footprint
            dist = math.inf
            if shapes is not None:
                dist = min(dist, _shapes_distance(shapes, x, y))
            if clearance is not None:
                dist = min(dist, clearance.distance(x, y, min(bound, dist)))
            if math.isfinite(dist):
                c = dist - footprint
                min_clear = c if min_clear is None else min(min_clear, c)

    late, robot_ticks = _late_commands(states, stepped_with)
    dt = last_clock[1] if last_clock is not None else cfg.controller.sample_time_s
    task_log = ledger.log(states, info["zones"], cfg.tasks.arrival_tolerance_m, dt)
    per_robot = {
        str(rid): {
            "distance_m": travelled.get(rid, 0.0),
            "tasks_assigned": sum(1 for t in task_log if t["robot"] == rid),
            "tasks_completed": sum(1 for t in task_log if t["robot"] == rid and t["outcome"] == "completed"),
            "tasks_failed": sum(1 for t in task_log if t["robot"] == rid and t["outcome"] in FAILED_OUTCOMES),
            "collisions": robot_collisions.get(rid, 0),
            "late_commands": late.get(rid, 0),
        }
        for rid in sorted(set(robot_ids) | {t["robot"] for t in task_log})
    }
    robots = len(robot_ids) if robot_ids else info["robots"]
    return {
        "scenario": info["scenario"],
        "seed": info["seed"],
        "robots": robots,
        "mode": mode,
        "sim_time_s": sim_time,
        "wall_time_s": wall_time,
        "rtf": sim_time / wall_time if wall_time > 0 else None,
        "clock_pace": _clock_pace(pace_first, pace_last, last_clock[1] if last_clock is not None else 0.0),
        "collisions": collisions,
        "min_inter_robot_distance_m": min_pair,
        "min_obstacle_clearance_m": min_clear,
        "tasks": _task_totals(task_log, cfg.tasks.arrival_tolerance_m, ledger),
        "cmd_bound_violations": violations,
        "late_commands": {"late": sum(late.values()), "of": robot_ticks,
                          "fraction": sum(late.values()) / robot_ticks if robot_ticks else None},
        "messages_logged": logged,
        "messages_published": published,
        "published_by_process": by_process,
        "map_lag": stats.map_lag(),
        "per_robot": per_robot,
        "undecodable": undecodable,
        "task_log": task_log,
        "sources": SOURCES,
        **({"log_error": damage[0].one_line()} if damage else {}),
    }


# --------------------------------------------------------------------------- keys and metadata


def _is_stats(suffix: str) -> bool:
    return is_stats_key(suffix)


def _clock_pace(first: tuple[int, int] | None, last: tuple[int, int] | None, dt_s: float) -> float | None:
    """Recorded wall seconds per simulated second from the first clock after the start barrier
    to the latest: 1.0 is real time, above it the world ran behind the wall clock (None:
    fewer than two such ticks)."""
    if first is None or last is None or dt_s <= 0 or last[0] <= first[0]:
        return None
    return (last[1] - first[1]) * 1e-9 / ((last[0] - first[0]) * dt_s)


def _route(key: str, namespace: str | None) -> tuple[bool, type[Message] | None, int | None]:
    """Whether a message on ``key`` counts as logged (all but ``stats/*``), the type the
    summary decodes it as (None: only counted), and the robot id the key names (the ``{id}``
    of ``robot/{id}/status`` or ``scheduler/task/{id}``; None for other keys)."""
    suffix = _suffix(key, namespace)
    if suffix is None:
        return True, None, None
    cls = message_type_for_key(suffix)
    key_id = None
    parts = suffix.split("/")
    if cls is not None and "{id}" in cls.KEY.split("/"):
        try:
            key_id = int(parts[cls.KEY.split("/").index("{id}")])
        except ValueError:
            key_id = None
    return not _is_stats(suffix), cls if cls in _NEEDED else None, key_id


def _key_name(key: str, namespace: str | None) -> str:
    """The process a ``stats/<name>`` key belongs to: ``<name>``."""
    suffix = _suffix(key, namespace) or key
    return suffix.split("/", 1)[1] if _is_stats(suffix) else suffix


# --------------------------------------------------------------------------- tasks

#: Outcomes that count as failed.
FAILED_OUTCOMES = ("missed", "unreachable")
#: A robot state this many ticks before a report still counts as its position (a lost state).
_STATE_LOOKBACK_TICKS = 10


@dataclass
class _Issued:
    robot: int
    zone: str
    goal: tuple[float, float]
    tick: int
    outcome: tuple[str, int, float] | None = None  # phase, tick, the robot's own distance


class _TaskLedger:
    """Every task the scheduler issued, and the first outcome its robot reported for it."""

    def __init__(self) -> None:
        self.tasks: dict[int, _Issued] = {}
        self.id_conflicts = 0  # an id issued again for another robot or zone
        self.unissued_reports = 0  # done-reports of a task not issued to the reporting robot
        self._unissued_seen: set[tuple[int, int]] = set()

    def issue(self, key_id: int | None, rid: int, task_id: int, tick: int, zone: str,
              goal: tuple[float, float]) -> None:
        if key_id is None or key_id != rid:
            return  # a task on another robot's key is no task for it
        known = self.tasks.get(task_id)
        if known is None:
            self.tasks[task_id] = _Issued(rid, zone, goal, tick)
        elif (known.robot, known.zone) != (rid, zone):
            self.id_conflicts += 1

    def report(self, key_id: int | None, rid: int, task_id: int, phase: str, tick: int, reported: float) -> None:
        issued = self.tasks.get(task_id)
        if issued is None or key_id != rid or issued.robot != rid:
            if (rid, task_id) not in self._unissued_seen:
                self._unissued_seen.add((rid, task_id))
                self.unissued_reports += 1
            return
        if issued.outcome is None:
            issued.outcome = (phase, tick, float(reported))

    def log(self, states: Mapping[int, Mapping[int, tuple[float, float]]], zones: Mapping[str, tuple[float, float]],
            tolerance_m: float, dt: float) -> list[dict[str, Any]]:
        """One row per task, in id order; distances from the world's states."""
        rows = []
        later: dict[int, int] = {}  # robot -> the tick of its latest task issued so far (walking back)
        ids = sorted(self.tasks)
        superseded_at: dict[int, int | None] = {}
        for task_id in reversed(ids):
            t = self.tasks[task_id]
            superseded_at[task_id] = later.get(t.robot)
            later[t.robot] = t.tick
        for task_id in ids:
            t = self.tasks[task_id]
            zx, zy = zones.get(t.zone, t.goal)
            row: dict[str, Any] = {"task_id": task_id, "robot": t.robot, "zone": t.zone,
                                   "assigned_s": t.tick * dt, "arrived_s": None, "arrival_distance_m": None,
                                   "reported_distance_m": None, "outcome": "in_progress"}
            nxt = superseded_at[task_id]
            if t.outcome is not None:
                phase, tick, reported = t.outcome
                xy = _state_near(states, t.robot, tick)
                dist = math.hypot(xy[0] - zx, xy[1] - zy) if xy is not None else None
                row.update(arrived_s=tick * dt, arrival_distance_m=dist,
                           reported_distance_m=reported if reported >= 0 else None)
                if phase == "unreachable":
                    row["outcome"] = "unreachable"
                elif dist is not None and dist <= tolerance_m + BOUND_TOL:
                    row["outcome"] = "completed"
                else:
                    row["outcome"] = "missed"
            elif nxt is not None:
                row["outcome"] = "abandoned"
            rows.append(row)
        return rows


def _state_near(states: Mapping[int, Mapping[int, tuple[float, float]]], rid: int,
                tick: int) -> tuple[float, float] | None:
    """The world's position of robot ``rid`` at ``tick`` (or the latest shortly before)."""
    for k in range(tick, tick - _STATE_LOOKBACK_TICKS - 1, -1):
        per = states.get(k)
        if per is not None and rid in per:
            return per[rid]
    return None


def _late_commands(states: Mapping[int, Mapping[int, tuple[float, float]]],
                   stepped_with: Mapping[int, tuple[int, ...]]) -> tuple[dict[int, int], int]:
    """Per robot, the ticks the world stepped without its command of that tick, and the
    robot-ticks counted (those with the robot's state and the next tick's clock)."""
    late: dict[int, int] = {}
    counted = 0
    for tick, per in states.items():
        named = stepped_with.get(tick + 1)
        if named is None:
            continue
        counted += len(per)
        used = set(named)
        for rid in per.keys() - used:
            late[rid] = late.get(rid, 0) + 1
    return late, counted


def _percentile(values: list[float], q: float) -> float | None:
    """The ``q``-th percentile (0..100) by linear interpolation, or None."""
    if not values:
        return None
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def _task_totals(task_log: list[dict[str, Any]], tolerance_m: float, ledger: _TaskLedger) -> dict[str, Any]:
    outcomes = [t["outcome"] for t in task_log]
    arrived = [t["arrival_distance_m"] for t in task_log
               if t["outcome"] in ("completed", "missed") and t["arrival_distance_m"] is not None]
    return {
        "assigned": len(task_log),
        "completed": outcomes.count("completed"),
        "failed": sum(outcomes.count(o) for o in FAILED_OUTCOMES),
        "in_progress": outcomes.count("in_progress"),
        "missed": outcomes.count("missed"),
        "unreachable": outcomes.count("unreachable"),
        "abandoned": outcomes.count("abandoned"),
        "arrival_tolerance_m": tolerance_m,
        "arrival_distance_m": {"max": max(arrived) if arrived else None, "p95": _percentile(arrived, 95.0)},
        "unissued_reports": ledger.unissued_reports,
        "id_conflicts": ledger.id_conflicts,
    }


# --------------------------------------------------------------------------- process stats


class _StatsByKey:
    """The ProcessStats of each process (by the key they arrive on), instance after instance."""

    def __init__(self) -> None:
        self.done: dict[str, dict[str, int]] = {}  # process -> counts of its ended instances
        self.current: dict[str, ProcessStats] = {}
        self.map_lags_s: list[np.ndarray] = []  # every stats' own samples: none is in two stats
        self.map_lag_missed = 0

    def add(self, name: str, stats: ProcessStats) -> None:
        self.map_lags_s.append(stats.map_lag_s)
        self.map_lag_missed += stats.map_lag_missed
        prev = self.current.get(name)
        if prev is not None and (prev.final or stats.seq < prev.seq
                                 or any(stats.published.get(k, 0) < v for k, v in prev.published.items())):
            # A new instance (a restart): what the earlier one published stays counted.
            acc = self.done.setdefault(name, {})
            for k, v in prev.published.items():
                acc[k] = acc.get(k, 0) + v
        self.current[name] = stats

    def map_lag(self) -> dict[str, Any]:
        """The robots' map lags (ms): scans counted, p50, p99, max, and the scans missed."""
        lags_ms = np.concatenate([np.zeros(0), *self.map_lags_s]) * 1e3
        if not len(lags_ms):
            return {"scans": 0, "p50_ms": None, "p99_ms": None, "max_ms": None, "missed": self.map_lag_missed}
        p50, p99 = np.percentile(lags_ms, [50, 99])
        return {"scans": int(len(lags_ms)), "p50_ms": float(p50), "p99_ms": float(p99),
                "max_ms": float(lags_ms.max()), "missed": self.map_lag_missed}

    def published(self) -> dict[str, int]:
        """Process -> messages published, ``stats/*`` keys excepted, over every instance."""
        out: dict[str, int] = {}
        for name in sorted(set(self.done) | set(self.current)):
            counts = dict(self.done.get(name, {}))
            if name in self.current:
                for k, v in self.current[name].published.items():
                    counts[k] = counts.get(k, 0) + v
            out[name] = sum(v for k, v in counts.items() if not _is_stats(k))
        return out


def _suffix(key: str, namespace: str | None) -> str | None:
    """The key under the namespace (``fleet/robot/3/cmd`` -> ``robot/3/cmd``), or None if the
    key is no fleet message's. Without a known namespace, the longest suffix that names a
    message type wins (a namespace may have several chunks)."""
    namespace = namespace.rstrip("/") if namespace else None
    if namespace and key.startswith(namespace + "/"):
        rest = key[len(namespace) + 1:]
        return rest if message_type_for_key(rest) is not None or _is_stats(rest) else None
    return key_suffix(key)


def _meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    rec: Mapping[str, Any] = meta
    if isinstance(meta.get("fleet"), Mapping):
        rec = meta["fleet"]
    cfg = FleetConfig()
    raw_cfg = rec.get("config")
    if isinstance(raw_cfg, str) and raw_cfg.strip():
        try:
            cfg = load_config(raw_cfg, source="<log metadata config>")
        except ConfigError:
            cfg = FleetConfig()  # a log from another version: the defaults' bounds are the best guess
    elif isinstance(raw_cfg, Mapping):
        try:
            cfg = from_dict(FleetConfig, raw_cfg, "<log metadata config>")
        except ConfigError:
            cfg = FleetConfig()
    scenario_name = rec.get("scenario_name")
    unknown_is_open = False
    robots = None
    zones: dict[str, tuple[float, float]] = {}
    text = rec.get("scenario")
    if isinstance(text, str):
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError:
            raw = None
        if isinstance(raw, Mapping):
            scenario_name = scenario_name or raw.get("name")
            if isinstance(raw.get("map"), Mapping):
                unknown_is_open = raw["map"].get("unknown_is_open", False) is True
            if isinstance(raw.get("robots"), list):
                robots = len(raw["robots"])
            zones = _zones(raw.get("zones"))
        elif text and "\n" not in text and "=" not in text:
            scenario_name = scenario_name or text  # a bare name
    if isinstance(rec.get("robots"), (int, str)):
        robots = _int(rec["robots"], robots)
    return {
        "config": cfg,
        "scenario": scenario_name,
        "seed": _int(rec.get("seed"), rec.get("seed")),
        "robots": robots,
        "mode": rec.get("mode") or None,
        "namespace": rec.get("namespace") or None,
        "zones": zones,
        "unknown_is_open": unknown_is_open if "unknown_is_open" not in rec else str(rec["unknown_is_open"]).lower() in
        ("1", "true", "yes"),
    }


def _zones(raw: Any) -> dict[str, tuple[float, float]]:
    """The scenario's zones (name -> x, y in m); malformed entries are left out (the tasks'
    own goals stand in for them)."""
    out: dict[str, tuple[float, float]] = {}
    if isinstance(raw, Mapping):
        for name, xy in raw.items():
            if (isinstance(xy, (list, tuple)) and len(xy) == 2
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in xy)):
                out[str(name)] = (float(xy[0]), float(xy[1]))
    return out


def _int(value: Any, default: Any) -> Any:
    if isinstance(value, bool):
        return default
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        try:
            return int(value)
        except ValueError:
            return value
    return default


# --------------------------------------------------------------------------- geometry


def _min_pair_distance(states: Mapping[int, Mapping[int, tuple[float, float]]]) -> float | None:
    """The least centre-to-centre distance between two robots at the same tick, or None.

    Ticks with the same robots are stacked and done in one numpy expression per block
    instead of one per tick; per pair it is the same arithmetic, so the same value.
    """
    groups: dict[tuple[int, ...], list[list[tuple[float, float]]]] = {}  # robots -> their xy per tick
    for per in states.values():
        if len(per) >= 2:
            ids = tuple(sorted(per))
            groups.setdefault(ids, []).append([per[r] for r in ids])
    best: float | None = None
    for ids, rows in groups.items():
        n = len(ids)
        block = max(1, 200_000 // (n * n))  # ticks per block: bounds the (ticks, n, n) temporaries
        for start in range(0, len(rows), block):
            xy = np.array(rows[start:start + block], dtype=np.float64)  # (ticks, n, 2)
            d = np.sqrt(((xy[:, :, None, :] - xy[:, None, :, :]) ** 2).sum(-1))
            d[:, np.arange(n), np.arange(n)] = np.inf
            pair = float(d.min())
            best = pair if best is None else min(best, pair)
    return best


#: A present ground-truth obstacle: (is a box, centre x, centre y, size x, size y), in metres.
_Shape = tuple[bool, float, float, float, float]


def _obstacle_shapes(obs: Obstacles) -> list[_Shape]:
    """The obstacles of ``obs`` present at its tick, as plain floats (read once per message,
    not once per robot state)."""
    xy, size = obs.xy.tolist(), obs.size.tolist()
    shapes: list[_Shape] = []
    for i, kind in enumerate(obs.kinds):
        if i >= len(xy) or (i < len(obs.present) and not obs.present[i]):
            continue
        shapes.append((kind == "box", xy[i][0], xy[i][1], size[i][0], size[i][1]))
    return shapes


def _shapes_distance(shapes: Iterable[_Shape], x: float, y: float) -> float:
    """Distance (m) from (x, y) to the nearest of ``shapes`` (0 inside one)."""
    best = math.inf
    for box, cx, cy, sx, sy in shapes:
        if box:
            d = math.hypot(max(abs(x - cx) - sx / 2, 0.0), max(abs(y - cy) - sy / 2, 0.0))
        else:  # disk, walker: size is (r, r)
            d = max(math.hypot(x - cx, y - cy) - sx, 0.0)
        best = min(best, d)
    return best


@dataclass
class _Clearance:
    """Exact distance from a point to the nearest obstacle cell (a square of side R) of a grid.

    One Euclidean distance transform (cell centres) gives, for the point's cell, a near
    obstacle cell and so an upper bound U; every cell that could be closer has its centre
    within U + R/sqrt(2) of the point, and those few are checked exactly.
    """

    occ: OccupancyLike
    unknown_is_obstacle: bool

    def __post_init__(self) -> None:
        data = np.asarray(self.occ.data)
        solid = data >= 50
        if self.unknown_is_obstacle:
            solid |= data < 0
        self.solid = solid
        self.res = float(self.occ.resolution_m)
        self.ox, self.oy = float(self.occ.origin_xy_m[0]), float(self.occ.origin_xy_m[1])
        self.yaw = float(getattr(self.occ, "yaw_rad", 0.0))
        self.any = bool(solid.any())
        if self.any:
            self.edt, self.nearest = ndimage.distance_transform_edt(~solid, return_indices=True)

    def distance(self, x: float, y: float, below: float = math.inf) -> float:
        """The distance (m), or any value >= ``below`` when the true one is not smaller."""
        if not self.any:
            return math.inf
        if self.yaw != 0.0:
            # A rotated map: measure in its own axes (distances do not change).
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            dx, dy = x - self.ox, y - self.oy
            x, y = self.ox + c * dx + s * dy, self.oy + c * dy - s * dx
        rows, cols = self.solid.shape
        r = math.floor((y - self.oy) / self.res)
        c = math.floor((x - self.ox) / self.res)
        inside = 0 <= r < rows and 0 <= c < cols
        rc, cc = min(max(r, 0), rows - 1), min(max(c, 0), cols - 1)
        if inside and self.edt[rc, cc] * self.res - math.sqrt(2.0) * self.res >= below:
            return below  # even the best case cannot beat the caller's bound
        nr, nc = int(self.nearest[0, rc, cc]), int(self.nearest[1, rc, cc])
        upper = self._to_cell(x, y, nr, nc)
        reach = upper + _HALF_DIAG * self.res
        r0 = max(math.floor((y - self.oy - reach) / self.res), 0)
        r1 = min(math.floor((y - self.oy + reach) / self.res), rows - 1)
        c0 = max(math.floor((x - self.ox - reach) / self.res), 0)
        c1 = min(math.floor((x - self.ox + reach) / self.res), cols - 1)
        if r0 > r1 or c0 > c1:
            return upper
        rr, cc_ = np.nonzero(self.solid[r0:r1 + 1, c0:c1 + 1])
        if rr.size == 0:
            return upper
        cx = self.ox + (cc_ + c0 + 0.5) * self.res
        cy = self.oy + (rr + r0 + 0.5) * self.res
        dx = np.maximum(np.abs(x - cx) - self.res / 2, 0.0)
        dy = np.maximum(np.abs(y - cy) - self.res / 2, 0.0)
        return min(upper, float(np.sqrt(dx * dx + dy * dy).min()))

    def _to_cell(self, x: float, y: float, r: int, c: int) -> float:
        cx = self.ox + (c + 0.5) * self.res
        cy = self.oy + (r + 0.5) * self.res
        return math.hypot(max(abs(x - cx) - self.res / 2, 0.0), max(abs(y - cy) - self.res / 2, 0.0))


def summary_json(summary: Mapping[str, Any]) -> str:
    """The summary as indented JSON (None -> null, inf never appears)."""
    return json.dumps(summary, indent=2, sort_keys=False)
