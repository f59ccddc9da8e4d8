"""Space-time planning: prioritized planning with safe intervals (SIPP).

A robot plans its path against the timed paths of the robots that rank above it in the
traffic rule's total order (``robot_agent.traffic.priority_key``). The result is a path
with waits: the grid cells to drive through and, for each, the earliest tick at which the
robot may make it its way-point. ``docs/traffic.md`` says why SIPP (Phillips and
Likhachev 2011) rather than windowed cooperative A* (Silver 2005), and why prioritized
planning with the rule's order cannot deadlock.

The model (all times in integer ticks):

* **Graph**: the grid's vertices, 8-connected with the corner rule of
  :mod:`robot_agent.planner` (a diagonal step needs both orthogonal neighbours to be
  vertices). A step takes ``cardinal_ticks`` or ``diagonal_ticks``: its length at v_max,
  rounded up to whole ticks (:func:`step_ticks`), so a robot can always keep the pace.
* **Holds**: a robot that enters cell ``c_k`` at tick ``a_k`` holds it during
  ``[a_k, a_{k+1} - 1]`` and the last cell forever; ``a_{k+1} >= a_k + d(c_k, c_{k+1})``.
  That is the traffic rule's hold (the current way-point), whose separation keeps the bodies
  apart.
* **Reservations**: a higher-priority robot's way-point ``p_i`` entered at ``t_i`` reserves,
  during ``[t_i - slack, t_{i+1} - 1 + slack]`` (its last one until forever), every cell whose
  centre is closer than the separation to ``p_i``. A cell's *safe intervals* are the gaps
  between its reservations.
* **Window**: reservations that begin after ``t0 + window_ticks`` are dropped; a search state
  reached after the window end in an unbounded safe interval completes along the static
  shortest path (an exact heuristic, so the completion is optimal for the windowed
  problem). Together with ``max_expansions`` this bounds the work per plan.

Pure: numpy, tcod and the grid frame of ``fleet.mapio``; no transport, no clock.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import tcod.path

from fleet.mapio import world_to_grid_units
from robot_agent.planner import smooth_path

#: A tick later than any plan: "forever".
INF = 2**62

_STEPS = ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


def step_ticks(resolution_m: float, v_max_mps: float, sample_time_s: float) -> tuple[int, int]:
    """(cardinal, diagonal) step durations in ticks: the step's length at v_max, rounded up."""
    per_tick = v_max_mps * sample_time_s
    cardinal = max(1, math.ceil(resolution_m / per_tick - 1e-9))
    diagonal = max(cardinal, math.ceil(math.sqrt(2.0) * resolution_m / per_tick - 1e-9))
    return cardinal, diagonal


@dataclass(frozen=True)
class SpaceTimeParams:
    """The planner's knobs (ticks, m)."""

    cardinal_ticks: int
    diagonal_ticks: int
    #: Reservations beginning later than this after the plan's start are ignored.
    window_ticks: int = 600
    #: Search states expanded at most; beyond, the plan fails (the caller falls back).
    max_expansions: int = 15_000
    #: A reservation that covers the start cell at the start tick counts there only this many
    #: ticks later (the robot cannot be anywhere else now); None: never (the whole interval
    #: is ignored).
    start_grace_ticks: int | None = None


@dataclass(frozen=True)
class TimedPath:
    """A robot's published path: way-points (n, 2) (m) and the tick each is entered (n,)."""

    points: np.ndarray
    ticks: np.ndarray


@dataclass(frozen=True)
class SpaceTimeResult:
    """``cells`` (n, 2) (row, col) from the start to the goal, ``ticks`` (n,) the earliest
    tick to enter each (``ticks[0]`` = the start tick); ``reason`` says why planning failed."""

    ok: bool
    cells: np.ndarray
    ticks: np.ndarray
    reason: str = ""
    expansions: int = 0
    #: The plan reached past the window: later reservations were not looked at.
    truncated: bool = False


class Reservations(Protocol):
    """Reserved tick intervals of one cell: sorted, disjoint, closed ``(lo, hi)``."""

    def intervals(self, r: int, c: int) -> list[tuple[int, int]]: ...


