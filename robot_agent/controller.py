"""The online part of the RGB-RHC: set index (43), the QP (45), the input (44).

Per tick, with the virtual point ``z`` of (19) (NOTES.md: the integrator model holds for z,
not for p):

1. ``theta_g`` from (42), mapped to the nearest direction of Theta modulo pi;
2. ``j`` = smallest index with ``||z - w_curr|| <= r_j`` (43);
3. ``q* = argmin ||z + T_s q - w_curr||^2`` subject to ``H(theta) q <= s 1`` (all four rows
   of (31); ``s`` is the speed factor); minimising the distance is minimising gamma of (45)
   with disk sets, and the set membership of (45d) is then checked on the optimum: the
   predicted point must lie in ``chi^{j-1}`` shrunk by ``T_s r_w`` (``chi^0`` for j = 0),
   so that every disturbance and the arc of the held command keep the true ``z+`` in
   ``chi^{j-1}``. If it does not, the command is a stop;
4. ``u = J^-1(theta) q*`` (44).

Two solvers of step 3: ``"closed_form"`` (the minimiser is the projection of
``(w - z)/T_s`` onto the rectangle U(theta), i.e. a clip in the robot's frame) and
``"osqp"`` (the QP set up once, updated per tick). They agree to solver tolerance; the
closed form is the default because it is about 5x faster
(``benchmarks/bench_controller.py``: about 7 us against 33 us per step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from fleet.config import FleetConfig
from robot_agent.design import Design

Float = NDArray[np.float64]
Method = Literal["closed_form", "osqp"]

#: A solver result may exceed a bound of U by this much (relative) and is then clipped and
#: counted; anything larger is an error of the solver and the command becomes a stop.
CLIP_SLACK = 1e-9


@dataclass(frozen=True, eq=False)
class ControlStep:
    """One tick's command and what it was computed from (m, m/s, rad/s)."""

    v: float
    w: float
    #: The virtual-point velocity q* (m/s), world frame.
    q: Float
    #: The set index j of (43) in the extended radii (the last index when outside every set;
    #: it can exceed the design's j_n, see Design.extended_radii).
    set_index: int
    feasible: bool
    reason: str
    #: ||z - w_curr||, ||z + T_s q - w_curr|| and the radius the latter had to meet (m).
    distance_m: float = math.nan
    predicted_m: float = math.nan
    target_m: float = math.nan
    #: The direction of Theta used (degrees).
    theta_g_deg: float = math.nan
    #: Whether a bound of U had to be clipped (by at most CLIP_SLACK).
    clipped: bool = False


@dataclass
class _Radii:
    radii: Float
    growth_m: float
    #: T_s r_w at this speed factor: how much a target set is shrunk (m).
    shrink_m: float


@dataclass
class ControllerStats:
    """Counters for tests and the node's diagnostics."""

    steps: int = 0
    clipped: int = 0
    infeasible: int = 0
    outside: int = 0
    solver_failures: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)


