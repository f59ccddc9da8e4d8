"""Offline design of the RGB-RHC (Section V): bounds, the SDP (35), the controllable sets.

Everything here is computed once per parameter set and cached by a hash of the parameters.
See ``docs/controller.md`` for the derivations; the short version:

* virtual point (19) ``z = p + b (cos theta, sin theta)`` obeys ``z' = q - d_z`` with
  ``q = J(theta) u`` (25);
* ``r_d = sqrt((eps_v v_max)^2 + (b eps_w w_max)^2)`` is the exact bound of D_z (29) (the
  paper's (30) is smaller, so not an outer bound; see NOTES.md);
* ``r_e`` bounds, per unit time, the gap between the exact arc motion of z over one held
  sample and the forward-Euler model ``z+ = z + T_s q`` the sets are built on; the sets
  are shrunk by ``T_s r_w`` with ``r_w = r_d + r_e``;
* ``r_q = min(v_max, b w_max)`` is the largest disk inside every U(theta) (the paper's (32)
  is the rhombus' inscribed radius, valid but smaller);
* (35) is solved with Clarabel per theta; the terminal disk is the largest of the inner
  disk of the ellipsoid, ``sqrt(lambda_min(Q*))``, and the smallest disk that is robustly
  invariant under ``K`` with the disturbance, ``T_s r_w / (1 - ||I + T_s K||)``;
* ``r_j = r_{j-1} + T_s (r_q - r_w)`` (39) until every ``p(R, theta)`` is inside.

The only file access is :class:`DirectoryDesignCache`, a thin wrapper.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from fleet.config import FleetConfig, smallest_safe_inflation_m
from fleet.errors import ConfigError, DesignError

Float = NDArray[np.float64]

#: Bump when the design's mathematics or serialisation changes: it is part of the cache key.
DESIGN_VERSION = "rgbrhc-design-3"
#: (35b) asks Q > 0; Clarabel handles closed cones, so Q >= this * I.
_Q_FLOOR = 1e-9


# --------------------------------------------------------------------------- geometry


def virtual_point(x: ArrayLike, y: ArrayLike, theta: ArrayLike, b: float) -> Float:
    """The virtual point (19) ``p + b (cos theta, sin theta)`` in metres, shape ``(..., 2)``."""
    theta = np.asarray(theta, dtype=float)
    return np.stack(
        [np.asarray(x, dtype=float) + b * np.cos(theta), np.asarray(y, dtype=float) + b * np.sin(theta)], axis=-1
    )


def jacobian(theta: float, b: float) -> Float:
    """J(theta) of (21): maps (v [m/s], w [rad/s]) to the virtual point's velocity [m/s]."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -b * s], [s, b * c]])


