"""One robot's decisions per tick, as a pure object: inputs in, a Decision out.

The node (``robot_agent.node``) feeds it the world's state and scan, the neighbours'
statuses, tasks and map deltas, and publishes what it returns. Nothing here knows Zenoh or
the wall clock: time is the tick and its stamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleet.config import FleetConfig
from fleet.grid import GridGraph
from fleet.messages import RobotState, RobotStatus, Scan, Task
from robot_agent.controller import Controller
from robot_agent.design import Design
from robot_agent.lidar import Rays, exclude_neighbours, nearest_ahead, scan_to_rays
from robot_agent.local_planner import LocalPlanner
from robot_agent.planner import plan, path_to_world
from robot_agent.traffic import Neighbour, TrafficRule, in_range

#: How many way-points ahead of its current one a robot may claim.
CLAIM_LOOKAHEAD = 8
PARKED_PHASES = ("idle", "arrived", "waiting", "stopped", "blocked")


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


@dataclass
class _Route:
    task: Task
    cells: np.ndarray
    points: np.ndarray
    planner: LocalPlanner
    planned_tick: int
    claim: int | None = None  # index of the way-point claimed at the previous tick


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
    home: tuple[float, float] | None = None  # the way-point held while idle
    phase: str = "idle"
    done_task: int = -1
    need_plan: bool = False
    ahead_m: float = math.inf
    behind_m: float = math.inf
    stopped_reason: str = ""

    def __post_init__(self) -> None:
        self.controller = Controller(self.design, self.cfg)
        self.rule = TrafficRule.from_radii(self.design.safety.tube_m, self.design.b, self.cfg.robot.footprint_radius_m,
                                           margin_m=2.0 * self.cfg.grid.resolution_m)
        self.rho = self.design.safety.tube_m + self.design.b + self.cfg.robot.footprint_radius_m
        self.replan_ticks = max(1, round(self.cfg.planner.replan_interval_s / self.design.T_s))

    # ------------------------------------------------------------------ inputs
    def set_task(self, task: Task) -> None:
        """A new task from the scheduler (a newer task id replaces the current one)."""
        if self.task is not None and task.task_id <= self.task.task_id:
            return
        self.task = task
        self.route = None
        self.need_plan = True
        self.phase = "moving"

    def on_map_change(self, changed: np.ndarray) -> None:
        """Replan at once when a cell of the path stopped being a vertex."""
        if self.route is None or changed.size == 0:
            return
        rows, cols = self.grid.vertices.shape
        flat = self.route.cells[:, 0] * cols + self.route.cells[:, 1]
        hit = np.intersect1d(flat, changed, assume_unique=False)
        if hit.size and not self.grid.vertices.reshape(-1)[hit].all():
            self.need_plan = True

    # ------------------------------------------------------------------ one tick
    def step(self, tick: int, state: RobotState, scan: Scan | None, statuses: list[RobotStatus],
             speed_factor: float = 1.0) -> Decision:
        """Decide the command of ``tick`` from the state, the scan and the neighbours' statuses of tick-1."""
        x, y, th = state.x, state.y, state.theta
        cfg = self.cfg
        neighbours = [self._neighbour(s) for s in statuses
                      if s.robot_id != self.robot_id and in_range(x, y, s.x, s.y, cfg.traffic.comm_radius_m)]

        rays = None
        if scan is not None:
            raw = scan_to_rays(scan.x, scan.y, scan.theta, scan.ranges, scan.angle_min, scan.angle_increment,
                               scan.range_min, scan.range_max)
            near = np.array([[n.x, n.y] for n in neighbours]).reshape(-1, 2)
            rays = exclude_neighbours(raw, near, cfg.robot.footprint_radius_m + cfg.grid.neighbour_margin_m)
            half = cfg.robot.footprint_radius_m
            self.ahead_m = nearest_ahead(scan.ranges, scan.angle_min, scan.angle_increment, half, scan.range_min, 1.0)
            self.behind_m = nearest_ahead(scan.ranges, scan.angle_min, scan.angle_increment, half, scan.range_min, -1.0)

        if self.home is None:
            self.home = self._cell_centre(x, y)
        new_path = None
        if self.task is not None and self.phase != "arrived":
            if self.need_plan or self.route is None or tick - self.route.planned_tick >= self.replan_ticks:
                new_path = self._plan(tick, x, y, neighbours)

        route = self.route
        claim_xy = None
        if route is not None and self.phase == "moving":
            lp = route.planner
            # Advance only to a way-point claimed last tick that the rule still allows.
            cap = lp.index
            if route.claim is not None and route.claim > lp.index and lp.wants_next(x, y, th) and self.rule.advance_ok(
                    self.robot_id, self.priority, lp.path[lp.index], lp.path[lp.index + 1], neighbours):
                cap = lp.index + 1
            target = lp.update(x, y, th, max_index=cap)
            route.claim = None
            nxt = min(len(lp.path) - 1, lp.index + CLAIM_LOOKAHEAD)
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
                self.phase = "arrived"
                self.done_task = route.task.task_id
        else:
            w_prev = w_curr = np.asarray(self.home, dtype=float)

        step = self.controller.step(x, y, th, w_prev, w_curr, speed_factor)
        v, w, reason = step.v, step.w, step.reason
        # The last line of defence: never drive into something the raw scan sees close by.
        stop_at = cfg.robot.footprint_radius_m + cfg.traffic.stop_distance_m
        if v > 0 and self.ahead_m < stop_at:
            v, reason = 0.0, f"safety stop: {self.ahead_m:.2f} m ahead"
        elif v < 0 and self.behind_m < stop_at:
            v, reason = 0.0, f"safety stop: {self.behind_m:.2f} m behind"
        for n in neighbours:
            if n.robot_id < 0:
                v, w, reason = 0.0, 0.0, "a neighbour is silent"

        holds = [[w_curr[0], w_curr[1], self.rho]]
        if claim_xy is not None:
            holds.append([claim_xy[0], claim_xy[1], self.rho])
        task = self.task
        return Decision(v=v, w=w, reason=reason, phase=self.phase, waypoint=(float(w_curr[0]), float(w_curr[1])),
                        claim=claim_xy, set_index=step.set_index, priority=self.priority, rays=rays, path=new_path,
                        goal=(float(task.goal[0]), float(task.goal[1])) if task is not None else None,
                        task_id=self.done_task if self.phase == "arrived" else (task.task_id if task else -1),
                        holds=np.asarray(holds, dtype=np.float32))

    # ------------------------------------------------------------------ helpers
    @property
    def priority(self) -> int:
        """Larger goes first. A robot that is moving outranks a parked one; then the smaller id."""
        return 1 if self.phase == "moving" else 0

    def _neighbour(self, s: RobotStatus) -> Neighbour:
        hold = (float(s.holds[0, 0]), float(s.holds[0, 1])) if len(s.holds) else (s.x, s.y)
        claim = (float(s.holds[1, 0]), float(s.holds[1, 1])) if len(s.holds) > 1 else None
        return Neighbour(robot_id=s.robot_id, x=s.x, y=s.y, hold=hold, claim=claim, priority=s.priority,
                         parked=s.phase in PARKED_PHASES)

    def _cell_centre(self, x: float, y: float) -> tuple[float, float]:
        rc = self.grid.world_to_cell(np.array([[x, y]]))
        c = self.grid.cell_to_world(rc)[0]
        return float(c[0]), float(c[1])

    def _plan(self, tick: int, x: float, y: float, neighbours: list[Neighbour]) -> np.ndarray | None:
        assert self.task is not None
        self.need_plan = False
        start = self.grid.world_to_cell(np.array([[x, y]]))[0]
        goal = self.grid.world_to_cell(np.asarray(self.task.goal, dtype=float).reshape(1, 2))[0]
        extra = self._parked_cost(neighbours)
        result = plan(self.grid.vertices, tuple(start), tuple(goal), extra_cost=extra)
        if not result.ok:
            self.route = None
            self.phase = "blocked"
            self.need_plan = True
            return None
        self.phase = "moving"
        points = path_to_world(self.grid, result.cells)
        planner = LocalPlanner(points, self.design, self.cfg.grid.resolution_m)
        self.route = _Route(task=self.task, cells=np.asarray(result.cells), points=points, planner=planner,
                            planned_tick=tick)
        return points

    def _parked_cost(self, neighbours: list[Neighbour]) -> np.ndarray | None:
        parked = [n for n in neighbours if n.parked]
        if not parked or self.cfg.planner.robot_cost_m <= 0:
            return None
        rows, cols = self.grid.vertices.shape
        extra = np.zeros((rows, cols), dtype=np.float64)
        radius_cells = int(math.ceil(self.rule.separation_m / self.cfg.grid.resolution_m))
        for n in parked:
            r, c = self.grid.world_to_cell(np.array([[n.hold[0], n.hold[1]]]))[0]
            r0, r1 = max(0, r - radius_cells), min(rows, r + radius_cells + 1)
            c0, c1 = max(0, c - radius_cells), min(cols, c + radius_cells + 1)
            extra[r0:r1, c0:c1] += self.cfg.planner.robot_cost_m
        return extra
