"""The robot agent's link to a ROS 2 robot over rmw_zenoh (``fleet robot --ros2 NAMESPACE``).

An adapter, so that the robot's own process (:func:`robot_agent.node.run_robot`: replica,
planner, traffic rule, controller) runs unchanged: it reads the robot's
``sensor_msgs/LaserScan`` and ``nav_msgs/Odometry`` from their rmw_zenoh keys and publishes
what the simulated world would, into the fleet's namespace:

- per control period, on the first odometry of tick ``k = floor(t / T_s)`` (``t`` the
  odometry stamp less :attr:`Ros2Link.epoch_s`): a :class:`~fleet.messages.Scan` (if a scan
  came since the last tick) and a realtime :class:`~fleet.messages.Clock` carrying the
  robot's state (``lockstep`` false: there is no world process with ROS robots; every
  adapter's clock says the same tick for the same time and carries its own robot's row);
- each :class:`~fleet.messages.Command` of this robot goes out at once as
  ``geometry_msgs/Twist`` (or ``TwistStamped``) on the robot's ``cmd_vel``; when the
  commands stop for ``world.cmd_timeout_s`` (the robot process is gone or stuck), and when
  the adapter stops, it sends a zero twist, since a TurtleBot3 keeps its last command.

Poses: odometry is in the robot's ``odom`` frame; the fleet's map frame holds the odom
frame at :attr:`Ros2Link.odom_origin` (the pose the robot booted at, REP-105 ``map -> odom``
held fixed: no localisation correction). The scan's pose is the odometry nearest its stamp,
with the laser's mounting offset :attr:`Ros2Link.laser_offset` applied.

:class:`Ros2IoCore` is pure (no Zenoh, no clocks); :func:`run_ros2_io` is the edge.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from fleet.config import FleetConfig
from fleet.errors import FleetError
from fleet.messages import Clock, Command, Message, Scan, key_of
from fleet.ros2 import rmw, types as T
from fleet.ros2.types import time_s, yaw_of
from fleet.runtime.node import Node
from fleet.runtime.rmw_zenoh import Received, RosNode

if TYPE_CHECKING:
    import zenoh

#: Fleet time is ROS time less this (fleet stamps are at most 1e9 s): 2023-11-14T22:13:20Z.
WALL_EPOCH_S = 1_700_000_000.0
#: Odometry kept to find the pose nearest a scan's stamp (a TurtleBot3 sends ~30 Hz).
ODOM_HISTORY = 16


@dataclass(frozen=True)
class Ros2Link:
    """How one fleet robot maps onto one ROS 2 robot.

    ``namespace``: the robot's ROS namespace (``/`` for none); ``odom_origin``: the pose
    (x m, y m, yaw rad) of its odom frame in the fleet map; ``laser_offset``: the laser's
    pose in the robot's base frame; ``epoch_s``: subtracted from ROS stamps (``None``: 0 for
    simulated time, stamps below 1e9 s, else :data:`WALL_EPOCH_S`).
    """
    robot_id: int
    namespace: str = "/"
    domain_id: int = 0
    distro: str = "jazzy"
    cmd_stamped: bool = False
    scan_topic: str = "scan"
    odom_topic: str = "odom"
    cmd_topic: str = "cmd_vel"
    odom_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    laser_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    epoch_s: float | None = None

    def __post_init__(self) -> None:
        if self.robot_id < 1:
            raise FleetError(f"must be a positive integer, got {self.robot_id}", field="--id")
        if self.distro not in ("jazzy", "humble"):
            raise FleetError(f"must be jazzy or humble, got {self.distro!r}", field="--ros2-distro")
        if not 0 <= self.domain_id <= 232:
            raise FleetError(f"a ROS domain id is 0..232, got {self.domain_id}", field="--ros2-domain")


def compose(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """Pose ``b`` given in frame ``a``, expressed in ``a``'s parent (SE(2) product)."""
    ax, ay, ath = a
    bx, by, bth = b
    c, s = math.cos(ath), math.sin(ath)
    return ax + c * bx - s * by, ay + s * bx + c * by, math.remainder(ath + bth, 2 * math.pi)


