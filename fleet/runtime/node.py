"""What every fleet process shares: an inbox fed by Zenoh callbacks, counted publishing,
counted and rate-limited rejection of bad messages, liveliness, and clean shutdown.

The callbacks do nothing but enqueue bytes; each process's main loop decodes and acts, so
a slow step never blocks Zenoh's threads and no state is shared between threads.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, TypeVar
from collections.abc import Callable

import numpy as np
import zenoh

from fleet.errors import DecodeError
from fleet.messages import ALIVE, Message, ProcessStats, alive_key, is_stats_key, stats_key
from fleet.runtime.transport import Outbox

M = TypeVar("M", bound=Message)

__all__ = ["ALIVE", "INBOX_LIMIT", "Node", "Rejections", "setup_logging"]

#: Items an inbox holds before it drops its oldest (counted as rejections of the dropped
#: item's key, "inbox full"). A process reads a few keys per robot per tick: at 100 robots
#: and 10 keys this is ten ticks of backlog; its memory is bounded by this many times the
#: router's transport/link/rx/max_message_size (docs/security.md, "Budgets").
INBOX_LIMIT = 10_000  # ALIVE: from fleet.messages' key table


def _direct(on_sample: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback[zenoh.Sample]:
    """``on_sample`` run on Zenoh's receiving thread. zenoh-python runs a plain callable on a
    Python thread of its own per subscriber, so samples of two keys from one sender reached the
    inbox out of the order they were sent in (a lockstep map server took a tick's ray batches
    before its clock). The callbacks only queue the sample, so they never hold that thread."""
    return zenoh.handlers.Callback(on_sample, indirect=False)


@dataclass
class Rejections:
    """Counts bad messages per key and logs them once per burst, not once per message."""

    log: logging.Logger
    burst_s: float = 5.0
    counts: dict[str, int] = field(default_factory=dict)
    _last_log: dict[str, float] = field(default_factory=dict)

    def reject(self, key: str, reason: str, now_s: float | None = None) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - self._last_log.get(key, -1e9) >= self.burst_s:
            self._last_log[key] = now_s
            self.log.warning("dropped a bad message on %s (%d so far): %s", key, self.counts[key], reason)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class Node:
    """One fleet process's link to Zenoh: inbox, outbox, rejections, stats, liveliness."""

    def __init__(self, session: zenoh.Session, namespace: str, name: str, log: logging.Logger,
                 stop_event: threading.Event, inbox_limit: int = INBOX_LIMIT) -> None:
        self.session = session
        self.namespace = namespace
        self.name = name
        self.log = log
        self.stop = stop_event
        self.published: dict[str, int] = {}
        self.outbox = Outbox(session, namespace, self.published)
        self.rejections = Rejections(log)
        # SimpleQueue: a fifth of queue.Queue's cost per put and get, and a process makes ~10 gets a tick.
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self.inbox_limit = inbox_limit
        self.inbox_dropped = 0  # items dropped because the inbox was full
        self._declared: list[Any] = []
        self._stats_seq = 0
        self._prefix = namespace + "/"

    # ------------------------------------------------------------------ receiving
    def subscribe(self, suffix: str, *, remote_only: bool = False) -> Any:
        """Queue every sample on ``namespace/suffix`` (wildcards allowed) as (key suffix, bytes);
        returns the subscriber (for :meth:`undeclare`).

        ``remote_only`` leaves out what this session itself publishes (a robot's own status
        on ``robot/*/status``: decoding it every tick only to drop it was a sixth of its reads).
        """
        prefix_len = len(self._prefix)
        put, inbox, limit = self.inbox.put, self.inbox, self.inbox_limit

        def on_sample(sample: zenoh.Sample) -> None:
            if inbox.qsize() >= limit:
                self._drop_oldest()
            put((str(sample.key_expr)[prefix_len:], sample.payload.to_bytes()))

        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        subscriber = self.session.declare_subscriber(self._prefix + suffix, _direct(on_sample), allowed_origin=origin)
        self._declared.append(subscriber)
        return subscriber

    def undeclare(self, item: Any) -> None:
        """Undeclare one subscriber (or queryable, token) this node declared."""
        self._declared.remove(item)
        item.undeclare()

    def _drop_oldest(self) -> None:
        """The inbox is full (a flood, or a main loop that stalls): drop its oldest item and
        count it. A liveliness change is never dropped: it goes back at the end."""
        try:
            key, payload = self.inbox.get_nowait()
        except queue.Empty:
            return
        if key.startswith("!"):
            self.inbox.put((key, payload))
            return
        self.inbox_dropped += 1
        self.rejections.reject(key, f"inbox full ({self.inbox_limit} items): dropped the oldest")

    def subscribe_liveliness(self, suffix: str, on_change: Callable[[str, bool], None] | None = None) -> None:
        """Queue liveliness changes under ``namespace/alive/suffix`` as ("!alive/<rest>", b"1" or b"0").

        With history, tokens that exist already are reported at once.
        """
        prefix_len = len(self._prefix)
        put = self.inbox.put

        def on_sample(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            put(("!" + str(sample.key_expr)[prefix_len:], b"1" if alive else b"0"))

        self._declared.append(
            self.session.liveliness().declare_subscriber(self.alive_key(suffix), _direct(on_sample), history=True))

    def declare_queryable(self, suffix: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Answer queries on ``namespace/suffix`` (the handler runs on a Zenoh thread)."""
        self._declared.append(self.session.declare_queryable(self._prefix + suffix, handler))

    def decode(self, cls: type[M], key: str, payload: bytes) -> M | None:
        """Decode ``payload`` as ``cls``; a bad one is counted, logged once per burst and dropped."""
        try:
            return cls.decode(payload)
        except DecodeError as exc:
            self.rejections.reject(key, exc.one_line())
            return None

    def get(self, timeout_s: float) -> tuple[str, bytes] | None:
        """The next inbox item, or None after ``timeout_s``."""
        try:
            return self.inbox.get(timeout=timeout_s)
        except queue.Empty:
            return None

    # ------------------------------------------------------------------ sending
    def put(self, suffix: str, msg: Message, *, drop: bool = True) -> None:
        """Publish ``msg`` (counted). State and control use drop; what a receiver cannot do without blocks."""
        self.outbox.put(suffix, msg.encode(), drop=drop)

    def publish_stats(self, stamp_s: float, final: bool = False, *, map_lag_s: np.ndarray | None = None,
                      map_lag_missed: int = 0) -> None:
        """Tell the recorder what this process has published and rejected so far (and, for a
        robot, its map lags since its last stats: ``map_lag_s`` in s, ``map_lag_missed``)."""
        self._stats_seq += 1
        prefix_len = len(self._prefix)
        published = {k[prefix_len:]: v for k, v in self.published.items() if not is_stats_key(k[prefix_len:])}
        msg = ProcessStats(stamp=max(0.0, stamp_s), seq=self._stats_seq, process=self.name, published=published,
                           rejected=dict(self.rejections.counts), final=final,
                           map_lag_s=np.zeros(0) if map_lag_s is None else np.asarray(map_lag_s, np.float64),
                           map_lag_missed=map_lag_missed)
        # Blocking: the count of what was published must not itself be lost.
        self.outbox.put(stats_key(self.name), msg.encode(), drop=False)

    # ------------------------------------------------------------------ liveliness
    def alive_key(self, suffix: str) -> str:
        return self._prefix + alive_key(suffix)

    def token_exists(self, suffix: str, timeout_s: float = 1.0) -> bool:
        """Whether some process already holds the liveliness token ``alive/suffix``."""
        replies = self.session.liveliness().get(self.alive_key(suffix), timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return True
        return False

    def declare_alive(self, suffix: str) -> None:
        """Hold the token ``alive/suffix`` while this process lives."""
        self._declared.append(self.session.liveliness().declare_token(self.alive_key(suffix)))

    def close(self) -> None:
        """Undeclare everything this node declared (the session closes the rest)."""
        for item in reversed(self._declared):
            try:
                item.undeclare()
            except Exception:
                pass
        self._declared.clear()
        self.outbox.close()


def setup_logging(level: str, name: str) -> logging.Logger:
    """A process logger that prints ``time name level message`` to stderr."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format=f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(message)s", datefmt="%H:%M:%S")
    return logging.getLogger(name)
