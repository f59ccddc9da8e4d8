"""Tests of fleet.logs.foxglove: the export read back by independent readers (the TypeScript
``@mcap/core`` run by node, and a protobuf wire decoder here that takes its field numbers
from the schema in the file), and ``fleet view`` through a real WebSocket client."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import shutil
import struct
import subprocess
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from fleet.logs.foxglove import export_foxglove, run_view
from fleet.grid import GridGraph
from fleet.logs.reader import iter_messages
from fleet.mapio import read_ros_map
from fleet.messages import RayBatch
from tests.fleet import synthetic_log as syn
from tests.fleet.synthetic_log import build_run

pytest.importorskip("foxglove", reason="foxglove-sdk is not installed")


# ----------------------------------------------------------------------------- a protobuf reader


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def _wire(buf: bytes) -> list[tuple[int, int, Any]]:
    """(field number, wire type, raw value) of every field of one protobuf message."""
    out, i = [], 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v, i = buf[i:i + 8], i + 8
        elif wt == 2:
            n, i = _varint(buf, i)
            v, i = buf[i:i + n], i + n
        elif wt == 5:
            v, i = buf[i:i + 4], i + 4
        else:
            raise ValueError(f"wire type {wt}")
        out.append((num, wt, v))
    return out


class Protobuf:
    """Decodes messages with the field names and numbers of a FileDescriptorSet (descriptor.proto
    numbering: set.file = 1; file.package = 2, message_type = 4; message.name = 1, field = 2,
    nested_type = 3; field.name = 1, number = 3, label = 4, type = 5, type_name = 6)."""

    def __init__(self, fds: bytes) -> None:
        self.types: dict[str, dict[int, tuple[str, int, int, str]]] = {}
        for num, _, f in _wire(fds):
            if num != 1:
                continue
            fields = _wire(f)
            pkg = next((v.decode() for n, _, v in fields if n == 2), "")
            for n, _, m in fields:
                if n == 4:
                    self._message(pkg, m)

    def _message(self, prefix: str, m: bytes) -> None:
        fields = _wire(m)
        name = prefix + "." + next(v.decode() for n, _, v in fields if n == 1)
        table = {}
        for n, _, f in fields:
            if n == 2:
                ff = {k: v for k, _, v in _wire(f)}
                table[ff[3]] = (ff[1].decode(), ff.get(4, 1), ff[5], ff.get(6, b"").decode().lstrip("."))
            elif n == 3:
                self._message(name, f)
        self.types[name] = table

    def decode(self, type_name: str, buf: bytes) -> dict[str, Any]:
        table = self.types[type_name]
        out: dict[str, Any] = {}
        for num, wt, raw in _wire(buf):
            name, label, typ, sub = table[num]
            if typ == 11:
                vals = [self.decode(sub, raw)]
            elif typ == 1:
                vals = list(struct.unpack(f"<{len(raw) // 8}d", raw))
            elif typ == 2:
                vals = list(struct.unpack(f"<{len(raw) // 4}f", raw))
            elif typ in (6, 7, 15, 16):  # fixed64, fixed32, sfixed32, sfixed64
                fmt = {6: "Q", 7: "I", 15: "i", 16: "q"}[typ]
                vals = list(struct.unpack(f"<{len(raw) // struct.calcsize(fmt)}{fmt}", raw))
            elif typ == 9:
                vals = [raw.decode()]
            elif typ == 12:
                vals = [bytes(raw)]
            elif wt == 2:  # packed varints
                vals, i = [], 0
                while i < len(raw):
                    v, i = _varint(raw, i)
                    vals.append(v)
            else:
                vals = [raw]
            if label == 3:
                out.setdefault(name, []).extend(vals)
            else:
                out[name] = vals[-1]
        return out


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    return build_run(tmp_path_factory.mktemp("run"), ticks=50)


@pytest.fixture(scope="module")
def exported(run, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("fox") / "fox.mcap"
    res = export_foxglove(run.mcap, out, map_period_s=1.0)
    return out, res


def _truth_counts(run) -> dict[str, int]:
    """Messages per exported topic, from the synthetic run's known content."""
    c = {"/tf": 0, "/tf_static": len(syn.MOTION), "/scene/robots": 0, "/scene/waypoints": 0, "/scene/paths": 0,
         "/scene/obstacles": 0, "/scene/zones": 1}
    for key, n in run.counts.items():
        if key.endswith("/state"):
            c["/tf"] += n
            c["/scene/robots"] += n
        elif "/status/" in key:
            c["/scene/waypoints"] += n
        elif key.endswith("/path"):
            c["/scene/paths"] += n
        elif key.endswith("world/obstacles"):
            c["/scene/obstacles"] += n
        elif key.endswith("/scan"):
            c[f"/robot_{key.split('/')[-2]}/scan"] = n
    return c


