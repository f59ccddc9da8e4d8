"""The robot process: turns its scans into rays for the map server, keeps a replica of
M(k), and runs the brain (planner, traffic rule, local planner, controller) once per tick.

Lockstep: tick k is processed when the world's clock k, this robot's state (and scan) of
k, a replica at the clock's map version, the statuses of tick k-1 of the robots the clock
lists, the paths those statuses name (``path_tick``) and the task the clock says exist have
all arrived; then ray batch (on LiDAR ticks), path (after a replan), status, report (when
due, see :class:`~fleet.messages.Report`) and command of tick k are published, in that
order. Realtime: each state is processed as it comes, with whatever else has arrived.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable

import msgpack
import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.errors import FleetError, MapError
from fleet.grid import GridGraph, decode_grid
from fleet.messages import Clock, Command, MapDelta, MapSnapshot, Path as PathMsg, RayBatch, Report, RobotState, \
    RobotStatus, Scan, Task
from fleet.runtime.node import Node

from robot_agent.brain import DONE_PHASES, Decision, RobotBrain
from robot_agent.design import Design

#: Statuses kept per neighbour (ticks), enough for lockstep's k-1 and a little slack.
STATUS_HISTORY = 8
#: Paths kept per neighbour: the one its status of k-1 names, and newer ones that came early.
PATH_HISTORY = 4
#: Simulated seconds between two reports to the scheduler when nothing it acts on changed.
REPORT_PERIOD_S = 1.0


def neighbour_paths(statuses: list[RobotStatus], paths: dict[int, dict[int, np.ndarray]], *,
                    lockstep: bool) -> dict[int, np.ndarray]:
    """The neighbours' global paths the brain uses: ``paths`` maps robot -> {tick planned: points}.

    Lockstep: exactly the path each status (of tick k-1) names in ``path_tick``, not the
    newest one held, since a neighbour that replanned at tick k may have sent that one
    already, and using it or not would depend on timing. Realtime: the newest of each.
    """
    if lockstep:
        return {s.robot_id: paths[s.robot_id][s.path_tick] for s in statuses
                if s.path_tick in paths.get(s.robot_id, {})}
    return {r: hist[max(hist)] for r, hist in paths.items() if hist}


def neighbour_path_ticks(statuses: list[RobotStatus], paths: dict[int, dict[int, np.ndarray]],
                         path_ticks: dict[int, dict[int, np.ndarray]], *, lockstep: bool) -> dict[int, np.ndarray]:
    """The timing of exactly the paths :func:`neighbour_paths` picks, for those that are timed."""
    out = {}
    for s in statuses:
        hist = paths.get(s.robot_id)
        if not hist:
            continue
        key = s.path_tick if lockstep else max(hist)
        t = path_ticks.get(s.robot_id, {}).get(key)
        if t is not None and key in hist:
            out[s.robot_id] = t
    return out


def missing_paths(statuses: list[RobotStatus], paths: dict[int, dict[int, np.ndarray]]) -> list[tuple[int, int]]:
    """(robot, tick) of each path these statuses name that has not arrived: lockstep waits for them."""
    return [(s.robot_id, s.path_tick) for s in statuses
            if s.path_tick >= 0 and s.path_tick not in paths.get(s.robot_id, {})]


def _log_task_change(log: logging.Logger, tick: int, d: Decision) -> None:
    """One INFO line when the robot's task or its outcome changes."""
    if d.task_id < 0:
        log.info("tick %d: no task", tick)
    elif d.phase in DONE_PHASES:
        log.info("tick %d: task %d %s, %.3f m from its goal", tick, d.task_id, d.phase, d.arrival_distance_m)
    else:
        goal = d.goal or (math.nan, math.nan)
        log.info("tick %d: task %d, going to (%.2f, %.2f)", tick, d.task_id, goal[0], goal[1])


