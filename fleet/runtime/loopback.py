"""Helpers for tests that use real Zenoh sessions on loopback.

Each test gets its own namespace and its own router port, so tests running concurrently
(or a stale process from an earlier run) never cross-talk. Every session here is opened
through :func:`fleet.runtime.transport.open_session` and therefore always closed.
"""

from __future__ import annotations

import socket
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import zenoh

from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config, open_session

#: Short lease for tests: a killed process disappears within about a second.
TEST_LEASE_MS = 1000
TEST_KEEP_ALIVE_PER_LEASE = 4


def unique_namespace(prefix: str = "test") -> str:
    """A fresh namespace such as ``test_3f2a9c1b0d4e`` (a single key chunk, no wildcards)."""
    return f"{prefix}_{uuid.uuid4().hex[:12]}"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (the OS picks it).

    There is a small window in which another process could take it; tests tolerate that.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def router_endpoint(host: str = "127.0.0.1") -> str:
    """A loopback TCP locator on a free port, e.g. ``tcp/127.0.0.1:40213``."""
    return f"tcp/{host}:{free_tcp_port(host)}"


def session_config(
    mode: str,
    *,
    connect: tuple[str, ...] = (),
    listen: tuple[str, ...] = (),
    lease_ms: int = TEST_LEASE_MS,
) -> zenoh.Config:
    """A test session configuration (scouting off, short lease)."""
    return make_zenoh_config(
        ZenohEndpoints(connect=connect, listen=listen, mode=mode),  # type: ignore[arg-type]
        lease_ms,
        TEST_KEEP_ALIVE_PER_LEASE,
    )


@contextmanager
def loopback_router(lease_ms: int = TEST_LEASE_MS) -> Iterator[tuple[zenoh.Session, str]]:
    """Open a router-mode session on a free loopback port; yields ``(session, endpoint)``."""
    endpoint = router_endpoint()
    with open_session(session_config("router", listen=(endpoint,), lease_ms=lease_ms), one_pool=False) as session:
        yield session, endpoint


@contextmanager
def loopback_session(
    endpoint: str, mode: str = "client", lease_ms: int = TEST_LEASE_MS
) -> Iterator[zenoh.Session]:
    """Open a client (or peer) session connected to ``endpoint``; waits until the link is up.

    Use clients: two peers behind one router do not hear each other (see fleet.runtime.transport).
    """
    with open_session(session_config(mode, connect=(endpoint,), lease_ms=lease_ms)) as session:
        # A peer connects in the background; declarations made before the link exists
        # are propagated later, but a put made before it is simply lost.
        wait_until(lambda: bool(session.info.routers_zid()), timeout_s=5.0)
        yield session


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` (wall seconds) passed; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
