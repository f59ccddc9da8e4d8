"""The robot process: turns its scans into rays for the map server, keeps a replica of
M(k), and runs the brain (planner, traffic rule, local planner, controller) once per tick.

Lockstep: tick k is processed when the world's clock k (which carries this robot's state
of k), its scan of k, a replica at the clock's map version, the statuses of tick k-1 of the
robots the clock lists on the floor tiles this robot hears (``Clock.tiles``,
:mod:`fleet.tiles`), the paths those statuses name (``path_tick``) and the task the clock
says exist have all arrived; then ray batch (on LiDAR ticks), path (after a replan),
status, report (when due, see :class:`~fleet.messages.Report`) and command of tick k are
published, in that order. Realtime: each clock is processed as it comes, with whatever
else has arrived.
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
from fleet.merge import merge_rays
from fleet.messages import (ANY, EVERY_STATUS, MAP_SERVER, Clock, Command, MapDelta, MapSnapshot, Path as PathMsg,
                            RayBatch, Report, RobotState, RobotStatus, Scan, Task, alive_key, key_of, replica_key,
                            robot_of_token, robot_token, status_key, status_key_parts, statuses_on)
from fleet.runtime.node import Node
from fleet.runtime.routes import Routes, on_liveliness, on_message
from fleet.tiles import Tile, TileSubscriptions, tile_of

from robot_agent.brain import DONE_PHASES, Decision, RobotBrain
from robot_agent.design import Design

#: Statuses kept per neighbour (ticks), enough for lockstep's k-1 and a little slack.
STATUS_HISTORY = 8
#: Paths kept per neighbour: the one its status of k-1 names, and newer ones that came early.
PATH_HISTORY = 4
#: Simulated seconds between two reports to the scheduler when nothing it acts on changed.
REPORT_PERIOD_S = 1.0
#: Wall seconds between two snapshot reloads while the replica stays behind the clock's version.
RESYNC_RETRY_S = 0.5
#: Simulated seconds after which a scan whose rays no map delta named counts as missed (MapLag).
MAP_LAG_GIVE_UP_S = 5.0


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


def expected_neighbours(clock: Clock, robot_id: int, heard: frozenset[Tile] | None) -> list[int]:
    """The robots whose statuses of tick k-1 a lockstep robot waits for at clock k: those
    the clock lists whose status of k-1 was published on a tile this robot hears
    (``heard``; None: every tile)."""
    tiles = {int(r): (int(tx), int(ty)) for r, tx, ty in clock.tiles}
    return [r for r in clock.robots if r != robot_id and (heard is None or tiles.get(r) in heard)]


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


class MapLag:
    """How soon this robot's rays come back merged: for each scan it sent rays of, the wall
    seconds from the scan reaching this robot to the first map delta that names the batch
    (``MapDelta.batches``) reaching it. The samples wait here until the next stats take them.

    A scan no delta names within ``give_up_ticks`` ticks (a lost batch or delta, a snapshot
    reload, the map server away) is counted as missed instead."""

    def __init__(self, robot_id: int, give_up_ticks: int) -> None:
        self.robot_id, self.give_up_ticks = robot_id, give_up_ticks
        self.came_s: dict[int, float] = {}  # tick -> wall s its scan reached this robot
        self.sent_s: dict[int, float] = {}  # tick -> the same, once its rays went out
        self.lags_s: list[float] = []
        self.missed = 0

    def scan_came(self, tick: int, t_s: float) -> None:
        self.came_s[tick] = t_s

    def rays_sent(self, tick: int) -> None:
        """The rays of ``tick``'s scan went to the map server: wait for the delta naming them."""
        t_s = self.came_s.pop(tick, None)
        if t_s is not None:
            self.sent_s[tick] = t_s

    def done(self, tick: int) -> None:
        """Tick ``tick`` is processed: forget the scans up to it that sent no rays, and give up
        on those sent more than ``give_up_ticks`` ago."""
        for k in [k for k in self.came_s if k <= tick]:
            del self.came_s[k]
        for k in [k for k in self.sent_s if k < tick - self.give_up_ticks]:
            del self.sent_s[k]
            self.missed += 1

    def merged(self, batches: np.ndarray, t_s: float) -> None:
        """A delta that merged ``batches`` ((robot id, tick) rows) reached this robot at ``t_s``."""
        if not self.sent_s or not len(batches):
            return
        for k in batches[batches[:, 0] == self.robot_id, 1].tolist():
            sent = self.sent_s.pop(int(k), None)
            if sent is not None:
                self.lags_s.append(t_s - sent)

    def take(self) -> tuple[np.ndarray, int]:
        """The lags (s) and the missed count since the last take, and start over."""
        out = np.asarray(self.lags_s, np.float64), self.missed
        self.lags_s, self.missed = [], 0
        return out


