"""A TurtleBot3 emulator on rmw_zenoh keys: the simworld physics seen as ROS 2 robots.

Each robot of the scenario becomes a ROS node ``turtlebot3_node`` in namespace
``/robot_N`` (the multi-robot TurtleBot3 layout) that, like the real robot's bringup,

- publishes ``odom`` (nav_msgs/Odometry, frame ``robot_N/odom``, child
  ``robot_N/base_footprint``) every control period, the pose relative to where the robot
  started (a TurtleBot3's odometry starts at zero where it boots);
- publishes ``scan`` (sensor_msgs/LaserScan, frame ``robot_N/base_scan``, sensor-data QoS)
  at the LiDAR rate, angle_min 0 and 2 pi / n increments as the LDS does;
- takes ``cmd_vel`` (geometry_msgs/Twist, or TwistStamped) and holds the last command,
  stopping the robot when none came for ``world.cmd_timeout_s`` (the simworld watchdog);

all CDR-encoded on the keys rmw_zenoh uses (see :mod:`fleet.runtime.rmw_zenoh`), stamped
with ``clock()`` (the wall clock, as a real robot's ROS time). It is a ROS-shaped peer for
tests of ``fleet robot --ros2``: it neither reads nor writes any fleet key.

:class:`Tb3Core` is pure (World in, ROS messages out); :func:`run_tb3_emulator` is the edge.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from fleet.config import FleetConfig
from simworld.physics import World
from fleet.ros2 import rmw, types as T
from fleet.runtime.rmw_zenoh import Received, RosNode

if TYPE_CHECKING:
    import zenoh


def robot_namespace(robot_id: int) -> str:
    """The ROS namespace the emulator gives robot ``robot_id``."""
    return f"/robot_{robot_id}"


def relative(origin: tuple[float, float, float], pose: tuple[float, float, float]) -> tuple[float, float, float]:
    """``pose`` (in the map) expressed in the frame at ``origin`` (in the map)."""
    ox, oy, oth = origin
    dx, dy = pose[0] - ox, pose[1] - oy
    c, s = math.cos(oth), math.sin(oth)
    return c * dx + s * dy, -s * dx + c * dy, math.remainder(pose[2] - oth, 2 * math.pi)


@dataclass
class CmdSlot:
    v: float = 0.0
    w: float = 0.0
    at_s: float = -math.inf  # clock time the command arrived


@dataclass
class Tb3Core:
    """The emulated robots of ``world``: ROS messages of its state, commands into its step."""

    world: World
    cfg: FleetConfig
    origins: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    slots: dict[int, CmdSlot] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for rid in self.world.robot_ids():
            t = self.world.truth(rid)
            self.origins.setdefault(rid, (t.x, t.y, t.theta))
            self.slots.setdefault(rid, CmdSlot())

    @property
    def scan_every(self) -> int:
        return max(1, round(1.0 / (self.cfg.lidar.rate_hz * self.cfg.controller.sample_time_s)))

    def odometry(self, rid: int, t_s: float) -> Any:

        truth = self.world.truth(rid)
        x, y, th = relative(self.origins[rid], (truth.x, truth.y, truth.theta))
        p = robot_namespace(rid).strip("/")
        return T.odometry(t_s, f"{p}/odom", f"{p}/base_footprint", x, y, th, truth.v, truth.w)

    def laser_scan(self, rid: int, t_s: float) -> Any:

        ranges = self.world.scan(rid)
        lid = self.cfg.lidar
        return T.laser_scan(t_s, f"{robot_namespace(rid).strip('/')}/base_scan", 0.0, 2 * math.pi / len(ranges),
                            lid.range_min_m, lid.range_max_m, ranges, scan_time_s=1.0 / lid.rate_hz)

    def on_cmd(self, rid: int, msg: Any, now_s: float) -> None:
        """A Twist or TwistStamped for robot ``rid`` arrived at ``now_s``."""
        tw = msg.twist if hasattr(msg, "twist") else msg
        slot = self.slots.get(rid)
        if slot is not None:
            slot.v, slot.w, slot.at_s = float(tw.linear.x), float(tw.angular.z), now_s

    def commands(self, now_s: float) -> dict[int, tuple[float, float]]:
        """The commands held over the next period: the last one, unless it is too old."""
        out = {}
        for rid, s in self.slots.items():
            if now_s - s.at_s < self.cfg.world.cmd_timeout_s:
                out[rid] = (s.v, s.w)
        return out


@dataclass
class EmulatorResult:
    ticks: int = 0
    collisions: int = 0
    final: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # map poses at the end


def run_tb3_emulator(session: zenoh.Session, world: World, cfg: FleetConfig, stop: threading.Event,
                     log: logging.Logger, *, domain_id: int = 0, cmd_stamped: bool = False, distro: str = "jazzy",
                     duration_s: float = math.inf, clock: Callable[[], float] = time.time,
                     wall_clock: Callable[[], float] = time.monotonic,
                     on_tick: Callable[[World], None] | None = None) -> EmulatorResult:
    """Emulate every robot of ``world`` on ``session`` at the wall-clock pace until ``stop``
    or ``duration_s`` simulated seconds."""
    core = Tb3Core(world, cfg)
    dt = cfg.controller.sample_time_s
    nodes: dict[int, RosNode] = {}
    odom_pub: dict[int, Any] = {}
    scan_pub: dict[int, Any] = {}
    result = EmulatorResult()
    lock = threading.Lock()
    try:
        for rid in world.robot_ids():
            n = RosNode(session, domain_id, robot_namespace(rid), "turtlebot3_node", distro=distro, log=log,
                        clock=clock)
            nodes[rid] = n
            odom_pub[rid] = n.publisher("odom", T.ODOMETRY)
            scan_pub[rid] = n.publisher("scan", T.LASER_SCAN, rmw.SENSOR_DATA)

            def on_cmd(r: Received, rid: int = rid) -> None:
                with lock:
                    core.on_cmd(rid, r.msg, wall_clock())

            n.subscribe("cmd_vel", T.TWIST_STAMPED if cmd_stamped else T.TWIST, on_cmd)
        log.info("tb3 emulator: %d robots on domain %d (%s)", len(nodes), domain_id,
                 ", ".join(robot_namespace(r) for r in nodes))
        t0 = wall_clock()
        n_ticks = round(duration_s / dt) if math.isfinite(duration_s) else None
        while not stop.is_set() and (n_ticks is None or world.tick < n_ticks):
            k = world.tick
            t_ros = clock()
            for rid in world.robot_ids():
                if k % core.scan_every == 0:
                    scan_pub[rid].put(core.laser_scan(rid, t_ros))
                odom_pub[rid].put(core.odometry(rid, t_ros))
            target = t0 + (k + 1) * dt
            while not stop.is_set() and wall_clock() < target:
                time.sleep(min(0.005, max(0.0, target - wall_clock())))
            with lock:
                commands = core.commands(wall_clock())
            step = world.step(commands)
            for c in step.collisions:
                result.collisions += 1
                log.warning("collision %s: robot %d with %s at (%.2f, %.2f)", c.kind, c.robot_id, c.other, c.x, c.y)
            if on_tick is not None:
                on_tick(world)
        result.ticks = world.tick
        for rid in world.robot_ids():
            t = world.truth(rid)
            result.final[rid] = (t.x, t.y, t.theta)
        return result
    finally:
        for n in nodes.values():
            n.close()
