"""Benchmark: one 360-ray LiDAR merge into M(k), and planning A -> B.

Run: ``/work/venv/bin/python benchmarks/bench_grid_planner.py [--repeats N]``.

(a) ``GridGraph.update`` with one 360-ray scan (rho_max 3.5 m, 5 cm cells, R_F 0.40 m,
    ranges cast against the map plus 1 cm noise, a fresh noise draw per call) against a
    baseline that does the same update with a per-ray Python Bresenham loop and a
    per-cell kernel update.
(b) ``plan`` from A = (-1.95, -9.5) to B = (8, -8) on the paper's map (skipped if
    ``../shared`` is absent; the default map is always measured) against a Python heapq A*
    on the same graph (same corner rule, octile heuristic).
(c) A robot's whole replan (``plan`` with and without the brain's extra cost around
    parked robots, then ``smooth_path`` and ``LocalPlanner``) on realistic queries (the
    paper scenario's starts and zones, points along the way, random vertex pairs), each
    stage beside the same stage of a baseline revision's ``planner.py`` and
    ``local_planner.py`` (``--baseline REV``, loaded with ``git show``) timed in the same
    run, interleaved query by query; the answers are checked to have the same outcome and cost (the path may be another of equal cost). The map is
    the paper's (or the default one), or a fleet map snapshot (``--snapshot PATH``, e.g.
    ``<run>/map_state/map_snapshot.msgpack``).

Prints median wall times (ms) and the speed-up ratios.
"""

from __future__ import annotations

import argparse
import heapq
import math
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path
from collections.abc import Callable

import numpy as np

from fleet.default_map import generate_factory_map
from fleet.grid import GridGraph, disk_offsets
from fleet.mapio import OccupancyMap, read_ros_map
from fleet.config import FleetConfig
from robot_agent import design as dz
from robot_agent import local_planner, planner
from robot_agent.planner import plan

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PAPER_MAP = SHARED / "maps" / "paper-factory" / "map.yaml"
R_F = 0.40
RHO_MAX = 3.5


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def cast_scan(m: OccupancyMap, pose: tuple[float, float], n: int = 360) -> tuple[np.ndarray, np.ndarray]:
    """Ranges (m) to the first occupied cell by 1 cm marching; no return -> rho_max."""
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    s = np.arange(0.0, RHO_MAX, 0.01)
    pts = np.asarray(pose)[None, None, :] + s[None, :, None] * np.stack([np.cos(ang), np.sin(ang)], 1)[:, None, :]
    col = np.floor((pts[..., 0] - m.origin_xy_m[0]) / m.resolution_m).astype(int)
    row = np.floor((pts[..., 1] - m.origin_xy_m[1]) / m.resolution_m).astype(int)
    occ = m.data[np.clip(row, 0, m.shape[0] - 1), np.clip(col, 0, m.shape[1] - 1)] == 100
    first = np.where(occ.any(axis=1), occ.argmax(axis=1), -1)
    rho = np.where(first >= 0, s[np.maximum(first, 0)], RHO_MAX)
    return ang, rho


class BaselineGrid:
    """The same update rules, written the obvious way: Python loops over rays and cells."""

    def __init__(self, g: GridGraph) -> None:
        self.occ = g.occ.copy()
        self.known = g.known.copy()
        self.near = g.near.astype(np.int32)
        self.inside = g.inside
        self.vertices = g.vertices.copy()
        self.res = g.resolution_m
        self.origin = g.origin_xy_m
        dr, dc = disk_offsets(R_F, g.resolution_m)
        self.k = int(dr.max())
        self.disk = np.zeros((2 * self.k + 1, 2 * self.k + 1), np.int32)
        self.disk[dr + self.k, dc + self.k] = 1

    def cell(self, x: float, y: float) -> tuple[int, int]:
        return (int(math.floor((y - self.origin[1]) / self.res)), int(math.floor((x - self.origin[0]) / self.res)))

    @staticmethod
    def bresenham(r0: int, c0: int, r1: int, c1: int) -> list[tuple[int, int]]:
        cells = []
        dr, dc = abs(r1 - r0), abs(c1 - c0)
        sr, sc = (1 if r1 > r0 else -1), (1 if c1 > c0 else -1)
        err = dc - dr
        r, c = r0, c0
        while True:
            cells.append((r, c))
            if (r, c) == (r1, c1):
                return cells
            e2 = 2 * err
            if e2 > -dr:
                err -= dr
                c += sc
            if e2 < dc:
                err += dc
                r += sr

    def update(self, origins: np.ndarray, ends: np.ndarray, hit: np.ndarray) -> list[tuple[int, int]]:
        rows, cols = self.occ.shape
        free: set[tuple[int, int]] = set()
        hits: set[tuple[int, int]] = set()
        for (x0, y0), (x1, y1), h in zip(origins.tolist(), ends.tolist(), hit.tolist()):
            a, b = self.cell(x0, y0), self.cell(x1, y1)
            line = self.bresenham(*a, *b)
            if h:
                line = line[:-1]
                hits.add(b)
            free.update(line)
        free -= hits
        changed_ev = []
        for (r, c), occ in [(p, False) for p in free] + [(p, True) for p in hits]:
            if not (0 <= r < rows and 0 <= c < cols):
                continue
            old = self.occ[r, c] or not self.known[r, c]
            self.occ[r, c], self.known[r, c] = occ, True
            if old != occ:
                changed_ev.append((r, c, 1 if occ else -1))
        k = self.k
        changed = []
        for r, c, sign in changed_ev:
            r0, r1, c0, c1 = max(r - k, 0), min(r + k + 1, rows), max(c - k, 0), min(c + k + 1, cols)
            self.near[r0:r1, c0:c1] += sign * self.disk[r0 - r + k: r1 - r + k, c0 - c + k: c1 - c + k]
            win = (self.near[r0:r1, c0:c1] == 0) & self.known[r0:r1, c0:c1] & self.inside[r0:r1, c0:c1]
            diff = np.argwhere(win != self.vertices[r0:r1, c0:c1])
            self.vertices[r0:r1, c0:c1] = win
            changed.extend((int(a) + r0, int(b) + c0) for a, b in diff)
        return changed


