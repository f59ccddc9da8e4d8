"""Reading fleet MCAP logs, robust to truncated and corrupt files.

The reader walks the file record by record itself (using the ``mcap`` package's record
parsers and chunk decompression) instead of relying on the summary section: a recorder
killed by SIGKILL writes no summary, index or footer, and a damaged file should still give
back everything that is intact.

* A damaged chunk (bad compressed data, CRC mismatch, records that overrun it) is skipped
  and reading goes on with the record after it; the message index records the recorder
  writes after each chunk say how many messages it held.
* A damaged record frame (a length that overruns the file, a record that does not parse)
  is skipped by scanning for the next record that parses as a chunk.
* The messages lost are counted from those indexes, or from the summary's statistics when
  the file has them.

Iteration yields every intact message, then raises one :class:`~fleet.errors.LogError`
naming the file, where the first damage is, what was skipped and how many messages were
lost, and whether the file ends cut short. :func:`read_health` reports the same as data.

Channel topics are namespace-relative in logs whose ``fleet`` metadata record has
``topic_namespace`` (:data:`fleet.logs.record.TOPIC_NAMESPACE`), and full keys in older
logs; every function here gives full keys (``namespace/world/robot/1/scan``) either way
(:func:`full_key`), so consumers never see the difference.

Only :func:`_open` touches the file system.
"""

from __future__ import annotations

import fnmatch
import io
import os
import struct
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import BinaryIO, NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, McapRecord, Message, Metadata, Schema, Statistics

from fleet.errors import LogError
from fleet.files import open_regular
from fleet.logs.record import COUNTS_METADATA, FLEET_METADATA, TOPIC_NAMESPACE

MAGIC = b"\x89MCAP0\r\n"
#: Largest uncompressed chunk we agree to inflate; a corrupt size field must not exhaust memory.
MAX_CHUNK_BYTES = 1 << 30


class LogMessage(NamedTuple):
    """One recorded message: the full Zenoh key (namespace included, whatever the log's
    topic format; see :func:`full_key`), when the recorder got it (``log_time_ns``, ns of
    the recorder's clock), the envelope's stamp (``publish_time_ns``, simulated ns; equal to
    ``log_time_ns`` for a payload that was not a fleet envelope) and the raw msgpack bytes."""

    key: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


class _ChunkMessage(NamedTuple):
    """A message record inside a chunk, parsed straight from the chunk's bytes (``mcap``'s
    ``Message.read`` goes through a stream object per field: the largest cost of reading a log)."""

    channel_id: int
    log_time: int
    publish_time: int
    data: bytes


#: A message record's body before its data: channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct("<HIQQ")


class _Record(NamedTuple):  # a NamedTuple: one is made per message, and a frozen dataclass costs more
    offset: int  # byte offset of the record's opcode in the file
    number: int  # 0 = the header
    record: McapRecord | _ChunkMessage


class _Stop(Exception):
    """Internal: reading cannot go on; carries the reason."""


def _open(path: str | os.PathLike[str]) -> BinaryIO:
    """The log, which must be a regular file (a FIFO would hang the reader)."""
    return os.fdopen(open_regular(path, LogError), "rb")


def _parse(opcode: int, body: bytes) -> McapRecord | None:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.HEADER:
        return Header.read(stream)
    if opcode == Opcode.FOOTER:
        return Footer.read(stream)
    if opcode == Opcode.CHUNK:
        return Chunk.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    if opcode == Opcode.DATA_END:
        return DataEnd.read(stream)
    if opcode == Opcode.STATISTICS:
        return Statistics.read(stream)
    # Indexes, statistics, attachments, summary offsets: not needed to read messages.
    return None


