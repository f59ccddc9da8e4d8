"""The recorder: every message under a namespace into one zstd-compressed MCAP file.

Two layers:

* :class:`McapRecorder` is the core. It writes to a binary stream it is given and knows
  nothing about Zenoh: one channel per key (created on the key's first message, no schema,
  message encoding ``msgpack``), ``log_time`` = when the recorder took the message from its
  queue to write it (within about ``batch_s`` plus the write of a batch of its receipt:
  too coarse for millisecond latencies, which the processes measure themselves),
  ``publish_time`` = the envelope's ``stamp`` (simulated seconds) in nanoseconds.
  Given the run's namespace, a channel's topic is the key *under* it (``world/robot/1/scan``,
  the same in every run) and the ``fleet`` record says so in ``topic_namespace``; the reader
  joins the two back into the full key.
* :class:`RecorderProcess` (run by :func:`run_recorder`) is the node: it subscribes to
  ``f"{namespace}/**"``, lets samples queue in Zenoh's FIFO and writes them on a writer thread.

Crash behaviour: the MCAP writer keeps the current chunk in memory; each finished chunk is
written and the file flushed to the OS at once, and a chunk is also closed once its oldest
message is ``max_chunk_age_s`` old. A SIGKILL therefore loses at most the last open chunk
(and the messages still queued); :mod:`fleet.logs.reader` reads such a file up to the last
complete chunk. The metadata records are written, and flushed, at the start.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, BinaryIO

import msgpack
from mcap.writer import CompressionType, Writer

from fleet import __version__
from fleet.errors import LogError

#: Message encoding of every channel (an MCAP well-known encoding).
MESSAGE_ENCODING = "msgpack"
#: MCAP header profile: empty, the file follows no ROS-style profile.
PROFILE = ""
LIBRARY = f"rgbrhc-fleet {__version__}"
#: Name of the metadata record the recorder writes at ``finish`` with per-key counts.
COUNTS_METADATA = "fleet.counts"
#: Name of the metadata record with the run's config, scenario, seed and namespace.
FLEET_METADATA = "fleet"
#: Field of the ``fleet`` record naming the namespace the channel topics (and the keys of
#: ``fleet.counts``) are relative to: full key = ``topic_namespace + "/" + topic``. A log
#: without it (recorded before this field existed) has the full key as every topic.
TOPIC_NAMESPACE = "topic_namespace"
#: Uncompressed bytes per chunk: small enough that a crash loses little, big enough to
#: compress well.
DEFAULT_CHUNK_SIZE = 256 * 1024


def stamp_ns(payload: bytes) -> tuple[int | None, int | None]:
    """``(stamp in ns, seq)`` of a fleet envelope, each ``None`` when absent or invalid.

    The payload is a msgpack map with ``"stamp"`` (simulated time, s, finite and >= 0) and
    ``"seq"`` (int >= 0).
    """
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None, None
    if not isinstance(raw, dict):
        return None, None
    stamp, seq = raw.get("stamp"), raw.get("seq")
    stamp_out: int | None = None
    if isinstance(stamp, (int, float)) and not isinstance(stamp, bool) and math.isfinite(stamp) and 0 <= stamp < 2**63 / 1e9:
        stamp_out = int(round(stamp * 1e9))
    seq_out = seq if isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0 else None
    return stamp_out, seq_out


class McapRecorder:
    """Writes fleet messages into an MCAP stream.

    ``metadata`` maps record names to string dicts, written as MCAP metadata records right
    after the header; the node writes one named ``"fleet"`` with the config, scenario, seed
    and project version (all strings). The stream must support ``write``, ``tell`` and
    ``flush``; it is not closed here.

    ``namespace``: the run's namespace, which every logged key must start with. Each channel's
    topic is then the key without it (stable from run to run), the ``fleet.counts`` keys
    likewise, and the ``fleet`` record gets ``topic_namespace`` (created if absent) so that
    readers can rebuild the full keys. Without it every topic is the key as given, as in logs
    recorded before ``topic_namespace`` existed.
    """

    def __init__(
        self,
        stream: BinaryIO,
        metadata: Mapping[str, Mapping[str, str]],
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        *,
        namespace: str | None = None,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        for name, record in metadata.items():
            if not isinstance(name, str) or not all(isinstance(k, str) and isinstance(v, str) for k, v in record.items()):
                raise LogError(f"metadata record {name!r} must map strings to strings", field="metadata")
        if namespace is not None:
            if not namespace or namespace.startswith("/") or namespace.endswith("/"):
                raise LogError(f"must be a non-empty key prefix without leading/trailing '/', got {namespace!r}",
                               field="namespace")
            recorded = metadata.get(FLEET_METADATA, {}).get("namespace")
            if recorded is not None and recorded.strip("/") != namespace:
                raise LogError(f"the fleet record's namespace {recorded!r} is not the recorded one {namespace!r}",
                               field="namespace")
            metadata = {**metadata, FLEET_METADATA: {**metadata.get(FLEET_METADATA, {}), TOPIC_NAMESPACE: namespace}}
        self._prefix = None if namespace is None else namespace + "/"
        self._stream = stream
        self._writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        for name, record in metadata.items():
            self._writer.add_metadata(name, dict(record))
        self._channels: dict[str, int] = {}
        self._last_seq: dict[str, int] = {}
        #: Messages logged per key.
        self.counts: dict[str, int] = {}
        #: Messages whose payload was not a fleet envelope (recorded anyway, with
        #: ``publish_time = log_time``).
        self.undecodable = 0
        #: Messages written into chunks that reached the file (the rest are in memory).
        self.messages_flushed = 0
        self.chunks_flushed = 0
        self._messages_logged = 0
        self._pending_since_s: float | None = None
        self._finished = False
        self._flush_stream()
        self._written_pos = stream.tell()

    @property
    def messages_logged(self) -> int:
        """Messages passed to :meth:`log` so far."""
        return self._messages_logged

    @property
    def pending_since_s(self) -> float | None:
        """``time.monotonic()`` when the oldest message of the open chunk was logged, or ``None``."""
        return self._pending_since_s

    def log(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Record one message received on ``key`` at ``log_time_ns`` (ns, the recorder's clock)."""
        if self._finished:
            raise LogError("recorder already finished", field=key)
        channel_id = self._channels.get(key)
        if channel_id is None:
            channel_id = self._writer.register_channel(topic=self._topic(key), message_encoding=MESSAGE_ENCODING,
                                                       schema_id=0)
            self._channels[key] = channel_id
        publish_ns, seq = stamp_ns(payload)
        if publish_ns is None:
            self.undecodable += 1
            publish_ns = log_time_ns
        if seq is None:
            # MCAP's sequence is optional; keep it monotonic per channel when the payload has none.
            seq = self._last_seq.get(key, -1) + 1
        self._last_seq[key] = seq
        self._writer.add_message(
            channel_id=channel_id,
            log_time=int(log_time_ns),
            data=bytes(payload),
            publish_time=int(publish_ns),
            sequence=seq & 0xFFFFFFFF,
        )
        self.counts[key] = self.counts.get(key, 0) + 1
        self._messages_logged += 1
        if self._pending_since_s is None:
            self._pending_since_s = time.monotonic()
        self._after_write()

    def _topic(self, key: str) -> str:
        """The channel topic of ``key``: the key under the namespace, when there is one."""
        if self._prefix is None:
            return key
        if not key.startswith(self._prefix) or len(key) == len(self._prefix):
            raise LogError(f"key is not under the recorded namespace {self._prefix[:-1]!r}", field=key)
        return key[len(self._prefix):]

    def flush_chunk(self) -> None:
        """Close the open chunk now and flush it to the file (bounds what a crash loses on a
        quiet stream)."""
        if self._finished or self._messages_logged == self.messages_flushed:
            return
        # The mcap Writer has no public "end chunk"; its private finalizer is what
        # add_message calls when a chunk is full. Guarded so a changed mcap degrades to
        # size-only chunking instead of failing.
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
            self._after_write()

    def _after_write(self) -> None:
        pos = self._stream.tell()
        if pos != self._written_pos:
            # A chunk reached the stream: make it visible to the OS so it survives SIGKILL.
            self._written_pos = pos
            self._flush_stream()
            self.chunks_flushed += 1
            self.messages_flushed = self._messages_logged
            self._pending_since_s = None

    def _flush_stream(self) -> None:
        flush = getattr(self._stream, "flush", None)
        if flush is not None:
            flush()

    def finish(self, extra_metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
        """Write the per-key counts (metadata ``fleet.counts``), the index and summary, and flush."""
        if self._finished:
            return
        counts = {self._topic(key): str(n) for key, n in sorted(self.counts.items())}
        counts["_undecodable"] = str(self.undecodable)
        self._writer.add_metadata(COUNTS_METADATA, counts)
        for name, record in (extra_metadata or {}).items():
            self._writer.add_metadata(name, dict(record))
        self._writer.finish()
        self._finished = True
        self.messages_flushed = self._messages_logged
        self._pending_since_s = None
        self._flush_stream()


def fleet_metadata(config_toml: str, scenario_toml: str, seed: int | str, extra: Mapping[str, str] | None = None) -> dict[str, dict[str, str]]:
    """The ``"fleet"`` metadata record: config and scenario (TOML text), seed, project version."""
    record = {"config": config_toml, "scenario": scenario_toml, "seed": str(seed), "version": __version__}
    record.update(extra or {})
    return {FLEET_METADATA: record}


@dataclass
class RecorderStats:
    """What :func:`run_recorder` did."""

    path: str
    counts: dict[str, int] = field(default_factory=dict)
    undecodable: int = 0
    messages: int = 0
    chunks_flushed: int = 0
    wall_s: float = 0.0


def _close_quietly(fh: BinaryIO) -> None:
    """Close a file whose last write failed: what reached the disk stays as it is (a log
    cut after its last whole chunk, which :mod:`fleet.logs.reader` reads), and the buffered
    rest, which cannot be written either, is dropped instead of raising a second time."""
    try:
        fh.close()
    except OSError:
        pass


def _write_failure(exc: BaseException, out_path: str, flushed: int) -> BaseException:
    """The one-line error for a recording that ended because a write failed (disk full,
    device gone); anything else is passed on as it is."""
    if isinstance(exc, OSError):
        return LogError(f"cannot write: {exc.strerror or exc}; recording stopped, the log keeps the "
                        f"{flushed} messages written before", file=str(out_path))
    return exc


class RecorderProcess:
    """The recorder as a process: one subscription on everything under the namespace (the
    wiring, in :attr:`routes`), :meth:`on_message` for each sample, :meth:`on_poll` to close
    old chunks. Samples wait in Zenoh's own FIFO and a writer thread takes them
    (:meth:`write_queued`), so no Python callback runs on Zenoh's threads."""

    def __init__(self, session: Any, namespace: str, recorder: McapRecorder, stop_event: threading.Event,
                 clock_ns: Callable[[], int], *, max_chunk_age_s: float, batch_s: float, queue_capacity: int) -> None:
        self.session, self.namespace, self.recorder, self.stop_event = session, namespace, recorder, stop_event
        self.clock_ns, self.max_chunk_age_s, self.batch_s = clock_ns, max_chunk_age_s, batch_s
        self.queue_capacity = queue_capacity
        self.lock = threading.Lock()  # the writer thread and the chunk-age check share the file
        self.failure: BaseException | None = None  # what ended the writer thread, if it failed
        #: Key (under the namespace) -> handler of each sample on it.
        self.routes: dict[str, Callable[[str, bytes, int], None]] = {"**": self.on_message}

    def on_message(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """One sample, as received on its full key (the caller holds :attr:`lock`)."""
        self.recorder.log(key, payload, log_time_ns)

    def on_poll(self) -> None:
        """Close a chunk older than ``max_chunk_age_s`` (bounds what a crash loses on a quiet stream)."""
        with self.lock:
            pending = self.recorder.pending_since_s
            if pending is not None and time.monotonic() - pending >= self.max_chunk_age_s:
                self.recorder.flush_chunk()

    def write_queued(self, receiver: Any, handler: Callable[[str, bytes, int], None]) -> None:
        """The writer thread: block for a sample, let a batch gather, write everything queued."""
        try:
            while True:
                try:
                    sample = receiver.recv()
                except Exception:
                    return  # empty and closed: the subscriber was undeclared
                first_ns = self.clock_ns()
                if self.batch_s > 0:
                    self.stop_event.wait(self.batch_s)  # let a batch gather; a stop drains at once
                with self.lock:
                    handler(str(sample.key_expr), sample.payload.to_bytes(), first_ns)
                    while True:
                        try:
                            sample = receiver.try_recv()
                        except Exception:
                            sample = None  # closed: the blocking recv above ends the loop
                        if sample is None:
                            break
                        handler(str(sample.key_expr), sample.payload.to_bytes(), self.clock_ns())
        except BaseException as exc:  # a write that failed (disk full): end the recording
            self.failure = exc
            self.stop_event.set()

    def run(self, poll_s: float, on_ready: Callable[[], None] | None) -> None:
        """Record until ``stop_event`` is set, then write what is still queued and finish the
        file; a write that failed is left in :attr:`failure`."""
        import zenoh  # the recorder's one Zenoh type, imported where it is used

        subscribers, writers = [], []
        for key, handler in self.routes.items():
            subscriber = self.session.declare_subscriber(f"{self.namespace}/{key}",
                                                         zenoh.handlers.FifoChannel(self.queue_capacity))
            # The handler is still readable after the undeclare, for what is queued.
            writer = threading.Thread(target=self.write_queued, args=(subscriber.handler, handler),
                                      name="recorder-writer", daemon=True)
            writer.start()
            subscribers.append(subscriber)
            writers.append(writer)
        try:
            if on_ready is not None:
                on_ready()
            while not self.stop_event.wait(poll_s):
                self.on_poll()
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
            for writer in writers:
                writer.join()  # it writes what was queued, then finds the FIFO closed
            if self.failure is None:
                try:
                    self.recorder.finish()
                except OSError as exc:  # the disk filled while writing the summary section
                    self.failure = exc


def run_recorder(
    session: Any,
    namespace: str,
    out_path: str,
    metadata: Mapping[str, Mapping[str, str]],
    stop_event: threading.Event,
    clock_ns: Callable[[], int] = time.time_ns,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    max_chunk_age_s: float = 1.0,
    poll_s: float = 0.1,
    batch_s: float = 0.01,
    queue_capacity: int = 1 << 16,
    on_ready: Callable[[], None] | None = None,
) -> RecorderStats:
    """Record ``f"{namespace}/**"`` from ``session`` (a ``zenoh.Session``) into ``out_path``
    until ``stop_event`` is set; then write what is still queued and finish the file.

    Samples wait in Zenoh's own FIFO (``queue_capacity`` samples); a writer thread blocks on
    it (without the GIL) for the next sample, waits ``batch_s`` seconds more and then writes
    everything queued, stamping each sample with ``clock_ns()`` (ns) as it takes it. No
    Python callback runs on Zenoh's threads, which costs a third less CPU per message than a
    callback handing samples over (about 70 against 105 us), and the writer wakes at most
    once per ``batch_s`` however many messages come (waking for each was half its CPU). The calling
    thread waits for ``stop_event`` and every ``poll_s`` seconds closes a chunk older than
    ``max_chunk_age_s``. The caller's SIGINT/SIGTERM handler sets ``stop_event``.
    ``on_ready`` is called once the subscriber is declared.
    """
    started = time.monotonic()
    try:
        fh = open(out_path, "wb")
    except OSError as exc:
        raise LogError(f"cannot create: {exc.strerror or exc}", file=str(out_path)) from exc
    with fh:
        recorder = McapRecorder(fh, metadata, chunk_size=chunk_size, namespace=namespace)
        process = RecorderProcess(session, namespace, recorder, stop_event, clock_ns, max_chunk_age_s=max_chunk_age_s,
                                  batch_s=batch_s, queue_capacity=queue_capacity)
        process.run(poll_s, on_ready)
        if process.failure is not None:
            _close_quietly(fh)
    if process.failure is not None:
        raise _write_failure(process.failure, out_path, recorder.messages_flushed)
    return RecorderStats(
        path=str(out_path),
        counts=dict(recorder.counts),
        undecodable=recorder.undecodable,
        messages=recorder.messages_logged,
        chunks_flushed=recorder.chunks_flushed,
        wall_s=time.monotonic() - started,
    )
