"""Tests of fleet.runtime.transport against real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from fleet.errors import ConfigError, FleetError
from fleet.runtime.loopback import (
    loopback_router,
    loopback_session,
    router_endpoint,
    session_config,
    unique_namespace,
    wait_until,
)
from fleet.runtime.transport import (
    DEFAULT_ROUTER_ENDPOINT,
    Outbox,
    ZenohEndpoints,
    make_zenoh_config,
    open_session,
    run_router,
)


def _get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


# --- configuration (no network) -------------------------------------------------------


def test_config_turns_scouting_off_and_sets_lease() -> None:
    cfg = make_zenoh_config(ZenohEndpoints(connect=("tcp/127.0.0.1:7000",), mode="peer"), 1500, 3)
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    # A peer must not fall back to Zenoh's default of listening on every interface.
    assert _get(cfg, "listen/endpoints") == []
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "scouting/gossip/enabled") is False
    assert _get(cfg, "transport/link/tx/lease") == 1500
    assert _get(cfg, "transport/link/tx/keep_alive") == 3


def test_default_is_a_client_of_the_local_hub() -> None:
    cfg = make_zenoh_config(ZenohEndpoints(), 1000, 4)
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "connect/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
    assert _get(cfg, "listen/endpoints") == []


def test_router_listens_on_default_hub_endpoint() -> None:
    cfg = make_zenoh_config(ZenohEndpoints(mode="router"), 1000, 4)
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "listen/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
    # ... and does not connect to itself through the default connect endpoint
    assert _get(cfg, "connect/endpoints") == []
    cfg = make_zenoh_config(ZenohEndpoints(mode="router", listen=("tcp/127.0.0.1:9999",)), 1000, 4)
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:9999"]


def test_extra_json5_is_the_base_and_owned_keys_win() -> None:
    extra = """{
      // a deployment file: comments and trailing commas are json5
      adminspace: { enabled: true, },
      scouting: { multicast: { enabled: true } },
      transport: { link: { tx: { lease: 10000 } } },
    }"""
    cfg = make_zenoh_config(ZenohEndpoints(connect=("tcp/127.0.0.1:7000",)), 1000, 4, extra)
    assert _get(cfg, "adminspace/enabled") is True
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "transport/link/tx/lease") == 1000


@pytest.mark.parametrize(
    ("endpoints", "field"),
    [
        (ZenohEndpoints(mode="client", connect=()), "zenoh.connect"),
        (ZenohEndpoints(mode="client", connect=("tcp/a:1",), listen=("tcp/b:2",)), "zenoh.listen"),
        (ZenohEndpoints(mode="bogus"), "zenoh.mode"),  # type: ignore[arg-type]
        (ZenohEndpoints(connect="tcp/127.0.0.1:1"), "zenoh.connect"),  # type: ignore[arg-type]
        (ZenohEndpoints(connect=("127.0.0.1:1",)), "zenoh.connect"),
    ],
)
def test_bad_endpoints_are_config_errors(endpoints: ZenohEndpoints, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_zenoh_config(endpoints, 1000, 4)
    assert info.value.field == field


def test_bad_lease_and_bad_json5_are_config_errors() -> None:
    with pytest.raises(ConfigError):
        make_zenoh_config(ZenohEndpoints(), 10, 4)
    with pytest.raises(ConfigError):
        make_zenoh_config(ZenohEndpoints(), 1000, 0)
    with pytest.raises(ConfigError) as info:
        make_zenoh_config(ZenohEndpoints(), 1000, 4, "{ not json5 ", extra_source="deploy.json5")
    assert info.value.file == "deploy.json5"


# --- real sessions on loopback --------------------------------------------------------


@pytest.mark.timeout(30)
def test_put_query_and_liveliness_between_router_peer_and_client() -> None:
    ns = unique_namespace()
    with loopback_router() as (router, endpoint), loopback_session(endpoint, mode="peer") as peer, loopback_session(
        endpoint, mode="client"
    ) as client:
        # put: peer -> client, routed through the router
        got: list[tuple[str, bytes]] = []
        probes: list[tuple[str, bytes]] = []
        client.declare_subscriber(
            f"{ns}/**",
            lambda s: (probes if str(s.key_expr).endswith("/probe") else got).append((str(s.key_expr), s.payload.to_bytes())),
        )
        counts: dict[str, int] = {}
        outbox = Outbox(peer, ns, counts)
        # Declarations propagate asynchronously: keep putting until the first one arrives.
        assert wait_until(lambda: (outbox.put("probe", b"p") or bool(probes)), 5.0, poll_s=0.05)
        outbox.put("robot/1/state", b"a")
        outbox.put("robot/1/state", b"b")
        outbox.put("map/delta", b"c", drop=False)
        assert wait_until(lambda: len(got) >= 3, 5.0)
        assert got == [(f"{ns}/robot/1/state", b"a"), (f"{ns}/robot/1/state", b"b"), (f"{ns}/map/delta", b"c")]
        assert counts[f"{ns}/robot/1/state"] == 2 and counts[f"{ns}/map/delta"] == 1

        # query/reply: client asks, the router's queryable answers
        router.declare_queryable(f"{ns}/map/snapshot", lambda q: q.reply(q.key_expr, b"snap:" + bytes(q.selector.parameters.get("v") or "", "ascii")))

        def answers() -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in client.get(f"{ns}/map/snapshot?v=7", timeout=1.0) if r.ok]

        assert wait_until(lambda: answers() == [b"snap:7"], 5.0, poll_s=0.1)

        # liveliness: the peer's token appears at the client, then disappears on undeclare
        events: list[tuple[str, zenoh.SampleKind]] = []
        client.liveliness().declare_subscriber(f"{ns}/alive/**", lambda s: events.append((str(s.key_expr), s.kind)), history=True)
        token = peer.liveliness().declare_token(f"{ns}/alive/robot/1")
        assert wait_until(lambda: (f"{ns}/alive/robot/1", zenoh.SampleKind.PUT) in events, 5.0)
        token.undeclare()
        assert wait_until(lambda: (f"{ns}/alive/robot/1", zenoh.SampleKind.DELETE) in events, 5.0)


@pytest.mark.timeout(30)
def test_two_namespaces_do_not_cross_talk() -> None:
    ns_a, ns_b = unique_namespace(), unique_namespace()
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as a, loopback_session(endpoint) as b:
        got_b: list[str] = []
        b.declare_subscriber(f"{ns_b}/**", lambda s: got_b.append(str(s.key_expr)))
        out_a, out_b = Outbox(a, ns_a, {}), Outbox(a, ns_b, {})
        assert wait_until(lambda: (out_b.put("x", b"") or bool(got_b)), 5.0, poll_s=0.05)
        for _ in range(5):
            out_a.put("x", b"")
        out_b.put("done", b"")
        assert wait_until(lambda: f"{ns_b}/done" in got_b, 5.0)
        assert all(k.startswith(f"{ns_b}/") for k in got_b)


def test_outbox_caches_publishers_per_key_and_qos() -> None:
    declared: list[tuple[str, object]] = []

    class FakePublisher:
        def __init__(self) -> None:
            self.payloads: list[bytes] = []

        def put(self, payload: bytes) -> None:
            self.payloads.append(payload)

        def undeclare(self) -> None:
            pass

    class FakeSession:
        def declare_publisher(self, key: str, **kw: object) -> FakePublisher:
            declared.append((key, kw["congestion_control"]))
            return FakePublisher()

    counts: dict[str, int] = {"fleet/other": 5}
    out = Outbox(FakeSession(), "fleet", counts)  # type: ignore[arg-type]
    for _ in range(3):
        out.put("robot/1/cmd", b"x")
    out.put("/map/delta", b"y", drop=False)
    out.put("robot/1/cmd", b"z", priority=zenoh.Priority.REAL_TIME)
    assert declared == [
        ("fleet/robot/1/cmd", zenoh.CongestionControl.DROP),
        ("fleet/map/delta", zenoh.CongestionControl.BLOCK),
        ("fleet/robot/1/cmd", zenoh.CongestionControl.DROP),
    ]
    assert counts == {"fleet/other": 5, "fleet/robot/1/cmd": 4, "fleet/map/delta": 1}
    with pytest.raises(ConfigError):
        Outbox(FakeSession(), "fleet/", {})  # type: ignore[arg-type]


_TOKEN_CHILD = """
import sys, time
from fleet.runtime.loopback import session_config
from fleet.runtime.transport import open_session
endpoint, key = sys.argv[1], sys.argv[2]
with open_session(session_config("client", connect=(endpoint,), lease_ms=1000)) as s:
    token = s.liveliness().declare_token(key)
    print("ready", flush=True)
    time.sleep(120)
