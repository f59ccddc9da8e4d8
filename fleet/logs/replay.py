"""Replay core: republish recorded messages with their original relative timing.

Pure: the messages, the ``put`` function and the clock are passed in. The schedule is
absolute: message i is due at ``t0 + (log_time_i - log_time_0) / speed`` on the given
clock, where ``t0`` is the clock's time when the first message went out, so a slow
``put`` or a sleep that overshoots never accumulates drift; a message that is already late
goes out at once (``ReplayStats.max_lag_s`` says by how much). Timing follows
``log_time`` (when the recorder received each message), not the simulated stamp: a replay
reproduces what the network carried, in the order it carried it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

from fleet.logs.reader import LogMessage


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


def replay(
    messages: Iterable[LogMessage],
    put: Callable[[str, bytes], None],
    clock: Clock,
    speed: float = 1.0,
    namespace_map: Callable[[str], str] | None = None,
    progress: Callable[[int, LogMessage], None] | None = None,
    stop: Callable[[], bool] | None = None,
    max_sleep_s: float = 0.1,
) -> ReplayStats:
    """Put every message (``put(key, payload)``) at its original relative time, scaled.

    ``speed``: 1 = real time, 2 = twice as fast; ``speed <= 0`` or ``inf`` = as fast as
    possible (no sleeping). ``namespace_map`` rewrites each key (see
    :func:`rewrite_namespace`). ``progress(n, message)`` is called after the n-th put
    (1-based). ``stop()`` is polled before each message and at least every
    ``max_sleep_s`` while waiting; returning true ends the replay (``stopped``).
    """
    if math.isnan(speed):
        raise ValueError("speed must be a number, got nan")
    paced = 0 < speed < math.inf
    stats = ReplayStats()
    first_log_ns: int | None = None
    last_log_ns = 0
    t0 = 0.0
    last_put_s = 0.0
    for message in messages:
        if stop is not None and stop():
            stats.stopped = True
            break
        if first_log_ns is None:
            first_log_ns = message.log_time_ns
            t0 = clock.now_s()
        if paced:
            due = t0 + (message.log_time_ns - first_log_ns) / 1e9 / speed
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