def report_due(last: tuple[int, tuple[int, bool]] | None, tick: int, seen: tuple[int, bool], every_ticks: int) -> bool:
    """Whether the robot reports to the scheduler at ``tick``: at its first tick, when ``seen``
    (task id, arrived) differs from the ``last`` report's ``(tick, seen)``, and at every tick
    that is a multiple of ``every_ticks``, so that all robots' heartbeats fall on the same
    ticks and the scheduler (and the world waiting for it) has few ticks to decide."""
    return last is None or last[1] != seen or (tick % every_ticks == 0 and tick != last[0])


class Replica:
    """This robot's copy of M(k): a snapshot plus the deltas, in version order."""

    def __init__(self, grid: GridGraph, version: int) -> None:
        self.grid = grid
        self.version = version
        self.gaps = 0

    def apply(self, delta: MapDelta) -> np.ndarray | None:
        """Apply ``delta`` if it is the next version; None if it is old; raises on a gap."""
        if delta.version <= self.version:
            return None
        if delta.version != self.version + 1:
            self.gaps += 1
            raise LookupError(f"version gap: have {self.version}, got {delta.version}")
        try:
            changed = self.grid.apply_delta(delta.cells, delta.values, version=delta.version, trust_vertex_bits=True)
        except MapError as exc:  # the vertex bits disagree: this replica missed something
            self.gaps += 1
            raise LookupError(f"replica out of sync at version {delta.version}: {exc.reason}") from None
        self.version = delta.version
        if delta.hash and self.grid.content_hash() != delta.hash:
            self.gaps += 1
            raise LookupError(f"replica hash differs from the server's at version {delta.version}")
        return np.asarray(changed if changed is not None else delta.cells, dtype=np.int64)


def fetch_snapshot(session: zenoh.Session, namespace: str, timeout_s: float) -> MapSnapshot | None:
    """Ask the map server for its full state; None if nobody answers in time."""
    for reply in session.get(f"{namespace}/map/snapshot", timeout=timeout_s):
        if reply.ok is not None:
            try:
                return MapSnapshot.decode(reply.ok.payload.to_bytes())
            except Exception:
                return None
    return None


