"""The offline design against independent oracles: sampling, closed forms, eigenvalues."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest

from fleet import unicycle
from fleet.config import FleetConfig, load_config
from fleet.errors import ConfigError, DesignError
from robot_agent import design as dz


@pytest.fixture(scope="module")
def cfg() -> FleetConfig:
    return FleetConfig()


@pytest.fixture(scope="module")
def des(cfg: FleetConfig) -> dz.Design:
    return dz.design_controller(cfg)


# ----------------------------------------------------------------- svec and Clarabel


def test_svec_roundtrip_and_inner_product():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    a = a + a.T
    b = rng.normal(size=(4, 4))
    b = b + b.T
    assert np.allclose(dz.smat(dz.svec(a), 4), a)
    assert math.isclose(dz.svec(a) @ dz.svec(b), np.trace(a @ b), rel_tol=1e-12)
    # Upper triangle by columns: (0,0), (0,1), (1,1), (0,2), ...
    m = np.arange(9.0).reshape(3, 3)
    m = m + m.T
    assert np.allclose(dz.svec(m), [m[0, 0], math.sqrt(2) * m[0, 1], m[1, 1], math.sqrt(2) * m[0, 2],
                                    math.sqrt(2) * m[1, 2], m[2, 2]])


def test_clarabel_tiny_sdp_largest_eigenvalue():
    # min t s.t. t I - C >= 0 has value lambda_max(C); a 3x3 C with all off-diagonals set
    # distinguishes the upper-by-column order from the lower-by-column one.
    c = np.array([[2.0, -1.0, 0.5], [-1.0, 1.0, 0.3], [0.5, 0.3, -0.5]])
    prob = dz.LmiProblem(1)
    prob.add_lmi(-c, [np.eye(3)])
    x, status = prob.solve([1.0])
    assert status == "Solved"
    assert math.isclose(x[0], np.linalg.eigvalsh(c).max(), abs_tol=1e-7)


def test_clarabel_tiny_sdp_matrix_variable():
    # min trace(C X) s.t. trace(X) = 1, X >= 0 has value lambda_min(C) (X = v v^T).
    c = np.array([[1.0, 0.4, -0.7], [0.4, 2.0, 0.1], [-0.7, 0.1, 0.5]])
    basis = []
    for j in range(3):
        for i in range(j + 1):
            e = np.zeros((3, 3))
            e[i, j] = e[j, i] = 1.0
            basis.append(e)
    prob = dz.LmiProblem(6)
    prob.add_lmi(np.zeros((3, 3)), basis)
    prob.add_lmi(-np.ones((1, 1)), [np.trace(e) * np.ones((1, 1)) for e in basis])  # trace >= 1
    prob.add_lmi(np.ones((1, 1)), [-np.trace(e) * np.ones((1, 1)) for e in basis])  # trace <= 1
    x, status = prob.solve([np.trace(c @ e) for e in basis])
    assert status == "Solved"
    assert math.isclose(sum(xi * np.trace(c @ e) for xi, e in zip(x, basis)), np.linalg.eigvalsh(c).min(),
                        abs_tol=1e-7)


# ----------------------------------------------------------------- the bounds


def _sample_inputs(rng, n, v_max, w_max):
    """Half uniform over U, half at its corners (where the bounds are attained)."""
    v = rng.uniform(-v_max, v_max, n)
    w = rng.uniform(-w_max, w_max, n)
    half = n // 2
    v[:half] = rng.choice([-v_max, v_max], half)
    w[:half] = rng.choice([-w_max, w_max], half)
    return v, w


def test_disturbance_radius_by_sampling(cfg, des):
    rng = np.random.default_rng(1)
    n = 20000
    v, w = _sample_inputs(rng, n, cfg.robot.v_max_mps, cfg.robot.w_max_radps)
    d_v, d_w = unicycle.sample_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w, n)
    c_v, c_w = unicycle.sample_worst_case_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w, n // 2)
    d_v[: n // 2], d_w[: n // 2] = c_v, c_w
    th = rng.uniform(0, 2 * np.pi, n)
    # d_z = J(theta) (d . u), written out.
    dzx = np.cos(th) * d_v * v - des.b * np.sin(th) * d_w * w
    dzy = np.sin(th) * d_v * v + des.b * np.cos(th) * d_w * w
    norms = np.hypot(dzx, dzy)
    assert norms.max() <= des.r_d * (1 + 1e-12)
    assert norms.max() > 0.99 * des.r_d
    # The paper's (30) is not an outer bound (NOTES.md).
    paper = (cfg.disturbance.eps_v * cfg.robot.v_max_mps + des.b * cfg.disturbance.eps_w * cfg.robot.w_max_radps) / math.sqrt(2)
    assert norms.max() > paper


def test_input_radius_dense_theta(des):
    th = np.linspace(0, 2 * np.pi, 721)
    ang = np.linspace(0, 2 * np.pi, 721)
    circle = np.stack([np.cos(ang), np.sin(ang)])
    for t in th:
        h = dz.input_matrix_q(float(t), des.b, des.v_max, des.w_max)
        assert (h @ (des.r_q * circle)).max() <= 1 + 1e-9
        assert (h @ (1.01 * des.r_q * circle)).max() > 1.0


def test_jacobian_inverse_and_H_rows(des):
    for t in np.linspace(-3, 3, 13):
        assert np.allclose(dz.jacobian(t, des.b) @ dz.jacobian_inv(t, des.b), np.eye(2))
        h = dz.input_matrix_q(t, des.b, des.v_max, des.w_max)
        assert h.shape == (4, 2)
        # The four rows are +-v/v_max and +-w/w_max of u = J^-1 q.
        q = np.array([0.03, -0.02])
        v, w = dz.jacobian_inv(t, des.b) @ q
        assert np.allclose(sorted(h @ q), sorted([v / des.v_max, -v / des.v_max, w / des.w_max, -w / des.w_max]))


def test_discretisation_radius_by_sampling(cfg, des):
    # The exact arc step of z against forward Euler z + T_s J(theta0) u~, and against the
    # nominal z + T_s q: gaps within T_s r_e and T_s (r_d + r_e), nearly attained.
    rng = np.random.default_rng(2)
    n = 20000
    v, w = _sample_inputs(rng, n, des.v_max, des.w_max)
    d_v, d_w = unicycle.sample_worst_case_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w, n)
    th = rng.uniform(-np.pi, np.pi, n)
    x1, y1, t1 = unicycle.step(0.0, 0.0, th, v, w, d_v, d_w, des.T_s)
    z0 = dz.virtual_point(0.0, 0.0, th, des.b)
    z1 = dz.virtual_point(x1, y1, t1, des.b)
    ve, we = (1 - d_v) * v, (1 - d_w) * w
    euler = des.T_s * np.stack([np.cos(th) * ve - des.b * np.sin(th) * we, np.sin(th) * ve + des.b * np.cos(th) * we], -1)
    nominal = des.T_s * np.stack([np.cos(th) * v - des.b * np.sin(th) * w, np.sin(th) * v + des.b * np.cos(th) * w], -1)
    gap_e = np.linalg.norm(z1 - z0 - euler, axis=1)
    gap_w = np.linalg.norm(z1 - z0 - nominal, axis=1)
    assert gap_e.max() <= des.T_s * des.r_e * (1 + 1e-9)
    assert gap_e.max() > 0.98 * des.T_s * des.r_e
    assert gap_w.max() <= des.T_s * des.r_w * (1 + 1e-9)
    # r_d alone does not cover a held command on the real unicycle: hence r_e.
    assert gap_w.max() > des.T_s * des.r_d * 1.5


# ----------------------------------------------------------------- the SDP


def test_sdp_solutions_satisfy_lmis(cfg, des):
    c = cfg.controller
    for s in des.sets:
        th = math.radians(s.theta_deg)
        robust = (s.lam, des.T_s * des.r_w) if s.method == "robust" else None
        mats = dz.sdp_lmis(s.gamma, s.Q_array, s.K_array @ s.Q_array, th, des.r_d, des.r_q, des.T_s,
                           c.state_weight, c.input_weight, robust)
        assert set(mats) >= {"35b", "35c", "35d", "35e"}
        for name, m in mats.items():
            assert np.allclose(m, m.T), name
            assert np.linalg.eigvalsh(m).min() >= -1e-7, (s.theta_deg, name)


def test_paper_sdp_as_written_satisfies_lmis_but_its_disk_is_not_invariant(cfg, des):
    # (35) as written: the LMIs hold, but the inner disk of Q* is not robustly invariant
    # under its K with the disturbance: the reason for the robust variant (docs/departures.md).
    c = cfg.controller
    q, y, g = dz.solve_terminal_sdp(0.0, des.r_d, des.r_q, des.T_s, c.state_weight, c.input_weight)
    for name, m in dz.sdp_lmis(g, q, y, 0.0, des.r_d, des.r_q, des.T_s, c.state_weight, c.input_weight).items():
        assert np.linalg.eigvalsh(m).min() >= -1e-7, name
    k = y @ np.linalg.inv(q)
    r = math.sqrt(np.linalg.eigvalsh(q).min())
    a_k = np.eye(2) + des.T_s * k
    # Worst case: z along the top right-singular vector, d along the image direction.
    u_, s_, vt = np.linalg.svd(a_k)
    z = r * vt[0]
    z_next = a_k @ z + des.T_s * des.r_w * u_[:, 0]
    assert np.linalg.norm(z_next) > r


def _disk_points(r, n):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return r * np.stack([np.cos(a), np.sin(a)], axis=1)


def test_terminal_disk_invariant_and_admissible_by_sampling(des):
    rng = np.random.default_rng(4)
    for s in des.sets:
        k = s.K_array
        r0 = s.terminal_radius
        z = np.vstack([_disk_points(r0, 360), r0 * np.sqrt(rng.uniform(0, 1, (500, 1))) * _disk_points(1.0, 500)])
        d = _disk_points(des.r_w, 72)
        zn = z[:, None, :] + des.T_s * (z @ k.T)[:, None, :] + des.T_s * d[None, :, :]
        assert np.linalg.norm(zn, axis=2).max() <= r0 * (1 + 1e-7), s.theta_deg
        q = z @ k.T
        assert np.linalg.norm(q, axis=1).max() <= des.r_q * (1 + 1e-7)
        for th in rng.uniform(-np.pi, np.pi, 20):
            assert (dz.input_matrix_q(th, des.b, des.v_max, des.w_max) @ q.T).max() <= 1 + 1e-7


def test_terminal_disk_invariant_through_the_real_unicycle(cfg, des):
    # K z applied to the exact unicycle with corner disturbances keeps z in the disk.
    rng = np.random.default_rng(5)
    n = 4000
    for s in des.sets:
        k = s.K_array
        th = rng.uniform(-np.pi, np.pi, n)
        ang = rng.uniform(0, 2 * np.pi, n)
        z = s.terminal_radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)  # way-point at 0
        p = z - des.b * np.stack([np.cos(th), np.sin(th)], axis=1)
        q = z @ k.T
        v = np.cos(th) * q[:, 0] + np.sin(th) * q[:, 1]
        w = (-np.sin(th) * q[:, 0] + np.cos(th) * q[:, 1]) / des.b
        d_v, d_w = unicycle.sample_worst_case_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w, n)
        x1, y1, t1 = unicycle.step(p[:, 0], p[:, 1], th, v, w, d_v, d_w, des.T_s)
        z1 = dz.virtual_point(x1, y1, t1, des.b)
        assert np.linalg.norm(z1, axis=1).max() <= s.terminal_radius * (1 + 1e-9)


def _closed_form_q(z, w_pt, th, des):
    """Oracle: project (w - z)/T_s onto the rectangle U(theta), in the robot's frame."""
    target = (w_pt - z) / des.T_s
    c, s = np.cos(th), np.sin(th)
    a = np.clip(c * target[:, 0] + s * target[:, 1], -des.v_max, des.v_max)
    l = np.clip(-s * target[:, 0] + c * target[:, 1], -des.b * des.w_max, des.b * des.w_max)
    return np.stack([c * a - s * l, s * a + c * l], axis=1), a, l / des.b


