"""Tests of the MCAP recorder (core and node)."""

from __future__ import annotations

import io
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from fleet.errors import LogError
from fleet.logs.reader import iter_messages, read_metadata, recorded_counts, summary_counts
from fleet.logs.record import McapRecorder, fleet_metadata, run_recorder, stamp_ns
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace, wait_until
from fleet.runtime.transport import Outbox


def _envelope(stamp: float, seq: int, size: int = 8) -> bytes:
    return msgpack.packb({"v": 1, "stamp": stamp, "seq": seq, "data": list(range(size))})


def _random_log(rng: np.random.Generator, n: int) -> list[tuple[str, bytes, int, int | None]]:
    """(key, payload, log_time_ns, expected publish_time_ns or None for undecodable)."""
    keys = ["fleet/world/clock", "fleet/robot/1/state", "fleet/robot/2/rays", "fleet/map/delta"]
    out = []
    t_ns = 1_700_000_000_000_000_000
    for i in range(n):
        t_ns += int(rng.integers(1, 10_000_000))
        key = keys[int(rng.integers(len(keys)))]
        if rng.random() < 0.1:
            out.append((key, bytes(rng.integers(0, 256, int(rng.integers(0, 20)), dtype=np.uint8)), t_ns, None))
        else:
            stamp = round(float(rng.uniform(0, 1000)), 3)
            out.append((key, _envelope(stamp, i, int(rng.integers(0, 50))), t_ns, round(stamp * 1e9)))
    return out


def test_write_then_read_back_with_the_reference_reader(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    log = _random_log(rng, 400)
    meta = fleet_metadata("[robot]\nv_max_mps = 0.26\n", "name = 'paper'\n", 42)
    path = tmp_path / "run.mcap"
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, meta, chunk_size=2048)
        for key, payload, t_ns, _ in log:
            rec.log(key, payload, t_ns)
        rec.finish()
    # Undecodable ones are recorded, not dropped, and counted. (Random bytes can happen to
    # decode as msgpack but never as a map with a stamp.)
    assert rec.undecodable == sum(1 for *_, p in log if p is None)

    # The mcap package's own (seeking, summary-based) reader is the oracle for the layout.
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {k for k, *_ in log}
        assert len(summary.channels) == len(topics)  # one channel per key
        assert all(c.message_encoding == "msgpack" and c.schema_id == 0 for c in summary.channels.values())
        assert summary.statistics.message_count == len(log)
        got = [(ch.topic, m.data, m.log_time, m.publish_time) for _, ch, m in reader.iter_messages(log_time_order=False)]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    expected = [(k, p, t, t if pub is None else pub) for k, p, t, pub in log]
    assert got == expected
    assert metadata["fleet"]["seed"] == "42" and metadata["fleet"]["config"].startswith("[robot]")
    assert "version" in metadata["fleet"] and "scenario" in metadata["fleet"]

    # ... and fleet.logs.reader agrees.
    assert [(m.key, m.payload, m.log_time_ns, m.publish_time_ns) for m in iter_messages(path)] == expected
    counts = {k: sum(1 for kk, *_ in log if kk == k) for k in topics}
    assert summary_counts(path) == counts
    assert recorded_counts(path) == counts
    assert read_metadata(path)["fleet"] == meta["fleet"]


@settings(max_examples=60, deadline=None)
@given(
    st.one_of(
        st.dictionaries(st.sampled_from(["stamp", "seq", "v", "x"]), st.one_of(st.integers(-5, 2**40), st.floats(allow_nan=True), st.booleans(), st.none(), st.text(max_size=3))),
        st.lists(st.integers(-(2**63), 2**63 - 1), max_size=3),
        st.integers(-(2**63), 2**63 - 1),
    )
)
def test_stamp_ns_matches_a_direct_decode(value: object) -> None:
    got_stamp, got_seq = stamp_ns(msgpack.packb(value))
    stamp = value.get("stamp") if isinstance(value, dict) else None
    seq = value.get("seq") if isinstance(value, dict) else None
    ok_stamp = isinstance(stamp, (int, float)) and not isinstance(stamp, bool) and math.isfinite(stamp) and 0 <= stamp < 2**63 / 1e9  # MCAP times are uint64 ns
    assert got_stamp == (round(stamp * 1e9) if ok_stamp else None)  # type: ignore[operator]
    ok_seq = isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0
    assert got_seq == (seq if ok_seq else None)


