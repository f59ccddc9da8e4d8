"""ROS 2 message types, CDR and RIHS01 type hashes, through rosbags' Jazzy type store.

CDR is rosbags' (little-endian, with the 4-byte encapsulation header ``00 01 00 00`` that
rmw_zenoh and rosbag2 both carry); type hashes are rosbags' REP-2011 RIHS01 implementation,
checked in tests against hash strings ROS 2 itself prints. Builders below make the messages
the fleet sends from plain numbers, in SI units (m, rad, s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np

from fleet.errors import DecodeError, FleetError

LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
PATH = "nav_msgs/msg/Path"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
CLOCK = "rosgraph_msgs/msg/Clock"

#: The types the fleet speaks.
FLEET_TYPES = (LASER_SCAN, ODOMETRY, TWIST, TWIST_STAMPED, OCCUPANCY_GRID, PATH, TF_MESSAGE, MARKER_ARRAY, CLOCK)


@lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' type store of ROS 2 Jazzy (the definitions ship inside rosbags)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(ros_type: str) -> str:
    """The RIHS01 hash of ``ros_type`` (``RIHS01_`` + 64 hex digits)."""
    try:
        return str(typestore().hash_rihs01(ros_type))
    except KeyError:
        raise FleetError(f"unknown ROS 2 type {ros_type!r}", field="type") from None


def msgdef(ros_type: str) -> str:
    """The ``ros2msg`` schema text of ``ros_type`` with its dependencies (as rosbag2 stores it)."""
    return str(typestore().generate_msgdef(ros_type, ros_version=2)[0])


def serialize(msg: Any, ros_type: str) -> bytes:
    """CDR bytes (little-endian, with encapsulation header) of a rosbags message object."""
    return bytes(typestore().serialize_cdr(msg, ros_type))


def deserialize(payload: bytes | memoryview, ros_type: str) -> Any:
    """The rosbags message object of CDR ``payload``; raises DecodeError on malformed bytes."""
    try:
        return typestore().deserialize_cdr(payload, ros_type)
    except Exception as exc:  # noqa: BLE001  # rosbags raises struct.error, IndexError, SerdeError, ...
        raise DecodeError(f"{ros_type}: {type(exc).__name__}: {exc}", field=ros_type) from None


def cls(ros_type: str) -> Any:
    """The rosbags message class of ``ros_type``."""
    return typestore().types[ros_type]


# --------------------------------------------------------------------------- builders


def time_msg(t_s: float) -> Any:
    """builtin_interfaces/Time of ``t_s`` seconds (nanoseconds rounded, never negative)."""
    ns = max(0, round(t_s * 1e9))
    return cls("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_s(stamp: Any) -> float:
    """Seconds of a builtin_interfaces/Time."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def header(t_s: float, frame_id: str) -> Any:
    return cls("std_msgs/msg/Header")(stamp=time_msg(t_s), frame_id=frame_id)