def merge(intervals: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Union of closed integer intervals, sorted; touching ones ([1, 2] and [3, 4]) are joined."""
    out: list[tuple[int, int]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1] + 1:
            if hi > out[-1][1]:
                out[-1] = (out[-1][0], hi)
        else:
            out.append((lo, hi))
    return out


@dataclass
class TableReservations:
    """Reservations given cell by cell: ``{(r, c): [(lo, hi), ...]}`` (tests, CBS constraints)."""

    table: dict[tuple[int, int], list[tuple[int, int]]]

    def intervals(self, r: int, c: int) -> list[tuple[int, int]]:
        return merge(self.table.get((r, c), []))


class DiskReservations:
    """Reservations of way-points inflated by a separation: a cell is reserved while a
    reserving point lies closer than ``separation_m`` to its centre. Looked up lazily per
    cell (one vectorised distance test over all points) and cached."""

    def __init__(self, points_rc: np.ndarray, lo: np.ndarray, hi: np.ndarray, separation_cells: float) -> None:
        """``points_rc`` (n, 2) in fractional cell units (row, col) of the cell centres' frame
        (cell (r, c)'s centre is (r, c)); ``lo``/``hi`` (n,) the closed tick interval of each."""
        self.p = np.asarray(points_rc, dtype=np.float64).reshape(-1, 2)
        self.lo = np.asarray(lo, dtype=np.int64).reshape(-1)
        self.hi = np.asarray(hi, dtype=np.int64).reshape(-1)
        self.sep2 = float(separation_cells) ** 2
        self._cache: dict[tuple[int, int], list[tuple[int, int]]] = {}

    def intervals(self, r: int, c: int) -> list[tuple[int, int]]:
        key = (r, c)
        got = self._cache.get(key)
        if got is None:
            if len(self.p):
                d2 = (self.p[:, 0] - r) ** 2 + (self.p[:, 1] - c) ** 2
                m = d2 < self.sep2
                got = merge(list(zip(self.lo[m].tolist(), self.hi[m].tolist()))) if m.any() else []
            else:
                got = []
            self._cache[key] = got
        return got


def reservations_from_paths(paths: list[TimedPath], static_points: list[tuple[float, float]], *,
                            origin_xy_m: tuple[float, float], resolution_m: float, separation_m: float,
                            now: int, slack_ticks: int, window_ticks: int,
                            lags: list[int] | None = None, yaw_rad: float = 0.0) -> DiskReservations:
    """The reservations of higher-priority robots' timed paths and of static points (held forever).

    ``origin_xy_m``, ``resolution_m``, ``yaw_rad``: the grid's frame (``fleet.mapio``).
    ``lags`` (ticks, one per path, >= 0): how late each robot is against its own timing now;
    its ticks are shifted by it (a robot that is late stays late). Intervals that ended before
    ``now`` or begin after ``now + window_ticks`` are dropped.
    """
    pts: list[np.ndarray] = []
    los: list[np.ndarray] = []
    his: list[np.ndarray] = []
    for k, tp in enumerate(paths):
        p = np.asarray(tp.points, dtype=np.float64).reshape(-1, 2)
        t = np.asarray(tp.ticks, dtype=np.int64).reshape(-1)
        if len(p) == 0:
            continue
        t = t + (lags[k] if lags is not None else 0)
        lo = t - slack_ticks
        hi = np.concatenate([t[1:] - 1, [INF - slack_ticks]]) + slack_ticks
        keep = (hi >= now) & (lo <= now + window_ticks)
        pts.append(p[keep])
        los.append(lo[keep])
        his.append(hi[keep])
    if static_points:
        pts.append(np.asarray(static_points, dtype=np.float64).reshape(-1, 2))
        los.append(np.full(len(static_points), now, dtype=np.int64))
        his.append(np.full(len(static_points), INF, dtype=np.int64))
    if pts:
        gu = world_to_grid_units(np.concatenate(pts), origin_xy_m, resolution_m, yaw_rad)  # (col, row)
        rc = gu[:, ::-1] - 0.5  # cell (r, c)'s centre at (r, c)
        lo_all, hi_all = np.concatenate(los), np.concatenate(his)
    else:
        rc, lo_all, hi_all = np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return DiskReservations(rc, lo_all, hi_all, separation_m / resolution_m)


def distance_map(vertices: np.ndarray, goal: tuple[int, int], cardinal: int, diagonal: int,
                 box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Ticks from every cell to ``goal`` alone on the graph (INF where unreachable), by tcod.

    ``box`` (r0, r1, c0, c1): only paths inside it (INF outside). Distances inside a box are
    at least the true ones, so as a heuristic the plan stays valid but may not be the
    earliest; a search that finds nothing in the box is repeated on the whole graph.
    """
    full = np.asarray(vertices, dtype=bool)
    if box is not None:
        r0, r1, c0, c1 = box
        inner = distance_map(full[r0:r1, c0:c1], (goal[0] - r0, goal[1] - c0), cardinal, diagonal)
        out = np.full(full.shape, INF, dtype=np.int64)
        out[r0:r1, c0:c1] = inner
        return out
    v = full
    graph = tcod.path.CustomGraph(v.shape)
    for d in _STEPS[:4]:
        graph.add_edge(d, cardinal, cost=v)
    rows, cols = v.shape
    for dr, dc in _STEPS[4:]:
        cond = np.zeros(v.shape, dtype=bool)
        r0, r1 = max(0, -dr), rows - max(0, dr)
        c0, c1 = max(0, -dc), cols - max(0, dc)
        np.logical_and(v[r0 + dr:r1 + dr, c0:c1], v[r0:r1, c0 + dc:c1 + dc], out=cond[r0:r1, c0:c1])
        graph.add_edge((dr, dc), diagonal, cost=v, condition=cond)
    pf = tcod.path.Pathfinder(graph)
    pf.add_root(goal)
    pf.resolve()
    dist = np.asarray(pf.distance, dtype=np.int64)
    big = np.iinfo(pf.distance.dtype).max
    dist[dist == big] = INF
    return dist


def _safe(reserved: list[tuple[int, int]], t0: int) -> list[tuple[int, int]]:
    """Safe intervals (closed) from ``t0`` on, the complement of ``reserved``."""
    out = []
    lo = t0
    for a, b in reserved:
        if b < lo:
            continue
        if a > lo:
            out.append((lo, a - 1))
        lo = max(lo, b + 1)
        if lo >= INF:
            return out
    out.append((lo, INF))
    return out


def plan_spacetime(vertices: np.ndarray, start: tuple[int, int], goal: tuple[int, int], t0: int,
                   reservations: Reservations, params: SpaceTimeParams,
                   dist: np.ndarray | None = None) -> SpaceTimeResult:
    """The earliest-arrival path with waits from ``start`` (held at ``t0``) to ``goal`` (then held forever).

    ``dist``: :func:`distance_map` to ``goal`` (computed when not given). Reservations that
    cover the start cell at ``t0`` itself are ignored there for ``params.start_grace_ticks``:
    the robot is in that cell now, and the traffic rule, not the plan, answers for the present;
    after that it must be gone (no plan, where it cannot be: the caller plans alone).
    """
    v = np.asarray(vertices, dtype=bool)
    rows, cols = v.shape
    card, diag = params.cardinal_ticks, params.diagonal_ticks
    empty = SpaceTimeResult(False, np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    for name, rc in (("start", start), ("goal", goal)):
        if not (0 <= rc[0] < rows and 0 <= rc[1] < cols and v[rc]):
            return SpaceTimeResult(False, empty.cells, empty.ticks, f"{name} {rc} is not a vertex")
    if dist is None:
        dist = distance_map(v, goal, card, diag)
    if dist[start] >= INF:
        return SpaceTimeResult(False, empty.cells, empty.ticks, f"goal {goal} is not reachable from {start}")
    t_end = t0 + params.window_ticks

    safe_cache: dict[tuple[int, int], list[tuple[int, int]]] = {}

    def safe_of(r: int, c: int) -> list[tuple[int, int]]:
        got = safe_cache.get((r, c))
        if got is None:
            res = [(a, b) for a, b in reservations.intervals(r, c) if a <= t_end]
            if (r, c) == start:
                # In that cell now: the rule answers for the present, and the plan only for
                # getting out in time (a robot that sat out a higher robot's pass through its
                # start would hold that robot up for good).
                grace = params.start_grace_ticks
                res = [(a, b) for a, b in res if not a <= t0 <= b] if grace is None else [
                    (max(a, t0 + grace), b) if a <= t0 <= b else (a, b) for a, b in res]
                res = [(a, b) for a, b in res if a <= b]
            got = safe_cache[(r, c)] = _safe(res, t0)
        return got

    s_iv = safe_of(*start)
    if not s_iv or s_iv[0][0] != t0:
        return SpaceTimeResult(False, empty.cells, empty.ticks, "the start is reserved now")
    # State: (cell, safe interval index); g = arrival tick.
    start_state = (start[0], start[1], 0)
    best: dict[tuple[int, int, int], int] = {start_state: t0}
    parent: dict[tuple[int, int, int], tuple[int, int, int] | None] = {start_state: None}
    # Ties in f go to the later arrival (deeper state): on a grid many paths tie, and
    # breadth among them is wasted work.
    heap = [(t0 + int(dist[start]), -t0, start_state)]
    closed: set[tuple[int, int, int]] = set()
    expansions = 0
    while heap:
        _, neg_a, state = heapq.heappop(heap)
        a = -neg_a
        if state in closed or best.get(state, INF) < a:
            continue
        closed.add(state)
        r, c, k = state
        hi_c = safe_of(r, c)[k][1]
        if hi_c >= INF and ((r, c) == goal or a >= t_end):
            cells, ticks = _unwind(parent, best, state)
            truncated = (r, c) != goal
            if truncated:
                more = _descend(v, dist, (r, c), a, card, diag)
                if more is None:
                    return SpaceTimeResult(False, empty.cells, empty.ticks,
                                           "the distance map does not match the graph", expansions)
                cells, ticks = cells + more[0], ticks + more[1]
            return SpaceTimeResult(True, np.asarray(cells, np.int64).reshape(-1, 2), np.asarray(ticks, np.int64),
                                   "", expansions, truncated)
        expansions += 1
        if expansions > params.max_expansions:
            return SpaceTimeResult(False, empty.cells, empty.ticks,
                                   f"no plan within {params.max_expansions} expansions", expansions)
        for dr, dc in _STEPS:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols and v[nr, nc]):
                continue
            if dr and dc:
                if not (v[r + dr, c] and v[r, c + dc]):
                    continue
                d = diag
            else:
                d = card
            h = int(dist[nr, nc])
            if h >= INF:
                continue
            for j, (lo_n, hi_n) in enumerate(safe_of(nr, nc)):
                if lo_n > hi_c + 1:
                    break  # must leave c by hi_c: later intervals cannot be reached from here
                t = max(a + d, lo_n)
                if t > hi_n or t > hi_c + 1:
                    continue
                ns = (nr, nc, j)
                if t < best.get(ns, INF):
                    best[ns] = t
                    parent[ns] = state
                    heapq.heappush(heap, (t + h, -t, ns))
    return SpaceTimeResult(False, empty.cells, empty.ticks, "no conflict-free path", expansions)


def smooth_timed(vertices: np.ndarray, cells: np.ndarray, ticks: np.ndarray, reservations: Reservations,
                 params: SpaceTimeParams, cells_per_tick: float) -> tuple[np.ndarray, np.ndarray]:
    """A timed grid path with its wait-free runs straightened where that stays conflict-free.

    A plan's cells form a staircase paced to whole ticks per step (:func:`step_ticks`), slower
    than v_max and turning at every step. Between two waits (a step that takes longer than
    its duration), the run is shortcut by line of sight (:func:`robot_agent.planner.smooth_path`),
    sampled every cell and paced at ``cells_per_tick`` (v_max) from the tick the robot leaves
    the run's first cell. The straightened run is kept only if, in the hold model, every
    sample's cell is free of ``reservations`` while it is held, and so is the run's last cell
    from the new (earlier) arrival to the planned one: the result is conflict-free wherever
    the plan was. Otherwise the run keeps its staircase.

    Returns points (m, 2) in cell coordinates (row, col; cell (r, c)'s centre is (r, c)),
    without the start cell, and the tick (m,) at which each may be entered.
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    ticks = np.asarray(ticks, dtype=np.int64).reshape(-1)
    if len(cells) < 2:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    diag = np.abs(np.diff(cells, axis=0)).sum(axis=1) == 2
    dur = np.where(diag, params.diagonal_ticks, params.cardinal_ticks)
    waits = np.nonzero(np.diff(ticks) > dur)[0]  # the robot waits in cell k before stepping on
    bounds = [0] + [int(k) for k in waits if k > 0] + [len(cells) - 1]
    out_p: list[np.ndarray] = []
    out_t: list[np.ndarray] = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        stair_p = cells[a + 1:b + 1].astype(np.float64)
        stair_t = ticks[a + 1:b + 1]
        got = _straighten(vertices, cells[a:b + 1], int(ticks[a + 1] - dur[a]), int(ticks[b]),
                          reservations, cells_per_tick)
        if got is None:
            out_p.append(stair_p)
            out_t.append(stair_t)
        else:
            out_p.append(got[0])
            out_t.append(got[1])
    return np.concatenate(out_p), np.concatenate(out_t)


def _straighten(vertices: np.ndarray, run: np.ndarray, leave: int, arrive: int, reservations: Reservations,
                cells_per_tick: float) -> tuple[np.ndarray, np.ndarray] | None:
    """One wait-free run ``run`` (cells), left at tick ``leave``, planned to arrive at ``arrive``:
    the straightened samples and their ticks, or None where they would meet a reservation."""
    kept = smooth_path(vertices, run).astype(np.float64)
    if len(kept) >= len(run):
        return None  # nothing to straighten
    seg = np.hypot(*np.diff(kept, axis=0).T)
    pts = [kept[:1]]
    for p, q, L in zip(kept[:-1], kept[1:], seg):
        n = max(1, int(math.ceil(L - 1e-9)))
        pts.append(p + (q - p) * (np.arange(1, n + 1) / n)[:, None])
    dense = np.concatenate(pts)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))])
    t = leave + np.ceil(cum / cells_per_tick - 1e-9).astype(np.int64)
    if int(t[-1]) > arrive:
        return None  # no faster than the staircase (it keeps its own pace)
    rc = np.rint(dense).astype(np.int64)
    holds_to = np.concatenate([t[1:] - 1, [arrive]])  # the last cell: until the planned arrival
    for i in range(1, len(dense)):
        lo, hi = int(t[i]), int(max(holds_to[i], t[i]))
        for a, b in reservations.intervals(int(rc[i, 0]), int(rc[i, 1])):
            if a <= hi and b >= lo:
                return None
    return dense[1:], t[1:]