def test_stamp_ns_of_garbage_is_none() -> None:
    assert stamp_ns(b"") == (None, None)
    assert stamp_ns(b"\xc1\xc1") == (None, None)


def test_crash_loses_at_most_the_open_chunk(tmp_path: Path) -> None:
    """What another process sees of an unfinished file is what a SIGKILL leaves behind."""
    path = tmp_path / "crash.mcap"
    chunk_size = 1500
    payload_len = len(_envelope(0.0, 0))
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, fleet_metadata("", "", 0), chunk_size=chunk_size)
        for n in range(1, 300):
            rec.log("fleet/robot/1/state", _envelope(n * 0.1, n), n)
            if n % 37 == 0:
                read = [m.payload for m in _read_until_error(path)]
                assert read == [_envelope(i * 0.1, i) for i in range(1, len(read) + 1)]  # a prefix
                # Everything but the open chunk is on disk: its size bounds the loss.
                assert n - len(read) <= chunk_size // payload_len + 1
        rec.flush_chunk()
        assert len(_read_until_error(path)) == 299
        assert read_metadata(path)["fleet"]["seed"] == "0"  # written first, survives
        with pytest.raises(LogError, match="without footer"):
            list(iter_messages(path))
        rec.finish()
    assert len(list(iter_messages(path))) == 299


def _matching(publisher: object) -> bool:
    status = publisher.matching_status  # type: ignore[attr-defined]
    return bool(getattr(status, "matching", status))


def _read_until_error(path: Path) -> list:
    out = []
    try:
        for m in iter_messages(path):
            out.append(m)
    except LogError:
        pass
    return out


def test_metadata_must_be_strings() -> None:
    with pytest.raises(LogError):
        McapRecorder(io.BytesIO(), {"fleet": {"seed": 3}})  # type: ignore[dict-item]


@pytest.mark.timeout(60)
def test_run_recorder_logs_everything_published(tmp_path: Path) -> None:
    ns = unique_namespace()
    path = tmp_path / "node.mcap"
    stop, ready = threading.Event(), threading.Event()
    result: list = []
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as rec_s, loopback_session(endpoint) as pub_s:
        thread = threading.Thread(
            target=lambda: result.append(
                run_recorder(rec_s, ns, str(path), fleet_metadata("c", "s", 1), stop, chunk_size=4096, on_ready=ready.set)
            ),
            daemon=True,
        )
        thread.start()
        try:
            assert ready.wait(10)
            # Wait until the recorder's subscription reached the publisher's side.
            probe = pub_s.declare_publisher(f"{ns}/robot/0/state")
            assert wait_until(lambda: _matching(probe), 10.0)
            counts: dict[str, int] = {}
            out = Outbox(pub_s, ns, counts)
            for i in range(300):
                out.put(f"robot/{i % 3}/state", _envelope(i * 0.1, i, 30), drop=False)
            out.put("other\u00e9/x", b"\x00not msgpack", drop=False)
            assert wait_until(lambda: path.stat().st_size > 0, 5.0)
            time.sleep(0.5)
        finally:
            stop.set()
            thread.join(20)
    assert not thread.is_alive()
    stats = result[0]
    for key, n in counts.items():
        assert stats.counts[key] == n
    assert stats.undecodable >= 1
    got = summary_counts(path)
    for key, n in counts.items():
        assert got[key] == n
    per_key = {}
    for m in iter_messages(path, topics=[f"{ns}/robot/*/state"]):
        per_key.setdefault(m.key, []).append(msgpack.unpackb(m.payload)["seq"])
    assert all(seqs == sorted(seqs) for seqs in per_key.values())  # order kept per publisher


