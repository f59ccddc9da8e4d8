"""Ground-truth actors of the simulated world: walkers, boxes and disks.

Everything here is a pure function of simulated time (seconds), so a world replayed with
the same scenario sees the same actors at the same instants whatever its step size.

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
