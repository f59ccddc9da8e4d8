"""The local planner: which way-point of the global path the controller tracks now.

Rule (Proposition 2 with NOTES.md): ``w_curr`` advances by one way-point per tick at most,
so consecutive way-points are at most ``sqrt(2) R`` apart, and only when the virtual point
``z`` is already inside the largest set of the next way-point,
``||z - w_next|| <= r_top(theta_next) - margin``, where ``r_top`` is the last radius of
:meth:`~robot_agent.design.Design.extended_radii` (r_jn continued by (39) within the
safety tube). The switch therefore never puts z outside the sets, the controller stays
feasible, and the distance of z from the way-point it tracks never exceeds the tube (the
switching rule adds nothing to it).

Looking ahead as far as the sets allow keeps ``w_curr`` up to about 0.084 m ahead of z at
the defaults, so on axis runs the QP saturates along the heading at every tick (v_max)
and on diagonal runs (cells 0.0707 m apart) at about 90 % of v_max on average.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fleet.config import FleetConfig
from robot_agent.design import Design

Float = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LocalTarget:
    """The way-points for this tick (m) and where along the path they are."""

    w_prev: Float
    w_curr: Float
    #: Index of w_curr in :attr:`LocalPlanner.path` (the densified path).
    index: int
    #: w_curr is the last way-point and ||p - goal|| <= sqrt(2) R ((10) with C = sqrt(2) R).
    done: bool


def densify(path: ArrayLike, step_m: float) -> Float:
    """Drop repeated points and split every gap longer than ``sqrt(2) step_m`` into pieces of
    at most ``step_m`` (a grid planner's path, one cell per step, is returned unchanged)."""
    pts = np.asarray(path, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        raise ValueError("the path is empty")
    out = [pts[:1]]
    last = pts[0]
    limit = math.sqrt(2.0) * step_m * (1.0 + 1e-9)
    for p in pts[1:]:
        gap = float(np.hypot(*(p - last)))
        if gap <= 1e-12:
            continue
        if gap > limit:
            n = int(math.ceil(gap / step_m - 1e-9))
            # last + (p - last) * (k / n) for k = 1 .. n-1 in one array expression (the
            # same operations, element by element, as one point at a time).
            out.append(last + (p - last) * (np.arange(1, n) / n)[:, None])
        out.append(p[None])
        last = p
    return np.concatenate(out)


class LocalPlanner:
    """Feeds ``(w_prev, w_curr)`` of one path to the :class:`~robot_agent.controller.Controller`."""

    def __init__(
        self,
        path: ArrayLike,
        design: Design,
        resolution_m: float | FleetConfig | None = None,
        margin_m: float = 1e-3,
        grid_yaw_rad: float = 0.0,
    ) -> None:
        """``path``: (n, 2) world way-points (m), the first the point the robot tracks now (its
        cell's centre for a first path, the last ``w_curr`` for a replan: docs/controller.md,
        "Replans"), the last the goal.

        ``resolution_m`` is the cell size R (a FleetConfig is accepted too; default the
        design's). ``margin_m`` is kept between z and the edge of the next way-point's
        largest set when switching. ``grid_yaw_rad``: the grid's yaw in the world; the sets
        belong to directions of the grid (as in :class:`~robot_agent.controller.Controller`),
        so a step's world heading is taken relative to it.
        """
        if isinstance(resolution_m, FleetConfig):
            resolution_m = resolution_m.grid.resolution_m
        self.resolution_m = float(design.resolution_m if resolution_m is None else resolution_m)
        self.design = design
        self.margin_m = margin_m
        self.path = densify(path, self.resolution_m)
        self.index = 0
        self._w_prev = self.path[0].copy()
        self.goal = self.path[-1].copy()
        self.goal_tolerance_m = math.sqrt(2.0) * self.resolution_m
        # Largest set radius for the step into each way-point (index i: from i-1 to i).
        tops = {s.theta_deg: design.extended_radii(s.theta_deg)[-1] for s in design.sets}
        # Headings repeat along a densified run (about 8 steps per distinct heading on a
        # fleet map), so each distinct heading's set is looked up once.
        top_of: dict[float, float] = {}
        top = [tops[design.nearest_set(0.0).theta_deg]]
        yaw = float(grid_yaw_rad)
        for dx, dy in np.diff(self.path, axis=0).tolist():
            # The controller picks the set of the step's direction in the grid's frame; the
            # switching rule must use that same set (a world heading on a turned map picked
            # another set's radius: the robot advanced where the controller's set did not allow).
            theta = math.atan2(dy, dx) - yaw
            r = top_of.get(theta)
            if r is None:
                r = top_of[theta] = tops[design.nearest_set(theta).theta_deg]
            top.append(r)
        self._top = np.array(top)

    def wants_next(self, x: float, y: float, theta: float) -> bool:
        """Whether the pose (m, m, rad) is ready to switch to the next way-point."""
        nxt = self.index + 1
        if nxt >= len(self.path):
            return False
        b = self.design.b
        zx, zy = x + b * math.cos(theta), y + b * math.sin(theta)
        w = self.path[nxt]
        return bool(math.hypot(zx - w[0], zy - w[1]) <= self._top[nxt] - self.margin_m)

    def update(self, x: float, y: float, theta: float, max_index: int | None = None) -> LocalTarget:
        """Advance at most one way-point for the pose (m, m, rad) and return this tick's target.

        ``max_index`` caps the advance (the traffic rule lets a robot advance only into
        space no neighbour holds).
        """
        b = self.design.b
        zx, zy = x + b * math.cos(theta), y + b * math.sin(theta)
        nxt = self.index + 1
        if nxt < len(self.path) and (max_index is None or nxt <= max_index):
            w = self.path[nxt]
            if math.hypot(zx - w[0], zy - w[1]) <= self._top[nxt] - self.margin_m:
                self._w_prev = self.path[self.index].copy()
                self.index = nxt
        last = self.index == len(self.path) - 1
        done = last and math.hypot(x - self.goal[0], y - self.goal[1]) <= self.goal_tolerance_m
        return LocalTarget(self._w_prev.copy(), self.path[self.index].copy(), self.index, done)
