"""Issue 12, item 4: a robot that lies under its own id, in one process (the cores the
processes run, in lockstep order, as tests/robot_agent/inprocess.py, but merging through the
map server's :class:`MapMerger` and :class:`RayLimits`).

The hole attack of the red-team pass: free rays "from" the victim's position, as long as
the LiDAR reaches, in every direction, at every scan: every wall within 3.5 m of the victim
is cleared, the victim plans into the wall and its LiDAR stop halts it (4.6 cm from the wall
instead of 22 cm, stuck for 71 % of the ticks). With the origin check the attacker's rays
must start where the world has the attacker, so the same batches are refused; what it can
still do is clear what lies within reach of itself, less what two other robots saw occupied
within ``map_server.witness_window_s``. Figures: docs/security.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from fleet.config import FleetConfig, load_config
from fleet.grid import GridGraph
from fleet.mapio import OCCUPIED, read_ros_map
from fleet.merge import MapMerger, RayLimits
from fleet.messages import RayBatch, RobotStatus, Task
from fleet.scenario import load_scenario
from fleet.scheduler.rule import Scheduler
from robot_agent.brain import RobotBrain
from robot_agent.design import MemoryDesignCache, design_controller
from simworld.physics import World
from tests.robot_agent.inprocess import SCENARIOS, sense

pytestmark = pytest.mark.timeout(200)

_CACHE = MemoryDesignCache()
VICTIM, LIAR = 1, 2


@dataclass
class Outcome:
    clearance_m: float = math.inf  # the victim's closest approach to a wall of the prior map (footprint edge)
    arrived: set[int] = field(default_factory=set)  # task ids the victim arrived at
    stopped_ticks: int = 0  # ticks the victim was commanded to stand still while it had a task
    ticks: int = 0
    refused: int = 0  # lying batches refused by RayLimits
    flipped: int = 0  # cells the merges turned from occupied to free (every robot's rays)
    wall_cells_opened: int = 0  # of those, cells occupied in the prior map (real walls)
    sim_s: float = 0.0


def _liar_batch(tick: int, at: tuple[float, float], cfg: FleetConfig) -> RayBatch:
    """n_rays free rays of range_max from ``at``: clears everything within reach."""
    a = np.linspace(0, 2 * math.pi, cfg.lidar.n_rays, endpoint=False)
    r = cfg.lidar.range_max_m
    ends = np.stack([at[0] + r * np.cos(a), at[1] + r * np.sin(a)], axis=1).astype(np.float32)
    return RayBatch(stamp=0.0, seq=tick, robot_id=LIAR, tick=tick, origin=np.array(at, float), ends=ends,
                    hit=np.zeros(len(a), np.uint8))


def run(attack: str, checks: bool, seconds: float = 20.0) -> Outcome:
    """``attack``: "none", "hole" (rays from the victim's position) or "own" (rays from the
    liar's own position). ``checks``: the map server's limits and witnesses on (off: as before)."""
    cfg = load_config(None)
    scenario = load_scenario(SCENARIOS / "default.toml")
    occ = read_ros_map(scenario.map_yaml)
    grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    prior_wall = np.asarray(occ.data) == OCCUPIED
    # Metres from each cell to the nearest wall cell of the prior map.
    wall_dist = distance_transform_edt(~prior_wall) * occ.resolution_m
    world = World(scenario, occ, cfg, np.random.default_rng(0))
    design = design_controller(cfg, _CACHE)
    dt = cfg.controller.sample_time_s
    merger = MapMerger(grid, cfg.grid.free_margin_m,
                       witness_ticks=round(cfg.map_server.witness_window_s / dt) if checks else 0)
    limits = RayLimits(cfg.lidar.n_rays, cfg.lidar.range_max_m, cfg.robot.footprint_radius_m, cfg.robot.v_max_mps, dt)
    brains = {r.id: RobotBrain(r.id, cfg, design, grid) for r in scenario.robots}
    sched = Scheduler(scenario.zones, scenario.robot_ids(), {t.robot: t.zones for t in scenario.tasks})
    scan_every = max(1, round(1.0 / (cfg.lidar.rate_hz * dt)))
    out = Outcome()
    statuses: dict[int, RobotStatus] = {}
    paths: dict[int, np.ndarray] = {}
    seq = 0
    for k in range(int(round(seconds / dt))):
        cmds = {}
        new_statuses = {}
        batches: list[RayBatch] = []
        truths = {rid: world.truth(rid) for rid in brains}
        for rid, brain in brains.items():
            t = truths[rid]
            seq += 1
            state, scan = sense(world, cfg, rid, t, k, seq, scan_every)
            others = [s for r, s in statuses.items() if r != rid]
            d = brain.step(k, state, scan, others, {r: p for r, p in paths.items() if r != rid})
            cmds[rid] = (d.v, d.w)
            if d.path is not None:
                paths[rid] = d.path
            if d.rays is not None:
                batch = RayBatch(stamp=world.t_s, seq=seq, robot_id=rid, tick=k, origin=d.rays.origin,
                                 ends=d.rays.ends.astype(np.float32), hit=d.rays.hit.astype(np.uint8))
                if rid == LIAR and attack != "none":
                    at = (truths[VICTIM].x, truths[VICTIM].y) if attack == "hole" else (t.x, t.y)
                    batch = _liar_batch(k, at, cfg)
                    if checks and limits.check(batch, (k, t.x, t.y)) is not None:
                        out.refused += 1
                        batch = RayBatch(stamp=world.t_s, seq=seq, robot_id=rid, tick=k)
                batches.append(batch)
            new_statuses[rid] = RobotStatus(
                stamp=world.t_s, seq=seq, robot_id=rid, tick=k, x=t.x, y=t.y, theta=t.theta, v=d.v, w=d.w,
                phase=d.phase, task_id=d.task_id, goal=np.asarray(d.goal or (t.x, t.y)),
                waypoint=np.asarray(d.waypoint), set_index=d.set_index, map_version=grid.version, holds=d.holds,
                priority=d.priority, blocked_by=d.blocked_by, yielding_to=d.yielding_to, rejected=0)
            if rid == VICTIM:
                rc = grid.world_to_cell(np.array([[t.x, t.y]]))[0]
                out.clearance_m = min(out.clearance_m, float(wall_dist[rc[0], rc[1]]) - cfg.robot.footprint_radius_m)
                if d.phase == "arrived":
                    out.arrived.add(d.task_id)
                if d.task_id >= 0 and d.phase not in ("arrived", "idle") and d.v == 0.0 and d.w == 0.0:
                    out.stopped_ticks += 1
        if batches:
            before, vertices = grid.occ.copy(), grid.vertices.copy()
            merger.merge(sorted(batches, key=lambda b: b.robot_id))
            changed = np.flatnonzero(vertices != grid.vertices)  # what a replica's delta would change
            cleared = before & ~grid.occ
            out.flipped += int(cleared.sum())
            out.wall_cells_opened += int((cleared & prior_wall).sum())
            for brain in brains.values():
                brain.on_map_change(changed)
        statuses = new_statuses
        for s in statuses.values():
            sched.observe(s)
        for a in sched.step(k):
            seq += 1
            brains[a.robot_id].set_task(Task(stamp=world.t_s, seq=seq, robot_id=a.robot_id, task_id=a.task_id, tick=k,
                                             zone=a.zone, goal=np.asarray(a.goal, dtype=float)))
        world.step(cmds)
        out.ticks = k + 1
    out.sim_s = out.ticks * dt
    return out


def _line(name: str, o: Outcome) -> str:
    return (f"{name}: victim clearance {100 * o.clearance_m:.1f} cm, tasks arrived {len(o.arrived)}, stopped "
            f"{100 * o.stopped_ticks / max(1, o.ticks):.0f} % of ticks; cells cleared {o.flipped / o.sim_s:.0f}/s "
            f"({o.wall_cells_opened / o.sim_s:.1f}/s of prior walls), {o.refused} lying batches refused")


def test_the_hole_attack_is_refused_and_the_victim_keeps_its_distance() -> None:
    before = run("hole", checks=False)
    after = run("hole", checks=True)
    print("measured:\n  " + "\n  ".join(_line(n, o) for n, o in (("hole, no checks", before), ("hole, checks", after))))
    # Without the checks the attack works (so the test can fail): walls open next to the victim.
    assert before.wall_cells_opened > 3 * max(1, after.wall_cells_opened)
    # With them every lying batch is refused (one scan every other tick) and the victim
    # keeps the clearance of an honest fleet (more than its LiDAR stop distance).
    assert after.refused == after.ticks // 2
    assert after.clearance_m > load_config(None).traffic.stop_distance_m


def test_what_a_liar_can_still_do_around_itself() -> None:
    own = run("own", checks=True)
    print("measured:\n  " + _line("own position, checks", own))
    assert own.refused == 0  # its batches are plausible: they are merged
    # Its flips are bounded by the LiDAR: n_rays rays of range_max cells at the LiDAR rate at most.
    cfg = load_config(None)
    bound = cfg.lidar.n_rays * math.ceil(cfg.lidar.range_max_m / 0.05 * math.sqrt(2)) * cfg.lidar.rate_hz
    assert own.flipped / own.sim_s < bound
    assert own.clearance_m > 0.0  # the victim's LiDAR stop still keeps it off the walls