def _chunk_records(chunk: Chunk) -> list[McapRecord | _ChunkMessage]:
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise _Stop(f"corrupt chunk: claims {chunk.uncompressed_size} uncompressed bytes")
    if chunk.compression == "zstd":
        try:
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        except zstandard.ZstdError as exc:
            raise _Stop(f"corrupt chunk: zstd: {exc}") from exc
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise _Stop(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise _Stop(f"corrupt chunk: {len(data)} bytes inflated, header says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Stop("corrupt chunk: CRC mismatch")
    records: list[McapRecord | _ChunkMessage] = []
    pos = 0
    while pos < len(data):
        if len(data) - pos < 9:
            raise _Stop("corrupt chunk: record header cut off")
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if length > len(data) - pos - 9:
            raise _Stop("corrupt chunk: record overruns the chunk")
        start = pos + 9
        pos = start + length
        if opcode == Opcode.MESSAGE and length >= _MESSAGE_HEAD.size:
            channel_id, _sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, start)
            records.append(_ChunkMessage(channel_id, log_time, publish_time, data[start + _MESSAGE_HEAD.size : pos]))
        elif opcode in (Opcode.CHANNEL, Opcode.MESSAGE, Opcode.SCHEMA):  # a short message: mcap's error, as before
            record = _parse(opcode, data[start:pos])
            if record is not None:
                records.append(record)
    return records


@dataclass(frozen=True)
class Damage:
    """One damaged stretch of a log that the reader skipped."""

    offset: int  # byte offset of the damaged record in the file
    number: int  # its record number (0 = the header)
    reason: str
    skipped_bytes: int
    messages_lost: int | None  # from the chunk's message indexes; None when they are gone too


@dataclass
class LogHealth:
    """What reading a whole log found: the damage skipped, whether it ends cut short, and the
    messages read and lost (``lost`` is ``None`` when no index or statistics can tell)."""

    damage: list[Damage] = field(default_factory=list)
    truncated: str | None = None  # why the file ends early (recorder killed, disk full), or None
    messages_read: int = 0
    messages_in_summary: int | None = None  # the summary's statistics, when the file has them
    orphaned: int = 0  # intact messages on a channel defined only inside a damaged stretch

    @property
    def messages_lost(self) -> int | None:
        if self.messages_in_summary is not None:
            return max(0, self.messages_in_summary - self.messages_read)
        counted = [d.messages_lost for d in self.damage]
        if any(n is None for n in counted):
            return None
        return sum(n for n in counted if n is not None) + self.orphaned

    def describe(self) -> str | None:
        """One line on the damage and the end of the file, or None for a whole, intact log."""
        parts = []
        if self.damage:
            first = self.damage[0]
            lost = self.messages_lost
            parts.append(f"byte {first.offset}, record {first.number}: {first.reason}; skipped "
                         f"{len(self.damage)} damaged stretch{'es' if len(self.damage) > 1 else ''} "
                         f"({sum(d.skipped_bytes for d in self.damage)} bytes) and read on, "
                         + (f"{lost} messages lost" if lost is not None else "messages lost: unknown"))
        if self.truncated:
            parts.append(self.truncated)
        return "; ".join(parts) or None


def _index_count(body: bytes) -> int:
    """Messages listed by a message index record's body (channel id, then (time, offset) pairs)."""
    if len(body) < 6:
        return 0
    (length,) = struct.unpack_from("<I", body, 2)
    return min(length, len(body) - 6) // 16


def _next_chunk(fh: BinaryIO, start: int, size: int) -> int | None:
    """The offset of the next record at or after ``start`` that parses as a whole chunk."""
    window = 1 << 20
    pos = start
    while pos < size:
        fh.seek(pos)
        data = fh.read(window + 9)
        i = data.find(bytes([Opcode.CHUNK]))
        while i != -1:
            at = pos + i
            if at + 9 <= size:
                fh.seek(at + 1)
                (length,) = struct.unpack("<Q", fh.read(8))
                if length <= size - at - 9:
                    body = fh.read(length)
                    try:
                        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                    except Exception:
                        chunk = None
                    if (chunk is not None and chunk.compression in ("zstd", "")
                            and chunk.uncompressed_size <= MAX_CHUNK_BYTES):
                        return at
            i = data.find(bytes([Opcode.CHUNK]), i + 1)
            if i >= window:
                break
        pos += window
    return None


def _records(fh: BinaryIO, name: str, *, inflate_chunks: bool, health: LogHealth | None = None) -> Iterator[_Record]:
    """Top-level records in file order (with chunk contents expanded when ``inflate_chunks``).

    Without ``health``: raises :class:`LogError` at the first problem, after yielding
    everything before it. With ``health``: skips damaged chunks and frames, noting them in
    ``health``, and notes a cut-short end there instead of raising.
    """
    fh.seek(0, os.SEEK_END)
    size = fh.tell()
    fh.seek(0)
    if size == 0:
        raise LogError("empty file, not an MCAP log", file=name)
    if fh.read(len(MAGIC)) != MAGIC:
        raise LogError("not an MCAP file (bad magic)", file=name)
    offset = len(MAGIC)
    number = 0
    lost_chunk: Damage | None = None  # the damaged chunk whose message indexes come next
    while True:
        if offset == size:
            reason = f"byte {offset}, record {number}: truncated, file ends without footer (recorder killed?)"
            if health is None:
                raise LogError(reason, file=name)
            health.truncated = reason
            return
        try:
            head = fh.read(9)
            if len(head) < 9:
                raise _Stop("truncated inside a record header")
            opcode = head[0]
            (length,) = struct.unpack_from("<Q", head, 1)
            if length > size - offset - 9:
                raise _Stop(f"truncated: record of {length} bytes, {size - offset - 9} left in file")
            body = fh.read(length)
            if len(body) < length:
                raise _Stop("truncated inside a record")
            if number == 0 and opcode != Opcode.HEADER:
                raise _Stop("first record is not a header")
            try:
                record = _parse(opcode, body)
            except Exception as exc:  # struct.error, EndOfFile, UnicodeDecodeError on garbage
                raise _Stop(f"corrupt record (opcode 0x{opcode:02x}): {type(exc).__name__}") from exc
            if opcode == Opcode.MESSAGE_INDEX and lost_chunk is not None and health is not None:
                lost_chunk = _counted(health, lost_chunk, _index_count(body))
            elif opcode != Opcode.MESSAGE_INDEX:
                lost_chunk = None
            if isinstance(record, Chunk) and inflate_chunks:
                try:
                    inner = _chunk_records(record)
                except _Stop as bad:
                    if health is None:
                        raise
                    lost_chunk = Damage(offset, number, str(bad), 9 + length, 0)
                    health.damage.append(lost_chunk)
                    inner = []
                for item in inner:
                    yield _Record(offset, number, item)
            elif isinstance(record, Statistics) and health is not None:
                health.messages_in_summary = record.message_count
            elif record is not None:
                yield _Record(offset, number, record)
            if isinstance(record, Footer):
                if fh.read(len(MAGIC)) != MAGIC:
                    raise _Stop("truncated after the footer (closing magic missing)")
                return
        except _Stop as stop:
            if health is None or number == 0:
                raise LogError(f"byte {offset}, record {number}: {stop}", file=name) from None
            resume = _next_chunk(fh, offset + 1, size)
            if resume is None:  # nothing intact after it: the file ends in damage
                health.truncated = f"byte {offset}, record {number}: {stop}; no intact chunk after it"
                return
            health.damage.append(Damage(offset, number, str(stop), resume - offset, None))
            lost_chunk = None
            fh.seek(resume)
            offset = resume
            number += 1
            continue
        offset += 9 + length
        number += 1


def _summary_channels(fh: BinaryIO) -> dict[int, Channel]:
    """The channels the summary section repeats, by id; empty when the file has no footer or
    summary (a killed recorder) or they do not parse. The file position is left anywhere."""
    footer_size = 9 + 20  # opcode, length, summary start, summary offset start, CRC
    fh.seek(0, os.SEEK_END)
    size = fh.tell()
    if size < len(MAGIC) * 2 + footer_size:
        return {}
    fh.seek(size - len(MAGIC) - footer_size)
    head = fh.read(footer_size)
    if head[0] != Opcode.FOOTER:
        return {}
    (summary_start,) = struct.unpack_from("<Q", head, 9)
    end = size - len(MAGIC) - footer_size
    if not len(MAGIC) <= summary_start < end:
        return {}
    found: dict[int, Channel] = {}
    fh.seek(summary_start)
    pos = summary_start
    while pos + 9 <= end:
        opcode, length = struct.unpack("<BQ", fh.read(9))
        if length > end - pos - 9:
            break
        body = fh.read(length)
        if opcode == Opcode.CHANNEL:
            try:
                channel = Channel.read(ReadDataStream(io.BytesIO(body)))
            except Exception:  # a damaged summary record: the other channels still count
                channel = None
            if channel is not None:
                found[channel.id] = channel
        pos += 9 + length
    return found


def _counted(health: LogHealth, chunk: Damage, more: int) -> Damage:
    """``chunk`` with ``more`` messages counted lost (its message indexes follow it)."""
    counted = Damage(chunk.offset, chunk.number, chunk.reason, chunk.skipped_bytes, (chunk.messages_lost or 0) + more)
    health.damage[health.damage.index(chunk)] = counted
    return counted


def topic_namespace(meta: Mapping[str, Mapping[str, str]]) -> str | None:
    """The namespace a log's channel topics are relative to (the ``fleet`` record's
    ``topic_namespace``), or ``None`` for a log whose topics are the full keys."""
    return meta.get(FLEET_METADATA, {}).get(TOPIC_NAMESPACE) or None


def full_key(topic: str, namespace: str | None) -> str:
    """The Zenoh key of a channel ``topic``: ``namespace + "/" + topic`` in a log whose topics
    are relative to ``namespace`` (:func:`topic_namespace`), the topic itself otherwise."""
    return topic if namespace is None else f"{namespace}/{topic}"


def _matches(key: str, topics: Sequence[str] | None) -> bool:
    return topics is None or any(fnmatch.fnmatchcase(key, pattern) for pattern in topics)


def iter_messages(
    path: str | os.PathLike[str],
    topics: Sequence[str] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    health: LogHealth | None = None,
) -> Iterator[LogMessage]:
    """The intact messages of the log at ``path`` in file (= receive) order.

    ``topics``: glob patterns (:func:`fnmatch.fnmatchcase`; ``*`` also matches ``/``), a
    message is kept if its full key (:func:`full_key`) matches any. ``start_s`` / ``end_s``: keep messages whose
    ``publish_time`` (the envelope's simulated stamp, s) lies in ``[start_s, end_s]``.
    Damaged chunks are skipped and reading goes on; after the last intact message a damaged
    or cut-short log raises one :class:`LogError` (file, where, what was skipped, messages
    lost). ``health``, if given, is filled with the same as data.
    """
    name = str(path)
    health = health if health is not None else LogHealth()
    start_ns = None if start_s is None else int(round(start_s * 1e9))
    end_ns = None if end_s is None else int(round(end_s * 1e9))
    channels: dict[int, str] = {}
    wanted: dict[int, bool] = {}  # channel id -> whether its key matches ``topics`` (matched once per channel)
    # The recorder writes the fleet record right after the header, before any channel, so the
    # topic format is known before the first channel is.
    namespace: str | None = None
    repeated: dict[int, Channel] | None = None  # the summary's channels, read once if damage needs them
    with _open(path) as fh:
        for item in _records(fh, name, inflate_chunks=True, health=health):
            record = item.record
            if isinstance(record, (_ChunkMessage, Message)):
                key = channels.get(record.channel_id)
                if key is None and health.damage:
                    # Its Channel record was in the damaged stretch: the summary repeats it.
                    if repeated is None:
                        with _open(path) as again:
                            repeated = _summary_channels(again)
                    channel = repeated.get(record.channel_id)
                    if channel is None:
                        health.orphaned += 1
                        continue
                    key = full_key(channel.topic, namespace)
                    channels[channel.id] = key
                    wanted[channel.id] = _matches(key, topics)
                if key is None:
                    raise LogError(
                        f"byte {item.offset}, record {item.number}: message on unknown channel {record.channel_id}",
                        file=name,
                    )
                health.messages_read += 1
                if not wanted[record.channel_id]:
                    continue
                if start_ns is not None and record.publish_time < start_ns:
                    continue
                if end_ns is not None and record.publish_time > end_ns:
                    continue
                yield LogMessage(key, record.log_time, record.publish_time, bytes(record.data))
            elif isinstance(record, Channel):
                key = full_key(record.topic, namespace)
                channels[record.id] = key
                wanted[record.id] = _matches(key, topics)
            elif isinstance(record, Metadata) and record.name == FLEET_METADATA:
                found = topic_namespace({FLEET_METADATA: record.metadata})
                if found != namespace and channels:
                    raise LogError(f"byte {item.offset}, record {item.number}: the fleet metadata record, which says "
                                   "what the topics are relative to, comes after channels", file=name)
                namespace = found
    problem = health.describe()
    if problem is not None:
        raise LogError(problem, file=name)


def read_health(path: str | os.PathLike[str]) -> LogHealth:
    """Read the whole log and say what is damaged or missing (see :class:`LogHealth`)."""
    health = LogHealth()
    try:
        for _ in iter_messages(path, health=health):
            pass
    except LogError:
        if health.describe() is None:
            raise  # not damage: e.g. not an MCAP file at all
    return health


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Every metadata record of the log, by name (``"fleet"``: config, scenario, seed,
    version; ``"fleet.counts"`` once the recorder finished). A truncated file gives the
    records before the damage (the recorder writes ``"fleet"`` first)."""
    name = str(path)
    out: dict[str, dict[str, str]] = {}
    with _open(path) as fh:
        try:
            for item in _records(fh, name, inflate_chunks=False):
                if isinstance(item.record, Metadata):
                    out[item.record.name] = dict(item.record.metadata)
        except LogError:
            if not out:
                raise
    return out


def summary_counts(path: str | os.PathLike[str], *, strict: bool = True) -> dict[str, int]:
    """Messages per key in the log, counted by reading it.

    With ``strict=False`` a truncated or corrupt log gives the counts of what is readable
    instead of raising (what survived a crash, to compare with what was published).
    """
    counts: dict[str, int] = {}
    try:
        for message in iter_messages(path):
            counts[message.key] = counts.get(message.key, 0) + 1
    except LogError:
        if strict:
            raise
    return counts


def recorded_counts(path: str | os.PathLike[str]) -> dict[str, int] | None:
    """The per-key counts the recorder wrote at finish (metadata ``fleet.counts``), by full
    key, or ``None`` when it never finished."""
    meta = read_metadata(path)
    counts = meta.get(COUNTS_METADATA)
    if counts is None:
        return None
    namespace = topic_namespace(meta)
    return {full_key(topic, namespace): int(value) for topic, value in counts.items() if not topic.startswith("_")}


def until_damage(messages: Iterable[LogMessage], sink: list[LogError]) -> Iterator[LogMessage]:
    """The messages of ``messages`` up to the damage of a cut-short log, whose LogError goes to ``sink``.

    For readers that use what a killed recorder left (summary, report, Monte Carlo) and say
    where it stopped instead of failing.
    """
    try:
        yield from messages
    except LogError as exc:
        sink.append(exc)

