"""The safety tube holds across replans (issue 11, item 2; docs/controller.md, "Replans").

The robot's own decision code (RobotBrain: smoothed, densified paths, the periodic and
map-change replans, new tasks) drives the exact unicycle (fleet.unicycle) under adversarial
disturbances held over each sample: every fixed corner of the box, corners alternating
tick by tick, and a greedy adversary that picks, each tick, the corner that takes z farthest
from the way-point tracked. Replans come every few ticks, on map changes near the path and
on goal changes. At every tick, and at 10 points within every sample (the arc integrated
exactly to each), ``||z - w_curr|| <= tube`` and ``||p - w_curr|| <= tube + b``.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable

import numpy as np
import pytest

from fleet import unicycle
from fleet.config import FleetConfig, load_config
from fleet.grid import GridGraph
from fleet.mapio import OCCUPIED, OccupancyMap
from fleet.messages import RobotState, Task
from robot_agent.brain import RobotBrain
from robot_agent.design import (
    Design,
    MemoryDesignCache,
    design_controller,
    virtual_point,
)

RES = 0.05
#: Points checked within each sample, at T_s i / SUBSTEPS for i = 1 .. SUBSTEPS.
SUBSTEPS = 10

Adversary = Callable[[int, float, float, float, float, float, np.ndarray], tuple[float, float]]


@pytest.fixture(scope="module")
def cfg() -> FleetConfig:
    return load_config(None)


@pytest.fixture(scope="module")
def design(cfg: FleetConfig) -> Design:
    return design_controller(cfg, MemoryDesignCache())


def _floor() -> OccupancyMap:
    """8 m x 6 m with walls round it and two pillars, so that paths bend and run at any angle."""
    data = np.zeros((120, 160), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    data[40:56, 50:62] = OCCUPIED  # x 2.5..3.1, y 2.0..2.8
    data[70:84, 100:108] = OCCUPIED  # x 5.0..5.4, y 3.5..4.2
    return OccupancyMap(data, RES, (0.0, 0.0))


def _vertex_points(grid: GridGraph, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random points (m) anywhere inside random vertex cells."""
    rr, cc = np.nonzero(grid.vertices)
    pick = rng.integers(0, rr.size, n)
    centres = grid.cell_to_world(np.stack([rr[pick], cc[pick]], axis=1))
    return centres + rng.uniform(-0.45 * RES, 0.45 * RES, centres.shape)


def _corners(cfg: FleetConfig) -> list[tuple[float, float]]:
    e_v, e_w = cfg.disturbance.eps_v, cfg.disturbance.eps_w
    return [(s_v * e_v, s_w * e_w) for s_v in (-1.0, 1.0) for s_w in (-1.0, 1.0)]


def _sub_points(x: float, y: float, th: float, v: float, w: float, d: tuple[float, float], T_s: float, b: float):
    """Poses and virtual points at T_s i / SUBSTEPS, i = 1 .. SUBSTEPS, of the exact arc."""
    ts = T_s * np.arange(1, SUBSTEPS + 1) / SUBSTEPS
    xs, ys, ths = unicycle.step(x, y, th, v, w, d[0], d[1], ts)
    return xs, ys, ths, virtual_point(xs, ys, ths, b)


def _adversaries(cfg: FleetConfig, design: Design) -> dict[str, Adversary]:
    corners = _corners(cfg)
    out: dict[str, Adversary] = {}
    for d in corners:
        name = "corner" + ("+" if d[0] > 0 else "-") + "v" + ("+" if d[1] > 0 else "-") + "w"
        out[name] = lambda k, x, y, th, v, w, wp, d=d: d
    out["alternating++/--"] = lambda k, x, y, th, v, w, wp: corners[3] if k % 2 == 0 else corners[0]
    out["alternating+-/-+"] = lambda k, x, y, th, v, w, wp: corners[2] if k % 2 == 0 else corners[1]

    def greedy(k, x, y, th, v, w, wp):
        def worst(d):
            z = _sub_points(x, y, th, v, w, d, design.T_s, design.b)[3]
            return float(np.hypot(z[:, 0] - wp[0], z[:, 1] - wp[1]).max())
        return max(corners, key=worst)

    out["greedy"] = greedy
    return out


