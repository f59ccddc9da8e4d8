"""A* on M(k), compiled: the global planner's search (:func:`robot_agent.planner.plan`).

The graph and the costs are those of :mod:`robot_agent.planner` (its docstring): 8-connected
vertices, a diagonal step only where both orthogonal neighbours are vertices (checked at the
step's source), a step into cell ``d`` costing its integer weight (cardinal ``c_w``, diagonal
``d_w``) times ``cost[d]``. Distances are int64, so they cannot wrap.

Why not tcod's A*, which this replaces (it stays in the planner as the tests' oracle): tcod
breaks ties between equal ``f = g + h`` arbitrarily, and on a floor's open areas the octile
heuristic is exact, so every cell of the parallelogram between start and goal has the same
``f``: on an open 200 x 120 block, corner to corner, tcod reaches 7,251 cells for a path of
200. Here ties go to the larger ``g`` (the cell nearer the goal), so the search runs along the
path. Where the way goes round walls the heuristic is far below the distance and both flood
alike (44,517 and 43,808 cells reached from zone A to zone C of the paper's floor); there
the gain is only the cheaper step. It returns a shortest path of the same integer cost as
tcod's (the path itself may be another of equal cost). Figures: docs/benchmarks.md.
"""

from __future__ import annotations

import numba
import numpy as np

#: Unreached: the distance of a cell no path reaches.
UNREACHED = np.iinfo(np.int64).max
#: The kernel's answer when its open list is full (never a distance: those are >= 0).
HEAP_FULL = -1

__all__ = ["HEAP_FULL", "UNREACHED", "astar", "first_capacity", "warm_up"]


@numba.njit(cache=True, nogil=True)
def _sift_down(hf: np.ndarray, hg: np.ndarray, hn: np.ndarray, size: int) -> None:  # pragma: no cover - compiled
    i = 0
    f, g, n = hf[0], hg[0], hn[0]
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        right = child + 1
        # The smaller child by (f ascending, g descending).
        if right < size and (hf[right] < hf[child] or (hf[right] == hf[child] and hg[right] > hg[child])):
            child = right
        if hf[child] < f or (hf[child] == f and hg[child] > g):
            hf[i], hg[i], hn[i] = hf[child], hg[child], hn[child]
            i = child
        else:
            break
    hf[i], hg[i], hn[i] = f, g, n


