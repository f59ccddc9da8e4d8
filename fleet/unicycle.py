"""The unicycle (4) with multiplicative disturbance, discretised exactly over a held command.

Model (4): ``x' = (1 - d_v) v cos(theta)``, ``y' = (1 - d_v) v sin(theta)``,
``theta' = (1 - d_w) w`` with ``|d_v| <= eps_v < 1`` and ``|d_w| <= eps_w < 1``.

With the command (v, w) and the disturbance held for ``dt`` the robot moves on a circular
arc; :func:`step` integrates that arc in closed form. The form used,
``dx = v~ dt sinc(phi/2) cos(theta + phi/2)`` with ``phi = w~ dt``, is the chord of the arc
and has no division by ``w`` (its ``sinc`` takes the ``w -> 0`` limit, a straight segment).

This is the one copy of the model: simworld's physics moves each robot with
:func:`chord_velocity` and :func:`applied_speeds`, and draws its disturbances with
:func:`draw_disturbances`; the controller's tests use :func:`step` (the same formula on
numpy arrays, broadcast together) as their oracle.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Float = NDArray[np.float64]


def sinc(x: float) -> float:
    """``sin(x) / x`` (1 at 0), exact to rounding near 0 (np.sinc is sin(pi x)/(pi x))."""
    return 1.0 - x * x / 6.0 if abs(x) < 1e-4 else math.sin(x) / x


def _sinc_array(x: Float) -> Float:
    """:func:`sinc` on an array, with the same two branches."""
    small = np.abs(x) < 1e-4
    return np.where(small, 1.0 - x * x / 6.0, np.sin(x) / np.where(small, 1.0, x))


def applied_speeds(v: Any, w: Any, d_v: Any, d_w: Any) -> tuple[Any, Any]:
    """The speeds the disturbed robot moves with, ``((1 - d_v) v, (1 - d_w) w)`` (m/s, rad/s);
    floats or arrays."""
    return (1.0 - d_v) * v, (1.0 - d_w) * w


def _chord(theta: Any, v: Any, w: Any, dt: float, sin: Callable[[Any], Any], cos: Callable[[Any], Any],
           sinc_of: Callable[[Any], Any]) -> tuple[Any, Any]:
    """The one formula of the model: the constant velocity along the chord of the arc that
    ``(v, w)`` (applied speeds) draw from heading ``theta`` in ``dt`` seconds; the same for
    floats (math) and arrays (numpy), given the functions of each."""
    half = 0.5 * w * dt
    speed = v * sinc_of(half)
    return speed * cos(theta + half), speed * sin(theta + half)


def chord_velocity(theta: float, v: float, w: float, dt: float) -> tuple[float, float]:
    """The constant velocity (m/s) that moves a point from heading ``theta`` (rad) along the
    unicycle arc of the applied speeds ``(v, w)`` (m/s, rad/s) over ``dt`` seconds: the
    velocity simworld gives the robot's control body each sub-step."""
    vx, vy = _chord(theta, v, w, dt, math.sin, math.cos, sinc)
    return float(vx), float(vy)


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
    v_eff, w_eff = applied_speeds(np.asarray(v, dtype=float), np.asarray(w, dtype=float),
                                  np.asarray(d_v, dtype=float), np.asarray(d_w, dtype=float))
    vx, vy = _chord(theta, v_eff, w_eff, dt, np.sin, np.cos, _sinc_array)
    return x + vx * dt, y + vy * dt, theta + w_eff * dt


#: How disturbances are drawn: uniformly in the box, or from its corners.
DISTURBANCE_MODES = ("uniform", "corners")


def draw_disturbances(rng: np.random.Generator, eps: Float, size: int | tuple[int, ...], mode: str = "uniform") -> Float:
    """Disturbances ``(..., 2)`` = (d_v, d_w) for ``size`` robots, from ``rng`` only.

    ``eps`` is ``[eps_v, eps_w]``. ``"uniform"``: d ~ U[-eps, eps] per component;
    ``"corners"``: each component is -eps or +eps with probability 1/2 (the box's vertices,
    where the bound r_d of the disturbance on the virtual point is attained).
    """
    shape = (*((size,) if isinstance(size, int) else size), 2)
    if mode == "uniform":
        unit = rng.uniform(-1.0, 1.0, size=shape)
    elif mode == "corners":
        unit = rng.integers(0, 2, size=shape).astype(np.float64) * 2.0 - 1.0
    else:
        raise ValueError(f"disturbance mode {mode!r}, expected one of {', '.join(DISTURBANCE_MODES)}")
    return np.asarray(unit * eps, dtype=np.float64)


def sample_disturbance(
    rng: np.random.Generator, eps_v: float, eps_w: float, size: int | tuple[int, ...] | None = None
) -> tuple[Float, Float]:
    """Draw ``(d_v, d_w)`` uniformly from the box ``[-eps_v, eps_v] x [-eps_w, eps_w]``."""
    d = draw_disturbances(rng, np.array([eps_v, eps_w]), () if size is None else size, "uniform")
    return d[..., 0], d[..., 1]


def sample_worst_case_disturbance(
    rng: np.random.Generator, eps_v: float, eps_w: float, size: int | tuple[int, ...] | None = None
) -> tuple[Float, Float]:
    """Draw ``(d_v, d_w)`` from the four corners ``(+-eps_v, +-eps_w)``, each with probability 1/4.

    The disturbance bound r_d of the virtual point is attained at the corners, so this is
    the adversarial sampler for robustness tests.
    """
    d = draw_disturbances(rng, np.array([eps_v, eps_w]), () if size is None else size, "corners")
    return d[..., 0], d[..., 1]
