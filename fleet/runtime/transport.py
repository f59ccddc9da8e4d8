"""Zenoh session configuration and the small helpers every process uses to talk.

This is an adapter: it imports zenoh and nothing here is pure. Everything a process needs
to open a session (endpoints, mode, lease) is passed in; nothing is read from the
environment. Scouting is always off (multicast and gossip): a fleet is wired explicitly
through a hub router, so two fleets on one machine or one LAN never see each other unless
they share endpoints *and* namespace.

Zenoh facts this module is built around (measured with eclipse-zenoh 1.x):

* a session that is never closed keeps its callback subscribers/queryables alive, and such
  a process never exits; :func:`open_session` therefore closes in ``finally``;
* a peer's default is to listen on every interface (``tcp/[::]:0``); we listen only where
  asked;
* the default lease is 10 s; fleet processes use ``zenoh.lease_ms`` (1 s by default) so a
  killed robot's liveliness token disappears quickly;
* ``put`` defaults to congestion control DROP; :class:`Outbox` makes the choice explicit;
* two sessions in **peer** mode connected to the same router do *not* receive each other's
  data (the router's default ``peer_to_peer`` routing assumes peers mesh directly, and with
  gossip off they never do); sessions in **client** mode are always routed by the router.
  Fleet processes therefore run as clients of one hub router (the default here), and the
  router itself sees everything;
* by default Zenoh runs separate thread pools for receiving, transmitting, accepting and
  the application, so every isolated message wakes several threads in each process it
  crosses: about 190 us of CPU per message end to end through a router, here. Handing all
  pools over to one application pool of two threads cuts that to about 65 us (and the
  round trip from 360 to 240 us), and the whole 3-robot fleet's CPU by 13 %.
  :func:`open_session` sets that (``ZENOH_RUNTIME``) unless the environment already says
  otherwise: it is the one thing read from the environment, because Zenoh reads it there.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Literal

import zenoh

from fleet.errors import ConfigError, FleetError
from fleet.files import read_text

Mode = Literal["peer", "client", "router"]
_MODES: tuple[str, ...] = ("peer", "client", "router")

#: Where a router ("hub") listens when no listen endpoint is given.
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class ZenohEndpoints:
    """Where a session connects to and listens on, and in which Zenoh mode it runs.

    Endpoints are Zenoh locators such as ``tcp/127.0.0.1:7447`` or ``tls/hub.local:7447``.
    """

    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    mode: Mode = "client"

    def validate(self) -> None:
        """Raise :class:`ConfigError` for a combination Zenoh would reject or never use."""
        if self.mode not in _MODES:
            raise ConfigError(f"must be one of {', '.join(_MODES)}, got {self.mode!r}", field="zenoh.mode")
        for name, endpoints in (("connect", self.connect), ("listen", self.listen)):
            if isinstance(endpoints, str):
                raise ConfigError("must be a tuple of endpoints, not a string", field=f"zenoh.{name}")
            for endpoint in endpoints:
                if not isinstance(endpoint, str) or "/" not in endpoint:
                    raise ConfigError(
                        f"expected a locator like 'tcp/127.0.0.1:7447', got {endpoint!r}", field=f"zenoh.{name}"
                    )
        if self.mode == "client" and self.listen:
            raise ConfigError("a client cannot listen; use mode 'peer' or 'router'", field="zenoh.listen")
        if self.mode == "client" and not self.connect:
            # With scouting off a client has no way to find a router.
            raise ConfigError("a client needs at least one connect endpoint", field="zenoh.connect")

    def effective_listen(self) -> tuple[str, ...]:
        """The endpoints actually listened on: a router listens on the default hub endpoint
        when none is given; peers and clients listen nowhere unless told."""
        if self.listen:
            return self.listen
        if self.mode == "router":
            return (DEFAULT_ROUTER_ENDPOINT,)
        return ()

    def effective_connect(self) -> tuple[str, ...]:
        """The endpoints actually connected to: never one this session listens on itself
        (a router given the default hub endpoint as both)."""
        listen = set(self.effective_listen())
        return tuple(e for e in self.connect if e not in listen)


def make_zenoh_config(
    endpoints: ZenohEndpoints,
    lease_ms: int,
    keep_alive_per_lease: int,
    extra_json5: str | None = None,
    *,
    extra_source: str = "<zenoh extra json5>",
) -> zenoh.Config:
    """Build the Zenoh configuration of one fleet process.

    ``extra_json5`` is the *text* of a deployment json5 file (TLS certificates, user/password
    auth, access control, ...; see :func:`read_json5_file`). It is the base; the keys this
    function owns are then written over it: ``mode``, ``connect/endpoints``,
    ``listen/endpoints``, ``scouting/multicast/enabled``, ``scouting/gossip/enabled``,
    ``transport/link/tx/lease`` (ms) and ``transport/link/tx/keep_alive`` (keep-alives per
    lease). ``extra_source`` names the file in errors.
    """
    endpoints.validate()
    if lease_ms < 100:
        raise ConfigError(f"must be at least 100, got {lease_ms}", field="zenoh.lease_ms")
    if keep_alive_per_lease < 1:
        raise ConfigError(f"must be at least 1, got {keep_alive_per_lease}", field="zenoh.keep_alive_per_lease")
    try:
        config = zenoh.Config.from_json5(extra_json5) if extra_json5 else zenoh.Config()
    except Exception as exc:  # zenoh raises ZError (and sometimes ValueError) for bad json5
        raise ConfigError(f"not a valid Zenoh json5 configuration: {exc}", file=extra_source) from exc
    settings: list[tuple[str, object]] = [
        ("mode", endpoints.mode),
        ("connect/endpoints", list(endpoints.effective_connect())),
        ("listen/endpoints", list(endpoints.effective_listen())),
        ("scouting/multicast/enabled", False),
        # Gossip would tell peers about each other and make them try direct links; the hub
        # router already routes between them, and peers do not listen.
        ("scouting/gossip/enabled", False),
        ("transport/link/tx/lease", int(lease_ms)),
        ("transport/link/tx/keep_alive", int(keep_alive_per_lease)),
    ]
    for key, value in settings:
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ConfigError(f"Zenoh rejected {value!r}: {exc}", field=f"zenoh:{key}") from exc
    return config


def read_json5_file(path: str) -> str:
    """Read a deployment json5 file for :func:`make_zenoh_config` (the only file access here)."""
    return read_text(path, "Zenoh configuration")


#: Zenoh's thread pools for a fleet process (see the module docstring); RON, as Zenoh reads it.
ZENOH_RUNTIME = "(app: (worker_threads: 2), rx: (handover: app), tx: (handover: app), acc: (handover: app))"


def zenoh_open_error(text: str) -> str:
    """The reason a session could not open, in the user's terms: no router at the endpoints
    says which and how to start one; Zenoh's source location (``at /.../orchestrator.rs:447``)
    never reaches the user."""
    import re

    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).strip()
    if "Unable to connect" in text:
        endpoints = re.findall(r"(?:tcp|udp|tls|quic|unixsock-stream|ws)/[^)\]\s,]+", text)
        where = ", ".join(endpoints) or "the --connect endpoint"
        first = endpoints[0] if endpoints else "ENDPOINT"
        return (f"no Zenoh router answers at {where}: start one with `fleet router --listen {first}` "
                "(or run the whole fleet with `fleet up`), or give --connect")
    return f"cannot open a Zenoh session: {text}"


@contextmanager
def open_session(config: zenoh.Config, *, one_pool: bool = True) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and always close it, which undeclares every subscriber,
    queryable, publisher and liveliness token it holds (a process whose session stays open
    never exits). The first session of a process fixes Zenoh's thread pools: ``ZENOH_RUNTIME``
    from the environment if set, else :data:`ZENOH_RUNTIME` when ``one_pool``. A router
    keeps Zenoh's own pools (``one_pool=False``): with one pool, its transmission to a
    subscriber that stopped reading held up every other link (tests/faults)."""
    # Only for this process: Zenoh reads it when its pools start, and a child (a router
    # started by ``fleet up``) must not inherit it.
    set_here = one_pool and "ZENOH_RUNTIME" not in os.environ
    if set_here:
        os.environ["ZENOH_RUNTIME"] = ZENOH_RUNTIME
    try:
        session = zenoh.open(config)
    except Exception as exc:
        raise FleetError(zenoh_open_error(str(exc)), field="zenoh") from None
    finally:
        if set_here:
            os.environ.pop("ZENOH_RUNTIME", None)
    try:
        yield session
    finally:
        try:
            session.close()
        except Exception:
            # Closing twice or after a transport failure must not mask the original error.
            pass