def test_one_step_controllability_by_sampling(cfg, des):
    # z on the boundary of chi^j, any heading, the closed-form admissible q, corner
    # disturbances on the exact unicycle: z+ is in chi^{j-1}.
    rng = np.random.default_rng(6)
    n = 1500
    for s in des.sets:
        for j in range(1, s.j_n + 1):
            th = rng.uniform(-np.pi, np.pi, n)
            ang = rng.uniform(0, 2 * np.pi, n)
            z = s.radii[j] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            p = z - des.b * np.stack([np.cos(th), np.sin(th)], axis=1)
            _, v, w = _closed_form_q(z, np.zeros(2), th, des)
            d_v, d_w = unicycle.sample_worst_case_disturbance(rng, cfg.disturbance.eps_v, cfg.disturbance.eps_w, n)
            x1, y1, t1 = unicycle.step(p[:, 0], p[:, 1], th, v, w, d_v, d_w, des.T_s)
            z1 = dz.virtual_point(x1, y1, t1, des.b)
            assert np.linalg.norm(z1, axis=1).max() <= s.radii[j - 1] + 1e-12, (s.theta_deg, j)
            # The proof's own input, q = -r_q z / |z| in the disk, does it too.
            q = -des.r_q * z / s.radii[j]
            v = np.cos(th) * q[:, 0] + np.sin(th) * q[:, 1]
            w = (-np.sin(th) * q[:, 0] + np.cos(th) * q[:, 1]) / des.b
            x1, y1, t1 = unicycle.step(p[:, 0], p[:, 1], th, v, w, d_v, d_w, des.T_s)
            z1 = dz.virtual_point(x1, y1, t1, des.b)
            assert np.linalg.norm(z1, axis=1).max() <= s.radii[j - 1] + 1e-12, (s.theta_deg, j)