def run_robot(session: zenoh.Session, namespace: str, cfg: FleetConfig, robot_id: int, design: Design,
              stop: threading.Event, log: logging.Logger, *, start_timeout_s: float = 60.0,
              wall_clock: Callable[[], float] = time.monotonic) -> None:
    """Run robot ``robot_id`` with the offline ``design`` of ``cfg`` (which passed
    :func:`~robot_agent.design.check_safety`) until ``stop`` is set."""
    node = Node(session, namespace, f"robot{robot_id}", log, stop)
    me = f"robot/{robot_id}"
    try:
        if node.token_exists(me):
            raise FleetError(f"robot {robot_id} is already running in namespace {namespace!r}; refusing to start a "
                             "second one", field="--id")
        node.subscribe(f"world/robot/{robot_id}/state")
        node.subscribe(f"world/robot/{robot_id}/scan")
        node.subscribe("world/clock")
        node.subscribe("map/delta")
        node.subscribe("robot/*/status", remote_only=True)
        node.subscribe("robot/*/path", remote_only=True)
        node.subscribe(f"scheduler/task/{robot_id}")
        node.subscribe_liveliness("map_server")
        node.subscribe_liveliness("robot/*")

        snap = None
        deadline = wall_clock() + start_timeout_s
        while snap is None and not stop.is_set():
            snap = fetch_snapshot(session, namespace, 1.0)
            if snap is None and wall_clock() > deadline:
                raise FleetError(f"no map server answered on {namespace}/map/snapshot within {start_timeout_s:.0f} s")
        if snap is None:
            return
        replica = Replica(decode_grid(snap.blob), snap.version)
        replica_lock = threading.Lock()  # the queryable below runs on a Zenoh thread
        brain = RobotBrain(robot_id, cfg, design, replica.grid)

        def on_replica_query(query: zenoh.Query) -> None:
            # For operators and tests: which map this robot drives on.
            with replica_lock:
                answer = {"version": replica.version, "hash": replica.grid.content_hash()}
            query.reply(query.key_expr, msgpack.packb(answer))

        node.declare_queryable(f"robot/{robot_id}/replica", on_replica_query)
        node.declare_alive(me)
        log.info("robot %d up: map version %d, r_jn %.3f m, tube %.3f m", robot_id, snap.version, design.max_radius,
                 design.safety.tube_m)

        states: dict[int, RobotState] = {}
        scans: dict[int, Scan] = {}
        statuses: dict[int, dict[int, RobotStatus]] = {}
        paths: dict[int, dict[int, np.ndarray]] = {}  # robot -> {tick planned: way-points}
        path_ticks: dict[int, dict[int, np.ndarray]] = {}  # robot -> {tick planned: timing}, timed paths only
        my_path_tick = -1
        latest_task = -1
        pending_tasks: list[Task] = []
        resynced_for = -1  # the tick at which a missing map version last forced a snapshot
        clock: Clock | None = None
        clock_since = 0.0
        done_tick = -1
        seq = 0
        report_every = max(1, math.ceil(REPORT_PERIOD_S / cfg.controller.sample_time_s - 1e-9))
        last_report: tuple[int, tuple[int, bool]] | None = None  # (tick, what the scheduler saw)
        server_alive = True
        last_stats = wall_clock()

        def resync(reason: str) -> None:
            nonlocal replica
            snap2 = fetch_snapshot(session, namespace, 2.0)
            if snap2 is None:
                log.warning("%s; no snapshot available, keeping the replica", reason)
                return
            with replica_lock:
                replica = Replica(decode_grid(snap2.blob), snap2.version)
            brain.grid = replica.grid
            brain.need_plan = True
            log.info("%s; replica reloaded at version %d", reason, snap2.version)

        def process(k: int, state: RobotState) -> None:
            nonlocal seq, done_tick, my_path_tick, last_report
            scan = scans.get(k) if state.scan else None
            if clock is not None and clock.lockstep:
                others = [statuses[r][k - 1] for r in sorted(statuses) if r != robot_id and k - 1 in statuses[r]]
            else:
                # Realtime: the newest status of each neighbour, unless it is stale.
                others = []
                for r, hist in statuses.items():
                    if r == robot_id or not hist:
                        continue
                    s = hist[max(hist)]
                    if state.stamp - s.stamp > cfg.traffic.neighbour_timeout_s:
                        s = _silent(s)
                    others.append(s)
            speed = 1.0 if server_alive else cfg.traffic.degraded_speed_factor
            stamp = state.stamp
            if state.scan:
                # Rays first: the map server (and so every robot) waits for them, and they need
                # nothing but the scan and the neighbours' positions. On a LiDAR tick the map
                # server waits for every robot's batch: an empty one if the scan was lost.
                seq += 1
                if scan is not None:
                    r = brain.sense(scan, others, state.x, state.y)
                    batch = RayBatch(stamp=stamp, seq=seq, robot_id=robot_id, tick=k, origin=r.origin, ends=r.ends,
                                     hit=r.hit.astype(np.uint8))
                else:
                    batch = RayBatch(stamp=stamp, seq=seq, robot_id=robot_id, tick=k)
                node.put(f"robot/{robot_id}/rays", batch, drop=False)
            lockstep = clock is not None and clock.lockstep
            used = neighbour_paths(others, paths, lockstep=lockstep)
            used_ticks = neighbour_path_ticks(others, paths, path_ticks, lockstep=lockstep)
            d = brain.step(k, state, scan, others, used, speed_factor=speed, path_ticks=used_ticks)
            if d.rays is not None and not server_alive:
                # The map server is away: keep the replica going on this robot's own rays.
                with replica_lock:
                    replica.grid.update(np.broadcast_to(d.rays.origin, d.rays.ends.shape),
                                        d.rays.ends.astype(np.float64), d.rays.hit, free_margin_m=cfg.grid.free_margin_m)
            if d.path is not None:
                log.info("tick %d: planned %d way-points to (%.2f, %.2f)", k, len(d.path), *(d.goal or (state.x, state.y)))
                # Before the status, which names it (path_tick): lockstep neighbours wait for it.
                my_path_tick = k
                seq += 1
                node.put(f"robot/{robot_id}/path", PathMsg(stamp=stamp, seq=seq, robot_id=robot_id, tick=k,
                                                           goal=np.asarray(d.goal or (state.x, state.y), np.float64),
                                                           points=d.path.astype(np.float32),
                                                           ticks=(d.path_ticks if d.path_ticks is not None
                                                                  else np.zeros(0, np.int64))), drop=False)
            seq += 1
            status = _status(robot_id, k, stamp, seq, state, d, replica.version, node.rejections.total, my_path_tick)
            node.put(f"robot/{robot_id}/status", status)
            # The scheduler acts on a robot's task id and arrival only: it hears of each change
            # at once, and of the rest (pose, that the robot is alive) once a period.
            seen = (d.task_id, d.phase in DONE_PHASES)
            report = report_due(last_report, k, seen, report_every)
            if report:
                if last_report is None or last_report[1] != seen:
                    _log_task_change(log, k, d)
                last_report = (k, seen)
                seq += 1
                # Before the command, which tells the world (and so the scheduler) it exists.
                node.put(f"robot/{robot_id}/report", Report(**{**_fields(status), "seq": seq},
                                                            lockstep=clock is None or clock.lockstep), drop=False)
            seq += 1
            node.put(f"robot/{robot_id}/cmd", Command(stamp=stamp, seq=seq, robot_id=robot_id, tick=k, v=d.v, w=d.w,
                                                      reason=d.reason[:128], report=report))
            done_tick = k
            for table in (states, scans):
                for t in [t for t in table if t <= k]:
                    del table[t]

        while not stop.is_set():
            item = node.get(0.02)
            now = wall_clock()
            if now - last_stats >= 5.0:
                node.publish_stats(max([s.stamp for s in states.values()], default=0.0))
                last_stats = now
            while item is not None:
                key, payload = item
                if key == f"world/robot/{robot_id}/state":
                    st = node.decode(RobotState, key, payload)
                    if st is not None and st.robot_id == robot_id and st.tick > done_tick:
                        states[st.tick] = st
                elif key == f"world/robot/{robot_id}/scan":
                    sc = node.decode(Scan, key, payload)
                    if sc is not None and sc.robot_id == robot_id and sc.tick > done_tick:
                        scans[sc.tick] = sc
                elif key == "world/clock":
                    c = node.decode(Clock, key, payload)
                    if c is not None and (clock is None or c.tick > clock.tick):
                        clock, clock_since = c, now
                elif key == "map/delta":
                    delta = node.decode(MapDelta, key, payload)
                    if delta is not None:
                        try:
                            with replica_lock:
                                changed = replica.apply(delta)
                        except LookupError as exc:
                            resync(str(exc))
                        else:
                            if changed is not None:
                                brain.on_map_change(changed)
                elif key.endswith("/status"):
                    s = node.decode(RobotStatus, key, payload)
                    if s is not None:
                        if key != f"robot/{s.robot_id}/status":
                            node.rejections.reject(key, f"status of robot {s.robot_id} under another key")
                        else:
                            hist = statuses.setdefault(s.robot_id, {})
                            hist[s.tick] = s
                            for t in [t for t in hist if t < s.tick - STATUS_HISTORY]:
                                del hist[t]
                elif key.endswith("/path"):
                    pm = node.decode(PathMsg, key, payload)
                    if pm is not None and key == f"robot/{pm.robot_id}/path" and pm.robot_id != robot_id:
                        hist_p = paths.setdefault(pm.robot_id, {})
                        hist_p[pm.tick] = pm.points.astype(np.float64)
                        hist_t = path_ticks.setdefault(pm.robot_id, {})
                        if len(pm.ticks):
                            hist_t[pm.tick] = pm.ticks
                        for t in sorted(hist_p)[:-PATH_HISTORY]:
                            del hist_p[t]
                            hist_t.pop(t, None)
                elif key == f"scheduler/task/{robot_id}":
                    task = node.decode(Task, key, payload)
                    if task is not None and task.robot_id == robot_id:
                        latest_task = max(latest_task, task.task_id)
                        if clock is not None and not clock.lockstep:
                            brain.set_task(task)
                        else:
                            # Lockstep: a task takes effect at the tick whose clock names it,
                            # whenever it happened to arrive.
                            pending_tasks.append(task)
                elif key.startswith("!alive/robot/"):
                    if payload == b"0":
                        # A robot that is gone is no neighbour: its body is an obstacle to the LiDAR now.
                        gone_id = key.rsplit("/", 1)[-1]
                        if gone_id.isdigit():
                            statuses.pop(int(gone_id), None)
                            paths.pop(int(gone_id), None)
                            path_ticks.pop(int(gone_id), None)
                elif key == "!alive/map_server":
                    alive = payload == b"1"
                    if alive and not server_alive:
                        resync("the map server is back")
                    elif not alive and server_alive:
                        log.warning("the map server is gone: running on own rays at %.0f%% speed",
                                    100 * cfg.traffic.degraded_speed_factor)
                    server_alive = alive
                item = node.get(0.0)

            if clock is None:
                continue
            if clock.lockstep:
                k = clock.tick
                if k <= done_tick or k not in states:
                    continue
                st = states[k]
                waiting = []
                if st.scan and k not in scans:
                    waiting.append("scan")
                if server_alive and replica.version < clock.map_version:
                    waiting.append(f"map version {clock.map_version}")
                if k > 0:
                    waiting += [f"status of robot {r}" for r in clock.robots
                                if r != robot_id and k - 1 not in statuses.get(r, {})]
                    named = [statuses[r][k - 1] for r in clock.robots if r != robot_id and k - 1 in statuses.get(r, {})]
                    waiting += [f"path {t} of robot {r}" for r, t in missing_paths(named, paths)]
                want_task = next((int(t) for r, t in clock.tasks if int(r) == robot_id), -1)
                if want_task > latest_task:
                    waiting.append(f"task {want_task}")
                if server_alive and replica.version < clock.map_version and now - clock_since > 0.5 and \
                        resynced_for != k:
                    # The deltas that would bring the replica there are not coming (a missed
                    # resync after the server came back): no merge can happen until this robot
                    # acts, so fetch the snapshot now instead of waiting out the lockstep wait.
                    resynced_for = k
                    resync(f"replica at version {replica.version}, the clock says {clock.map_version}")
                    continue
                if waiting and now - clock_since < cfg.world.lockstep_wait_s:
                    continue
                if waiting:
                    log.warning("tick %d: going on without %s", k, ", ".join(waiting))
                for task in sorted((t for t in pending_tasks if t.task_id <= want_task), key=lambda t: t.task_id):
                    brain.set_task(task)
                pending_tasks[:] = [t for t in pending_tasks if t.task_id > want_task]
                process(k, st)
            elif states:
                k = max(states)
                if k > done_tick:
                    process(k, states[k])
        node.publish_stats(max([s.stamp for s in states.values()], default=0.0), final=True)
    finally:
        node.close()


def _fields(s: RobotStatus) -> dict[str, object]:
    """The fields of ``s`` by name (shallow: arrays are shared)."""
    return {f.name: getattr(s, f.name) for f in dataclasses.fields(s)}


def _silent(s: RobotStatus) -> RobotStatus:
    """A neighbour whose status is too old: the brain stops for it."""
    from dataclasses import replace

    return replace(s, phase="silent")


def _status(robot_id: int, k: int, stamp: float, seq: int, state: RobotState, d: Decision, version: int,
            rejected: int, path_tick: int) -> RobotStatus:
    goal = np.asarray(d.goal if d.goal is not None else (state.x, state.y), dtype=np.float64)
    return RobotStatus(stamp=stamp, seq=seq, robot_id=robot_id, tick=k, x=state.x, y=state.y, theta=state.theta,
                       v=d.v, w=d.w, phase=d.phase, task_id=d.task_id, goal=goal,
                       waypoint=np.asarray(d.waypoint, dtype=np.float64), set_index=d.set_index, map_version=version,
                       holds=d.holds, priority=d.priority, rejected=rejected, blocked_by=d.blocked_by,
                       yielding_to=d.yielding_to, path_tick=path_tick, arrival_distance_m=d.arrival_distance_m)
