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
from pathlib import Path
from collections.abc import Callable

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.grid import GridGraph, encode_grid
from fleet.messages import Clock, MapDelta, MapSnapshot, RayBatch
from fleet.runtime.node import Node

SNAPSHOT_FILE = "map_snapshot.msgpack"
#: A delta carries the content hash when its version is a multiple of this.
HASH_EVERY = 10


class MapMerger:
    """The pure part of the map server: which batches to merge when, in which order."""

    def __init__(self, grid: GridGraph, free_margin_m: float = 0.0) -> None:
        self.grid = grid
        self.free_margin_m = free_margin_m
        self.tick = 0  # the next tick to merge
        self.pending: dict[int, dict[int, RayBatch]] = {}  # tick -> robot -> batch

    def add(self, batch: RayBatch) -> None:
        self.pending.setdefault(batch.tick, {})[batch.robot_id] = batch

    def ready(self, tick: int, expected: set[int]) -> bool:
        return expected.issubset(self.pending.get(tick, {}))

    def merge(self, batches: list[RayBatch]) -> tuple[np.ndarray, np.ndarray, int]:
        """Merge ``batches`` (in the order given) as one update; returns (cells, values, rays)."""
        batches = [b for b in batches if len(b.hit)]
        if batches:
            origins = np.concatenate([np.broadcast_to(b.origin, (len(b.hit), 2)) for b in batches])
            ends = np.concatenate([b.ends.astype(np.float64) for b in batches])
            hit = np.concatenate([b.hit.astype(bool) for b in batches])
            changed = self.grid.update(origins, ends, hit, free_margin_m=self.free_margin_m)
        else:
            changed = self.grid.update(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool))
        cells, values = self.grid.delta(changed)
        return cells, values, sum(len(b.hit) for b in batches)

    def merge_tick(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Merge every batch of ``tick`` in robot-id order and forget older ticks."""
        batches = self.pending.pop(tick, {})
        for old in [t for t in self.pending if t < tick]:
            del self.pending[old]
        self.tick = tick + 1
        return self.merge([batches[r] for r in sorted(batches)])


def run_map_server(session: zenoh.Session, namespace: str, cfg: FleetConfig, grid: GridGraph,
                   state_dir: Path | None, stop: threading.Event, log: logging.Logger,
                   wall_clock: Callable[[], float] = time.monotonic) -> GridGraph:
    """Serve ``grid`` until ``stop`` is set; returns the final grid."""
    node = Node(session, namespace, "map_server", log, stop)
    merger = MapMerger(grid, cfg.grid.free_margin_m)
    seq = 0
    last_stamp = 0.0
    lock = threading.Lock()  # the queryable runs on a Zenoh thread and reads the grid

    def on_query(query: zenoh.Query) -> None:
        with lock:
            snap = MapSnapshot(stamp=last_stamp, seq=seq, version=grid.version, tick=merger.tick,
                               hash=grid.content_hash(), blob=encode_grid(grid))
        query.reply(query.key_expr, snap.encode())

    def publish(cells: np.ndarray, values: np.ndarray, rays: int, tick: int, stamp: float,
                full_hash: bool = False) -> None:
        nonlocal seq
        seq += 1
        # The content hash costs a pass over the whole grid: send it every HASH_EVERY versions
        # (replicas check their own against it then), and an empty string in between.
        digest = grid.content_hash() if full_hash or grid.version % HASH_EVERY == 0 else ""
        delta = MapDelta(stamp=stamp, seq=seq, version=grid.version, tick=tick, cells=cells.astype(np.int32),
                         values=values.astype(np.uint8), hash=digest, rays=rays)
        # A replica cannot do without a delta: block rather than drop.
        node.put("map/delta", delta, drop=False)

    def persist() -> None:
        if state_dir is None:
            return
        state_dir.mkdir(parents=True, exist_ok=True)
        tmp = state_dir / (SNAPSHOT_FILE + ".tmp")
        with lock:
            tmp.write_bytes(encode_grid(grid))
        tmp.replace(state_dir / SNAPSHOT_FILE)  # atomic: a crash never leaves half a snapshot

    def continue_versions(clock: Clock | None) -> None:
        """Make this server's versions follow every version the fleet has seen.

        A server restarted from its last snapshot (or from the prior map) is behind the
        versions its previous run published: the world's clock carries the highest one
        seen. Jump past it with an empty delta carrying the full hash, so that versions stay
        monotonic, a replica still on the old numbering finds a gap (or a hash that differs)
        and reloads the snapshot, and lockstep robots waiting for the clock's version go on.
        """
        nonlocal synced
        synced = True
        if clock is not None and clock.map_version >= grid.version and clock.map_version > 0:
            before = grid.version
            with lock:
                grid.version = clock.map_version + 1
            publish(np.zeros(0, np.int32), np.zeros(0, np.uint8), 0, clock.tick, clock.stamp, full_hash=True)
            log.warning("the fleet has seen map version %d, this server started at %d: continuing at %d",
                        clock.map_version, before, grid.version)

    synced = False  # whether the versions have been checked against the fleet's (first clock)
    queryable = session.declare_queryable(f"{namespace}/map/snapshot", on_query)
    try:
        node.subscribe("robot/*/rays")
        node.subscribe("world/clock")
        node.declare_alive("map_server")
        log.info("serving the map: version %d, hash %s", grid.version, grid.content_hash()[:12])
        node.subscribe_liveliness("robot/*")
        lockstep = True
        expect: dict[int, tuple[set[int], float]] = {}  # tick -> (robots, wall time the clock came)
        gone: set[int] = set()  # robots whose token went away (not: not yet seen)
        last_persist = wall_clock()
        last_stats = wall_clock()
        started = wall_clock()
        while not stop.is_set():
            item = node.get(0.05)
            now = wall_clock()
            if not synced and now - started > cfg.world.lockstep_wait_s + 1.0:
                continue_versions(None)  # no world runs: nobody has seen other versions
            if now - last_persist >= cfg.map_server.snapshot_interval_s:
                persist()
                last_persist = now
            if now - last_stats >= 5.0:
                node.publish_stats(last_stamp)
                last_stats = now
            if item is not None:
                key, payload = item
                if key.startswith("!alive/robot/"):
                    rid = _int_or_none(key.rsplit("/", 1)[-1])
                    if rid is not None:
                        (gone.discard if payload == b"1" else gone.add)(rid)
                        if payload != b"1":
                            log.info("robot %d is gone: its batches are not waited for", rid)
                elif key == "world/clock":
                    msg = node.decode(Clock, key, payload)
                    if msg is not None:
                        lockstep = msg.lockstep
                        last_stamp = max(last_stamp, msg.stamp)
                        if not synced:
                            continue_versions(msg)
                        if lockstep and msg.scan and msg.tick >= merger.tick:
                            expect[msg.tick] = (set(msg.robots), now)
                elif key.endswith("/rays"):
                    batch = node.decode(RayBatch, key, payload)
                    if batch is None:
                        continue
                    if key != f"robot/{batch.robot_id}/rays":
                        node.rejections.reject(key, f"robot {batch.robot_id} published under another robot's key")
                        continue
                    if lockstep:
                        if batch.tick >= merger.tick:
                            merger.add(batch)
                    else:
                        with lock:
                            cells, values, rays = merger.merge([batch])
                        publish(cells, values, rays, batch.tick, batch.stamp)
            # Lockstep: merge tick k once every live robot the clock lists has sent its batch
            # (or it is late beyond the lockstep wait), in tick order.
            for tick in sorted(expect):
                robots, since = expect[tick]
                if not (merger.ready(tick, robots - gone) or now - since > cfg.world.lockstep_wait_s):
                    break
                if now - since > cfg.world.lockstep_wait_s:
                    log.warning("tick %d: merging without %s (late)", tick, sorted(robots - set(merger.pending.get(tick, {}))))
                with lock:
                    cells, values, rays = merger.merge_tick(tick)
                del expect[tick]
                publish(cells, values, rays, tick, last_stamp)
        persist()
        node.publish_stats(last_stamp, final=True)
        log.info("stopped at version %d, hash %s", grid.version, grid.content_hash()[:12])
        return grid
    finally:
        queryable.undeclare()
        node.close()


def _int_or_none(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None