def _drive(cfg: FleetConfig, design: Design, adversary: Adversary, events: Callable, seed: int,
           ticks: int) -> dict[str, float]:
    """Run one robot for ``ticks``; return the worst excesses over the tube (m) and counts."""
    grid = GridGraph.from_occupancy(_floor(), cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    rng = np.random.default_rng(seed)
    brain = RobotBrain(1, cfg, design, grid)
    start = _vertex_points(grid, rng, 1)[0]
    x, y, th = float(start[0]), float(start[1]), float(rng.uniform(-math.pi, math.pi))
    tube, b, T_s = design.safety.tube_m, design.b, design.T_s
    worst_z = worst_p = -math.inf
    worst_tick = -1
    moving = 0
    for k in range(ticks):
        events(k, brain, grid, rng, (x, y))
        state = RobotState(stamp=k * T_s, seq=k + 1, robot_id=1, tick=k, x=x, y=y, theta=th, v=0.0, w=0.0,
                           scan=False, collisions=0)
        d = brain.step(k, state, None, [])
        wp = np.asarray(d.waypoint, dtype=float)
        u = adversary(k, x, y, th, d.v, d.w, wp)
        xs, ys, ths, zs = _sub_points(x, y, th, d.v, d.w, u, T_s, b)
        z0 = virtual_point(x, y, th, b)
        dz = max(float(np.hypot(*(z0 - wp))), float(np.hypot(zs[:, 0] - wp[0], zs[:, 1] - wp[1]).max()))
        dp = max(math.hypot(x - wp[0], y - wp[1]), float(np.hypot(xs - wp[0], ys - wp[1]).max()))
        if dz - tube > worst_z:
            worst_z, worst_tick = dz - tube, k
        worst_p = max(worst_p, dp - (tube + b))
        moving += d.v != 0.0
        x, y, th = float(xs[-1]), float(ys[-1]), float(ths[-1])
    return {"excess_z_m": worst_z, "excess_p_m": worst_p, "tick": worst_tick, "plans": brain.plans,
            "moving": moving}


# ------------------------------------------------------------------ replan schedules


def _new_task(brain: RobotBrain, grid: GridGraph, rng: np.random.Generator, k: int) -> None:
    task_id = (brain.task.task_id + 1) if brain.task is not None else 1
    goal = _vertex_points(grid, rng, 1)[0]
    brain.set_task(Task(stamp=k * 0.1, seq=k + 1, robot_id=1, task_id=task_id, tick=k, zone="Z", goal=goal))


def every_few_ticks(k, brain, grid, rng, xy) -> None:
    """A replan every 1 to 5 ticks (as a map change within the horizon asks for), new goals on arrival."""
    if brain.task is None or brain.phase in ("arrived", "idle"):
        _new_task(brain, grid, rng, k)
    elif rng.integers(0, 5) == 0 or k % 5 == 0:
        brain.need_plan = True


def on_map_changes(k, brain, grid, rng, xy) -> None:
    """Obstacle evidence appears on the path 0.6 to 1.4 m ahead and vanishes again later."""
    if brain.task is None or brain.phase in ("arrived", "idle"):
        _new_task(brain, grid, rng, k)
        return
    route = brain.route
    if k % 4 == 0 and route is not None:
        path = route.planner.path
        ahead = np.hypot(path[:, 0] - xy[0], path[:, 1] - xy[1])
        near = np.flatnonzero((ahead > 0.6) & (ahead < 1.4))
        near = near[near > route.planner.index]
        if near.size:
            p = path[int(rng.choice(near))] + rng.uniform(-0.05, 0.05, 2)
            changed = grid.update(np.array([p - (0.2, 0.0)]), np.array([p]), np.array([True]))
            brain.on_map_change(changed)
    if k % 4 == 2:
        # Rays sweep an area ahead free again: old evidence goes, vertices open.
        ys = np.arange(0.3, 5.7, 0.02)
        x0 = float(rng.uniform(0.5, 6.5))
        origins = np.stack([np.full(ys.size, x0), ys], axis=1)
        ends = np.stack([np.full(ys.size, x0 + 1.0), ys], axis=1)
        keep = np.ones(ys.size, dtype=bool)
        static = np.array([[2.4, 3.2, 1.9, 2.9], [4.9, 5.5, 3.4, 4.3]])  # the pillars, with a rim
        for x_lo, x_hi, y_lo, y_hi in static:
            keep &= ~((ys >= y_lo) & (ys <= y_hi) & (x0 + 1.0 >= x_lo) & (x0 <= x_hi))
        brain.on_map_change(grid.update(origins[keep], ends[keep], np.zeros(int(keep.sum()), dtype=bool)))


def on_goal_changes(k, brain, grid, rng, xy) -> None:
    """A new task (a new goal) every 3 to 30 ticks, often before the last one is reached."""
    if brain.task is None or brain.phase in ("arrived", "idle") or rng.integers(0, 10) == 0 or k % 30 == 0:
        _new_task(brain, grid, rng, k)


SCHEDULES = {"every_few_ticks": every_few_ticks, "on_map_changes": on_map_changes, "on_goal_changes": on_goal_changes}
ADVERSARY_NAMES = ["corner-v-w", "corner-v+w", "corner+v-w", "corner+v+w", "alternating++/--", "alternating+-/-+", "greedy"]


def test_adversary_names_match_the_disturbance_box(cfg, design) -> None:
    # The parametrisation below names every adversary that _adversaries builds.
    assert sorted(_adversaries(cfg, design)) == sorted(ADVERSARY_NAMES)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("schedule", sorted(SCHEDULES))
@pytest.mark.parametrize("adversary", ADVERSARY_NAMES)
def test_the_tube_holds_through_replans(cfg, design, schedule, adversary) -> None:
    adv = _adversaries(cfg, design)[adversary]
    out = _drive(cfg, design, adv, SCHEDULES[schedule], seed=zlib.crc32(f"{schedule}/{adversary}".encode()), ticks=600)
    # The loop did what it is for: it moved and replanned many times. (The least of the 21
    # cases: 72 plans and 391 ticks moving with tcod's search, 53 and 262 with the compiled
    # one, whose equal-cost paths differ; both in on_map_changes / alternating++/--, where the
    # evidence dropped on the path ahead blocks the robot for stretches.)
    assert out["plans"] >= 40 and out["moving"] >= 200, out
    assert out["excess_z_m"] <= 1e-12, f"||z - w_curr|| left the tube by {out['excess_z_m'] * 1e3:.2f} mm: {out}"
    assert out["excess_p_m"] <= 1e-12, f"||p - w_curr|| exceeded tube + b by {out['excess_p_m'] * 1e3:.2f} mm: {out}"