class Controller:
    """The online RGB-RHC for one robot (holds the warm-started OSQP problem, nothing global)."""

    def __init__(self, design: Design, cfg: FleetConfig | None = None, method: Method = "closed_form",
                 grid_yaw_rad: float = 0.0) -> None:
        if method not in ("closed_form", "osqp"):
            raise ValueError(f"method must be 'closed_form' or 'osqp', got {method!r}")
        self.design = design
        self.method: Method = method
        self.v_max = design.v_max if cfg is None else cfg.robot.v_max_mps
        self.w_max = design.w_max if cfg is None else cfg.robot.w_max_radps
        self.b = design.b
        self.T_s = design.T_s
        self.stats = ControllerStats()
        # The direction table of Theta: (theta_rad, sets) to map theta_g modulo pi.
        self._dirs = [(math.radians(s.theta_deg), s) for s in design.sets]
        #: Theta's directions are the grid's: on a rotated map (docs/grid.md) a segment's angle is
        #: matched to them relative to the grid's axes, so that an axis step keeps the axis sets.
        self.grid_yaw_rad = float(grid_yaw_rad)
        self._radii: dict[tuple[float, float], _Radii] = {}
        self._osqp: Any = None
        if method == "osqp":
            self._setup_osqp()

    # ------------------------------------------------------------------ solvers

    def _setup_osqp(self) -> None:
        import osqp

        # Objective ||z + T_s q - w||^2 / T_s^2 = |q|^2 - 2 q.(w - z)/T_s + const.
        p = sp.csc_matrix(2.0 * np.eye(2))
        # A = H(theta) with all 8 entries stored, so that Ax can be updated whatever theta
        # (some entries are 0 on the axes and must stay in the pattern).
        a = sp.csc_matrix((np.ones(8), np.array([0, 1, 2, 3, 0, 1, 2, 3]), np.array([0, 4, 8])), shape=(4, 2))
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            p,
            np.zeros(2),
            a,
            np.full(4, -np.inf),
            np.ones(4),
            verbose=False,
            eps_abs=1e-10,
            eps_rel=1e-10,
            polishing=False,  # polish prints to stdout from C; eps 1e-10 is accurate enough
            warm_starting=True,
            max_iter=4000,
        )

    def _solve_osqp(self, tx: float, ty: float, c: float, s: float, scale: float) -> tuple[float, float, bool]:
        vm, wm, b = self.v_max, self.w_max, self.b
        # H(theta) = H_u J^-1(theta), rows (-v, v, w, -w) / limits, stored column-major.
        col0 = [-c / vm, c / vm, -s / (b * wm), s / (b * wm)]
        col1 = [-s / vm, s / vm, c / (b * wm), -c / (b * wm)]
        assert self._osqp is not None
        self._osqp.update(q=np.array([-2.0 * tx, -2.0 * ty]), Ax=np.array(col0 + col1), u=np.full(4, scale))
        res = self._osqp.solve(raise_error=False)
        ok = res.info.status_val in (1, 2)  # solved, solved inaccurate
        x = res.x
        return float(x[0]), float(x[1]), bool(ok)

    # ------------------------------------------------------------------ sets

    def radii_for(self, theta_deg: float, speed_factor: float) -> _Radii:
        """The set radii of one direction at a speed factor.

        At speed factor 1 these are :meth:`Design.extended_radii`: the design's r_0 .. r_jn
        continued by (39) while they stay inside the safety tube (room to look ahead).

        With U scaled by ``s`` the input disk is ``s r_q``, the disturbance bound is
        ``r_w(s)`` (both of its parts shrink with the inputs) and (39) grows by
        ``T_s (s r_q - r_w(s))``; the sets are extended up to the same top radius so that
        the tube does not change, only the number of steps to cross it. chi^0 stays
        robustly invariant (under the minimiser, not K) whenever ``s r_q >= r_w(s)``: a
        disk of radius ``>= T_s r_w`` is, for the integrator with a disk input.
        """
        key = (theta_deg, speed_factor)
        got = self._radii.get(key)
        if got is not None:
            return got
        ext = self.design.extended_radii(theta_deg)
        if speed_factor == 1.0:
            got = _Radii(np.array(ext), self.design.growth_m, self.T_s * self.design.r_w)
        else:
            r_w = self.design.r_w_at(speed_factor)
            growth = self.T_s * (speed_factor * self.design.r_q - r_w)
            r0, top = ext[0], ext[-1]
            if growth <= 0.0:
                got = _Radii(np.array([r0]), growth, self.T_s * r_w)
            else:
                n = max(int(math.ceil((top - r0) / growth - 1e-12)), 0)
                got = _Radii(np.asarray(r0 + growth * np.arange(n + 1), np.float64), growth, self.T_s * r_w)
        self._radii[key] = got
        return got

    def _direction(self, w_prev: Float, w_curr: Float, theta: float) -> tuple[float, float]:
        dx, dy = float(w_curr[0] - w_prev[0]), float(w_curr[1] - w_prev[1])
        ang = math.atan2(dy, dx) if dx * dx + dy * dy > 1e-24 else theta
        rel = ang - self.grid_yaw_rad
        best, best_d = self._dirs[0], math.inf
        for item in self._dirs:
            d = abs((rel - item[0] + math.pi / 2) % math.pi - math.pi / 2)
            if d < best_d - 1e-12:
                best, best_d = item, d
        return best[1].theta_deg, ang

    # ------------------------------------------------------------------ step

    def step(
        self,
        x: float,
        y: float,
        theta: float,
        w_prev: ArrayLike,
        w_curr: ArrayLike,
        speed_factor: float = 1.0,
    ) -> ControlStep:
        """One tick: pose (m, m, rad), previous and current way-points (m) -> command."""
        if not (0.0 < speed_factor <= 1.0):
            raise ValueError(f"speed_factor must be in (0, 1], got {speed_factor}")
        self.stats.steps += 1
        w_prev = np.asarray(w_prev, dtype=float)
        w_curr = np.asarray(w_curr, dtype=float)
        c, s = math.cos(theta), math.sin(theta)
        zx, zy = x + self.b * c, y + self.b * s
        ex, ey = zx - float(w_curr[0]), zy - float(w_curr[1])
        dist = math.hypot(ex, ey)
        theta_g_deg, _ = self._direction(w_prev, w_curr, theta)
        rad = self.radii_for(theta_g_deg, speed_factor)
        radii = rad.radii
        j = int(np.searchsorted(radii, dist, side="left"))
        outside = j >= len(radii)
        if outside:
            j = len(radii) - 1
        target = (radii[j - 1] if j >= 1 else radii[0]) - rad.shrink_m

        # The unconstrained minimiser (w - z)/T_s, projected on U(theta) scaled by s.
        tx, ty = -ex / self.T_s, -ey / self.T_s
        vm, wm = speed_factor * self.v_max, speed_factor * self.w_max
        if self.method == "closed_form":
            v = min(max(c * tx + s * ty, -vm), vm)
            w = min(max((-s * tx + c * ty) / self.b, -wm), wm)
            ok = True
        else:
            qx, qy, ok = self._solve_osqp(tx, ty, c, s, speed_factor)
            v = c * qx + s * qy
            w = (-s * qx + c * qy) / self.b

        clipped = False
        if ok:
            over = max(abs(v) / vm, abs(w) / wm) - 1.0
            if over > CLIP_SLACK:
                ok = False
            elif over > 0.0:
                v = min(max(v, -vm), vm)
                w = min(max(w, -wm), wm)
                clipped = True
                self.stats.clipped += 1
        if not ok:
            self.stats.solver_failures += 1
            return self._stop(j, dist, math.nan, target, theta_g_deg, "QP solver failed or returned an input outside U")

        # q from the admissible u (after any clip), so that q, u and the check agree.
        qx, qy = c * v - self.b * s * w, s * v + self.b * c * w
        predicted = math.hypot(ex + self.T_s * qx, ey + self.T_s * qy)
        if outside:
            self.stats.outside += 1
            reason = f"outside sets: |z - w| = {dist:.4f} m > largest set {radii[-1]:.4f} m, driving toward the way-point"
            return self._ok(v, w, qx, qy, j, dist, predicted, target, theta_g_deg, clipped, reason)
        if predicted > target + 1e-12:
            name = f"chi^{j - 1}" if j >= 1 else "chi^0"
            return self._stop(
                j,
                dist,
                predicted,
                target,
                theta_g_deg,
                f"infeasible: predicted |z+ - w| = {predicted:.4f} m exceeds {name} shrunk by T_s r_w "
                f"({target:.4f} m) at speed factor {speed_factor:g}",
            )
        return self._ok(v, w, qx, qy, j, dist, predicted, target, theta_g_deg, clipped, "ok")

    def _ok(
        self, v: float, w: float, qx: float, qy: float, j: int, dist: float, pred: float, target: float,
        th: float, clipped: bool, reason: str,
    ) -> ControlStep:
        return ControlStep(v, w, np.array([qx, qy]), j, True, reason, dist, pred, target, th, clipped)

    def _stop(self, j: int, dist: float, pred: float, target: float, th: float, reason: str) -> ControlStep:
        self.stats.infeasible += 1
        key = reason.split(":")[0]
        self.stats.by_reason[key] = self.stats.by_reason.get(key, 0) + 1
        return ControlStep(0.0, 0.0, np.zeros(2), j, False, reason, dist, pred, target, th, False)
