"""The anti-collision rule between robots: holds, claims and priorities.

Every robot's body stays inside the disk ``B(w_curr, rho)`` with ``rho = tube + b +
footprint`` (the tracking tube the sets guarantee around the current way-point, plus the
offset of the virtual point, plus the body). A robot publishes what it *holds* (its current
way-point) and what it *claims* (the way-point it wants next). It may

* claim a way-point only if the segment from its current way-point to the claim keeps a
  distance of at least ``2 rho + margin`` from every hold and claim its neighbours published
  at the previous tick;
* advance to its claim only if it published that claim at the previous tick and no
  neighbour of higher priority published a conflicting claim at that tick.

Two robots deciding at the same tick therefore never advance into one another: each
checks the other's previous holds and claims, and of two simultaneous conflicting claims
only the higher priority one is taken. ``docs/traffic.md`` gives the argument and the
inequality the parameters must meet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Neighbour:
    """What a robot knows of a neighbour from its last status (m)."""

    robot_id: int
    x: float
    y: float
    hold: tuple[float, float]
    claim: tuple[float, float] | None
    priority: int
    parked: bool  # idle, arrived or waiting: plans route around it
    blocked_by: int = -1  # the robot this one has been unable to pass for the deadlock timeout
    phase: str = ""
    yielding_to: int = -1


def priority_key(priority: int, robot_id: int) -> tuple[int, int]:
    """Larger wins; ties go to the smaller id. Every robot computes this the same way."""
    return (priority, -robot_id)


#: A point (m): a 2-element array or a pair of floats.
XY = np.ndarray | tuple[float, float]


def segment_point_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    """Distance (m) from point ``p`` to the segment ``a``-``b``."""
    return _seg_point(float(a[0]), float(a[1]), float(b[0]), float(b[1]), float(p[0]), float(p[1]))


def segment_segment_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> float:
    """Distance (m) between segments a-b and c-d (exact for non-crossing segments, 0 if they cross)."""
    return _seg_seg(float(a[0]), float(a[1]), float(b[0]), float(b[1]),
                    float(c[0]), float(c[1]), float(d[0]), float(d[1]))


# The rule runs for every neighbour on every tick: on Python floats these cost a tenth of the
# same arithmetic on 2-element numpy arrays, which was a fifth of a robot's CPU in realtime.
def _seg_point(ax: float, ay: float, bx: float, by: float, px: float, py: float) -> float:
    abx, aby = bx - ax, by - ay
    denom = abx * abx + aby * aby
    t = 0.0 if denom == 0.0 else min(1.0, max(0.0, ((px - ax) * abx + (py - ay) * aby) / denom))
    dx, dy = ax + t * abx - px, ay + t * aby - py
    return math.sqrt(dx * dx + dy * dy)


def _seg_seg(ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float) -> float:
    d1 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
    d2 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
    d3 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    d4 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
    if d1 * d2 < 0 and d3 * d4 < 0:
        return 0.0  # they cross
    return min(_seg_point(ax, ay, bx, by, cx, cy), _seg_point(ax, ay, bx, by, dx, dy),
               _seg_point(cx, cy, dx, dy, ax, ay), _seg_point(cx, cy, dx, dy, bx, by))


def _boxes_apart(ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float,
                 gap: float) -> bool:
    """Whether the bounding boxes of a-b and c-d are at least ``gap`` apart along an axis (then
    so are the segments: a cheap exit for the far neighbours, which are most of them)."""
    return (min(ax, bx) - max(cx, dx) >= gap or min(cx, dx) - max(ax, bx) >= gap
            or min(ay, by) - max(cy, dy) >= gap or min(cy, dy) - max(ay, by) >= gap)


def _move(hold: XY, claim: XY) -> tuple[float, float, float, float]:
    """hold -> claim as four floats, once per check rather than once per neighbour."""
    return float(hold[0]), float(hold[1]), float(claim[0]), float(claim[1])


@dataclass(frozen=True)
class TrafficRule:
    """The rule's one parameter: the separation (m) two robots' way-points must keep."""

    separation_m: float

    @staticmethod
    def from_radii(tube_m: float, b_m: float, footprint_m: float, margin_m: float) -> TrafficRule:
        rho = tube_m + b_m + footprint_m
        return TrafficRule(separation_m=2.0 * rho + margin_m)

    def _too_close(self, move: tuple[float, float, float, float], nh: XY, nc: XY) -> bool:
        """Whether ``move`` (hold x, y -> claim x, y) comes closer than the separation to the
        segment nh-nc.

        A move that starts too close (after a fault, a late message, a neighbour that stopped
        honouring the rule) is still allowed if it never gets closer than where it starts:
        backing away must always be possible.
        """
        ax, ay, bx, by = move
        cx, cy, dx, dy = float(nh[0]), float(nh[1]), float(nc[0]), float(nc[1])
        if _boxes_apart(ax, ay, bx, by, cx, cy, dx, dy, self.separation_m):
            return False
        d = _seg_seg(ax, ay, bx, by, cx, cy, dx, dy)
        if d >= self.separation_m:
            return False
        return d < _seg_point(cx, cy, dx, dy, ax, ay) - 1e-9

    def claim_blocker(self, hold: np.ndarray, claim: np.ndarray, neighbours: list[Neighbour]) -> int | None:
        """The first neighbour whose hold or claim the segment hold -> claim comes too close to (None: free)."""
        move = _move(hold, claim)
        for n in neighbours:
            nh = n.hold
            nc = n.claim if n.claim is not None else nh
            if self._too_close(move, nh, nc):
                return n.robot_id
        return None

    def claim_ok(self, hold: np.ndarray, claim: np.ndarray, neighbours: list[Neighbour]) -> bool:
        """Whether the segment hold -> claim keeps clear of every neighbour's hold and claim."""
        return self.claim_blocker(hold, claim, neighbours) is None

    def advance_blocker(self, my_id: int, my_priority: int, hold: np.ndarray, claim: np.ndarray,
                        neighbours: list[Neighbour]) -> int | None:
        """The neighbour that forbids moving the way-point from ``hold`` to ``claim`` (claimed last tick), or None."""
        move = _move(hold, claim)
        for n in neighbours:
            nh = n.hold
            if self._too_close(move, nh, nh):
                return n.robot_id
            if n.claim is None:
                continue
            nc = n.claim
            if self._too_close(move, nh, nc) and \
                    priority_key(n.priority, n.robot_id) > priority_key(my_priority, my_id):
                return n.robot_id
        return None

    def advance_ok(self, my_id: int, my_priority: int, hold: np.ndarray, claim: np.ndarray,
                   neighbours: list[Neighbour]) -> bool:
        """Whether a robot may move its way-point from ``hold`` to ``claim`` (claimed last tick)."""
        return self.advance_blocker(my_id, my_priority, hold, claim, neighbours) is None


def in_range(x: float, y: float, nx: float, ny: float, radius_m: float) -> bool:
    """Neighbour relation (7): strictly within the communication radius."""
    return math.hypot(nx - x, ny - y) < radius_m
