"""The simulated world: a pymunk 7 space with unicycle robots, walls, boxes, disks and walkers.

Units are SI throughout (m, s, rad, kg, N). The world is the fleet's clock: one
:meth:`World.step` advances one control period T_s (``cfg.controller.sample_time_s``) in
``cfg.world.physics_substeps`` equal sub-steps.

Robots. Each robot is a dynamic disk (``cfg.robot.footprint_radius_m``) driven through a
pivot joint and a gear joint (both velocity-only: ``max_bias = 0``) by a kinematic control
body whose velocity is set every sub-step (the pattern of pymunk's "tank" example). The
command (v, w) of a period is clamped to U, multiplied by (1 - d_v), (1 - d_w) drawn for
the period, and held; the control body moves along the exact unicycle arc (the chord
velocity of each sub-step), so a free robot follows (4) to rounding. Chipmunk integrates
positions with the velocities solved in the previous sub-step, so the control velocity
set before a sub-step is that of the next one, and a robot that touches nothing at the
start of a period gets its first sub-step's velocity directly; a robot in contact keeps
the velocity the contact solver gave it and answers a new command one sub-step late.

Contacts are physical (never filtered). Every contact that begins between a robot and
something is one :class:`Collision`: a robot touching several wall rectangles at once, or
sliding from one to the next, is one contact with "wall" until it has touched no wall for
longer than a short grace time (two sub-steps by default).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pymunk

from fleet.config import FleetConfig
from fleet.scenario import ObstacleSpec, Scenario
from fleet.unicycle import applied_speeds, chord_velocity, sinc
from simworld.actors import Avoidance, Polyline, Steer, WallClearance, choose_steer, walker_local_time
from simworld.disturbance import DisturbanceSampler
from simworld.raycast import Lidar, SolidRaster, merge_rectangles, world_raster

COLLISION_KINDS = ("robot_robot", "robot_obstacle", "walker_into_stopped_robot")

_CT_ROBOT = 1
_CT_WALL = 2
_CT_BOX = 3
_CT_DISK = 4
_CT_WALKER = 5
_CT_BY_KIND = {"box": _CT_BOX, "disk": _CT_DISK, "walker": _CT_WALKER}


@dataclass(frozen=True)
class RobotTruth:
    """A robot's true pose (m, m, rad in (-pi, pi]) and its actual velocities over the last period.

    ``v`` (m/s) and ``w`` (rad/s) are what odometry over the period measures: the heading
    change over T_s and the forward arc speed that joins the two positions.
    """

    id: int
    x: float
    y: float
    theta: float
    v: float
    w: float


@dataclass(frozen=True)
class ObstacleTruth:
    """A scenario obstacle (``index`` into ``scenario.obstacles``) now: centre (m), velocity (m/s).

    ``radius`` is the disk's or walker's (0 for a box), ``size`` the box's (width, height)
    (0, 0 otherwise).
    """

    index: int
    kind: str
    x: float
    y: float
    radius: float
    size: tuple[float, float]
    present: bool
    vx: float
    vy: float


@dataclass(frozen=True)
class Collision:
    """A contact that began: ``kind`` in COLLISION_KINDS, ``other`` such as "robot:3", "wall",
    "box:2" (index into ``scenario.obstacles``); (x, y) the contact point (m); ``t_s`` the end
    of the sub-step in which it began (s)."""

    kind: str
    robot_id: int
    other: str
    x: float
    y: float
    t_s: float


@dataclass(frozen=True)
class StepResult:
    """What one control period produced: the tick and time reached, contacts begun, (d_v, d_w) used."""

    tick: int
    t_s: float
    collisions: tuple[Collision, ...]
    disturbances: dict[int, tuple[float, float]]


@dataclass
class _Robot:
    id: int
    body: pymunk.Body
    control: pymunk.Body
    shape: pymunk.Circle
    joints: tuple[pymunk.Constraint, ...]
    command: tuple[float, float] = (0.0, 0.0)
    effective: tuple[float, float] = (0.0, 0.0)
    v_meas: float = 0.0
    w_meas: float = 0.0
    #: Shape pairs this robot is touching now (maintained by begin/separate).
    touching: int = 0


@dataclass
class _Obstacle:
    index: int
    spec: ObstacleSpec
    body: pymunk.Body
    shape: pymunk.Shape
    path: Polyline | None
    present: bool = False
    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    # A walker that bumps into a robot turns round (a person does; a kinematic body would
    # otherwise push the robot along its route): its route clock then runs backwards.
    clock0: float = 0.0
    t_anchor: float | None = None
    sign: float = 1.0
    # A walker who sees robots walks its route at a pace (its clock runs at this rate) and
    # stands off it by an offset (m) that changes at a side-step velocity (m/s) from t_offset.
    rate: float = 1.0
    offset0: tuple[float, float] = (0.0, 0.0)
    side_v: tuple[float, float] = (0.0, 0.0)
    t_offset: float = 0.0
    side: float = 0.0
    waited_s: float = 0.0
    # The robots it could touch within the period (the sub-steps check only these).
    close: tuple[int, ...] = ()

    def local_time(self, t: float) -> float:
        """The walker's route clock (s) at world time ``t``."""
        if self.t_anchor is None:
            return walker_local_time(self.spec, t)
        local = self.clock0 + self.sign * self.rate * (t - self.t_anchor)
        assert self.path is not None
        period = 2.0 * self.path.length_m / self.spec.speed if self.spec.speed > 0 else 0.0
        return math.fmod(local, period) + (period if local < 0 else 0.0) if period > 0 else 0.0

    def offset(self, t: float) -> tuple[float, float]:
        """Where the walker stands off its route point (m) at world time ``t``."""
        dt = t - self.t_offset
        return self.offset0[0] + self.side_v[0] * dt, self.offset0[1] + self.side_v[1] * dt

    def turn_round(self, t: float) -> None:
        self.clock0, self.t_anchor, self.sign = self.local_time(t), t, -self.sign

    def steer(self, t: float, pace: float, side_v: tuple[float, float]) -> None:
        """From world time ``t`` on: the clock runs at ``pace``, the offset changes at ``side_v`` (m/s)."""
        self.clock0, self.t_anchor, self.rate = self.local_time(t), t, pace
        ox, oy = self.offset(t)
        # Back on the route means exactly on it (the blind walker's path from there on).
        if math.hypot(ox, oy) < 1e-9:
            ox = oy = 0.0
        self.offset0, self.side_v, self.t_offset = (ox, oy), side_v, t


