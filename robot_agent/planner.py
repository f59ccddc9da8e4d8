"""Global planning on M(k): shortest 8-connected paths with a compiled A* (:mod:`robot_agent.astar`).

Adjacency: two vertices are neighbours when their Chebyshev distance is 1 (the paper's
8-connectivity), except that a **diagonal step needs both orthogonal neighbours to be
vertices** too, so a path never cuts the corner between two non-vertex cells. Under this
rule diagonal edges never join two 4-connected components, so reachability is
4-connectivity (:func:`fleet.grid.label_components`).

Costs: a step of length ``l`` (``R`` or ``sqrt(2) R``) into cell ``d`` costs
``l * (1 + extra_cost[d] / R)`` metres, so a cardinal step into ``d`` adds exactly
``extra_cost[d]`` (a cost, not a wall: a path through a parked robot's cells still
exists). The search works in integers: the cardinal/diagonal weights are a convergent p/q of
sqrt(2) (default 3363/2378, relative error 4.4e-8) and the cost array is
``round(S * (1 + extra / R))`` with S = 16 (extra costs quantised to R/16). Distances past
2^30 count as an overflow (the limit of tcod's C ``int``, whose A* this replaced and which
the tests keep as the oracle, :func:`_search_tcod`): the search is then rerun with weights
small enough for the worst case, so the answer is never silently wrong, only less precise
(reported in ``PlanResult.precision``).

Speed: a search allocates O(cells) of its grid (distances, tree, closed set), so A* runs
first in a window around start and goal; the window's answer is accepted only when it is
provably the global optimum (its cost is at most an octile lower bound on every path that
leaves the window), otherwise the window grows, up to the whole grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import tcod.path
from numpy.typing import ArrayLike

from fleet.grid import GridGraph, label_components, nearest_true
from fleet.traversal import traverse_grid_units
from robot_agent.astar import astar

# Convergents p/q of sqrt(2), ascending precision: (cardinal q, diagonal p).
_SQRT2_CONVERGENTS: tuple[tuple[int, int], ...] = (
    (2, 3), (5, 7), (12, 17), (29, 41), (70, 99), (169, 239), (408, 577), (985, 1393), (2378, 3363),
)
_DEFAULT_WEIGHTS = (2378, 3363)
_DEFAULT_SCALE_EXTRA = 16
_LIMIT = 2**30  # headroom below 2^31 so that A*'s priorities (g + h) cannot wrap either

_CARDINAL = ((0, 1), (1, 0), (0, -1), (-1, 0))
_DIAGONAL = ((1, 1), (1, -1), (-1, 1), (-1, -1))


@dataclass(frozen=True)
class PlanResult:
    """Outcome of :func:`plan`.

    ``cells``: (n, 2) int64 (row, col) from the (snapped) start to the (snapped) goal;
    ``length_m``: geometric length; ``cost_m``: length plus the extra cost paid;
    ``reason``: why planning failed, or notes (snapping) when it succeeded;
    ``precision``: relative error bound of the integer weights used.
    """

    ok: bool
    cells: np.ndarray
    length_m: float
    reason: str
    cost_m: float = 0.0
    start_rc: tuple[int, int] | None = None
    goal_rc: tuple[int, int] | None = None
    precision: float = field(default=0.0)


def _fail(reason: str, start: tuple[int, int] | None = None, goal: tuple[int, int] | None = None) -> PlanResult:
    return PlanResult(ok=False, cells=np.zeros((0, 2), dtype=np.int64), length_m=0.0, reason=reason,
                      cost_m=0.0, start_rc=start, goal_rc=goal)


def _diagonal_conditions(v: np.ndarray) -> list[np.ndarray]:
    """Per edge of ``_DIAGONAL``: cond[r, c] = v[r + dr, c] & v[r, c + dc], False where either
    neighbour is outside ``v`` (the diagonal step's corner rule, checked at its source).

    One ``logical_and`` into the in-range block per direction: no shifted copies.
    """
    rows, cols = v.shape
    conds = []
    for dr, dc in _DIAGONAL:
        cond = np.zeros(v.shape, dtype=bool)
        r0, r1 = max(0, -dr), rows - max(0, dr)  # sources whose row r + dr is inside
        c0, c1 = max(0, -dc), cols - max(0, dc)  # sources whose column c + dc is inside
        np.logical_and(v[r0 + dr:r1 + dr, c0:c1], v[r0:r1, c0 + dc:c1 + dc], out=cond[r0:r1, c0:c1])
        conds.append(cond)
    return conds


def _cost_units(v: np.ndarray, extra: np.ndarray | None, scale: int, resolution_m: float) -> np.ndarray:
    """tcod's per-cell cost (0 = not a vertex) for the cells of ``v``; ``extra`` is the same block.

    Without extra cost every vertex costs 1, and the bool array itself is that cost array
    (tcod reads bool as 0/1): no copy. With it, ``round(scale * (1 + extra / R))``.
    Elementwise, so a window's costs equal the whole grid's costs sliced to the window.
    """
    if extra is None:
        return v
    units = np.rint(scale * (1.0 + extra / resolution_m))
    return np.where(v, units, 0).astype(np.int32)


def _search(vertices: np.ndarray, cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
            weights: tuple[int, int], min_cost: int) -> tuple[np.ndarray | None, bool, int]:
    """A* (compiled, :mod:`robot_agent.astar`). Returns (path or None if unreachable,
    overflowed, integer distance). Its distances are int64; a distance past 2^30 still counts
    as an overflow, so that the answers are those of :func:`_search_tcod` (the tests' oracle)."""
    path, d_goal = astar(vertices, cost, start, goal, weights, min_cost)
    if path is None:
        return None, False, d_goal
    if d_goal >= _LIMIT:
        return None, True, d_goal
    return path, False, d_goal


def _search_tcod(vertices: np.ndarray, cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
                 weights: tuple[int, int], min_cost: int) -> tuple[np.ndarray | None, bool, int]:
    """A* with tcod (the planner's search before :mod:`robot_agent.astar`, kept as the tests'
    oracle): the same answer as :func:`_search`, up to which of several equal-cost paths."""
    c_w, d_w = weights
    graph = tcod.path.CustomGraph(vertices.shape)
    for d in _CARDINAL:
        graph.add_edge(d, c_w, cost=cost)
    # Condition at the source: both orthogonal neighbours of the step are vertices. (Each
    # condition is a distinct array, so tcod keeps one rule per diagonal, in this order.)
    for (dr, dc), cond in zip(_DIAGONAL, _diagonal_conditions(vertices)):
        graph.add_edge((dr, dc), d_w, cost=cost, condition=cond)
    graph.set_heuristic(cardinal=c_w * min_cost, diagonal=d_w * min_cost)
    pf = tcod.path.Pathfinder(graph)
    pf.add_root(start)
    path = pf.path_to(goal)
    dist = pf.distance
    big = np.iinfo(dist.dtype).max
    d_goal = int(dist[goal])
    overflowed = bool(dist.min() < 0) or (d_goal != big and d_goal >= _LIMIT)
    if overflowed:
        return None, True, d_goal
    if d_goal == big:
        return None, False, d_goal
    return np.asarray(path, dtype=np.int64), False, d_goal


def _octile(dr: np.ndarray, dc: np.ndarray, c_w: int, d_w: int) -> np.ndarray:
    lo = np.minimum(np.abs(dr), np.abs(dc))
    hi = np.maximum(np.abs(dr), np.abs(dc))
    octile: np.ndarray = lo * d_w + (hi - lo) * c_w
    return octile


def _exit_bound(shape: tuple[int, int], win: tuple[int, int, int, int], s: tuple[int, int],
                g: tuple[int, int], c_w: int, d_w: int) -> float:
    """Lower bound (integer units) on any path s -> g that leaves the window: it must visit
    a cell of the ring just outside it, and the octile metric bounds both halves."""
    r0, r1, c0, c1 = win
    rows, cols = shape
    ring_r: list[np.ndarray] = []
    ring_c: list[np.ndarray] = []
    cs = np.arange(max(c0 - 1, 0), min(c1 + 1, cols))
    rs = np.arange(max(r0 - 1, 0), min(r1 + 1, rows))
    if r0 > 0:
        ring_r.append(np.full(cs.size, r0 - 1))
        ring_c.append(cs)
    if r1 < rows:
        ring_r.append(np.full(cs.size, r1))
        ring_c.append(cs)
    if c0 > 0:
        ring_r.append(rs)
        ring_c.append(np.full(rs.size, c0 - 1))
    if c1 < cols:
        ring_r.append(rs)
        ring_c.append(np.full(rs.size, c1))
    if not ring_r:
        return math.inf
    rr = np.concatenate(ring_r)
    cc = np.concatenate(ring_c)
    total = _octile(rr - s[0], cc - s[1], c_w, d_w) + _octile(rr - g[0], cc - g[1], c_w, d_w)
    return float(total.min())


def _windowed_search(v: np.ndarray, extra: np.ndarray | None, scale: int, resolution_m: float,
                     s: tuple[int, int], g: tuple[int, int], weights: tuple[int, int]
                     ) -> tuple[np.ndarray | None, bool]:
    """A* in a window around s and g, grown until the result is provably the global optimum.

    tcod's Pathfinder costs O(window cells) to set up, which dominates on a 650 x 650
    grid; most paths stay near the start-goal box. A window result is accepted when its
    cost is at most the exit bound (no path through the outside can be cheaper), otherwise
    the window grows (x4 margin, then the whole grid). Costs are computed per window
    (:func:`_cost_units`), not for the whole grid. When the goal is unreachable inside a
    window and start and goal lie in different 4-components of the whole graph (the
    planner's reachability, see the module docstring), no larger window can reach it
    either: stop instead of flooding ever larger windows.
    """
    rows, cols = v.shape
    span = max(abs(s[0] - g[0]), abs(s[1] - g[1]))
    margin = 32 + span // 4
    min_cost = scale
    while True:
        win = (max(min(s[0], g[0]) - margin, 0), min(max(s[0], g[0]) + margin + 1, rows),
               max(min(s[1], g[1]) - margin, 0), min(max(s[1], g[1]) + margin + 1, cols))
        full = win == (0, rows, 0, cols)
        r0, r1, c0, c1 = win
        v_win = v[r0:r1, c0:c1]
        cost = _cost_units(v_win, None if extra is None else extra[r0:r1, c0:c1], scale, resolution_m)
        path, overflowed, d_goal = _search(v_win, cost, (s[0] - r0, s[1] - c0), (g[0] - r0, g[1] - c0),
                                           weights, min_cost)
        if overflowed:
            return None, True
        bound = math.inf if full else _exit_bound(v.shape, win, s, g, weights[0] * min_cost, weights[1] * min_cost)
        if path is not None and d_goal <= bound:
            return path + np.array([r0, c0], dtype=np.int64), False
        if full:
            return None, False
        if path is None:
            labels = label_components(v)
            if labels[s] != labels[g]:
                return None, False
        margin *= 4


def _safe_weights(n_vertices: int, max_cost: int) -> tuple[int, int]:
    """The most precise convergent for which no simple path can reach 2^30."""
    for c_w, d_w in reversed(_SQRT2_CONVERGENTS):
        if (n_vertices + 1) * d_w * max_cost < _LIMIT:
            return c_w, d_w
    return _SQRT2_CONVERGENTS[0]


def plan(vertices: np.ndarray, start_rc: tuple[int, int], goal_rc: tuple[int, int],
         extra_cost: np.ndarray | None = None, *, resolution_m: float = 0.05,
         max_snap_m: float | None = None) -> PlanResult:
    """Shortest path on M(k) from ``start_rc`` to ``goal_rc`` (cells (row, col)).

    A start that is not a vertex snaps to the nearest vertex; a goal that is not a vertex
    snaps to the nearest vertex reachable from the (snapped) start (nearest in cells,
    Euclidean). ``max_snap_m`` (m) bounds either snap. ``extra_cost`` (rows, cols) >= 0
    is in metres (see the module docstring); ``resolution_m`` is the cell side R. No path
    gives ``ok=False`` with a reason, never an exception (bad arguments raise ValueError).
    """
    v = np.asarray(vertices, dtype=bool)
    if v.ndim != 2:
        raise ValueError(f"vertices must be 2-D, got shape {v.shape}")
    if not resolution_m > 0:
        raise ValueError(f"resolution_m must be > 0, got {resolution_m}")
    rows, cols = v.shape
    start = (int(start_rc[0]), int(start_rc[1]))
    goal = (int(goal_rc[0]), int(goal_rc[1]))
    notes: list[str] = []

    def on_graph(rc: tuple[int, int]) -> bool:
        return 0 <= rc[0] < rows and 0 <= rc[1] < cols and bool(v[rc])

    def too_far(a: tuple[int, int], b: tuple[int, int]) -> bool:
        return max_snap_m is not None and math.hypot(a[0] - b[0], a[1] - b[1]) * resolution_m > max_snap_m

    s = start
    if not on_graph(start):
        snapped = nearest_true(v, start)
        if snapped is None:
            return _fail("the graph has no vertices", start, goal)
        if too_far(start, snapped):
            return _fail(f"start {start} is off the graph and its nearest vertex {snapped} is beyond max_snap_m",
                         start, goal)
        notes.append(f"start {start} snapped to {snapped}")
        s = snapped
    g = goal
    if not on_graph(goal):
        labels = label_components(v)
        snapped = nearest_true(labels == labels[s], goal)
        assert snapped is not None  # s itself qualifies
        if too_far(goal, snapped):
            return _fail(f"goal {goal} is off the graph and the nearest vertex reachable from start is "
                         f"{snapped}, beyond max_snap_m", s, goal)
        notes.append(f"goal {goal} snapped to {snapped}")
        g = snapped

    if extra_cost is None:
        scale = 1
        extra = None
    else:
        extra = np.asarray(extra_cost, dtype=np.float64)
        if extra.shape != v.shape:
            raise ValueError(f"extra_cost shape {extra.shape} differs from vertices {v.shape}")
        # Two reductions instead of full-grid temporaries: NaN propagates through min/max
        # and fails both comparisons, -inf fails the first, +inf the second.
        lo, hi = (float(extra.min()), float(extra.max())) if extra.size else (0.0, 0.0)
        if not (lo >= 0.0 and hi < math.inf):
            raise ValueError("extra_cost must be finite and >= 0")
        scale = _DEFAULT_SCALE_EXTRA
        # The largest cost unit comes from the largest extra cost: x / R, 1 + x, S * x and
        # rint are all monotone in IEEE arithmetic, so this is the max of the unit array.
        if np.rint(scale * (1.0 + hi / resolution_m)) >= 2**24:
            raise ValueError("extra_cost too large for integer path costs (keep it below ~1e5 R)")

    weights = _DEFAULT_WEIGHTS
    path, overflowed = _windowed_search(v, extra, scale, resolution_m, s, g, weights)
    if overflowed:
        max_cost = int(_cost_units(v, extra, scale, resolution_m).max(initial=1))
        weights = _safe_weights(int(v.sum()), max_cost)
        path, overflowed = _windowed_search(v, extra, scale, resolution_m, s, g, weights)
        if overflowed:  # cannot happen with _safe_weights, but never return a wrong path
            return _fail("path cost overflows tcod's integer distances", s, g)
        notes.append(f"coarse weights {weights[1]}/{weights[0]} after an integer overflow")
    if path is None:
        return _fail(f"goal {g} is not reachable from start {s}", s, g)

    steps = np.abs(np.diff(path, axis=0)).sum(axis=1)  # 1 = cardinal, 2 = diagonal
    step_len = np.where(steps == 2, math.sqrt(2.0), 1.0) * resolution_m
    length = float(step_len.sum())
    cost = length
    if extra is not None and len(path) > 1:
        cost += float((step_len / resolution_m * extra[path[1:, 0], path[1:, 1]]).sum())
    precision = abs(weights[1] / weights[0] - math.sqrt(2.0)) / math.sqrt(2.0)
    return PlanResult(ok=True, cells=path, length_m=length, reason="; ".join(notes), cost_m=cost,
                      start_rc=s, goal_rc=g, precision=precision)


def path_to_world(grid: GridGraph, cells: np.ndarray) -> np.ndarray:
    """Way-points (n, 2) (x, y) in metres at the centres of ``cells`` (n, 2) (row, col)."""
    return grid.cell_to_world(np.asarray(cells).reshape(-1, 2))


def smooth_path(vertices: np.ndarray, cells: np.ndarray, max_skip: int = 64) -> np.ndarray:
    """Shortcut a grid path by line of sight; returns the cells kept, first and last included.

    From each kept cell, the next one is the farthest later cell of the path (at most
    ``max_skip`` ahead) whose straight segment, centre to centre, touches only vertices
    (the supercover of :mod:`fleet.traversal`: a segment through a corner touches all four
    cells around it, so no shortcut cuts a corner either). Every point of the result is
    therefore inside the graph, and the local planner densifies it back to steps of at most
    one cell. The 8-connected staircase becomes straight runs at any angle: shorter, and
    without the turn at every step that makes the commanded w chatter.
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    n = len(cells)
    if n <= 2:
        return cells
    flat_v = np.asarray(vertices, dtype=bool).reshape(-1)
    centre = cells[:, ::-1].astype(np.float64) + 0.5  # (col, row) + 0.5: cell centres in grid units
    keep = [0]
    i = 0
    while i < n - 1:
        j = _farthest_clear(flat_v, vertices.shape, centre[i], centre, i + 1, max_skip)
        j = i + 1 if j is None else j
        keep.append(j)
        i = j
    return cells[keep]


def smooth_path_from(vertices: np.ndarray, cells: np.ndarray, start_gu: ArrayLike, max_skip: int = 64) -> np.ndarray:
    """:func:`smooth_path` for a path that starts at the point ``start_gu`` (grid units,
    ``(col, row)`` space) inside ``cells[0]`` rather than at that cell's centre.

    Returns the cells to drive through *after* the start point: the first shortcut is taken
    from the start point itself, by the same line-of-sight rule, so the path
    ``start, centres of the result`` touches only vertices. ``cells[0]`` comes first only when
    no shortcut from the start point is clear (the start point to its own cell's centre
    stays inside that cell); the last cell is always kept, so the path still ends at the
    goal cell's centre. The robot's brain starts every replan at the way-point it tracks
    (``docs/controller.md``, "Replans").
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    start = np.asarray(start_gu, dtype=np.float64).reshape(2)
    if len(cells) == 1:
        return cells
    flat_v = np.asarray(vertices, dtype=bool).reshape(-1)
    centre = cells[:, ::-1].astype(np.float64) + 0.5
    j = _farthest_clear(flat_v, vertices.shape, start, centre, 1, max_skip)
    if j is None:
        return smooth_path(vertices, cells, max_skip)
    return smooth_path(vertices, cells[j:], max_skip)


def _farthest_clear(flat_v: np.ndarray, shape: tuple[int, int], origin: np.ndarray, centre: np.ndarray, first: int,
                    max_skip: int) -> int | None:
    """The largest index ``j`` in ``first .. first + max_skip - 1`` (at most the last) whose
    segment from ``origin`` to ``centre[j]`` (grid units) touches only vertices, or None."""
    last = min(len(centre), first + max_skip) - 1
    if last < first:
        return None
    # The farthest candidate alone first: when it is clear it is the answer (on open
    # ground most of the time), for a fraction of the cost of tracing every candidate.
    _, flat = traverse_grid_units(origin[None, :], centre[last:last + 1], shape)
    if flat_v[flat].all():
        return last
    if last == first:
        return None
    # Clearance is not monotone along the path: the farthest clear candidate wins.
    js = np.arange(first, last)
    ray, flat = traverse_grid_units(np.broadcast_to(origin, (len(js), 2)), centre[js], shape)
    bad = np.zeros(len(js), dtype=bool)
    bad[ray[~flat_v[flat]]] = True
    ok = np.flatnonzero(~bad)
    return int(js[ok[-1]]) if ok.size else None
