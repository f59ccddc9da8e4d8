"""Replay core: republish recorded messages in their recorded order, on simulated time.

Pure: the messages, the ``put`` function and the clock are passed in. Two timings:

* ``"sim"`` (the default, as ``ros2 bag play`` plays a bag on its stamps): message i is due
  at ``t0 + (s_i - s_0) / rate``, where ``s_i`` is the largest simulated stamp seen up to
  message i (stamps of one tick arrive a little out of order; a message without an
  envelope stamp goes out at once). A lockstep run, recorded at 20x real time, plays back
  at the speed it was simulated at;
* ``"recorded"``: ``log_time`` (when the recorder received each message), reproducing what
  the network carried at the pace it carried it.

The schedule is absolute (``t0`` is the clock's time when the first message went out), so a
slow ``put`` or a sleep that overshoots never accumulates drift; a message that is already
late goes out at once (``ReplayStats.max_lag_s`` says by how much). ``on_time(s)`` is
called with the simulated time whenever it advances (the ``--clock`` publisher).
"""

from __future__ import annotations

import fnmatch
import math
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from dataclasses import dataclass, field
from typing import Protocol

from fleet.errors import LogError
from fleet.logs.reader import LogMessage, iter_messages, read_metadata, recorded_counts
from fleet.logs.run_info import log_namespace


class Clock(Protocol):
    """A clock in seconds: ``now_s()`` is monotonic, ``sleep_s(dt)`` waits ``dt`` >= 0 s."""

    def now_s(self) -> float: ...

    def sleep_s(self, dt_s: float) -> None: ...


class MonotonicClock:
    """The real clock (``time.monotonic`` / ``time.sleep``), for the CLI."""

    def now_s(self) -> float:
        return time.monotonic()

    def sleep_s(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s)


@dataclass
class ReplayStats:
    """What a replay did. Times in seconds."""

    messages: int = 0
    #: Messages put per (rewritten) key.
    per_key: dict[str, int] = field(default_factory=dict)
    #: log_time of the last message minus that of the first.
    log_span_s: float = 0.0
    #: Clock time from the first put to the last.
    wall_s: float = 0.0
    #: Largest delay of a put behind its due time (0 when replaying as fast as possible).
    max_lag_s: float = 0.0
    #: True when ``stop`` ended the replay early.
    stopped: bool = False


def rewrite_namespace(new: str, old: str | None = None) -> Callable[[str], str]:
    """A key rewrite for ``replay``: ``fleet/robot/1/rays`` -> ``new/robot/1/rays``.

    With ``old`` given, only keys under ``old/`` are rewritten (others pass unchanged);
    without it, the first key chunk is replaced, whatever it is.
    """
    new = new.strip("/")
    if not new:
        raise ValueError("the new namespace must not be empty")
    if old is not None:
        prefix = old.strip("/") + "/"

        def under_old(key: str) -> str:
            return new + "/" + key[len(prefix) :] if key.startswith(prefix) else key

        return under_old

    def first_chunk(key: str) -> str:
        head, sep, rest = key.partition("/")
        return new + sep + rest if sep else new

    return first_chunk


TIMINGS = ("sim", "recorded")


def _times_ns(messages: Iterable[LogMessage], timing: str) -> Iterator[tuple[LogMessage, int]]:
    """Each message with the time (ns) its schedule follows."""
    if timing == "recorded":
        for message in messages:
            yield message, message.log_time_ns
        return
    latest: int | None = None
    for message in messages:
        # The reader gives publish_time = log_time for a payload without an envelope stamp.
        if message.publish_time_ns != message.log_time_ns:
            latest = message.publish_time_ns if latest is None else max(latest, message.publish_time_ns)
        yield message, (latest if latest is not None else 0)


def replay(
    messages: Iterable[LogMessage],
    put: Callable[[str, bytes], None],
    clock: Clock,
    speed: float = 1.0,
    namespace_map: Callable[[str], str] | None = None,
    progress: Callable[[int, LogMessage], None] | None = None,
    stop: Callable[[], bool] | None = None,
    max_sleep_s: float = 0.1,
    timing: str = "sim",
    on_time: Callable[[float], None] | None = None,
) -> ReplayStats:
    """Put every message (``put(key, payload)``) at its original relative time, scaled.

    ``speed`` (``--rate``): 1 = as timed, 2 = twice as fast; ``speed <= 0`` or ``inf`` = as
    fast as possible (no sleeping). ``timing``: ``"sim"`` or ``"recorded"`` (see the module).
    ``namespace_map`` rewrites each key (see :func:`rewrite_namespace`).
    ``progress(n, message)`` is called after the n-th put (1-based). ``stop()`` is polled
    before each message and at least every ``max_sleep_s`` while waiting; returning true
    ends the replay (``stopped``). ``on_time(s)`` gets the simulated time (s) as it advances.
    """
    if math.isnan(speed):
        raise ValueError("speed must be a number, got nan")
    if timing not in TIMINGS:
        raise ValueError(f"timing must be one of {TIMINGS}, got {timing!r}")
    paced = 0 < speed < math.inf
    stats = ReplayStats()
    first_log_ns: int | None = None
    first_due_ns = 0
    last_log_ns = 0
    last_sim_ns: int | None = None
    t0 = 0.0
    last_put_s = 0.0
    for message, due_ns in _times_ns(messages, timing):
        if stop is not None and stop():
            stats.stopped = True
            break
        if first_log_ns is None:
            first_log_ns = message.log_time_ns
            first_due_ns = due_ns
            t0 = clock.now_s()
        if paced:
            due = t0 + (due_ns - first_due_ns) / 1e9 / speed
            while True:
                wait = due - clock.now_s()
                if wait <= 0:
                    break
                if stop is not None:
                    if stop():
                        stats.stopped = True
                        break
                    clock.sleep_s(min(wait, max_sleep_s))
                else:
                    clock.sleep_s(wait)
            if stats.stopped:
                break
            now = clock.now_s()
            stats.max_lag_s = max(stats.max_lag_s, now - due)
            last_put_s = now
        else:
            last_put_s = clock.now_s()
        if on_time is not None and message.publish_time_ns != message.log_time_ns and (
                last_sim_ns is None or message.publish_time_ns > last_sim_ns):
            last_sim_ns = message.publish_time_ns
            on_time(last_sim_ns / 1e9)
        key = namespace_map(message.key) if namespace_map is not None else message.key
        put(key, message.payload)
        stats.messages += 1
        stats.per_key[key] = stats.per_key.get(key, 0) + 1
        last_log_ns = message.log_time_ns
        if progress is not None:
            progress(stats.messages, message)
    if first_log_ns is not None:
        stats.log_span_s = (last_log_ns - first_log_ns) / 1e9
        stats.wall_s = last_put_s - t0
    return stats


