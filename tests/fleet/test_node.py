"""fleet.runtime.node over a loopback router: what a node's inbox hears."""

from __future__ import annotations

import logging
import threading

import pytest

from fleet.runtime.node import Node
from fleet.runtime.loopback import loopback_router, loopback_session, unique_namespace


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
