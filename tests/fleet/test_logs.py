"""Tests of fleet.logs.reader: reading complete, truncated and corrupt MCAP logs."""

from __future__ import annotations

import io
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from fleet.errors import LogError
from fleet.logs.reader import (
    LogMessage,
    iter_messages,
    read_health,
    read_metadata,
    recorded_counts,
    summary_counts,
)
from fleet.logs.record import McapRecorder, fleet_metadata
from fleet.logs.run_info import log_namespace
from tests.fleet.synthetic_log import chunk_ends

KEYS = ("fleet/world/clock", "fleet/robot/1/state", "fleet/robot/2/state", "fleet/robot/1/rays", "fleet/map/delta")


def _write(path: Path, n: int = 240, chunk_size: int = 1024, seed: int = 0) -> list[LogMessage]:
    rng = np.random.default_rng(seed)
    expected = []
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, fleet_metadata("cfg", "scn", seed), chunk_size=chunk_size, namespace="fleet")
        for i in range(n):
            key = KEYS[int(rng.integers(len(KEYS)))]
            stamp = i * 0.1
            payload = msgpack.packb({"v": 1, "stamp": stamp, "seq": i, "r": rng.random(int(rng.integers(1, 12))).tolist()})
            log_ns = 5_000_000_000 + i * 1_000_000
            rec.log(key, payload, log_ns)
            expected.append(LogMessage(key, log_ns, round(stamp * 1e9), payload))
        rec.finish()
    return expected


def _read(path: Path, **kw: object) -> tuple[list[LogMessage], LogError | None]:
    got: list[LogMessage] = []
    try:
        for m in iter_messages(path, **kw):  # type: ignore[arg-type]
            got.append(m)
    except LogError as exc:
        return got, exc
    return got, None


@pytest.fixture(scope="module")
def full_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[LogMessage]]:
    path = tmp_path_factory.mktemp("logs") / "full.mcap"
    return path, _write(path)


def test_complete_file_reads_back_without_error(full_log: tuple[Path, list[LogMessage]]) -> None:
    path, expected = full_log
    got, err = _read(path)
    assert err is None
    assert got == expected


def test_chunked_messages_read_as_the_mcap_package_reads_them(tmp_path: Path) -> None:
    """The chunk parser reads message records itself: it must agree with mcap's own reader,
    empty payloads and chunks spanning several channels included."""
    path = tmp_path / "sizes.mcap"
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, fleet_metadata("cfg", "scn", 0), chunk_size=300, namespace="fleet")
        for i in range(200):
            rec.log(KEYS[i % len(KEYS)], bytes(range(i % 40)), 1_000 + i)  # payloads of 0..39 bytes
        rec.finish()
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        namespace = next(m.metadata["topic_namespace"] for m in reader.iter_metadata() if m.name == "fleet")
        want = [(f"{namespace}/{c.topic}", m.log_time, m.publish_time, m.data) for _, c, m in reader.iter_messages()]
    got, err = _read(path)
    assert err is None and len(want) == 200
    assert [(m.key, m.log_time_ns, m.publish_time_ns, m.payload) for m in got] == want


def test_topic_and_time_filters(full_log: tuple[Path, list[LogMessage]]) -> None:
    path, expected = full_log
    got, err = _read(path, topics=["fleet/robot/*/state", "fleet/map/delta"], start_s=3.0, end_s=12.0)
    assert err is None
    want = [
        m
        for m in expected
        if (m.key.startswith("fleet/robot/") and m.key.endswith("/state") or m.key == "fleet/map/delta")
        and 3.0e9 <= m.publish_time_ns <= 12.0e9
    ]
    assert got == want and want
    assert _read(path, topics=[])[0] == []
    assert summary_counts(path) == {k: sum(m.key == k for m in expected) for k in KEYS if any(m.key == k for m in expected)}


