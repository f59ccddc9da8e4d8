"""The online controller against brute force, the closed form and the real unicycle."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fleet import unicycle
from fleet.config import FleetConfig
from robot_agent import design as dz
from robot_agent.controller import CLIP_SLACK, Controller


@pytest.fixture(scope="module")
def cfg() -> FleetConfig:
    return FleetConfig()


@pytest.fixture(scope="module")
def des(cfg) -> dz.Design:
    return dz.design_controller(cfg)


def _random_case(rng, des, scale=1.5, top=None):
    """A pose whose virtual point is within ``scale * top`` (default r_jn) of a way-point."""
    wp = rng.integers(-3, 4, 2) * des.resolution_m
    step = rng.integers(-1, 2, 2) * des.resolution_m
    wc = wp + step
    th = rng.uniform(-np.pi, np.pi)
    r = scale * (des.max_radius if top is None else top) * math.sqrt(rng.uniform())
    a = rng.uniform(0, 2 * np.pi)
    z = wc + r * np.array([math.cos(a), math.sin(a)])
    p = z - des.b * np.array([math.cos(th), math.sin(th)])
    return p[0], p[1], th, wp, wc


def test_closed_form_and_osqp_agree(cfg, des):
    rng = np.random.default_rng(10)
    cf, qp = Controller(des, cfg, "closed_form"), Controller(des, cfg, "osqp")
    for _ in range(600):
        x, y, th, wp, wc = _random_case(rng, des, scale=3.0)
        sf = float(rng.choice([1.0, 0.7, 0.5]))
        a, b = cf.step(x, y, th, wp, wc, sf), qp.step(x, y, th, wp, wc, sf)
        assert a.feasible == b.feasible and a.set_index == b.set_index
        assert abs(a.v - b.v) < 1e-7 and abs(a.w - b.w) < 1e-6
    assert qp.stats.solver_failures == 0


def test_closed_form_is_the_minimiser_by_brute_force(cfg, des):
    # Oracle: a dense grid over U (in (v, w)) and the distance of the predicted point.
    rng = np.random.default_rng(11)
    ctl = Controller(des, cfg)
    vv, ww = np.meshgrid(np.linspace(-des.v_max, des.v_max, 161), np.linspace(-des.w_max, des.w_max, 161))
    for _ in range(60):
        x, y, th, wp, wc = _random_case(rng, des, scale=3.0)
        out = ctl.step(x, y, th, wp, wc)
        if not out.feasible:
            continue
        z = dz.virtual_point(x, y, th, des.b)
        qx = np.cos(th) * vv - des.b * np.sin(th) * ww
        qy = np.sin(th) * vv + des.b * np.cos(th) * ww
        best = np.hypot(z[0] + des.T_s * qx - wc[0], z[1] + des.T_s * qy - wc[1]).min()
        assert out.predicted_m <= best + 1e-12
        # ... and the grid gets within its spacing of it.
        assert best <= out.predicted_m + des.T_s * (des.v_max + des.b * des.w_max) / 80


def test_u_is_J_inverse_q_and_within_U(cfg, des):
    rng = np.random.default_rng(12)
    for method in ("closed_form", "osqp"):
        ctl = Controller(des, cfg, method)
        for _ in range(400):
            x, y, th, wp, wc = _random_case(rng, des, scale=4.0)
            sf = float(rng.choice([1.0, 0.5]))
            out = ctl.step(x, y, th, wp, wc, sf)
            assert abs(out.v) <= sf * des.v_max and abs(out.w) <= sf * des.w_max
            assert np.allclose(dz.jacobian(th, des.b) @ [out.v, out.w], out.q, atol=1e-15)
            if not out.feasible:
                assert out.v == 0.0 and out.w == 0.0
        # Clipping is counted and never larger than the slack (the OSQP path sits on bounds).
        assert ctl.stats.clipped <= ctl.stats.steps
    assert CLIP_SLACK <= 1e-9


def test_set_index_is_the_smallest_containing_set(cfg, des):
    rng = np.random.default_rng(13)
    ctl = Controller(des, cfg)
    for _ in range(300):
        x, y, th, wp, wc = _random_case(rng, des, scale=1.3)
        out = ctl.step(x, y, th, wp, wc)
        radii = des.extended_radii(out.theta_g_deg)
        z = dz.virtual_point(x, y, th, des.b)
        d = float(np.hypot(*(z - wc)))
        inside = [j for j, r in enumerate(radii) if d <= r]
        if inside:
            assert out.set_index == inside[0] and out.feasible and out.reason == "ok"
        else:
            assert out.set_index == len(radii) - 1 and out.feasible and out.reason.startswith("outside sets")


def test_direction_is_mapped_modulo_pi(cfg, des):
    ctl = Controller(des, cfg)
    cases = {(-1, -1): 45.0, (1, 1): 45.0, (-1, 1): 135.0, (1, -1): 135.0, (0, -1): 90.0, (-1, 0): 0.0, (2, 0.1): 0.0}
    for (dx, dy), expect in cases.items():
        wc = np.array([0.3, 0.3])
        out = ctl.step(0.3, 0.3, 0.0, wc - 0.05 * np.array([dx, dy]), wc)
        assert out.theta_g_deg == expect, (dx, dy)


@pytest.mark.parametrize("speed_factor", [1.0, 0.5])
def test_inside_the_sets_every_step_is_feasible_and_lands_in_the_next_set(cfg, des, speed_factor):
    # Robust one-step property through the controller and the exact unicycle with corner
    # disturbances: from chi^j the true z+ is in chi^{j-1} (chi^0 stays invariant).
    rng = np.random.default_rng(14)
    ctl = Controller(des, cfg)
    top = min(des.extended_radii(s.theta_deg)[-1] for s in des.sets)  # inside the extended sets
    for _ in range(1500):
        x, y, th, wp, wc = _random_case(rng, des, scale=1.0, top=top)
        out = ctl.step(x, y, th, wp, wc, speed_factor)
        assert out.feasible, out.reason
        d_v, d_w = unicycle.sample_worst_case_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w)
        x1, y1, t1 = unicycle.step(x, y, th, out.v, out.w, d_v, d_w, des.T_s)
        z1 = dz.virtual_point(x1, y1, t1, des.b)
        radii = ctl.radii_for(out.theta_g_deg, speed_factor).radii
        bound = radii[max(out.set_index - 1, 0)]
        assert np.hypot(*(z1 - wc)) <= bound + 1e-12


def test_reduced_speed_radii_cover_the_same_tube(des, cfg):
    ctl = Controller(des, cfg)
    for s in des.sets:
        full = ctl.radii_for(s.theta_deg, 1.0).radii
        half = ctl.radii_for(s.theta_deg, 0.5).radii
        assert half[0] == full[0] and half[-1] >= full[-1] and len(half) >= len(full)
        assert des.r_w_at(0.5) < 0.5 * des.r_q < des.r_w


def test_infeasible_prediction_commands_a_stop(cfg, des):
    # A tampered design whose sets grow far faster than the inputs allow.
    bad_sets = tuple(dataclasses.replace(s, radii=(s.radii[0], s.radii[0] + 0.05), j_n=1) for s in des.sets)
    bad = dataclasses.replace(des, sets=bad_sets)
    for method in ("closed_form", "osqp"):
        ctl = Controller(bad, cfg, method)
        # Virtual point 0.07 m beside a way-point, robot heading +y: the error is lateral,
        # where z moves at most b w_max T_s = 9.1 mm per step.
        wc = np.array([0.0, 0.0])
        out = ctl.step(-0.07, -des.b, math.pi / 2, wc, wc)
        assert out.set_index == 1
        assert not out.feasible and out.v == 0.0 and out.w == 0.0
        assert out.reason.startswith("infeasible") and "chi^0" in out.reason
        assert ctl.stats.infeasible == 1


def test_bad_arguments(cfg, des):
    ctl = Controller(des, cfg)
    with pytest.raises(ValueError):
        ctl.step(0, 0, 0, np.zeros(2), np.zeros(2), speed_factor=0.0)
    with pytest.raises(ValueError):
        Controller(des, cfg, method="cvxpy")  # type: ignore[arg-type]


@pytest.mark.parametrize("yaw", [0.6, -2.2, 1.0])
def test_rotated_grid_gives_the_same_commands(cfg, des, yaw):
    """On a map turned by yaw (docs/grid.md) every pose and way-point is turned too; the segment's
    direction is matched to Theta relative to the grid, so (v, w) and the set index do not change.
    Matching the world angle instead picks the diagonal sets for an axis step (0.6 rad is 34 degrees)."""
    rng = np.random.default_rng(11)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = lambda p: np.array([c * p[0] - s * p[1], s * p[0] + c * p[1]])  # noqa: E731
    plain, turned, naive = Controller(des, cfg), Controller(des, cfg, grid_yaw_rad=yaw), Controller(des, cfg)
    differs = 0
    for _ in range(400):
        x, y, th, wp, wc = _random_case(rng, des)
        a = plain.step(x, y, th, wp, wc)
        px, py = rot((x, y))
        b = turned.step(px, py, th + yaw, rot(wp), rot(wc))
        assert math.isclose(a.v, b.v, abs_tol=1e-9) and math.isclose(a.w, b.w, abs_tol=1e-9)
        assert a.set_index == b.set_index and a.feasible == b.feasible
        differs += naive.step(px, py, th + yaw, rot(wp), rot(wc)).set_index != a.set_index
    assert differs > 0  # the test can tell the two matchings apart
