"""The compiled A* (robot_agent.astar) against tcod's, the planner's search before it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import robot_agent.astar as astar_mod
import robot_agent.planner as planner_mod
from fleet.launch.up import PRELOAD
from tests.robot_agent.test_planner import check_path

WEIGHTS = planner_mod._DEFAULT_WEIGHTS


def integer_cost(cells: np.ndarray, cost: np.ndarray, weights: tuple[int, int]) -> int:
    """The path's distance in the search's integer units (each step: weight x cost of its target)."""
    steps = np.abs(np.diff(cells, axis=0)).sum(axis=1)
    w = np.where(steps == 2, weights[1], weights[0]).astype(np.int64)
    return int((w * cost[cells[1:, 0], cells[1:, 1]].astype(np.int64)).sum())


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), density=st.sampled_from([0.55, 0.7, 0.85, 1.0]), with_extra=st.booleans())
def test_the_same_distance_as_tcod_on_random_grids(seed: int, density: float, with_extra: bool) -> None:
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(2, 50)), int(rng.integers(2, 50))
    v = rng.random((rows, cols)) < density
    verts = np.argwhere(v)
    if len(verts) < 1:
        return
    s = tuple(int(x) for x in verts[rng.integers(len(verts))])
    g = tuple(int(x) for x in verts[rng.integers(len(verts))])
    if with_extra:
        extra = np.where(rng.random(v.shape) < 0.3, rng.integers(0, 64, v.shape) * (0.05 / 16), 0.0)
        cost = planner_mod._cost_units(v, extra, planner_mod._DEFAULT_SCALE_EXTRA, 0.05)
        min_cost = planner_mod._DEFAULT_SCALE_EXTRA
    else:
        cost, min_cost = planner_mod._cost_units(v, None, 1, 0.05), 1
    path, overflowed, d = planner_mod._search(v, cost, s, g, WEIGHTS, min_cost)
    ref_path, ref_overflowed, ref_d = planner_mod._search_tcod(v, cost, s, g, WEIGHTS, min_cost)
    assert overflowed == ref_overflowed is False
    if ref_path is None:
        assert path is None and d == astar_mod.UNREACHED
        return
    assert path is not None and d == ref_d
    assert tuple(path[0]) == s and tuple(path[-1]) == g
    check_path(v, path)
    assert integer_cost(path, cost if with_extra else v.astype(np.int64), WEIGHTS) == d


def test_ties_go_to_the_cell_nearer_the_goal_so_an_open_floor_is_not_flooded() -> None:
    # On an open floor the octile heuristic is exact: every cell between start and goal has
    # the same f, and a search that breaks ties arbitrarily floods that parallelogram (tcod
    # reaches 7,251 of the block's 24,000 cells here; this kernel with ties to the smaller g,
    # 10,193). Ties to the larger g walk the path.
    v = np.ones((200, 120), dtype=bool)
    parent = np.full(v.size, -1, dtype=np.int64)
    cols = v.shape[1]
    heap = np.empty((3, v.size), dtype=np.int64)
    d = astar_mod._astar_kernel(v, np.zeros((1, 1), np.int64), True, 0, 199 * cols + 119, *WEIGHTS, *WEIGHTS, parent,
                                heap[0], heap[1], heap[2])
    assert d == 119 * WEIGHTS[1] + 80 * WEIGHTS[0]
    reached = int((parent >= 0).sum())
    assert reached < 5 * 200, reached


def test_a_wall_with_one_gap_is_gone_round_through_the_gap() -> None:
    v = np.ones((30, 30), dtype=bool)
    v[:, 15] = False
    v[27, 15] = True
    path, d = astar_mod.astar(v, v, (2, 2), (2, 28), WEIGHTS, 1)
    assert path is not None and [27, 15] in path.tolist()
    check_path(v, path)
    ref = planner_mod._search_tcod(v, v, (2, 2), (2, 28), WEIGHTS, 1)
    assert d == ref[2]
    v[27, 15] = False
    assert astar_mod.astar(v, v, (2, 2), (2, 28), WEIGHTS, 1) == (None, astar_mod.UNREACHED)


def test_an_open_list_that_outgrows_its_arrays_is_run_again_with_longer_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    v = np.ones((40, 40), dtype=bool)
    v[5:35, 20] = False
    heap = np.empty((3, 4), dtype=np.int64)
    parent = np.full(v.size, -1, dtype=np.int64)
    full = astar_mod._astar_kernel(v, np.zeros((1, 1), np.int64), True, 20 * 40 + 2, 20 * 40 + 38, *WEIGHTS, *WEIGHTS,
                                   parent, heap[0], heap[1], heap[2])
    assert full == astar_mod.HEAP_FULL
    expected = astar_mod.astar(v, v, (20, 2), (20, 38), WEIGHTS, 1)
    tries: list[int] = []

    def tiny(n_cells: int) -> int:
        tries.append(n_cells)
        return 4

    monkeypatch.setattr(astar_mod, "first_capacity", tiny)
    path, d = astar_mod.astar(v, v, (20, 2), (20, 38), WEIGHTS, 1)
    assert tries == [v.size] and d == expected[1] and path is not None
    check_path(v, path)


def test_start_equal_to_goal_is_a_path_of_one_cell() -> None:
    v = np.ones((3, 3), dtype=bool)
    path, d = astar_mod.astar(v, v, (1, 1), (1, 1), WEIGHTS, 1)
    assert d == 0 and path is not None and path.tolist() == [[1, 1]]


@pytest.mark.parametrize("window", [False, True])
def test_warm_up_compiles_the_types_the_planner_passes(window: bool) -> None:
    """After robot_agent.astar.warm_up (what the fork server calls) a plan adds no
    specialisation, with or without extra cost, on the whole grid or a window of it (a
    view, which the wrapper makes contiguous): no forked robot compiles."""
    assert "robot_agent.astar:warm_up" in PRELOAD
    astar_mod.warm_up()
    before = len(astar_mod._astar_kernel.signatures)
    assert before == 1
    v = np.ones((300, 300), dtype=bool)
    v[100:200, 150] = False
    grid = v[10:290, 10:290] if window else v
    planner_mod.plan(grid, (5, 5), (250, 250), resolution_m=0.05)
    planner_mod.plan(grid, (5, 5), (250, 250), np.full(grid.shape, 0.1), resolution_m=0.05)
    assert len(astar_mod._astar_kernel.signatures) == before