"""


@pytest.mark.timeout(30)
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["kill", "stop"])
def test_killed_process_token_disappears_within_two_seconds(sig: signal.Signals) -> None:
    # SIGKILL closes the socket, so the router may notice at once; SIGSTOP keeps the link
    # open but silent, so only the 1 s lease can expire it (a 10 s default would fail).
    ns = unique_namespace()
    key = f"{ns}/alive/robot/7"
    with loopback_router(lease_ms=1000) as (router, endpoint):
        events: list[tuple[zenoh.SampleKind, float]] = []
        router.liveliness().declare_subscriber(
            f"{ns}/alive/**", lambda s: events.append((s.kind, time.monotonic())), history=True
        )
        child = subprocess.Popen(
            [sys.executable, "-c", _TOKEN_CHILD, endpoint, key], stdout=subprocess.PIPE, text=True
        )
        try:
            assert child.stdout is not None
            assert child.stdout.readline().strip() == "ready"
            assert wait_until(lambda: any(k == zenoh.SampleKind.PUT for k, _ in events), 5.0)
            os.kill(child.pid, sig)
            killed_at = time.monotonic()
            assert wait_until(lambda: any(k == zenoh.SampleKind.DELETE for k, _ in events), 5.0)
            gone_at = next(t for k, t in events if k == zenoh.SampleKind.DELETE)
            print(f"token gone {gone_at - killed_at:.3f} s after {sig.name}")
            assert gone_at - killed_at < 2.0
        finally:
            if child.poll() is None:
                child.kill()  # SIGKILL also ends a stopped process
            child.wait(timeout=5)


_EXIT_CHILD = """
import sys
from fleet.runtime.loopback import session_config
from fleet.runtime.transport import open_session
with open_session(session_config("client", connect=(sys.argv[1],))) as s:
    s.declare_subscriber("x/**", lambda sample: None)
    s.declare_queryable("x/q", lambda query: None)