@dataclass
class _Scene:
    """The scan targets at one tick: every robot's disk, circles and boxes of obstacles."""

    robot_ids: list[int]
    robot_xy: np.ndarray
    circle_xy: np.ndarray
    circle_r: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    index: dict[int, int] = field(default_factory=dict)


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


class World:
    """The ground truth of one experiment; see the module docstring for the model.

    ``rng`` is split into two independent streams (disturbances, LiDAR noise), so that
    the trajectories do not depend on how often anyone scans. Extra arguments (not in the
    configuration): ``disturbance_mode`` ("uniform" or "corners"), ``robot_mass_kg`` (a
    TurtleBot3 Waffle is 1.8 kg), ``traction_mu`` and ``wheel_track_m`` (the largest push
    mu m g (N) and turning torque of the drive), ``friction`` (Coulomb coefficient of every
    shape against another; pymunk multiplies the two), ``contact_grace_s`` (a contact that
    ends and begins again within this time is the same contact; default two sub-steps),
    ``stopped_eps`` (a commanded |v| (m/s) and |w| (rad/s) below this is "stopped"),
    ``too_close_value`` (the scan value of a hit nearer than range_min), ``avoidance`` (how
    walkers get round robots when ``cfg.world.walkers_avoid_robots``; default
    :class:`simworld.actors.Avoidance`).
    """

    def __init__(self, scenario: Scenario, occupancy: Any, cfg: FleetConfig, rng: np.random.Generator, *,
                 disturbance_mode: str = "uniform", robot_mass_kg: float = 1.8, friction: float = 0.5,
                 stopped_eps: float = 1e-3, too_close_value: float = -math.inf, traction_mu: float = 1.0,
                 wheel_track_m: float = 0.287, contact_grace_s: float | None = None,
                 avoidance: Avoidance | None = None) -> None:
        self._cfg = cfg
        self._scenario = scenario
        self.tick = 0
        self.t_s = 0.0
        self._period_s = float(cfg.controller.sample_time_s)
        self._substeps = int(cfg.world.physics_substeps)
        self._dt = self._period_s / self._substeps
        self._radius = float(cfg.robot.footprint_radius_m)
        self._v_max = float(cfg.robot.v_max_mps)
        self._w_max = float(cfg.robot.w_max_radps)
        self._stopped_eps = float(stopped_eps)
        self._friction = float(friction)
        rng_dist, rng_lidar = rng.spawn(2)
        self._lidar_rng = rng_lidar
        self._sampler = DisturbanceSampler(rng_dist, cfg.disturbance.eps_v, cfg.disturbance.eps_w, disturbance_mode)

        self.raster: SolidRaster = world_raster(occupancy, scenario.unknown_is_open)
        self.lidar = Lidar(self.raster, cfg.lidar.n_rays, cfg.lidar.range_min_m, cfg.lidar.range_max_m,
                           cfg.lidar.noise_std_m, too_close_value=too_close_value)

        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        # Chipmunk's defaults are in pixels; in metres 0.1 would let bodies sink 10 cm.
        space.collision_slop = 1e-3
        space.iterations = 10
        self._space = space
        self._labels: dict[pymunk.Shape, str] = {}
        self._shape_robot: dict[pymunk.Shape, _Robot] = {}

        self.rectangles = merge_rectangles(self.raster.solid)
        res = self.raster.resolution_m
        x0, y0 = self.raster.origin_xy_m
        # A rotated map's rectangles are turned about the raster's corner, as its cells are.
        cy, sy = math.cos(self.raster.yaw_rad), math.sin(self.raster.yaw_rad)
        walls = []
        for r0, c0, r1, c1 in self.rectangles.tolist():
            corners = [(c0 * res, r0 * res), (c1 * res, r0 * res), (c1 * res, r1 * res), (c0 * res, r1 * res)]
            if self.raster.yaw_rad == 0.0:
                verts = [(x0 + u, y0 + v) for u, v in corners]
            else:
                verts = [(x0 + cy * u - sy * v, y0 + sy * u + cy * v) for u, v in corners]
            poly = pymunk.Poly(space.static_body, verts)
            poly.collision_type = _CT_WALL
            poly.friction = self._friction
            poly.elasticity = 0.0
            walls.append(poly)
            self._labels[poly] = "wall"
        space.add(*walls)

        # The wheels push with at most the traction force mu m g (the tank example's
        # "emulate friction"), and turn the body with that force at half the wheel track.
        # A free robot never needs it (it gets its velocity directly at the period start);
        # against an obstacle or another robot it is how hard it pushes.
        self._max_force = traction_mu * robot_mass_kg * 9.81
        self._max_torque = self._max_force * 0.5 * wheel_track_m
        self._robot_mass = float(robot_mass_kg)
        self._robots: dict[int, _Robot] = {}
        for spec in sorted(scenario.robots, key=lambda r: r.id):
            self._add_robot(spec.id, *spec.pose)

        self._obstacles: list[_Obstacle] = []
        for i, ob_spec in enumerate(scenario.obstacles):
            self._obstacles.append(self._make_obstacle(i, ob_spec))
        # Walkers who see robots (the blind ones, for stress tests, walk into them).
        self._avoid: Avoidance | None = None
        self._walls: WallClearance | None = None
        if cfg.world.walkers_avoid_robots and any(ob.path is not None for ob in self._obstacles):
            self._avoid = avoidance or Avoidance()
            self._walls = WallClearance.from_solid(self.raster.solid, self.raster.resolution_m,
                                                   self.raster.origin_xy_m, self.raster.yaw_rad)

        self._contacts: dict[tuple[int, str], int] = {}
        # A robot sliding along a wall made of several rectangles loses touch for a single
        # sub-step where it passes an inner corner (Chipmunk has no edge chains); that
        # flicker is not a new collision.
        self._grace_s = 2.0 * self._dt if contact_grace_s is None else float(contact_grace_s)
        self._ended: dict[tuple[int, str], float] = {}
        self._pending: list[Collision] = []
        self._counts = {k: 0 for k in COLLISION_KINDS}
        self._robot_counts: dict[int, int] = {}
        self._t_contact = 0.0
        for ct in (_CT_ROBOT, _CT_WALL, _CT_BOX, _CT_DISK, _CT_WALKER):
            space.on_collision(_CT_ROBOT, ct, begin=self._on_begin, separate=self._on_separate)
        self._update_actors(0.0, None)
        self._scene: _Scene | None = None

    # ----------------------------------------------------------------------------- robots
    def _add_robot(self, rid: int, x: float, y: float, theta: float) -> None:
        moment = pymunk.moment_for_circle(self._robot_mass, 0.0, self._radius)
        body = pymunk.Body(self._robot_mass, moment)
        body.position = (x, y)
        body.angle = theta
        shape = pymunk.Circle(body, self._radius)
        shape.collision_type = _CT_ROBOT
        shape.friction = self._friction
        shape.elasticity = 0.0
        # A group of its own: contacts are unaffected, and a query filtered by the group
        # (see robot_filter) skips the robot's own body.
        shape.filter = pymunk.ShapeFilter(group=rid)
        control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        control.position = (x, y)
        control.angle = theta
        pivot = pymunk.PivotJoint(control, body, (0.0, 0.0), (0.0, 0.0))
        pivot.max_bias = 0.0
        pivot.max_force = self._max_force
        gear = pymunk.GearJoint(control, body, 0.0, 1.0)
        gear.max_bias = 0.0
        gear.max_force = self._max_torque
        self._space.add(body, shape, control, pivot, gear)
        robot = _Robot(id=rid, body=body, control=control, shape=shape, joints=(pivot, gear))
        self._robots[rid] = robot
        self._shape_robot[shape] = robot
        self._labels[shape] = f"robot:{rid}"

    @property
    def space(self) -> pymunk.Space:
        """The pymunk space (for inspection and benchmarks; stepping it directly breaks the model)."""
        return self._space

    def robot_filter(self, robot_id: int) -> pymunk.ShapeFilter:
        """A query filter that ignores the robot's own body."""
        return pymunk.ShapeFilter(group=robot_id)

    def robot_ids(self) -> list[int]:
        """The ids of the robots in the world, ascending."""
        return sorted(self._robots)

    def remove_robot(self, robot_id: int) -> None:
        """Take a robot out of the world (its open contacts end)."""
        robot = self._robots.pop(robot_id)
        self._space.remove(robot.shape, robot.body, *robot.joints, robot.control)
        del self._shape_robot[robot.shape]
        del self._labels[robot.shape]
        self._scene = None

    def reset_robot(self, robot_id: int, x: float, y: float, theta: float) -> None:
        """Put a robot at a pose (m, m, rad) at rest; contacts there begin on the next step."""
        robot = self._robots[robot_id]
        for body in (robot.body, robot.control):
            body.position = (x, y)
            body.angle = theta
            body.velocity = (0.0, 0.0)
            body.angular_velocity = 0.0
        self._space.reindex_shapes_for_body(robot.body)
        robot.command = robot.effective = (0.0, 0.0)
        robot.v_meas = robot.w_meas = 0.0
        self._scene = None

    def truth(self, robot_id: int) -> RobotTruth:
        """The robot's true state now."""
        r = self._robots[robot_id]
        p = r.body.position
        return RobotTruth(id=r.id, x=float(p.x), y=float(p.y), theta=_wrap(r.body.angle), v=r.v_meas, w=r.w_meas)

    # -------------------------------------------------------------------------- obstacles
    def _make_obstacle(self, index: int, spec: ObstacleSpec) -> _Obstacle:
        path = None
        if spec.kind == "walker":
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            path = Polyline.from_route(spec.route)
            body.position = path.points[0]
            shape: pymunk.Shape = pymunk.Circle(body, spec.radius)
        elif spec.kind == "disk":
            body = pymunk.Body(body_type=pymunk.Body.STATIC)
            body.position = spec.center
            shape = pymunk.Circle(body, spec.radius)
        elif spec.kind == "box":
            body = pymunk.Body(body_type=pymunk.Body.STATIC)
            body.position = spec.center
            shape = pymunk.Poly.create_box(body, spec.size, 0.0)
        else:
            raise ValueError(f"unknown obstacle kind {spec.kind!r}")
        shape.collision_type = _CT_BY_KIND[spec.kind]
        shape.friction = self._friction
        shape.elasticity = 0.0
        self._labels[shape] = f"{spec.kind}:{index}"
        return _Obstacle(index=index, spec=spec, body=body, shape=shape, path=path,
                         x=float(body.position.x), y=float(body.position.y))

    def _update_actors(self, t: float, dt: float | None) -> None:
        """Presence at time t (s); walkers placed at t and, if dt is given, set to reach t + dt."""
        for ob in self._obstacles:
            present = ob.spec.present_at(t)
            if present != ob.present:
                if present:
                    self._space.add(ob.body, ob.shape)
                else:
                    self._space.remove(ob.shape, ob.body)
                ob.present = present
            if ob.path is not None:
                x, y, vx, vy = self._walker_at(ob, t)
                ob.x, ob.y, ob.vx, ob.vy = x, y, vx, vy
                if dt is not None:
                    # The chord velocity lands exactly on the route at the end of the
                    # sub-step, also across a turn.
                    x1, y1, _, _ = self._walker_at(ob, t + dt)
                    if ob.close and present and self._closes_in(ob.close, x, y, x1, y1, ob.spec.radius, dt):
                        # The last word: a walker who sees robots does not step into one.
                        ob.steer(t, 0.0, (0.0, 0.0))
                        x1, y1, _, _ = self._walker_at(ob, t + dt)
                    vx, vy = (x1 - x) / dt, (y1 - y) / dt
                ob.body.position = (x, y)
                ob.body.velocity = (vx, vy)

    def _walker_at(self, ob: _Obstacle, t: float) -> tuple[float, float, float, float]:
        """A walker's position (m) and velocity (m/s) at world time ``t``: its route point, paced and offset."""
        assert ob.path is not None
        x, y, vx, vy = ob.path.ping_pong(ob.spec.speed, ob.local_time(t))
        if ob.rate == 1.0 and ob.offset0 == (0.0, 0.0) and ob.side_v == (0.0, 0.0):
            return x, y, ob.sign * vx, ob.sign * vy
        ox, oy = ob.offset(t)
        k = ob.sign * ob.rate
        return x + ox, y + oy, k * vx + ob.side_v[0], k * vy + ob.side_v[1]

    def _closes_in(self, ids: tuple[int, ...], x: float, y: float, x1: float, y1: float, radius: float,
                   dt: float) -> bool:
        """Whether a walker moving from (x, y) to (x1, y1) over dt (s) comes too near one of the robots ``ids``."""
        assert self._avoid is not None
        gap = radius + self._radius + self._avoid.hard_gap_m
        for rid in ids:
            r = self._robots.get(rid)
            if r is None:
                continue
            p, v = r.body.position, r.body.velocity
            qx1, qy1 = p.x + v.x * dt, p.y + v.y * dt
            d1 = math.hypot(x1 - qx1, y1 - qy1)
            if d1 < gap and d1 < math.hypot(x - p.x, y - p.y):
                return True
        return False

    def _steer_walkers(self, t: float) -> None:
        """Each present walker's pace and side-step for the period from ``t`` (s); see :func:`choose_steer`."""
        assert self._avoid is not None
        params = self._avoid
        ids = self.robot_ids()
        xy = np.array([tuple(self._robots[i].body.position) for i in ids], dtype=np.float64).reshape(-1, 2)
        vel = np.array([tuple(self._robots[i].body.velocity) for i in ids], dtype=np.float64).reshape(-1, 2)
        for ob in self._obstacles:
            if ob.path is None or not ob.present or ob.spec.speed <= 0.0:
                continue
            x, y, _, _ = self._walker_at(ob, t)
            _, _, rvx, rvy = ob.path.ping_pong(ob.spec.speed, ob.local_time(t))
            # Only robots that could come within reach over the horizon matter.
            reach = (ob.spec.speed + self._v_max) * params.horizon_s + ob.spec.radius + self._radius + params.margin_m
            near = np.hypot(xy[:, 0] - x, xy[:, 1] - y) <= reach if len(ids) else np.zeros(0, dtype=bool)
            offset = ob.offset(t)
            # Within a period nobody moves farther than its top speed allows (a side-step is
            # at most side_speed_ratio of the route speed across it).
            within = (ob.spec.speed * (1.0 + params.side_speed_ratio) + 2.0 * self._v_max) * self._period_s
            touch = ob.spec.radius + self._radius + params.hard_gap_m + within
            dist = np.hypot(xy[:, 0] - x, xy[:, 1] - y) if len(ids) else np.zeros(0)
            ob.close = tuple(rid for rid, d in zip(ids, dist.tolist()) if d <= touch)
            if not near.any() and offset == (0.0, 0.0) and ob.rate == 1.0 and ob.side_v == (0.0, 0.0):
                ob.waited_s = 0.0
                continue
            choice: Steer = choose_steer((x, y), offset, (ob.sign * rvx, ob.sign * rvy), ob.spec.speed,
                                         ob.spec.radius, xy[near], vel[near], self._radius, self._period_s, params,
                                         self._walls, ob.side)
            ob.waited_s = ob.waited_s + self._period_s if choice.waits else 0.0
            if choice.side_vx or choice.side_vy:
                ux, uy = ob.sign * rvx, ob.sign * rvy
                ob.side = 1.0 if ux * choice.side_vy - uy * choice.side_vx > 0 else -1.0
            elif offset == (0.0, 0.0):
                ob.side = 0.0
            if (choice.pace, choice.side_vx, choice.side_vy) != (ob.rate, *ob.side_v) or offset != (0.0, 0.0):
                ob.steer(t, choice.pace, (choice.side_vx, choice.side_vy))
            if ob.waited_s >= params.patience_s:
                # Nobody waits for ever: walk back the way it came.
                ob.turn_round(t)
                ob.waited_s = 0.0

    def obstacles(self) -> list[ObstacleTruth]:
        """Every scenario obstacle now (present or not), in scenario order."""
        out = []
        for ob in self._obstacles:
            moving = ob.present and ob.path is not None
            out.append(ObstacleTruth(index=ob.index, kind=ob.spec.kind, x=ob.x, y=ob.y, radius=float(ob.spec.radius),
                                     size=(float(ob.spec.size[0]), float(ob.spec.size[1])), present=ob.present,
                                     vx=ob.vx if moving else 0.0, vy=ob.vy if moving else 0.0))
        return out

    # ------------------------------------------------------------------------- collisions
    def _on_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        a, b = arbiter.shapes
        robot = self._shape_robot[a]
        robot.touching += 1
        other_robot = self._shape_robot.get(b)
        if other_robot is not None:
            other_robot.touching += 1
            low, high = sorted((robot.id, other_robot.id))
            key = (low, f"robot:{high}")
            kind = "robot_robot"
        else:
            label = self._labels[b]
            key = (robot.id, label)
            stopped = abs(robot.command[0]) < self._stopped_eps and abs(robot.command[1]) < self._stopped_eps
            kind = "walker_into_stopped_robot" if b.collision_type == _CT_WALKER and stopped else "robot_obstacle"
            if b.collision_type == _CT_WALKER and self._contacts.get(key, 0) == 0:
                walker = self._obstacles[int(label.split(":")[1])]
                walker.turn_round(self._t_contact)
        n = self._contacts.get(key, 0)
        self._contacts[key] = n + 1
        ended = self._ended.pop(key, None)
        if n == 0 and (ended is None or self._t_contact - ended > self._grace_s + 1e-9):
            points = arbiter.contact_point_set.points
            if points:
                px, py = points[0].point_a
            else:
                px, py = robot.body.position
            self._pending.append(Collision(kind=kind, robot_id=key[0], other=key[1], x=float(px), y=float(py),
                                           t_s=self._t_contact))
            self._counts[kind] += 1
            self._robot_counts[robot.id] = self._robot_counts.get(robot.id, 0) + 1
            if other_robot is not None:
                self._robot_counts[other_robot.id] = self._robot_counts.get(other_robot.id, 0) + 1

    def _on_separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        a, b = arbiter.shapes
        robot = self._shape_robot.get(a)
        other_robot = self._shape_robot.get(b)
        if robot is None:
            return
        robot.touching -= 1
        if other_robot is not None:
            other_robot.touching -= 1
            low, high = sorted((robot.id, other_robot.id))
            key = (low, f"robot:{high}")
        else:
            key = (robot.id, self._labels[b])
        n = self._contacts.get(key, 0) - 1
        if n > 0:
            self._contacts[key] = n
        else:
            self._contacts.pop(key, None)
            self._ended[key] = self._t_contact

    def collision_counts(self) -> dict[str, int]:
        """Collisions begun since the start, by kind (every kind listed)."""
        return dict(self._counts)

    def robot_collisions(self, robot_id: int) -> int:
        """Collisions begun since the start that involve this robot (a robot-robot one counts for both)."""
        return self._robot_counts.get(robot_id, 0)

    # ------------------------------------------------------------------------------- step
    def step(self, commands: Mapping[int, tuple[float, float]]) -> StepResult:
        """Advance one control period with the commands (v m/s, w rad/s) held over it.

        A robot missing from ``commands`` gets (0, 0); commands for unknown ids are ignored;
        a command is clamped to U (|v| <= v_max, |w| <= w_max), a non-finite one is (0, 0).
        """
        dt = self._dt
        ids = self.robot_ids()
        disturbances = self._sampler.sample(ids)
        starts: dict[int, tuple[float, float, float]] = {}
        for rid in ids:
            r = self._robots[rid]
            v, w = commands.get(rid, (0.0, 0.0))
            v, w = float(v), float(w)
            if not (math.isfinite(v) and math.isfinite(w)):
                v, w = 0.0, 0.0
            v = min(max(v, -self._v_max), self._v_max)
            w = min(max(w, -self._w_max), self._w_max)
            d_v, d_w = disturbances[rid]
            r.command = (v, w)
            r.effective = applied_speeds(v, w, d_v, d_w)
            p = r.body.position
            starts[rid] = (float(p.x), float(p.y), float(r.body.angle))
            r.control.position = p
            if r.touching == 0:
                r.body.velocity = chord_velocity(r.body.angle, r.effective[0], r.effective[1], dt)
                r.body.angular_velocity = r.effective[1]
        self._pending = []
        t0 = self.tick * self._period_s
        if self._avoid is not None:
            self._steer_walkers(t0)
        for j in range(self._substeps):
            t = t0 + j * dt
            self._update_actors(t, dt)
            for rid in ids:
                r = self._robots[rid]
                ve, we = r.effective
                # Heading at the start of the next sub-step (positions move before the solve).
                theta_next = r.body.angle + r.body.angular_velocity * dt
                r.control.velocity = chord_velocity(theta_next, ve, we, dt)
                r.control.angular_velocity = we
            self._t_contact = t + dt
            self._space.step(dt)
        self.tick += 1
        self.t_s = self.tick * self._period_s
        self._update_actors(self.t_s, None)
        for rid in ids:
            r = self._robots[rid]
            x0, y0, a0 = starts[rid]
            p = r.body.position
            dth = float(r.body.angle) - a0
            mid = a0 + 0.5 * dth
            r.w_meas = dth / self._period_s
            r.v_meas = ((p.x - x0) * math.cos(mid) + (p.y - y0) * math.sin(mid)) / (self._period_s * sinc(0.5 * dth))
        self._scene = None
        return StepResult(tick=self.tick, t_s=self.t_s, collisions=tuple(self._pending), disturbances=disturbances)

    # ------------------------------------------------------------------------------- scan
    def _build_scene(self) -> _Scene:
        ids = self.robot_ids()
        robot_xy = np.array([tuple(self._robots[i].body.position) for i in ids], dtype=np.float64).reshape(-1, 2)
        cxy, cr, lo, hi = [], [], [], []
        for ob in self._obstacles:
            if not ob.present:
                continue
            if ob.spec.kind == "box":
                hw, hh = 0.5 * ob.spec.size[0], 0.5 * ob.spec.size[1]
                lo.append((ob.x - hw, ob.y - hh))
                hi.append((ob.x + hw, ob.y + hh))
            else:
                cxy.append((ob.x, ob.y))
                cr.append(ob.spec.radius)
        return _Scene(robot_ids=ids, robot_xy=robot_xy, circle_xy=np.array(cxy, dtype=np.float64).reshape(-1, 2),
                      circle_r=np.array(cr, dtype=np.float64), box_lo=np.array(lo, dtype=np.float64).reshape(-1, 2),
                      box_hi=np.array(hi, dtype=np.float64).reshape(-1, 2), index={rid: k for k, rid in enumerate(ids)})

    def scan(self, robot_id: int) -> np.ndarray:
        """The robot's LiDAR scan now: float32 ranges (m), bearing l * 2 pi / n_rays from its heading.

        Ranges lie in [range_min, range_max] with Gaussian noise; +inf where nothing lies
        within range_max; ``too_close_value`` (-inf) where the first thing is nearer than
        range_min. It sees walls, present boxes, disks and walkers, and the other robots as
        disks of the footprint radius; its own body is not seen.
        """
        if self._scene is None:
            self._scene = self._build_scene()
        scene = self._scene
        r = self._robots[robot_id]
        p = r.body.position
        x, y = float(p.x), float(p.y)
        others = np.ones(len(scene.robot_ids), dtype=bool)
        others[scene.index[robot_id]] = False
        cxy = np.concatenate([scene.robot_xy[others], scene.circle_xy])
        cr = np.concatenate([np.full(int(others.sum()), self._radius), scene.circle_r])
        if cxy.shape[0]:
            # Circles wholly beyond range_max cannot be hit; dropping them keeps the (rays x
            # circles) arrays small in a big fleet.
            near = np.hypot(cxy[:, 0] - x, cxy[:, 1] - y) - cr <= self.lidar.range_max_m
            cxy, cr = cxy[near], cr[near]
        return self.lidar.scan(x, y, float(r.body.angle), cxy, cr, scene.box_lo, scene.box_hi, self._lidar_rng)
