"""One robot's decisions per tick, as a pure object: inputs in, a Decision out.

The node (``robot_agent.node``) feeds it the world's state and scan, the neighbours'
statuses and paths, tasks and map deltas, and publishes what it returns. Nothing here knows
Zenoh or the wall clock: time is the tick and its stamp.

Traffic (``docs/traffic.md``): a robot advances its way-point only into space no neighbour
holds or claims (``robot_agent.traffic``). A robot that has not been able to advance for
``traffic.deadlock_timeout_s`` because of neighbour j says so (``blocked_by = j``). A robot
that sees a neighbour of *higher* priority blocked by itself makes way: it drives to the
nearest free pocket off that neighbour's remaining path and waits there until the path is
clear, then resumes its own task. Priorities are a total order every robot computes the
same way (moving before parked, then the smaller id), so the "makes way for" relation has
no cycle and every deadlock resolves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from fleet.config import FleetConfig
from fleet.errors import ConfigError
from fleet.grid import GridGraph, label_components, nearest_true, unique_cells
from fleet.mapio import world_to_grid_units
from fleet.messages import RobotState, RobotStatus, Scan, Task
from robot_agent.controller import Controller
from robot_agent.design import Design
from robot_agent.lidar import Rays, exclude_neighbours, nearest_ahead, scan_to_rays
from robot_agent.local_planner import LocalPlanner
from robot_agent.planner import path_to_world, plan, smooth_path_from
from robot_agent.spacetime_follow import SpaceTimeFollower, retime
from robot_agent.traffic import Neighbour, TrafficRule, in_range, priority_key

#: How many way-points ahead of its current one a robot may claim.
CLAIM_LOOKAHEAD = 8
#: Phases in which a robot is not going anywhere: others plan around it and outrank it.
PARKED_PHASES = ("idle", "arrived", "unreachable", "waiting", "blocked", "trapped")
#: The phases that end a task: at its zone, or as near as the graph allows but farther than
#: ``tasks.arrival_tolerance_m`` (the report carries the distance).
DONE_PHASES = ("arrived", "unreachable")
#: Extra path cost (m) of passing a neighbour that has blocked this robot: a cost, not a wall.
BLOCKER_COST_M = 30.0


@dataclass(frozen=True)
class Decision:
    """What the robot does at one tick and what it tells the others (m, m/s, rad/s)."""

    v: float
    w: float
    reason: str
    phase: str
    waypoint: tuple[float, float]
    claim: tuple[float, float] | None
    set_index: int
    priority: int
    rays: Rays | None
    path: np.ndarray | None  # (n, 2) when replanned this tick
    goal: tuple[float, float] | None
    task_id: int
    holds: np.ndarray  # (k, 3): x, y, radius
    blocked_by: int = -1
    yielding_to: int = -1
    #: |p - goal| (m) when the task ended (phase arrived or unreachable); -1 otherwise.
    arrival_distance_m: float = -1.0
    #: With ``path``: the earliest tick to enter each of its way-points (a space-time plan), or None.
    path_ticks: np.ndarray | None = None


def _any_in(values: np.ndarray, sorted_cells: np.ndarray) -> bool:
    """Whether any of ``values`` occurs in ``sorted_cells`` (ascending)."""
    if values.size == 0 or sorted_cells.size == 0:
        return False
    i = np.searchsorted(sorted_cells, values)
    np.minimum(i, sorted_cells.size - 1, out=i)
    return bool((sorted_cells[i] == values).any())


@dataclass
class _Route:
    goal: np.ndarray
    planner: LocalPlanner
    planned_tick: int
    #: The flat grid cell of each way-point of ``planner.path``.
    path_flat: np.ndarray
    #: Path length (m) from each way-point of ``planner.path`` to its end.
    to_go_m: np.ndarray
    #: The graph's vertex bits (flat) when the plan was made.
    vertices_at_plan: np.ndarray
    #: The extra-cost spots ((x, y), cost) the plan was made with.
    spots: tuple[Any, ...]
    #: Whether the path ends at the goal's own cell (False: the goal was snapped).
    reaches_goal: bool
    claim: int | None = None  # index of the way-point claimed at the previous tick
    #: A map change took a vertex of the path beyond the replan horizon.
    dirty: bool = False
    #: A space-time plan's earliest entry tick per way-point of ``planner.path`` (None: untimed).
    ticks: np.ndarray | None = None
    #: The ticks are the path driven at v_max (nobody above in range): being late on them
    #: is no reason to replan, the robots below shift them by the lag they see.
    paced: bool = False
    #: The goal is a vertex of another component than the robot's: this path ends at the
    #: vertex of the robot's component nearest it (see :meth:`RobotBrain._plan`).
    cut_off: bool = False


@dataclass
class RobotBrain:
    """The robot's controller, planner and traffic state between ticks."""

    robot_id: int
    cfg: FleetConfig
    design: Design
    grid: GridGraph
    controller: Controller = field(init=False)
    rule: TrafficRule = field(init=False)
    task: Task | None = None
    route: _Route | None = None
    home: tuple[float, float] | None = None  # the way-point held when not moving
    phase: str = "idle"
    done_task: int = -1
    done_phase: str = "arrived"  # how done_task ended: arrived | unreachable
    done_distance_m: float = -1.0  # |p - goal| (m) then
    need_plan: bool = False
    ahead_m: float = math.inf
    behind_m: float = math.inf
    # deadlock bookkeeping
    stuck_since: int | None = None  # tick since which the robot wanted to advance but could not
    stuck_on: int = -1  # the neighbour that kept it
    stuck_at: tuple[float, float] = (0.0, 0.0)  # the way-point it was held at
    yielding_to: int = -1
    pocket: tuple[float, float] | None = None
    yield_since: int = 0
    avoid: dict[int, tuple[float, float]] = field(default_factory=dict)  # blockers to plan around
    plans: int = 0  # global plans made
    replans_skipped: int = 0  # periodic replans found unable to shorten the path
    deadlock_firings: int = 0  # times this robot declared a deadlock (blocked_by set)
    #: Tick since which the robot has stood at the vertex nearest a goal cut off from it.
    cut_since: int | None = None
    _opened: list[Any] = field(default_factory=list)  # flat cells that became vertices since the plan

    def __post_init__(self) -> None:
        if abs(self.grid.resolution_m - self.cfg.grid.resolution_m) > 1e-9 * self.cfg.grid.resolution_m:
            # The design (tube, arrival bound, safe inflation) is for cells of grid.resolution_m;
            # a graph of other cells would break it silently (fleet.mapio.resample makes them agree).
            raise ConfigError(f"the map's graph has cells of {self.grid.resolution_m:g} m, the design "
                              f"{self.cfg.grid.resolution_m:g} m: every process must read the map with "
                              "fleet.mapio.read_ros_map(path, grid.resolution_m)", field="grid.resolution_m")
        self.controller = Controller(self.design, self.cfg, grid_yaw_rad=self.grid.yaw_rad)
        self.rule = TrafficRule.from_radii(self.design.safety.tube_m, self.design.b, self.cfg.robot.footprint_radius_m,
                                           margin_m=2.0 * self.cfg.grid.resolution_m)
        self.rho = self.design.safety.tube_m + self.design.b + self.cfg.robot.footprint_radius_m
        dt = self.design.T_s
        self.replan_ticks = max(1, round(self.cfg.planner.replan_interval_s / dt))
        self.horizon_points = max(1, math.ceil(self.cfg.planner.replan_horizon_m / self.cfg.grid.resolution_m))
        self.deadlock_ticks = max(1, round(self.cfg.traffic.deadlock_timeout_s / dt))
        # Distance (m) from each cell to the obstacle evidence known at start: a close return
        # far from it is something new (a person, a cart) that the map cannot be trusted with.
        static = self.grid.occ | ~self.grid.known
        self.static_dist = ndimage.distance_transform_edt(~static) * self.grid.resolution_m
        self.intruder = False
        self._sensed: tuple[Scan, Rays] | None = None
        self.spacetime = SpaceTimeFollower(self.robot_id, self.cfg, self.grid, self.rule.separation_m) \
            if self.cfg.traffic.planner == "spacetime" else None

    # ------------------------------------------------------------------ inputs
    def set_task(self, task: Task) -> None:
        """A new task from the scheduler (a newer task id replaces the current one)."""
        if self.task is not None and task.task_id <= self.task.task_id:
            return
        self.task = task
        self.need_plan = True
        self.cut_since = None
        if self.yielding_to < 0:
            self.route = None
            self.phase = "moving"

    def on_map_change(self, changed: np.ndarray) -> None:
        """Replan at once when a cell of the path stopped being a vertex."""
        if self.route is None or changed.size == 0:
            return
        vertices = self.grid.vertices.reshape(-1)
        is_vertex = vertices[changed]
        # Some changed cell of the path is no vertex now (a lookup of the few changed
        # non-vertices in the sorted path: np.intersect1d costs ~10x as much).
        if _any_in(changed[~is_vertex], np.sort(self.route.path_flat)):
            self.route.dirty = True
            self.need_plan = self.need_plan or self._lost_ahead(self.horizon_points)
        # Cells that are vertices now may open a shorter way; the periodic replan looks at them.
        self._opened.append(changed[is_vertex])
        if len(self._opened) > 64:  # a robot that waits long keeps a bounded set
            self._opened = [unique_cells(np.concatenate(self._opened))]

    # ------------------------------------------------------------------ one tick
    def step(self, tick: int, state: RobotState, scan: Scan | None, statuses: list[RobotStatus],
             paths: dict[int, np.ndarray] | None = None, speed_factor: float = 1.0,
             path_ticks: dict[int, np.ndarray] | None = None) -> Decision:
        """Decide the command of ``tick`` from the state, the scan and the neighbours' statuses of tick-1.

        ``paths`` are the neighbours' latest global paths (for choosing where to make way);
        ``path_ticks`` the timing of those that are space-time plans.
        """
        x, y, th = state.x, state.y, state.theta
        cfg = self.cfg
        paths = paths or {}
        neighbours = [self._neighbour(s) for s in statuses
                      if s.robot_id != self.robot_id and in_range(x, y, s.x, s.y, cfg.traffic.comm_radius_m)]

        rays = self.sense(scan, statuses, x, y) if scan is not None else None

        if self.home is None:
            self.home = self._cell_centre(x, y)
        self._resolve_deadlocks(tick, x, y, neighbours, paths)

        new_path = None
        goal = self._goal()
        if self.spacetime is not None:
            # Space-time: replan when a higher-priority robot's timed path changed or this
            # robot fell behind its own timing (robot_agent.spacetime_follow).
            # It plans against the robots within its own (larger) radius: the rule needs only
            # R_C, a plan also what comes down a one-lane aisle from further away.
            ahead = [self._neighbour(s) for s in statuses if s.robot_id != self.robot_id
                     and in_range(x, y, s.x, s.y, cfg.traffic.spacetime_radius_m)]
            self.spacetime.observe(tick, self.priority, ahead, paths, path_ticks or {})
            # Only a trip planned in space-time is checked (a yielding robot once was: every
            # tick looked like a change above, and it replanned every tick and never moved).
            if self.route is not None and self._spacetime_trip() is not None and self.spacetime.must_replan(
                    tick, self.route.planned_tick, self.route.planner.path, self.route.ticks, self.route.planner.index,
                    self.route.paced, refused=self.stuck_since is not None):
                self.need_plan = True
        if goal is not None and self.phase in ("moving", "yielding", "blocked"):
            if self.route is not None and self.route.dirty and not self.need_plan:
                self.need_plan = self._lost_ahead(self.horizon_points)
            if self.need_plan or self.route is None:
                new_path = self._plan(tick, x, y, goal, neighbours)
            elif tick - self.route.planned_tick >= self.replan_ticks:
                if (not np.array_equal(self.route.goal, goal) or (self.route.dirty and self._lost_ahead(None))
                        or self._may_shorten(neighbours)):
                    new_path = self._plan(tick, x, y, goal, neighbours)
                else:
                    self.replans_skipped += 1
                    self.route.planned_tick = tick

        route = self.route
        claim_xy = None
        blocker = None
        if route is not None and self.phase in ("moving", "yielding"):
            lp = route.planner
            cap = lp.index
            if route.ticks is not None and lp.index + 1 < len(lp.path) and route.ticks[lp.index + 1] > tick:
                pass  # a wait of the space-time plan: hold the way-point until its tick
            elif lp.wants_next(x, y, th):
                # Advance only to a way-point claimed last tick that the rule still allows.
                if route.claim is not None and route.claim > lp.index:
                    blocker = self.rule.advance_blocker(self.robot_id, self.priority, lp.path[lp.index],
                                                        lp.path[lp.index + 1], neighbours)
                    if blocker is None:
                        cap = lp.index + 1
                else:
                    blocker = self.rule.claim_blocker(lp.path[lp.index], lp.path[lp.index + 1], neighbours)
            target = lp.update(x, y, th, max_index=cap)
            route.claim = None
            nxt = min(len(lp.path) - 1, lp.index + CLAIM_LOOKAHEAD)
            if route.ticks is not None:
                # Claim no way-point before its tick is near: a waiting robot's claim would
                # hold up the robot it waits for.
                nxt = min(nxt, max(lp.index, int(np.searchsorted(route.ticks, tick + 2, side="right")) - 1))
            while nxt > lp.index:
                if self.rule.claim_ok(lp.path[lp.index], lp.path[nxt], neighbours):
                    route.claim = nxt
                    break
                nxt -= 1
            if route.claim is not None:
                claim_xy = (float(lp.path[route.claim][0]), float(lp.path[route.claim][1]))
            w_prev, w_curr = target.w_prev, target.w_curr
            self.home = (float(w_curr[0]), float(w_curr[1]))
            if target.done:
                self._arrive(tick, x, y)
        else:
            w_prev = w_curr = np.asarray(self.home, dtype=float)

        # No progress because of a neighbour: remember since when and who. Progress is the
        # way-point moving on by more than a cell (a replan that restarts the path at the
        # robot's own cell is not progress).
        if blocker is not None and (self.route is None or self.route.claim is None):
            if self.stuck_since is None:
                self.stuck_since, self.stuck_at = tick, (float(w_curr[0]), float(w_curr[1]))
            self.stuck_on = blocker
        elif self.stuck_since is not None and math.hypot(
                w_curr[0] - self.stuck_at[0], w_curr[1] - self.stuck_at[1]) > 2 * cfg.grid.resolution_m:
            self.stuck_on, self.stuck_since = -1, None
        blocked_by = self.stuck_on if self.stuck_since is not None and tick - self.stuck_since >= self.deadlock_ticks \
            else -1
        if blocked_by >= 0 and self.stuck_since == tick - self.deadlock_ticks:
            self.deadlock_firings += 1
        if blocked_by >= 0 and blocked_by not in self.avoid:
            # First try a way around it: plan with the blocker as a (high) cost.
            n = next((n for n in neighbours if n.robot_id == blocked_by), None)
            if n is not None:
                self.avoid[blocked_by] = n.hold
                self.need_plan = True

        step = self.controller.step(x, y, th, w_prev, w_curr, speed_factor)
        v, w, reason = step.v, step.w, step.reason
        # The last line of defence: never drive into something the raw scan sees close by.
        stop_at = cfg.robot.footprint_radius_m + cfg.traffic.stop_distance_m
        if v > 0 and self.ahead_m < stop_at:
            v, reason = 0.0, f"safety stop: {self.ahead_m:.2f} m ahead"
        elif v < 0 and self.behind_m < stop_at:
            v, reason = 0.0, f"safety stop: {self.behind_m:.2f} m behind"
        if self.intruder:
            # Something new (not the prior map, not a neighbour) is within reach all around:
            # stand still until it has gone; if it walks into the robot, the robot was stopped.
            v, w, reason = 0.0, 0.0, "safety stop: something close that the map did not show"
        silent = [n.robot_id for n in neighbours if n.phase == "silent"]
        if silent:
            v, w, reason = 0.0, 0.0, f"neighbour {silent[0]} is silent"

        holds = [[w_curr[0], w_curr[1], self.rho]]
        if claim_xy is not None:
            holds.append([claim_xy[0], claim_xy[1], self.rho])
        task = self.task
        return Decision(v=v, w=w, reason=reason, phase=self.phase, waypoint=(float(w_curr[0]), float(w_curr[1])),
                        claim=claim_xy, set_index=step.set_index, priority=self.priority, rays=rays, path=new_path,
                        goal=(float(task.goal[0]), float(task.goal[1])) if task is not None else None,
                        task_id=self.done_task if self.phase in DONE_PHASES else (task.task_id if task else -1),
                        holds=np.asarray(holds, dtype=np.float32), blocked_by=blocked_by,
                        yielding_to=self.yielding_to,
                        arrival_distance_m=self.done_distance_m if self.phase in DONE_PHASES else -1.0,
                        path_ticks=self.route.ticks if new_path is not None and self.route is not None else None)

    def _intruder(self, rays: Rays, neighbour_xy: np.ndarray) -> bool:
        """Whether a return within footprint + stop distance lies away from known obstacles and neighbours."""
        cfg = self.cfg
        reach = cfg.robot.footprint_radius_m + cfg.traffic.stop_distance_m
        ends = rays.ends[rays.hit].astype(np.float64)
        if ends.size == 0:
            return False
        close = ends[np.hypot(ends[:, 0] - rays.origin[0], ends[:, 1] - rays.origin[1]) <= reach]
        if close.size == 0:
            return False
        if neighbour_xy.size:
            d = np.hypot(close[:, None, 0] - neighbour_xy[None, :, 0], close[:, None, 1] - neighbour_xy[None, :, 1])
            close = close[(d > cfg.robot.footprint_radius_m + cfg.grid.neighbour_margin_m).all(axis=1)]
        if close.size == 0:
            return False
        rc = self.grid.world_to_cell(close)
        rows, cols = self.static_dist.shape
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
        dist = np.full(len(close), np.inf)
        dist[inside] = self.static_dist[rc[inside, 0], rc[inside, 1]]
        return bool((dist > 2 * cfg.grid.resolution_m).any())

    def sense(self, scan: Scan, statuses: list[RobotStatus], x: float, y: float) -> Rays:
        """The scan's world rays (6) without hits on neighbours (15); updates the safety stops.

        Idempotent for one scan: the node calls it first to publish the rays at once, and
        :meth:`step` then reuses them.
        """
        if self._sensed is not None and self._sensed[0] is scan:
            return self._sensed[1]
        cfg = self.cfg
        near = np.array([[s.x, s.y] for s in statuses if s.robot_id != self.robot_id
                         and in_range(x, y, s.x, s.y, cfg.traffic.comm_radius_m)]).reshape(-1, 2)
        raw = scan_to_rays(scan.x, scan.y, scan.theta, scan.ranges, scan.angle_min, scan.angle_increment,
                           scan.range_min, scan.range_max)
        rays = exclude_neighbours(raw, near, cfg.robot.footprint_radius_m + cfg.grid.neighbour_margin_m)
        half = cfg.robot.footprint_radius_m
        self.ahead_m = nearest_ahead(scan.ranges, scan.angle_min, scan.angle_increment, half, scan.range_min, 1.0)
        self.behind_m = nearest_ahead(scan.ranges, scan.angle_min, scan.angle_increment, half, scan.range_min, -1.0)
        self.intruder = self._intruder(raw, near)
        self._sensed = (scan, rays)
        return rays

    # ------------------------------------------------------------------ deadlocks
    def _resolve_deadlocks(self, tick: int, x: float, y: float, neighbours: list[Neighbour],
                           paths: dict[int, np.ndarray]) -> None:
        """Make way for a higher-priority neighbour that says this robot blocks it; end a yield once clear."""
        by_id = {n.robot_id: n for n in neighbours}
        if self.yielding_to >= 0:
            other = by_id.get(self.yielding_to)
            # A claimant that outranks the robot this one makes way for takes its place (the
            # target only ever moves up the total order, so this cannot cycle).
            current = priority_key(other.priority, other.robot_id) if other is not None else (-1, 0)
            higher = [n for n in neighbours if n.blocked_by == self.robot_id and n.yielding_to != self.robot_id
                      and n.robot_id != self.yielding_to and priority_key(n.priority, n.robot_id) > current]
            if higher:
                self._end_yield()
                self._start_yield(tick, x, y, max(higher, key=lambda n: priority_key(n.priority, n.robot_id)),
                                  paths, neighbours, trapped=False)
                return
            if other is None or other.phase in (*DONE_PHASES, "idle") or other.yielding_to == self.robot_id:
                clear = True  # gone, done, or it makes way for this robot instead
            elif (tick - self.yield_since) % 10 == 0 and other.blocked_by != self.robot_id and \
                    self._path_clear_of(other, paths.get(other.robot_id), (x, y)):
                # Resume only when the way to this robot's own goal does not run into the other
                # either; else both would meet again and the yield would start over.
                clear = self._route_clear_of(x, y, other)
            else:
                clear = False
            if clear and tick - self.yield_since >= 2:
                self._end_yield()
                return
            if self.phase == "yielding" and self.stuck_on == self.yielding_to and self.stuck_since is not None and \
                    tick - self.stuck_since >= self.deadlock_ticks:
                # The way to the pocket runs into the very robot this one makes way for: say
                # so, and that robot makes way instead.
                self.phase, self.route, self.need_plan = "trapped", None, False
                self.stuck_on, self.stuck_since = -1, None
                return
            if self.phase == "yielding" and self.route is None and not self.need_plan:
                self.phase = "waiting"  # at the pocket (or no way there): wait
            if self.phase in ("waiting", "trapped") and other is not None and other.blocked_by == self.robot_id and \
                    (tick - self.yield_since) % 20 == 0:
                # Still in the way (the pocket was not reached, or the other's path changed): find another.
                pocket = self._find_pocket(x, y, other, paths.get(other.robot_id), neighbours)
                if pocket is not None and self.home is not None and \
                        math.hypot(pocket[0] - self.home[0], pocket[1] - self.home[1]) > self.cfg.grid.resolution_m:
                    self.pocket, self.phase, self.need_plan = pocket, "yielding", True
            return
        mine = priority_key(self.priority, self.robot_id)
        claimants = [n for n in neighbours if n.blocked_by == self.robot_id and n.yielding_to != self.robot_id
                     and priority_key(n.priority, n.robot_id) > mine]
        # A neighbour that should make way for this robot but has no pocket to go to: this
        # robot makes way for it instead (the roles swap once; the trapped one then goes).
        trapped = [n for n in neighbours if n.phase == "trapped" and n.yielding_to == self.robot_id]
        if not claimants and not trapped:
            return
        other = max(trapped or claimants, key=lambda n: priority_key(n.priority, n.robot_id))
        self._start_yield(tick, x, y, other, paths, neighbours, trapped=bool(trapped))

    def _start_yield(self, tick: int, x: float, y: float, other: Neighbour, paths: dict[int, np.ndarray],
                     neighbours: list[Neighbour], trapped: bool) -> None:
        pocket = self._find_pocket(x, y, other, paths.get(other.robot_id), neighbours)
        self.yielding_to = other.robot_id
        self.yield_since = tick
        self.pocket = pocket
        self.route = None
        self.stuck_on, self.stuck_since = -1, None
        if pocket is None:
            # Nowhere to go: say so; the other makes way instead if it can.
            self.phase = "waiting" if trapped else "trapped"
        else:
            self.phase = "yielding"
            self.need_plan = True

    def _end_yield(self) -> None:
        self.yielding_to = -1
        self.pocket = None
        self.route = None
        self.avoid.clear()
        if self.task is not None and self.done_task != self.task.task_id:
            self.phase, self.need_plan = "moving", True
        else:
            self.phase = self.done_phase if self.task is not None else "idle"

    def _remaining(self, other: Neighbour, path: np.ndarray | None) -> np.ndarray:
        pts = [np.asarray(other.hold, dtype=float)]
        if other.claim is not None:
            pts.append(np.asarray(other.claim, dtype=float))
        if path is not None and len(path):
            start = int(np.argmin(np.hypot(path[:, 0] - other.x, path[:, 1] - other.y)))
            pts.extend(np.asarray(path[start:], dtype=float))
        return np.asarray(pts).reshape(-1, 2)

    def _path_clear_of(self, other: Neighbour, path: np.ndarray | None, xy: tuple[float, float]) -> bool:
        rem = self._remaining(other, path)
        return bool(np.min(np.hypot(rem[:, 0] - xy[0], rem[:, 1] - xy[1])) >= self.rule.separation_m)

    def _route_clear_of(self, x: float, y: float, other: Neighbour) -> bool:
        """Whether the path from here to this robot's own goal keeps a separation from the other's hold."""
        goal = self.task.goal if self.task is not None and self.done_task != self.task.task_id else None
        if goal is None:
            return True
        start = self.grid.world_to_cell(np.array([[x, y]]))[0]
        goal_rc = self.grid.world_to_cell(np.asarray(goal, dtype=float).reshape(1, 2))[0]
        result = plan(self.grid.vertices, (int(start[0]), int(start[1])), (int(goal_rc[0]), int(goal_rc[1])),
                      resolution_m=self.grid.resolution_m)
        if not result.ok:
            return True
        pts = path_to_world(self.grid, result.cells)
        marks = [other.hold] + ([other.claim] if other.claim is not None else [])
        return all(float(np.min(np.hypot(pts[:, 0] - m[0], pts[:, 1] - m[1]))) >= self.rule.separation_m for m in marks)

    def _find_pocket(self, x: float, y: float, other: Neighbour, path: np.ndarray | None,
                     neighbours: list[Neighbour]) -> tuple[float, float] | None:
        """The nearest vertex (by path length) at least one separation from the other's remaining path and holds."""
        grid = self.grid
        res = grid.resolution_m
        rows, cols = grid.vertices.shape
        sep = self.rule.separation_m

        def distance_to(points: np.ndarray) -> np.ndarray:
            marks = np.zeros((rows, cols), dtype=bool)
            rc = grid.world_to_cell(np.asarray(points, dtype=float).reshape(-1, 2))
            ok = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
            marks[rc[ok, 0], rc[ok, 1]] = True
            if not marks.any():
                return np.full((rows, cols), np.inf)
            distance: np.ndarray = ndimage.distance_transform_edt(~marks) * res
            return distance

        holds = [n.hold for n in neighbours if n.robot_id != other.robot_id]
        off_path = grid.vertices & (distance_to(self._remaining(other, path)) >= sep + 2 * res)
        start = grid.world_to_cell(np.array([[x, y]]))[0]
        sr, sc = int(start[0]), int(start[1])
        if not (0 <= sr < rows and 0 <= sc < cols):
            return None
        # Never through the robot this one makes way for (third parties make way in turn):
        # first by a route that keeps the full separation from it, else one that grazes it.
        to_other = distance_to(np.asarray([other.hold]))
        for clearance in (sep + res, sep - res):
            passable = grid.vertices & (to_other >= clearance)
            passable[sr, sc] = True
            labels, _ = ndimage.label(passable, structure=np.ones((3, 3), dtype=bool))
            component = labels == labels[sr, sc]
            # Prefer a pocket clear of the other neighbours too; if there is none, take one
            # only off the other's path: whoever stands there will be asked to make way.
            choices = [off_path & component]
            if holds:
                choices.insert(0, choices[0] & (distance_to(np.asarray(holds)) >= sep))
            for reach in choices:
                if not reach.any():
                    continue
                rr, cc = np.nonzero(reach)
                order = np.argsort((rr - sr) ** 2 + (cc - sc) ** 2)
                for i in order[:20]:
                    res_plan = plan(passable, (sr, sc), (int(rr[i]), int(cc[i])), resolution_m=res)
                    if res_plan.ok:
                        c = grid.cell_to_world(np.array([[rr[i], cc[i]]]))[0]
                        return float(c[0]), float(c[1])
        return None

    # ------------------------------------------------------------------ helpers
    @property
    def priority(self) -> int:
        """Larger goes first: a robot making way outranks one on its way, which outranks a parked
        one; ties go to the smaller id. A robot that makes way must never be starved by the
        robot it makes way for, or the deadlock would come back."""
        if self.phase == "yielding":
            return 2
        return 0 if self.phase in PARKED_PHASES else 1

    def _goal(self) -> np.ndarray | None:
        if self.yielding_to >= 0:
            return None if self.pocket is None else np.asarray(self.pocket, dtype=float)
        if self.task is None:
            return None
        return np.asarray(self.task.goal, dtype=float)

    def _arrive(self, tick: int, x: float, y: float) -> None:
        if self.yielding_to >= 0:
            self.phase = "waiting"
            self.route = None
            return
        assert self.task is not None
        # At the end of the path: the task is done only if that is at its zone. A path that
        # ends elsewhere (the zone's cell is no vertex the robot can reach) says how far.
        d = math.hypot(x - float(self.task.goal[0]), y - float(self.task.goal[1]))
        if self.route is not None and self.route.cut_off and d > self.cfg.tasks.arrival_tolerance_m:
            # As close as the graph lets it to a zone that was cut off on the way: wait there
            # for the cut to clear or to stand (:meth:`_plan` decides, every tick).
            self.phase, self.route, self.need_plan = "blocked", None, True
            return
        self.cut_since = None
        self.phase = self.done_phase = "arrived" if d <= self.cfg.tasks.arrival_tolerance_m else "unreachable"
        self.done_distance_m = d
        self.done_task = self.task.task_id
        self.route = None
        self.avoid.clear()

    def _neighbour(self, s: RobotStatus) -> Neighbour:
        hold = (float(s.holds[0, 0]), float(s.holds[0, 1])) if len(s.holds) else (s.x, s.y)
        claim = (float(s.holds[1, 0]), float(s.holds[1, 1])) if len(s.holds) > 1 else None
        return Neighbour(robot_id=s.robot_id, x=s.x, y=s.y, hold=hold, claim=claim, priority=s.priority,
                         parked=s.phase in PARKED_PHASES, blocked_by=s.blocked_by, phase=s.phase,
                         yielding_to=s.yielding_to)

    def _cell_centre(self, x: float, y: float) -> tuple[float, float]:
        rc = self.grid.world_to_cell(np.array([[x, y]]))
        c = self.grid.cell_to_world(rc)[0]
        return float(c[0]), float(c[1])

    def _lost_ahead(self, points: int | None) -> bool:
        """Whether a way-point within ``points`` ahead (None: to the end) is no longer a vertex.
        Checking the whole path also clears ``dirty`` when the path is whole again (noise
        that flickered back)."""
        route = self.route
        if route is None:
            return True
        i = route.planner.index
        end = None if points is None else i + points + 1
        lost = not bool(self.grid.vertices.reshape(-1)[route.path_flat[i:end]].all())
        if points is None:
            route.dirty = lost
        return lost

    def _may_shorten(self, neighbours: list[Neighbour]) -> bool:
        """Whether a periodic replan could find a shorter path than the one being driven.

        Removing vertices cannot shorten a shortest path, and one that removed a vertex of
        the path has replanned already (:meth:`on_map_change`). So only the cells that became
        vertices since the plan matter, and a path through cell p is at least
        ``|s - p| + |p - g|`` long (s the way-point held now, g the path's end): a cell for
        which that is no shorter than the path left to drive cannot help. The test stays
        true as the robot drives on (triangle inequality), so checked cells are dropped.
        Any change of the extra costs, or a path that ends short of a snapped goal, replans.
        """
        route = self.route
        opened, self._opened = self._opened, []
        if route is None or not route.reaches_goal:
            return True
        if self._cost_spots(neighbours) != route.spots:
            return True
        if not opened:
            return False
        cells = unique_cells(np.concatenate(opened))
        # Cells that were vertices at the plan already (noise flickering back) open nothing.
        cells = cells[~route.vertices_at_plan[cells]]
        # The rim of the prior walls' inflation (a cell inside to two outside) is where range
        # noise makes vertices come and go; a way through it is a few centimetres shorter at most.
        cols = self.grid.vertices.shape[1]
        r_f, res = self.cfg.grid.inflation_radius_m, self.cfg.grid.resolution_m
        d = self.static_dist.reshape(-1)[cells]
        cells = cells[(d <= r_f - res) | (d > r_f + 2.0 * res)]
        if cells.size == 0:
            return False
        lp = route.planner
        s = lp.path[lp.index]
        g = lp.path[-1]
        p = self.grid.cell_to_world(np.stack([cells // cols, cells % cols], axis=1))
        via = np.hypot(p[:, 0] - s[0], p[:, 1] - s[1]) + np.hypot(p[:, 0] - g[0], p[:, 1] - g[1])
        # A cell's centre is within R/sqrt(2) of any point of it; the path's end may sit anywhere in its cell.
        slack = 2.0 * self.cfg.grid.resolution_m
        return bool((via < route.to_go_m[lp.index] - slack).any())

    def _plan(self, tick: int, x: float, y: float, goal: np.ndarray, neighbours: list[Neighbour]) -> np.ndarray | None:
        self.need_plan = False
        self._opened = []
        self.plans += 1
        # From the way-point held now, not the robot's own cell: the body lags behind its
        # way-point, and a path that restarted there would move the hold back into space
        # that neighbours may have claimed since.
        here = self.home if self.home is not None else (x, y)
        start = self.grid.world_to_cell(np.array([here]))[0]
        goal_rc = self.grid.world_to_cell(goal.reshape(1, 2))[0]
        extra = self._robot_cost(neighbours)
        result = plan(self.grid.vertices, (int(start[0]), int(start[1])), (int(goal_rc[0]), int(goal_rc[1])),
                      extra_cost=extra, resolution_m=self.grid.resolution_m)
        cut_off = False
        if result.ok:
            self.cut_since = None
        elif self.yielding_to < 0 and self.task is not None and result.start_rc is not None:
            # The goal is a vertex, but of another component: an obstacle seen since the
            # assignment cut the zone off (robots never do: their hits stay out of the map).
            # Decide as for a zone off the graph at assignment: drive to the vertex of this
            # component nearest the goal, and report the task unreachable, with its distance,
            # once the cut has stood there for traffic.deadlock_timeout_s (the robot's own
            # LiDAR looking at it from as close as it gets; a person walking through is gone
            # by then). A replan that finds the goal connected again drives on to it.
            near = self._nearest_reachable(result.start_rc, (int(goal_rc[0]), int(goal_rc[1])))
            if near is not None and near == result.start_rc:
                self.cut_since = tick if self.cut_since is None else self.cut_since
                if tick - self.cut_since >= self.deadlock_ticks:
                    self.route = None
                    self._arrive(tick, x, y)
                    return None
            elif near is not None:
                cut_off = True
                result = plan(self.grid.vertices, result.start_rc, near, extra_cost=extra,
                              resolution_m=self.grid.resolution_m)
        if not result.ok:
            self.route = None
            if self.yielding_to < 0:
                self.phase = "blocked"
            self.need_plan = True
            return None
        if self.phase == "blocked":
            self.phase = "moving"
        spacetime = self._spacetime_trip()
        timed = None
        paced = False
        if spacetime is not None and spacetime.higher:
            timed = spacetime.plan(tick, self.priority, result, neighbours)
        # The path starts exactly at the way-point held now, not at its cell's centre: on a
        # smoothed, densified path that point is up to sqrt(2)/2 R off the centre, and a jump
        # of w_curr there would add that to ||z - w_curr|| beyond the tube (the start term
        # b + sqrt(2)/2 R holds only for a robot anywhere in its own cell; docs/controller.md,
        # "Replans"). The first shortcut is taken from that point by the same rule.
        way = np.zeros((0, 2))
        if timed is None:
            here_gu = world_to_grid_units(np.asarray(here, dtype=float), self.grid.origin_xy_m,
                                          self.grid.resolution_m, self.grid.yaw_rad)
            way = path_to_world(self.grid, smooth_path_from(self.grid.vertices, result.cells, here_gu))
            if spacetime is not None and not spacetime.higher:
                # Nobody above in range: nothing to wait for, so the smoothed static plan, timed
                # at v_max (a timed grid path is a staircase paced to whole ticks), unless it
                # passes a parked robot closer than the separation: a parked robot is only a
                # cost to the static planner (and none to its line-of-sight shortcuts), a
                # wall to the space-time one.
                if spacetime.parked_on(np.concatenate([np.asarray(here, dtype=float).reshape(1, 2), way])):
                    timed = spacetime.plan(tick, self.priority, result, neighbours)
                if timed is None:
                    spacetime.plan_alone(tick)
                    paced = True
        if timed is not None and spacetime is not None:
            # Every way-point of a timed path has its tick; its wait-free runs are straight
            # where that stays clear of the reservations.
            way, way_ticks = spacetime.straighten(timed)
        points = np.concatenate([np.asarray(here, dtype=float).reshape(1, 2), way])
        planner = LocalPlanner(points, self.design, self.cfg.grid.resolution_m, grid_yaw_rad=self.grid.yaw_rad)
        ticks = None
        if timed is not None:
            ticks = retime(points, np.concatenate([[tick], way_ticks]), planner.path)
        elif paced and spacetime is not None:
            ticks = spacetime.pace(planner.path, tick)
        # The cells the densified path runs through: a map change there triggers a replan.
        rc = self.grid.world_to_cell(planner.path)
        seg = np.hypot(*np.diff(planner.path, axis=0).T)
        self.route = _Route(goal=goal, planner=planner, planned_tick=tick,
                            path_flat=rc[:, 0] * self.grid.vertices.shape[1] + rc[:, 1],
                            to_go_m=np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]]),
                            vertices_at_plan=self.grid.vertices.reshape(-1).copy(),
                            spots=self._cost_spots(neighbours),
                            reaches_goal=(result.goal_rc is not None
                                          and tuple(result.goal_rc) == (int(goal_rc[0]), int(goal_rc[1]))),
                            ticks=ticks, paced=paced, cut_off=cut_off)
        return planner.path

    def _spacetime_trip(self) -> SpaceTimeFollower | None:
        """The space-time follower if this trip is planned in space-time, else None.

        Once the deadlock rule has fired on a trip (this robot blocked, or making way), the
        reactive plan (with the blocker as a cost) is the fallback until the trip ends: then
        neither :meth:`_plan` plans in space-time nor :meth:`step` checks for its replans.
        """
        return self.spacetime if not self.avoid and self.yielding_to < 0 else None

    def _nearest_reachable(self, start_rc: tuple[int, int], goal_rc: tuple[int, int]) -> tuple[int, int] | None:
        """The vertex of ``start_rc``'s component nearest ``goal_rc`` (cells, Euclidean), when
        ``goal_rc`` is a vertex of another component; else None."""
        v = self.grid.vertices
        rows, cols = v.shape
        if not (0 <= goal_rc[0] < rows and 0 <= goal_rc[1] < cols and v[goal_rc] and v[start_rc]):
            return None
        labels = label_components(v)
        if labels[goal_rc] == labels[start_rc]:
            return None  # connected: the plan failed for another reason
        return nearest_true(labels == labels[start_rc], goal_rc)

    def _cost_spots(self, neighbours: list[Neighbour]) -> tuple[Any, ...]:
        """The extra-cost spots ((x, y), cost (m)) planning uses now: parked robots and blockers."""
        spots = [(tuple(n.hold), self.cfg.planner.robot_cost_m) for n in neighbours if n.parked]
        spots += [(tuple(hold), BLOCKER_COST_M) for rid, hold in sorted(self.avoid.items())]
        return tuple((h, c) for h, c in spots if c > 0)

    def _robot_cost(self, neighbours: list[Neighbour]) -> np.ndarray | None:
        """Cost (m) of passing near parked robots and robots that blocked this one: a cost, not a wall."""
        spots = self._cost_spots(neighbours)
        if not spots:
            return None
        rows, cols = self.grid.vertices.shape
        extra = np.zeros((rows, cols), dtype=np.float64)
        radius = self.rule.separation_m
        r_cells = int(math.ceil(radius / self.cfg.grid.resolution_m))
        dr, dc = np.mgrid[-r_cells:r_cells + 1, -r_cells:r_cells + 1]
        disk = (dr ** 2 + dc ** 2) * self.cfg.grid.resolution_m ** 2 <= radius ** 2
        for hold, cost in spots:
            r, c = self.grid.world_to_cell(np.array([[hold[0], hold[1]]]))[0]
            rr, cc = r + dr[disk], c + dc[disk]
            ok = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
            extra[rr[ok], cc[ok]] += cost
        return extra