class Outbox:
    """Publishes fleet messages under ``namespace`` and counts them per full key.

    Publishers are declared on first use and cached (one per key, congestion control and
    priority). ``counts`` is owned by the caller: it maps the full key
    (``f"{namespace}/{suffix}"``) to the number of messages put, which every process
    reports as ``messages_published`` and which the recorder's per-key counts are compared
    against. Safe to use from several threads.
    """

    def __init__(self, session: zenoh.Session, namespace: str, counts: dict[str, int]) -> None:
        if not namespace or namespace.startswith("/") or namespace.endswith("/"):
            raise ConfigError(f"must be a non-empty key prefix without leading/trailing '/', got {namespace!r}", field="namespace")
        self._session = session
        self.namespace = namespace
        self.counts = counts
        # zenoh.Priority is not hashable: the cache keys on its name.
        self._publishers: dict[tuple[str, bool, str, bool], zenoh.Publisher] = {}
        self._lock = threading.Lock()

    def key(self, key_suffix: str) -> str:
        """The full key of ``key_suffix``."""
        return f"{self.namespace}/{key_suffix.lstrip('/')}"

    def put(
        self,
        key_suffix: str,
        payload: bytes,
        *,
        drop: bool = True,
        priority: zenoh.Priority = zenoh.Priority.DATA,
        express: bool = False,
    ) -> None:
        """Put ``payload`` on ``namespace/key_suffix``.

        ``drop=True`` (control and state: a stale sample is worthless) drops the message
        when the transmit queue is full; ``drop=False`` blocks until it fits (map deltas,
        anything a receiver cannot do without). ``express`` skips batching.
        """
        key = self.key(key_suffix)
        cache_key = (key, drop, str(priority), express)
        with self._lock:
            publisher = self._publishers.get(cache_key)
            if publisher is None:
                publisher = self._session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK,
                    priority=priority,
                    express=express,
                )
                self._publishers[cache_key] = publisher
            self.counts[key] = self.counts.get(key, 0) + 1
        publisher.put(payload)

    def close(self) -> None:
        """Undeclare every cached publisher (closing the session does this too)."""
        with self._lock:
            publishers, self._publishers = list(self._publishers.values()), {}
        for publisher in publishers:
            try:
                publisher.undeclare()
            except Exception:
                pass


def run_router(
    endpoints: ZenohEndpoints,
    stop_event: threading.Event,
    *,
    lease_ms: int = 1000,
    keep_alive_per_lease: int = 4,
    extra_json5: str | None = None,
    on_ready: Callable[[zenoh.Session], None] | None = None,
    poll_s: float = 0.1,
) -> None:
    """Run a Zenoh router ("hub") until ``stop_event`` is set (``fleet router``).

    The mode is forced to ``router``; with no listen endpoint it listens on
    :data:`DEFAULT_ROUTER_ENDPOINT`. ``on_ready`` is called with the open session (for
    logging the endpoints). The caller's SIGINT/SIGTERM handler sets ``stop_event``.
    """
    config = make_zenoh_config(replace(endpoints, mode="router"), lease_ms, keep_alive_per_lease, extra_json5)
    with open_session(config, one_pool=False) as session:
        if on_ready is not None:
            on_ready(session)
        while not stop_event.wait(poll_s):
            pass
