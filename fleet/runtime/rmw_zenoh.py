"""A ROS 2 node as rmw_zenoh makes one, over a plain Zenoh session: no ROS installed.

:class:`RosNode` declares the node's liveliness token, and one per publisher and
subscription, so that ``ros2 node list`` and ``ros2 topic list`` on the ROS side see it;
publishes CDR payloads with rmw_zenoh's attachment (sequence number, source timestamp,
GID); and hands subscribers the decoded message and the attachment. The strings and bytes
come from :mod:`fleet.ros2.rmw`, the CDR from :mod:`fleet.ros2.types`.

A transient-local publisher is, as in rmw_zenoh, a zenoh-ext advanced publisher with a cache
of ``depth`` samples and publisher detection; subscriptions here are volatile only.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from fleet.errors import DecodeError
from fleet.ros2 import rmw
from fleet.ros2 import types as T


def enable_timestamping(conf: zenoh.Config) -> zenoh.Config:
    """Turn on timestamping in a session config, as rmw_zenoh's default session config does:
    zenoh-ext's publication cache (transient local) needs it."""
    conf.insert_json5("timestamping/enabled", "true")
    return conf


def type_hash_for(ros_type: str, distro: str) -> str:
    """The hash rmw_zenoh of ``distro`` puts in keys: RIHS01 from Jazzy on, a constant on Humble."""
    return rmw.HUMBLE_TYPE_HASH if distro == "humble" else T.type_hash(ros_type)


class RosPublisher:
    """One publisher: CDR-encodes, attaches, puts on the topic's key."""

    def __init__(self, node: RosNode, topic: str, ros_type: str, qos: rmw.Qos, entity_id: int) -> None:
        self.topic = topic
        self.ros_type = ros_type
        h = type_hash_for(ros_type, node.distro)
        self.key = rmw.topic_keyexpr(node.info.domain_id, topic, ros_type, h)
        self.token = rmw.entity_token(node.info, entity_id, rmw.PUBLISHER, topic, ros_type, h, qos)
        self.gid = rmw.gid_of(self.token)
        self._seq = 0
        self._lock = threading.Lock()
        self._clock = node.clock
        if qos.durability == rmw.Durability.TRANSIENT_LOCAL:
            # As rmw_zenoh does: an advanced publisher with a cache of ``depth`` samples,
            # detectable through liveliness, so late transient-local subscribers get history.
            # The cache needs the session's timestamping on (see :func:`enable_timestamping`).
            import zenoh.ext

            self._pub = zenoh.ext.declare_advanced_publisher(
                node.session, self.key, cache=zenoh.ext.CacheConfig(max(1, qos.depth)), publisher_detection=True)
        else:
            self._pub = node.session.declare_publisher(self.key)
        self._live = node.session.liveliness().declare_token(self.token)

    def put(self, msg: Any) -> None:
        payload = T.serialize(msg, self.ros_type)
        with self._lock:
            self._seq += 1
            att = rmw.Attachment(self._seq, int(self._clock() * 1e9), self.gid).encode()
        self._pub.put(payload, attachment=att)

    def close(self) -> None:
        for thing in (self._live, self._pub):
            try:
                thing.undeclare()
            except Exception:  # noqa: BLE001, S110  # already gone with its session
                pass


@dataclass
class Received:
    """A sample as a subscriber gets it: the message, its attachment (None if absent or
    malformed) and the raw CDR bytes."""

    msg: Any
    attachment: rmw.Attachment | None
    raw: bytes


class RosNode:
    """A ROS node ``namespace``/``name`` on ``session`` in ``domain_id``.

    ``clock`` gives the source timestamps of attachments (s since the epoch). Subscriber
    callbacks run on Zenoh's threads; an undecodable sample is counted in ``undecodable``
    and dropped.
    """

    def __init__(self, session: zenoh.Session, domain_id: int, namespace: str, name: str, *, distro: str = "jazzy",
                 log: logging.Logger | None = None, clock: Callable[[], float] = time.time) -> None:
        self.session = session
        self.distro = distro
        self.clock = clock
        self.log = log or logging.getLogger("rmw_zenoh")
        # rmw_zenoh numbers a context's nodes and entities from one counter; the node takes 0.
        self.info = rmw.NodeInfo(domain_id=domain_id, zid=str(session.info.zid()), node_id=0,
                                 namespace=rmw.normalise_namespace(namespace), name=name)
        self._next_id = 1
        self.undecodable = 0
        self.tokens: list[str] = [rmw.node_token(self.info)]
        self._declared: list[Any] = [session.liveliness().declare_token(self.tokens[0])]
        self._publishers: list[RosPublisher] = []

    def resolve(self, topic: str) -> str:
        return rmw.fully_qualified(self.info.namespace, topic)

    def publisher(self, topic: str, ros_type: str, qos: rmw.Qos = rmw.RELIABLE_10) -> RosPublisher:
        pub = RosPublisher(self, self.resolve(topic), ros_type, qos, self._take_id())
        self.tokens.append(pub.token)
        self._publishers.append(pub)
        return pub

    def subscribe(self, topic: str, ros_type: str, on_message: Callable[[Received], None],
                  qos: rmw.Qos = rmw.RELIABLE_10) -> str:
        """Subscribe to ``topic``; returns the key expression listened on."""
        name = self.resolve(topic)
        h = type_hash_for(ros_type, self.distro)
        key = rmw.topic_keyexpr(self.info.domain_id, name, ros_type, h)
        token = rmw.entity_token(self.info, self._take_id(), rmw.SUBSCRIPTION, name, ros_type, h, qos)

        def on_sample(sample: zenoh.Sample) -> None:
            raw = sample.payload.to_bytes()
            try:
                msg = T.deserialize(raw, ros_type)
            except DecodeError as exc:
                self.undecodable += 1
                self.log.debug("dropped a sample on %s: %s", key, exc.reason)
                return
            att = None
            if sample.attachment is not None:
                try:
                    att = rmw.Attachment.decode(sample.attachment.to_bytes())
                except DecodeError:
                    att = None
            on_message(Received(msg, att, raw))

        self._declared.append(self.session.declare_subscriber(key, on_sample))
        self._declared.append(self.session.liveliness().declare_token(token))
        self.tokens.append(token)
        return key

    def _take_id(self) -> int:
        i = self._next_id
        self._next_id += 1
        return i

    def close(self) -> None:
        for pub in self._publishers:
            pub.close()
        for thing in reversed(self._declared):
            try:
                thing.undeclare()
            except Exception:  # noqa: BLE001, S110  # already gone with its session
                pass
        self._declared.clear()
