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
    smooth_timed,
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


def _held_clear(points_rc: np.ndarray, ticks: np.ndarray, res, until: int) -> bool:
    """Whether every point's cell is free of ``res`` while it is held (the last until ``until``)."""
    ends = np.concatenate([ticks[1:] - 1, [until]])
    for (r, c), lo, hi in zip(np.rint(points_rc).astype(int).tolist(), ticks.tolist(), ends.tolist()):
        if any(a <= max(lo, hi) and b >= lo for a, b in res.intervals(r, c)):
            return False
    return True


def test_a_wait_free_run_is_straightened_and_paced_at_v_max() -> None:
    """An open floor, a diagonal trip: the staircase (3 ticks per diagonal step) becomes one
    straight run at the robot's pace, arriving earlier, with nothing reserved."""
    v = np.ones((20, 20), dtype=bool)
    params = SpaceTimeParams(2, 3)
    res = TableReservations({})
    got = plan_spacetime(v, (0, 0), (6, 18), 0, res, params)
    assert got.ok
    pts, ticks = smooth_timed(v, got.cells, got.ticks, res, params, cells_per_tick=0.52)
    length = float(np.hypot(*np.diff(np.vstack([[0.0, 0.0], pts]), axis=0).T).sum())
    assert length == pytest.approx(math.hypot(6, 18), rel=1e-6)  # one straight run
    assert ticks[-1] < got.ticks[-1]
    assert ticks[-1] == math.ceil(math.hypot(6, 18) / 0.52 - 1e-9)
    assert (np.diff(np.concatenate([[0], ticks])) >= 1).all()
    assert np.hypot(*np.diff(pts, axis=0).T).max() <= 1.0 + 1e-9  # sampled every cell


def test_a_straightened_run_that_would_meet_a_reservation_keeps_its_staircase() -> None:
    """A reservation on the straight line, while the straightened run would pass it, but not on
    the staircase's cells then: the run is kept as planned."""
    v = np.ones((20, 20), dtype=bool)
    params = SpaceTimeParams(2, 3)
    free = plan_spacetime(v, (0, 0), (6, 18), 0, TableReservations({}), params)
    line = {(int(round(r)), int(round(c))) for r, c in np.linspace((0, 0), (6, 18), 200)}
    stair = {tuple(x) for x in free.cells.tolist()}
    only_line = sorted(line - stair)
    assert only_line
    res = TableReservations({cell: [(0, 200)] for cell in only_line})
    got = plan_spacetime(v, (0, 0), (6, 18), 0, res, params)
    pts, ticks = smooth_timed(v, got.cells, got.ticks, res, params, cells_per_tick=0.52)
    assert _held_clear(pts, ticks, res, INF)
    assert np.array_equal(np.rint(pts).astype(int), got.cells[1:]) and np.array_equal(ticks, got.ticks[1:])


def test_waits_are_kept_where_the_plan_makes_them() -> None:
    """The head-on swap into a pocket: the robot below still waits in the pocket until its
    planned tick; the straightened result stays clear of the robot above."""
    v = _single_lane()
    params = SpaceTimeParams(2, 3)
    above = plan_spacetime(v, (2, 0), (2, 20), 0, TableReservations({}), params)
    res = reservations_from_paths([TimedPath(above.cells[:, ::-1].astype(float), above.ticks)], [],
                                  origin_xy_m=(-0.5, -0.5), resolution_m=1.0, separation_m=1.5, now=0,
                                  slack_ticks=0, window_ticks=1000)
    got = plan_spacetime(v, (2, 16), (2, 0), 0, res, params)
    assert got.ok
    pts, ticks = smooth_timed(v, got.cells, got.ticks, res, params, cells_per_tick=0.52)
    assert _held_clear(pts, ticks, res, INF)
    pocket = [i for i, (r, c) in enumerate(np.rint(pts).astype(int).tolist()) if (r, c) == (0, 10)]
    assert pocket, "the robot below goes into the pocket"
    i = pocket[-1]
    k = [j for j, (r, c) in enumerate(got.cells.tolist()) if (r, c) == (0, 10)][-1]
    assert ticks[i + 1] == got.ticks[k + 1]  # it leaves the pocket when the plan says
    assert ticks[-1] <= got.ticks[-1]


