"""What the mesh relies on in Zenoh 1.x: routers that are linked route between their clients.

Three routers in a chain (B connects to A, C to B; nothing else configured: no gossip, no
multicast scouting, no ``peers_failover_brokering``), a client on A and one on C. A put, a
query and a liveliness token of the client on A reach the client on C over two router hops,
and the routers' admin space shows the subscription propagated back to A.
"""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from fleet.launch.mesh import client_json5, router_json5, routing_tables
from fleet.runtime.loopback import free_tcp_port
from fleet.runtime.transport import ZenohEndpoints, make_zenoh_config
from tests.deploy.conftest import wait_until

pytestmark = [pytest.mark.timeout(60)]


def _router(listen: str, connect: tuple[str, ...]) -> zenoh.Session:
    return zenoh.open(make_zenoh_config(ZenohEndpoints(listen=(listen,), connect=connect, mode="router"), 1000, 4,
                                        router_json5(False)))


def _client(connect: str) -> zenoh.Session:
    return zenoh.open(make_zenoh_config(ZenohEndpoints(connect=(connect,), mode="client"), 1000, 4,
                                        client_json5(False)))


def test_three_routers_in_a_chain_route_between_their_clients() -> None:
    a, b, c = (f"tcp/127.0.0.1:{free_tcp_port()}" for _ in range(3))
    sessions = [_router(a, ())]
    try:
        sessions.append(_router(b, (a,)))
        sessions.append(_router(c, (b,)))
        on_a, on_c = _client(a), _client(c)
        sessions += [on_a, on_c]
        got: list[bytes] = []
        sub = on_c.declare_subscriber("mesh/t/**", lambda s: got.append(s.payload.to_bytes()))
        queryable = on_a.declare_queryable("mesh/q", lambda q: q.reply("mesh/q", b"answer"))
        token = on_a.liveliness().declare_token("mesh/alive/a")

        def heard() -> bool:
            on_a.put("mesh/t/x", b"hello")
            return bool(got)

        assert wait_until(heard, 10.0, 0.1), "a put behind router A never reached a subscriber behind router C"
        replies = [r.ok.payload.to_bytes() for r in on_c.get("mesh/q", timeout=3.0) if r.ok is not None]
        assert replies == [b"answer"]
        alive = [str(r.ok.key_expr) for r in on_c.liveliness().get("mesh/alive/**", timeout=3.0) if r.ok is not None]
        assert alive == ["mesh/alive/a"]
        # Router A knows that another router (B, towards C) has a subscriber for mesh/t/**.
        tables = routing_tables(on_a)
        at_a = [t for t in tables.values() if a in t["locators"]][0]
        entry = at_a["subscribers"]["mesh/t/**"]
        assert entry["clients"] == 0 and len(entry["routers"]) >= 1, json.dumps(at_a)
        sub.undeclare()
        queryable.undeclare()
        token.undeclare()
    finally:
        for s in reversed(sessions):
            s.close()
        time.sleep(0.1)
