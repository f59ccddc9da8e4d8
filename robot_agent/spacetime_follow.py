"""The robot's side of space-time traffic: which timed paths it plans against, and when it replans.

:class:`robot_agent.brain.RobotBrain` calls this module at two points only: every tick
(:meth:`SpaceTimeFollower.observe`, :meth:`SpaceTimeFollower.must_replan`) and when it plans
(:meth:`SpaceTimeFollower.plan`). The plan itself is :func:`robot_agent.spacetime.plan_spacetime`.

* The robots a robot plans against are those within ``traffic.spacetime_radius_m`` (not
  only R_C) that rank **above** it in the traffic rule's total order (``priority_key``),
  with the path each published (``robot/N/path``) and that path's ticks. An untimed path (a
  reactive robot) is taken as driven on from its hold at v_max; a neighbour without a known
  path holds its way-point through the window.
* Parked neighbours (lower in the order, not going anywhere) are held forever: the plan goes
  round them where it can, and through them (the deadlock rule makes them move) where not.
* With nobody above, there is no search: the brain drives the static smoothed path, timed
  at v_max by :meth:`SpaceTimeFollower.pace`. A found plan is straightened between its waits
  where that stays clear of the reservations (:meth:`SpaceTimeFollower.straighten`).
* It replans when the set of higher-ranked robots changed, when one of their paths changed
  or one of them fell further behind its timing than the slack (unless its plan has no wait
  and is still clear of them, and the rule does not refuse it), when it fell behind its own
  timing by more than the slack (so that what it publishes stays true; only with neighbours
  in range, and not on a path timed at v_max), and when a plan that reached past the window
  has used half of it. At most once per :data:`MIN_REPLAN_TICKS`, and
  :data:`FAILED_REPLAN_TICKS` after a failed plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fleet.config import FleetConfig
from fleet.grid import GridGraph
from robot_agent.planner import PlanResult
from robot_agent.spacetime import (
    SpaceTimeParams,
    SpaceTimeResult,
    TimedPath,
    distance_map,
    INF,
    DiskReservations,
    plan_spacetime,
    reservations_from_paths,
    smooth_timed,
    step_ticks,
)
from robot_agent.traffic import Neighbour, priority_key

#: Space-time replans of one robot are at least this many ticks apart (bounds the work per tick).
MIN_REPLAN_TICKS = 10
#: After a plan that found nothing (the robot drives its plan alone meanwhile), the next try
#: is at least this many ticks later.
FAILED_REPLAN_TICKS = 30


@dataclass
class _Higher:
    path: TimedPath
    lag: int
    source: object  # the published array this came from (identity tells a new path)


@dataclass
class SpaceTimeFollower:
    """Space-time planning state of one robot (ticks, m)."""

    robot_id: int
    cfg: FleetConfig
    grid: GridGraph
    separation_m: float
    plans: int = 0
    failures: int = 0
    alone_plans: int = 0  # plans with nobody above in range: the smoothed path, timed at v_max
    expansions: int = 0
    higher: dict[int, _Higher] = field(default_factory=dict)
    static: list[tuple[float, float]] = field(default_factory=list)
    heard: int = 0  # neighbours in range at the last tick
    _used: dict[int, tuple[object, int]] = field(default_factory=dict)
    _last_plan: int = -(10**9)
    _truncated: bool = False
    _dist: tuple[object, np.ndarray] | None = None  # ((goal, box, map version), distance map)
    _res: DiskReservations | None = None  # the reservations the last successful plan was made against
    _waits: bool = False  # the last plan waits somewhere (a change above may let it go sooner)

    def __post_init__(self) -> None:
        dt = self.cfg.controller.sample_time_s
        card, diag = step_ticks(self.cfg.grid.resolution_m, self.cfg.robot.v_max_mps, dt)
        self.slack = round(self.cfg.traffic.spacetime_slack_s / dt)
        self.params = SpaceTimeParams(card, diag, window_ticks=max(1, round(self.cfg.traffic.spacetime_window_s / dt)),
                                      start_grace_ticks=self.slack)
        self.tick_m = self.cfg.robot.v_max_mps * dt

    # ------------------------------------------------------------------ every tick
    def observe(self, tick: int, my_priority: int, neighbours: list[Neighbour], paths: dict[int, np.ndarray],
                path_ticks: dict[int, np.ndarray]) -> None:
        """Collect the timed paths of the neighbours above this robot, as of their last status."""
        mine = priority_key(my_priority, self.robot_id)
        self.static = [n.hold for n in neighbours if n.parked]
        self.heard = len(neighbours)
        higher: dict[int, _Higher] = {}
        for n in neighbours:
            if n.parked or priority_key(n.priority, n.robot_id) <= mine:
                continue
            pts = paths.get(n.robot_id)
            if pts is None or len(pts) == 0:
                higher[n.robot_id] = _Higher(TimedPath(np.array([n.hold], dtype=float), np.array([tick])), 0, None)
                continue
            pts = np.asarray(pts, dtype=float).reshape(-1, 2)
            idx = int(np.argmin(np.hypot(pts[:, 0] - n.hold[0], pts[:, 1] - n.hold[1])))
            ticks = path_ticks.get(n.robot_id)
            if ticks is None or len(ticks) != len(pts):
                # Untimed: taken as driven on from its hold at v_max.
                seg = np.hypot(*np.diff(pts[idx:], axis=0).T) if len(pts) - idx > 1 else np.zeros(0)
                t = tick + np.ceil(np.cumsum(seg) / self.tick_m - 1e-9).astype(np.int64)
                higher[n.robot_id] = _Higher(TimedPath(pts[idx:], np.concatenate([[tick], t])), 0, pts)
                continue
            ticks = np.asarray(ticks, dtype=np.int64)
            lag = max(0, tick - int(ticks[idx + 1])) if idx + 1 < len(ticks) else 0
            t = ticks[idx:].copy()
            t[0] = min(int(t[0]), tick - lag)  # it holds that way-point now
            higher[n.robot_id] = _Higher(TimedPath(pts[idx:], t), lag, ticks)
        self.higher = higher

    def must_replan(self, tick: int, planned_tick: int, route_points: np.ndarray, route_ticks: np.ndarray | None,
                    index: int, paced: bool = False, refused: bool = False) -> bool:
        """Whether this robot should plan again now (see the module docstring).

        ``route_points`` (n, 2) (m) and ``route_ticks`` (n,) the path it follows (ticks None:
        untimed), ``index`` the way-point it holds, ``paced``: the ticks are the path driven at
        v_max with nobody above (being late on them is no reason to replan), ``refused``: the
        rule refuses it its next way-point now (a plan it cannot follow is replanned on any
        change above)."""
        if tick - self._last_plan < MIN_REPLAN_TICKS:
            return False
        if set(self.higher) != set(self._used):
            return True  # another robot above: plan against it
        changed = any(h.source is not self._used[rid][0] or h.lag > self._used[rid][1] + self.slack
                      for rid, h in self.higher.items())
        if changed:
            # The same robots above with new paths or timing: a plan without waits that is
            # still clear of what they publish now cannot get much better; keeping it spares
            # the robots below a cascade of replans.
            if (route_ticks is None or self._waits or refused
                    or not self._still_clear(tick, route_points, route_ticks, index)):
                return True
            self._used = {rid: (h.source, h.lag) for rid, h in self.higher.items()}
        if route_ticks is None or paced or not self.heard:
            return False  # its timing matters to the others only
        if index + 1 < len(route_ticks) and tick - int(route_ticks[index + 1]) > self.slack:
            return True  # behind its own timing: what it published is no longer true
        return self._truncated and tick - planned_tick > self.params.window_ticks // 2

    # ------------------------------------------------------------------ planning
    def plan_alone(self, tick: int) -> None:
        """Record a plan made with nobody above this robot in range (:meth:`pace` times it)."""
        self._last_plan = tick
        self._used = {}
        self._truncated = False
        self._waits = False
        self.alone_plans += 1

    def parked_on(self, path_xy: np.ndarray) -> bool:
        """Whether a parked neighbour holds a point closer than the separation to the polyline
        ``path_xy`` (n, 2) (m): then the plan must go round it, which only the space-time
        search does."""
        if not self.static or len(path_xy) == 0:
            return False
        pts = np.asarray(path_xy, dtype=float).reshape(-1, 2)
        a, b = (pts[:-1], pts[1:]) if len(pts) > 1 else (pts, pts)
        ab = b - a
        holds = np.asarray(self.static, dtype=float).reshape(-1, 2)
        ap = holds[None, :, :] - a[:, None, :]  # (segments, holds, 2)
        den = np.maximum((ab ** 2).sum(axis=1), 1e-18)[:, None]
        u = np.clip((ap * ab[:, None, :]).sum(axis=2) / den, 0.0, 1.0)
        d2 = ((ap - u[:, :, None] * ab[:, None, :]) ** 2).sum(axis=2)
        return bool((d2 < self.separation_m ** 2).any())

    def pace(self, path: np.ndarray, tick: int) -> np.ndarray:
        """The ticks (n,) of a path (n, 2) (m) driven from ``tick`` at v_max: the earliest the
        robot can be at each point, so it is never early, and its lateness shows to the robots
        below it (an untimed path would be estimated from its hold at every tick)."""
        pts = np.asarray(path, dtype=float).reshape(-1, 2)
        seg = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
        return tick + np.concatenate([[0], np.ceil(np.cumsum(seg) / self.tick_m - 1e-9)]).astype(np.int64)

    def plan(self, tick: int, my_priority: int, result: PlanResult, neighbours: list[Neighbour]) -> SpaceTimeResult | None:
        """A timed path from the static plan's (snapped) start to its (snapped) goal, or None (plan alone)."""
        self._last_plan = tick
        self._used = {rid: (h.source, h.lag) for rid, h in self.higher.items()}
        if result.start_rc is None or result.goal_rc is None:
            return None
        start = (int(result.start_rc[0]), int(result.start_rc[1]))
        goal = (int(result.goal_rc[0]), int(result.goal_rc[1]))
        out = None
        for whole in (False, True):
            dist, boxed = self._distance(start, goal, whole)
            for static in ([self.static, []] if self.static else [[]]):
                res = self._reservations(tick, static)
                got = plan_spacetime(self.grid.vertices, start, goal, tick, res, self.params, dist)
                self.expansions += got.expansions
                if got.ok:
                    out = got
                    self._res = res
                    diag = np.abs(np.diff(got.cells, axis=0)).sum(axis=1) == 2
                    dur = np.where(diag, self.params.diagonal_ticks, self.params.cardinal_ticks)
                    self._waits = bool(np.any(np.diff(got.ticks) > dur))
                    break
            if out is not None or "expansions" in got.reason or not boxed:
                # Found, out of budget, or the box was the whole graph already. A box blocked by
                # reservations is not the end: the way round (a ring road) may lie outside it.
                break
        self.plans += 1
        if out is None:
            # A failed search is the costly one (it runs to its budget or exhausts what the
            # reservations leave): the next try waits longer than a replan.
            self._last_plan = tick + FAILED_REPLAN_TICKS - MIN_REPLAN_TICKS
            self.failures += 1
            self._truncated = False
            return None
        self._truncated = out.truncated
        return out

    def _still_clear(self, tick: int, points: np.ndarray, ticks: np.ndarray, index: int) -> bool:
        """Whether the rest of the route, from the way-point held now, keeps clear of the
        reservations of the robots above as they publish them now (the hold model)."""
        res = self._reservations(tick, self.static)
        rc = self.grid.world_to_cell(np.asarray(points, dtype=float)[index + 1:])
        t = np.maximum(np.asarray(ticks, dtype=np.int64)[index + 1:], tick)
        if len(t) == 0:
            return True
        until = np.concatenate([t[1:] - 1, [INF]])
        for (r, c), lo, hi in zip(rc.tolist(), t.tolist(), until.tolist()):
            for a, b in res.intervals(r, c):
                if a <= max(hi, lo) and b >= lo:
                    return False
        return True

    def _reservations(self, tick: int, static: list[tuple[float, float]]) -> DiskReservations:
        """The reservations of the robots above as they publish them now, and of ``static`` points."""
        higher = list(self.higher.values())
        return reservations_from_paths([h.path for h in higher], static, origin_xy_m=self.grid.origin_xy_m,
                                       resolution_m=self.grid.resolution_m, separation_m=self.separation_m,
                                       now=tick, slack_ticks=self.slack, window_ticks=self.params.window_ticks,
                                       lags=[h.lag for h in higher], yaw_rad=getattr(self.grid, "yaw_rad", 0.0))

    def straighten(self, timed: SpaceTimeResult) -> tuple[np.ndarray, np.ndarray]:
        """The last plan's way-points after its start (m, 2) (x, y, m) and their ticks (m,):
        its wait-free runs straightened where that stays clear of the reservations it was
        planned against (:func:`robot_agent.spacetime.smooth_timed`)."""
        if self._res is None:
            raise RuntimeError("straighten() before a successful plan()")
        rc, ticks = smooth_timed(self.grid.vertices, timed.cells, timed.ticks, self._res, self.params,
                                 self.tick_m / self.grid.resolution_m)
        return self.grid.cell_to_world(rc), ticks

    def _distance(self, start: tuple[int, int], goal: tuple[int, int], whole: bool) -> tuple[np.ndarray, bool]:
        """The heuristic: ticks to ``goal`` alone, in a box round start and goal (like the
        static planner's window) or on the whole graph; kept while the goal, the box and the
        map version stay the same. Also says whether it is a box (not the whole graph)."""
        rows, cols = self.grid.vertices.shape
        box = None
        if not whole:
            margin = 32 + max(abs(start[0] - goal[0]), abs(start[1] - goal[1])) // 4
            box = (max(min(start[0], goal[0]) - margin, 0), min(max(start[0], goal[0]) + margin + 1, rows),
                   max(min(start[1], goal[1]) - margin, 0), min(max(start[1], goal[1]) + margin + 1, cols))
            if box == (0, rows, 0, cols):
                box = None
        version = getattr(self.grid, "version", None)
        key = (goal, box, version)
        if self._dist is None or self._dist[0] != key:
            self._dist = (key, distance_map(self.grid.vertices, goal, self.params.cardinal_ticks,
                                            self.params.diagonal_ticks, box))
        return self._dist[1], box is not None


def retime(points: np.ndarray, ticks: np.ndarray, dense: np.ndarray) -> np.ndarray:
    """The ticks of a densified path ``dense`` (:func:`robot_agent.local_planner.densify` of
    ``points``): each original point keeps its tick, and a point inserted before original
    point j takes j's tick (it is on the way to j, which may not be approached earlier)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    out = np.empty(len(dense), dtype=np.int64)
    j = 0
    for i, p in enumerate(np.asarray(dense, dtype=float).reshape(-1, 2)):
        while 0 < j < len(pts) - 1 and float(np.hypot(*(pts[j] - pts[j - 1]))) <= 1e-12:
            j += 1  # a repeated point, which densify drops
        out[i] = ticks[min(j, len(ticks) - 1)]
        if j < len(pts) and float(np.hypot(*(pts[j] - p))) <= 1e-9:
            j += 1
    return out