@numba.njit(cache=True, nogil=True)
def _astar_kernel(v: np.ndarray, cost: np.ndarray, uniform: bool, start: int, goal: int, c_w: int, d_w: int,
                  h_c: int, h_d: int, parent: np.ndarray, hf: np.ndarray, hg: np.ndarray,
                  hn: np.ndarray) -> int:  # pragma: no cover - compiled
    """Distance from ``start`` to ``goal`` (flat indices into ``v``), UNREACHED if none, or
    HEAP_FULL when the open list outgrew ``hf``, ``hg``, ``hn`` (its f, g and cells; the caller
    runs it again with longer ones: growing them in here cost 3 s more of compile). The tree
    is left in ``parent`` (flat, -1 = none). ``cost`` is read only when not ``uniform``."""
    rows, cols = v.shape
    n = rows * cols
    big = np.iinfo(np.int64).max
    dist = np.full(n, big, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    cap = hf.shape[0]
    gr, gc = goal // cols, goal % cols
    dist[start] = 0
    parent[start] = -1
    sr, sc = start // cols, start % cols
    dr0, dc0 = abs(sr - gr), abs(sc - gc)
    lo, hi = min(dr0, dc0), max(dr0, dc0)
    hf[0], hg[0], hn[0] = lo * h_d + (hi - lo) * h_c, 0, start
    size = 1
    steps_r = (0, 1, 0, -1, 1, 1, -1, -1)
    steps_c = (1, 0, -1, 0, 1, -1, 1, -1)
    while size > 0:
        g, u = hg[0], hn[0]
        size -= 1
        if size > 0:
            hf[0], hg[0], hn[0] = hf[size], hg[size], hn[size]
            _sift_down(hf, hg, hn, size)
        if closed[u] or g != dist[u]:
            continue  # a stale entry: u was reached again more cheaply
        closed[u] = True
        if u == goal:
            return int(g)
        r, c = u // cols, u % cols
        for k in range(8):
            dr, dc = steps_r[k], steps_c[k]
            nr, nc = r + dr, c + dc
            if nr < 0 or nr >= rows or nc < 0 or nc >= cols or not v[nr, nc]:
                continue
            if k >= 4:
                if not (v[nr, c] and v[r, nc]):
                    continue  # the corner rule
                w = d_w
            else:
                w = c_w
            m = nr * cols + nc
            if closed[m]:
                continue
            ng = g + w * (1 if uniform else cost[nr, nc])
            if ng < dist[m]:
                dist[m] = ng
                parent[m] = u
                a, b = abs(nr - gr), abs(nc - gc)
                lo, hi = min(a, b), max(a, b)
                f = ng + lo * h_d + (hi - lo) * h_c
                if size == cap:
                    return HEAP_FULL
                # Sift up by (f ascending, g descending).
                i = size
                size += 1
                while i > 0:
                    p = (i - 1) // 2
                    if f < hf[p] or (f == hf[p] and ng > hg[p]):
                        hf[i], hg[i], hn[i] = hf[p], hg[p], hn[p]
                        i = p
                    else:
                        break
                hf[i], hg[i], hn[i] = f, ng, m
    return big


def first_capacity(n_cells: int) -> int:
    """Entries of the open list :func:`astar` tries first: it rarely holds more than a few
    per cent of the cells."""
    return max(1024, n_cells // 16)


def astar(vertices: np.ndarray, cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
          weights: tuple[int, int], min_cost: int) -> tuple[np.ndarray | None, int]:
    """A shortest path ``start`` -> ``goal`` (cells (row, col) of ``vertices``) and its integer
    distance, or (None, UNREACHED).

    ``cost`` is the per-cell cost (the planner's ``_cost_units``): ``vertices`` itself when
    every vertex costs 1, else an integer array of its shape, read only at vertices.
    ``weights`` are (cardinal, diagonal); ``min_cost`` the least cost of a vertex, for the
    octile heuristic. Start and goal must be vertices.
    """
    v = np.ascontiguousarray(vertices, dtype=np.bool_)
    uniform = cost is vertices or cost.dtype == np.bool_
    units = np.zeros((1, 1), dtype=np.int64) if uniform else np.ascontiguousarray(cost, dtype=np.int64)
    rows, cols = v.shape
    c_w, d_w = int(weights[0]), int(weights[1])
    s = int(start[0]) * cols + int(start[1])
    g = int(goal[0]) * cols + int(goal[1])
    parent = np.full(rows * cols, -1, dtype=np.int64)
    cap = first_capacity(rows * cols)
    while True:
        heap = np.empty((3, cap), dtype=np.int64)
        d_goal = int(_astar_kernel(v, units, uniform, s, g, c_w, d_w, c_w * int(min_cost), d_w * int(min_cost), parent,
                                   heap[0], heap[1], heap[2]))
        if d_goal != HEAP_FULL:
            break
        cap *= 4  # at most 8 entries per cell: each of its neighbours lowers its distance once
    if d_goal == UNREACHED:
        return None, d_goal
    out = [g]
    while out[-1] != s:
        out.append(int(parent[out[-1]]))
    flat = np.array(out[::-1], dtype=np.int64)
    return np.stack([flat // cols, flat % cols], axis=1), d_goal


def warm_up() -> None:
    """Compile the kernel (or load it from numba's on-disk cache) with the types :func:`astar`
    passes. Called once by the fork server before it forks the fleet's processes."""
    v = np.ones((2, 2), dtype=np.bool_)
    astar(v, v, (0, 0), (1, 1), (2, 3), 1)
    astar(v, np.ones((2, 2), dtype=np.int32), (0, 0), (1, 1), (2, 3), 1)