def test_truncated_at_many_offsets_yields_every_complete_chunk(
    full_log: tuple[Path, list[LogMessage]], tmp_path: Path
) -> None:
    path, expected = full_log
    data = path.read_bytes()
    ends = chunk_ends(path)
    assert len(ends) >= 5, "need several chunks for this test to mean anything"
    first_chunk = min(end for end, _ in ends)
    cuts = sorted(set(np.linspace(0, len(data) - 1, 97).astype(int).tolist()) | {end for end, _ in ends} | {8, 9, 17})
    cut_path = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        got, err = _read(cut_path)
        assert err is not None, f"cut at {cut}: no error for a truncated file"
        assert str(cut_path) in str(err)
        if cut >= len("\x89MCAP0\r\n"):
            assert "byte" in err.reason, err.reason
        # Exactly the messages of the chunks that end at or before the cut.
        want = sum(n for end, n in ends if end <= cut)
        assert got == expected[: len(got)], f"cut at {cut}: not a prefix"
        assert len(got) == want, f"cut at {cut}: {len(got)} messages, expected {want}"
        if cut >= first_chunk:
            assert read_metadata(cut_path)["fleet"]["scenario"] == "scn"
        assert summary_counts(cut_path, strict=False) == {
            k: n for k in KEYS if (n := sum(m.key == k for m in expected[:want]))
        }


def test_flipped_bytes_inside_a_chunk_lose_that_chunk_only(full_log: tuple[Path, list[LogMessage]], tmp_path: Path) -> None:
    # Issue 12 item 7: one flipped bit in chunk 1 of 26 used to leave 345 of 8,770 messages
    # readable. Now the damaged chunk is skipped, every other chunk is read, and the error
    # says how many messages were lost (from the message indexes after the chunk).
    path, expected = full_log
    data = bytearray(path.read_bytes())
    ends = chunk_ends(path)
    rng = np.random.default_rng(1)
    bad = tmp_path / "bad.mcap"
    for k in (1, 3, len(ends) - 1):
        start = ends[k - 1][0] if k > 0 else 0
        end = ends[k][0]
        corrupt = bytearray(data)
        pos = int(rng.integers(end - 40, end - 1))  # inside the compressed payload
        corrupt[pos] ^= 0xFF
        bad.write_bytes(bytes(corrupt))
        got, err = _read(bad)
        assert err is not None and "corrupt" in err.reason, (k, err)
        before = sum(n for e, n in ends[:k])
        lost = ends[k][1]
        assert got == expected[:before] + expected[before + lost:]
        assert f"{lost} messages lost" in err.reason, err.reason
        health = read_health(bad)
        assert health.messages_lost == lost and len(health.damage) == 1 and health.truncated is None
        assert start < end


def test_a_damaged_record_frame_is_skipped_to_the_next_chunk(full_log: tuple[Path, list[LogMessage]],
                                                               tmp_path: Path) -> None:
    path, expected = full_log
    data = bytearray(path.read_bytes())
    ends = chunk_ends(path)
    k = 2
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    at = sorted(i.chunk_start_offset for i in summary.chunk_indexes)[k]
    assert data[at] == 0x06  # chunk k's opcode
    data[at + 1:at + 9] = (2**40).to_bytes(8, "little")  # a length that overruns the file
    bad = tmp_path / "frame.mcap"
    bad.write_bytes(bytes(data))
    got, err = _read(bad)
    assert err is not None and "skipped" in err.reason, err
    before = sum(n for e, n in ends[:k])
    assert got[:before] == expected[:before]
    assert got[before:] == expected[len(expected) - (len(got) - before):]  # then the chunks after it
    assert len(got) == len(expected) - ends[k][1]


def _late_channel_log(path: Path) -> tuple[list[LogMessage], list[tuple[int, int]]]:
    """A log whose second channel (``map/delta``) is first used, and so defined, in chunk 1."""
    expected = []
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, fleet_metadata("cfg", "scn", 0), chunk_size=1024, namespace="fleet")
        for i in range(200):
            key = "fleet/map/delta" if i >= 40 and i % 2 else "fleet/world/clock"
            payload = msgpack.packb({"v": 1, "stamp": i * 0.1, "seq": i, "pad": "x" * 40})
            log_ns = 5_000_000_000 + i * 1_000_000
            rec.log(key, payload, log_ns)
            expected.append(LogMessage(key, log_ns, round(i * 0.1 * 1e9), payload))
        rec.finish()
    return expected, chunk_ends(path)