def test_radii_recursion_and_reach(cfg, des):
    reach = math.sqrt(2) * cfg.grid.resolution_m
    for s in des.sets:
        r = np.array(s.radii)
        assert len(r) == s.j_n + 1
        assert np.allclose(np.diff(r), des.T_s * (des.r_q - des.r_d - des.r_e))
        assert r[-1] >= reach and (s.j_n == 0 or r[-2] < reach)
        assert s.terminal_radius == r[0] >= s.invariant_radius * (1 - 1e-6)


def test_max_sets_too_small_names_the_key():
    cfg = load_config(None, overrides=["controller.max_sets=2"])
    with pytest.raises(DesignError) as exc:
        dz.design_controller(cfg)
    assert exc.value.field == "controller.max_sets"


def test_sets_that_cannot_grow_are_a_design_error():
    # r_q > r_d passes the config check, but r_q <= r_d + r_e here (a long sample time).
    cfg = load_config(None, overrides=["controller.sample_time_s=0.6"])
    with pytest.raises(DesignError) as exc:
        dz.design_controller(cfg)
    assert "r_q" in exc.value.reason


# ----------------------------------------------------------------- safety, output, cache


def test_safety_holds_by_default_and_fails_with_the_papers_inflation(cfg, des):
    s = des.safety
    assert s.ok and s.margin_m > 0
    assert math.isclose(s.margin_m, cfg.grid.inflation_radius_m - (s.tube_m + s.b_m + s.footprint_m + s.cell_half_diagonal_m))
    assert s.tube_m >= max(x.radii[-1] for x in des.sets)
    dz.check_safety(des, cfg)
    paper = load_config(None, overrides=["grid.inflation_radius_m=0.25"])
    d2 = dz.design_controller(paper)
    assert not d2.safety.ok
    with pytest.raises(ConfigError) as exc:
        dz.check_safety(d2, paper, "fleet.toml")
    assert exc.value.field == "grid.inflation_radius_m" and exc.value.file == "fleet.toml"
    assert "0.25" in exc.value.reason


