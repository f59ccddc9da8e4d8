"""Closed loop: the exact unicycle with worst-case disturbances, the local planner and the
controller follow a grid path; the guarantees of the design are checked at every tick."""

from __future__ import annotations

import heapq
import math
from pathlib import Path

import numpy as np
import pytest

from fleet import unicycle
from fleet.config import FleetConfig
from robot_agent import design as dz
from robot_agent.controller import Controller
from robot_agent.local_planner import LocalPlanner

SHARED = Path(__file__).resolve().parents[2].parent / "shared"


@pytest.fixture(scope="module")
def cfg() -> FleetConfig:
    return FleetConfig()


@pytest.fixture(scope="module")
def des(cfg) -> dz.Design:
    return dz.design_controller(cfg)


# ----------------------------------------------------------------- a tiny world of our own


def _room(R: float) -> np.ndarray:
    """A 4 m x 3 m room (rows = y) with walls round it, one inner wall and a pillar."""
    occ = np.zeros((60, 80), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[:40, 30:33] = True  # wall from the bottom, gap above it
    occ[25:35, 55:60] = True  # pillar
    return occ


def _inflate(occ: np.ndarray, R: float, r_f: float) -> np.ndarray:
    """Vertices: no obstacle cell centre within r_f of the cell centre (brute force)."""
    rows, cols = occ.shape
    rr, cc = np.nonzero(occ)
    free = np.ones_like(occ)
    yy, xx = np.mgrid[0:rows, 0:cols]
    for r, c in zip(rr, cc):
        free &= (yy - r) ** 2 + (xx - c) ** 2 > (r_f / R) ** 2 * (1 + 1e-9)
    return free


def _dijkstra(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """8-connected shortest path; a diagonal needs both orthogonal neighbours free."""
    rows, cols = free.shape
    dist = {start: 0.0}
    prev: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(0.0, start)]
    while heap:
        d, u = heapq.heappop(heap)
        if u == goal:
            break
        if d > dist[u]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == dc == 0:
                    continue
                v = (u[0] + dr, u[1] + dc)
                if not (0 <= v[0] < rows and 0 <= v[1] < cols) or not free[v]:
                    continue
                if dr and dc and not (free[u[0] + dr, u[1]] and free[u[0], u[1] + dc]):
                    continue
                nd = d + math.hypot(dr, dc)
                if nd < dist.get(v, math.inf):
                    dist[v], prev[v] = nd, u
                    heapq.heappush(heap, (nd, v))
    assert goal in dist, "no path"
    path = [goal]
    while path[-1] != start:
        path.append(prev[path[-1]])
    return path[::-1]


def _clearance(p: np.ndarray, occ_centres: np.ndarray, R: float) -> float:
    """Distance from p to the nearest obstacle cell (a square of side R)."""
    d = np.maximum(np.abs(occ_centres - p) - R / 2, 0.0)
    return float(np.sqrt((d**2).sum(axis=1)).min())


def run_closed_loop(des, cfg, path_xy, pose, rng, occ_centres=None, max_ticks=20000, settle_ticks=60):
    """Drive to the goal; assert the tick-by-tick guarantees; return a summary."""
    R = cfg.grid.resolution_m
    lp = LocalPlanner(path_xy, des, R)
    ctl = Controller(des, cfg)
    x, y, th = pose
    tube = des.safety.tube_m
    tube_sets = max(des.extended_radii(s.theta_deg)[-1] for s in des.sets)
    entered = False
    worst_z = worst_z_sets = 0.0
    min_clear = math.inf
    ticks = 0
    settled = 0
    goal = lp.goal
    while ticks < max_ticks:
        tgt = lp.update(x, y, th)
        z = dz.virtual_point(x, y, th, des.b)
        dzw = float(np.hypot(*(z - tgt.w_curr)))
        # The tube holds at every tick, and once z is inside the sets it never leaves them.
        assert dzw <= tube + 1e-12, (ticks, dzw)
        entered = entered or dzw <= tube_sets
        if entered:
            assert dzw <= tube_sets + 1e-12, (ticks, dzw)
            worst_z_sets = max(worst_z_sets, dzw)
        worst_z = max(worst_z, dzw)
        assert float(np.hypot(x - tgt.w_curr[0], y - tgt.w_curr[1])) <= tube + des.b + 1e-12
        if occ_centres is not None:
            min_clear = min(min_clear, _clearance(np.array([x, y]), occ_centres, R))
        if tgt.done:
            # (10): once done, the robot stays within C = sqrt(2) R of the goal.
            assert math.hypot(x - goal[0], y - goal[1]) <= math.sqrt(2) * R
            settled += 1
            if settled > settle_ticks:
                break
        out = ctl.step(x, y, th, tgt.w_prev, tgt.w_curr)
        assert out.feasible, (ticks, out.reason)
        assert abs(out.v) <= des.v_max and abs(out.w) <= des.w_max
        d_v, d_w = unicycle.sample_worst_case_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w)
        x, y, th = (float(a) for a in unicycle.step(x, y, th, out.v, out.w, d_v, d_w, des.T_s))
        ticks += 1
    assert settled > settle_ticks, f"did not reach the goal in {max_ticks} ticks"
    return {
        "ticks": ticks,
        "worst_z": worst_z,
        "worst_z_sets": worst_z_sets,
        "min_clearance": min_clear,
        "clipped": ctl.stats.clipped,
        "end": (x, y),
    }