def test_a_channel_defined_in_a_damaged_chunk_is_taken_from_the_summary(tmp_path: Path) -> None:
    # Found by tests/faults/test_damaged_logs.py: a flipped bit in the chunk that held a
    # Channel record stopped the reader at the next message on that channel ("unknown
    # channel"). The summary section repeats every channel.
    path = tmp_path / "late.mcap"
    expected, ends = _late_channel_log(path)
    first_delta = next(i for i, m in enumerate(expected) if m.key == "fleet/map/delta")
    k = next(j for j in range(len(ends)) if sum(n for _, n in ends[: j + 1]) > first_delta)
    assert 0 < k < len(ends) - 2, (k, len(ends))
    data = bytearray(path.read_bytes())
    data[ends[k][0] - 20] ^= 0x04
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    got, err = _read(bad)
    before = sum(n for _, n in ends[:k])
    assert got == expected[:before] + expected[before + ends[k][1]:]
    assert err is not None and f"{ends[k][1]} messages lost" in err.reason, err
    # Without a summary (the file cut after chunk k + 1) those messages cannot be named:
    # counted lost, and reading goes on.
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(data[: ends[k + 1][0]]))
    health = read_health(cut)
    kept = [m for m in expected[before + ends[k][1]: before + ends[k][1] + ends[k + 1][1]] if m.key != "fleet/map/delta"]
    assert _read(cut)[0] == expected[:before] + kept
    assert health.orphaned == ends[k + 1][1] - len(kept) > 0
    assert health.messages_lost == ends[k][1] + health.orphaned