def test_design_to_dict_shape(des):
    d = dz.design_to_dict(des)
    json.dumps(d)
    assert set(d) == {"r_d", "r_q", "b", "T_s", "sets", "safety"}
    assert set(d["safety"]) == {"tube_m", "b_m", "footprint_m", "inflation_radius_m", "margin_m", "ok",
                                "arrival_bound_m"}
    for s in d["sets"]:
        assert set(s) == {"theta_deg", "K", "terminal_radius", "radii", "j_n"}
        assert np.array(s["K"]).shape == (2, 2) and len(s["radii"]) == s["j_n"] + 1
    table = dz.design_table(des)
    assert "safety" in table and "135.0" in table


def test_caches_roundtrip_and_warm_start_is_fast(cfg, tmp_path):
    mem = dz.MemoryDesignCache()
    t0 = time.perf_counter()
    cold = dz.design_controller(cfg, mem)
    t_cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    warm = dz.design_controller(cfg, mem)
    t_warm = time.perf_counter() - t0
    assert warm == cold
    assert t_warm < 0.02 and t_warm < t_cold / 10
    # A damaged entry on disk is recomputed (the one other cold design of this test: each
    # takes seconds), and the good one replaces it for the next reader.
    disk = dz.DirectoryDesignCache(tmp_path / "c")
    disk.put(dz.design_key(cfg), b"{not json")
    first = dz.design_controller(cfg, disk)
    assert first == cold
    assert len(list((tmp_path / "c").glob("design-*.json"))) == 1
    t0 = time.perf_counter()
    assert dz.design_controller(cfg, dz.DirectoryDesignCache(tmp_path / "c")) == first
    assert time.perf_counter() - t0 < t_cold / 10
    # Any parameter change changes the key.
    other = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, b_m=0.06))
    assert dz.design_key(other) != dz.design_key(cfg)


def test_nearest_set_modulo_pi(des):
    assert des.nearest_set(math.pi).theta_deg == 0.0
    assert des.nearest_set(-math.pi / 4).theta_deg == 135.0
    assert des.nearest_set(math.radians(100)).theta_deg == 90.0
    assert des.nearest_set(math.radians(-160)).theta_deg == 0.0