NODE_READER = r"""
const fs = require("fs");
const { McapStreamReader } = require("@mcap/core");
const { decompress } = require("fzstd");
const reader = new McapStreamReader({ decompressHandlers: { zstd: (buf, size) => decompress(buf, new Uint8Array(Number(size))) } });
reader.append(fs.readFileSync(process.argv[2]));
const schemas = {}, channels = {}, counts = {};
let footer = false, metadata = [];
for (let rec; (rec = reader.nextRecord()); ) {
  if (rec.type === "Schema") schemas[rec.id] = { name: rec.name, encoding: rec.encoding, bytes: rec.data.length };
  else if (rec.type === "Channel") channels[rec.id] = { topic: rec.topic, schemaId: rec.schemaId, messageEncoding: rec.messageEncoding };
  else if (rec.type === "Message") { const t = channels[rec.channelId].topic; counts[t] = (counts[t] || 0) + 1; }
  else if (rec.type === "Metadata") metadata.push(rec.name);
  else if (rec.type === "Footer") footer = true;
}
const out = {};
for (const c of Object.values(channels)) out[c.topic] = { schema: schemas[c.schemaId], messageEncoding: c.messageEncoding, count: counts[c.topic] || 0 };
console.log(JSON.stringify({ channels: out, footer, done: reader.done(), metadata }));
"""


@pytest.fixture(scope="module")
def node_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    npm, node = shutil.which("npm"), shutil.which("node")
    if npm is None or node is None:
        pytest.skip("node and npm are needed for the @mcap/core reader")
    d = tmp_path_factory.mktemp("npm")
    try:
        res = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--prefix", str(d), "@mcap/core@2", "fzstd"],
                             capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.skip("npm install of @mcap/core timed out")
    if res.returncode != 0:
        pytest.skip(f"npm install of @mcap/core failed: {res.stderr.strip()[-300:]}")
    (d / "read.js").write_text(NODE_READER)
    return d


def test_node_mcap_reader_sees_foxglove_schemas_and_counts(run, exported, node_mcap: Path) -> None:
    path, res = exported
    p = subprocess.run(["node", str(node_mcap / "read.js"), str(path)], capture_output=True, text=True, timeout=60,
                       cwd=node_mcap)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    assert got["footer"] and got["done"] and "fleet" in got["metadata"]
    channels = got["channels"]
    kinds = {"/map": "foxglove.Grid", "/tf": "foxglove.FrameTransforms", "/tf_static": "foxglove.FrameTransforms",
             "/robot_1/scan": "foxglove.LaserScan", "/robot_2/scan": "foxglove.LaserScan"}
    for topic, c in channels.items():
        want = kinds.get(topic, "foxglove.SceneUpdate")
        assert c["schema"]["name"] == want and c["schema"]["encoding"] == "protobuf", topic
        assert c["messageEncoding"] == "protobuf" and c["schema"]["bytes"] > 100
    truth = _truth_counts(run)
    assert {t: c["count"] for t, c in channels.items() if t != "/map"} == truth
    # one grid at the start, then at most one per simulated second, and the final state
    assert 2 <= channels["/map"]["count"] <= 2 + math.ceil(run.ticks * syn.DT / 1.0)
    assert res.counts == {t: c["count"] for t, c in channels.items()}


def _oracle_grid(run) -> GridGraph:
    occ = read_ros_map(run.map_yaml)
    g = GridGraph.from_occupancy(occ, run.config.grid.inflation_radius_m, run.config.grid.unknown_is_obstacle)
    per_tick: dict[int, list[RayBatch]] = {}
    for m in iter_messages(run.mcap, topics=["*/robot/*/rays"]):
        b = RayBatch.decode(m.payload)
        per_tick.setdefault(b.tick, []).append(b)
    for tick in sorted(per_tick):
        bs = sorted((b for b in per_tick[tick] if len(b.hit)), key=lambda b: b.robot_id)
        if bs:
            g.update(np.concatenate([np.broadcast_to(b.origin, (len(b.hit), 2)) for b in bs]),
                     np.concatenate([b.ends.astype(np.float64) for b in bs]),
                     np.concatenate([b.hit.astype(bool) for b in bs]))
    return g


