"""Walkers (ping-pong along a polyline) and obstacle presence, against a step-by-step walk."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.scenario import ObstacleSpec
from simworld.actors import (Avoidance, Polyline, Steer, WallClearance, choose_steer, obstacle_present,
                             walker_local_time, walker_position)


def _brute_walk(route: list[tuple[float, float]], speed: float, t: float, n: int = 20000) -> tuple[float, float]:
    """Oracle: walk in n small steps, each ending on the route, reversing at the ends."""
    pts = [np.array(p, dtype=float) for p in route]
    seg, pos, fwd = 0, pts[0].copy(), True
    remaining = speed * t
    ds = remaining / n if n else 0.0
    for _ in range(n):
        left = ds
        while left > 1e-15:
            target = pts[seg + 1] if fwd else pts[seg]
            gap = float(np.linalg.norm(target - pos))
            if gap > left:
                pos = pos + (target - pos) * (left / gap)
                left = 0.0
            else:
                pos, left = target.copy(), left - gap
                if fwd:
                    if seg + 1 == len(pts) - 1:
                        fwd = False
                    else:
                        seg += 1
                else:
                    if seg == 0:
                        fwd = True
                    else:
                        seg -= 1
    return float(pos[0]), float(pos[1])


coords = st.floats(-5.0, 5.0, allow_nan=False)
routes = st.lists(st.tuples(coords, coords), min_size=2, max_size=5).filter(
    lambda r: all(math.dist(a, b) > 0.05 for a, b in zip(r, r[1:])))


@settings(max_examples=30, deadline=None)
@given(route=routes, speed=st.floats(0.1, 2.0), t=st.floats(0.0, 60.0))
def test_walker_matches_stepwise_walk(route: list[tuple[float, float]], speed: float, t: float) -> None:
    x, y, vx, vy = walker_position(route, speed, t)
    bx, by = _brute_walk(route, speed, t, n=2000)
    assert math.hypot(x - bx, y - by) < 1e-6 * (1 + speed * t)
    assert math.isclose(math.hypot(vx, vy), speed, rel_tol=1e-9)
    # The velocity is the direction of travel: a short step ahead agrees with it.
    h = 1e-4
    x2, y2, _, _ = walker_position(route, speed, t + h)
    if math.hypot(x2 - x - vx * h, y2 - y - vy * h) > 1e-9:
        # Only at a vertex or a turn may the finite difference disagree; it never exceeds the speed.
        assert math.hypot(x2 - x, y2 - y) <= speed * h * (1 + 1e-9)


def test_walker_endpoints_and_period() -> None:
    route = [(0.0, 0.0), (3.0, 0.0), (3.0, 4.0)]
    speed = 0.5
    length = 7.0
    assert walker_position(route, speed, 0.0)[:2] == (0.0, 0.0)
    assert np.allclose(walker_position(route, speed, length / speed)[:2], (3.0, 4.0))
    assert np.allclose(walker_position(route, speed, 2 * length / speed)[:2], (0.0, 0.0), atol=1e-12)
    # On the way back along the first segment it moves in -x.
    x, y, vx, vy = walker_position(route, speed, (length + 4.0 + 1.0) / speed)
    assert np.allclose((x, y), (2.0, 0.0)) and vx == -speed and vy == 0.0
    for t in np.linspace(0.0, 40.0, 41):
        assert np.allclose(walker_position(route, speed, t)[:2], walker_position(route, speed, t + 2 * length / speed)[:2])


def test_degenerate_walkers_stand_still() -> None:
    assert walker_position([(1.0, 2.0), (1.0, 2.0)], 1.0, 5.0) == (1.0, 2.0, 0.0, 0.0)
    assert walker_position([(1.0, 2.0), (3.0, 2.0)], 0.0, 5.0) == (1.0, 2.0, 0.0, 0.0)
    assert walker_position([(1.0, 2.0), (3.0, 2.0)], 1.0, -3.0)[:2] == (1.0, 2.0)
    # Repeated points are dropped, the rest of the route is kept.
    assert Polyline.from_route([(0, 0), (0, 0), (1, 0)]).length_m == 1.0


def test_presence_and_local_time() -> None:
    box = ObstacleSpec(kind="box", center=(1.0, 1.0), size=(0.5, 0.5), appear_s=2.0, vanish_s=5.0)
    assert [obstacle_present(box, t) for t in (0.0, 1.99, 2.0, 4.99, 5.0, 9.0)] == [False, False, True, True, False, False]
    always = ObstacleSpec(kind="disk", center=(0.0, 0.0), radius=0.3)
    assert all(obstacle_present(always, t) for t in (0.0, 1e6))
    walker = ObstacleSpec(kind="walker", radius=0.2, speed=1.0, route=((0.0, 0.0), (1.0, 0.0)), appear_s=3.0)
    assert walker_local_time(walker, 3.5) == 0.5


# ------------------------------------------------------------------ walkers who see robots


def _steer(robot_xy: list[tuple[float, float]], robot_v: list[tuple[float, float]] | None = None,
           offset: tuple[float, float] = (0.0, 0.0), walls: WallClearance | None = None) -> Steer:
    """A walker at the origin walking +x at 0.5 m/s (0.25 m), robots of 0.21 m."""
    xy = np.array(robot_xy, dtype=float).reshape(-1, 2)
    v = np.zeros_like(xy) if robot_v is None else np.array(robot_v, dtype=float).reshape(-1, 2)
    return choose_steer((offset[0], offset[1]), offset, (0.5, 0.0), 0.5, 0.25, xy, v, 0.21, 0.1, Avoidance(), walls, 0.0)


def test_walker_walks_on_when_no_robot_is_in_the_way() -> None:
    assert _steer([]) == Steer(1.0, 0.0, 0.0)
    assert _steer([(0.0, 1.0), (-1.0, 0.0)]) == Steer(1.0, 0.0, 0.0)  # beside and behind, standing
    assert _steer([(5.0, 0.0)]) == Steer(1.0, 0.0, 0.0)  # ahead, beyond the horizon (1.5 m at 0.5 m/s)


def test_walker_side_steps_a_standing_robot_ahead_and_comes_back_after() -> None:
    ahead = _steer([(1.2, 0.0)])
    assert ahead.pace > 0.0 and ahead.side_vy != 0.0 and ahead.side_vx == 0.0  # side-steps rather than stops
    assert ahead == _steer([(1.2, 0.0)])  # no randomness
    # Slightly to the left of the route, it goes round on the right.
    assert _steer([(1.2, 0.1)]).side_vy < 0.0
    # Off the route with the robot behind: back towards the route.
    back = _steer([(-1.0, 0.0)], offset=(0.0, 0.7))
    assert back.pace == 1.0 and back.side_vy < 0.0


def test_walker_does_not_side_step_into_a_wall() -> None:
    # Walls 0.3 m either side of the route: no room to step aside, so it slows or waits.
    solid = np.zeros((40, 80), dtype=bool)
    solid[:14, :] = True
    solid[26:, :] = True
    walls = WallClearance.from_solid(solid, 0.05, (-1.0, -1.0))
    assert walls.at(np.array([[0.0, 0.0]]))[0] == pytest.approx(0.3 - 0.05 * (0.5 ** 0.5 - 0.5), abs=0.03)
    choice = _steer([(1.0, 0.0)], walls=walls)
    assert choice.side_vx == 0.0 and choice.side_vy == 0.0 and choice.pace < 1.0
