"""robot_agent.ros2_io: ROS messages to the fleet's RobotState/Scan/Clock and commands back.

The pure core is checked here; tests/simworld/test_tb3_emulator.py drives it over Zenoh
against the TurtleBot3 emulator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rosbags")
from fleet.errors import FleetError
from fleet.messages import Clock, RobotState, Scan
from fleet.ros2 import types as T
from robot_agent.ros2_io import (
    WALL_EPOCH_S,
    Ros2IoCore,
    Ros2Link,
    clean_ranges,
    compose,
)
from simworld.tb3_emulator import relative

T0 = 1_765_000_000.0  # a ROS wall-clock stamp


def _odom(t: float, x: float, y: float, yaw: float, v: float = 0.2, w: float = 0.1) -> object:
    return T.odometry(t, "robot_1/odom", "robot_1/base_footprint", x, y, yaw, v, w)


def test_one_state_per_control_period_in_the_map_frame() -> None:
    link = Ros2Link(robot_id=1, namespace="/robot_1", odom_origin=(2.0, 1.0, math.pi / 2))
    core = Ros2IoCore(link, dt_s=0.1)
    out = core.on_odom(_odom(T0 + 0.01, 1.0, 0.0, 0.0))
    kinds = [type(m) for _, m in out]
    assert kinds == [Clock]
    (_, clk), = out
    assert isinstance(clk, Clock) and clk.robots == (1,)
    st = clk.robot_state(1)  # the robot's state is its row of the clock
    assert isinstance(st, RobotState) and len(clk.robot_states()) == 1
    # odom (1, 0, 0) in a frame at (2, 1, pi/2) is (2, 2, pi/2) in the map
    assert (st.x, st.y, st.theta) == pytest.approx((2.0, 2.0, math.pi / 2))
    assert (st.v, st.w, st.scan, st.robot_id) == (pytest.approx(0.2), pytest.approx(0.1), False, 1)
    assert st.stamp == pytest.approx(T0 + 0.01 - WALL_EPOCH_S, abs=1e-6)
    assert st.tick == math.floor((T0 + 0.01 - WALL_EPOCH_S) / 0.1) and clk.tick == st.tick and not clk.lockstep
    assert core.on_odom(_odom(T0 + 0.05, 1.0, 0.0, 0.0)) == []  # same period
    nxt = core.on_odom(_odom(T0 + 0.12, 1.0, 0.0, 0.0))
    assert nxt[0][1].tick == st.tick + 1  # type: ignore[attr-defined]


def test_scan_goes_with_the_next_state_at_the_pose_nearest_its_stamp() -> None:
    link = Ros2Link(robot_id=3, laser_offset=(-0.032, 0.0, 0.0))
    core = Ros2IoCore(link, dt_s=0.1)
    core.on_odom(_odom(T0 + 0.00, 0.0, 0.0, 0.0))
    core.on_odom(_odom(T0 + 0.03, 0.5, 0.0, 0.0))
    ranges = np.array([0.0, 1.0, 5.0, np.nan, 0.05, -np.inf], np.float32)
    core.on_scan(T.laser_scan(T0 + 0.04, "robot_3/base_scan", 0.0, 0.5, 0.12, 3.5, ranges))
    out = core.on_odom(_odom(T0 + 0.11, 0.9, 0.0, 0.0))
    suffixes = [s for s, _ in out]
    assert suffixes == ["world/robot/3/scan", "world/clock"]
    scan, clock = out[0][1], out[1][1]
    assert isinstance(scan, Scan) and isinstance(clock, Clock)
    state = clock.robot_state(3)
    assert isinstance(state, RobotState)
    assert scan.tick == state.tick and state.scan
    assert (scan.x, scan.y) == pytest.approx((0.5 - 0.032, 0.0))  # the odom of t + 0.03, laser offset applied
    assert np.array_equal(scan.ranges, np.array([np.inf, 1.0, np.inf, np.inf, np.inf, -np.inf], np.float32))


def test_simulated_time_uses_no_epoch_and_commands_become_twists() -> None:
    core = Ros2IoCore(Ros2Link(robot_id=2, namespace="/robot_2"), dt_s=0.1)
    ((_, clock),) = core.on_odom(_odom(12.34, 0.0, 0.0, 0.0))
    st = clock.robot_state(2)  # type: ignore[attr-defined]
    assert st is not None and st.stamp == pytest.approx(12.34) and st.tick == 123
    ros_type, tw = core.twist(0.15, -0.4, 12.4)
    assert ros_type == T.TWIST and (tw.linear.x, tw.angular.z) == (0.15, -0.4)
    assert core.twist(float("nan"), 1.0, 0.0)[1].angular.z == 0.0
    stamped = Ros2IoCore(Ros2Link(robot_id=2, namespace="/robot_2", cmd_stamped=True), dt_s=0.1)
    ros_type, ts = stamped.twist(0.1, 0.2, 12.4)
    assert ros_type == T.TWIST_STAMPED and ts.header.frame_id == "robot_2/base_link"
    assert T.time_s(ts.header.stamp) == pytest.approx(12.4)


def test_link_settings_are_checked() -> None:
    for bad in ({"robot_id": 0}, {"robot_id": 1, "distro": "iron"}, {"robot_id": 1, "domain_id": 300}):
        with pytest.raises(FleetError):
            Ros2Link(**bad)  # type: ignore[arg-type]


def test_compose_and_relative_are_inverse() -> None:
    origin = (1.0, -2.0, 2.5)
    for pose in ((0.0, 0.0, 0.0), (3.0, 1.0, -3.0), (-1.0, 4.0, 1.0)):
        back = compose(origin, relative(origin, pose))
        assert back[:2] == pytest.approx(pose[:2]) and math.remainder(back[2] - pose[2], 2 * math.pi) == \
            pytest.approx(0.0, abs=1e-12)


def test_clean_ranges() -> None:
    r = clean_ranges(np.array([0.1, 0.12, 3.5, 3.6, np.inf, -np.inf], np.float32), 0.12, 3.5)
    assert np.array_equal(r, np.array([np.inf, 0.12, 3.5, np.inf, np.inf, -np.inf], np.float32))