def test_exported_messages_decode_to_the_run(run, exported) -> None:
    path, _ = exported
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        msgs = [(s, c, m) for s, c, m in reader.iter_messages(log_time_order=False)]
        fleet = next(dict(r.metadata) for r in reader.iter_metadata() if r.name == "fleet")
    # The run's fleet record comes along, but not topic_namespace: this file's topics are not under it.
    assert fleet["namespace"] == run.namespace and fleet["seed"] == "7" and "topic_namespace" not in fleet
    # concatenated FileDescriptorSets are one set (repeated fields merge)
    pb = Protobuf(b"".join({s.id: s.data for s, _, _ in msgs}.values()))
    # poses: every transform is the robot's closed-form pose at the message's simulated time
    first_ns = min(m.log_time for _, _, m in msgs)
    tfs = [(pb.decode("foxglove.FrameTransforms", m.data), m.log_time) for s, c, m in msgs if c.topic == "/tf"]
    for tf, t_ns in tfs:
        (f,) = tf["transforms"]
        rid = int(f["child_frame_id"].split("/")[0].split("_")[1])
        x, y, th = syn.pose(rid, (t_ns - first_ns) / 1e9)
        assert (f["parent_frame_id"], f["child_frame_id"]) == (f"robot_{rid}/odom", f"robot_{rid}/base_link")
        assert f["translation"]["x"] == pytest.approx(x, abs=1e-6) and f["translation"]["y"] == pytest.approx(y, abs=1e-6)
        assert 2 * math.atan2(f["rotation"].get("z", 0.0), f["rotation"]["w"]) == pytest.approx(th, abs=1e-9)
        ts = f["timestamp"]
        assert ts.get("seconds", 0) * 10**9 + ts.get("nanos", 0) == t_ns  # google.protobuf.Timestamp
    # REP-105: map -> robot_N/odom -> robot_N/base_link -> robot_N/base_scan, the statics once per robot
    statics = [(f["parent_frame_id"], f["child_frame_id"]) for s, c, m in msgs if c.topic == "/tf_static"
               for f in pb.decode("foxglove.FrameTransforms", m.data)["transforms"]]
    assert sorted(statics) == sorted([("map", f"robot_{r}/odom") for r in syn.MOTION] +
                                     [(f"robot_{r}/base_link", f"robot_{r}/base_scan") for r in syn.MOTION])
    # the body is the configured footprint disk, in the robot's base_link
    body = pb.decode("foxglove.SceneUpdate", next(m.data for s, c, m in msgs if c.topic == "/scene/robots"))
    (ent,) = body["entities"]
    assert ent["frame_id"].endswith("/base_link") and not ent.get("cubes")
    assert ent["cylinders"][0]["size"]["x"] == pytest.approx(2 * run.config.robot.footprint_radius_m)
    # the last grid is M(k) after every merge, rebuilt here from the rays
    grids = [m for s, c, m in msgs if c.topic == "/map"]
    g = pb.decode("foxglove.Grid", grids[-1].data)
    cols = g["column_count"]
    rows = len(g["data"]) // (4 * cols)
    assert (rows, cols) == (syn.CELLS, syn.CELLS) and g["cell_size"]["x"] == pytest.approx(syn.RES)
    assert g["pose"]["position"]["x"] == pytest.approx(syn.ORIGIN[0])
    rgba = np.frombuffer(g["data"], np.uint8).reshape(rows, cols, 4)
    oracle = _oracle_grid(run)
    assert np.array_equal(rgba[..., 0] == 20, oracle.occ)  # evidence is the dark colour
    assert np.array_equal((rgba[..., 0] == 180) & (rgba[..., 1] == 225), oracle.vertices & ~oracle.occ)
    # scans: angles and ranges as recorded
    scans = [pb.decode("foxglove.LaserScan", m.data) for s, c, m in msgs if c.topic == "/robot_1/scan"]
    assert all(sc["frame_id"] == "robot_1/base_scan" for sc in scans)
    x, y, th = syn.pose(1, 0.0)
    want = syn.scan_ranges(x, y, th, 0.0)
    assert np.allclose(scans[0]["ranges"], want.astype(np.float64))
    assert scans[0].get("start_angle", 0.0) == 0.0
    assert scans[0]["end_angle"] == pytest.approx(2 * math.pi * (syn.N_RAYS - 1) / syn.N_RAYS)
    # obstacles: the box appears at 2 s and is deleted at 4 s
    obs = [(pb.decode("foxglove.SceneUpdate", m.data), (m.log_time - first_ns) / 1e9) for s, c, m in msgs
           if c.topic == "/scene/obstacles"]
    for upd, t in obs:
        present = syn.BOX_APPEAR_S <= t + 1e-9 < syn.BOX_VANISH_S
        assert len(upd.get("entities", [])) == int(present)
    assert any(u.get("deletions") for u, _ in obs)


