"""The unicycle (4) with multiplicative disturbance, discretised exactly over a held command.

Model (4): ``x' = (1 - d_v) v cos(theta)``, ``y' = (1 - d_v) v sin(theta)``,
``theta' = (1 - d_w) w`` with ``|d_v| <= eps_v < 1`` and ``|d_w| <= eps_w < 1``.

With the command (v, w) and the disturbance held for ``dt`` the robot moves on a circular
arc; :func:`step` integrates that arc in closed form. The form used,
``dx = v~ dt sinc(phi/2) cos(theta + phi/2)`` with ``phi = w~ dt``, is the chord of the arc
and has no division by ``w`` (so the ``w -> 0`` limit, a straight segment, needs no branch).

Pure numpy; every argument may be a scalar or an array (broadcast together).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Float = NDArray[np.float64]


def _half_sinc(phi: Float) -> Float:
    """``sin(phi/2) / (phi/2)``, equal to 1 at ``phi = 0`` (np.sinc is sin(pi x)/(pi x))."""
    return np.sinc(phi / (2.0 * np.pi))


def step(
    x: ArrayLike,
    y: ArrayLike,
    theta: ArrayLike,
    v: ArrayLike,
    w: ArrayLike,
    d_v: ArrayLike,
    d_w: ArrayLike,
    dt: float,
) -> tuple[Float, Float, Float]:
    """Advance the disturbed unicycle (4) by ``dt`` seconds under the held command.

    Args:
        x, y: position in metres.
        theta: heading in radians (not wrapped on output, so it stays continuous).
        v: commanded linear speed in m/s.
        w: commanded angular speed in rad/s.
        d_v, d_w: multiplicative disturbances (dimensionless); the applied speeds are
            ``(1 - d_v) v`` and ``(1 - d_w) w``.
        dt: duration in seconds.

    Returns:
        ``(x, y, theta)`` after ``dt``, as float arrays of the broadcast shape.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    theta = np.asarray(theta, dtype=float)
    v_eff = (1.0 - np.asarray(d_v, dtype=float)) * np.asarray(v, dtype=float)
    w_eff = (1.0 - np.asarray(d_w, dtype=float)) * np.asarray(w, dtype=float)
    phi = w_eff * dt
    chord = v_eff * dt * _half_sinc(phi)
    mid = theta + 0.5 * phi
    return x + chord * np.cos(mid), y + chord * np.sin(mid), theta + phi


def sample_disturbance(
    rng: np.random.Generator, eps_v: float, eps_w: float, size: int | tuple[int, ...] | None = None
) -> tuple[Float, Float]:
    """Draw ``(d_v, d_w)`` uniformly from the box ``[-eps_v, eps_v] x [-eps_w, eps_w]``."""
    d_v = rng.uniform(-eps_v, eps_v, size)
    d_w = rng.uniform(-eps_w, eps_w, size)
    return np.asarray(d_v, dtype=float), np.asarray(d_w, dtype=float)


def sample_worst_case_disturbance(
    rng: np.random.Generator, eps_v: float, eps_w: float, size: int | tuple[int, ...] | None = None
) -> tuple[Float, Float]:
    """Draw ``(d_v, d_w)`` from the four corners ``(+-eps_v, +-eps_w)``, each with probability 1/4.

    The disturbance bound r_d of the virtual point is attained at the corners, so this is
    the adversarial sampler for robustness tests.
    """
    s_v = rng.choice(np.array([-1.0, 1.0]), size)
    s_w = rng.choice(np.array([-1.0, 1.0]), size)
    return np.asarray(eps_v * s_v, dtype=float), np.asarray(eps_w * s_w, dtype=float)
