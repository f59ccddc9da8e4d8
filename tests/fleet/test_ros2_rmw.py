"""fleet.ros2.rmw against rmw_zenoh's sources and against strings seen on real ROS 2 graphs.

Checked against published strings: node tokens as printed from a live rmw_zenoh graph, topic
keys as listed from a live router, the QoS chunk of real tokens, and the attachment bytes
against zenoh's own ext serialiser (the one zenoh-cpp's, and so rmw_zenoh's, is the C++
face of). Not checked without ROS 2: the GID (XXH3-128 of the token) against a GID that
rmw_zenoh printed for a token we also know in full (none is published with its token).
"""

from __future__ import annotations

import pytest

from fleet.errors import DecodeError, FleetError
from fleet.ros2 import rmw
from fleet.ros2.types import type_hash

pytest.importorskip("rosbags")


def test_node_token_matches_one_seen_on_a_live_graph() -> None:
    # "@ros2_lv/0/22363ddafe5dc19901b95b42cce0393b/0/0/NN/%/%/_ros2cli_1106": the token of
    # `ros2 topic echo`'s node, as read off a router (quoted in a roslibrust example).
    node = rmw.NodeInfo(domain_id=0, zid="22363ddafe5dc19901b95b42cce0393b", node_id=0, namespace="/",
                        name="_ros2cli_1106")
    assert rmw.node_token(node) == "@ros2_lv/0/22363ddafe5dc19901b95b42cce0393b/0/0/NN/%/%/_ros2cli_1106"
    parsed = rmw.parse_token(rmw.node_token(node))
    assert (parsed.kind, parsed.namespace, parsed.node_name, parsed.enclave) == ("NN", "/", "_ros2cli_1106", "/")


def test_topic_keys_match_keys_listed_from_live_routers() -> None:
    assert rmw.topic_keyexpr(0, "/tf", "tf2_msgs/msg/TFMessage", type_hash("tf2_msgs/msg/TFMessage")) == \
        "0/tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
    assert rmw.topic_keyexpr(0, "/cmd_vel", "geometry_msgs/msg/TwistStamped",
                             type_hash("geometry_msgs/msg/TwistStamped")) == \
        "0/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/" \
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    assert rmw.topic_keyexpr(0, "/joy_teleop/cmd_vel", "geometry_msgs/msg/TwistStamped", "H") == \
        "0/joy_teleop/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/H"
    assert rmw.topic_keyexpr(7, rmw.fully_qualified("robot_2", "scan"), "sensor_msgs/msg/LaserScan", "H") == \
        "7/robot_2/scan/sensor_msgs::msg::dds_::LaserScan_/H"


def test_qos_chunks_match_real_tokens() -> None:
    # "::,10:,:,:,," (depth 10, the rest rmw_zenoh's defaults) and "::,100:,:,:,," (tf) are
    # the QoS chunks of tokens published by rclcpp nodes; qos.cpp's defaults give the rest.
    assert rmw.qos_to_keyexpr(rmw.RELIABLE_10) == "::,10:,:,:,,"
    assert rmw.qos_to_keyexpr(rmw.Qos(depth=100)) == "::,100:,:,:,,"
    assert rmw.qos_to_keyexpr(rmw.RMW_ZENOH_DEFAULT_QOS) == "::,:,:,:,,"
    assert rmw.qos_to_keyexpr(rmw.SENSOR_DATA) == "2::,5:,:,:,,"
    assert rmw.qos_to_keyexpr(rmw.LATCHED) == ":1:,1:,:,:,,"
    odd = rmw.Qos(reliability=rmw.Reliability.BEST_EFFORT, durability=rmw.Durability.TRANSIENT_LOCAL,
                  history=rmw.History.KEEP_ALL, depth=3, deadline=(1, 5), lifespan=(0, 7),
                  liveliness=rmw.Liveliness.MANUAL_BY_TOPIC, liveliness_lease=(2, 0))
    assert rmw.qos_to_keyexpr(odd) == "2:1:2,3:1,5:0,7:3,2,0"
    for q in (rmw.RELIABLE_10, rmw.SENSOR_DATA, rmw.LATCHED, odd, rmw.RMW_ZENOH_DEFAULT_QOS):
        assert rmw.keyexpr_to_qos(rmw.qos_to_keyexpr(q)) == q
    for bad in ("", "::,10:,:,:,", "x::,:,:,:,,", "9::,:,:,:,,"):
        with pytest.raises(FleetError):
            rmw.keyexpr_to_qos(bad)