def _channel_topics(path: Path) -> tuple[set[str], dict[str, str]]:
    """The channel topics and the ``fleet`` record, read by the mcap package's own reader."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        fleet = next(dict(m.metadata) for m in reader.iter_metadata() if m.name == "fleet")
        return {c.topic for c in summary.channels.values()}, fleet


@pytest.mark.timeout(60)
def test_recorded_topics_carry_no_namespace(tmp_path: Path) -> None:
    """Two recorders on one router, each under its own namespace, hear the same suffixes:
    their files have the same channel topics, none with the namespace, which the ``fleet``
    record holds once; the reader gives the full keys back."""
    namespaces = [unique_namespace(), unique_namespace()]
    assert namespaces[0] != namespaces[1]
    suffixes = ["world/clock", "robot/1/state", "world/robot/2/scan", "map/delta"]
    stop, ready = threading.Event(), [threading.Event() for _ in namespaces]
    paths = [tmp_path / f"{ns}.mcap" for ns in namespaces]
    results: list = []
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as rec_s, loopback_session(endpoint) as pub_s:
        threads = [threading.Thread(target=lambda ns=ns, path=path, ev=ev: results.append(run_recorder(
            rec_s, ns, str(path), fleet_metadata("c", "s", 1, {"namespace": ns}), stop, on_ready=ev.set)), daemon=True)
            for ns, path, ev in zip(namespaces, paths, ready)]
        for thread in threads:
            thread.start()
        try:
            assert all(ev.wait(10) for ev in ready)
            probes = [pub_s.declare_publisher(f"{ns}/probe") for ns in namespaces]
            assert wait_until(lambda: all(_matching(p) for p in probes), 10.0)
            outs = [Outbox(pub_s, ns, {}) for ns in namespaces]
            for i in range(40):
                for out in outs:
                    out.put(suffixes[i % len(suffixes)], _envelope(i * 0.1, i), drop=False)
            want = 40 * len(namespaces)
            time.sleep(0.3)  # the rest reaches the recorders' queues, which they drain on stop
        finally:
            stop.set()
            for thread in threads:
                thread.join(20)
    assert len(results) == len(namespaces) and sum(r.messages for r in results) == want
    topic_sets = []
    for ns, path in zip(namespaces, paths):
        topics, fleet = _channel_topics(path)
        assert topics == set(suffixes)
        assert not any(ns in t for t in topics)
        assert fleet["topic_namespace"] == ns and fleet["namespace"] == ns
        topic_sets.append(topics)
        assert {m.key for m in iter_messages(path)} == {f"{ns}/{s}" for s in suffixes}
        assert recorded_counts(path) == {f"{ns}/{s}": 10 for s in suffixes}
    assert topic_sets[0] == topic_sets[1]


_RECORDER_CHILD = """
import sys, threading
from fleet.logs.record import fleet_metadata, run_recorder
from fleet.runtime.loopback import session_config
from fleet.runtime.transport import open_session
endpoint, ns, path = sys.argv[1:4]
with open_session(session_config("client", connect=(endpoint,))) as s:
    run_recorder(s, ns, path, fleet_metadata("cfg", "scn", 5), threading.Event(), chunk_size=4096,
                 max_chunk_age_s=3600.0, on_ready=lambda: print("ready", flush=True))
"""


@pytest.mark.timeout(60)
def test_sigkilled_recorder_leaves_a_readable_prefix(tmp_path: Path) -> None:
    ns = unique_namespace()
    path = tmp_path / "killed.mcap"
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as pub_s:
        child = subprocess.Popen(
            [sys.executable, "-c", _RECORDER_CHILD, endpoint, ns, str(path)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            publisher = pub_s.declare_publisher(f"{ns}/robot/1/state")
            assert wait_until(lambda: _matching(publisher), 10.0)
            out = Outbox(pub_s, ns, {})
            sent = 0
            # Publish until several chunks are on disk, then kill mid-chunk.
            deadline = time.monotonic() + 20
            while path.stat().st_size < 20_000 and time.monotonic() < deadline:
                out.put("robot/1/state", _envelope(sent * 0.1, sent, 30), drop=False)
                sent += 1
                time.sleep(0.0005)
            for _ in range(20):
                out.put("robot/1/state", _envelope(sent * 0.1, sent, 30), drop=False)
                sent += 1
            os.kill(child.pid, signal.SIGKILL)
            child.wait(timeout=5)
        finally:
            if child.poll() is None:
                child.kill()
            child.wait(timeout=5)
    size = path.stat().st_size
    assert size >= 20_000
    got: list[int] = []
    with pytest.raises(LogError) as info:
        for m in iter_messages(path):
            got.append(msgpack.unpackb(m.payload)["seq"])
    assert str(path) in str(info.value) and "byte" in str(info.value)
    assert got == list(range(len(got)))  # an in-order prefix, nothing invented
    # At ~330 bytes a message, 20 kB on disk is some 60 messages in full chunks.
    assert 40 <= len(got) < sent
    assert read_metadata(path)["fleet"]["scenario"] == "scn"
    assert recorded_counts(path) is None  # it never finished
