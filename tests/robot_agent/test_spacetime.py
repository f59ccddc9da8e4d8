"""SIPP (robot_agent.spacetime) against a brute-force time-expanded search, and the head-on swap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_agent.spacetime import (
    INF,
    DiskReservations,
    SpaceTimeParams,
    TableReservations,
    TimedPath,
    conflicts,
    distance_map,
    plan_spacetime,
    reservations_from_paths,
    step_ticks,
)

STEPS = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]


def brute_force(v: np.ndarray, start: tuple[int, int], goal: tuple[int, int], t0: int, res, card: int,
                diag: int) -> int | None:
    """Earliest tick the robot can hold ``goal`` forever: every tick of a time-expanded graph,
    one layer at a time (the hold model of the module docstring, built independently)."""
    rows, cols = v.shape
    table = {}
    last = t0
    for r in range(rows):
        for c in range(cols):
            iv = list(res.intervals(r, c))
            if (r, c) == start:
                iv = [(a, b) for a, b in iv if not a <= t0 <= b]
            table[(r, c)] = iv
            last = max([last] + [b for _, b in iv if b < INF] + [a for a, _ in iv])

    def free(cell, t):
        return all(not a <= t <= b for a, b in table[cell])

    def free_forever(cell, t):
        return all(b < t for a, b in table[cell])

    horizon = last + 2 + rows * cols * diag
    held: dict[int, set] = {t0: {start}}
    for t in range(t0, horizon + 1):
        now = held.pop(t, set())
        if goal in now and free_forever(goal, t):
            return t
        for cell in now:
            r, c = cell
            if free(cell, t + 1):
                held.setdefault(t + 1, set()).add(cell)
            for dr, dc in STEPS:
                n = (r + dr, c + dc)
                if not (0 <= n[0] < rows and 0 <= n[1] < cols and v[n]):
                    continue
                if dr and dc and not (v[r + dr, c] and v[r, c + dc]):
                    continue
                d = diag if dr and dc else card
                if all(free(cell, t + k) for k in range(1, d)) and free(n, t + d):
                    held.setdefault(t + d, set()).add(n)
    return None


@st.composite
def instances(draw):
    rows = draw(st.integers(3, 6))
    cols = draw(st.integers(3, 6))
    v = np.array(draw(st.lists(st.booleans(), min_size=rows * cols, max_size=rows * cols)), dtype=bool)
    v = v.reshape(rows, cols) | (np.asarray(draw(st.lists(st.integers(0, 3), min_size=rows * cols,
                                                           max_size=rows * cols))).reshape(rows, cols) > 0)
    cells = [(r, c) for r in range(rows) for c in range(cols)]
    start = draw(st.sampled_from(cells))
    goal = draw(st.sampled_from(cells))
    v[start] = v[goal] = True
    table: dict = {}
    for _ in range(draw(st.integers(0, 10))):
        cell = draw(st.sampled_from(cells))
        lo = draw(st.integers(0, 25))
        hi = lo + draw(st.integers(0, 8))
        if draw(st.integers(0, 9)) == 0:
            hi = INF
        table.setdefault(cell, []).append((lo, hi))
    card = draw(st.integers(1, 2))
    diag = card + draw(st.integers(0, 1))
    return v, start, goal, TableReservations(table), card, diag


@settings(max_examples=300, deadline=None)
@given(instances(), st.integers(0, 3))
def test_sipp_finds_the_earliest_arrival_of_a_time_expanded_search(inst, t0) -> None:
    v, start, goal, res, card, diag = inst
    want = brute_force(v, start, goal, t0, res, card, diag)
    got = plan_spacetime(v, start, goal, t0, res, SpaceTimeParams(card, diag, window_ticks=10**6))
    if want is None:
        assert not got.ok
        return
    assert got.ok, got.reason
    assert int(got.ticks[-1]) == want
    _check_valid(v, got, res, t0, card, diag, start, goal)


def _check_valid(v, got, res, t0, card, diag, start, goal) -> None:
    """The plan obeys the graph, the step durations and every reservation (hold model)."""
    cells, ticks = got.cells, got.ticks
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal and ticks[0] == t0
    for k in range(len(cells) - 1):
        (r, c), (nr, nc) = cells[k], cells[k + 1]
        dr, dc = nr - r, nc - c
        assert max(abs(dr), abs(dc)) == 1 and v[nr, nc]
        if dr and dc:
            assert v[r + dr, c] and v[r, c + dc]
        assert ticks[k + 1] - ticks[k] >= (diag if dr and dc else card)
    for k, (r, c) in enumerate(cells):
        lo = int(ticks[k])
        hi = int(ticks[k + 1]) - 1 if k + 1 < len(cells) else INF
        for a, b in res.intervals(int(r), int(c)):
            if k == 0 and a <= t0 <= b:
                continue
            assert b < lo or a > hi, f"cell {(r, c)} held [{lo}, {hi}] overlaps reservation [{a}, {b}]"


def _single_lane(length: int = 21, pocket_col: int = 10) -> np.ndarray:
    """A one-cell corridor (row 2) with a two-cell-deep pocket above column ``pocket_col``."""
    v = np.zeros((3, length), dtype=bool)
    v[2, :] = True
    v[0:2, pocket_col] = True
    return v


def test_head_on_swap_in_a_single_lane_lower_priority_waits_in_the_pocket() -> None:
    v = _single_lane()
    card, diag = 2, 3
    params = SpaceTimeParams(card, diag)
    # The higher-priority robot drives left to right alone on the graph.
    dist_h = distance_map(v, (2, 20), card, diag)
    high = plan_spacetime(v, (2, 0), (2, 20), 0, TableReservations({}), params, dist_h)
    assert high.ok and high.ticks[-1] == 20 * card
    # Cells of this toy grid are 1 m; the separation is 1.5 cells: a neighbour cell is too close.
    sep_cells = 1.5
    res = reservations_from_paths([TimedPath(high.cells[:, ::-1].astype(float), high.ticks)], [],
                                  origin_xy_m=(-0.5, -0.5), resolution_m=1.0, separation_m=sep_cells,
                                  now=0, slack_ticks=0, window_ticks=1000)
    low = plan_spacetime(v, (2, 16), (2, 0), 0, res, params)
    assert low.ok, low.reason
    assert (0, 10) in {tuple(c) for c in low.cells}, "the lower-priority robot must go into the pocket"
    assert conflicts(high.cells, high.ticks, low.cells, low.ticks, sep_cells) is None
    waits = np.diff(low.ticks) > diag
    assert waits.any(), "it waits somewhere"
    # It cannot do better: the time-expanded search agrees.
    assert low.ticks[-1] == brute_force(v, (2, 16), (2, 0), 0, res, card, diag)
    # Without the pocket there is no way: the lower robot cannot get out of the way in time.
    v2 = v.copy()
    v2[0:2, 10] = False
    assert not plan_spacetime(v2, (2, 16), (2, 0), 0, res, params).ok


def test_the_window_bounds_the_search_and_the_rest_follows_the_static_path() -> None:
    v = np.ones((5, 40), dtype=bool)
    card, diag = 2, 3
    # A wall of reservations far along the way, beyond the window: ignored.
    table = {(r, 30): [(30, INF)] for r in range(5)}
    got = plan_spacetime(v, (2, 0), (2, 39), 0, TableReservations(table), SpaceTimeParams(card, diag, window_ticks=20))
    assert got.ok and got.truncated
    assert got.ticks[-1] == 39 * card
    # With a window that sees it, there is no way through.
    assert not plan_spacetime(v, (2, 0), (2, 39), 0, TableReservations(table), SpaceTimeParams(card, diag)).ok


def test_an_expansion_budget_makes_the_plan_fail_rather_than_run_long() -> None:
    v = np.ones((30, 30), dtype=bool)
    table = {(r, 15): [(0, 400)] for r in range(30)}
    got = plan_spacetime(v, (0, 0), (29, 29), 0, TableReservations(table), SpaceTimeParams(2, 3, max_expansions=50))
    assert not got.ok and "expansions" in got.reason


def test_step_ticks_are_the_step_at_v_max_rounded_up() -> None:
    assert step_ticks(0.05, 0.26, 0.1) == (2, 3)
    c, d = step_ticks(0.05, 0.5, 0.1)
    assert (c, d) == (1, 2)
    assert math.isclose(0.05 / (0.5 * 0.1), 1.0)


def test_disk_reservations_match_a_direct_distance_test() -> None:
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 10, size=(20, 2))
    lo = rng.integers(0, 50, 20)
    hi = lo + rng.integers(0, 10, 20)
    res = DiskReservations(pts, lo, hi, 2.5)
    for r in range(11):
        for c in range(11):
            want = sorted((int(a), int(b)) for p, a, b in zip(pts, lo, hi) if (p[0] - r) ** 2 + (p[1] - c) ** 2 < 6.25)
            got = res.intervals(r, c)
            for a, b in want:
                assert any(x <= a and b <= y for x, y in got)
            for x, y in got:
                assert any(a <= x <= b for a, b in want)


def test_lag_shifts_a_late_robots_reservations() -> None:
    tp = TimedPath(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([0, 10]))
    res = reservations_from_paths([tp], [], origin_xy_m=(-0.5, -0.5), resolution_m=1.0, separation_m=0.5, now=0,
                                  slack_ticks=0, window_ticks=100, lags=[5])
    assert res.intervals(0, 0) == [(5, 14)]
    assert res.intervals(0, 1) == [(15, INF)]


@pytest.mark.parametrize("seed", range(3))
def test_prioritized_plans_are_pairwise_conflict_free(seed: int) -> None:
    """Three robots on an open grid, each planned against the ones above it: no two conflict."""
    rng = np.random.default_rng(seed)
    v = np.ones((12, 12), dtype=bool)
    v[rng.random(v.shape) < 0.15] = False
    free = np.argwhere(v)
    picks = free[rng.choice(len(free), 6, replace=False)]
    sep = 2.0
    plans = []
    for i in range(3):
        s, g = tuple(picks[2 * i]), tuple(picks[2 * i + 1])
        res = reservations_from_paths([TimedPath(p.cells[:, ::-1].astype(float), p.ticks) for p in plans], [],
                                      origin_xy_m=(-0.5, -0.5), resolution_m=1.0, separation_m=sep, now=0,
                                      slack_ticks=0, window_ticks=10**6)
        got = plan_spacetime(v, s, g, 0, res, SpaceTimeParams(2, 3))
        if not got.ok:
            continue
        plans.append(got)
    for i in range(len(plans)):
        for j in range(i + 1, len(plans)):
            t = conflicts(plans[i].cells, plans[i].ticks, plans[j].cells, plans[j].ticks, sep)
            # Starts may be close (randomly placed); the plans must not conflict after the start.
            assert t is None or t == 0


@pytest.mark.timeout(240)
def test_head_on_in_the_corridor_needs_no_deadlock_rule_with_spacetime_planning() -> None:
    """The fleet's own brains in one process: robot 2 plans round robot 1's timed path, so
    nobody is ever refused for the deadlock timeout (the reactive rule fires there)."""
    from fleet.config import load_config

    from .inprocess import run

    cfg = load_config('[traffic]\nplanner = "spacetime"\n')
    trace = run("traffic_corridor.toml", 150.0, cfg=cfg, seed=0)
    assert all(trace.arrived.values()), trace.arrived
    assert trace.collisions == []
    assert sum(b.deadlock_firings for b in trace.brains.values()) == 0
    assert all(b.spacetime.failures == 0 for b in trace.brains.values())


def test_retime_keeps_the_ticks_of_the_plan_and_gives_inserted_points_the_next_ones() -> None:
    from robot_agent.local_planner import densify
    from robot_agent.spacetime_follow import retime

    pts = np.array([[0.01, 0.02], [0.075, 0.075], [0.125, 0.075], [0.125, 0.125]])
    ticks = np.array([10, 13, 20, 22])
    dense = densify(pts, 0.05)
    got = retime(pts, ticks, dense)
    assert len(got) == len(dense) and got[0] == 10 and got[-1] == 22
    for p, t in zip(pts, ticks):
        k = int(np.argmin(np.hypot(*(dense - p).T)))
        assert got[k] == t
    assert (np.diff(got) >= 0).all()


def test_reservations_follow_a_rotated_grid() -> None:
    """A map with a yaw (fleet.mapio): the way-point's cell is found in the grid's own frame."""
    tp = TimedPath(np.array([[-2.5, 1.5]]), np.array([0]))
    res = reservations_from_paths([tp], [], origin_xy_m=(0.0, 0.0), resolution_m=1.0, separation_m=0.5, now=0,
                                  slack_ticks=0, window_ticks=10, yaw_rad=math.pi / 2)
    hit = [(r, c) for r in range(-3, 4) for c in range(-3, 4) if res.intervals(r, c)]
    assert hit == [(2, 1)]