def fetch_snapshot(session: zenoh.Session, namespace: str, timeout_s: float) -> MapSnapshot | None:
    """Ask the map server for its full state; None if nobody answers in time."""
    for reply in session.get(f"{namespace}/{key_of(MapSnapshot)}", timeout=timeout_s):
        if reply.ok is not None:
            try:
                return MapSnapshot.decode(reply.ok.payload.to_bytes())
            except Exception:
                return None
    return None


class RobotProcess:
    """One robot as a process: one ``on_<message>`` method per message it takes, the wiring to
    keys in :attr:`routes`, and the tick in :meth:`lockstep_tick` / :meth:`process`."""

    #: This robot's copy of M(k) and its brain: made from the first snapshot (:meth:`load_map`).
    replica: Replica
    brain: RobotBrain

    def __init__(self, session: zenoh.Session, namespace: str, cfg: FleetConfig, robot_id: int, design: Design,
                 stop: threading.Event, log: logging.Logger, *, start_timeout_s: float = 60.0,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self.session, self.namespace, self.cfg, self.robot_id, self.design = session, namespace, cfg, robot_id, design
        self.stop, self.log, self.start_timeout_s, self.wall_clock = stop, log, start_timeout_s, wall_clock
        self.node = Node(session, namespace, f"robot{robot_id}", log, stop)
        self.token = robot_token(robot_id)
        self.replica_lock = threading.Lock()  # the replica queryable runs on a Zenoh thread
        self.states: dict[int, RobotState] = {}  # tick -> this robot's state (its row of the clock)
        self.scans: dict[int, Scan] = {}  # tick -> this robot's scan
        self.statuses: dict[int, dict[int, RobotStatus]] = {}  # robot -> {tick: status}
        self.paths: dict[int, dict[int, np.ndarray]] = {}  # robot -> {tick planned: way-points}
        self.path_ticks: dict[int, dict[int, np.ndarray]] = {}  # robot -> {tick planned: timing}, timed paths only
        self.my_path_tick = -1
        self.paths_given_up: set[tuple[int, int]] = set()  # (robot, path tick) waited for once in vain
        self.latest_task = -1  # the highest task id received
        self.pending_tasks: list[Task] = []  # lockstep: received, not yet named by a clock
        self.resynced_at_s = -math.inf  # wall time a missing map version last forced a snapshot
        self.clock: Clock | None = None
        self.clock_since_s = 0.0  # wall time the newest clock came
        self.waiting_since_s: float | None = None  # lockstep: wall time this robot began to wait, if it waits
        self.own_link_lost = False  # this robot's own token is gone (its link is down)
        self.lost_inputs_through = -1  # the last tick whose neighbours' inputs a lost link may have taken
        self.done_tick = -1
        self.seq = 0
        self.report_every = max(1, math.ceil(REPORT_PERIOD_S / cfg.controller.sample_time_s - 1e-9))
        self.last_report: tuple[int, tuple[int, bool]] | None = None  # (tick, what the scheduler saw)
        self.server_alive = True
        # Whether the replica holds rays merged by this robot alone since its last reload (the
        # map server was away): only then does the server's return call for a reload.
        self.own_merges = False
        self.now_s = wall_clock()  # wall time of the current pass of the loop
        # The statuses this robot hears: the tiles round it (fleet.tiles), subscribed here
        # and moved in process(); every tile at the start, and always with hear_every_robot.
        self.hear_all = cfg.traffic.hear_every_robot
        self.tiles = TileSubscriptions(cfg.traffic.tile_side_m, cfg.traffic.tile_hysteresis_m, cfg.hearing_reach)
        self.tile_subscribers: dict[Tile, object] = {}
        self.every_status_subscriber: object | None = None
        self.statuses_received = 0  # status samples delivered to this robot (benchmarks, tests)
        self.map_lag = MapLag(robot_id, math.ceil(MAP_LAG_GIVE_UP_S / cfg.controller.sample_time_s))
        self.routes = Routes(self.node, {
            key_of(Scan, id=robot_id): on_message(Scan, self.on_scan),
            key_of(Clock): on_message(Clock, self.on_clock),
            key_of(MapDelta): on_message(MapDelta, self.on_map_delta),
            EVERY_STATUS: on_message(RobotStatus, self.on_status, remote_only=True, declare=False),
            key_of(PathMsg, id=ANY): on_message(PathMsg, self.on_path, remote_only=True),
            key_of(Task, id=robot_id): on_message(Task, self.on_task),
            alive_key(MAP_SERVER): on_liveliness(self.on_map_server_liveliness),
            alive_key(robot_token(ANY)): on_liveliness(self.on_robot_liveliness),
        })

    # ------------------------------------------------------------------ messages and queries
    def on_scan(self, key: str, scan: Scan) -> None:
        if scan.robot_id == self.robot_id and scan.tick > self.done_tick:
            self.scans[scan.tick] = scan
            self.map_lag.scan_came(scan.tick, self.wall_clock())

    def on_clock(self, key: str, clock: Clock) -> None:
        # This robot's state is its row of the clock. With ROS 2 robots every robot's adapter
        # sends a clock of its own, naming that robot only, so the state is taken from any
        # clock that has it, not only from the newest.
        if clock.tick > self.done_tick:
            state = clock.robot_state(self.robot_id)
            if state is not None:
                self.states[clock.tick] = state
        if self.clock is None or clock.tick > self.clock.tick:
            self.clock, self.clock_since_s = clock, self.now_s

    def on_map_delta(self, key: str, delta: MapDelta) -> None:
        try:
            with self.replica_lock:
                changed = self.replica.apply(delta)
        except LookupError as exc:
            self.resync(str(exc))
        else:
            if changed is not None:
                self.brain.on_map_change(changed)
                self.map_lag.merged(delta.batches, self.wall_clock())

    def on_status(self, key: str, status: RobotStatus) -> None:
        self.statuses_received += 1
        tile = tile_of(status.x, status.y, self.cfg.traffic.tile_side_m)
        if status_key_parts(key) != (status.robot_id, tile):
            self.node.rejections.reject(key, f"status of robot {status.robot_id} in tile {tile} under another key")
            return
        hist = self.statuses.setdefault(status.robot_id, {})
        if status.tick in hist and hist[status.tick].seq == status.seq:
            return  # the same message twice: on a tile and on every tile, while both are subscribed
        # At most one status per tick and robot, and none far ahead of this robot's own clock:
        # statuses stamped with made-up future ticks would otherwise push the true ones out
        # (late ones are kept: a neighbour behind a slow link is still a neighbour).
        now = self.clock.tick if self.clock is not None else None
        if status.tick in hist or (now is not None and status.tick > now + STATUS_HISTORY):
            self.node.rejections.reject(key, f"status of robot {status.robot_id} for tick {status.tick} "
                                             f"(a second one, or more than {STATUS_HISTORY} ticks past {now})")
            return
        hist[status.tick] = status
        for t in [t for t in hist if t < status.tick - STATUS_HISTORY]:
            del hist[t]

    def on_path(self, key: str, path: PathMsg) -> None:
        if key == key_of(PathMsg, id=path.robot_id) and path.robot_id != self.robot_id:
            hist = self.paths.setdefault(path.robot_id, {})
            hist[path.tick] = path.points.astype(np.float64)
            timing = self.path_ticks.setdefault(path.robot_id, {})
            if len(path.ticks):
                timing[path.tick] = path.ticks
            for t in sorted(hist)[:-PATH_HISTORY]:
                del hist[t]
                timing.pop(t, None)

    def on_task(self, key: str, task: Task) -> None:
        if task.robot_id != self.robot_id:
            return
        self.latest_task = max(self.latest_task, task.task_id)
        if self.clock is not None and not self.clock.lockstep:
            self.brain.set_task(task)
        else:
            # Lockstep: a task takes effect at the tick whose clock names it, whenever it
            # happened to arrive.
            self.pending_tasks.append(task)

    def on_robot_liveliness(self, token: str, alive: bool) -> None:
        if token == self.token:
            # This robot's own token goes only with its own link, and every other token with
            # it. What the neighbours sent meanwhile is lost: their statuses and paths of the
            # ticks up to the first clock after the return are not waited for.
            if not alive:
                self.own_link_lost = True
            elif self.own_link_lost:
                self.own_link_lost = False
                self.lost_inputs_through = (self.clock.tick if self.clock is not None else 0) + 1
            return
        if not alive:
            # A robot that is gone is no neighbour: its body is an obstacle to the LiDAR now.
            # Its paths stay (the brain reads only those of robots with a status): a token
            # that went with a link and came back names the same path, which is not sent
            # again until its next replan, and lockstep would wait for it.
            gone_id = robot_of_token(token)
            if gone_id is not None:
                self.statuses.pop(gone_id, None)

    def on_map_server_liveliness(self, token: str, alive: bool) -> None:
        if alive and not self.server_alive:
            if self.own_merges:
                self.resync("the map server is back")
            else:
                # Already reloaded from the restarted server (its continuation delta came
                # first): a second snapshot now would only delay this robot's next tick.
                self.log.info("the map server is back; the replica is already on it (version %d)",
                              self.replica.version)
        elif not alive and self.server_alive:
            self.log.warning("the map server is gone: running on own rays at %.0f%% speed",
                             100 * self.cfg.traffic.degraded_speed_factor)
        self.server_alive = alive

    def on_replica_query(self, query: zenoh.Query) -> None:
        # For operators and tests: which map this robot drives on.
        with self.replica_lock:
            answer = {"version": self.replica.version, "hash": self.replica.grid.content_hash()}
        query.reply(query.key_expr, msgpack.packb(answer))

    # ------------------------------------------------------------------ the map
    def load_map(self, snapshot: MapSnapshot) -> None:
        """Start from the map server's ``snapshot``: the replica and the brain that plans on it."""
        self.replica = Replica(decode_grid(snapshot.blob), snapshot.version)
        self.brain = RobotBrain(self.robot_id, self.cfg, self.design, self.replica.grid)

    def resync(self, reason: str) -> None:
        """Reload the replica from a fresh snapshot (keep it when none comes)."""
        snapshot = fetch_snapshot(self.session, self.namespace, 2.0)
        if snapshot is None:
            self.log.warning("%s; no snapshot available, keeping the replica", reason)
            return
        with self.replica_lock:
            self.replica = Replica(decode_grid(snapshot.blob), snapshot.version)
        self.own_merges = False
        self.brain.grid = self.replica.grid
        self.brain.need_plan = True
        self.log.info("%s; replica reloaded at version %d", reason, snapshot.version)

    # ------------------------------------------------------------------ the loop
    def listen(self) -> None:
        """Subscribe to the routes' keys and, until the first ticks place this robot on its
        tiles (:meth:`move_tiles`), to every robot's status."""
        self.routes.subscribe()
        self.every_status_subscriber = self.node.subscribe(EVERY_STATUS, remote_only=True)

    def run(self) -> None:
        """Run until ``stop`` is set."""
        node, robot_id = self.node, self.robot_id
        try:
            if node.token_exists(self.token):
                raise FleetError(f"robot {robot_id} is already running in namespace {self.namespace!r}; refusing to "
                                 "start a second one", field="--id")
            self.listen()
            snapshot = None
            deadline = self.wall_clock() + self.start_timeout_s
            while snapshot is None and not self.stop.is_set():
                snapshot = fetch_snapshot(self.session, self.namespace, 1.0)
                if snapshot is None and self.wall_clock() > deadline:
                    raise FleetError(f"no map server answered on {self.namespace}/{key_of(MapSnapshot)} within "
                                     f"{self.start_timeout_s:.0f} s")
            if snapshot is None:
                return
            self.load_map(snapshot)
            node.declare_queryable(replica_key(robot_id), self.on_replica_query)
            node.declare_alive(self.token)
            self.log.info("robot %d up: map version %d, r_jn %.3f m, tube %.3f m", robot_id, snapshot.version,
                          self.design.max_radius, self.design.safety.tube_m)
            last_stats = self.wall_clock()
            while not self.stop.is_set():
                item = node.get(0.02)
                self.now_s = now = self.wall_clock()
                if now - last_stats >= 5.0:
                    self.publish_stats()
                    last_stats = now
                while item is not None:
                    self.routes.dispatch(*item)
                    item = node.get(0.0)
                if self.clock is None:
                    continue
                if self.clock.lockstep:
                    self.lockstep_tick(self.clock)
                elif self.states:
                    k = max(self.states)
                    if k > self.done_tick:
                        self.process(k, self.states[k])
            self.publish_stats(final=True)
            self.log.info("heard %d statuses of other robots in %d ticks (%s)", self.statuses_received,
                          self.done_tick + 1, "every tile" if self.hear_all else "the tiles round this robot")
        finally:
            node.close()

    def publish_stats(self, final: bool = False) -> None:
        lags_s, missed = self.map_lag.take()
        self.node.publish_stats(self.newest_stamp_s(), final, map_lag_s=lags_s, map_lag_missed=missed)

    def newest_stamp_s(self) -> float:
        return max([s.stamp for s in self.states.values()], default=0.0)

    def lockstep_tick(self, clock: Clock) -> None:
        """Process the clock's tick once everything it depends on has arrived (or is late)."""
        k, robot_id, now = clock.tick, self.robot_id, self.now_s
        if k <= self.done_tick or k not in self.states:
            return
        state = self.states[k]
        statuses, replica = self.statuses, self.replica
        waiting = []
        lost_paths: list[tuple[int, int]] = []
        if state.scan and k not in self.scans:
            waiting.append("scan")
        if self.server_alive and replica.version < clock.map_version:
            waiting.append(f"map version {clock.map_version}")
        if k > 0 and k > self.lost_inputs_through:
            expected = expected_neighbours(clock, robot_id, self.heard_on(k - 1))
            waiting += [f"status of robot {r}" for r in expected if k - 1 not in statuses.get(r, {})]
            named = [statuses[r][k - 1] for r in expected if k - 1 in statuses.get(r, {})]
            lost_paths = [rt for rt in missing_paths(named, self.paths) if rt not in self.paths_given_up]
            waiting += [f"path {t} of robot {r}" for r, t in lost_paths]
        want_task = next((int(t) for r, t in clock.tasks if int(r) == robot_id), -1)
        if want_task > self.latest_task:
            waiting.append(f"task {want_task}")
        # Waits run from the first tick waited on, not from the newest clock: a world that goes
        # on without this robot sends a clock every few tenths of a second, and a wait that
        # began again with each one never ran out (a path lost in a reconnection held a
        # thawed robot for 28 s).
        if waiting and self.waiting_since_s is None:
            self.waiting_since_s = self.clock_since_s
        since = self.clock_since_s if self.waiting_since_s is None else self.waiting_since_s
        if self.server_alive and replica.version < clock.map_version and now - since > 0.5 and \
                now - self.resynced_at_s >= RESYNC_RETRY_S:
            # The deltas that would bring the replica there are not coming (a missed
            # resync after the server came back): no merge can happen until this robot
            # acts, so fetch the snapshot now instead of waiting out the lockstep wait.
            # Again every RESYNC_RETRY_S, not once per tick: a snapshot reloaded just before
            # the server continued its versions is still behind, and once per tick would
            # then leave the robot waiting for a delta that was already sent.
            self.resynced_at_s = now
            self.resync(f"replica at version {replica.version}, the clock says {clock.map_version}")
            return
        if waiting and now - since < self.cfg.world.lockstep_wait_s:
            return
        self.waiting_since_s = None
        if waiting:
            self.log.warning("tick %d: going on without %s", k, ", ".join(waiting))
            if lost_paths:
                # A path is sent once, at its replan, and every status names it until the
                # next: one lost (a link down while it went) would cost the wait at every
                # tick until then. Waited for once; the neighbour is then taken without its path.
                self.paths_given_up.update(lost_paths)
        for task in sorted((t for t in self.pending_tasks if t.task_id <= want_task), key=lambda t: t.task_id):
            self.brain.set_task(task)
        self.pending_tasks[:] = [t for t in self.pending_tasks if t.task_id > want_task]
        self.process(k, state)

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def heard_on(self, tick: int) -> frozenset[Tile] | None:
        """The tiles the statuses of ``tick`` are heard on (None: every tile)."""
        return None if self.hear_all else self.tiles.heard_on(tick)

    def move_tiles(self, k: int, state: RobotState) -> None:
        """Subscribe to the tiles round this robot's pose of tick ``k`` (new ones first), then
        undeclare those it no longer needs. Called before the command of tick ``k``, so that the
        block is in place before any neighbour publishes its status of k+1."""
        if self.hear_all:
            return
        add, drop, drop_every = self.tiles.move(k, state.x, state.y)
        for tile in add:
            self.tile_subscribers[tile] = self.node.subscribe(statuses_on(tile), remote_only=True)
        for tile in drop:
            self.node.undeclare(self.tile_subscribers.pop(tile))
        if drop_every and self.every_status_subscriber is not None:
            self.node.undeclare(self.every_status_subscriber)
            self.every_status_subscriber = None

    def neighbours(self, k: int, state: RobotState) -> list[RobotStatus]:
        """The neighbours' statuses tick ``k`` uses: of tick k-1 in lockstep, else the newest."""
        side = self.cfg.traffic.tile_side_m
        if self.clock is not None and self.clock.lockstep:
            # Those on the tiles the statuses of k-1 are heard on: one from a tile this robot
            # no longer needs may still come in while it is being undeclared, or not.
            heard = self.heard_on(k - 1)
            return [s for s in (self.statuses[r][k - 1] for r in sorted(self.statuses)
                                if r != self.robot_id and k - 1 in self.statuses[r])
                    if heard is None or tile_of(s.x, s.y, side) in heard]
        # Realtime: the newest status of each neighbour, unless it is stale. A stale one out
        # of range is forgotten: it has left the tiles this robot hears (or is far anyway),
        # and is heard again when it comes back.
        others = []
        for r, hist in list(self.statuses.items()):
            if r == self.robot_id or not hist:
                continue
            newest = hist[max(hist)]
            if state.stamp - newest.stamp > self.cfg.traffic.neighbour_timeout_s:
                if not self.hear_all and math.hypot(newest.x - state.x, newest.y - state.y) > \
                        self.cfg.traffic.comm_radius_m:
                    del self.statuses[r]
                    continue
                newest = _silent(newest)
            others.append(newest)
        return others

    def process(self, k: int, state: RobotState) -> None:
        """Run the brain on tick ``k`` and publish rays, path, status, report and command."""
        node, robot_id, cfg, brain = self.node, self.robot_id, self.cfg, self.brain
        scan = self.scans.get(k) if state.scan else None
        others = self.neighbours(k, state)
        lockstep = self.clock is not None and self.clock.lockstep
        speed = 1.0 if self.server_alive else cfg.traffic.degraded_speed_factor
        stamp = state.stamp
        if state.scan:
            # Rays first: the map server (and so every robot) waits for them, and they need
            # nothing but the scan and the neighbours' positions. On a LiDAR tick the map
            # server waits for every robot's batch: an empty one if the scan was lost.
            seq = self.next_seq()
            if scan is not None:
                sensed = brain.sense(scan, others, state.x, state.y)
                batch = RayBatch(stamp=stamp, seq=seq, robot_id=robot_id, tick=k, origin=sensed.origin,
                                 ends=sensed.ends, hit=sensed.hit.astype(np.uint8))
            else:
                batch = RayBatch(stamp=stamp, seq=seq, robot_id=robot_id, tick=k)
            node.put(key_of(RayBatch, id=robot_id), batch, drop=False)
            if scan is not None and self.server_alive:
                self.map_lag.rays_sent(k)
        used = neighbour_paths(others, self.paths, lockstep=lockstep)
        used_ticks = neighbour_path_ticks(others, self.paths, self.path_ticks, lockstep=lockstep)
        decision = brain.step(k, state, scan, others, used, speed_factor=speed, path_ticks=used_ticks)
        if decision.rays is not None and not self.server_alive:
            # The map server is away: keep the replica going on this robot's own rays.
            # The same merge as the map server's (fleet.merge), on this robot's rays alone.
            with self.replica_lock:
                merge_rays(self.replica.grid, [decision.rays], cfg.grid.free_margin_m)
            self.own_merges = True
        if decision.path is not None:
            self.log.info("tick %d: planned %d way-points to (%.2f, %.2f)", k, len(decision.path),
                          *(decision.goal or (state.x, state.y)))
            # Before the status, which names it (path_tick): lockstep neighbours wait for it.
            self.my_path_tick = k
            node.put(key_of(PathMsg, id=robot_id), PathMsg(
                stamp=stamp, seq=self.next_seq(), robot_id=robot_id, tick=k,
                goal=np.asarray(decision.goal or (state.x, state.y), np.float64),
                points=decision.path.astype(np.float32),
                ticks=decision.path_ticks if decision.path_ticks is not None else np.zeros(0, np.int64)), drop=False)
        status = _status(robot_id, k, stamp, self.next_seq(), state, decision, self.replica.version,
                         node.rejections.total, self.my_path_tick)
        node.put(status_key(robot_id, tile_of(state.x, state.y, cfg.traffic.tile_side_m)), status)
        # The scheduler acts on a robot's task id and arrival only: it hears of each change
        # at once, and of the rest (pose, that the robot is alive) once a period.
        seen = (decision.task_id, decision.phase in DONE_PHASES)
        report = report_due(self.last_report, k, seen, self.report_every)
        if report:
            if self.last_report is None or self.last_report[1] != seen:
                _log_task_change(self.log, k, decision)
            self.last_report = (k, seen)
            # Before the command, which tells the world (and so the scheduler) it exists.
            node.put(key_of(Report, id=robot_id), Report(**{**_fields(status), "seq": self.next_seq()},
                                                        lockstep=self.clock is None or self.clock.lockstep,
                                                        latest_task_id=max(self.latest_task, status.task_id)),
                     drop=False)
        self.move_tiles(k, state)
        node.put(key_of(Command, id=robot_id), Command(stamp=stamp, seq=self.next_seq(), robot_id=robot_id, tick=k,
                                                  v=decision.v, w=decision.w, reason=decision.reason[:128],
                                                  report=report))
        self.done_tick = k
        self.map_lag.done(k)
        for table in (self.states, self.scans):
            for t in [t for t in table if t <= k]:
                del table[t]


def run_robot(session: zenoh.Session, namespace: str, cfg: FleetConfig, robot_id: int, design: Design,
              stop: threading.Event, log: logging.Logger, *, start_timeout_s: float = 60.0,
              wall_clock: Callable[[], float] = time.monotonic) -> None:
    """Run robot ``robot_id`` with the offline ``design`` of ``cfg`` (which passed
    :func:`~robot_agent.design.check_safety`) until ``stop`` is set."""
    RobotProcess(session, namespace, cfg, robot_id, design, stop, log, start_timeout_s=start_timeout_s,
                 wall_clock=wall_clock).run()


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
