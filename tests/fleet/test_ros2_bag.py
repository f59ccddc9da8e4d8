"""``fleet export --ros2``: the bag read back by rosbags' reader, every message decoded by
two CDR implementations (rosbags' and mcap-ros2-support's, which parses the ros2msg schema
stored in the file), and the content checked against the synthetic run's closed-form motion.

Not checked without ROS 2: ``ros2 bag info`` / ``ros2 bag play`` and RViz2 on the bag.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")
mcap_ros2 = pytest.importorskip("mcap_ros2.decoder")

from fleet.errors import FleetError  # noqa: E402
from fleet.logs.ros2bag import export_ros2_bag, robot_frames  # noqa: E402
from fleet.ros2 import types as T  # noqa: E402
from tests.fleet.synthetic_log import DT, MOTION, N_RAYS, T0_NS, build_run, pose  # noqa: E402


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, Path]:
    d = tmp_path_factory.mktemp("ros2bag")
    run = build_run(d / "run", ticks=40)
    out = d / "bag"
    result = export_ros2_bag(run.mcap, out)
    assert result.error is None and not result.notes
    return result, out


def _rosbags_messages(out: Path) -> dict[str, list[tuple[int, object]]]:
    from rosbags.rosbag2 import Reader

    msgs: dict[str, list[tuple[int, object]]] = {}
    with Reader(out) as reader:
        for conn, t_ns, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((t_ns, T.deserialize(raw, conn.msgtype)))
    return msgs


def test_metadata_topics_types_hashes_and_qos(bag) -> None:
    from rosbags.rosbag2 import Reader

    result, out = bag
    assert sorted(p.name for p in out.iterdir()) == ["bag.mcap", "metadata.yaml"]
    with Reader(out) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert reader.message_count == result.messages
        for topic, c in topics.items():
            assert c.msgcount == result.counts[topic]
            assert c.ext.serialization_format == "cdr"
            assert c.digest == T.type_hash(c.msgtype)
        assert topics["/map"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        assert topics["/robot_1/scan"].ext.offered_qos_profiles[0].durability.name == "VOLATILE"
    want = {"/clock", "/map", "/tf", "/tf_static", "/fleet/zones", "/fleet/holds"} | {
        f"/robot_{r}/{s}" for r in MOTION for s in ("odom", "scan", "plan")}
    assert set(topics) == want


def test_every_message_decodes_the_same_with_an_independent_decoder(bag) -> None:
    from mcap.reader import make_reader

    _, out = bag
    ours = _rosbags_messages(out)
    theirs: dict[str, list[tuple[int, object]]] = {}
    with open(out / "bag.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[mcap_ros2.DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            theirs.setdefault(channel.topic, []).append((message.log_time, decoded))
    assert {t: len(v) for t, v in ours.items()} == {t: len(v) for t, v in theirs.items()}

    def same(a: object, b: object, path: str) -> None:
        if hasattr(a, "__dataclass_fields__"):
            # The message's fields by its definition (rosbags' classes also hold the constants).
            for name, _ in T.typestore().get_msgdef(a.__msgtype__).fields:  # type: ignore[attr-defined]
                same(getattr(a, name), getattr(b, name), f"{path}.{name}")
        elif isinstance(a, np.ndarray) or isinstance(a, list) and a and not hasattr(a[0], "__dataclass_fields__"):
            other = np.frombuffer(b, np.uint8) if isinstance(b, bytes) else np.asarray(b)  # uint8[] as bytes
            assert np.array_equal(np.asarray(a), other, equal_nan=True), path
        elif isinstance(a, list):
            assert len(a) == len(b), path  # type: ignore[arg-type]
            for i, (x, y) in enumerate(zip(a, b)):  # type: ignore[call-overload]
                same(x, y, f"{path}[{i}]")
        elif isinstance(a, float):
            assert a == pytest.approx(b, rel=1e-6, abs=1e-12) or (math.isnan(a) and math.isnan(b)), path
        else:
            assert a == b, path

    for topic, items in ours.items():
        by_time = sorted(theirs[topic], key=lambda x: x[0])
        for (t1, m1), (t2, m2) in zip(sorted(items, key=lambda x: x[0]), by_time):
            assert t1 == t2
            same(m1, m2, topic)


def test_frames_and_poses_follow_the_run(bag) -> None:
    _, out = bag
    msgs = _rosbags_messages(out)
    statics = {(tf.header.frame_id, tf.child_frame_id) for _, m in msgs["/tf_static"] for tf in m.transforms}
    for r in MOTION:
        odom, base, laser = robot_frames(r)
        assert ("map", odom) in statics and (base, laser) in statics
    for t_ns, m in msgs["/tf"]:
        (tf,) = m.transforms
        rid = int(tf.child_frame_id.split("/")[0].split("_")[1])
        assert tf.header.frame_id == robot_frames(rid)[0]
        t = (t_ns - T0_NS) * 1e-9
        x, y, th = pose(rid, round(t / DT) * DT)
        assert (tf.transform.translation.x, tf.transform.translation.y) == pytest.approx((x, y), abs=1e-6)
        assert math.remainder(T.yaw_of(tf.transform.rotation) - th, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
        assert T.time_s(tf.header.stamp) == pytest.approx(t_ns * 1e-9, abs=1e-6)
    for r in MOTION:
        scans = msgs[f"/robot_{r}/scan"]
        assert len(scans) == 20 and all(m.header.frame_id == robot_frames(r)[2] and len(m.ranges) == N_RAYS
                                        for _, m in scans)
        (_, plan), = msgs[f"/robot_{r}/plan"]
        assert plan.header.frame_id == "map" and len(plan.poses) == 11
        assert (plan.poses[-1].pose.position.x, plan.poses[-1].pose.position.y) == pytest.approx(pose(r, 5.0)[:2],
                                                                                               abs=1e-5)
    grids = msgs["/map"]
    first, last = grids[0][1], grids[-1][1]
    assert (first.info.width, first.info.height) == (80, 80) and first.info.resolution == pytest.approx(0.05)
    assert set(np.unique(first.data)) <= {-1, 0, 100} and (first.data == 100).any()
    assert not np.array_equal(first.data, last.data)  # the merged rays changed the map
    (_, zones), = msgs["/fleet/zones"]
    assert any(mk.text for mk in zones.markers)
    assert len(msgs["/clock"]) == 40


def test_existing_output_directory_is_refused(tmp_path: Path) -> None:
    run = build_run(tmp_path / "run", ticks=3)
    (tmp_path / "bag").mkdir()
    with pytest.raises(FleetError):
        export_ros2_bag(run.mcap, tmp_path / "bag")


def test_cli_export_ros2_writes_a_bag_and_refuses_to_overwrite(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    from rosbags.rosbag2 import Reader

    run = build_run(tmp_path / "run", ticks=5)
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(repo)}

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "fleet.cli", *args], check=False, capture_output=True, text=True,
                              timeout=120, cwd=repo, env=env, stdin=subprocess.DEVNULL)

    out = tmp_path / "bag"
    done = cli("export", "--ros2", str(run.mcap), str(out))
    assert done.returncode == 0, done.stderr
    with Reader(out) as reader:
        assert reader.message_count > 0 and "/tf" in {c.topic for c in reader.connections}
    again = cli("export", "--ros2", str(run.mcap), str(out))
    assert again.returncode == 2 and again.stderr.strip().count("\n") == 0 and "exists already" in again.stderr
