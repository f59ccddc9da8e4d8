"""fleet.ros2.types: RIHS01 hashes against strings ROS 2 printed, and CDR round trips.

Each hash below was printed by ROS 2 Jazzy itself (``ros2 topic info -v`` output and golden
hash tables quoted in public repositories): rosbags computes them from its own copy of the
message definitions, so a match checks both the definitions and the hash algorithm. CDR is
rosbags'; these tests check that our builders fill every field and that bytes survive a
round trip. A byte-for-byte comparison with rclpy's serialiser needs ROS 2 and is not done.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.errors import DecodeError, FleetError

pytest.importorskip("rosbags")
from fleet.ros2 import types as T

PUBLISHED_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "sensor_msgs/msg/LaserScan": "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "nav_msgs/msg/OccupancyGrid": "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7",
    "nav_msgs/msg/Path": "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "visualization_msgs/msg/MarkerArray": "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
}


@pytest.mark.parametrize("ros_type", sorted(PUBLISHED_HASHES))
def test_rihs01_matches_ros2(ros_type: str) -> None:
    assert T.type_hash(ros_type) == PUBLISHED_HASHES[ros_type]


def test_every_fleet_type_has_a_checked_hash() -> None:
    assert set(T.FLEET_TYPES) <= set(PUBLISHED_HASHES)
    with pytest.raises(FleetError):
        T.type_hash("nope_msgs/msg/Nothing")


def _samples() -> list[tuple[str, object]]:
    t = 1_765_000_000.25
    ranges = np.array([0.5, np.inf, 3.25, 0.12], np.float32)
    grid = np.array([[-1, 0, 100], [0, 50, 0]], np.int8)
    tf = T.tf_message([T.transform(t, "map", "robot_1/odom", 1.0, 2.0, 0.3),
                       T.transform(t, "robot_1/odom", "robot_1/base_link", 0.5, -0.5, -2.0)])
    markers = T.marker_array([T.marker(t, "map", "zones", 1, T.MARKER_CYLINDER, x=1, y=2, scale=(0.6, 0.6, 0.05)),
                              T.marker(t, "map", "paths", 2, T.MARKER_LINE_STRIP, points=np.array([[0, 0], [1, 1]]),
                                       scale=(0.05, 0, 0), lifetime_s=0.5)])
    return [
        (T.LASER_SCAN, T.laser_scan(t, "robot_1/base_scan", -math.pi, 0.1, 0.12, 3.5, ranges)),
        (T.ODOMETRY, T.odometry(t, "robot_1/odom", "robot_1/base_footprint", 1.5, -2.0, 2.5, 0.2, -0.7)),
        (T.TWIST, T.twist(0.22, -1.1)),
        (T.TWIST_STAMPED, T.twist_stamped(t, "robot_1/base_link", 0.1, 0.2)),
        (T.OCCUPANCY_GRID, T.occupancy_grid(t, "map", 0.05, (-1.0, -2.0), grid)),
        (T.PATH, T.path_msg(t, "map", np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]))),
        (T.TF_MESSAGE, tf),
        (T.MARKER_ARRAY, markers),
        (T.CLOCK, T.clock_msg(t)),
    ]


def _same(a: object, b: object) -> bool:
    if hasattr(a, "__dataclass_fields__"):
        return type(a).__name__ == type(b).__name__ and all(_same(getattr(a, f), getattr(b, f))
                                                            for f in a.__dataclass_fields__)  # type: ignore[attr-defined]
    if isinstance(a, np.ndarray):
        return np.array_equal(a, np.asarray(b), equal_nan=True)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))  # type: ignore[arg-type]
    if isinstance(a, float):
        return math.isclose(a, float(b), rel_tol=1e-7)  # type: ignore[arg-type]  # float32 fields
    return a == b


@pytest.mark.parametrize("ros_type,msg", _samples(), ids=[s[0] for s in _samples()])
def test_cdr_round_trip(ros_type: str, msg: object) -> None:
    raw = T.serialize(msg, ros_type)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, as rmw and rosbag2 carry it
    back = T.deserialize(raw, ros_type)
    assert _same(msg, back)
    assert T.serialize(back, ros_type) == raw


def test_builders_mean_what_they_say() -> None:
    odom = T.odometry(12.5, "odom", "base_footprint", 1.0, 2.0, 3.0, 0.2, -0.4)
    assert T.yaw_of(odom.pose.pose.orientation) == pytest.approx(3.0)
    assert T.time_s(odom.header.stamp) == pytest.approx(12.5)
    scan = T.laser_scan(0.0, "laser", -1.0, 0.5, 0.1, 4.0, np.zeros(5, np.float32))
    assert scan.angle_max == pytest.approx(1.0)
    grid = T.occupancy_grid(0.0, "map", 0.1, (0.0, 0.0), np.zeros((3, 4), np.int8))
    assert (grid.info.width, grid.info.height, len(grid.data)) == (4, 3, 12)


def test_truncated_cdr_is_a_decode_error() -> None:
    raw = T.serialize(T.laser_scan(0.0, "laser", -1.0, 0.5, 0.1, 4.0, np.ones(50, np.float32)), T.LASER_SCAN)
    with pytest.raises(DecodeError):
        T.deserialize(raw[: len(raw) // 2], T.LASER_SCAN)


def test_msgdef_is_ros2msg_with_dependencies() -> None:
    text = T.msgdef(T.ODOMETRY)
    assert text.splitlines()[0] == "std_msgs/Header header"
    assert "MSG: geometry_msgs/PoseWithCovariance" in text and "=" * 80 in text
