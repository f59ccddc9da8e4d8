"""``fleet ros2 bridge``: a fleet's messages in, ROS 2 topics out on rmw_zenoh keys.

A synthetic run's messages are put on a loopback router under a fresh namespace; a ROS-side
session checks the keys, the CDR, the tokens `ros2 topic list` reads, and that ``/map``
is transient local: a late subscriber with history (as rmw_zenoh's transient-local
subscription is) still gets it. Not checked without ROS 2: RViz2 itself.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("rosbags")
import zenoh
import zenoh.ext

from fleet.logs.reader import iter_messages
from fleet.logs.ros2bridge import run_ros2_bridge
from fleet.ros2 import rmw
from fleet.ros2 import types as T
from fleet.runtime.loopback import (
    loopback_router,
    loopback_session,
    session_config,
    unique_namespace,
    wait_until,
)
from fleet.runtime.rmw_zenoh import enable_timestamping
from fleet.runtime.transport import open_session
from tests.fleet.synthetic_log import build_run

LOG = logging.getLogger("test_bridge")


def _key(topic: str, ros_type: str, domain: int) -> str:
    return rmw.topic_keyexpr(domain, topic, ros_type, T.type_hash(ros_type))


@pytest.mark.process
@pytest.mark.timeout(90)
def test_bridge_publishes_the_fleet_as_ros_topics(tmp_path: Path) -> None:
    run = build_run(tmp_path / "run", ticks=30)
    ns = unique_namespace("bridge")
    domain = 23
    stop = threading.Event()
    got: dict[str, list[bytes]] = {}
    with loopback_router() as (_r, endpoint), loopback_session(endpoint) as s_fleet, \
            open_session(enable_timestamping(session_config("client", connect=(endpoint,)))) as s_bridge, \
            loopback_session(endpoint) as s_ros:
        for topic, ros_type in (("/tf", T.TF_MESSAGE), ("/robot_1/scan", T.LASER_SCAN), ("/robot_2/plan", T.PATH),
                                ("/fleet/holds", T.MARKER_ARRAY)):
            s_ros.declare_subscriber(_key(topic, ros_type, domain),
                                     lambda s, t=topic: got.setdefault(t, []).append(s.payload.to_bytes()))
        ready = threading.Event()
        result: dict[str, int] = {}
        th = threading.Thread(target=lambda: result.update(run_ros2_bridge(
            s_bridge, s_bridge, ns, stop, LOG, domain_id=domain, map_yaml=run.map_yaml, zones={"A": (-1.0, 1.2)},
            on_ready=ready.set)), daemon=True)
        th.start()
        assert ready.wait(10)
        time.sleep(0.5)  # the bridge's subscription reaches the router
        pub_cache: dict[str, zenoh.Publisher] = {}
        for m in iter_messages(run.mcap):
            key = ns + m.key[len("fleet"):]
            if key not in pub_cache:
                pub_cache[key] = s_fleet.declare_publisher(key)
            pub_cache[key].put(m.payload)
            time.sleep(0.0005)
        assert wait_until(lambda: len(got.get("/tf", [])) >= 50, 10.0), {k: len(v) for k, v in got.items()}
        for raw in got["/tf"]:
            (tf,) = T.deserialize(raw, T.TF_MESSAGE).transforms
            assert tf.header.frame_id.endswith("/odom") and tf.child_frame_id.endswith("/base_link")
        assert all(T.deserialize(r, T.LASER_SCAN).header.frame_id == "robot_1/base_scan" for r in got["/robot_1/scan"])
        assert got["/robot_2/plan"] and got["/fleet/holds"]
        # Late joiners still get /map, /tf_static (every robot's) and the zones.
        late: dict[str, list[bytes]] = {}
        subs = []
        for topic, ros_type in (("/map", T.OCCUPANCY_GRID), ("/tf_static", T.TF_MESSAGE),
                                ("/fleet/zones", T.MARKER_ARRAY)):
            subs.append(zenoh.ext.declare_advanced_subscriber(
                s_ros, _key(topic, ros_type, domain),
                lambda s, t=topic: late.setdefault(t, []).append(s.payload.to_bytes()),
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True)))
        assert wait_until(lambda: len(late) == 3, 10.0), list(late)
        grid = T.deserialize(late["/map"][-1], T.OCCUPANCY_GRID)
        assert (grid.info.width, grid.info.height) == (80, 80)
        statics = {tf.child_frame_id for tf in T.deserialize(late["/tf_static"][-1], T.TF_MESSAGE).transforms}
        assert statics == {"robot_1/odom", "robot_1/base_scan", "robot_2/odom", "robot_2/base_scan"}
        tokens = [rmw.parse_token(str(r.ok.key_expr)) for r in s_ros.liveliness().get(
            f"{rmw.ADMIN_SPACE}/{domain}/**", timeout=2.0) if r.ok is not None]
        assert {(t.namespace, t.node_name) for t in tokens if t.kind == rmw.NODE} == {("/", "fleet_bridge")}
        pubs = {t.topic: t for t in tokens if t.kind == rmw.PUBLISHER}
        assert pubs["/map"].qos == rmw.LATCHED and pubs["/tf"].qos == rmw.RELIABLE_10
        assert "/clock" not in pubs
        stop.set()
        th.join(5)
        for s in subs:
            s.undeclare()
    assert not th.is_alive() and result["/tf"] >= 50


@pytest.mark.process
@pytest.mark.timeout(90)
def test_cli_bridge_starts_and_stops(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[2]
    with loopback_router() as (_r, endpoint):
        done = subprocess.run([sys.executable, "-m", "fleet.cli", "ros2", "bridge", "--duration", "1.5", "--connect",
                               endpoint, "--ros2-domain", "5", "--log-level", "warning", "--scenario",
                               str(repo / "fleet" / "data" / "scenarios" / "default.toml")],
                              check=False, capture_output=True, text=True, timeout=60, cwd=repo,
                              env={**os.environ, "PYTHONPATH": str(repo)}, stdin=subprocess.DEVNULL)
        assert done.returncode == 0, done.stderr
        assert "ros2 bridge: published" in done.stdout
        bad = subprocess.run([sys.executable, "-m", "fleet.cli", "ros2", "bridge", "--ros2-distro", "iron"],
                             check=False, capture_output=True, text=True, timeout=60, cwd=repo,
                             env={**os.environ, "PYTHONPATH": str(repo)}, stdin=subprocess.DEVNULL)
        assert bad.returncode == 2 and "--ros2-distro" in bad.stderr and bad.stderr.count("\n") == 1
