"""The exact unicycle step against independent oracles (fine Euler integration, closed forms)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet import unicycle


def _fine_euler(x, y, th, v, w, dt, n=20000):
    h = dt / n
    for _ in range(n):
        x += h * v * np.cos(th)
        y += h * v * np.sin(th)
        th += h * w
    return x, y, th


@settings(max_examples=25, deadline=None)
@given(
    st.floats(-3, 3),
    st.floats(-0.3, 0.3),
    st.floats(-2.0, 2.0),
    st.floats(-0.1, 0.1),
    st.floats(-0.25, 0.25),
)
def test_step_matches_fine_integration(theta, v, w, d_v, d_w):
    dt = 0.1
    x1, y1, t1 = unicycle.step(1.0, -2.0, theta, v, w, d_v, d_w, dt)
    xe, ye, te = _fine_euler(1.0, -2.0, theta, (1 - d_v) * v, (1 - d_w) * w, dt, n=4000)
    assert abs(float(x1) - xe) < 1e-5
    assert abs(float(y1) - ye) < 1e-5
    assert abs(float(t1) - te) < 1e-9


def test_arc_closed_form_and_straight_limit():
    # A full-speed quarter turn: the arc's end is known in closed form (radius v/w).
    v, w = 0.2, np.pi / 2
    x, y, th = unicycle.step(0.0, 0.0, 0.0, v, w, 0.0, 0.0, 1.0)
    r = v / w
    assert np.allclose([x, y, th], [r, r, np.pi / 2])
    # w -> 0: straight line, no division by zero, continuous in w.
    x0, y0, _ = unicycle.step(0.0, 0.0, 0.3, 0.25, 0.0, 0.0, 0.0, 0.1)
    assert np.allclose([x0, y0], [0.025 * np.cos(0.3), 0.025 * np.sin(0.3)])
    x1, y1, _ = unicycle.step(0.0, 0.0, 0.3, 0.25, 1e-12, 0.0, 0.0, 0.1)
    assert np.allclose([x0, y0], [x1, y1], atol=1e-15)


def test_vectorised_and_disturbance_scaling():
    th = np.linspace(-np.pi, np.pi, 7)
    x, y, t = unicycle.step(np.zeros(7), np.zeros(7), th, 0.2, 1.0, 0.1, -0.2, 0.1)
    assert x.shape == (7,)
    # d multiplies the command: (1 - d_w) w dt of turn.
    assert np.allclose(t - th, 1.2 * 1.0 * 0.1)
    # Distance travelled along the arc is (1 - d_v) v dt; the chord is a bit shorter.
    chord = np.hypot(x, y)
    assert np.all(chord <= 0.9 * 0.2 * 0.1 + 1e-15)
    assert np.all(chord > 0.9 * 0.2 * 0.1 * 0.999)


def test_samplers_bounds_and_corners():
    rng = np.random.default_rng(3)
    d_v, d_w = unicycle.sample_disturbance(rng, 0.1, 0.25, 5000)
    assert d_v.shape == (5000,) and np.all(np.abs(d_v) <= 0.1) and np.all(np.abs(d_w) <= 0.25)
    assert d_v.max() > 0.099 and d_w.min() < -0.249  # covers the box
    c_v, c_w = unicycle.sample_worst_case_disturbance(rng, 0.1, 0.25, 4000)
    assert set(np.unique(c_v)) == {-0.1, 0.1} and set(np.unique(c_w)) == {-0.25, 0.25}
    # All four corners appear with roughly equal frequency.
    counts = [np.sum((c_v == sv) & (c_w == sw)) for sv in (-0.1, 0.1) for sw in (-0.25, 0.25)]
    assert min(counts) > 800
