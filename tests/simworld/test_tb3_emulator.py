"""The TurtleBot3 emulator, and the robot agent's ROS 2 link driving it over Zenoh.

The link test runs the emulator and :func:`robot_agent.ros2_io.run_ros2_io` on separate
sessions behind a loopback router, and plays the robot process itself from the test (reads
the fleet states, sends fleet commands), so it checks the ROS side end to end: CDR on the
rmw_zenoh keys, attachments, liveliness tokens as `ros2 node list` / `ros2 topic list`
would read them, the map frame, and the zero twist when the commands stop.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")

from fleet.config import FleetConfig
from fleet.messages import Clock, Command, RobotState, Scan
from fleet.ros2 import rmw
from fleet.ros2 import types as T
from fleet.runtime.loopback import (
    loopback_router,
    loopback_session,
    unique_namespace,
    wait_until,
)
from robot_agent.ros2_io import Ros2Link, run_ros2_io
from simworld.physics import World
from simworld.tb3_emulator import Tb3Core, run_tb3_emulator
from tests.simworld.sim_fixtures import open_map, scenario

LOG = logging.getLogger("test_tb3")


def _world(robots=((1, (1.0, 1.0, 0.0)),)) -> World:
    return World(scenario(list(robots)), open_map(), FleetConfig(), np.random.default_rng(0))


def test_core_odometry_starts_at_zero_and_commands_time_out() -> None:
    cfg = FleetConfig()
    w = _world(((1, (1.0, 1.0, math.pi / 2)), (2, (4.0, 4.0, 0.0))))
    core = Tb3Core(w, cfg)
    o = core.odometry(1, 100.0)
    assert (o.pose.pose.position.x, o.pose.pose.position.y, T.yaw_of(o.pose.pose.orientation)) == \
        pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert (o.header.frame_id, o.child_frame_id) == ("robot_1/odom", "robot_1/base_footprint")
    core.on_cmd(1, T.twist(0.2, 0.0), now_s=10.0)
    core.on_cmd(2, T.twist_stamped(0.0, "x", 0.1, 0.3), now_s=10.0)
    assert core.commands(10.05) == {1: (0.2, 0.0), 2: (0.1, 0.3)}
    assert core.commands(10.0 + cfg.world.cmd_timeout_s + 0.01) == {}
    for _ in range(10):
        w.step(core.commands(10.05))
    o = core.odometry(1, 101.0)
    # Heading pi/2 in the map is +x in the odom frame: the robot drove along its own x.
    assert o.pose.pose.position.x > 0.1 and abs(o.pose.pose.position.y) < 0.02
    scan = core.laser_scan(1, 101.0)
    assert scan.header.frame_id == "robot_1/base_scan" and scan.angle_min == 0.0
    assert scan.angle_increment == pytest.approx(2 * math.pi / len(scan.ranges), rel=1e-6)


@pytest.mark.process
@pytest.mark.timeout(60)
def test_link_drives_the_emulated_robot_over_rmw_zenoh_keys() -> None:
    cfg = FleetConfig()
    ns = unique_namespace("ros2")
    domain = 17
    stop = threading.Event()
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s_emu, \
            loopback_session(endpoint) as s_link, loopback_session(endpoint) as s_test:
        world = _world()
        emu = threading.Thread(target=run_tb3_emulator, args=(s_emu, world, cfg, stop, LOG),
                               kwargs={"domain_id": domain}, daemon=True)
        link = Ros2Link(robot_id=1, namespace="/robot_1", domain_id=domain, odom_origin=(1.0, 1.0, 0.0))
        bridge = threading.Thread(target=run_ros2_io, args=(s_link, s_link, ns, cfg, link, stop, LOG), daemon=True)
        states: list[RobotState] = []
        scans: list[Scan] = []
        twists: list[tuple[bytes, bytes | None]] = []
        s_test.declare_subscriber(f"{ns}/world/clock",
                                  lambda s: states.extend(Clock.decode(s.payload.to_bytes()).robot_states()))
        s_test.declare_subscriber(f"{ns}/world/robot/1/scan",
                                  lambda s: scans.append(Scan.decode(s.payload.to_bytes())))
        cmd_key = rmw.topic_keyexpr(domain, "/robot_1/cmd_vel", T.TWIST, T.type_hash(T.TWIST))
        s_test.declare_subscriber(cmd_key, lambda s: twists.append(
            (s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else None)))
        emu.start()
        bridge.start()
        try:
            assert wait_until(lambda: len(states) >= 5, 10.0), "no fleet states from the ROS robot"
            first = states[-1]
            assert (first.x, first.y) == pytest.approx((1.0, 1.0), abs=0.02)  # odom origin = start pose
            pub = s_test.declare_publisher(f"{ns}/robot/1/cmd")
            t_end = time.monotonic() + 2.0
            seq = 0
            while time.monotonic() < t_end:
                seq += 1
                last = states[-1]
                pub.put(Command(stamp=last.stamp, seq=seq, robot_id=1, tick=last.tick, v=0.2, w=0.0,
                                reason="test").encode())
                time.sleep(0.1)
            moved = states[-1]
            assert moved.x - first.x > 0.2 and abs(moved.y - 1.0) < 0.05, (first, moved)
            assert moved.v == pytest.approx(0.2, abs=0.05)
            assert scans and all(np.isfinite(sc.ranges).any() for sc in scans)
            ticks = [s.tick for s in states]
            assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
            # What `ros2 node list` / `ros2 topic list` read: the liveliness tokens of the domain.
            tokens = [str(r.ok.key_expr) for r in s_test.liveliness().get(f"{rmw.ADMIN_SPACE}/{domain}/**",
                                                                            timeout=2.0) if r.ok is not None]
            parsed = [rmw.parse_token(t) for t in tokens]
            nodes = {(p.namespace, p.node_name) for p in parsed if p.kind == rmw.NODE}
            assert nodes == {("/robot_1", "turtlebot3_node"), ("/robot_1", "fleet_robot_1")}
            topics = {(p.kind, p.node_name, p.topic, p.ros_type) for p in parsed if p.kind != rmw.NODE}
            assert ("MP", "fleet_robot_1", "/robot_1/cmd_vel", T.TWIST) in topics
            assert ("MS", "fleet_robot_1", "/robot_1/scan", T.LASER_SCAN) in topics
            assert ("MP", "turtlebot3_node", "/robot_1/odom", T.ODOMETRY) in topics
            assert ("MS", "turtlebot3_node", "/robot_1/cmd_vel", T.TWIST) in topics
            # Each twist is CDR with an rmw attachment whose GID is that of the publisher's token.
            cmd_token = next(t for t, p in zip(tokens, parsed) if p.kind == "MP" and p.topic == "/robot_1/cmd_vel")
            assert twists
            seqs = []
            for raw, att in twists:
                tw = T.deserialize(raw, T.TWIST)
                assert tw.linear.x in (0.0, pytest.approx(0.2))
                a = rmw.Attachment.decode(att)  # type: ignore[arg-type]
                assert a.source_gid == rmw.gid_of(cmd_token)
                assert abs(a.source_timestamp_ns * 1e-9 - time.time()) < 30
                seqs.append(a.sequence_number)
            assert seqs == list(range(1, len(seqs) + 1))
            # Commands stop: the link sends a zero twist after the command timeout, the robot stops.
            wait_until(lambda: T.deserialize(twists[-1][0], T.TWIST).linear.x == 0.0, cfg.world.cmd_timeout_s + 2.0)
            assert T.deserialize(twists[-1][0], T.TWIST).linear.x == 0.0
            time.sleep(0.5)
            assert abs(states[-1].v) < 0.02
        finally:
            stop.set()
            emu.join(5.0)
            bridge.join(5.0)
        assert not emu.is_alive() and not bridge.is_alive()