def test_garbage_after_the_header(full_log: tuple[Path, list[LogMessage]], tmp_path: Path) -> None:
    path, _ = full_log
    data = path.read_bytes()
    rng = np.random.default_rng(2)
    bad = tmp_path / "garbage.mcap"
    for seed_cut in (8, 40, 300):
        bad.write_bytes(data[:seed_cut] + rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
        got, err = _read(bad)
        assert err is not None and str(bad) in str(err)
        assert got == []


def test_huge_record_length_is_reported_not_allocated(full_log: tuple[Path, list[LogMessage]], tmp_path: Path) -> None:
    path, _ = full_log
    data = bytearray(path.read_bytes())
    # Overwrite the header record's length with 2**62.
    data[9:17] = (2**62).to_bytes(8, "little")
    bad = tmp_path / "huge.mcap"
    bad.write_bytes(bytes(data))
    got, err = _read(bad)
    assert got == [] and err is not None and "truncated" in err.reason


@pytest.mark.parametrize(
    ("content", "reason"),
    [(b"", "empty"), (b"hello, world\n" * 10, "not an MCAP"), (b"\x89MCAP0\r", "not an MCAP")],
)
def test_not_an_mcap_file(tmp_path: Path, content: bytes, reason: str) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(content)
    for call in (lambda: list(iter_messages(bad)), lambda: read_metadata(bad), lambda: summary_counts(bad)):
        with pytest.raises(LogError, match=reason) as info:
            call()
        assert info.value.file == str(bad)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such file") as info:
        list(iter_messages(tmp_path / "nope.mcap"))
    assert info.value.file == str(tmp_path / "nope.mcap")


# --------------------------------------------------------------------------- topic formats
# Logs recorded before ``topic_namespace`` have the full key as every topic; the recorder now
# writes the key under the namespace (issue 16 item 4). Both must read as the same keys.

SUFFIXES = ("world/clock", "robot/1/state", "robot/2/state", "world/robot/2/scan", "map/delta", "scheduler/task/1")


def _messages(namespace: str, n: int = 90) -> list[LogMessage]:
    out = []
    for i in range(n):
        payload = msgpack.packb({"v": 1, "stamp": i * 0.1, "seq": i, "x": [i] * (i % 7)})
        out.append(LogMessage(f"{namespace}/{SUFFIXES[(i * 5) % len(SUFFIXES)]}", 9_000_000_000 + i * 3_000_000,
                              round(i * 0.1 * 1e9), payload))
    return out


def _write_old_format(path: Path, messages: list[LogMessage], namespace: str) -> None:
    """A log as the recorder wrote it before ``topic_namespace``, written with the mcap
    package's own writer: every channel's topic is the full key, the counts too."""
    counts: dict[str, str] = {}
    with open(path, "wb") as fh:
        writer = Writer(fh, chunk_size=700, compression=CompressionType.ZSTD)
        writer.start(profile="", library="rgbrhc-fleet 0.1.0")
        writer.add_metadata("fleet", {"config": "", "scenario": "", "seed": "0", "version": "0.1.0",
                                      "namespace": namespace})
        channels: dict[str, int] = {}
        for m in messages:
            if m.key not in channels:
                channels[m.key] = writer.register_channel(topic=m.key, message_encoding="msgpack", schema_id=0)
            writer.add_message(channel_id=channels[m.key], log_time=m.log_time_ns, data=m.payload,
                               publish_time=m.publish_time_ns)
            counts[m.key] = str(int(counts.get(m.key, "0")) + 1)
        writer.add_metadata("fleet.counts", {**counts, "_undecodable": "0"})
        writer.finish()


def _write_new_format(path: Path, messages: list[LogMessage], namespace: str) -> None:
    with open(path, "wb") as fh:
        rec = McapRecorder(fh, fleet_metadata("", "", 0, {"namespace": namespace}), chunk_size=700, namespace=namespace)
        for m in messages:
            rec.log(m.key, m.payload, m.log_time_ns)
        rec.finish()


def _mcap_topics(path: Path) -> tuple[set[str], dict[str, dict[str, str]]]:
    """Channel topics and metadata as the mcap package reads them (not fleet.logs.reader)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        topics = {c.topic for _, c, _ in reader.iter_messages()}
        return topics, {m.name: dict(m.metadata) for m in reader.iter_metadata()}


@pytest.mark.parametrize("namespace", ["fleet_f99901e9", "lab/run_2"])
def test_old_and_new_topic_formats_read_as_the_same_full_keys(tmp_path: Path, namespace: str) -> None:
    messages = _messages(namespace)
    old, new = tmp_path / "old.mcap", tmp_path / "new.mcap"
    _write_old_format(old, messages, namespace)
    _write_new_format(new, messages, namespace)
    old_topics, old_meta = _mcap_topics(old)
    new_topics, new_meta = _mcap_topics(new)
    assert old_topics == {m.key for m in messages}
    assert new_topics == set(SUFFIXES)  # the namespace is in no topic...
    assert new_meta["fleet"]["topic_namespace"] == namespace  # ...but once in the metadata
    assert "topic_namespace" not in old_meta["fleet"]
    assert set(new_meta["fleet.counts"]) - {"_undecodable"} == set(SUFFIXES)
    for path in (old, new):
        assert list(iter_messages(path)) == messages
        assert [m.key for m in iter_messages(path, topics=["*/map/delta"])] == [
            m.key for m in messages if m.key.endswith("/map/delta")]
        assert [m.key for m in iter_messages(path, topics=[f"{namespace}/robot/*/state"])] == [
            m.key for m in messages if m.key.endswith("/state")]
        assert list(iter_messages(path, topics=["robot/*"])) == []  # the globs are on full keys
        want = {k: sum(m.key == k for m in messages) for k in {m.key for m in messages}}
        assert summary_counts(path) == want and recorded_counts(path) == want
        assert log_namespace(read_metadata(path)) == namespace


def test_two_namespaces_record_the_same_topics(tmp_path: Path) -> None:
    paths = {ns: tmp_path / f"{ns}.mcap" for ns in ("fleet_0a1b2c3d", "fleet_4e5f6a7b")}
    for ns, path in paths.items():
        _write_new_format(path, _messages(ns), ns)
    first, second = (_mcap_topics(p)[0] for p in paths.values())
    assert first == second == set(SUFFIXES)
    for ns, path in paths.items():
        assert {m.key for m in iter_messages(path)} == {f"{ns}/{s}" for s in SUFFIXES}


def test_recorder_refuses_keys_outside_its_namespace() -> None:
    rec = McapRecorder(io.BytesIO(), fleet_metadata("", "", 0), namespace="fleet_a")
    rec.log("fleet_a/world/clock", b"", 1)
    for key in ("fleet_b/world/clock", "fleet_a", "fleet_a/", "fleet_ab/world/clock"):
        with pytest.raises(LogError, match="not under the recorded namespace"):
            rec.log(key, b"", 2)
    with pytest.raises(LogError, match="namespace"):
        McapRecorder(io.BytesIO(), fleet_metadata("", "", 0, {"namespace": "other"}), namespace="fleet_a")
    with pytest.raises(LogError, match="namespace"):
        McapRecorder(io.BytesIO(), {}, namespace="/fleet_a")


def test_a_fleet_record_after_the_channels_is_refused(tmp_path: Path) -> None:
    """The topic format must be known before the first channel: a record saying the topics
    are relative after channels were read would have given wrong keys, so it is an error."""
    path = tmp_path / "late.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh, use_chunking=False)  # records in call order
        writer.start(profile="", library="x")
        cid = writer.register_channel(topic="world/clock", message_encoding="msgpack", schema_id=0)
        writer.add_message(channel_id=cid, log_time=1, data=b"", publish_time=1)
        writer.add_metadata("fleet", {"topic_namespace": "fleet"})
        writer.finish()
    with pytest.raises(LogError, match="after channels"):
        list(iter_messages(path))