# ----------------------------------------------------------------------------- a whole log


@dataclass
class ReplayOutcome:
    """What :func:`replay_log` did: one :class:`ReplayStats` per pass, the error that ended
    reading (``None`` when the file was read to its end) and how many messages went out."""

    passes: list[ReplayStats] = field(default_factory=list)
    error: LogError | None = None
    stopped: bool = False

    @property
    def messages(self) -> int:
        return sum(p.messages for p in self.passes)


class _Guarded:
    """Yields a log's messages and keeps, instead of raising, the LogError that ends them."""

    def __init__(self, messages: Iterator[LogMessage]) -> None:
        self._messages = messages
        self.error: LogError | None = None

    def __iter__(self) -> Iterator[LogMessage]:
        try:
            yield from self._messages
        except LogError as exc:
            self.error = exc


def replay_log(
    path: str | Path,
    put: Callable[[str, bytes], None],
    clock: Clock,
    *,
    speed: float = 1.0,
    start_s: float | None = None,
    end_s: float | None = None,
    topics: Sequence[str] | None = None,
    namespace: str | None = None,
    loop: bool = False,
    max_passes: int | None = None,
    stop: Callable[[], bool] | None = None,
    on_pass: Callable[[int], None] | None = None,
    progress: Callable[[int, LogMessage], None] | None = None,
    timing: str = "sim",
    on_time: Callable[[float], None] | None = None,
) -> ReplayOutcome:
    """Replay the log at ``path`` through ``put(key, payload)`` with its original timing.

    ``start_s``/``end_s`` select by simulated stamp (s), ``topics`` are glob patterns on the
    recorded keys (``*`` also matches ``/``), ``namespace`` rewrites the recorded namespace
    (from the metadata, else the first key chunk) to another. With ``loop`` the selection is
    replayed again until ``stop()`` is true (or ``max_passes`` passes). ``timing`` and
    ``on_time`` are :func:`replay`'s. Damaged chunks are skipped; the reader's
    :class:`LogError` (damage, a cut-short end) is returned in ``error`` once every intact
    message has been put (never raised), and ends any loop.
    ``on_pass(n)`` is called before pass n (1-based). A file that cannot be opened at all
    (missing, not MCAP) raises :class:`LogError`.
    """
    meta = read_metadata(path)
    mapper: Callable[[str], str] | None = None
    if namespace is not None:
        old = log_namespace(meta)
        mapper = rewrite_namespace(namespace, old)
    topic_list = list(topics) if topics else None
    outcome = ReplayOutcome()
    n = 0
    while True:
        n += 1
        if on_pass is not None:
            on_pass(n)
        guarded = _Guarded(iter_messages(path, topics=topic_list, start_s=start_s, end_s=end_s))
        stats = replay(guarded, put, clock, speed=speed, namespace_map=mapper, progress=progress, stop=stop,
                       timing=timing, on_time=on_time)
        outcome.passes.append(stats)
        if guarded.error is not None:
            outcome.error = guarded.error
            break
        if stats.stopped:
            outcome.stopped = True
            break
        if not loop or (max_passes is not None and n >= max_passes) or stats.messages == 0:
            break
        if stop is not None and stop():
            outcome.stopped = True
            break
    return outcome


def expected_total(path: str | Path, topics: Sequence[str] | None, start_s: float | None,
                   end_s: float | None) -> int | None:
    """Messages a replay pass will put, when the log says so cheaply (its ``fleet.counts``
    record, written by a recorder that finished); ``None`` when unknown (killed recorder,
    or a time window that the counts cannot answer)."""
    if start_s is not None or end_s is not None:
        return None
    try:
        counts = recorded_counts(path)
    except LogError:
        return None
    if counts is None:
        return None
    if not topics:
        return sum(counts.values())
    return sum(v for k, v in counts.items() if any(fnmatch.fnmatchcase(k, p) for p in topics))