print("leaving", flush=True)
"""


@pytest.mark.timeout(30)
def test_process_with_callbacks_exits_after_open_session() -> None:
    # Without the close in open_session's finally this child would hang forever.
    with loopback_router() as (_router, endpoint):
        child = subprocess.Popen([sys.executable, "-c", _EXIT_CHILD, endpoint], stdout=subprocess.PIPE, text=True)
        try:
            out, _ = child.communicate(timeout=15)
            assert child.returncode == 0 and "leaving" in out
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(timeout=5)


def test_client_without_router_fails_with_fleet_error() -> None:
    with pytest.raises(FleetError) as info:
        with open_session(session_config("client", connect=(router_endpoint(),))):
            pass
    # one line in the user's terms: which endpoint, how to start a router, no Zenoh source path
    assert "no Zenoh router answers at tcp/" in info.value.reason and "fleet router --listen" in info.value.reason
    assert ".rs:" not in info.value.reason and "\n" not in info.value.one_line()


@pytest.mark.timeout(30)
def test_run_router_serves_until_stopped() -> None:
    endpoint = router_endpoint()
    stop = threading.Event()
    ready = threading.Event()
    thread = threading.Thread(
        target=run_router,
        args=(ZenohEndpoints(connect=(), listen=(endpoint,), mode="peer"), stop),  # mode is forced to router
        kwargs={"on_ready": lambda _s: ready.set()},
        daemon=True,
    )
    thread.start()
    try:
        assert ready.wait(10)
        ns = unique_namespace()
        with loopback_session(endpoint) as a, loopback_session(endpoint) as b:
            assert a.info.routers_zid(), "peer did not find the router"
            got: list[bytes] = []
            b.declare_subscriber(f"{ns}/k", lambda s: got.append(s.payload.to_bytes()))
            assert wait_until(lambda: (a.put(f"{ns}/k", b"v") or bool(got)), 5.0, poll_s=0.05)
    finally:
        stop.set()
        thread.join(10)
    assert not thread.is_alive()


def test_open_session_closes_on_error() -> None:
    with pytest.raises(RuntimeError):
        with open_session(session_config("peer")) as session:
            raise RuntimeError("boom")
    assert session.is_closed()
