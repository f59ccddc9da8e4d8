"""References for benchmarks/bench_traffic.py, apart from the product: generated warehouse
layouts, the lower bound of each robot alone, and conflict-based search (CBS).

* **Warehouse**: parallel single-lane aisles (1.0 m between racks: one lane once inflated)
  joining two 2.4 m cross-aisles; robots start along the outer wall of one cross-aisle and
  are sent to random spots (seeded) along the outer wall of the other, so traffic meets
  head-on in the aisles.
* **Lower bound**: each robot alone on the inflated prior map at v_max. The inflation and the
  graph are built here from the map with scipy (a vertex is a cell with no evidence within
  ``R_F``, centre to centre; 8-connected, diagonals need both orthogonal neighbours, exact
  sqrt(2) lengths), and the shortest lengths come from ``scipy.sparse.csgraph.dijkstra``:
  nothing of the robots' code.
* **CBS** (Sharon et al. 2015) on the same graph in ticks, with the space-time planner's
  hold model (a step takes its length at v_max rounded up to ticks; two robots conflict when
  the cells they hold at one tick are closer than the separation). A conflict (a holds p_a,
  b holds p_b, tick t) splits into "b does not hold p_b at t" and "a holds no cell within the
  separation of p_b at t": every conflict-free solution satisfies one of the two, so the
  search is complete and, best first on the makespan, makespan-optimal. The low level is
  SIPP with the node's constraints as reservations. It gives up after a node budget.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from fleet.mapio import FREE, OCCUPIED, UNKNOWN, OccupancyMap, encode_map
from fleet.scenario import RobotSpec, Scenario, TaskList
from robot_agent.spacetime import (
    SpaceTimeParams,
    TableReservations,
    TimedPath,
    conflicts,
    distance_map,
    plan_spacetime,
    reservations_from_paths,
)

RES = 0.05


# ----------------------------------------------------------------------------- layouts
def warehouse(n_robots: int, seed: int, out_dir: Path, aisles: int | None = None) -> Scenario:
    """A warehouse of parallel single-lane aisles with ``n_robots`` and random tasks (seeded).

    Half the robots start along the south wall, half along the north wall; each is sent to a
    distinct random spot along the opposite wall.
    """
    rng = np.random.default_rng(seed)
    aisles = aisles or max(3, n_robots // 2 + 1)
    aisle_w, rack_w, aisle_len, cross_w, wall = 1.0, 1.0, 5.0, 2.4, 0.1
    width = wall * 2 + aisles * aisle_w + (aisles + 1) * rack_w
    height = wall * 2 + 2 * cross_w + aisle_len
    rows, cols = round(height / RES), round(width / RES)
    d = np.full((rows, cols), OCCUPIED, dtype=np.int8)

    def carve(x0: float, y0: float, x1: float, y1: float) -> None:
        d[round(y0 / RES):round(y1 / RES), round(x0 / RES):round(x1 / RES)] = FREE

    carve(wall, wall, width - wall, wall + cross_w)
    carve(wall, height - wall - cross_w, width - wall, height - wall)
    for k in range(aisles):
        x0 = wall + rack_w + k * (aisle_w + rack_w)
        carve(x0, wall + cross_w - 0.05, x0 + aisle_w, height - wall - cross_w + 0.05)
    name = f"warehouse_{n_robots}_s{seed}"
    out_dir.mkdir(parents=True, exist_ok=True)
    yaml_text, pgm = encode_map(OccupancyMap(d, RES, (0.0, 0.0)), image=f"{name}.pgm")
    (out_dir / f"{name}.pgm").write_bytes(pgm)
    (out_dir / f"{name}.yaml").write_text(yaml_text)
    # Spots along the outer walls, 1.0 m apart (more than the separation), 0.5 m from the wall.
    xs = np.arange(wall + 0.6, width - wall - 0.5, 1.0)
    south = [(float(x), wall + 0.5) for x in xs]
    north = [(float(x), height - wall - 0.5) for x in xs]
    n_s = (n_robots + 1) // 2
    if n_s > len(xs):
        raise ValueError(f"{n_robots} robots do not fit along {len(xs)} spots")
    starts_s = rng.choice(len(xs), n_s, replace=False)
    starts_n = rng.choice(len(xs), n_robots - n_s, replace=False)
    goals_n = rng.choice(len(xs), n_s, replace=False)
    goals_s = rng.choice(len(xs), n_robots - n_s, replace=False)
    robots, zones, tasks = [], {}, []
    for i in range(n_robots):
        rid = i + 1
        if i < n_s:
            sx, sy = south[starts_s[i]]
            gx, gy = north[goals_n[i]]
            theta = math.pi / 2
        else:
            sx, sy = north[starts_n[i - n_s]]
            gx, gy = south[goals_s[i - n_s]]
            theta = -math.pi / 2
        robots.append(RobotSpec(rid, (sx, sy, theta)))
        zones[f"G{rid}"] = (gx, gy)
        tasks.append(TaskList(rid, (f"G{rid}",)))
    return Scenario(name=name, source=f"<generated {name}>", map_yaml=(out_dir / f"{name}.yaml").resolve(),
                    robots=tuple(robots), zones=zones, tasks=tuple(tasks))


def _write(d: np.ndarray, name: str, out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    yaml_text, pgm = encode_map(OccupancyMap(d, RES, (0.0, 0.0)), image=f"{name}.pgm")
    (out_dir / f"{name}.pgm").write_bytes(pgm)
    (out_dir / f"{name}.yaml").write_text(yaml_text)
    return (out_dir / f"{name}.yaml").resolve()


def _carve(d: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> None:
    d[round(y0 / RES):round(y1 / RES), round(x0 / RES):round(x1 / RES)] = FREE


def _swap_scenario(name: str, yaml: Path, ends: list[tuple[float, float, float]], goals: list[int]) -> Scenario:
    robots = tuple(RobotSpec(i + 1, p) for i, p in enumerate(ends))
    zones = {f"G{i + 1}": (ends[g][0], ends[g][1]) for i, g in enumerate(goals)}
    tasks = tuple(TaskList(i + 1, (f"G{i + 1}",)) for i in range(len(ends)))
    return Scenario(name=name, source=f"<generated {name}>", map_yaml=yaml, robots=robots, zones=zones, tasks=tasks)


def long_corridor(out_dir: Path) -> Scenario:
    """Issue 15's 8 m single-lane corridor (1.0 m) between two 4 x 5 m rooms; two robots swap sides."""
    d = np.full((round(5.2 / RES), round(16.2 / RES)), OCCUPIED, dtype=np.int8)
    _carve(d, 0.1, 0.1, 4.1, 5.1)
    _carve(d, 12.1, 0.1, 16.1, 5.1)
    _carve(d, 4.0, 2.1, 12.2, 3.1)
    yaml = _write(d, "long_corridor", out_dir)
    ends = [(1.0, 1.0, 0.0), (15.2, 4.2, math.pi)]
    return _swap_scenario("long_corridor", yaml, ends, [1, 0])


