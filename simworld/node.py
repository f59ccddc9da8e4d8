"""The world process: steps the pymunk world, publishes states, scans and the clock, and
applies the robots' commands, behind an onboard watchdog per robot.

Lockstep (the default): tick k is published, then the world waits until every live robot
has sent its command for k, the map server has merged k and, if some robot reported to it
at k-1 (its command says so), the scheduler has finished k-1 (see docs/architecture.md). Realtime: the world keeps the wall-clock pace and uses
whatever commands have arrived; a robot that is late misses the tick.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np
import zenoh

from fleet.config import FleetConfig
from fleet.messages import (Clock, Collision, Command, MapDelta, Obstacles, Reports, RobotState, Scan, SchedulerTick)
from fleet.runtime.node import Node
from simworld.physics import World


@dataclass
class CommandSlot:
    """The last valid command of one robot, for the watchdog."""

    v: float = 0.0
    w: float = 0.0
    tick: int = -1  # tick the command was computed for
    seq: int = -1
    stamp: float = -1.0
    watchdog: bool = True  # stopped until a fresh command stream arrives
    stopped_at: int = -1  # the tick at which the watchdog last stopped the robot


@dataclass
class LockstepGate:
    """What the world still waits for before it may step tick k (pure bookkeeping)."""

    tick: int
    robots: set[int]
    need_map: bool = True
    need_scheduler: bool = True
    cmds: set[int] = field(default_factory=set)
    reports: set[int] = field(default_factory=set)  # robots whose command of this tick says they reported
    map_version: int | None = None
    tasks: np.ndarray | None = None

    def done(self, gone: set[int]) -> bool:
        return (self.robots - gone).issubset(self.cmds) and not (self.need_map and self.map_version is None) \
            and not (self.need_scheduler and self.tasks is None)

    def missing(self, gone: set[int]) -> str:
        parts = [f"robot {r}" for r in sorted(self.robots - gone - self.cmds)]
        if self.need_map and self.map_version is None:
            parts.append("map server")
        if self.need_scheduler and self.tasks is None:
            parts.append("scheduler")
        return ", ".join(parts)


def run_world(session: zenoh.Session, namespace: str, cfg: FleetConfig, world: World, duration_s: float,
              lockstep: bool, stop: threading.Event, log: logging.Logger, *, wait_for: tuple[str, ...] = (),
              start_timeout_s: float = 60.0, wall_clock: Callable[[], float] = time.monotonic,
              sleep: Callable[[float], None] = time.sleep, progress: Callable[[float], None] | None = None) -> int:
    """Run the world for ``duration_s`` simulated seconds (``inf``: until stopped).

    ``wait_for`` lists liveliness tokens (``map_server``, ``scheduler``, ``robot/3``) that
    must exist before tick 0. Returns the number of ticks run.
    """
    node = Node(session, namespace, "world", log, stop)
    dt = cfg.controller.sample_time_s
    scan_every = max(1, round(1.0 / (cfg.lidar.rate_hz * dt)))
    cmd_timeout_ticks = max(1, math.ceil(cfg.world.cmd_timeout_s / dt - 1e-9))
    slots = {rid: CommandSlot() for rid in world.robot_ids()}
    seq = 0
    try:
        node.subscribe("robot/*/cmd")
        node.subscribe("map/delta")
        node.subscribe("scheduler/tick")
        node.subscribe_liveliness("**")
        node.declare_alive("world")
        alive: set[str] = set()
        # Robots whose token came (back) after tick 0: lockstep waits for them only once a
        # command of theirs arrives. A session that reconnects (a frozen robot thawed) holds
        # its token again before its subscriptions reach the router, so it misses the tick
        # the world is on, and waiting for it would cost lockstep_wait_s.
        rejoining: set[int] = set()
        started = [False]
        has_map = has_scheduler = False

        def drain(timeout_s: float, gate: LockstepGate | None) -> None:
            nonlocal has_map, has_scheduler
            item = node.get(timeout_s)
            while item is not None:
                key, payload = item
                if key.startswith("!alive/"):
                    name = key[len("!alive/"):]
                    (alive.add if payload == b"1" else alive.discard)(name)
                    rid = _robot_of(name)
                    if rid is not None and payload == b"1" and started[0]:
                        rejoining.add(rid)
                elif key.endswith("/cmd"):
                    cmd = node.decode(Command, key, payload)
                    if cmd is not None:
                        accept_command(key, cmd, gate)
                elif key == "map/delta":
                    delta = node.decode(MapDelta, key, payload)
                    if delta is not None and gate is not None and delta.tick == gate.tick:
                        gate.map_version = delta.version
                    if delta is not None:
                        map_version[0] = max(map_version[0], delta.version)
                elif key == "scheduler/tick":
                    st = node.decode(SchedulerTick, key, payload)
                    if st is not None:
                        tasks_seen[0] = st.tasks
                        if gate is not None and st.tick == gate.tick - 1:
                            gate.tasks = st.tasks
                item = node.get(0.0)

        map_version = [0]
        tasks_seen = [np.zeros((0, 2), np.int64)]
        obstacles_sent: list[tuple[bool, ...] | None] = [None]  # presence last published

        def accept_command(key: str, cmd: Command, gate: LockstepGate | None) -> None:
            slot = slots.get(cmd.robot_id)
            if slot is None or key != f"robot/{cmd.robot_id}/cmd":
                node.rejections.reject(key, f"command for robot {cmd.robot_id} on {key}")
                return
            if abs(cmd.v) > cfg.robot.v_max_mps + 1e-9 or abs(cmd.w) > cfg.robot.w_max_radps + 1e-9:
                node.rejections.reject(key, f"command ({cmd.v:.3f}, {cmd.w:.3f}) outside the input bounds")
                return
            # A command stream is accepted only if it is newer: stamps and sequence numbers
            # both grow, so a replayed or reordered old command is ignored.
            if cmd.tick < slot.tick or (cmd.tick == slot.tick and cmd.seq <= slot.seq) or cmd.tick > world.tick + 1:
                node.rejections.reject(key, f"stale or future command (tick {cmd.tick}, seq {cmd.seq})")
                return
            rejoining.discard(cmd.robot_id)  # a new command: its link works, wait for it from now on
            # After a watchdog stop only a fresh stream restarts the robot: commands computed
            # for a tick after the stop, and not already too old to be applied. (Not "for the
            # current tick": in realtime a link slower than one period delivers every command
            # a tick late, and such a robot would never start again.)
            if slot.watchdog and (cmd.tick <= slot.stopped_at or world.tick - cmd.tick >= cmd_timeout_ticks):
                return
            slot.v, slot.w, slot.tick, slot.seq, slot.stamp = cmd.v, cmd.w, cmd.tick, cmd.seq, cmd.stamp
            slot.watchdog = False
            if gate is not None and cmd.tick == gate.tick:
                gate.cmds.add(cmd.robot_id)
                if cmd.report:
                    gate.reports.add(cmd.robot_id)

        # Wait for every process the run needs before tick 0.
        deadline = wall_clock() + start_timeout_s
        while not stop.is_set() and not set(wait_for).issubset(alive):
            if wall_clock() > deadline:
                log.error("gave up waiting for %s", ", ".join(sorted(set(wait_for) - alive)))
                return 0
            drain(0.05, None)
        log.info("starting: %d robots, %s, %.1f s", len(slots), "lockstep" if lockstep else "realtime", duration_s)
        n_ticks = int(round(duration_s / dt)) if math.isfinite(duration_s) else None
        prev_robots: tuple[int, ...] = tuple(sorted(r for r in slots if f"robot/{r}" in alive))
        prev_reports: tuple[int, ...] = ()  # robots that reported to the scheduler at the previous tick
        t0 = wall_clock()
        last_stats = t0
        started[0] = True
        while not stop.is_set() and (n_ticks is None or world.tick < n_ticks):
            k = world.tick
            stamp = world.t_s
            scan_tick = k % scan_every == 0
            for rid in world.robot_ids():
                truth = world.truth(rid)
                slot = slots[rid]
                if scan_tick:
                    ranges = world.scan(rid)
                    seq += 1
                    node.put(f"world/robot/{rid}/scan", Scan(
                        stamp=stamp, seq=seq, robot_id=rid, tick=k, x=truth.x, y=truth.y, theta=truth.theta,
                        angle_min=0.0, angle_increment=2 * math.pi / len(ranges), range_min=cfg.lidar.range_min_m,
                        range_max=cfg.lidar.range_max_m, ranges=ranges.astype(np.float32)))
                seq += 1
                node.put(f"world/robot/{rid}/state", RobotState(
                    stamp=stamp, seq=seq, robot_id=rid, tick=k, x=truth.x, y=truth.y, theta=truth.theta, v=truth.v,
                    w=truth.w, scan=scan_tick, watchdog=slot.watchdog,
                    collisions=int(world.robot_collisions(rid)) if hasattr(world, "robot_collisions") else 0))
            obs = world.obstacles()
            present = tuple(o.present for o in obs)
            # Ground truth for the log's figures: at the LiDAR rate, and at once when a box
            # appears or vanishes (every tick would be a tenth of all messages for nothing).
            if obs and (scan_tick or present != obstacles_sent[0]):
                obstacles_sent[0] = present
                seq += 1
                node.put("world/obstacles", Obstacles(
                    stamp=stamp, seq=seq, tick=k, kinds=tuple(o.kind for o in obs),
                    xy=np.array([[o.x, o.y] for o in obs], np.float32),
                    size=np.array([o.size if o.kind == "box" else (o.radius, o.radius) for o in obs], np.float32),
                    present=np.array([o.present for o in obs], np.uint8)))
            if prev_reports:
                seq += 1
                node.put("world/reports", Reports(stamp=max(0.0, stamp - dt), seq=seq, tick=k - 1, robots=prev_reports),
                         drop=False)
            seq += 1
            robots_now = tuple(sorted(r for r in slots if f"robot/{r}" in alive)) if k == 0 else prev_robots
            node.put("world/clock", Clock(stamp=stamp, seq=seq, tick=k, dt_s=dt, lockstep=lockstep, scan=scan_tick,
                                          map_version=map_version[0], robots=robots_now,
                                          tasks=np.asarray(tasks_seen[0], np.int64).reshape(-1, 2)), drop=False)
            if lockstep:
                # Wait for every live robot, also one that was late last tick and is back.
                # A map server or scheduler that is gone (its token deleted) is not waited for:
                # the robots run degraded without the map server, and waiting lockstep_wait_s
                # per tick for a process that is not there would all but stop the world.
                gate = LockstepGate(tick=k, robots={r for r in slots if f"robot/{r}" in alive and r not in rejoining},
                                    need_map="map_server" in wait_for and scan_tick and "map_server" in alive,
                                    need_scheduler="scheduler" in wait_for and bool(prev_reports)
                                    and "scheduler" in alive)
                waited_from = wall_clock()
                while not stop.is_set():
                    gone = {r for r in slots if f"robot/{r}" not in alive}
                    gate.need_map = gate.need_map and "map_server" in alive
                    gate.need_scheduler = gate.need_scheduler and "scheduler" in alive
                    if gate.done(gone):
                        break
                    if wall_clock() - waited_from > cfg.world.lockstep_wait_s:
                        log.warning("tick %d: stepping without %s (late)", k, gate.missing(gone))
                        break
                    drain(0.02, gate)
                prev_robots = tuple(sorted(gate.cmds))
                prev_reports = tuple(sorted(gate.reports))
            else:
                target = t0 + (k + 1) * dt
                while not stop.is_set():
                    remaining = target - wall_clock()
                    if remaining <= 0:
                        break
                    drain(min(remaining, 0.01), None)
                prev_robots = tuple(sorted(r for r in slots if slots[r].tick == k))
            commands = {}
            for rid, slot in slots.items():
                # The onboard watchdog: a command older than the timeout stops the robot.
                if slot.tick < 0 or k - slot.tick >= cmd_timeout_ticks:
                    if not slot.watchdog and slot.tick >= 0:
                        log.warning("watchdog: robot %d has no command since tick %d; stopping it", rid, slot.tick)
                        slot.stopped_at = k
                    slot.watchdog = True
                if not slot.watchdog:
                    commands[rid] = (slot.v, slot.w)
            result = world.step(commands)
            for c in result.collisions:
                seq += 1
                log.warning("collision %s: robot %d with %s at (%.2f, %.2f)", c.kind, c.robot_id, c.other, c.x, c.y)
                node.put("world/collision", Collision(stamp=c.t_s, seq=seq, tick=result.tick, kind=c.kind,
                                                      robot_id=c.robot_id, other=c.other, x=c.x, y=c.y), drop=False)
            if progress is not None:
                progress(world.t_s)
            if wall_clock() - last_stats >= 5.0:
                node.publish_stats(world.t_s)
                last_stats = wall_clock()
        wall = wall_clock() - t0
        log.info("done: %d ticks, %.1f s simulated in %.1f s wall (x%.1f)", world.tick, world.t_s, wall,
                 world.t_s / wall if wall > 0 else float("inf"))
        node.publish_stats(world.t_s, final=True)
        return world.tick
    finally:
        node.close()


def _robot_of(token: str) -> int | None:
    """The robot id of a liveliness token name ``robot/N``, else None."""
    head, _, tail = token.partition("/")
    return int(tail) if head == "robot" and tail.isdigit() else None
