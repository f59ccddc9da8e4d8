"""fleet.runtime.node over a loopback router: what a node's inbox hears."""

from __future__ import annotations

import logging
import threading

import pytest
import zenoh

from fleet.runtime.node import Node
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace, wait_until


@pytest.mark.timeout(30)
def test_remote_only_leaves_out_the_sessions_own_samples() -> None:
    ns = unique_namespace("node")
    stop = threading.Event()
    log = logging.getLogger("test.node")
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as s1, \
            loopback_session(endpoint) as s2:
        me, other = Node(s1, ns, "me", log, stop), Node(s2, ns, "other", log, stop)
        try:
            me.subscribe("robot/*/status", remote_only=True)
            me.subscribe("robot/*/path")
            other.subscribe("robot/*/status", remote_only=True)
            heard: list[str] = []  # what `me` took from its inbox
            other_heard: list[str] = []
            for _ in range(50):  # publish until both subscriptions have reached the router
                me.outbox.put("robot/1/status", b"mine")
                me.outbox.put("robot/1/path", b"mine")
                other.outbox.put("robot/2/status", b"theirs")
                for node, into in ((me, heard), (other, other_heard)):
                    item = node.get(0.1)
                    while item is not None:
                        into.append(item[0])
                        item = node.get(0.05)
                if "robot/2/status" in heard and "robot/1/path" in heard and "robot/1/status" in other_heard:
                    break
            assert "robot/2/status" in heard  # a remote sample arrives
            assert "robot/1/path" in heard  # without remote_only, the node's own arrives too
            assert "robot/1/status" not in heard  # with it, its own does not
            assert "robot/1/status" in other_heard and "robot/2/status" not in other_heard  # the other hears mine only
        finally:
            me.close()
            other.close()


@pytest.mark.timeout(60)
def test_the_inbox_keeps_the_order_samples_were_sent_in_across_keys() -> None:
    """Regression (CI, issue 11): a map server fed by a fast replay took tick 98's ray batches
    before clocks 85..98, because zenoh-python runs each callback subscriber on its own Python
    thread by default and the inbox interleaved the threads. A lockstep process depends on
    the order one sender put its keys in (a clock, then the batches of its tick)."""
    ns = unique_namespace("order")
    stop = threading.Event()
    log = logging.getLogger("test.node")
    keys = ["world/clock", "robot/1/rays", "robot/2/rays", "world/robot/1/state"]
    with loopback_router() as (_router, endpoint), loopback_session(endpoint) as sender, \
            loopback_session(endpoint) as receiver:
        node = Node(receiver, ns, "receiver", log, stop)
        try:
            for key in keys:
                node.subscribe(key)
            pubs = {k: sender.declare_publisher(f"{ns}/{k}", congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in keys}
            # Until the subscriptions are known to the sender's router, samples go nowhere.
            assert wait_until(lambda: (pubs[keys[0]].put(b"probe"), node.get(0.05))[1] is not None, 20)
            while node.get(0.2) is not None:
                pass
            sent = [(keys[i % len(keys)], str(i).encode()) for i in range(4000)]
            got: list[tuple[str, bytes]] = []
            # In bursts of 200, each received before the next is sent. In one burst of 4000,
            # when an earlier test of this pytest process had fixed Zenoh's pools to the fleet's
            # 2 threads (fleet.runtime.transport.ZENOH_RUNTIME), this test's in-process router,
            # its blocking sender and the receiver's callbacks (which wait for the GIL) all ran
            # on those 2 threads: the router's link to the receiver stalled until Zenoh closed
            # it, and the burst was lost (CI twice: "0 of 4000 arrived"; reproduced by opening a
            # fleet session before this test). A fleet process has one session and the router
            # its own process and pools.
            for start in range(0, len(sent), 200):
                for key, payload in sent[start:start + 200]:
                    pubs[key].put(payload)
                while len(got) < min(start + 200, len(sent)):
                    item = node.get(5.0)
                    assert item is not None, f"{len(got)} of {len(sent)} arrived"
                    if item[1] != b"probe":
                        got.append(item)
            assert got == sent
        finally:
            node.close()
