"""Ground-truth actors of the simulated world: walkers, boxes and disks.

A route, boxes and disks are pure functions of simulated time (seconds), so a world
replayed with the same scenario sees them at the same instants whatever its step size. A
walker who sees robots (:func:`choose_steer`, the world's ``world.walkers_avoid_robots``)
also depends on where the robots are: a pure function of its arguments, no randomness.

A walker walks its polyline ``route`` from the first point to the last, turns round and
walks back, for ever (ping-pong), at a constant ``speed`` (m/s). Its clock starts when it
appears: at ``appear_s`` (or at t = 0 if it has no appear time) it stands on ``route[0]``.
Boxes and disks stand still; every obstacle exists from ``appear_s`` to ``vanish_s``
(see :meth:`fleet.scenario.ObstacleSpec.present_at`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from collections.abc import Sequence

import numpy as np

from fleet.scenario import ObstacleSpec


@dataclass(frozen=True)
class Polyline:
    """A route with its cumulative arc lengths (m); zero-length segments are dropped."""

    points: tuple[tuple[float, float], ...]
    #: cumulative[i] is the arc length (m) from points[0] to points[i].
    cumulative: tuple[float, ...]

    @staticmethod
    def from_route(route: Sequence[Sequence[float]]) -> Polyline:
        if len(route) == 0:
            raise ValueError("a route needs at least one point")
        pts: list[tuple[float, float]] = [(float(route[0][0]), float(route[0][1]))]
        cum = [0.0]
        for p in route[1:]:
            q = (float(p[0]), float(p[1]))
            seg = math.hypot(q[0] - pts[-1][0], q[1] - pts[-1][1])
            # A repeated point would make a segment with no direction to move along.
            if seg > 0.0:
                pts.append(q)
                cum.append(cum[-1] + seg)
        return Polyline(points=tuple(pts), cumulative=tuple(cum))

    @property
    def length_m(self) -> float:
        return self.cumulative[-1]

    def at_arc_length(self, s_m: float) -> tuple[float, float, float, float]:
        """Point at arc length ``s_m`` (clamped to [0, length]) and the unit tangent there.

        At a vertex the tangent is that of the segment that starts there (the last
        segment's at the end point). Returns ``(x, y, ux, uy)``; a one-point route has
        tangent (0, 0).
        """
        if len(self.points) == 1:
            return self.points[0][0], self.points[0][1], 0.0, 0.0
        s = min(max(s_m, 0.0), self.length_m)
        i = bisect.bisect_right(self.cumulative, s) - 1
        i = min(max(i, 0), len(self.points) - 2)
        (x0, y0), (x1, y1) = self.points[i], self.points[i + 1]
        seg = self.cumulative[i + 1] - self.cumulative[i]
        ux, uy = (x1 - x0) / seg, (y1 - y0) / seg
        a = s - self.cumulative[i]
        return x0 + a * ux, y0 + a * uy, ux, uy

    def ping_pong(self, speed_mps: float, t_s: float) -> tuple[float, float, float, float]:
        """Position (m) and velocity (m/s) at local time ``t_s`` of a walk back and forth."""
        length = self.length_m
        if length <= 0.0 or speed_mps <= 0.0:
            x, y = self.points[0]
            return x, y, 0.0, 0.0
        s = math.fmod(speed_mps * max(t_s, 0.0), 2.0 * length)
        if s <= length:
            x, y, ux, uy = self.at_arc_length(s)
            return x, y, speed_mps * ux, speed_mps * uy
        # On the way back: mirror the arc length and reverse the tangent of the segment
        # being walked (the one that ends at the mirrored point when walking backwards).
        back = 2.0 * length - s
        x, y, _, _ = self.at_arc_length(back)
        i = bisect.bisect_left(self.cumulative, back) - 1
        i = min(max(i, 0), len(self.points) - 2)
        (x0, y0), (x1, y1) = self.points[i], self.points[i + 1]
        seg = self.cumulative[i + 1] - self.cumulative[i]
        return x, y, -speed_mps * (x1 - x0) / seg, -speed_mps * (y1 - y0) / seg


def walker_position(route: Sequence[Sequence[float]], speed: float, t_s: float) -> tuple[float, float, float, float]:
    """A walker's ``(x, y, vx, vy)`` (m, m/s) at local time ``t_s`` (s since it started).

    It starts on ``route[0]``, walks the polyline to its end at ``speed`` (m/s), walks it
    back, and repeats. Before its start (``t_s < 0``) it stands on ``route[0]``.
    """
    return Polyline.from_route(route).ping_pong(speed, t_s)


def walker_local_time(spec: ObstacleSpec, t_s: float) -> float:
    """Seconds the walker has walked at world time ``t_s``: its clock starts at ``appear_s``."""
    return t_s - (spec.appear_s or 0.0)


def obstacle_present(spec: ObstacleSpec, t_s: float) -> bool:
    """Whether the obstacle exists at world time ``t_s`` (s): appear_s <= t < vanish_s."""
    return spec.present_at(t_s)


# ------------------------------------------------------------------ walkers who see robots


@dataclass(frozen=True)
class Avoidance:
    """How a walker who sees robots gets round them: a sampled velocity-obstacle choice.

    Once per control period the walker picks, from a few candidates, a pace (a fraction of
    its route speed, in ``PACES``) and a side-step velocity (m/s, perpendicular to its route,
    or straight back towards the route), the one of least cost: a predicted approach closer
    than ``margin_m`` beyond touching within ``horizon_s`` (constant velocities, robots as
    disks) costs most, then slowing down, then being off the route. People side-step
    rather than stop; a walker waits only where it cannot side-step (a wall, another robot),
    and turns round after waiting ``patience_s``.
    """

    #: How far ahead (s) the walker predicts approaches.
    horizon_s: float = 3.0
    #: Gap (m) the walker keeps between its disk and a robot's.
    margin_m: float = 0.2
    #: The fastest side-step, as a fraction of the walker's route speed.
    side_speed_ratio: float = 0.6
    #: The farthest (m) it strays from its route.
    max_offset_m: float = 1.5
    #: A walker that has waited this long (s) turns round.
    patience_s: float = 8.0
    #: Gap (m) below which a walker does not take a sub-step that closes in on a robot.
    hard_gap_m: float = 0.01


#: The paces (fractions of the route speed) a walker chooses from, fastest first.
PACES = (1.0, 0.6, 0.3, 0.0)

# Costs: a predicted approach (per unit of the clearance missed), slowing (per unit of
# pace), straying (per m off the route at the period's end), side-stepping (per unit of the
# side speed ratio), and changing sides.
_W_CONFLICT = 20.0
_W_SLOW = 1.0
_W_OFFSET = 1.0
_W_SIDE = 0.01
_W_SWITCH = 0.05


@dataclass(frozen=True)
class WallClearance:
    """Distance (m) from a point to the nearest solid cell (a cell's centre, less half a diagonal).

    ``yaw_rad`` turns the raster about ``origin_xy_m``, as a rotated map's cells are.
    """

    distance_m: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]
    yaw_rad: float = 0.0

    @staticmethod
    def from_solid(solid: np.ndarray, resolution_m: float, origin_xy_m: tuple[float, float],
                   yaw_rad: float = 0.0) -> WallClearance:
        from scipy.ndimage import distance_transform_edt

        solid = np.asarray(solid, dtype=bool)
        if solid.any():
            d = (distance_transform_edt(~solid) - math.sqrt(0.5)) * resolution_m
        else:
            d = np.full(solid.shape, np.inf)
        return WallClearance(distance_m=np.maximum(d, 0.0), resolution_m=float(resolution_m),
                             origin_xy_m=(float(origin_xy_m[0]), float(origin_xy_m[1])), yaw_rad=float(yaw_rad))

    def at(self, xy: np.ndarray) -> np.ndarray:
        """Clearance (m) at points (..., 2); 0 outside the raster."""
        xy = np.asarray(xy, dtype=np.float64)
        dx, dy = xy[..., 0] - self.origin_xy_m[0], xy[..., 1] - self.origin_xy_m[1]
        if self.yaw_rad != 0.0:
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            dx, dy = c * dx + s * dy, c * dy - s * dx
        gx = dx / self.resolution_m
        gy = dy / self.resolution_m
        rows, cols = self.distance_m.shape
        inside = (gx >= 0) & (gx < cols) & (gy >= 0) & (gy < rows)
        col = np.where(inside, gx, 0.0).astype(np.int64)
        row = np.where(inside, gy, 0.0).astype(np.int64)
        return np.where(inside, self.distance_m[row, col], 0.0)


@dataclass(frozen=True)
class Steer:
    """A walker's choice for one period: ``pace`` (fraction of route speed), side-step (m/s)."""

    pace: float
    side_vx: float
    side_vy: float

    @property
    def waits(self) -> bool:
        return self.pace == 0.0 and self.side_vx == 0.0 and self.side_vy == 0.0


def _route_conflicts(px: float, py: float, vx: float, vy: float, robots_xy: np.ndarray, robots_v: np.ndarray,
                     clear: float, horizon_s: float) -> bool:
    """Whether walking on at (vx, vy) (m/s) comes within ``clear`` (m) of a robot within the horizon (s)."""
    for (qx, qy), (wx, wy) in zip(robots_xy.tolist(), robots_v.tolist()):
        r0x, r0y = px - qx, py - qy
        rvx, rvy = vx - wx, vy - wy
        rv2 = rvx * rvx + rvy * rvy
        tau = min(max(-(r0x * rvx + r0y * rvy) / rv2, 0.0), horizon_s) if rv2 > 1e-12 else 0.0
        if math.hypot(r0x + rvx * tau, r0y + rvy * tau) < clear:
            return True
    return False


def choose_steer(pos: tuple[float, float], offset: tuple[float, float], route_v: tuple[float, float],
                 speed_mps: float, walker_radius_m: float, robots_xy: np.ndarray, robots_v: np.ndarray,
                 robot_radius_m: float, period_s: float, params: Avoidance, walls: WallClearance | None,
                 prev_side: float) -> Steer:
    """The walker's pace and side-step for the next ``period_s`` (s); see :class:`Avoidance`.

    ``pos`` (m) is where it is, ``offset`` (m) how far it stands off its route point,
    ``route_v`` (m/s) the route's velocity at full pace; ``robots_xy`` (n, 2) and ``robots_v``
    (n, 2) the robots' positions (m) and velocities (m/s); ``prev_side`` the sign of its last
    side-step (+1 to the left of its walking direction, -1 right, 0 none), kept unless a
    side is clearly better. A pure function of its arguments (no randomness): candidates are
    tried in a fixed order and the first of least cost wins.
    """
    px, py = pos
    ex, ey = offset
    ux, uy = route_v
    e_norm = math.hypot(ex, ey)
    u_norm = math.hypot(ux, uy)
    robots_xy = np.asarray(robots_xy, dtype=np.float64).reshape(-1, 2)
    robots_v = np.asarray(robots_v, dtype=np.float64).reshape(-1, 2)
    clear = walker_radius_m + robot_radius_m + params.margin_m
    if e_norm == 0.0 and not _route_conflicts(px, py, ux, uy, robots_xy, robots_v, clear, params.horizon_s):
        # On the route with nobody in the way: walking on at full pace costs nothing, the
        # least any candidate can cost, and comes first.
        return Steer(pace=1.0, side_vx=0.0, side_vy=0.0)
    side = params.side_speed_ratio * speed_mps
    laterals: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
    if u_norm > 0.0 and side > 0.0:
        nx, ny = -uy / u_norm, ux / u_norm
        for sgn in (1.0, -1.0):
            for frac in (1.0, 0.5):
                laterals.append((sgn * frac * side * nx, sgn * frac * side * ny, sgn))
    if e_norm > 0.0 and side > 0.0:
        back = min(side, e_norm / period_s) / e_norm
        laterals.append((-ex * back, -ey * back, 0.0))
    cands = [(p, lx, ly, sg) for p in PACES for lx, ly, sg in laterals]
    arr = np.array(cands, dtype=np.float64)
    paces, lvx, lvy, sides = arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3]
    vx = paces * ux + lvx
    vy = paces * uy + lvy
    end_ex = ex + lvx * period_s
    end_ey = ey + lvy * period_s
    end_off = np.hypot(end_ex, end_ey)
    cost = _W_SLOW * (1.0 - paces) + _W_OFFSET * end_off + _W_SIDE * np.hypot(lvx, lvy) / max(speed_mps, 1e-9)
    cost += np.where((sides != 0.0) & (prev_side != 0.0) & (sides != prev_side), _W_SWITCH, 0.0)
    # Straying farther than allowed is out, unless it brings the walker back.
    cost += np.where((end_off > params.max_offset_m) & (end_off > e_norm), np.inf, 0.0)
    if robots_xy.shape[0]:
        h = params.horizon_s
        # Closest approach of each candidate to each robot over [0, horizon], both at constant velocity.
        r0x = (px - robots_xy[:, 0])[None, :]
        r0y = (py - robots_xy[:, 1])[None, :]
        rvx = vx[:, None] - robots_v[None, :, 0]
        rvy = vy[:, None] - robots_v[None, :, 1]
        rv2 = rvx * rvx + rvy * rvy
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(rv2 > 1e-12, -(r0x * rvx + r0y * rvy) / rv2, 0.0)
        tau = np.clip(tau, 0.0, h)
        dmin = np.hypot(r0x + rvx * tau, r0y + rvy * tau)
        # A miss costs by how much clearance is lost, the sooner the more.
        miss = np.maximum(clear - dmin, 0.0) / clear * (2.0 - tau / h)
        cost += _W_CONFLICT * miss.max(axis=1)
    if walls is not None:
        # Side-stepping must not take the walker into a wall (its route is its own business).
        look = min(params.horizon_s, 1.0)
        lx_ = px + vx * look
        ly_ = py + vy * look
        off_x = ex + lvx * look
        off_y = ey + lvy * look
        here = walls.at(np.column_stack([lx_, ly_]))
        on_route = walls.at(np.column_stack([lx_ - off_x, ly_ - off_y]))
        strays = np.hypot(off_x, off_y) > 1e-9
        bad = strays & (here < walker_radius_m + 0.02) & (here < on_route)
        cost += np.where(bad, np.inf, 0.0)
    if not np.isfinite(cost).any():
        return Steer(pace=0.0, side_vx=0.0, side_vy=0.0)
    k = int(np.argmin(cost))
    return Steer(pace=float(paces[k]), side_vx=float(lvx[k]), side_vy=float(lvy[k]))