def _unwind(parent: dict[tuple[int, int, int], tuple[int, int, int] | None], best: dict[tuple[int, int, int], int],
            state: tuple[int, int, int]) -> tuple[list[tuple[int, int]], list[int]]:
    cells: list[tuple[int, int]] = []
    ticks: list[int] = []
    s: tuple[int, int, int] | None = state
    while s is not None:
        cells.append((s[0], s[1]))
        ticks.append(best[s])
        s = parent[s]
    return cells[::-1], ticks[::-1]


def _descend(v: np.ndarray, dist: np.ndarray, cell: tuple[int, int], a: int, card: int,
             diag: int) -> tuple[list[tuple[int, int]], list[int]] | None:
    """Follow the distance map's gradient from ``cell`` (entered at ``a``) to the goal, without
    waits (None: the map has no descent there, i.e. it was made for another graph)."""
    rows, cols = v.shape
    cells: list[tuple[int, int]] = []
    ticks: list[int] = []
    r, c = cell
    while dist[r, c] > 0:
        for dr, dc in _STEPS:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols and v[nr, nc]):
                continue
            if dr and dc and not (v[r + dr, c] and v[r, c + dc]):
                continue
            d = diag if dr and dc else card
            if dist[nr, nc] + d == dist[r, c]:
                r, c, a = nr, nc, a + d
                cells.append((r, c))
                ticks.append(a)
                break
        else:
            return None
    return cells, ticks


def conflicts(cells_a: np.ndarray, ticks_a: np.ndarray, cells_b: np.ndarray, ticks_b: np.ndarray,
              separation_cells: float) -> int | None:
    """The first tick at which two timed cell paths hold cells closer than the separation (None: never)."""
    t_lo = int(max(ticks_a[0], ticks_b[0]))
    t_hi = int(max(ticks_a[-1], ticks_b[-1]))
    ts = np.arange(t_lo, t_hi + 1)
    ia = np.searchsorted(ticks_a, ts, side="right") - 1
    ib = np.searchsorted(ticks_b, ts, side="right") - 1
    pa = np.asarray(cells_a)[ia]
    pb = np.asarray(cells_b)[ib]
    bad = ((pa - pb) ** 2).sum(axis=1) < separation_cells ** 2
    if not bad.any():
        return None
    return int(ts[np.argmax(bad)])