def quaternion_z(yaw: float) -> Any:
    """The unit quaternion of a rotation by ``yaw`` rad about z."""
    return cls("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def yaw_of(q: Any) -> float:
    """The rotation about z of quaternion ``q`` (rad, in (-pi, pi])."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def vector3(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return cls("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))


def pose2d(x: float, y: float, yaw: float) -> Any:
    """geometry_msgs/Pose at (x, y, 0) with heading ``yaw``."""
    return cls("geometry_msgs/msg/Pose")(position=cls("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0),
                                         orientation=quaternion_z(yaw))


def twist(v: float, w: float) -> Any:
    """geometry_msgs/Twist: ``v`` m/s along x, ``w`` rad/s about z."""
    return cls(TWIST)(linear=vector3(v), angular=vector3(0.0, 0.0, w))


def twist_stamped(t_s: float, frame_id: str, v: float, w: float) -> Any:
    return cls(TWIST_STAMPED)(header=header(t_s, frame_id), twist=twist(v, w))


def laser_scan(t_s: float, frame_id: str, angle_min: float, angle_increment: float, range_min: float,
               range_max: float, ranges: np.ndarray, scan_time_s: float = 0.0) -> Any:
    """sensor_msgs/LaserScan; ``ranges`` in m, ``inf`` for no return (REP-117)."""
    r = np.asarray(ranges, dtype=np.float32)
    return cls(LASER_SCAN)(header=header(t_s, frame_id), angle_min=float(angle_min),
                           angle_max=float(angle_min + angle_increment * max(0, len(r) - 1)),
                           angle_increment=float(angle_increment), time_increment=0.0, scan_time=float(scan_time_s),
                           range_min=float(range_min), range_max=float(range_max), ranges=r,
                           intensities=np.zeros(0, np.float32))


def odometry(t_s: float, frame_id: str, child_frame_id: str, x: float, y: float, yaw: float, v: float,
             w: float) -> Any:
    """nav_msgs/Odometry: pose in ``frame_id``, twist (``v`` m/s, ``w`` rad/s) in ``child_frame_id``."""
    cov = np.zeros(36, np.float64)
    pwc = cls("geometry_msgs/msg/PoseWithCovariance")(pose=pose2d(x, y, yaw), covariance=cov)
    twc = cls("geometry_msgs/msg/TwistWithCovariance")(twist=twist(v, w), covariance=cov.copy())
    return cls(ODOMETRY)(header=header(t_s, frame_id), child_frame_id=child_frame_id, pose=pwc, twist=twc)


def transform(t_s: float, parent: str, child: str, x: float, y: float, yaw: float) -> Any:
    """geometry_msgs/TransformStamped of ``child`` in ``parent``."""
    tf = cls("geometry_msgs/msg/Transform")(translation=vector3(x, y), rotation=quaternion_z(yaw))
    return cls("geometry_msgs/msg/TransformStamped")(header=header(t_s, parent), child_frame_id=child, transform=tf)


def tf_message(transforms: Sequence[Any]) -> Any:
    return cls(TF_MESSAGE)(transforms=list(transforms))


def path_msg(t_s: float, frame_id: str, points: np.ndarray) -> Any:
    """nav_msgs/Path through ``points`` (n, 2) m, each pose heading along the next segment."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poses = []
    for i, (x, y) in enumerate(pts):
        nx, ny = pts[min(i + 1, len(pts) - 1)]
        yaw = math.atan2(ny - y, nx - x) if (nx, ny) != (x, y) else 0.0
        poses.append(cls("geometry_msgs/msg/PoseStamped")(header=header(t_s, frame_id), pose=pose2d(x, y, yaw)))
    return cls(PATH)(header=header(t_s, frame_id), poses=poses)


def occupancy_grid(t_s: float, frame_id: str, resolution_m: float, origin_xy: tuple[float, float],
                   data: np.ndarray, yaw_rad: float = 0.0) -> Any:
    """nav_msgs/OccupancyGrid of ``data`` (rows, cols) int8 (-1 unknown, 0..100), row 0 at
    the origin's y (ROS row-major from the bottom-left); ``yaw_rad`` the grid's rotation
    about its origin, in the origin pose as map_server publishes a rotated map."""
    d = np.asarray(data, dtype=np.int8)
    rows, cols = d.shape
    meta = cls("nav_msgs/msg/MapMetaData")(map_load_time=time_msg(t_s), resolution=float(resolution_m),
                                           width=int(cols), height=int(rows),
                                           origin=pose2d(origin_xy[0], origin_xy[1], yaw_rad))
    return cls(OCCUPANCY_GRID)(header=header(t_s, frame_id), info=meta, data=d.reshape(-1).copy())


def color(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return cls("std_msgs/msg/ColorRGBA")(r=float(r), g=float(g), b=float(b), a=float(a))


#: visualization_msgs/Marker type and action codes.
MARKER_CYLINDER, MARKER_LINE_STRIP, MARKER_CUBE = 3, 4, 1
MARKER_ADD, MARKER_DELETEALL = 0, 3


def marker(t_s: float, frame_id: str, ns: str, marker_id: int, kind: int, *, x: float = 0.0, y: float = 0.0,
           yaw: float = 0.0, scale: tuple[float, float, float] = (1.0, 1.0, 1.0),
           rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0), points: np.ndarray | None = None,
           lifetime_s: float = 0.0, action: int = MARKER_ADD, text: str = "") -> Any:
    """visualization_msgs/Marker; ``points`` (n, 2) m for line strips."""
    pts = [] if points is None else [cls("geometry_msgs/msg/Point")(x=float(px), y=float(py), z=0.0)
                                     for px, py in np.asarray(points, dtype=np.float64).reshape(-1, 2)]
    life = max(0, round(lifetime_s * 1e9))
    return cls("visualization_msgs/msg/Marker")(
        header=header(t_s, frame_id), ns=ns, id=int(marker_id), type=int(kind), action=int(action),
        pose=pose2d(x, y, yaw), scale=vector3(*scale), color=color(*rgba),
        lifetime=cls("builtin_interfaces/msg/Duration")(sec=life // 1_000_000_000, nanosec=life % 1_000_000_000),
        frame_locked=False, points=pts, colors=[], texture_resource="",
        texture=cls("sensor_msgs/msg/CompressedImage")(header=header(t_s, ""), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text=text, mesh_resource="",
        mesh_file=cls("visualization_msgs/msg/MeshFile")(filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)


def marker_array(markers: Sequence[Any]) -> Any:
    return cls(MARKER_ARRAY)(markers=list(markers))


def clock_msg(t_s: float) -> Any:
    return cls(CLOCK)(clock=time_msg(t_s))