def test_entity_token_layout_and_round_trip() -> None:
    node = rmw.NodeInfo(domain_id=3, zid="aac3178e146ba6f1fc6e6a4085e77f21", node_id=4, namespace="/robot_1",
                        name="fleet_agent")
    h = type_hash("geometry_msgs/msg/Twist")
    tok = rmw.entity_token(node, 9, rmw.PUBLISHER, "/robot_1/cmd_vel", "geometry_msgs/msg/Twist", h, rmw.RELIABLE_10)
    assert tok == (f"@ros2_lv/3/aac3178e146ba6f1fc6e6a4085e77f21/4/9/MP/%/%robot_1/fleet_agent/%robot_1%cmd_vel/"
                   f"geometry_msgs::msg::dds_::Twist_/{h}/::,10:,:,:,,")
    p = rmw.parse_token(tok)
    assert (p.domain_id, p.node_id, p.entity_id, p.kind, p.namespace, p.node_name, p.topic, p.ros_type, p.type_hash,
            p.qos) == (3, 4, 9, "MP", "/robot_1", "fleet_agent", "/robot_1/cmd_vel", "geometry_msgs/msg/Twist", h,
                       rmw.RELIABLE_10)
    for bad in ("@ros2_lv/0/z/0/0/XX/%/%/n", "@other/0/z/0/0/NN/%/%/n", "@ros2_lv/0/z/0/0/MP/%/%/n",
                "@ros2_lv/a/z/0/0/NN/%/%/n", "@ros2_lv/0/z/0/0/NN/%//n"):
        with pytest.raises(FleetError):
            rmw.parse_token(bad)


def test_names() -> None:
    assert rmw.dds_type_name("sensor_msgs/msg/LaserScan") == "sensor_msgs::msg::dds_::LaserScan_"
    assert rmw.ros_type_name("sensor_msgs::msg::dds_::LaserScan_") == "sensor_msgs/msg/LaserScan"
    assert rmw.fully_qualified("/", "scan") == "/scan"
    assert rmw.fully_qualified("robot_1/", "scan") == "/robot_1/scan"
    assert rmw.fully_qualified("robot_1", "/tf") == "/tf"
    assert rmw.normalise_namespace("") == "/"
    for bad in ("a b", "a//b"):
        with pytest.raises(FleetError):
            rmw.normalise_namespace(bad)
    with pytest.raises(FleetError):
        rmw.dds_type_name("LaserScan")


def test_attachment_bytes_equal_zenohs_own_serialiser() -> None:
    zenoh = pytest.importorskip("zenoh")
    zext = pytest.importorskip("zenoh.ext")
    gid = bytes(range(200, 216))
    for seq, stamp in ((1, 1_700_000_000_123_456_789), (2**40, -5), (0, 0)):
        ours = rmw.Attachment(seq, stamp, gid).encode()
        theirs = zext.z_serialize((zext.Int64(seq), zext.Int64(stamp), [zext.UInt8(b) for b in gid])).to_bytes()
        assert ours == bytes(theirs)
        assert rmw.Attachment.decode(ours) == rmw.Attachment(seq, stamp, gid)
        back = zext.z_deserialize(tuple[zext.Int64, zext.Int64, list[zext.UInt8]], zenoh.ZBytes(ours))
        assert (int(back[0]), int(back[1]), bytes(int(b) for b in back[2])) == (seq, stamp, gid)
    with pytest.raises(DecodeError):
        rmw.Attachment.decode(ours[:-1])
    with pytest.raises(FleetError):
        rmw.Attachment(1, 1, b"short").encode()


def test_gid_is_xxh3_128_of_the_token_low_half_first() -> None:
    xxhash = pytest.importorskip("xxhash")
    tok = "@ros2_lv/0/22363ddafe5dc19901b95b42cce0393b/0/0/NN/%/%/_ros2cli_1106"
    gid = rmw.gid_of(tok)
    assert len(gid) == 16
    # xxhash's canonical digest is big-endian (high half first); rmw_zenoh copies low64 then high64 in host order.
    digest = xxhash.xxh3_128_digest(tok.encode())
    assert gid == digest[8:][::-1] + digest[:8][::-1]
    assert rmw.gid_of(tok + "x") != gid