# ----------------------------------------------------------------------------- lower bound
def inflated_vertices(data: np.ndarray, resolution_m: float, inflation_radius_m: float) -> np.ndarray:
    """Cells with no evidence (occupied or unknown) within ``inflation_radius_m``, centre to centre."""
    evidence = (data == OCCUPIED) | (data == UNKNOWN)
    if not evidence.any():
        return np.ones(data.shape, dtype=bool)
    dist = ndimage.distance_transform_edt(~evidence)
    k = inflation_radius_m / resolution_m
    return dist * dist > k * k * (1.0 + 1e-9)


def _graph(v: np.ndarray, resolution_m: float):
    rows, cols = v.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    src, dst, w = [], [], []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if (dr, dc) == (0, 0):
                continue
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            ok = v[r0:r1, c0:c1] & v[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
            if dr and dc:
                ok &= v[r0 + dr:r1 + dr, c0:c1] & v[r0:r1, c0 + dc:c1 + dc]
            a = idx[r0:r1, c0:c1][ok]
            b = idx[r0 + dr:r1 + dr, c0 + dc:c1 + dc][ok]
            src.append(a)
            dst.append(b)
            w.append(np.full(a.size, resolution_m * (math.sqrt(2.0) if dr and dc else 1.0)))
    n = rows * cols
    return coo_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)).tocsr()