def astar_python(v: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> float:
    """heapq A* with the planner's adjacency (no corner cutting); returns the length in cells."""
    rows, cols = v.shape
    s2 = math.sqrt(2.0)

    def h(r: int, c: int) -> float:
        dr, dc = abs(r - goal[0]), abs(c - goal[1])
        return (s2 - 1.0) * min(dr, dc) + max(dr, dc)

    best = {start: 0.0}
    heap = [(h(*start), 0.0, start)]
    closed = set()
    while heap:
        _, g, node = heapq.heappop(heap)
        if node == goal:
            return g
        if node in closed:
            continue
        closed.add(node)
        r, c = node
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if not (dr or dc):
                    continue
                r2, c2 = r + dr, c + dc
                if not (0 <= r2 < rows and 0 <= c2 < cols and v[r2, c2]):
                    continue
                if dr and dc and not (v[r + dr, c] and v[r, c + dc]):
                    continue
                g2 = g + (s2 if dr and dc else 1.0)
                if g2 < best.get((r2, c2), math.inf):
                    best[(r2, c2)] = g2
                    heapq.heappush(heap, (g2 + h(r2, c2), g2, (r2, c2)))
    return math.inf


def bench_update(name: str, m: OccupancyMap, pose: tuple[float, float], repeats: int) -> None:
    rng = np.random.default_rng(0)
    ang, rho = cast_scan(m, pose)
    hit = rho < RHO_MAX
    origins = np.tile(np.asarray(pose, float), (len(ang), 1))
    scans = []
    for _ in range(repeats + 1):
        r = np.where(hit, rho + rng.normal(0.0, 0.01, rho.shape), RHO_MAX)
        scans.append(origins + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1))
    g = GridGraph.from_occupancy(m, R_F)
    first_ms = median_ms(lambda: GridGraph.from_occupancy(m, R_F).update(origins, scans[0], hit), 1)
    g.update(origins, scans[0], hit)
    it = iter(scans[1:])
    fast = median_ms(lambda: g.update(origins, next(it), hit), repeats)
    base = BaselineGrid(GridGraph.from_occupancy(m, R_F))
    base.update(origins, scans[0], hit)
    it2 = iter(scans[1:])
    slow = median_ms(lambda: base.update(origins, next(it2), hit), max(5, repeats // 20))
    print(f"(a) {name}: 360-ray update at {pose}: numpy {fast:.3f} ms (median of {repeats}), "
          f"baseline Python Bresenham {slow:.2f} ms, ratio {slow / fast:.0f}x "
          f"[{int(hit.sum())} hits; first scan on a fresh grid incl. its build: {first_ms:.1f} ms]")


def bench_plan(name: str, m: OccupancyMap, a: tuple[float, float], b: tuple[float, float], repeats: int) -> None:
    g = GridGraph.from_occupancy(m, R_F)
    s = tuple(int(v) for v in g.world_to_cell([a])[0])
    t = tuple(int(v) for v in g.world_to_cell([b])[0])
    res = plan(g.vertices, s, t, resolution_m=g.resolution_m)
    fast = median_ms(lambda: plan(g.vertices, s, t, resolution_m=g.resolution_m), repeats)
    slow = median_ms(lambda: astar_python(g.vertices, s, t), max(3, repeats // 10))
    ref = astar_python(g.vertices, s, t) * g.resolution_m
    print(f"(b) {name}: plan {a} -> {b}: plan {fast:.2f} ms (median of {repeats}), "
          f"Python heapq A* {slow:.1f} ms, ratio {slow / fast:.0f}x "
          f"[ok={res.ok}, {len(res.cells)} cells, {res.length_m:.3f} m; heapq A* {ref:.3f} m]")


def load_revision(rev: str, module: str) -> types.ModuleType:
    """``module`` (e.g. ``robot_agent.planner``) as it is at git revision ``rev``, as a fresh module."""
    path = module.replace(".", "/") + ".py"
    source = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"], check=True,
                            capture_output=True, text=True).stdout
    mod = types.ModuleType(f"{module}@{rev}")
    sys.modules[mod.__name__] = mod  # dataclasses look their module up while the class is made
    exec(compile(source, f"{rev}:{path}", "exec"), mod.__dict__)
    return mod


def robot_cost(g: GridGraph, spots: list[tuple[tuple[float, float], float]], radius: float) -> np.ndarray:
    """The brain's ``_robot_cost``: ``cost`` (m) on a disk of ``radius`` round each spot."""
    rows, cols = g.vertices.shape
    extra = np.zeros((rows, cols))
    r_cells = int(math.ceil(radius / g.resolution_m))
    dr, dc = np.mgrid[-r_cells:r_cells + 1, -r_cells:r_cells + 1]
    disk = (dr ** 2 + dc ** 2) * g.resolution_m ** 2 <= radius ** 2
    for (x, y), cost in spots:
        r, c = g.world_to_cell(np.array([[x, y]]))[0]
        rr, cc = r + dr[disk], c + dc[disk]
        ok = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
        extra[rr[ok], cc[ok]] += cost
    return extra


def replan_queries(g: GridGraph, n_random: int, radius: float, seed: int = 0
                   ) -> list[tuple[tuple[int, int], tuple[int, int], np.ndarray | None]]:
    """Paper-scenario starts and zones (pairwise, and from points along the way), plus random
    vertex pairs; every other query with extra cost (2 m parked robots, 30 m blockers)."""
    rng = np.random.default_rng(seed)
    places = [(0.0, 0.0), (0.0, 1.0), (0.0, 2.0), (-1.95, -9.5), (8.0, -8.0), (-4.5, 11.0)]

    def cell(p: tuple[float, float]) -> tuple[int, int]:
        rc = g.world_to_cell(np.array([p]))[0]
        return int(rc[0]), int(rc[1])

    out = []
    for a in places:
        for b in places:
            if a == b:
                continue
            t = float(rng.random())
            mid = (a[0] + t * (b[0] - a[0]) + rng.normal(0, 0.3), a[1] + t * (b[1] - a[1]) + rng.normal(0, 0.3))
            others = [p for p in places if p not in (a, b)]
            spots = [(others[int(rng.integers(len(others)))], 2.0), (others[int(rng.integers(len(others)))], 30.0)]
            out += [(cell(a), cell(b), None), (cell(a), cell(b), robot_cost(g, spots, radius)),
                    (cell(mid), cell(b), None), (cell(mid), cell(b), robot_cost(g, [(a, 2.0)], radius))]
    verts = np.argwhere(g.vertices)
    for i in range(n_random):
        s, t = (tuple(int(x) for x in verts[rng.integers(len(verts))]) for _ in range(2))
        extra = None
        if i % 2:
            spots = [(tuple(g.cell_to_world(verts[rng.integers(len(verts))][None])[0]), float(rng.choice([2.0, 30.0])))
                     for _ in range(int(rng.integers(1, 4)))]
            extra = robot_cost(g, spots, radius)
        out.append((s, t, extra))
    return out


def bench_replan(name: str, g: GridGraph, rev: str, n_random: int, rounds: int) -> None:
    cfg = FleetConfig()
    design = dz.design_controller(cfg, dz.DirectoryDesignCache(Path(tempfile.gettempdir()) / "fleet-bench-design"))
    radius = 0.9  # about the traffic rule's separation at the defaults
    old_planner = load_revision(rev, "robot_agent.planner")
    old_local = load_revision(rev, "robot_agent.local_planner")
    impls = {"baseline": (old_planner, old_local), "current": (planner, local_planner)}
    times: dict[str, dict[str, list[float]]] = {k: {"plan": [], "smooth": [], "local": []} for k in impls}
    queries = replan_queries(g, n_random, radius)
    mismatches = other_paths = 0
    for _ in range(rounds):
        for s, t, extra in queries:
            outs = []
            for key, (pm, lm) in impls.items():  # interleaved: both see the same machine load
                t0 = time.perf_counter()
                res = pm.plan(g.vertices, s, t, extra_cost=extra, resolution_m=g.resolution_m)
                t1 = time.perf_counter()
                kept = pm.smooth_path(g.vertices, res.cells) if res.ok else res.cells
                t2 = time.perf_counter()
                lp = lm.LocalPlanner(pm.path_to_world(g, kept), design, g.resolution_m) if res.ok else None
                t3 = time.perf_counter()
                times[key]["plan"].append(t1 - t0)
                if res.ok:
                    times[key]["smooth"].append(t2 - t1)
                    times[key]["local"].append(t3 - t2)
                outs.append((res, kept, lp))
            (ra, ka, la), (rb, kb, lb) = outs
            # The same answer: ok, reason, ends, precision and cost. Since the compiled A*
            # (robot_agent.astar) the path may be another one of the same cost, and so may
            # its smoothing and local plan: those are counted apart.
            equal_cost = (ra.ok == rb.ok and ra.reason == rb.reason
                          and (ra.start_rc, ra.goal_rc, ra.precision) == (rb.start_rc, rb.goal_rc, rb.precision)
                          and math.isclose(ra.length_m, rb.length_m, rel_tol=1e-9, abs_tol=1e-12)
                          and math.isclose(ra.cost_m, rb.cost_m, rel_tol=1e-9, abs_tol=1e-12))
            same = (equal_cost and np.array_equal(ra.cells, rb.cells) and np.array_equal(ka, kb)
                    and (la is None) == (lb is None)
                    and (la is None or (np.array_equal(la.path, lb.path) and np.array_equal(la._top, lb._top))))
            mismatches += not equal_cost
            other_paths += equal_cost and not same
    print(f"(c) {name}: replan, {len(queries)} queries x {rounds}, baseline {rev} vs current "
          f"(mean / median ms; {mismatches} answers differ in cost or outcome, {other_paths} are other "
          "paths of the same cost):")
    for stage in ("plan", "smooth", "local"):
        b, c = times["baseline"][stage], times["current"][stage]
        print(f"    {stage:7s} baseline {statistics.fmean(b) * 1e3:6.2f} / {statistics.median(b) * 1e3:6.2f}   "
              f"current {statistics.fmean(c) * 1e3:6.2f} / {statistics.median(c) * 1e3:6.2f}   "
              f"ratio {statistics.fmean(b) / statistics.fmean(c):.2f}x")
    tb = sum(sum(v) for v in times["baseline"].values())
    tc = sum(sum(v) for v in times["current"].values())
    print(f"    total   per query baseline {tb / len(times['baseline']['plan']) * 1e3:.2f} ms, "
          f"current {tc / len(times['current']['plan']) * 1e3:.2f} ms, ratio {tb / tc:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--baseline", default="9fb9f27",
                        help="git revision whose planner.py / local_planner.py are the baseline of (c)")
    parser.add_argument("--snapshot", type=Path, help="a fleet map snapshot (msgpack) for (c)")
    parser.add_argument("--random-queries", type=int, default=100)
    parser.add_argument("--only-replan", action="store_true", help="run (c) only")
    args = parser.parse_args()
    factory = generate_factory_map()
    maps = [("default factory map", factory)]
    if PAPER_MAP.exists():
        maps.insert(0, ("paper map", read_ros_map(PAPER_MAP)))
    else:
        print(f"(paper map not found at {PAPER_MAP}; measuring the default map only)")
    if not args.only_replan:
        for name, m in maps:
            bench_update(name, m, (0.0, 0.0), args.repeats)
            bench_update(name, m, (-1.95, -9.5), args.repeats)
        for name, m in maps:
            bench_plan(name, m, (-1.95, -9.5), (8.0, -8.0), max(10, args.repeats // 4))
            bench_plan(name, m, (0.0, 0.0), (-4.5, 11.0), max(10, args.repeats // 4))
    if args.snapshot is not None:
        from fleet.grid import decode_grid

        replan_maps = [(f"snapshot {args.snapshot.name}", decode_grid(args.snapshot.read_bytes()))]
    else:
        replan_maps = [(maps[0][0], GridGraph.from_occupancy(maps[0][1], R_F))]
    for name, g in replan_maps:
        bench_replan(name, g, args.baseline, args.random_queries, max(1, args.repeats // 100))


if __name__ == "__main__":
    main()
