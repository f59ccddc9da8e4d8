"""A whole fleet in one process, for fast tests of the robots' decisions (not of the runtime).

It runs the same cores the processes run (World, GridGraph, RobotBrain, Scheduler) in the
lockstep order of docs/architecture.md, without Zenoh: statuses of tick k-1 feed tick k,
rays of a LiDAR tick are merged in robot-id order, the replica is the server's grid itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet.config import FleetConfig, load_config
from fleet.grid import GridGraph
from fleet.mapio import read_ros_map
from fleet.messages import RobotState, RobotStatus, Scan, Task
from fleet.scenario import Scenario, load_scenario
from fleet.scheduler.rule import Scheduler
from robot_agent.brain import RobotBrain
from robot_agent.design import MemoryDesignCache, design_controller
from simworld.physics import World

SCENARIOS = Path(__file__).resolve().parents[2] / "fleet" / "data" / "scenarios"
_CACHE = MemoryDesignCache()


@dataclass
class Trace:
    """What happened, per tick (m, s)."""

    positions: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    phases: dict[int, list[str]] = field(default_factory=dict)
    min_distance_m: float = math.inf
    collisions: list = field(default_factory=list)
    arrived: dict[int, set[int]] = field(default_factory=dict)  # robot -> task ids arrived
    unreachable: dict[int, set[int]] = field(default_factory=dict)  # robot -> task ids reported unreachable
    ticks: int = 0
    #: The tick at which each robot was last seen arriving (phase turned "arrived").
    arrival_tick: dict[int, int] = field(default_factory=dict)
    brains: dict = field(default_factory=dict)  # robot -> its RobotBrain at the end (stats)


def sense(world: World, cfg: FleetConfig, rid: int, t: Any, k: int, seq: int,
          scan_every: int) -> tuple[RobotState, Scan | None]:
    """What robot ``rid`` hears from the world at tick ``k``: its state from the truth ``t``,
    and a scan on the ticks of the LiDAR's rate (every ``scan_every`` ticks)."""
    state = RobotState(stamp=world.t_s, seq=seq, robot_id=rid, tick=k, x=t.x, y=t.y, theta=t.theta, v=t.v,
                       w=t.w, scan=k % scan_every == 0, collisions=0)
    if not state.scan:
        return state, None
    ranges = world.scan(rid)
    return state, Scan(stamp=world.t_s, seq=seq, robot_id=rid, tick=k, x=t.x, y=t.y, theta=t.theta, angle_min=0.0,
                       angle_increment=2 * math.pi / len(ranges), range_min=cfg.lidar.range_min_m,
                       range_max=cfg.lidar.range_max_m, ranges=ranges)


def run(scenario: Scenario | str, seconds: float, cfg: FleetConfig | None = None, seed: int = 0,
        stop_when_done: bool = True, probe=None, sched_out: list | None = None) -> Trace:
    """Run ``scenario`` (a Scenario or a file name in fleet/data/scenarios) for ``seconds`` of simulated time."""
    if isinstance(scenario, str):
        scenario = load_scenario(SCENARIOS / scenario)
    cfg = cfg or load_config(None)
    occ = read_ros_map(scenario.map_yaml, cfg.grid.resolution_m)
    grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    world = World(scenario, occ, cfg, np.random.default_rng(seed))
    design = design_controller(cfg, _CACHE)
    brains = {r.id: RobotBrain(r.id, cfg, design, grid) for r in scenario.robots}
    lists = {t.robot: t.zones for t in scenario.tasks}
    sched = Scheduler(scenario.zones, scenario.robot_ids(), lists)
    if sched_out is not None:
        sched_out.append(sched)
    dt = cfg.controller.sample_time_s
    scan_every = max(1, round(1.0 / (cfg.lidar.rate_hz * dt)))
    trace = Trace(positions={r: [] for r in brains}, phases={r: [] for r in brains}, arrived={r: set() for r in brains},
                  unreachable={r: set() for r in brains}, brains=brains)
    statuses: dict[int, RobotStatus] = {}
    paths: dict[int, np.ndarray] = {}
    path_ticks: dict[int, np.ndarray] = {}
    seq = 0
    n_ticks = int(round(seconds / dt))
    for k in range(n_ticks):
        cmds = {}
        new_statuses = {}
        batches = []
        truths = {rid: world.truth(rid) for rid in brains}
        ids = sorted(brains)
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                trace.min_distance_m = min(trace.min_distance_m, math.hypot(truths[a].x - truths[b].x,
                                                                            truths[a].y - truths[b].y))
        for rid, brain in brains.items():
            t = truths[rid]
            seq += 1
            state, scan = sense(world, cfg, rid, t, k, seq, scan_every)
            others = [s for r, s in statuses.items() if r != rid]
            d = brain.step(k, state, scan, others, {r: p for r, p in paths.items() if r != rid},
                           path_ticks={r: t for r, t in path_ticks.items() if r != rid})
            cmds[rid] = (d.v, d.w)
            if d.path is not None:
                paths[rid] = d.path
                if d.path_ticks is not None:
                    path_ticks[rid] = d.path_ticks
                else:
                    path_ticks.pop(rid, None)
            if d.rays is not None:
                batches.append(d.rays)
            new_statuses[rid] = RobotStatus(
                stamp=world.t_s, seq=seq, robot_id=rid, tick=k, x=t.x, y=t.y, theta=t.theta, v=d.v, w=d.w,
                phase=d.phase, task_id=d.task_id, goal=np.asarray(d.goal or (t.x, t.y)),
                waypoint=np.asarray(d.waypoint), set_index=d.set_index, map_version=grid.version, holds=d.holds,
                priority=d.priority, blocked_by=d.blocked_by, yielding_to=d.yielding_to, rejected=0,
                arrival_distance_m=d.arrival_distance_m)
            trace.positions[rid].append((t.x, t.y))
            trace.phases[rid].append(d.phase)
            if d.phase == "arrived":
                if trace.phases[rid][-2:-1] != ["arrived"]:
                    trace.arrival_tick[rid] = k
                trace.arrived[rid].add(d.task_id)
            if d.phase == "unreachable":
                trace.unreachable[rid].add(d.task_id)
        if batches:
            origins = np.concatenate([np.broadcast_to(b.origin, b.ends.shape) for b in batches])
            changed = grid.update(origins, np.concatenate([b.ends for b in batches]).astype(float),
                                  np.concatenate([b.hit for b in batches]), free_margin_m=cfg.grid.free_margin_m)
            grid.delta(changed)
            for brain in brains.values():
                brain.on_map_change(changed)
        statuses = new_statuses
        for s in statuses.values():
            sched.observe(s)
        for a in sched.step(k):
            seq += 1
            brains[a.robot_id].set_task(Task(stamp=world.t_s, seq=seq, robot_id=a.robot_id, task_id=a.task_id, tick=k,
                                             zone=a.zone, goal=np.asarray(a.goal, dtype=float)))
        if probe is not None:
            probe(k, world, grid, brains, batches)
        res = world.step(cmds)
        trace.collisions.extend(res.collisions)
        trace.ticks = k + 1
        if stop_when_done and lists and all(
                len(trace.arrived[r] | trace.unreachable[r]) >= len(lists.get(r, ()))
                and brains[r].phase in ("arrived", "unreachable", "idle")
                for r in brains):
            break
    return trace