def odom_pose(odom: Any) -> tuple[float, float, float]:
    """(x, y, yaw) of a nav_msgs/Odometry's pose."""
    p = odom.pose.pose
    return float(p.position.x), float(p.position.y), yaw_of(p.orientation)


def clean_ranges(ranges: np.ndarray, range_min: float, range_max: float) -> np.ndarray:
    """Ranges as the fleet reads them (float32, m): a reading outside [range_min, range_max]
    or NaN (a TurtleBot3's LDS sends 0.0 for no return) is ``inf``; ``-inf`` (REP-117 "too
    close") is kept."""
    r = np.asarray(ranges, dtype=np.float32).copy()
    bad = np.isnan(r) | (r > range_max) | ((r < range_min) & (r != -np.inf))
    r[bad] = np.inf
    return r


@dataclass
class Ros2IoCore:
    """ROS messages in, fleet messages out; pure bookkeeping, see the module docstring."""

    link: Ros2Link
    dt_s: float
    seq: int = 0
    last_tick: int = -1
    epoch: float | None = None
    _odoms: collections.deque[tuple[float, tuple[float, float, float], float, float]] = field(
        default_factory=lambda: collections.deque(maxlen=ODOM_HISTORY))
    _scan: Any = None
    scans_dropped: int = 0

    def _t(self, stamp: Any) -> float:

        t = time_s(stamp)
        if self.epoch is None:
            self.epoch = self.link.epoch_s if self.link.epoch_s is not None else (0.0 if t < 1e9 else WALL_EPOCH_S)
        return t - self.epoch

    def on_scan(self, msg: Any) -> None:
        """Keep the newest scan; it goes out with the next tick's state."""
        if self._scan is not None:
            self.scans_dropped += 1
        self._scan = msg

    def on_odom(self, msg: Any) -> list[tuple[str, Message]]:
        """The fleet messages (key suffix, message) this odometry completes; empty unless it
        starts a new tick."""
        t = self._t(msg.header.stamp)
        pose = compose(self.link.odom_origin, odom_pose(msg))
        v = float(msg.twist.twist.linear.x)
        w = float(msg.twist.twist.angular.z)
        self._odoms.append((t, pose, v, w))
        k = math.floor(t / self.dt_s + 1e-9)
        if t < 0 or k <= self.last_tick:
            return []
        self.last_tick = k
        rid = self.link.robot_id
        out: list[tuple[str, Message]] = []
        scan = self._scan
        self._scan = None
        if scan is not None:
            ts = self._t(scan.header.stamp)
            _, spose, _, _ = min(self._odoms, key=lambda o: abs(o[0] - ts))
            lx, ly, lth = compose(spose, self.link.laser_offset)
            self.seq += 1
            out.append((key_of(Scan, id=rid), Scan(
                stamp=t, seq=self.seq, robot_id=rid, tick=k, x=lx, y=ly, theta=lth, angle_min=float(scan.angle_min),
                angle_increment=max(float(scan.angle_increment), 1e-6), range_min=float(scan.range_min),
                range_max=float(scan.range_max),
                ranges=clean_ranges(scan.ranges, float(scan.range_min), float(scan.range_max)))))
        self.seq += 1
        out.append((key_of(Clock), Clock(stamp=t, seq=self.seq, tick=k, dt_s=self.dt_s, lockstep=False,
                                          scan=scan is not None, map_version=0, robots=(rid,),
                                          states=np.array([[pose[0], pose[1], pose[2], v, w]], np.float64),
                                          state_info=np.array([[rid, 0, 0]], np.int64))))
        return out

    def twist(self, v: float, w: float, t_ros_s: float) -> tuple[str, Any]:
        """(ROS type, message) of a velocity command ``v`` m/s, ``w`` rad/s at ROS time ``t_ros_s``."""
        if not (math.isfinite(v) and math.isfinite(w)):
            v = w = 0.0
        if self.link.cmd_stamped:
            frame = f"{self.link.namespace.strip('/')}/base_link".lstrip("/")
            return T.TWIST_STAMPED, T.twist_stamped(t_ros_s, frame, v, w)
        return T.TWIST, T.twist(v, w)


