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


def segment_point_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    """Distance (m) from point ``p`` to the segment ``a``-``b``."""
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0.0 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.linalg.norm(a + t * ab - p))


def segment_segment_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> float:
    """Distance (m) between segments a-b and c-d (exact for non-crossing segments, 0 if they cross)."""
    if _segments_cross(a, b, c, d):
        return 0.0
    return min(segment_point_distance(a, b, c), segment_point_distance(a, b, d),
               segment_point_distance(c, d, a), segment_point_distance(c, d, b))


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    def orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    d1, d2 = orient(c, d, a), orient(c, d, b)
    d3, d4 = orient(a, b, c), orient(a, b, d)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


@dataclass(frozen=True)
class TrafficRule:
    """The rule's one parameter: the separation (m) two robots' way-points must keep."""

    separation_m: float

    @staticmethod
    def from_radii(tube_m: float, b_m: float, footprint_m: float, margin_m: float) -> TrafficRule:
        rho = tube_m + b_m + footprint_m
        return TrafficRule(separation_m=2.0 * rho + margin_m)

    def _too_close(self, hold: np.ndarray, claim: np.ndarray, nh: np.ndarray, nc: np.ndarray) -> bool:
        """Whether moving hold -> claim comes closer than the separation to the segment nh-nc.

        A move that starts too close (after a fault, a late message, a neighbour that stopped
        honouring the rule) is still allowed if it never gets closer than where it starts:
        backing away must always be possible.
        """
        d = segment_segment_distance(hold, claim, nh, nc)
        if d >= self.separation_m:
            return False
        return d < segment_point_distance(nh, nc, hold) - 1e-9

    def claim_blocker(self, hold: np.ndarray, claim: np.ndarray, neighbours: list[Neighbour]) -> int | None:
        """The first neighbour whose hold or claim the segment hold -> claim comes too close to (None: free)."""
        for n in neighbours:
            nh = np.asarray(n.hold, dtype=float)
            nc = np.asarray(n.claim, dtype=float) if n.claim is not None else nh
            if self._too_close(hold, claim, nh, nc):
                return n.robot_id
        return None

    def claim_ok(self, hold: np.ndarray, claim: np.ndarray, neighbours: list[Neighbour]) -> bool:
        """Whether the segment hold -> claim keeps clear of every neighbour's hold and claim."""
        return self.claim_blocker(hold, claim, neighbours) is None

    def advance_blocker(self, my_id: int, my_priority: int, hold: np.ndarray, claim: np.ndarray,
                        neighbours: list[Neighbour]) -> int | None:
        """The neighbour that forbids moving the way-point from ``hold`` to ``claim`` (claimed last tick), or None."""
        for n in neighbours:
            nh = np.asarray(n.hold, dtype=float)
            if self._too_close(hold, claim, nh, nh):
                return n.robot_id
            if n.claim is None:
                continue
            nc = np.asarray(n.claim, dtype=float)
            if self._too_close(hold, claim, nh, nc) and \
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