@pytest.mark.parametrize("seed", [0, 1])
def test_closed_loop_on_a_room(des, cfg, seed):
    R = cfg.grid.resolution_m
    occ = _room(R)
    free = _inflate(occ, R, cfg.grid.inflation_radius_m)
    start, goal = (10, 10), (50, 70)
    assert free[start] and free[goal]
    cells = _dijkstra(free, start, goal)
    path_xy = (np.array(cells)[:, ::-1] + 0.5) * R  # (row, col) -> (x, y) centres
    rr, cc = np.nonzero(occ)
    occ_centres = (np.stack([cc, rr], axis=1) + 0.5) * R
    rng = np.random.default_rng(seed)
    # Start anywhere in the start cell, any heading.
    pose = (path_xy[0, 0] + rng.uniform(-R / 2, R / 2), path_xy[0, 1] + rng.uniform(-R / 2, R / 2),
            rng.uniform(-np.pi, np.pi))
    out = run_closed_loop(des, cfg, path_xy, pose, rng, occ_centres)
    length = float(np.hypot(*np.diff(path_xy, axis=0).T).sum())
    # Progress: no slower than 60 % of v_max on average over the whole route (turns included).
    assert out["ticks"] * des.T_s < length / (0.6 * des.v_max) + 10
    # Safety: the body (footprint disk) never touches an obstacle cell.
    assert out["min_clearance"] >= cfg.robot.footprint_radius_m
    assert out["worst_z_sets"] <= max(des.extended_radii(s.theta_deg)[-1] for s in des.sets)


def test_closed_loop_on_the_paper_map(des, cfg):
    try:
        from robot_agent.planner import path_to_world, plan  # built by another helper
        from fleet.grid import GridGraph
        from fleet.mapio import read_ros_map
    except ImportError as exc:
        pytest.skip(f"robot_agent.planner / fleet.grid not available yet: {exc}")
    yaml_path = SHARED / "maps" / "paper-factory" / "map.yaml"
    if not yaml_path.exists():
        pytest.skip(f"paper map not found at {yaml_path}")
    m = read_ros_map(yaml_path)
    grid = GridGraph.from_occupancy(m, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    start_xy, goal_xy = np.array([0.0, 0.0]), np.array([-1.95, -9.5])
    s_rc = tuple(int(v) for v in grid.world_to_cell(start_xy)[0])
    g_rc = tuple(int(v) for v in grid.world_to_cell(goal_xy)[0])
    assert bool(grid.is_vertex(np.array([s_rc]))[0]), "the paper's start (0, 0) is not a vertex"
    if not bool(grid.is_vertex(np.array([g_rc]))[0]):
        g_rc = grid.nearest_vertex(g_rc, reachable_from=s_rc)
        assert g_rc is not None
    res = plan(grid.vertices, s_rc, g_rc)
    assert res.ok, res.reason
    path_xy = np.asarray(path_to_world(grid, res.cells), dtype=float)
    rng = np.random.default_rng(7)
    out = run_closed_loop(des, cfg, path_xy, (0.0, 0.0, 0.0), rng, max_ticks=int(600 / des.T_s))
    assert math.hypot(out["end"][0] - path_xy[-1, 0], out["end"][1] - path_xy[-1, 1]) <= math.sqrt(2) * cfg.grid.resolution_m
