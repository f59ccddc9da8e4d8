"""The local planner's switching rule, look-ahead and end condition."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet import unicycle
from fleet.config import FleetConfig
from robot_agent import design as dz
from robot_agent.controller import Controller
from robot_agent.local_planner import LocalPlanner, densify

R = 0.05


@pytest.fixture(scope="module")
def cfg() -> FleetConfig:
    return FleetConfig()


@pytest.fixture(scope="module")
def des(cfg) -> dz.Design:
    return dz.design_controller(cfg)


def test_densify_keeps_grid_paths_and_splits_long_gaps():
    grid = np.array([[0, 0], [1, 1], [2, 1], [2, 2]]) * R
    assert np.array_equal(densify(grid, R), grid)
    long = np.array([[0.0, 0.0], [0.0, 0.0], [0.5, 0.0], [0.5, 0.23]])
    d = densify(long, R)
    gaps = np.hypot(*np.diff(d, axis=0).T)
    assert np.all(gaps <= R + 1e-12) and np.all(gaps > 0)
    assert np.allclose(d[0], long[0]) and np.allclose(d[-1], long[-1])
    # The corners of the input survive.
    assert any(np.allclose(p, [0.5, 0.0]) for p in d)
    with pytest.raises(ValueError):
        densify(np.zeros((0, 2)), R)


def test_switch_rule_by_oracle(des):
    rng = np.random.default_rng(20)
    path = np.array([[i, 0] for i in range(6)] + [[5 + i, i] for i in range(1, 6)], dtype=float) * R
    for _ in range(300):
        lp = LocalPlanner(path, des, R)
        k = int(rng.integers(0, len(path) - 1))
        lp.index = k
        th = rng.uniform(-np.pi, np.pi)
        z = path[k] + rng.uniform(-0.12, 0.12, 2)
        p = z - des.b * np.array([math.cos(th), math.sin(th)])
        out = lp.update(p[0], p[1], th)
        d = path[k + 1] - path[k]
        r_top = des.extended_radii(des.nearest_set(math.atan2(d[1], d[0])).theta_deg)[-1]
        should = np.hypot(*(z - path[k + 1])) <= r_top - lp.margin_m
        assert out.index == (k + 1 if should else k)
        if should:
            assert np.allclose(out.w_prev, path[k]) and np.allclose(out.w_curr, path[k + 1])


def _drive(des, cfg, path, pose, rng=None, steps=2000, speed_factor=1.0):
    lp = LocalPlanner(path, des, cfg)
    ctl = Controller(des, cfg)
    x, y, th = pose
    log = []
    for _ in range(steps):
        tgt = lp.update(x, y, th)
        if tgt.done:
            break
        out = ctl.step(x, y, th, tgt.w_prev, tgt.w_curr, speed_factor)
        if rng is None:
            d_v = d_w = 0.0
        else:
            d_v, d_w = unicycle.sample_worst_case_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w)
        x, y, th = (float(a) for a in unicycle.step(x, y, th, out.v, out.w, d_v, d_w, des.T_s))
        log.append((tgt.index, tgt.w_curr.copy(), out.v, out.w, x, y, th, out.feasible))
    return lp, log, (x, y, th)


@pytest.mark.parametrize("diagonal", [False, True])
def test_one_way_point_per_tick_and_cruise_near_v_max(des, cfg, diagonal):
    path = np.array([[i, i if diagonal else 0] for i in range(61)], dtype=float) * R
    goal = path[-1]
    lp, log, end = _drive(des, cfg, path, (0.0, 0.0, math.pi / 4 if diagonal else 0.0))
    idx = np.array([e[0] for e in log])
    assert np.all(np.diff(idx) >= 0) and np.all(np.diff(idx) <= 1)
    w = np.array([e[1] for e in log])
    assert np.all(np.hypot(*np.diff(w, axis=0).T) <= math.sqrt(2) * R + 1e-12)
    v = np.array([e[2] for e in log])
    mid = v[len(v) // 5 : -len(v) // 5]
    assert np.all(np.abs(v) <= des.v_max)
    if diagonal:
        # Diagonal cells are 0.0707 m apart, close to the look-ahead (docs/controller.md).
        assert mid.mean() > 0.85 * des.v_max
    else:
        assert mid.mean() > 0.99 * des.v_max
    assert all(e[7] for e in log)
    assert math.hypot(end[0] - goal[0], end[1] - goal[1]) <= math.sqrt(2) * R
    length = float(np.hypot(*goal))
    assert len(log) * des.T_s < length / (0.85 * des.v_max) + 2.0


def test_extended_radii_stay_in_the_tube(des):
    for s in des.sets:
        ext = des.extended_radii(s.theta_deg)
        assert ext[: s.j_n + 1] == s.radii
        assert ext[-1] <= des.safety.tube_m + 1e-12 and ext[-1] + des.growth_m > des.safety.tube_m
        assert np.allclose(np.diff(ext), des.growth_m)


def test_done_only_at_the_last_way_point_near_the_goal(des, cfg):
    path = np.array([[0, 0], [1, 0], [2, 0]], dtype=float) * R
    lp = LocalPlanner(path, des, R)
    # Close to the goal but not yet tracking it: not done.
    out = lp.update(2 * R, 0.0, math.pi)  # z = (0.05, 0): switches to index 1 only
    assert out.index == 1 and not out.done
    out = lp.update(2 * R, 0.0, 0.0)  # z = (0.15, 0) within r_jn of the goal
    assert out.index == 2 and out.done
    # Last way-point but far from it: not done.
    lp2 = LocalPlanner(path[-1:], des, R)
    assert not lp2.update(0.0, 0.0, 0.0).done
    assert lp2.update(0.1 - 0.01, 0.0, 0.0).done


def _densify_reference(path: np.ndarray, step_m: float) -> np.ndarray:
    """densify one point at a time, as specified."""
    out = [path[0]]
    for p in path[1:]:
        gap = float(np.hypot(*(p - out[-1])))
        if gap <= 1e-12:
            continue
        if gap > math.sqrt(2.0) * step_m * (1.0 + 1e-9):
            n = int(math.ceil(gap / step_m - 1e-9))
            start = out[-1]
            out.extend(start + (p - start) * (k / n) for k in range(1, n))
        out.append(p)
    return np.array(out)


@pytest.mark.parametrize("seed", range(20))
def test_densify_and_set_radii_match_the_step_by_step_rule(des, seed):
    rng = np.random.default_rng(seed)
    path = rng.normal(0.0, [0.02, 0.3, 2.0][seed % 3], (int(rng.integers(1, 10)), 2))
    if len(path) > 2:
        path[1] = path[0]  # a repeated point is dropped
    np.testing.assert_array_equal(densify(path, R), _densify_reference(path, R))  # exactly, not approximately
    lp = LocalPlanner(path, des, R)
    tops = {s.theta_deg: des.extended_radii(s.theta_deg)[-1] for s in des.sets}
    expected = [tops[des.nearest_set(0.0).theta_deg]]
    for i in range(1, len(lp.path)):
        d = lp.path[i] - lp.path[i - 1]
        expected.append(tops[des.nearest_set(math.atan2(d[1], d[0])).theta_deg])
    np.testing.assert_array_equal(lp._top, expected)


@pytest.mark.parametrize("yaw", [0.6, -1.1, math.pi / 4])
def test_set_radii_follow_the_grid_not_the_world_on_a_turned_map(des, cfg, yaw):
    """The controller picks the set of a step's direction in the grid's frame
    (Controller(grid_yaw_rad=...)); the switching rule must use the same set's radius. On a
    map turned by ``yaw`` the same grid path, turned, gets the same radii (it used the world
    heading: other sets, and the rotated depot's robots drifted 0.22 m apart in 40 s)."""
    grid_path = np.array([[0, 0], [1, 0], [2, 0], [3, 1], [4, 2], [4, 3], [4, 4], [3, 5], [2, 5]], float) * R
    c, s = math.cos(yaw), math.sin(yaw)
    turned = grid_path @ np.array([[c, s], [-s, c]])
    flat = LocalPlanner(grid_path, des, cfg)
    on_turned = LocalPlanner(turned, des, cfg, grid_yaw_rad=yaw)
    np.testing.assert_allclose(on_turned._top, flat._top, rtol=0, atol=1e-12)
    # And they are the radii of the controller's own choice of set for each step.
    ctl = Controller(des, cfg, grid_yaw_rad=yaw)
    for i in range(1, len(turned)):
        theta_deg, _ = ctl._direction(turned[i - 1], turned[i], 0.0)
        assert on_turned._top[i] == des.extended_radii(theta_deg)[-1]