def run_ros2_io(fleet_session: zenoh.Session, ros_session: zenoh.Session, namespace: str, cfg: FleetConfig,
                link: Ros2Link, stop: threading.Event, log: logging.Logger, *,
                clock: Callable[[], float] = time.time, wall_clock: Callable[[], float] = time.monotonic) -> None:
    """Bridge robot ``link.robot_id`` of fleet ``namespace`` and its ROS 2 robot until ``stop``.

    ``fleet_session`` and ``ros_session`` may be the same session (one router for both).
    """
    rid = link.robot_id
    node = Node(fleet_session, namespace, f"ros2io{rid}", log, stop)
    ros = RosNode(ros_session, link.domain_id, link.namespace, f"fleet_robot_{rid}", distro=link.distro, log=log,
                  clock=clock)
    core = Ros2IoCore(link, cfg.controller.sample_time_s)
    lock = threading.Lock()
    inbox: collections.deque[tuple[str, Any]] = collections.deque()
    wake = threading.Event()
    cmd_pub = None

    def on_odom(r: Received) -> None:
        inbox.append(("odom", r.msg))
        wake.set()

    def on_scan(r: Received) -> None:
        inbox.append(("scan", r.msg))
        wake.set()

    try:
        ros.subscribe(link.odom_topic, T.ODOMETRY, on_odom)
        ros.subscribe(link.scan_topic, T.LASER_SCAN, on_scan, qos=rmw.SENSOR_DATA)
        cmd_pub = ros.publisher(link.cmd_topic, T.TWIST_STAMPED if link.cmd_stamped else T.TWIST)
        node.subscribe(key_of(Command, id=rid))
        log.info("ros2 link up: robot %d <-> %s (domain %d): %s, %s, %s", rid, ros.info.namespace, link.domain_id,
                 ros.resolve(link.odom_topic), ros.resolve(link.scan_topic), cmd_pub.key)
        last_cmd = wall_clock()
        moving = False
        while not stop.is_set():
            wake.wait(0.02)
            wake.clear()
            while inbox:
                kind, msg = inbox.popleft()
                with lock:
                    if kind == "scan":
                        core.on_scan(msg)
                        continue
                    out = core.on_odom(msg)
                for suffix, m in out:
                    node.put(suffix, m, drop=suffix != key_of(Clock))
            item = node.get(0.0)
            while item is not None:
                key, payload = item
                if key == key_of(Command, id=rid):
                    cmd = node.decode(Command, key, payload)
                    if cmd is not None and cmd.robot_id == rid:
                        cmd_pub.put(core.twist(cmd.v, cmd.w, clock())[1])
                        last_cmd = wall_clock()
                        moving = cmd.v != 0.0 or cmd.w != 0.0
                item = node.get(0.0)
            if moving and wall_clock() - last_cmd > cfg.world.cmd_timeout_s:
                log.warning("no command for robot %d in %.2f s: stopping the ROS robot", rid, cfg.world.cmd_timeout_s)
                cmd_pub.put(core.twist(0.0, 0.0, clock())[1])
                moving = False
    finally:
        if cmd_pub is not None:
            try:
                cmd_pub.put(core.twist(0.0, 0.0, clock())[1])  # a TurtleBot3 keeps its last command
            except Exception:  # noqa: BLE001, S110  # the session may be closing; nothing more to do
                pass
        ros.close()
        node.close()