def _nearest_vertex(v: np.ndarray, rc: tuple[int, int]) -> tuple[int, int]:
    if v[rc]:
        return rc
    rr, cc = np.nonzero(v)
    i = int(np.argmin((rr - rc[0]) ** 2 + (cc - rc[1]) ** 2))
    return int(rr[i]), int(cc[i])


def lower_bounds_s(occ: OccupancyMap, starts: dict[int, tuple[float, float]], goals: dict[int, tuple[float, float]],
                   inflation_radius_m: float, v_max_mps: float) -> dict[int, float]:
    """Per robot, its shortest path alone on the inflated prior map over v_max (s)."""
    v = inflated_vertices(np.asarray(occ.data), occ.resolution_m, inflation_radius_m)
    g = _graph(v, occ.resolution_m)
    cols = v.shape[1]
    out = {}
    for rid, s in starts.items():
        sr = _nearest_vertex(v, _cell(occ, s))
        gr = _nearest_vertex(v, _cell(occ, goals[rid]))
        d = dijkstra(g, indices=sr[0] * cols + sr[1])
        out[rid] = float(d[gr[0] * cols + gr[1]]) / v_max_mps
    return out


def _cell(occ: OccupancyMap, xy: tuple[float, float]) -> tuple[int, int]:
    return (int(math.floor((xy[1] - occ.origin_xy_m[1]) / occ.resolution_m)),
            int(math.floor((xy[0] - occ.origin_xy_m[0]) / occ.resolution_m)))


# ----------------------------------------------------------------------------- CBS
@dataclass(frozen=True)
class CBSResult:
    ok: bool
    makespan_ticks: int = -1
    sum_ticks: int = -1
    nodes: int = 0
    reason: str = ""


def cbs(v: np.ndarray, starts: list[tuple[int, int]], goals: list[tuple[int, int]], params: SpaceTimeParams,
        separation_cells: float, max_nodes: int = 2000, max_seconds: float = 60.0) -> CBSResult:
    """Makespan-optimal CBS (see the module docstring); gives up after ``max_nodes`` or ``max_seconds``."""
    t_start = time.monotonic()
    n = len(starts)
    dists = [distance_map(v, g, params.cardinal_ticks, params.diagonal_ticks) for g in goals]
    params = replace(params, window_ticks=10**7, max_expansions=2_000_000)
    r_sep = int(math.ceil(separation_cells))
    disk = [(dr, dc) for dr in range(-r_sep, r_sep + 1) for dc in range(-r_sep, r_sep + 1)
            if dr * dr + dc * dc < separation_cells ** 2]

    def low(i: int, cons: dict[tuple[int, int], list[tuple[int, int]]]):
        got = plan_spacetime(v, starts[i], goals[i], 0, TableReservations(cons), params, dists[i])
        return got if got.ok else None

    root_cons: list[dict] = [{} for _ in range(n)]
    paths = [low(i, root_cons[i]) for i in range(n)]
    if any(p is None for p in paths):
        return CBSResult(False, reason="a robot has no path alone")

    def cost(ps):
        return max(int(p.ticks[-1]) for p in ps), sum(int(p.ticks[-1]) for p in ps)

    counter = 0
    heap = [(cost(paths), counter, root_cons, paths)]
    nodes = 0
    while heap:
        (mk, sm), _, cons, ps = heapq.heappop(heap)
        nodes += 1
        if nodes > max_nodes or time.monotonic() - t_start > max_seconds:
            return CBSResult(False, nodes=nodes, reason=f"budget ({max_nodes} nodes / {max_seconds:.0f} s)")
        first = None
        for a in range(n):
            for b in range(a + 1, n):
                t = conflicts(ps[a].cells, ps[a].ticks, ps[b].cells, ps[b].ticks, separation_cells)
                if t is not None and (first is None or t < first[0]):
                    first = (t, a, b)
        if first is None:
            return CBSResult(True, mk, sm, nodes)
        t, a, b = first
        pb = tuple(int(x) for x in ps[b].cells[np.searchsorted(ps[b].ticks, t, side="right") - 1])
        for who, cells in ((b, [pb]), (a, [(pb[0] + dr, pb[1] + dc) for dr, dc in disk])):
            new_cons = list(cons)
            c = {k: list(iv) for k, iv in cons[who].items()}
            for cell in cells:
                c.setdefault(cell, []).append((t, t))
            new_cons[who] = c
            p = low(who, c)
            if p is None:
                continue
            new_ps = list(ps)
            new_ps[who] = p
            counter += 1
            heapq.heappush(heap, (cost(new_ps), counter, new_cons, new_ps))
    return CBSResult(False, nodes=nodes, reason="no solution")


