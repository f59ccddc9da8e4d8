"""The map server: holds the one grid matrix M(k), merges every robot's ray batches,
publishes deltas, answers snapshot queries and persists its state.

Lockstep: on ``world/clock`` k it waits for the ray batches of tick k from every robot
the clock lists, merges them in robot-id order as one merge (version + 1) and publishes
the delta stamped with tick k; the world waits for that delta before it steps. Realtime:
every batch is merged as it comes.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any
from pathlib import Path
from collections.abc import Callable, Sequence

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.grid import GridGraph, encode_grid
from fleet.merge import MapMerger, RayLimits
from fleet.messages import (ANY, EVERY_STATUS, MAP_SERVER, Clock, MapDelta, MapSnapshot, MapVersion, RayBatch,
                            RobotStatus, alive_key, key_of, robot_of_token, robot_token, status_key_parts)
from fleet.runtime.node import Node
from fleet.runtime.routes import Routes, on_liveliness, on_message

SNAPSHOT_FILE = "map_snapshot.msgpack"
#: Wall seconds between two questions to the world for the fleet's map version, until one is answered.
ASK_VERSION_EVERY_S = 0.5
#: Ticks of poses kept per robot for the origin check of its ray batches.
POSE_HISTORY = 16
#: A delta carries the content hash when its version is a multiple of this.
HASH_EVERY = 10
#: Inbox items handled per pass of the loop before the merges run (a flood cannot starve them).
DRAIN_MAX = 256


def fetch_map_version(session: zenoh.Session, namespace: str, timeout_s: float) -> MapVersion | None:
    """Ask the world for the highest map version the fleet has seen; None if no world answers."""
    try:
        for reply in session.get(f"{namespace}/{key_of(MapVersion)}", timeout=timeout_s):
            if reply.ok is not None:
                return MapVersion.decode(reply.ok.payload.to_bytes())
    except Exception:
        return None
    return None


class MapServerProcess:
    """The map server as a process: one ``on_<message>`` method per message it takes, the
    wiring to keys in :attr:`routes`, the merge itself in :class:`MapMerger`."""

    def __init__(self, session: zenoh.Session, namespace: str, cfg: FleetConfig, grid: GridGraph,
                 state_dir: Path | None, stop: threading.Event, log: logging.Logger,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self.session, self.namespace, self.cfg, self.grid = session, namespace, cfg, grid
        self.state_dir, self.stop, self.log, self.wall_clock = state_dir, stop, log, wall_clock
        self.node = Node(session, namespace, "map_server", log, stop)
        dt_s = cfg.controller.sample_time_s
        scan_every = max(1, round(1.0 / (cfg.lidar.rate_hz * dt_s)))
        # Lockstep merges tick k before the world steps it, so an honest batch is at most one
        # LiDAR period past the newest clock; four periods leave room for reordering.
        self.merger = MapMerger(grid, cfg.grid.free_margin_m, window_ticks=4 * scan_every + 4,
                                witness_ticks=round(cfg.map_server.witness_window_s / dt_s))
        self.limits = RayLimits(n_rays=cfg.lidar.n_rays, range_max_m=cfg.lidar.range_max_m,
                                origin_tolerance_m=cfg.robot.footprint_radius_m, speed_mps=cfg.robot.v_max_mps,
                                dt_s=dt_s)
        # Each robot's pose of recent ticks: {robot: {tick: (x, y)}}, from the world's states
        # (or, on a floor without a simulated world, from the robot's own statuses).
        self.poses: dict[int, dict[int, tuple[float, float]]] = {}
        self.state_seen: set[int] = set()  # robots whose ground truth (a row of the clock) has come
        self.status_subscriber: Any = None  # every tile's statuses, while they are the only poses
        self.newest_clock = -1  # the tick of the newest clock come
        # Lockstep: batches that came before the clock of their tick, {(robot, tick): (key, batch)}.
        self.early: dict[tuple[int, int], tuple[str, RayBatch]] = {}
        self.statuses_heard = 0
        self.realtime_tick: dict[int, int] = {}  # realtime: the tick of each robot's last batch taken
        self.realtime_batches: list[RayBatch] = []  # realtime: taken, merged at the end of the loop's pass
        self.seq = 0
        self.last_stamp_s = 0.0  # the newest clock's stamp (simulated s)
        self.lock = threading.Lock()  # the queryable runs on a Zenoh thread and reads the grid
        self.lockstep = True
        self.synced = False  # whether the versions have been checked against the fleet's (first clock)
        self.expect: dict[int, tuple[set[int], float]] = {}  # tick -> (robots, wall time the clock came)
        self.gone: set[int] = set()  # robots whose token went away (not: not yet seen)
        self.now_s = wall_clock()  # wall time of the current pass of the loop
        self.routes = Routes(self.node, {
            key_of(RayBatch, id=ANY): on_message(RayBatch, self.on_rays),
            key_of(Clock): on_message(Clock, self.on_clock),
            # Declared by hear_statuses, only while no clock names the robots' poses.
            EVERY_STATUS: on_message(RobotStatus, self.on_status, declare=False),
            alive_key(robot_token(ANY)): on_liveliness(self.on_robot_liveliness),
        })

    # ------------------------------------------------------------------ messages and queries
    def on_snapshot_query(self, query: zenoh.Query) -> None:
        with self.lock:
            snap = MapSnapshot(stamp=self.last_stamp_s, seq=self.seq, version=self.grid.version, tick=self.merger.tick,
                               hash=self.grid.content_hash(), blob=encode_grid(self.grid))
        query.reply(query.key_expr, snap.encode())

    def on_robot_liveliness(self, token: str, alive: bool) -> None:
        rid = robot_of_token(token)
        if rid is not None:
            (self.gone.discard if alive else self.gone.add)(rid)
            if not alive:
                self.log.info("robot %d is gone: its batches are not waited for", rid)

    def note_states(self, clock: Clock) -> None:
        """The world's ground truth (the clock's states): the poses ray origins are checked against."""
        for (rid, _, _), (x, y, _, _, _) in zip(clock.state_info.tolist(), clock.states.tolist()):
            self.state_seen.add(rid)
            self.note_pose(rid, clock.tick, x, y)

    def hear_statuses(self, on: bool) -> None:
        """Subscribe to every robot's status (``on``), or undeclare that subscription.

        Statuses give the ray origins' poses only where no clock has the robots' rows (a world
        from before the states rode in the clock). Once a clock has them, hearing every status
        only costs: one delivery per robot and tick, 300 a second with 30 robots, here and in
        the router (and across the mesh, from every router to this server's)."""
        if on and self.status_subscriber is None and self.session is not None:
            self.status_subscriber = self.node.subscribe(EVERY_STATUS)
            if self.state_seen:
                self.log.info("hearing the robots' statuses again: a clock came without the robots' poses")
        elif not on and self.status_subscriber is not None:
            self.node.undeclare(self.status_subscriber)
            self.status_subscriber = None
            self.log.info("the clock carries the robots' poses: no longer hearing their statuses")

    def on_status(self, key: str, status: RobotStatus) -> None:
        self.statuses_heard += 1
        parts = status_key_parts(key)
        if parts is not None and parts[0] == status.robot_id and status.robot_id not in self.state_seen:
            self.note_pose(status.robot_id, status.tick, status.x, status.y)

    def note_pose(self, rid: int, tick: int, x: float, y: float) -> None:
        hist = self.poses.setdefault(rid, {})
        if tick in hist or (hist and tick < max(hist) - POSE_HISTORY):
            return
        hist[tick] = (x, y)
        if len(hist) > POSE_HISTORY:
            del hist[min(hist)]

    def pose_for(self, rid: int, tick: int) -> tuple[int, float, float] | None:
        """The robot's known pose nearest to ``tick``: (tick, x, y), or None."""
        hist = self.poses.get(rid)
        if not hist:
            return None
        t = tick if tick in hist else min(hist, key=lambda t: abs(t - tick))
        x, y = hist[t]
        return t, x, y

    def on_clock(self, key: str, clock: Clock) -> None:
        self.note_states(clock)
        self.newest_clock = max(self.newest_clock, clock.tick)
        if clock.robots:
            self.hear_statuses(len(clock.state_info) == 0)
        self.merger.latest = max(self.merger.latest, clock.tick)
        self.lockstep = clock.lockstep
        self.last_stamp_s = max(self.last_stamp_s, clock.stamp)
        if not self.synced:
            self.continue_versions(clock.map_version, clock.tick, clock.stamp)
        if self.lockstep and clock.scan and clock.tick >= self.merger.tick:
            self.expect[clock.tick] = (set(clock.robots), self.now_s)
        for robot_tick in sorted(t for t in self.early if t[1] <= self.newest_clock):
            self.on_rays(*self.early.pop(robot_tick))

    def on_rays(self, key: str, batch: RayBatch) -> None:
        if key != key_of(RayBatch, id=batch.robot_id):
            self.node.rejections.reject(key, f"robot {batch.robot_id} published under another robot's key")
            return
        if not self.lockstep and not self.take_realtime(key, batch):
            return
        if self.lockstep and self.newest_clock < batch.tick <= self.newest_clock + (self.merger.window_ticks or 0):
            # The clock of its tick, with the robot's pose, has not come yet: the batch overtook
            # it on the way (two senders, one router: seen on a loaded machine). Checked against
            # an older pose it was refused, and the run was not the same seed's run any more.
            self.early[(batch.robot_id, batch.tick)] = (key, batch)
            return
        why = self.limits.check(batch, self.pose_for(batch.robot_id, batch.tick))
        if why is not None:
            self.node.rejections.reject(key, f"ray batch of robot {batch.robot_id}, tick {batch.tick}: {why}")
            # Counted as "done with the tick" with nothing to merge: a bad batch must not
            # make lockstep wait for one that will never come.
            batch = RayBatch(stamp=batch.stamp, seq=batch.seq, robot_id=batch.robot_id, tick=batch.tick)
        if self.lockstep:
            if batch.tick >= self.merger.tick and not self.merger.add(batch):
                self.node.rejections.reject(key, f"ray batch of robot {batch.robot_id} for tick {batch.tick}: more "
                                                 f"than {self.merger.window_ticks} ticks past {self.merger.latest}")
            return
        if len(batch.hit) == 0:
            return  # realtime: nothing to merge, so no delta and no version
        # Merged with the others that came with it (merge_realtime): one delta per pass of
        # the loop, not one per batch, which at 20 robots was 100 deltas a second, each to
        # every robot, and the server fell seconds behind.
        self.realtime_batches.append(batch)

    def merge_realtime(self) -> None:
        """Realtime: merge every batch taken since the last merge as one update, one delta."""
        batches, self.realtime_batches = self.realtime_batches, []
        if not batches:
            return
        with self.lock:
            cells, values, rays = self.merger.merge(batches)
        self.publish(cells, values, rays, max(b.tick for b in batches), max(b.stamp for b in batches),
                     batches=self.merger.last_batches)

    def take_realtime(self, key: str, batch: RayBatch) -> bool:
        """Realtime merges each batch as it comes, so the budgets that lockstep keeps through
        ``merger.pending`` are kept here: one batch per tick and robot, and only for ticks
        within the window around the newest clock (a tick far from the robot's known poses
        would widen the origin check's tolerance without bound). A flood of batches, empty
        ones included, was a merge, a delta and a version to every robot per batch."""
        window = self.merger.window_ticks or 0
        latest = self.merger.latest
        if batch.tick <= self.realtime_tick.get(batch.robot_id, -1) or abs(batch.tick - latest) > window:
            self.node.rejections.reject(key, f"ray batch of robot {batch.robot_id} for tick {batch.tick}: one per "
                                             f"tick and robot, within {window} ticks of {latest}")
            return False
        self.realtime_tick[batch.robot_id] = batch.tick
        return True

    # ------------------------------------------------------------------ the rest
    def publish(self, cells: np.ndarray, values: np.ndarray, rays: int, tick: int, stamp: float,
                full_hash: bool = False, batches: Sequence[tuple[int, int]] = ()) -> None:
        self.seq += 1
        grid = self.grid
        # The content hash costs a pass over the whole grid: send it every HASH_EVERY versions
        # (replicas check their own against it then), and an empty string in between.
        digest = grid.content_hash() if full_hash or grid.version % HASH_EVERY == 0 else ""
        delta = MapDelta(stamp=stamp, seq=self.seq, version=grid.version, tick=tick, cells=cells.astype(np.int32),
                         values=values.astype(np.uint8), hash=digest, rays=rays,
                         batches=np.array(batches, np.int64).reshape(-1, 2))
        # A replica cannot do without a delta: block rather than drop.
        self.node.put(key_of(MapDelta), delta, drop=False)

    def persist(self) -> None:
        if self.state_dir is None:
            return
        self.state_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.state_dir / (SNAPSHOT_FILE + ".tmp")
        with self.lock:
            tmp.write_bytes(encode_grid(self.grid))
        tmp.replace(self.state_dir / SNAPSHOT_FILE)  # atomic: a crash never leaves half a snapshot

    def ask_world_version(self) -> bool:
        """Ask the world for the fleet's map version and continue past it; False if no world answered."""
        answer = fetch_map_version(self.session, self.namespace, 1.0)
        if answer is None:
            return False
        self.continue_versions(answer.version, answer.tick, answer.stamp)
        return True

    def continue_versions(self, fleet_version: int | None, tick: int = 0, stamp: float = 0.0) -> None:
        """Make this server's versions follow every version the fleet has seen (``fleet_version``;
        None: nobody has seen any), at the world's ``tick`` and ``stamp``.

        A server restarted from its last snapshot (or from the prior map) is behind the
        versions its previous run published: the world knows the highest one seen (its
        answer to ``world/map_version``, and its clock). Jump past it with an empty delta
        carrying the full hash, so that versions stay monotonic, a replica still on the old
        numbering finds a gap (or a hash that differs) and reloads the snapshot, and lockstep
        robots waiting for the clock's version go on.
        """
        self.synced = True
        grid = self.grid
        if fleet_version is not None and fleet_version >= grid.version and fleet_version > 0:
            before = grid.version
            with self.lock:
                grid.version = fleet_version + 1
            self.publish(np.zeros(0, np.int32), np.zeros(0, np.uint8), 0, tick, stamp, full_hash=True)
            self.log.warning("the fleet has seen map version %d, this server started at %d: continuing at %d",
                             fleet_version, before, grid.version)

    def merge_ready_ticks(self) -> None:
        """Lockstep: merge tick k once every live robot the clock lists has sent its batch
        (or it is late beyond the lockstep wait), in tick order."""
        wait_s = self.cfg.world.lockstep_wait_s
        for tick in sorted(self.expect):
            robots, since = self.expect[tick]
            late = self.now_s - since > wait_s
            if not (self.merger.ready(tick, robots - self.gone) or late):
                break
            if late:
                self.log.warning("tick %d: merging without %s (late)", tick,
                                 sorted(robots - set(self.merger.pending.get(tick, {}))))
            with self.lock:
                cells, values, rays = self.merger.merge_tick(tick)
            del self.expect[tick]
            self.publish(cells, values, rays, tick, self.last_stamp_s, batches=self.merger.last_batches)

    def run(self) -> GridGraph:
        """Serve until ``stop`` is set; returns the final grid."""
        queryable = self.session.declare_queryable(f"{self.namespace}/{key_of(MapSnapshot)}", self.on_snapshot_query)
        try:
            self.routes.subscribe()
            self.hear_statuses(True)  # until a clock says where the robots are
            # Before the token: a world that runs already says which version the fleet is at,
            # and robots that see the token come back reload a snapshot past it. (Waiting for
            # the next clock instead could wait for ever: a lockstep world whose clock came
            # before this server's subscription waits for the robots, and they for the version.)
            self.ask_world_version()
            self.node.declare_alive(MAP_SERVER)
            self.log.info("serving the map: version %d, hash %s", self.grid.version, self.grid.content_hash()[:12])
            last_persist = last_stats = started = last_ask = self.wall_clock()
            while not self.stop.is_set():
                item = self.node.get(0.05)
                self.now_s = now = self.wall_clock()
                if not self.synced and now - last_ask >= ASK_VERSION_EVERY_S:
                    last_ask = now
                    self.ask_world_version()
                if not self.synced and now - started > self.cfg.world.lockstep_wait_s + 1.0:
                    self.continue_versions(None)  # no world runs: nobody has seen other versions
                if now - last_persist >= self.cfg.map_server.snapshot_interval_s:
                    self.persist()
                    last_persist = now
                if now - last_stats >= 5.0:
                    self.node.publish_stats(self.last_stamp_s)
                    last_stats = now
                # Everything queued, then the merges: realtime batches that came together make
                # one delta. Bounded, so that a flood cannot keep the merges from running.
                self.handle_queued(item)
            return self.finish()
        finally:
            queryable.undeclare()
            self.node.close()

    def handle_queued(self, item: tuple[str, bytes] | None) -> None:
        """Dispatch ``item`` and what is queued behind it (at most DRAIN_MAX), then merge."""
        handled = 0
        while item is not None:
            self.routes.dispatch(*item)
            handled += 1
            item = self.node.get(0.0) if handled < DRAIN_MAX else None
        self.merge_ready_ticks()
        self.merge_realtime()

    def finish(self) -> GridGraph:
        """After the stop: merge the realtime batches that came before it (they are the last
        rays of the run, and belong in the last snapshot), persist, and say so."""
        self.handle_queued(self.node.get(0.0))
        self.persist()
        self.node.publish_stats(self.last_stamp_s, final=True)
        self.log.info("stopped at version %d, hash %s", self.grid.version, self.grid.content_hash()[:12])
        return self.grid


def run_map_server(session: zenoh.Session, namespace: str, cfg: FleetConfig, grid: GridGraph,
                   state_dir: Path | None, stop: threading.Event, log: logging.Logger,
                   wall_clock: Callable[[], float] = time.monotonic) -> GridGraph:
    """Serve ``grid`` until ``stop`` is set; returns the final grid."""
    return MapServerProcess(session, namespace, cfg, grid, state_dir, stop, log, wall_clock).run()
