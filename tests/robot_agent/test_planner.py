"""The planner against a float Dijkstra (scipy.sparse.csgraph) on an explicitly built graph."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

import robot_agent.planner as planner_mod
from fleet.grid import GridGraph
from fleet.mapio import OccupancyMap
from robot_agent.planner import path_to_world, plan

R = 0.05
SHARED = Path(__file__).resolve().parents[2].parent / "shared"


def oracle_costs(v: np.ndarray, extra: np.ndarray | None, start: tuple[int, int]) -> np.ndarray:
    """Float Dijkstra from ``start`` with the documented edge rule and cost (edges built
    independently of the planner: every ordered pair of 8-neighbours, filtered by the rule)."""
    rows, cols = v.shape
    ex = np.zeros(v.shape) if extra is None else extra
    src, dst, w = [], [], []
    rr, cc = np.nonzero(v)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if (dr, dc) == (0, 0):
                continue
            r2, c2 = rr + dr, cc + dc
            inside = (r2 >= 0) & (r2 < rows) & (c2 >= 0) & (c2 < cols)
            ok = inside.copy()
            ok[inside] = v[r2[inside], c2[inside]]
            if dr and dc:
                ok[ok] = v[rr[ok] + dr, cc[ok]] & v[rr[ok], cc[ok] + dc]
            step = R * (math.sqrt(2.0) if dr and dc else 1.0)
            src.append(rr[ok] * cols + cc[ok])
            dst.append(r2[ok] * cols + c2[ok])
            w.append(step * (1.0 + ex[r2[ok], c2[ok]] / R))
    graph = coo_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))),
                       shape=(rows * cols, rows * cols)).tocsr()
    return dijkstra(graph, indices=start[0] * cols + start[1]).reshape(rows, cols)


def check_path(v: np.ndarray, cells: np.ndarray) -> None:
    assert v[cells[:, 0], cells[:, 1]].all(), "path leaves the graph"
    d = np.diff(cells, axis=0)
    assert (np.abs(d).max(axis=1) == 1).all(), "steps must be to a neighbour"
    for (r, c), (dr, dc) in zip(cells[:-1], d):
        if dr and dc:
            assert v[r + dr, c] and v[r, c + dc], "diagonal step cuts a corner"


def path_cost(cells: np.ndarray, extra: np.ndarray | None) -> tuple[float, float]:
    d = np.abs(np.diff(cells, axis=0)).sum(axis=1)
    step = np.where(d == 2, math.sqrt(2.0), 1.0) * R
    length = float(step.sum())
    if extra is None:
        return length, length
    return length, length + float((step / R * extra[cells[1:, 0], cells[1:, 1]]).sum())


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), density=st.sampled_from([0.6, 0.75, 0.9]), with_extra=st.booleans())
def test_optimal_against_float_dijkstra(seed, density, with_extra) -> None:
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(4, 60)), int(rng.integers(4, 60))
    v = rng.random((rows, cols)) < density
    extra = None
    if with_extra:
        # Multiples of R/16 are represented exactly by the planner's integer costs.
        extra = np.where(rng.random((rows, cols)) < 0.3, rng.integers(0, 64, (rows, cols)) * (R / 16), 0.0)
    verts = np.argwhere(v)
    if len(verts) < 2:
        return
    s = tuple(int(x) for x in verts[rng.integers(len(verts))])
    g = tuple(int(x) for x in verts[rng.integers(len(verts))])
    res = plan(v, s, g, extra, resolution_m=R)
    best = oracle_costs(v, extra, s)[g]
    if not np.isfinite(best):
        assert not res.ok and "not reachable" in res.reason
        return
    assert res.ok, res.reason
    assert res.precision < 1e-7
    assert tuple(res.cells[0]) == s and tuple(res.cells[-1]) == g
    check_path(v, res.cells)
    length, cost = path_cost(res.cells, extra)
    assert res.length_m == pytest.approx(length, rel=1e-12)
    assert res.cost_m == pytest.approx(cost, rel=1e-12)
    # tcod's integer weights 3363/2378 differ from sqrt(2) by 4.4e-8 relative.
    assert cost <= best * (1 + 1e-7) + 1e-12
    assert cost >= best * (1 - 1e-12) - 1e-12


def test_never_cuts_a_corner() -> None:
    v = np.ones((3, 3), bool)
    v[0, 1] = v[1, 0] = False  # (0,0) -> (1,1) would squeeze between two blocked cells
    assert not plan(v, (0, 0), (1, 1)).ok
    v[1, 0] = True  # one orthogonal free: still not a diagonal step
    res = plan(v, (0, 0), (1, 1), resolution_m=R)
    assert res.ok and len(res.cells) == 3
    assert res.length_m == pytest.approx(2 * R)


def test_extra_cost_is_a_cost_not_a_wall() -> None:
    v = np.ones((3, 9), bool)
    extra = np.zeros(v.shape)
    extra[:, 4] = 1.0  # a parked robot across the whole corridor
    res = plan(v, (1, 0), (1, 8), extra, resolution_m=R)
    assert res.ok
    assert res.cost_m == pytest.approx(8 * R + 1.0)
    extra[0, 4] = 0.0  # a cheaper gap: the path detours through it
    res = plan(v, (1, 0), (1, 8), extra, resolution_m=R)
    assert res.ok and tuple(res.cells[4]) == (0, 4)
    with pytest.raises(ValueError):
        plan(v, (1, 0), (1, 8), -extra)


def test_snapping_and_failures() -> None:
    v = np.zeros((10, 20), bool)
    v[2:8, 1:8] = True  # left room
    v[2:8, 12:19] = True  # right room, not connected
    # Start off the graph snaps to its nearest vertex.
    res = plan(v, (0, 3), (5, 5))
    assert res.ok and res.start_rc == (2, 3) and "start" in res.reason
    # A goal off the graph snaps into the start's component, even if another is nearer.
    res = plan(v, (5, 3), (5, 11))
    assert res.ok and res.goal_rc == (5, 7) and "goal" in res.reason
    # A goal on the graph but unreachable is a failure, not an exception.
    res = plan(v, (5, 3), (5, 15))
    assert not res.ok and "not reachable" in res.reason and res.cells.shape == (0, 2)
    # Snap distance bound.
    assert not plan(v, (5, 3), (5, 11), max_snap_m=0.1, resolution_m=R).ok
    assert not plan(np.zeros((4, 4), bool), (0, 0), (3, 3)).ok
    # Start outside the grid.
    assert plan(v, (-5, -5), (5, 5)).start_rc == (2, 1)
    # Start equals goal.
    res = plan(v, (4, 4), (4, 4))
    assert res.ok and res.length_m == 0.0 and res.cells.shape == (1, 2)


def test_integer_overflow_falls_back_to_coarse_weights(monkeypatch) -> None:
    rng = np.random.default_rng(3)
    v = rng.random((30, 30)) < 0.85
    v[0, :] = v[:, 0] = True
    extra = np.full(v.shape, 0.5)
    monkeypatch.setattr(planner_mod, "_LIMIT", 10**6)
    res = plan(v, (0, 0), (0, 29), extra, resolution_m=R)
    assert res.ok and "coarse" in res.reason
    check_path(v, res.cells)
    best = oracle_costs(v, extra, (0, 0))[0, 29]
    assert res.cost_m <= best * (1 + 2 * res.precision) + 1e-12


def test_path_to_world_gives_cell_centres() -> None:
    g = GridGraph.from_occupancy(OccupancyMap(np.zeros((5, 6), np.int8), 0.05, (-1.0, 2.0)), 0.05)
    w = path_to_world(g, np.array([[0, 0], [4, 5]]))
    np.testing.assert_allclose(w, [[-0.975, 2.025], [-0.725, 2.225]])


def test_paper_map_a_to_b() -> None:
    yaml_path = SHARED / "maps" / "paper-factory" / "map.yaml"
    if not yaml_path.exists():
        pytest.skip("the paper's map is not in ../shared")
    from fleet.mapio import read_ros_map

    g = GridGraph.from_occupancy(read_ros_map(yaml_path), 0.40)
    a = tuple(g.world_to_cell([[-1.95, -9.5]])[0])
    b = tuple(g.world_to_cell([[8.0, -8.0]])[0])
    res = plan(g.vertices, a, b, resolution_m=g.resolution_m)
    assert res.ok and res.reason == ""
    check_path(g.vertices, res.cells)
    straight = math.dist((-1.95, -9.5), (8.0, -8.0))
    assert straight - 0.1 <= res.length_m <= 1.5 * straight


@pytest.mark.parametrize("case", ["wall", "blobs", "costly_window"])
def test_search_window_grows_until_optimal(case: str) -> None:
    """Large grids, where the planner first searches a window around start and goal."""
    rng = np.random.default_rng(11)
    extra = None
    if case == "wall":
        v = np.ones((300, 300), bool)
        v[:280, 150] = False  # the only way round is far outside the first window
        s, g = (10, 140), (10, 160)
    elif case == "blobs":
        v = ~(np.cumsum(np.cumsum(rng.random((160, 160)) < 0.004, 0), 1) % 7 == 3)
        v[5, 5] = v[150, 140] = True
        s, g = (5, 5), (150, 140)
    else:
        v = np.ones((200, 200), bool)
        extra = np.zeros(v.shape)
        # A costly strip across the whole first window (rows 58..142): walking round its
        # ends, outside the window, is cheaper than crossing it.
        extra[58:143, 100] = 10.0
        s, g = (100, 80), (100, 120)
    res = plan(v, s, g, extra, resolution_m=R)
    best = oracle_costs(v, extra, s)[g]
    assert res.ok == np.isfinite(best)
    if res.ok:
        check_path(v, res.cells)
        assert best * (1 - 1e-12) <= res.cost_m <= best * (1 + 1e-7)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31))
def test_smoothed_path_stays_on_the_graph_and_is_no_longer(seed: int) -> None:
    from fleet.traversal import traverse_grid_units
    from robot_agent.planner import smooth_path

    rng = np.random.default_rng(seed)
    vertices = rng.random((40, 40)) > 0.25
    vertices[0, :] = vertices[:, 0] = True
    free = np.argwhere(vertices)
    a, b = free[rng.integers(len(free))], free[rng.integers(len(free))]
    res = plan(vertices, tuple(a), tuple(b))
    if not res.ok:
        return
    kept = smooth_path(vertices, res.cells)
    assert tuple(kept[0]) == tuple(res.cells[0]) and tuple(kept[-1]) == tuple(res.cells[-1])
    centres = kept[:, ::-1] + 0.5
    if len(kept) > 1:
        ray, flat = traverse_grid_units(centres[:-1], centres[1:], vertices.shape)
        assert vertices.reshape(-1)[flat].all()  # every touched cell is a vertex
    length = float(np.hypot(*np.diff(kept, axis=0).T).sum())
    original = float(np.hypot(*np.diff(res.cells, axis=0).T).sum())
    assert length <= original + 1e-9


@pytest.mark.parametrize("seed", range(12))
def test_a_path_smoothed_from_a_point_in_its_start_cell_stays_on_the_graph(seed: int) -> None:
    """smooth_path_from: start point, then the kept centres; every segment touches only vertices."""
    from fleet.traversal import traverse_grid_units
    from robot_agent.planner import smooth_path, smooth_path_from

    rng = np.random.default_rng(100 + seed)
    vertices = rng.random((40, 40)) > 0.2
    free = np.argwhere(vertices)
    tried = 0
    for _ in range(40):
        a, b = free[rng.integers(len(free))], free[rng.integers(len(free))]
        res = plan(vertices, tuple(a), tuple(b))
        if not res.ok:
            continue
        tried += 1
        start = a[::-1] + rng.uniform(0.0, 1.0, 2)  # (col, row) grid units anywhere in the start cell
        kept = smooth_path_from(vertices, res.cells, start)
        assert tuple(kept[-1]) == tuple(res.cells[-1])
        # The kept cells are a subsequence of the path's, the start cell only when no shortcut was clear.
        index = {tuple(c): i for i, c in enumerate(res.cells.tolist())}
        positions = [index[tuple(c)] for c in kept.tolist()]
        assert positions == sorted(set(positions))
        pts = np.concatenate([start[None, :], kept[:, ::-1] + 0.5])
        _, flat = traverse_grid_units(pts[:-1], pts[1:], vertices.shape)
        assert vertices.reshape(-1)[flat].all()
        # From the start cell's centre it is smooth_path without its first cell.
        centre = a[::-1] + 0.5
        assert np.array_equal(smooth_path_from(vertices, res.cells, centre),
                              smooth_path(vertices, res.cells)[1:] if len(res.cells) > 1 else res.cells)
    assert tried >= 5


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (6, 1), (2, 2), (9, 13)])
def test_diagonal_conditions_match_the_corner_rule(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    v = rng.random(shape) < 0.7
    rows, cols = shape
    conds = planner_mod._diagonal_conditions(v)
    assert len(conds) == len(planner_mod._DIAGONAL)
    for (dr, dc), cond in zip(planner_mod._DIAGONAL, conds):
        expected = np.zeros(shape, bool)
        for r in range(rows):
            for c in range(cols):
                expected[r, c] = (0 <= r + dr < rows and 0 <= c + dc < cols
                                  and bool(v[r + dr, c]) and bool(v[r, c + dc]))
        np.testing.assert_array_equal(cond, expected)


def test_unreachable_goal_stops_after_the_first_window(monkeypatch) -> None:
    """A goal in another component fails without flooding ever larger windows."""
    v = np.ones((400, 400), bool)
    v[:, 200] = False  # two halves, never joined
    calls: list[tuple[int, int]] = []
    search = planner_mod._search

    def counting(vertices, *args):
        calls.append(vertices.shape)
        return search(vertices, *args)

    monkeypatch.setattr(planner_mod, "_search", counting)
    res = plan(v, (10, 190), (10, 210), resolution_m=R)
    assert not res.ok and res.reason == "goal (10, 210) is not reachable from start (10, 190)"
    assert len(calls) == 1 and calls[0] != v.shape
    # Unreachable inside the first window but reachable round the end of a long wall: the
    # window still grows and finds it.
    v[399, 200] = True
    calls.clear()
    res = plan(v, (10, 190), (10, 210), resolution_m=R)
    assert res.ok and len(calls) > 1
    check_path(v, res.cells)


@pytest.mark.parametrize("bad", [np.nan, -np.inf, np.inf, -1e-9])
def test_extra_cost_must_be_finite_and_non_negative(bad: float) -> None:
    v = np.ones((5, 5), bool)
    extra = np.zeros(v.shape)
    extra[2, 3] = bad
    with pytest.raises(ValueError, match="finite and >= 0"):
        plan(v, (0, 0), (4, 4), extra, resolution_m=R)


def test_extra_cost_too_large_for_integer_costs() -> None:
    v = np.ones((5, 5), bool)
    extra = np.zeros(v.shape)
    extra[4, 0] = 1.05e6 * R  # 16 * (1 + 1.05e6) > 2^24 cost units; one cell, even off the path
    with pytest.raises(ValueError, match="too large"):
        plan(v, (0, 0), (0, 4), extra, resolution_m=R)
    extra[4, 0] = 1.04e6 * R  # just below
    assert plan(v, (0, 0), (0, 4), extra, resolution_m=R).ok


def _smooth_reference(vertices: np.ndarray, cells: np.ndarray, max_skip: int = 64) -> np.ndarray:
    """smooth_path's rule spelled out: from each kept cell, the farthest later cell within
    max_skip whose centre-to-centre segment touches only vertices (else the next cell)."""
    from fleet.traversal import traverse_grid_units

    centre = cells[:, ::-1].astype(np.float64) + 0.5
    keep, i = [0], 0
    while i < len(cells) - 1:
        j = i + 1
        for k in range(i + 1, min(len(cells), i + 1 + max_skip)):
            _, flat = traverse_grid_units(centre[i:i + 1], centre[k:k + 1], vertices.shape)
            if vertices.reshape(-1)[flat].all():
                j = k
        keep.append(j)
        i = j
    return cells[keep]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), max_skip=st.sampled_from([2, 5, 64]))
def test_smooth_path_takes_the_farthest_clear_cell(seed: int, max_skip: int) -> None:
    """Against the rule on random walks (not only shortest paths), where a blocked shortcut
    is often followed by a clear one farther on."""
    from robot_agent.planner import smooth_path

    rng = np.random.default_rng(seed)
    vertices = rng.random((30, 30)) > 0.2
    steps = np.array([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc])
    cells = [np.array([15, 15])]
    for _ in range(int(rng.integers(1, 120))):
        cells.append(np.clip(cells[-1] + steps[rng.integers(len(steps))], 0, 29))
    cells = np.array(cells, dtype=np.int64)
    vertices[cells[:, 0], cells[:, 1]] = True
    np.testing.assert_array_equal(smooth_path(vertices, cells, max_skip), _smooth_reference(vertices, cells, max_skip))
