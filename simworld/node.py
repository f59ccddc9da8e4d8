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
from fleet.messages import (ANY, EVERYTHING, MAP_SERVER, SCHEDULER, WORLD, Clock, Collision, Command, MapDelta,
                            MapVersion, Obstacles, Reports, Scan, SchedulerTick, alive_key, key_of, robot_of_token,
                            robot_token)
from fleet.tiles import Tile, tile_of
from fleet.runtime.node import Node
from fleet.runtime.routes import Routes, on_liveliness, on_message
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


#: Wall seconds a lockstep tick waits for a robot whose token came back (``rejoining``): enough
#: for one that heard the tick to answer (a tick of a healthy fleet takes about 10 ms), little
#: for one that missed it, which rejoins at a later tick.
REJOIN_WAIT_S = 0.2
#: In realtime, the least part of a period the robots get to answer a tick, from the moment the
#: world published it, when the world itself fell behind (``WorldProcess.wait_realtime``).
MIN_ANSWER_FRACTION = 0.5


class WorldProcess:
    """The world as a process: one ``on_<message>`` method per message it takes, the wiring to
    keys in :meth:`routes`, and the tick loop in :meth:`run` (publish, wait, step)."""

    def __init__(self, session: zenoh.Session, namespace: str, cfg: FleetConfig, world: World, lockstep: bool,
                 stop: threading.Event, log: logging.Logger, *, wait_for: tuple[str, ...] = (),
                 start_timeout_s: float = 60.0, wall_clock: Callable[[], float] = time.monotonic,
                 progress: Callable[[float], None] | None = None) -> None:
        self.node = Node(session, namespace, "world", log, stop)
        self.cfg, self.world, self.lockstep, self.stop, self.log = cfg, world, lockstep, stop, log
        self.wait_for, self.start_timeout_s, self.wall_clock, self.progress = wait_for, start_timeout_s, wall_clock, progress
        self.dt_s = cfg.controller.sample_time_s
        self.scan_every = max(1, round(1.0 / (cfg.lidar.rate_hz * self.dt_s)))
        self.cmd_timeout_ticks = max(1, math.ceil(cfg.world.cmd_timeout_s / self.dt_s - 1e-9))
        self.slots = {rid: CommandSlot() for rid in world.robot_ids()}
        self.seq = 0
        self.alive: set[str] = set()  # liveliness tokens held now
        # Whether this world has seen its own token: once it has, its going means this world's
        # own link is down (a lockstep tick is then held, wait_lockstep).
        self.saw_own_token = False
        # Robots whose token came (back) after tick 0: lockstep waits for them only once a
        # command of theirs arrives. A session that reconnects (a frozen robot thawed) holds
        # its token again before its subscriptions reach the router, so it misses the tick
        # the world is on, and waiting for it would cost lockstep_wait_s.
        self.rejoining: set[int] = set()
        # Robots stepped without since this wall time (late at every tick since), and those
        # dropped from the lockstep set for it (until their next command).
        self.silent_since: dict[int, float] = {}
        self.dropped: set[int] = set()
        self.started = False  # tick 0 has begun
        self.started_wall = 0.0  # wall time of tick 0
        self.slipped_ticks = 0  # realtime ticks whose schedule moved because the world itself was late
        self.slipped_s = 0.0  # wall seconds the schedule moved by, in all
        self._last_slip_log = -1e9
        self.map_version = 0  # the highest map version any delta carried
        self.tasks_seen: np.ndarray = np.zeros((0, 2), np.int64)  # the scheduler's latest (robot, task id) pairs
        self.obstacles_sent: tuple[bool, ...] | None = None  # presence last published
        self.gate: LockstepGate | None = None  # what the lockstep wait of the current tick still needs
        self.prev_robots: tuple[int, ...] = ()  # robots whose command of the previous tick arrived
        self.prev_reports: tuple[int, ...] = ()  # robots that reported to the scheduler at the previous tick
        # Each robot's floor tile at the previous tick's state: its status of that tick is
        # published under it, and the clock tells the robots (fleet.tiles).
        self.prev_tiles: dict[int, Tile] = {}
        self.routes = Routes(self.node, {
            key_of(Command, id=ANY): on_message(Command, self.on_command),
            key_of(MapDelta): on_message(MapDelta, self.on_map_delta),
            key_of(SchedulerTick): on_message(SchedulerTick, self.on_scheduler_tick),
            alive_key(EVERYTHING): on_liveliness(self.on_liveliness),
        })

    # ------------------------------------------------------------------ messages
    def on_liveliness(self, token: str, alive: bool) -> None:
        (self.alive.add if alive else self.alive.discard)(token)
        self.saw_own_token = self.saw_own_token or (alive and token == WORLD)
        rid = robot_of_token(token)
        if rid is not None and alive and self.started:
            self.rejoining.add(rid)

    def on_command(self, key: str, cmd: Command) -> None:
        slot = self.slots.get(cmd.robot_id)
        if slot is None or key != key_of(Command, id=cmd.robot_id):
            self.node.rejections.reject(key, f"command for robot {cmd.robot_id} on {key}")
            return
        if abs(cmd.v) > self.cfg.robot.v_max_mps + 1e-9 or abs(cmd.w) > self.cfg.robot.w_max_radps + 1e-9:
            self.node.rejections.reject(key, f"command ({cmd.v:.3f}, {cmd.w:.3f}) outside the input bounds")
            return
        # A command stream is accepted only if it is newer: stamps and sequence numbers
        # both grow, so a replayed or reordered old command is ignored.
        # At most one command per tick and robot: a second one for a tick already commanded
        # (a flood on the robot's own key) is dropped and counted.
        if cmd.tick <= slot.tick or cmd.tick > self.world.tick + 1:
            self.node.rejections.reject(key, f"stale or future command (tick {cmd.tick}, seq {cmd.seq})")
            return
        self.rejoining.discard(cmd.robot_id)  # a new command: its link works, wait for it from now on
        self.silent_since.pop(cmd.robot_id, None)
        if cmd.robot_id in self.dropped:
            self.dropped.discard(cmd.robot_id)
            self.log.warning("robot %d commands again (tick %d): back in the lockstep set", cmd.robot_id, cmd.tick)
        # After a watchdog stop only a fresh stream restarts the robot: commands computed
        # for a tick after the stop, and not already too old to be applied. (Not "for the
        # current tick": in realtime a link slower than one period delivers every command
        # a tick late, and such a robot would never start again.)
        if slot.watchdog and (cmd.tick <= slot.stopped_at or self.world.tick - cmd.tick >= self.cmd_timeout_ticks):
            return
        slot.v, slot.w, slot.tick, slot.seq, slot.stamp = cmd.v, cmd.w, cmd.tick, cmd.seq, cmd.stamp
        slot.watchdog = False
        gate = self.gate
        if gate is not None and cmd.tick == gate.tick:
            gate.cmds.add(cmd.robot_id)
            if cmd.report:
                gate.reports.add(cmd.robot_id)

    def on_map_delta(self, key: str, delta: MapDelta) -> None:
        if self.gate is not None and delta.tick == self.gate.tick:
            self.gate.map_version = delta.version
        self.map_version = max(self.map_version, delta.version)

    def on_map_version_query(self, query: zenoh.Query) -> None:
        """Tell a (restarted) map server the highest map version seen. Runs on a Zenoh thread:
        it only reads two ints the main loop writes."""
        answer = MapVersion(stamp=self.world.t_s, seq=self.seq, tick=self.world.tick, version=self.map_version)
        query.reply(query.key_expr, answer.encode())

    def on_scheduler_tick(self, key: str, done: SchedulerTick) -> None:
        self.tasks_seen = done.tasks
        if self.gate is not None and done.tick == self.gate.tick - 1:
            self.gate.tasks = done.tasks

    # ------------------------------------------------------------------ the tick loop
    def run(self, duration_s: float) -> int:
        """Run for ``duration_s`` simulated seconds (``inf``: until stopped); the ticks run."""
        try:
            self.declare()
            if not self.wait_for_processes():
                return 0
            return self.run_ticks(duration_s)
        finally:
            self.node.close()

    def declare(self) -> None:
        """Subscribe to the table's keys, answer ``world/map_version``, hold the token."""
        self.routes.subscribe()
        self.node.declare_queryable(key_of(MapVersion), self.on_map_version_query)
        self.node.declare_alive(WORLD)

    def live_robots(self) -> list[int]:
        return [r for r in self.slots if robot_token(r) in self.alive]

    def wait_for_processes(self) -> bool:
        """Wait for every process the run needs before tick 0; False if one never came."""
        deadline = self.wall_clock() + self.start_timeout_s
        while not self.stop.is_set() and not set(self.wait_for).issubset(self.alive):
            if self.wall_clock() > deadline:
                self.log.error("gave up waiting for %s", ", ".join(sorted(set(self.wait_for) - self.alive)))
                return False
            self.routes.drain(0.05)
        return True

    def run_ticks(self, duration_s: float) -> int:
        world = self.world
        self.log.info("starting: %d robots, %s, %.1f s", len(self.slots), "lockstep" if self.lockstep else "realtime",
                      duration_s)
        n_ticks = int(round(duration_s / self.dt_s)) if math.isfinite(duration_s) else None
        self.prev_robots = tuple(sorted(self.live_robots()))
        self.prev_reports = ()
        t0 = self.started_wall = self.wall_clock()
        last_stats = t0
        self.started = True
        barrier = 0 if self.lockstep else self.cfg.world.start_barrier_ticks
        while not self.stop.is_set() and (n_ticks is None or world.tick < n_ticks):
            k = world.tick
            scan_tick = k % self.scan_every == 0
            self.publish_tick(k, scan_tick)
            if self.lockstep:
                self.wait_lockstep(k, scan_tick)
            elif k < barrier:
                ended, complete = self.wait_start(k, t0 + k * self.dt_s)
                t0 = ended - (k + 1) * self.dt_s  # real time resumes from this tick's end
                if not complete:
                    barrier = k + 1  # a robot late past the wait: the barrier ends, as said in the log
                if k == barrier - 1 or (n_ticks is not None and k == n_ticks - 1):
                    self.log.info("start barrier: %d ticks in %.2f s wall (%.2f s of simulated time), real time "
                                  "from tick %d", k + 1, self.wall_clock() - self.started_wall, (k + 1) * self.dt_s,
                                  k + 1)
            else:
                t0 = self.wait_realtime(k, t0)
            self.step(k)
            if self.progress is not None:
                self.progress(world.t_s)
            if self.wall_clock() - last_stats >= 5.0:
                self.node.publish_stats(world.t_s)
                last_stats = self.wall_clock()
        wall = self.wall_clock() - self.started_wall
        self.log.info("done: %d ticks, %.1f s simulated in %.1f s wall (x%.1f)", world.tick, world.t_s, wall,
                      world.t_s / wall if wall > 0 else float("inf"))
        if self.slipped_ticks:
            self.log.warning("the world fell behind real time at %d ticks, by %.2f s in all: simulated time ran "
                             "that much behind the wall clock (this machine is too small for the fleet)",
                             self.slipped_ticks, self.slipped_s)
        self.node.publish_stats(world.t_s, final=True)
        return world.tick

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def publish_tick(self, k: int, scan_tick: bool) -> None:
        """Scans of tick ``k``, the obstacles, last tick's reports, then the clock with every state."""
        world, cfg, node = self.world, self.cfg, self.node
        stamp = world.t_s
        side = cfg.traffic.tile_side_m
        tiles_now: dict[int, Tile] = {}
        states, info = [], []
        for rid in world.robot_ids():
            truth = world.truth(rid)
            tiles_now[rid] = tile_of(truth.x, truth.y, side)
            if scan_tick:
                ranges = world.scan(rid)
                node.put(key_of(Scan, id=rid), Scan(
                    stamp=stamp, seq=self.next_seq(), robot_id=rid, tick=k, x=truth.x, y=truth.y, theta=truth.theta,
                    angle_min=0.0, angle_increment=2 * math.pi / len(ranges), range_min=cfg.lidar.range_min_m,
                    range_max=cfg.lidar.range_max_m, ranges=ranges.astype(np.float32)))
            states.append((truth.x, truth.y, truth.theta, truth.v, truth.w))
            info.append((rid, int(self.slots[rid].watchdog),
                         int(world.robot_collisions(rid)) if hasattr(world, "robot_collisions") else 0))
        obstacles = world.obstacles()
        present = tuple(o.present for o in obstacles)
        # Ground truth for the log's figures: at the LiDAR rate, and at once when a box
        # appears or vanishes (every tick would be a tenth of all messages for nothing).
        if obstacles and (scan_tick or present != self.obstacles_sent):
            self.obstacles_sent = present
            node.put(key_of(Obstacles), Obstacles(
                stamp=stamp, seq=self.next_seq(), tick=k, kinds=tuple(o.kind for o in obstacles),
                xy=np.array([[o.x, o.y] for o in obstacles], np.float32),
                size=np.array([o.size if o.kind == "box" else (o.radius, o.radius) for o in obstacles], np.float32),
                present=np.array([o.present for o in obstacles], np.uint8)))
        if self.prev_reports:
            node.put(key_of(Reports), Reports(stamp=max(0.0, stamp - self.dt_s), seq=self.next_seq(), tick=k - 1,
                                              robots=self.prev_reports), drop=False)
        robots_now = tuple(sorted(self.live_robots())) if k == 0 else self.prev_robots
        tiles = [(r, *self.prev_tiles[r]) for r in robots_now if r in self.prev_tiles] if k > 0 else []
        node.put(key_of(Clock), Clock(stamp=stamp, seq=self.next_seq(), tick=k, dt_s=self.dt_s,
                                      lockstep=self.lockstep, scan=scan_tick, map_version=self.map_version,
                                      robots=robots_now, tasks=np.asarray(self.tasks_seen, np.int64).reshape(-1, 2),
                                      tiles=np.asarray(tiles, np.int64).reshape(-1, 3),
                                      states=np.asarray(states, np.float64).reshape(-1, 5),
                                      state_info=np.asarray(info, np.int64).reshape(-1, 3)),
                 drop=False)
        self.prev_tiles = tiles_now

    def wait_lockstep(self, k: int, scan_tick: bool) -> None:
        """Wait for every live robot, also one that was late last tick and is back.

        A map server or scheduler that is gone (its token deleted) is not waited for: the
        robots run degraded without the map server, and waiting lockstep_wait_s per tick
        for a process that is not there would all but stop the world. While this world's
        own token is gone (its own link is down, and every token went with it), the tick is
        held until the link is back.
        """
        alive = self.alive
        gate = LockstepGate(tick=k, robots={r for r in self.live_robots() if r not in self.rejoining},
                            need_map=MAP_SERVER in self.wait_for and scan_tick and MAP_SERVER in alive,
                            need_scheduler=SCHEDULER in self.wait_for and bool(self.prev_reports)
                            and SCHEDULER in alive)
        self.gate = gate
        waited_from = self.wall_clock()
        held = False  # holding the tick while this world's own link is down
        try:
            # What is queued first, once a tick (each pass below ends with a drain): a gate with
            # nobody to wait for (every token gone with this world's own link) is done at
            # once, and the tokens that come back with the link would otherwise never be read.
            self.routes.drain(0.0)
            while not self.stop.is_set():
                if self.saw_own_token and WORLD not in alive:
                    # This world's own token is gone: its link to the fleet is, and every
                    # other token went with it. Stepping on would run the floor without the
                    # robots (each tick at once, nobody to wait for) until the link is back.
                    if not held:
                        held = True
                        self.log.warning("tick %d: this world's link to the router is down (its own token is "
                                         "gone): holding the tick until it is back", k)
                    self.routes.drain(0.02)
                    waited_from = self.wall_clock()
                    continue
                if held:
                    # What the robots, the map server and the scheduler sent this world for
                    # this tick while the link was down is lost: step it without them (the
                    # robots, whose tokens came back, rejoin as below, REJOIN_WAIT_S).
                    held = False
                    gate.robots.clear()
                    gate.need_map = gate.need_scheduler = False
                    self.log.warning("tick %d: the link is back; stepping this tick without what was lost, then "
                                     "waiting for the robots again", k)
                gone = {r for r in self.slots if robot_token(r) not in alive}
                gate.need_map = gate.need_map and MAP_SERVER in alive
                gate.need_scheduler = gate.need_scheduler and SCHEDULER in alive
                if gate.done(gone):
                    # A robot whose token came back is not in the gate (it may have missed
                    # this tick's clock), but it gets REJOIN_WAIT_S to answer (one dropped
                    # for its silence does not: it would slow every tick): with every
                    # robot rejoining after a lost link the world stepped on alone, 146
                    # ticks in the second one robot took to reload its replica.
                    rejoining = {r for r in self.rejoining if robot_token(r) in alive} - gate.cmds - self.dropped
                    if not rejoining or self.wall_clock() - waited_from >= REJOIN_WAIT_S:
                        break
                if self.wall_clock() - waited_from > self.cfg.world.lockstep_wait_s:
                    self.log.warning("tick %d: stepping without %s (late)", k, gate.missing(gone))
                    self.drop_silent(gate.robots - gone - gate.cmds, waited_from)
                    break
                self.routes.drain(0.02)
        finally:
            self.gate = None
        self.prev_robots = tuple(sorted(gate.cmds))
        self.prev_reports = tuple(sorted(gate.reports))

    def drop_silent(self, late: set[int], waited_from: float) -> None:
        """Drop from the lockstep set every robot in ``late`` that has now been silent for
        ``world.lockstep_drop_s``: it holds its token (so it is live) but sends nothing. It
        is waited for again from its next command (as a rejoining robot); said once."""
        now = self.wall_clock()
        for rid in sorted(late):
            since = self.silent_since.setdefault(rid, waited_from)
            if now - since >= self.cfg.world.lockstep_drop_s and rid not in self.dropped:
                self.dropped.add(rid)
                self.rejoining.add(rid)
                self.log.warning("robot %d holds its token but has sent no command for %.1f s: dropped from the "
                                 "lockstep set until it commands again", rid, now - since)

    def wait_start(self, k: int, began: float) -> tuple[float, bool]:
        """A start-barrier tick of a realtime run: wait for every live robot's command of tick
        ``k`` and for the period that ``began`` (wall s) to end, whichever is later, but no
        longer than ``world.lockstep_wait_s`` from the barrier's start in all (a live robot
        that sends nothing must not hold the start for ever). Returns the wall time it ended
        and whether every live robot's command came."""
        gate = LockstepGate(tick=k, robots=set(self.live_robots()), need_map=False, need_scheduler=False)
        self.gate = gate
        try:
            while not self.stop.is_set():
                now = self.wall_clock()
                gone = {r for r in self.slots if robot_token(r) not in self.alive}
                if now >= began + self.dt_s and gate.done(gone):
                    complete = True
                    break
                if now - self.started_wall > self.cfg.world.lockstep_wait_s:
                    self.log.warning("tick %d: the start barrier ends without %s (late past world.lockstep_wait_s)",
                                     k, gate.missing(gone))
                    complete = False
                    break
                self.routes.drain(0.005)
            else:
                complete = False
        finally:
            self.gate = None
        self.prev_robots = tuple(sorted(r for r in self.slots if self.slots[r].tick == k))
        return self.wall_clock(), complete

    def wait_realtime(self, k: int, t0: float) -> float:
        """Use what has arrived until tick ``k``'s wall-clock end; returns the wall time of
        tick 0 the schedule now runs from (``t0`` unless it moved).

        Called right after tick ``k`` is published. A world whose own step and casts ran past
        the tick's end would give the robots no time at all, and catching up would step them
        blind for several ticks: instead the robots always get :data:`MIN_ANSWER_FRACTION` of
        a period, and the schedule moves by what that costs (simulated time then runs behind
        the wall clock, as a simulator's real-time factor drops below 1). Counted in
        ``slipped_ticks`` and ``slipped_s``, and logged."""
        target = t0 + (k + 1) * self.dt_s
        floor = self.wall_clock() + MIN_ANSWER_FRACTION * self.dt_s
        if target < floor:
            self.slipped_ticks += 1
            self.slipped_s += floor - target
            t0 += floor - target
            target = floor
            if floor - self._last_slip_log >= 5.0:
                self._last_slip_log = floor
                self.log.warning("tick %d: the world is behind real time (%d ticks so far, %.2f s in all); the "
                                 "robots still get %.0f ms to answer", k, self.slipped_ticks, self.slipped_s,
                                 1000 * MIN_ANSWER_FRACTION * self.dt_s)
        while not self.stop.is_set():
            remaining = target - self.wall_clock()
            if remaining <= 0:
                break
            self.routes.drain(min(remaining, 0.01))
        self.prev_robots = tuple(sorted(r for r in self.slots if self.slots[r].tick == k))
        return t0

    def step(self, k: int) -> None:
        """Apply the commands behind the onboard watchdog, step the physics, report contacts."""
        commands = {}
        for rid, slot in self.slots.items():
            # The onboard watchdog: a command older than the timeout stops the robot.
            if slot.tick < 0 or k - slot.tick >= self.cmd_timeout_ticks:
                if not slot.watchdog and slot.tick >= 0:
                    self.log.warning("watchdog: robot %d has no command since tick %d; stopping it", rid, slot.tick)
                    slot.stopped_at = k
                slot.watchdog = True
            if not slot.watchdog:
                commands[rid] = (slot.v, slot.w)
        result = self.world.step(commands)
        for contact in result.collisions:
            seq = self.next_seq()
            self.log.warning("collision %s: robot %d with %s at (%.2f, %.2f)", contact.kind, contact.robot_id,
                             contact.other, contact.x, contact.y)
            self.node.put(key_of(Collision), Collision(stamp=contact.t_s, seq=seq, tick=result.tick,
                                                       kind=contact.kind, robot_id=contact.robot_id,
                                                       other=contact.other, x=contact.x, y=contact.y), drop=False)


def run_world(session: zenoh.Session, namespace: str, cfg: FleetConfig, world: World, duration_s: float,
              lockstep: bool, stop: threading.Event, log: logging.Logger, *, wait_for: tuple[str, ...] = (),
              start_timeout_s: float = 60.0, wall_clock: Callable[[], float] = time.monotonic,
              progress: Callable[[float], None] | None = None) -> int:
    """Run the world for ``duration_s`` simulated seconds (``inf``: until stopped).

    ``wait_for`` lists liveliness tokens (``map_server``, ``scheduler``, ``robot/3``) that
    must exist before tick 0. Returns the number of ticks run.
    """
    return WorldProcess(session, namespace, cfg, world, lockstep, stop, log, wait_for=wait_for,
                        start_timeout_s=start_timeout_s, wall_clock=wall_clock, progress=progress).run(duration_s)