def _follower(robot_id: int = 2):
    """A robot's space-time state on an open 6 m x 6 m floor at the default resolution."""
    from fleet.config import load_config
    from fleet.grid import GridGraph
    from robot_agent.spacetime_follow import SpaceTimeFollower

    cfg = load_config('[traffic]\nplanner = "spacetime"\n')
    occ = np.zeros((120, 120), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    grid = GridGraph(occ, np.ones_like(occ), 0.05, (0.0, 0.0), cfg.grid.inflation_radius_m)
    return SpaceTimeFollower(robot_id, cfg, grid, separation_m=0.79), cfg, grid


def _above(points: list[tuple[float, float]], t0: int, per_tick_m: float = 0.026):
    """Robot 1, ranked above robot 2, at its first point now, driving ``points`` at v_max."""
    from robot_agent.traffic import Neighbour

    pts = np.asarray(points, dtype=float)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    ticks = t0 + np.concatenate([[0], np.ceil(np.cumsum(seg) / per_tick_m)]).astype(np.int64)
    n = Neighbour(robot_id=1, x=pts[0, 0], y=pts[0, 1], hold=(pts[0, 0], pts[0, 1]), claim=None, priority=1,
                  parked=False)
    return n, pts, ticks


def test_nobody_above_means_the_smoothed_path_timed_at_v_max() -> None:
    f, cfg, _ = _follower()
    f.observe(0, 1, [], {}, {})
    assert not f.higher
    f.plan_alone(0)
    path = np.array([[1.0, 1.0], [1.0, 2.0], [2.0, 3.0]])
    ticks = f.pace(path, 7)
    dt, v = cfg.controller.sample_time_s, cfg.robot.v_max_mps
    assert ticks[0] == 7
    # Never early: no tick before the robot could be there at v_max.
    assert ((ticks[1:] - 7) * dt * v >= np.cumsum(np.hypot(*np.diff(path, axis=0).T)) - 1e-9).all()
    assert ticks[-1] - 7 == math.ceil((1.0 + math.sqrt(2.0)) / (v * dt) - 1e-9)


def test_a_change_above_that_leaves_the_plan_clear_does_not_replan_but_one_that_crosses_it_does() -> None:
    from robot_agent.planner import plan as grid_plan
    from robot_agent.spacetime_follow import MIN_REPLAN_TICKS

    f, cfg, grid = _follower()
    start, goal = grid.world_to_cell(np.array([[1.0, 1.0], [5.0, 1.0]]))
    n, pts, ticks = _above([(1.0, 5.0), (5.0, 5.0)], 0)  # robot 1 far off, along the top
    f.observe(0, 1, [n], {1: pts}, {1: ticks})
    result = grid_plan(grid.vertices, tuple(start), tuple(goal), resolution_m=grid.resolution_m)
    timed = f.plan(0, 1, result, [n])
    assert timed is not None
    way, way_ticks = f.straighten(timed)
    route = np.vstack([[1.0, 1.0], way])
    route_ticks = np.concatenate([[0], way_ticks])
    t = MIN_REPLAN_TICKS
    # Robot 1 replans, still along the top: robot 2's plan stays as it is.
    n2, pts2, ticks2 = _above([(1.0, 5.0), (3.0, 4.5), (5.0, 5.0)], t)
    f.observe(t, 1, [n2], {1: pts2}, {1: ticks2})
    assert not f.must_replan(t, 0, route, route_ticks, 0)
    assert not f.must_replan(t + 1, 0, route, route_ticks, 0)  # taken as planned against: no re-check
    # Robot 1 now comes down across robot 2's way, just when robot 2 is there: replan.
    mid = int(np.argmin(np.abs(route[:, 0] - 3.0)))
    n3, pts3, ticks3 = _above([(3.0, 3.0), (3.0, 1.0), (3.0, 0.4)], int(route_ticks[mid]) - 77)
    f.observe(t + 2, 1, [n3], {1: pts3}, {1: ticks3})
    assert f.must_replan(t + 2, 0, route, route_ticks, 0)


def _open_room_brain(cfg_text: str, goal: tuple[float, float]):  # type: ignore[no-untyped-def]
    """Robot 2's brain in a walled 14 x 6 m room (5 cm cells), with a task to ``goal`` (m)."""
    from fleet.config import load_config
    from fleet.grid import GridGraph
    from fleet.mapio import OCCUPIED, OccupancyMap
    from fleet.messages import Task
    from robot_agent.brain import RobotBrain
    from robot_agent.design import design_controller

    from .inprocess import _CACHE  # the in-process runs' designs: one design per process

    data = np.zeros((120, 280), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    occ = OccupancyMap(data, 0.05, (0.0, 0.0))
    cfg = load_config(cfg_text)
    grid = GridGraph.from_occupancy(occ, cfg.grid.inflation_radius_m, cfg.grid.unknown_is_obstacle)
    b = RobotBrain(2, cfg, design_controller(cfg, _CACHE), grid)
    b.set_task(Task(stamp=0.0, seq=1, robot_id=2, task_id=1, tick=0, zone="E", goal=np.array(goal)))
    return b


def test_space_time_plans_against_robots_beyond_r_c_within_its_own_radius() -> None:
    """A robot 10 m away (beyond R_C = 6 m, within traffic.spacetime_radius_m = 20 m) and
    ranked above is planned against; the rule's neighbours are still those within R_C."""
    from fleet.messages import RobotState, RobotStatus

    def brain_with(radius_m: float):  # type: ignore[no-untyped-def]
        return _open_room_brain(f'[traffic]\nplanner = "spacetime"\nspacetime_radius_m = {radius_m}\n', (12.0, 3.0))

    far = RobotStatus(stamp=0.0, seq=1, robot_id=1, tick=0, x=12.0, y=3.0, theta=math.pi, v=0.0, w=0.0,
                      phase="moving", task_id=7, goal=np.array([1.0, 3.0]), waypoint=np.array([12.0, 3.0]),
                      set_index=0, map_version=0, holds=np.array([[12.0, 3.0]]), priority=1, rejected=0)
    state = RobotState(stamp=0.0, seq=1, robot_id=2, tick=0, x=2.0, y=3.0, theta=0.0, v=0.0, w=0.0, scan=False,
                       collisions=0)
    path = {1: np.array([[12.0, 3.0], [1.0, 3.0]])}
    wide = brain_with(20.0)
    wide.step(0, state, None, [far], path, path_ticks={1: np.array([0, 423])})
    assert set(wide.spacetime.higher) == {1}
    assert wide.spacetime.plans == 1 and wide.spacetime.alone_plans == 0
    narrow = brain_with(6.0)
    narrow.step(0, state, None, [far], path, path_ticks={1: np.array([0, 423])})
    assert not narrow.spacetime.higher and narrow.spacetime.alone_plans == 1


def test_a_robot_does_not_plan_to_sit_out_a_higher_robots_pass_through_its_start() -> None:
    """The higher robot is next to the lower one's start and drives through it: ignoring the
    whole reservation there (``start_grace_ticks=None``) gives a plan that stays put while it
    passes; with a grace the lower robot must be gone by then, or has no plan (and falls back)."""
    v = _single_lane(length=30, pocket_col=20)
    params = SpaceTimeParams(2, 3)
    high = plan_spacetime(v, (2, 9), (2, 29), 0, TableReservations({}), params)
    res = reservations_from_paths([TimedPath(high.cells[:, ::-1].astype(float), high.ticks)], [],
                                  origin_xy_m=(-0.5, -0.5), resolution_m=1.0, separation_m=1.5, now=0,
                                  slack_ticks=0, window_ticks=1000)
    sat = plan_spacetime(v, (2, 10), (2, 12), 0, res, params)
    assert sat.ok and conflicts(high.cells, high.ticks, sat.cells, sat.ticks, 1.5) is not None
    grace = 2
    got = plan_spacetime(v, (2, 10), (2, 12), 0, res, SpaceTimeParams(2, 3, start_grace_ticks=grace))
    if got.ok:
        t = conflicts(high.cells, high.ticks, got.cells, got.ticks, 1.5)
        assert t is None or t < grace
    # A higher robot next to the start that drives away is no reason to fail.
    away = plan_spacetime(v, (2, 9), (2, 0), 0, TableReservations({}), params)
    res_away = reservations_from_paths([TimedPath(away.cells[:, ::-1].astype(float), away.ticks)], [],
                                       origin_xy_m=(-0.5, -0.5), resolution_m=1.0, separation_m=1.5, now=0,
                                       slack_ticks=0, window_ticks=1000)
    got = plan_spacetime(v, (2, 10), (2, 15), 0, res_away, SpaceTimeParams(2, 3, start_grace_ticks=grace))
    assert got.ok and got.ticks[-1] == 5 * 2


def test_a_parked_robot_between_two_way_points_is_on_the_path() -> None:
    """The smoothed static path's shortcut passes a parked robot between its way-points:
    that is a path the rule would stop, so the space-time search must go round it."""
    f, _, _ = _follower()
    f.static = [(2.0, 1.0)]
    assert f.parked_on(np.array([[1.0, 1.2], [3.0, 1.2]]))  # 0.2 m from the segment, no way-point near
    assert not f.parked_on(np.array([[1.0, 2.0], [3.0, 2.0]]))  # 1 m off: clear of the separation
    f.static = []
    assert not f.parked_on(np.array([[1.0, 1.2], [3.0, 1.2]]))


def test_a_robot_making_way_under_space_time_drives_to_its_pocket_without_replanning_each_tick() -> None:
    """Issue 15, warehouse_8 seed 7: robot 2 planned in space-time against robot 1, then made
    way for it (the deadlock rule). Its route to the pocket is a static plan, and the
    space-time follower still held the robots it had planned against: every tick looked like
    a change above, the route was made anew every tick, and the robot never left its way-point
    (three robots stood for the rest of the run)."""
    from fleet.messages import RobotState, RobotStatus

    b = _open_room_brain('[traffic]\nplanner = "spacetime"\n', (12.0, 3.0))
    cfg = b.cfg

    def robot1(tick: int, blocked_by: int) -> RobotStatus:
        return RobotStatus(stamp=0.0, seq=tick + 1, robot_id=1, tick=tick, x=7.0, y=3.0, theta=math.pi, v=0.0,
                           w=0.0, phase="moving", task_id=7, goal=np.array([1.0, 3.0]), waypoint=np.array([7.0, 3.0]),
                           set_index=0, map_version=0, holds=np.array([[7.0, 3.0]]), priority=1, rejected=0,
                           blocked_by=blocked_by)

    path = {1: np.column_stack([np.linspace(7.0, 1.0, 121), np.full(121, 3.0)])}  # one point a cell, as published
    x, y, th = 6.0, 3.0, 0.0
    state = RobotState(stamp=0.0, seq=1, robot_id=2, tick=0, x=x, y=y, theta=th, v=0.0, w=0.0, scan=False,
                       collisions=0)
    b.step(0, state, None, [robot1(0, -1)], path, path_ticks={1: np.arange(0, 1210, 10)})
    assert b.spacetime.plans == 1 and set(b.spacetime.higher) == {1}
    plans_before = b.plans
    dt = cfg.controller.sample_time_s
    for k in range(1, 40):
        state = RobotState(stamp=k * dt, seq=k + 1, robot_id=2, tick=k, x=x, y=y, theta=th, v=0.0, w=0.0,
                           scan=False, collisions=0)
        d = b.step(k, state, None, [robot1(k, 2)], path, path_ticks={1: np.arange(k, k + 1210, 10)})
        # The unicycle, integrated here: the robot drives what it commands.
        x, y, th = x + d.v * math.cos(th) * dt, y + d.v * math.sin(th) * dt, th + d.w * dt
    assert b.yielding_to == 1
    assert b.plans - plans_before <= 3, f"{b.plans - plans_before} plans in 39 ticks of making way"
    assert math.hypot(x - 6.0, y - 3.0) > 0.2, f"the robot making way stayed at ({x:.2f}, {y:.2f})"
