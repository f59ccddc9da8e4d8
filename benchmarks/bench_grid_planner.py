"""Benchmark: one 360-ray LiDAR merge into M(k), and planning A -> B.

Run: ``/work/venv/bin/python benchmarks/bench_grid_planner.py [--repeats N]``.

(a) ``GridGraph.update`` with one 360-ray scan (rho_max 3.5 m, 5 cm cells, R_F 0.40 m,
    ranges cast against the map plus 1 cm noise, a fresh noise draw per call) against a
    baseline that does the same update with a per-ray Python Bresenham loop and a
    per-cell kernel update.
(b) ``plan`` from A = (-1.95, -9.5) to B = (8, -8) on the paper's map (skipped if
    ``../shared`` is absent; the default map is always measured) against a Python heapq A*
    on the same graph (same corner rule, octile heuristic).

Prints median wall times (ms) and the speed-up ratios.
"""

from __future__ import annotations

import argparse
import heapq
import math
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np

from fleet.default_map import generate_factory_map
from fleet.grid import GridGraph, disk_offsets
from fleet.mapio import OccupancyMap, read_ros_map
from robot_agent.planner import plan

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
    print(f"(b) {name}: plan {a} -> {b}: tcod {fast:.2f} ms (median of {repeats}), "
          f"Python heapq A* {slow:.1f} ms, ratio {slow / fast:.0f}x "
          f"[ok={res.ok}, {len(res.cells)} cells, {res.length_m:.3f} m; heapq A* {ref:.3f} m]")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    factory = generate_factory_map()
    maps = [("default factory map", factory)]
    if PAPER_MAP.exists():
        maps.insert(0, ("paper map", read_ros_map(PAPER_MAP)))
    else:
        print(f"(paper map not found at {PAPER_MAP}; measuring the default map only)")
    for name, m in maps:
        bench_update(name, m, (0.0, 0.0), args.repeats)
        bench_update(name, m, (-1.95, -9.5), args.repeats)
    for name, m in maps:
        bench_plan(name, m, (-1.95, -9.5), (8.0, -8.0), max(10, args.repeats // 4))
        bench_plan(name, m, (0.0, 0.0), (-4.5, 11.0), max(10, args.repeats // 4))


if __name__ == "__main__":
    main()
