"""World-frame rays (6), neighbour exclusion (15) and the raw-scan safety stop."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_agent.lidar import exclude_neighbours, nearest_ahead, scan_to_rays


@settings(max_examples=50, deadline=None)
@given(st.floats(-10, 10), st.floats(-10, 10), st.floats(-math.pi, math.pi), st.integers(0, 2**31))
def test_rays_match_equation_6(x: float, y: float, theta: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 36
    ranges = rng.uniform(0.0, 4.0, n)
    ranges[rng.random(n) < 0.2] = np.inf
    inc = 2 * math.pi / n
    rays = scan_to_rays(x, y, theta, ranges, 0.0, inc, 0.12, 3.5)
    k = 0
    for l, rho in enumerate(ranges):
        if rho < 0.12:
            continue  # dropped: no information
        psi = l * inc
        length = rho if rho <= 3.5 else 3.5
        rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        expect = np.array([x, y]) + length * rot @ np.array([math.cos(psi), math.sin(psi)])
        assert np.allclose(rays.ends[k], expect, atol=1e-4)
        assert bool(rays.hit[k]) == (rho <= 3.5)
        k += 1
    assert k == len(rays.ends)


def test_neighbour_hits_are_dropped_but_free_part_kept() -> None:
    ranges = np.full(4, np.inf)
    ranges[0] = 1.0  # straight ahead, on the neighbour at (1.2, 0)
    ranges[1] = 2.0  # to the left, a wall
    rays = scan_to_rays(0.0, 0.0, 0.0, ranges, 0.0, math.pi / 2, 0.12, 3.5)
    out = exclude_neighbours(rays, np.array([[1.2, 0.0]]), radius_m=0.29)
    assert out.hit.tolist() == [False, True, False, False]
    assert np.allclose(out.ends, rays.ends)
    # a neighbour too far from the hit leaves it alone
    assert exclude_neighbours(rays, np.array([[1.4, 0.0]]), radius_m=0.29).hit[0]


def test_safety_corridor() -> None:
    n = 360
    inc = 2 * math.pi / n
    ranges = np.full(n, np.inf)
    ranges[10] = 0.5  # 10 degrees left: lateral offset 0.087 m
    ranges[90] = 0.3  # beside the robot, outside the corridor: not ahead
    ranges[180] = 0.25  # behind
    d = nearest_ahead(ranges, 0.0, inc, half_width_m=0.2, range_min=0.12)
    assert math.isclose(d, 0.5 * math.cos(math.radians(10)), rel_tol=1e-6)
    assert math.isclose(nearest_ahead(ranges, 0.0, inc, 0.2, 0.12, direction=-1.0), 0.25, rel_tol=1e-6)
    assert nearest_ahead(np.full(n, np.inf), 0.0, inc, 0.2, 0.12) == math.inf