# ----------------------------------------------------------------------------- small instances
def small_warehouse(n_robots: int, seed: int, aisles: int = 4, aisle_len: int = 5) -> tuple[
        np.ndarray, list[tuple[int, int]], list[tuple[int, int]]]:
    """A warehouse small enough for CBS, in cells one robot wide: ``aisles`` one-cell aisles
    ``aisle_len`` long between two three-cell cross-aisles (two robots pass there at a
    separation of 1.5 cells); robots start at random cells of one cross-aisle's outer row (each
    at random in either; every other cell, so starts are apart) and go to random cells of the
    opposite one's (seeded). Returns
    (vertices, starts, goals), cells (row, col)."""
    rng = np.random.default_rng(seed)
    cols = 3 * aisles + 1
    rows = aisle_len + 6
    v = np.zeros((rows, cols), dtype=bool)
    v[0:3, :] = True
    v[rows - 3:rows, :] = True
    for k in range(aisles):
        v[3:rows - 3, 3 * k + 1] = True
    # Every other cell of a row, so that no two starts (or goals) are within the separation.
    top = [(0, c) for c in range(0, cols, 2)]
    bottom = [(rows - 1, c) for c in range(0, cols, 2)]
    down = rng.random(n_robots) < 0.5
    s_top, s_bot, g_top, g_bot = (rng.choice(len(top), n_robots, replace=False) for _ in range(4))
    starts = [top[s_top[i]] if down[i] else bottom[s_bot[i]] for i in range(n_robots)]
    goals = [bottom[g_bot[i]] if down[i] else top[g_top[i]] for i in range(n_robots)]
    return v, starts, goals


def prioritized(v: np.ndarray, starts: list[tuple[int, int]], goals: list[tuple[int, int]],
                params: SpaceTimeParams, separation_cells: float) -> int | None:
    """The makespan (ticks) of the product's prioritized planning: robot i plans with
    :func:`robot_agent.spacetime.plan_spacetime` against the timed paths of robots 0..i-1 (the
    rule's order among moving robots: smaller id first); None when a robot finds no plan."""
    plans = []
    for s, g in zip(starts, goals):
        res = reservations_from_paths([TimedPath(p.cells[:, ::-1].astype(float), p.ticks) for p in plans], [],
                                      origin_xy_m=(-0.5, -0.5), resolution_m=1.0, separation_m=separation_cells,
                                      now=0, slack_ticks=0, window_ticks=10**6)
        got = plan_spacetime(v, s, g, 0, res, replace(params, window_ticks=10**6, max_expansions=10**6))
        if not got.ok:
            return None
        plans.append(got)
    return max(int(p.ticks[-1]) for p in plans)