def jacobian_inv(theta: float, b: float) -> Float:
    """J^-1(theta) of (26): maps a virtual-point velocity q [m/s] to (v [m/s], w [rad/s])."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s / b, c / b]])


def input_matrix(v_max: float, w_max: float) -> Float:
    """H_u of (5), all four rows: ``H_u u <= 1`` is ``|v| <= v_max, |w| <= w_max``."""
    return np.array([[-1.0 / v_max, 0.0], [1.0 / v_max, 0.0], [0.0, 1.0 / w_max], [0.0, -1.0 / w_max]])


def input_matrix_q(theta: float, b: float, v_max: float, w_max: float) -> Float:
    """H(theta) = H_u J^-1(theta) of (31): the four rows of U(theta) on q."""
    return input_matrix(v_max, w_max) @ jacobian_inv(theta, b)


def p_of(r: float, theta_rad: float) -> Float:
    """p(r, theta) of (33): the way-point step of length parameter r along a grid direction.

    Axis directions give length r, diagonals give ``(+-r, r)`` of length ``sqrt(2) r``;
    a direction off the 45-degree lattice falls back to ``r (cos, sin)`` scaled to the
    same square (the point of the square of half-side r in that direction).
    """
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    m = max(abs(c), abs(s))
    return np.array([r * c / m, r * s / m])


def disturbance_radius(eps_v: float, eps_w: float, v_max: float, w_max: float, b: float) -> float:
    """Exact bound r_d [m/s] of D_z (29): ``sqrt((eps_v v_max)^2 + (b eps_w w_max)^2)``."""
    return math.hypot(eps_v * v_max, b * eps_w * w_max)


def input_radius(v_max: float, w_max: float, b: float) -> float:
    """Radius r_q [m/s] of the largest disk inside every U(theta): ``min(v_max, b w_max)``."""
    return min(v_max, b * w_max)


def discretisation_radius(eps_v: float, eps_w: float, v_max: float, w_max: float, b: float, T_s: float) -> float:
    """Bound r_e [m/s] on ``|z(T_s) - z(0) - T_s J(theta_0) u~| / T_s`` over U x D.

    Over one held sample the virtual point moves by ``T_s R(theta_0) S(phi) c~`` with
    ``c~ = ((1 - d_v) v, b (1 - d_w) w)``, ``phi = (1 - d_w) w T_s`` and
    ``S(phi) = (e^{i phi} - 1) / (i phi)`` (the mean of the rotation over the arc), where
    forward Euler has ``T_s R(theta_0) c~``. So the gap per unit time is at most
    ``g(phi) |c~|`` with ``g(phi) = |S(phi) - 1|``, increasing in ``|phi|``; both factors peak at
    the corner ``(1 + eps_v) v_max, (1 + eps_w) w_max``.
    """
    v_t = (1.0 + eps_v) * v_max
    w_t = (1.0 + eps_w) * w_max
    phi = w_t * T_s
    s_phi = (np.exp(1j * phi) - 1.0) / (1j * phi) if phi > 0 else 1.0 + 0j
    return float(abs(s_phi - 1.0) * math.hypot(v_t, b * w_t))


# --------------------------------------------------------------------------- svec / SDP


def svec(m: ArrayLike) -> Float:
    """Clarabel's scaled svec of a symmetric matrix: the upper triangle stacked by columns,
    off-diagonal entries times sqrt(2) (so that ``svec(A) . svec(B) = trace(A B)``)."""
    m = np.asarray(m, dtype=float)
    n = m.shape[0]
    out = []
    for j in range(n):
        for i in range(j + 1):
            out.append(m[i, j] if i == j else math.sqrt(2.0) * m[i, j])
    return np.array(out)


def smat(v: ArrayLike, n: int) -> Float:
    """Inverse of :func:`svec`."""
    v = np.asarray(v, dtype=float)
    m = np.zeros((n, n))
    k = 0
    for j in range(n):
        for i in range(j + 1):
            if i == j:
                m[i, j] = v[k]
            else:
                m[i, j] = m[j, i] = v[k] / math.sqrt(2.0)
            k += 1
    return m


@dataclass
class LmiProblem:
    """``min c . x`` subject to LMIs ``M0 + sum_i x_i M_i >= 0``, built for Clarabel.

    Clarabel solves ``min q.x s.t. A x + s = b, s in K``; an LMI is ``s = svec(M(x))``,
    i.e. ``b = svec(M0)`` and column i of A is ``-svec(M_i)``.
    """

    n_vars: int
    blocks: list[tuple[Float, list[Float]]] = dataclasses.field(default_factory=list)

    def add_lmi(self, m0: ArrayLike, coeffs: Sequence[ArrayLike]) -> None:
        """Add ``m0 + sum_i x_i coeffs[i] >= 0`` (``coeffs`` has one matrix per variable)."""
        if len(coeffs) != self.n_vars:
            raise ValueError(f"expected {self.n_vars} coefficient matrices, got {len(coeffs)}")
        self.blocks.append((np.asarray(m0, dtype=float), [np.asarray(c, dtype=float) for c in coeffs]))

    def solve(self, c: ArrayLike, tol: float = 1e-10) -> tuple[Float, str]:
        """Solve; returns ``(x, status)``. Raises nothing: the caller judges the status."""
        import clarabel  # imported here so that importing this module stays cheap

        rows_a: list[Float] = []
        rows_b: list[Float] = []
        cones = []
        for m0, coeffs in self.blocks:
            n = m0.shape[0]
            rows_b.append(svec(m0))
            rows_a.append(np.stack([-svec(ci) for ci in coeffs], axis=1))
            cones.append(clarabel.PSDTriangleConeT(n))
        a = sp.csc_matrix(np.vstack(rows_a))
        b = np.concatenate(rows_b)
        p = sp.csc_matrix((self.n_vars, self.n_vars))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = tol
        settings.tol_gap_rel = tol
        settings.tol_feas = tol
        settings.max_iter = 200
        solver = clarabel.DefaultSolver(p, np.asarray(c, dtype=float), a, b, cones, settings)
        sol = solver.solve()
        return np.array(sol.x, dtype=float), str(sol.status)


# Variable layout of (35): x = [gamma, Q11, Q12, Q22, Y11, Y12, Y21, Y22]; with an
# isotropic Q = s I (the robust variant) x = [gamma, s, Y11, Y12, Y21, Y22].


def _unpack(x: Float, isotropic: bool) -> tuple[float, Float, Float]:
    if isotropic:
        return x[0], x[1] * np.eye(2), np.array([[x[2], x[3]], [x[4], x[5]]])
    return x[0], np.array([[x[1], x[2]], [x[2], x[3]]]), np.array([[x[4], x[5]], [x[6], x[7]]])


def _affine(builder: Any, n_vars: int) -> tuple[Float, list[Float]]:
    """Turn ``builder(x) -> matrix`` (affine in x) into ``(M0, [M_i])`` by evaluation."""
    m0 = np.asarray(builder(np.zeros(n_vars)), dtype=float)
    coeffs = [np.asarray(builder(np.eye(n_vars)[i]), dtype=float) - m0 for i in range(n_vars)]
    return m0, coeffs


def sdp_lmis(
    gamma: Any, q: Any, y: Any, theta_rad: float, r_d: float, r_q: float, T_s: float, sw: float, uw: float,
    robust: tuple[float, float] | None = None,
) -> dict[str, Float]:
    """The matrices of (35b) to (35e) (and (35f) when ``robust = (lam, T_s r_w)``), each ``>= 0``.

    (35f) is the disturbance term the paper leaves out: the ellipsoid E(Q) is robustly
    invariant under ``z+ = (I + T_s K) z + T_s d``, ``|d| <= r_w``, if
    ``E(A_K Q A_K^T) (+) B(T_s r_w)`` fits in E(Q); the Minkowski sum is inside
    ``E(A_K Q A_K^T / lam + (T_s r_w)^2 I / (1 - lam))`` for any lam in (0, 1), which by a
    Schur complement is ``[[Q - c I, (AQ + BY)], [(AQ + BY)^T, lam Q]] >= 0`` with
    ``c = (T_s r_w)^2 / (1 - lam)``. For Q = r^2 I and the best lam this is exactly
    ``||A_K|| r + T_s r_w <= r``, the disk's own invariance condition.
    """
    pv = p_of(r_d, theta_rad)
    z2 = np.zeros((2, 2))
    i2 = np.eye(2)
    aqby = q + T_s * y
    out = {
        "35b": q - _Q_FLOOR * i2,
        "35c": np.block([[np.ones((1, 1)), pv[None, :]], [pv[:, None], q]]),
        "35d": np.block(
            [
                [q, aqby.T, math.sqrt(sw) * q, math.sqrt(uw) * y.T],
                [aqby, q, z2, z2],
                [math.sqrt(sw) * q, z2, gamma * i2, z2],
                [math.sqrt(uw) * y, z2, z2, gamma * i2],
            ]
        ),
        "35e": np.block([[r_q**2 * i2, y], [y.T, q]]),
    }
    if robust is not None:
        lam, dist = robust
        c = dist**2 / (1.0 - lam)
        out["35f"] = np.block([[q - c * i2, aqby], [aqby.T, lam * q]])
    return out


def solve_terminal_sdp(
    theta_rad: float,
    r_d: float,
    r_q: float,
    T_s: float,
    state_weight: float,
    input_weight: float,
    robust: tuple[float, float] | None = None,
) -> tuple[Float, Float, float]:
    """The SDP (35) for one direction: returns ``(Q*, Y*, gamma*)``.

    A = I, B = T_s I, Q_q = state_weight I, Q_z = input_weight I; (35c) makes the ellipsoid
    contain ``p(r_d, theta)``; (35d) is the LQ-cost/Lyapunov LMI; (35e) bounds ``|K z| <= r_q``
    on the ellipsoid. With ``robust = (lam, T_s r_w)`` Q is restricted to ``s I`` (the sets
    are disks) and (35f) of :func:`sdp_lmis` is added.
    """
    isotropic = robust is not None
    n_vars = 6 if isotropic else 8

    def builder(name: str) -> Any:
        def f(x: Float) -> Float:
            g, q, y = _unpack(x, isotropic)
            return sdp_lmis(g, q, y, theta_rad, r_d, r_q, T_s, state_weight, input_weight, robust)[name]

        return f

    prob = LmiProblem(n_vars)
    for name in ("35b", "35c", "35d", "35e") + (("35f",) if isotropic else ()):
        prob.add_lmi(*_affine(builder(name), n_vars))
    x, status = prob.solve(np.eye(n_vars)[0])
    if status not in ("Solved", "AlmostSolved"):
        raise DesignError(
            f"the SDP (35) for theta = {math.degrees(theta_rad):g} deg returned {status}",
            field="controller.thetas_deg",
        )
    g, q, y = _unpack(x, isotropic)
    return q, y, float(g)


def solve_robust_sdp(
    theta_rad: float, r_d: float, r_q: float, T_s: float, r_w: float, state_weight: float, input_weight: float
) -> tuple[Float, Float, float, float]:
    """(35) with (35f), Q = s I, minimised over lam too: returns ``(Q*, Y*, gamma*, lam*)``.

    For fixed lam the problem is an SDP; gamma*(lam) is searched on a grid and refined by
    golden section. Raises DesignError when no lam is feasible.
    """

    def value(lam: float) -> float:
        try:
            return solve_terminal_sdp(theta_rad, r_d, r_q, T_s, state_weight, input_weight, (lam, T_s * r_w))[2]
        except DesignError:
            return math.inf

    grid = np.linspace(0.05, 0.95, 19)
    vals = [value(float(l)) for l in grid]
    i = int(np.argmin(vals))
    if not math.isfinite(vals[i]):
        raise DesignError(
            f"no terminal disk of theta = {math.degrees(theta_rad):g} deg is robustly invariant with an admissible K "
            f"(r_q = {r_q:.4f} m/s, r_d + r_e = {r_w:.4f} m/s)",
            field="controller.b_m",
        )
    lo, hi = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
    phi = (math.sqrt(5.0) - 1.0) / 2.0
    a, bb = hi - phi * (hi - lo), lo + phi * (hi - lo)
    fa, fb = value(a), value(bb)
    for _ in range(12):
        if fa <= fb:
            hi, bb, fb = bb, a, fa
            a = hi - phi * (hi - lo)
            fa = value(a)
        else:
            lo, a, fa = a, bb, fb
            bb = lo + phi * (hi - lo)
            fb = value(bb)
    cands = [(vals[i], float(grid[i])), (fa, a), (fb, bb)]
    _, lam = min(cands)
    q, y, g = solve_terminal_sdp(theta_rad, r_d, r_q, T_s, state_weight, input_weight, (lam, T_s * r_w))
    return q, y, g, lam


# --------------------------------------------------------------------------- the design


@dataclass(frozen=True)
class ThetaSets:
    """The sets of one direction theta of Theta."""

    theta_deg: float
    #: K_theta = Y* Q*^-1 (36), 1/s.
    K: tuple[tuple[float, float], tuple[float, float]]
    #: Q* of (35), m^2.
    Q: tuple[tuple[float, float], tuple[float, float]]
    gamma: float
    #: "paper": (35) as written; "robust": (35) with Q = s I and the disturbance LMI (35f).
    method: str
    #: The S-procedure multiplier of (35f) (NaN for "paper").
    lam: float
    #: sqrt(lambda_min) of (35) as written and the disk radius its K would need, m.
    paper_radius: float
    paper_invariant_radius: float
    #: sqrt(lambda_min(Q*)): the inner disk of the ellipsoid (notes on (37)), m.
    sdp_radius: float
    #: Smallest disk radius robustly invariant under K with the disturbance, m.
    invariant_radius: float
    #: ||I + T_s K||_2: the contraction of a disk under K per sample.
    contraction: float
    #: r_0 = sdp_radius (>= invariant_radius by construction), m.
    terminal_radius: float
    #: r_0 .. r_jn (39), m.
    radii: tuple[float, ...]
    j_n: int

    @property
    def K_array(self) -> Float:
        return np.array(self.K, dtype=float)

    @property
    def Q_array(self) -> Float:
        return np.array(self.Q, dtype=float)


@dataclass(frozen=True)
class Safety:
    """The safety inequality ``tube + b + footprint + sqrt(2)/2 R <= R_F`` with its numbers (m)."""

    #: Largest distance of the virtual point from its current way-point: max of the
    #: largest set radius and the start term (b + half cell diagonal). The start term holds
    #: for a first path, which starts in the robot's own cell; a replan starts exactly at the
    #: way-point tracked until then (robot_agent.brain), so it adds nothing (docs/controller.md).
    tube_m: float
    tube_sets_m: float
    tube_start_m: float
    b_m: float
    footprint_m: float
    cell_half_diagonal_m: float
    inflation_radius_m: float
    margin_m: float
    ok: bool
    #: Bound on ||p - goal|| once settled at the last way-point: b + T_s r_w.
    ultimate_bound_m: float
    #: The paper's C of (10): sqrt(2) R.
    goal_tolerance_m: float

    @property
    def arrival_bound_m(self) -> float:
        """Bound on ||p - zone|| when the robot counts itself arrived: C from the path's last
        way-point (its cell's centre) plus half a cell diagonal to the zone itself; the
        default of ``tasks.arrival_tolerance_m``."""
        return self.goal_tolerance_m + self.cell_half_diagonal_m


@dataclass(frozen=True)
class Design:
    """The offline design. Velocities in m/s, lengths in m, times in s."""

    r_d: float
    r_e: float
    r_w: float
    r_q: float
    b: float
    T_s: float
    v_max: float
    w_max: float
    eps_v: float
    eps_w: float
    resolution_m: float
    sets: tuple[ThetaSets, ...]
    safety: Safety
    key: str

    @property
    def thetas_rad(self) -> Float:
        return np.radians([s.theta_deg for s in self.sets])

    def r_w_at(self, speed_factor: float) -> float:
        """r_d + r_e [m/s] when U is scaled by ``speed_factor``: both bounds shrink with the
        inputs (r_d linearly, r_e about quadratically)."""
        if speed_factor == 1.0:
            return self.r_w
        vm, wm = speed_factor * self.v_max, speed_factor * self.w_max
        return disturbance_radius(self.eps_v, self.eps_w, vm, wm, self.b) + discretisation_radius(
            self.eps_v, self.eps_w, vm, wm, self.b, self.T_s
        )

    @property
    def growth_m(self) -> float:
        """Radius gained per set, ``T_s (r_q - r_w)`` (39)."""
        return self.T_s * (self.r_q - self.r_w)

    @property
    def max_radius(self) -> float:
        """The largest set radius over every theta: r_jn."""
        return max(s.radii[-1] for s in self.sets)

    def extended_radii(self, theta_deg: float) -> tuple[float, ...]:
        """r_0 .. r_jn of ``theta_deg`` continued by (39) while the radius stays within the
        safety tube ``safety.tube_m``.

        The sets beyond j_n are one-step robust controllable sets like the others; the tube
        already allows ``tube_m`` (the start term ``b + sqrt(2)/2 R`` is larger than r_jn
        at the defaults), so using them costs no safety and gives the local planner room to
        look ahead, which diagonal runs need (``sqrt(2) R`` is close to r_jn).
        """
        sets = next(s for s in self.sets if s.theta_deg == theta_deg)
        radii = list(sets.radii)
        while self.growth_m > 0 and radii[-1] + self.growth_m <= self.safety.tube_m + 1e-12:
            radii.append(radii[-1] + self.growth_m)
        return tuple(radii)

    def nearest_set(self, theta_rad: float) -> ThetaSets:
        """The sets of the direction of Theta nearest to ``theta_rad`` modulo pi."""
        best = None
        best_d = math.inf
        for s in self.sets:
            d = abs((theta_rad - math.radians(s.theta_deg) + math.pi / 2) % math.pi - math.pi / 2)
            if d < best_d - 1e-12:
                best, best_d = s, d
        assert best is not None
        return best


def design_params(cfg: FleetConfig) -> dict[str, Any]:
    """Every parameter the design depends on (the cache key is the hash of this)."""
    c = cfg.controller
    return {
        "version": DESIGN_VERSION,
        "v_max_mps": cfg.robot.v_max_mps,
        "w_max_radps": cfg.robot.w_max_radps,
        "footprint_radius_m": cfg.robot.footprint_radius_m,
        "eps_v": cfg.disturbance.eps_v,
        "eps_w": cfg.disturbance.eps_w,
        "resolution_m": cfg.grid.resolution_m,
        "inflation_radius_m": cfg.grid.inflation_radius_m,
        "sample_time_s": c.sample_time_s,
        "b_m": c.b_m,
        "state_weight": c.state_weight,
        "input_weight": c.input_weight,
        "max_sets": c.max_sets,
        "thetas_deg": [float(t) for t in c.thetas_deg],
    }


def design_key(cfg: FleetConfig) -> str:
    """sha256 of the canonical JSON of :func:`design_params`."""
    text = json.dumps(design_params(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


class DesignCache(Protocol):
    """Where designs are kept between runs, keyed by :func:`design_key`."""

    def get(self, key: str) -> bytes | None: ...

    def put(self, key: str, data: bytes) -> None: ...


class MemoryDesignCache:
    """A dict-backed :class:`DesignCache`."""

    def __init__(self) -> None:
        self._data: dict[str, bytes] = {}

    def get(self, key: str) -> bytes | None:
        return self._data.get(key)

    def put(self, key: str, data: bytes) -> None:
        self._data[key] = bytes(data)


class DirectoryDesignCache:
    """A :class:`DesignCache` of one file per key in ``directory`` (the only file access here).

    Writes go to a temporary file first and are renamed into place, so a reader never
    sees half a design.
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)

    def _path(self, key: str) -> Path:
        return self.directory / f"design-{key}.json"

    def get(self, key: str) -> bytes | None:
        try:
            return self._path(key).read_bytes()
        except OSError:
            return None

    def put(self, key: str, data: bytes) -> None:
        """Store ``data``; a folder that cannot be written (a read-only home, a full disk) only
        costs the next run the design again, so it is not an error."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".design-", suffix=".tmp")
        except OSError:
            return
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.replace(tmp, self._path(key))
        except OSError:
            Path(tmp).unlink(missing_ok=True)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def design_controller(cfg: FleetConfig, cache: DesignCache | None = None) -> Design:
    """The offline design of Section V for ``cfg``, from ``cache`` when it holds it.

    Raises:
        DesignError: the SDP fails, the terminal disk is not invariant or not admissible,
            or the sets cannot reach ``p(R, theta)`` within ``controller.max_sets``.
    """
    key = design_key(cfg)
    if cache is not None:
        blob = cache.get(key)
        if blob is not None:
            try:
                design = design_from_bytes(blob)
            except (ValueError, KeyError, TypeError):
                design = None  # a stale or damaged entry is recomputed, not fatal
            if design is not None and design.key == key:
                return design
    design = _compute(cfg, key)
    if cache is not None:
        cache.put(key, design_to_bytes(design))
    return design


def _compute(cfg: FleetConfig, key: str) -> Design:
    v_max, w_max = cfg.robot.v_max_mps, cfg.robot.w_max_radps
    eps_v, eps_w = cfg.disturbance.eps_v, cfg.disturbance.eps_w
    c = cfg.controller
    b, T_s, R = c.b_m, c.sample_time_s, cfg.grid.resolution_m
    r_d = disturbance_radius(eps_v, eps_w, v_max, w_max, b)
    r_e = discretisation_radius(eps_v, eps_w, v_max, w_max, b, T_s)
    r_w = r_d + r_e
    r_q = input_radius(v_max, w_max, b)
    if r_q <= r_w:
        raise DesignError(
            f"the sets cannot grow: r_q = {r_q:.4f} m/s <= r_d + r_e = {r_d:.4f} + {r_e:.4f} m/s "
            "(raise controller.b_m, lower controller.sample_time_s or the disturbance bounds)",
            field="controller.b_m",
        )
    growth = T_s * (r_q - r_w)
    thetas = [math.radians(t) for t in c.thetas_deg]
    # Every p(R, theta) must lie in chi^{j_n} (Proposition 2), whatever the next direction.
    reach = max(float(np.linalg.norm(p_of(R, t))) for t in thetas)
    sets = []
    for th_deg, th in zip(c.thetas_deg, thetas):
        sets.append(_theta_sets(float(th_deg), th, r_d, r_w, r_q, T_s, c.state_weight, c.input_weight, reach, growth,
                                c.max_sets))
    tube_sets = max(s.radii[-1] for s in sets)
    half_diag = math.sqrt(2.0) / 2.0 * R
    tube_start = b + half_diag
    tube = max(tube_sets, tube_start)
    r_f = cfg.grid.inflation_radius_m
    foot = cfg.robot.footprint_radius_m
    margin = r_f - (tube + b + foot + half_diag)
    safety = Safety(
        tube_m=tube,
        tube_sets_m=tube_sets,
        tube_start_m=tube_start,
        b_m=b,
        footprint_m=foot,
        cell_half_diagonal_m=half_diag,
        inflation_radius_m=r_f,
        margin_m=margin,
        ok=margin >= 0.0,
        ultimate_bound_m=b + T_s * r_w,
        goal_tolerance_m=math.sqrt(2.0) * R,
    )
    return Design(
        r_d=r_d,
        r_e=r_e,
        r_w=r_w,
        r_q=r_q,
        b=b,
        T_s=T_s,
        v_max=v_max,
        w_max=w_max,
        eps_v=eps_v,
        eps_w=eps_w,
        resolution_m=R,
        sets=tuple(sets),
        safety=safety,
        key=key,
    )


def _disk_terms(q: Float, k: Float, T_s: float, r_w: float) -> tuple[float, float, float, float]:
    """``(inner disk radius, contraction ||I + T_s K||, invariant radius, ||K||)`` of a solution.

    A disk of radius r maps under ``z+ = (I + T_s K) z + T_s d`` into one of radius
    ``||I + T_s K|| r + T_s r_w`` and that bound is attained (the worst z and the worst d
    align), so the disk is robustly invariant iff ``r >= T_s r_w / (1 - ||I + T_s K||)``.
    """
    inner = math.sqrt(max(float(np.linalg.eigvalsh(q).min()), 0.0))
    contraction = float(np.linalg.norm(np.eye(2) + T_s * k, 2))
    inv = T_s * r_w / (1.0 - contraction) if contraction < 1.0 else math.inf
    return inner, contraction, inv, float(np.linalg.norm(k, 2))


def _theta_sets(
    th_deg: float,
    th: float,
    r_d: float,
    r_w: float,
    r_q: float,
    T_s: float,
    sw: float,
    uw: float,
    reach: float,
    growth: float,
    max_sets: int,
) -> ThetaSets:
    """Terminal disk and radii of one direction: (35) as written if its inner disk is
    robustly invariant and admissible under its K, else the robust variant with (35f)."""
    q, y, gamma = solve_terminal_sdp(th, r_d, r_q, T_s, sw, uw)
    k = y @ np.linalg.inv(q)
    inner, contraction, inv, k_norm = _disk_terms(q, k, T_s, r_w)
    paper_inner, paper_inv = inner, inv
    method, lam = "paper", math.nan
    slack = 1e-9
    if not (inner >= inv * (1.0 - slack) and k_norm * inner <= r_q * (1.0 + slack)):
        method = "robust"
        q, y, gamma, lam = solve_robust_sdp(th, r_d, r_q, T_s, r_w, sw, uw)
        k = y @ np.linalg.inv(q)
        inner, contraction, inv, k_norm = _disk_terms(q, k, T_s, r_w)
        if inner < inv * (1.0 - 1e-6) or k_norm * inner > r_q * (1.0 + 1e-6):
            raise DesignError(
                f"the robust SDP of theta = {th_deg:g} deg gave a disk of {inner:.5f} m that needs {inv:.5f} m "
                f"for invariance and |K z| up to {k_norm * inner:.5f} m/s (r_q = {r_q:.5f})",
                field="controller.input_weight",
            )
    r0 = inner
    radii = [r0]
    while radii[-1] < reach:
        if len(radii) > max_sets:
            raise DesignError(
                f"the sets of theta = {th_deg:g} deg reach {radii[-1]:.4f} m after {max_sets} sets, "
                f"short of |p(R, theta)| = {reach:.4f} m",
                field="controller.max_sets",
            )
        radii.append(radii[-1] + growth)
    return ThetaSets(
        theta_deg=th_deg,
        K=_tup(k),
        Q=_tup(q),
        gamma=gamma,
        method=method,
        lam=lam,
        paper_radius=paper_inner,
        paper_invariant_radius=paper_inv,
        sdp_radius=inner,
        invariant_radius=inv,
        contraction=contraction,
        terminal_radius=r0,
        radii=tuple(radii),
        j_n=len(radii) - 1,
    )


def _tup(m: Float) -> tuple[tuple[float, float], tuple[float, float]]:
    return ((float(m[0, 0]), float(m[0, 1])), (float(m[1, 0]), float(m[1, 1])))


def settle_inflation(design: Design, cfg: FleetConfig) -> FleetConfig:
    """``cfg`` with an ``"auto"`` inflation raised to what the design's tube needs, when the
    start term alone (what :class:`fleet.config.FleetConfig` can know) falls short. A value
    given by hand is left for :func:`check_safety` to judge."""
    if "grid.inflation_radius_m" not in cfg.auto:
        return cfg
    s = design.safety
    need = smallest_safe_inflation_m(s.tube_m, s.b_m, cfg.robot.footprint_radius_m, design.resolution_m)
    if need <= cfg.grid.inflation_radius_m:
        return cfg
    out = dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, inflation_radius_m=need))
    object.__setattr__(out, "auto", cfg.auto)
    return out


def check_safety(design: Design, cfg: FleetConfig, source: str = "<config>") -> None:
    """Raise ConfigError naming ``grid.inflation_radius_m`` when the safety inequality fails.

    The inequality's tube assumes what the robot's brain guarantees: a first path starts in
    the robot's own cell, and every replanned path starts exactly at the way-point tracked
    until then (not at its cell's centre), so no replan adds an offset to the tube.
    """
    s = design.safety
    r_f = cfg.grid.inflation_radius_m
    need = s.tube_m + s.b_m + cfg.robot.footprint_radius_m + s.cell_half_diagonal_m
    if need > r_f:
        raise ConfigError(
            f"must be at least tube {s.tube_m:.4f} + b {s.b_m:.4f} + footprint {cfg.robot.footprint_radius_m:.4f} "
            f"+ half cell diagonal {s.cell_half_diagonal_m:.4f} = {need:.4f} m, got {r_f:.4f} m",
            file=source,
            field="grid.inflation_radius_m",
        )


# --------------------------------------------------------------------------- output


def design_to_dict(design: Design) -> dict[str, Any]:
    """The JSON shape of ``fleet design --json``."""
    s = design.safety
    return {
        "r_d": design.r_d,
        "r_q": design.r_q,
        "b": design.b,
        "T_s": design.T_s,
        "sets": [
            {
                "theta_deg": t.theta_deg,
                "K": [list(row) for row in t.K],
                "terminal_radius": t.terminal_radius,
                "radii": list(t.radii),
                "j_n": t.j_n,
            }
            for t in design.sets
        ],
        "safety": {
            "tube_m": s.tube_m,
            "b_m": s.b_m,
            "footprint_m": s.footprint_m,
            "inflation_radius_m": s.inflation_radius_m,
            "margin_m": s.margin_m,
            "ok": s.ok,
            "arrival_bound_m": s.arrival_bound_m,
        },
    }


def design_table(design: Design) -> str:
    """A readable, fixed-width summary of the design."""
    s = design.safety
    lines = [
        f"T_s = {design.T_s:g} s   b = {design.b:g} m   v_max = {design.v_max:g} m/s   w_max = {design.w_max:g} rad/s",
        f"r_d = {design.r_d:.5f} m/s (disturbance)   r_e = {design.r_e:.5f} m/s (discretisation)   "
        f"r_q = {design.r_q:.5f} m/s (input)",
        f"set growth T_s (r_q - r_d - r_e) = {design.growth_m * 1000:.3f} mm per step",
        "",
        f"{'theta':>6} {'method':>7} {'K':>30} {'r_sdp':>8} {'r_inv':>8} {'r_0':>8} {'r_jn':>8} {'j_n':>4} {'r_top':>8}",
    ]
    for t in design.sets:
        k = t.K_array
        ks = f"[{k[0, 0]:+.3f} {k[0, 1]:+.3f}; {k[1, 0]:+.3f} {k[1, 1]:+.3f}]"
        lines.append(
            f"{t.theta_deg:6.1f} {t.method:>7} {ks:>30} {t.sdp_radius:8.4f} {t.invariant_radius:8.4f} "
            f"{t.terminal_radius:8.4f} {t.radii[-1]:8.4f} {t.j_n:4d} {design.extended_radii(t.theta_deg)[-1]:8.4f}"
        )
    lines += [
        "(r_sdp: inner disk of Q*; r_inv: smallest disk invariant under K; r_top: sets continued within the tube)",
        "",
        "safety: tube + b + footprint + half cell diagonal <= R_F",
        f"  {s.tube_m:.4f} + {s.b_m:.4f} + {s.footprint_m:.4f} + {s.cell_half_diagonal_m:.4f} = "
        f"{s.tube_m + s.b_m + s.footprint_m + s.cell_half_diagonal_m:.4f} m <= {s.inflation_radius_m:.4f} m : "
        f"{'ok' if s.ok else 'VIOLATED'} (margin {s.margin_m:+.4f} m)",
        f"  tube = max(sets {s.tube_sets_m:.4f}, start {s.tube_start_m:.4f}) m; "
        f"settled |p - goal| <= {s.ultimate_bound_m:.4f} m (C = sqrt(2) R = {s.goal_tolerance_m:.4f} m)",
        f"  arrival bound |p - zone| <= C + sqrt(2)/2 R = {s.arrival_bound_m:.4f} m "
        "(the default of tasks.arrival_tolerance_m)",
    ]
    return "\n".join(lines)


def design_to_bytes(design: Design) -> bytes:
    """Full serialisation (every field) as UTF-8 JSON."""
    return json.dumps(dataclasses.asdict(design), sort_keys=True).encode()


def design_from_bytes(data: bytes) -> Design:
    """Inverse of :func:`design_to_bytes`."""
    raw = json.loads(data.decode())
    sets = tuple(
        ThetaSets(
            theta_deg=float(t["theta_deg"]),
            K=_tup(np.array(t["K"], dtype=float)),
            Q=_tup(np.array(t["Q"], dtype=float)),
            gamma=float(t["gamma"]),
            method=str(t["method"]),
            lam=float(t["lam"]),
            paper_radius=float(t["paper_radius"]),
            paper_invariant_radius=float(t["paper_invariant_radius"]),
            sdp_radius=float(t["sdp_radius"]),
            invariant_radius=float(t["invariant_radius"]),
            contraction=float(t["contraction"]),
            terminal_radius=float(t["terminal_radius"]),
            radii=tuple(float(r) for r in t["radii"]),
            j_n=int(t["j_n"]),
        )
        for t in raw["sets"]
    )
    safety = Safety(**raw["safety"])
    fields = {k: raw[k] for k in ("r_d", "r_e", "r_w", "r_q", "b", "T_s", "v_max", "w_max", "eps_v", "eps_w", "resolution_m")}
    return Design(sets=sets, safety=safety, key=str(raw["key"]), **{k: float(v) for k, v in fields.items()})