def test_truncated_input_exports_a_complete_file(run, tmp_path: Path) -> None:
    data = run.mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = export_foxglove(cut, tmp_path / "fox.mcap", map_yaml=run.map_yaml)
    assert res.error is not None and "truncated" in res.error.reason
    with open(tmp_path / "fox.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()  # a footer and summary: the output is whole
    assert summary is not None and 0 < sum(summary.statistics.channel_message_counts.values()) < sum(
        _truth_counts(run).values())


@pytest.mark.process
def test_view_serves_a_replay_over_websocket(run) -> None:
    pytest.importorskip("websockets", reason="the websockets package is needed for a client")
    from websockets.asyncio.client import connect

    from fleet.logs.replay import replay_log
    from fleet.logs.replay import MonotonicClock
    from fleet.runtime.loopback import free_tcp_port, loopback_router, loopback_session, session_config, unique_namespace

    ns = unique_namespace("view")
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as pub:
        stop = threading.Event()
        ready = threading.Event()
        port_box: list[int] = []
        counts: dict[str, int] = {}

        def serve() -> None:
            counts.update(run_view(session_config("client", connect=(endpoint,)), ns, "127.0.0.1", free_tcp_port(),
                                   stop, map_yaml=run.map_yaml, out=lambda s: None,
                                   on_ready=lambda p: (port_box.append(p), ready.set())))

        server = threading.Thread(target=serve, daemon=True)
        server.start()
        assert ready.wait(20), "the view did not start"
        publishers: dict[str, Any] = {}

        def put(key: str, payload: bytes) -> None:
            if key not in publishers:
                publishers[key] = pub.declare_publisher(key)
            publishers[key].put(payload)

        feeding = threading.Event()
        feeder = threading.Thread(target=lambda: replay_log(
            run.mcap, put, MonotonicClock(), speed=5.0, namespace=ns, loop=True, stop=feeding.is_set), daemon=True)
        feeder.start()

        async def client() -> tuple[list[dict[str, Any]], list[tuple[int, bytes]]]:
            advertised: dict[int, dict[str, Any]] = {}
            data: list[tuple[int, bytes]] = []
            async with connect(f"ws://127.0.0.1:{port_box[0]}", subprotocols=["foxglove.sdk.v1",
                                                                                 "foxglove.websocket.v1"],
                               max_size=None) as ws:
                # A subscription sent right after the advertise was once refused as "unknown
                # channel" (the server's log in CI) and no data came: a client subscribes again,
                # under a new id, while none has come for 2 s. Data under any of its ids counts.
                sub_ids: list[int] = []
                deadline = asyncio.get_running_loop().time() + 20
                while asyncio.get_running_loop().time() < deadline and len(data) < 20:
                    try:
                        msg = await asyncio.wait_for(ws.recv(), timeout=2)
                    except TimeoutError:
                        msg = None
                    if isinstance(msg, str):
                        op = json.loads(msg)
                        if op.get("op") == "advertise":
                            for ch in op["channels"]:
                                advertised[ch["id"]] = ch
                        elif op.get("op") == "unadvertise":
                            for cid in op.get("channelIds", []):
                                advertised.pop(cid, None)
                    elif msg is not None and msg[0] == 1:  # MessageData: opcode, subscription id, log time, payload
                        sub_id, t_ns = struct.unpack_from("<IQ", msg, 1)
                        assert sub_id in sub_ids
                        data.append((t_ns, bytes(msg[13:])))
                    tf = [c for c in advertised.values() if c["topic"] == "/tf"]
                    if tf and (not sub_ids or (msg is None and not data)):
                        if sub_ids:  # one subscription at a time: no message is counted twice
                            await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [sub_ids[-1]]}))
                        sub_ids.append(7 + len(sub_ids))
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": sub_ids[-1], "channelId": tf[0]["id"]}]}))
            return list(advertised.values()), data

        try:
            channels, data = asyncio.run(client())
        finally:
            feeding.set()
            stop.set()
            server.join(15)
            feeder.join(15)
    tf = next(c for c in channels if c["topic"] == "/tf")
    assert tf["schemaName"] == "foxglove.FrameTransforms" and tf["encoding"] == "protobuf"
    assert tf.get("schemaEncoding", "protobuf") == "protobuf"
    pb = Protobuf(base64.b64decode(tf["schema"]))
    assert len(data) >= 20
    starts = {rid: syn.pose(rid, 0.0) for rid in syn.MOTION}
    for _, payload in data:
        (f,) = pb.decode("foxglove.FrameTransforms", payload)["transforms"]
        rid = int(f["child_frame_id"].split("/")[0].split("_")[1])
        x0, y0, th = starts[rid]
        # on the robot's line, within the 5 s of its motion
        assert f["translation"]["y"] == pytest.approx(y0, abs=1e-6)
        assert abs(f["translation"]["x"] - x0) <= syn.MOTION[rid][3] * run.ticks * syn.DT + 1e-6
    assert {"/map", "/tf", "/scene/robots"} <= {c["topic"] for c in channels}
    assert counts.get("/tf", 0) >= len(data)
