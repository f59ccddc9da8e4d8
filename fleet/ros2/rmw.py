"""What rmw_zenoh puts on the wire besides the CDR payload, as plain strings and bytes.

Follows ros2/rmw_zenoh (docs/design.md and rmw_zenoh_cpp/src/detail/: liveliness_utils.cpp,
attachment_helpers.cpp, qos.cpp) of the Jazzy/Kilted releases (zenoh 1.x):

- a topic's data key is ``<domain>/<topic without leading/trailing '/'>/<dds type>/<type hash>``,
  the type as ``pkg::msg::dds_::Name_``, the hash ``RIHS01_<64 hex>`` (Humble: the constant
  :data:`HUMBLE_TYPE_HASH`);
- every entity holds a liveliness token
  ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``, topic
  entities followed by ``/<topic>/<dds type>/<type hash>/<qos>``; each of enclave, namespace,
  node, topic, type, hash has its ``/`` replaced by ``%`` (so the root namespace is ``%``);
- the entity's GID is XXH3-128 of that token string, low 64 bits then high 64 bits, each
  little-endian (16 bytes);
- each sample's attachment is zenoh's ext serialisation of (int64 sequence number, int64
  source timestamp in ns, std::array<uint8, 16> source GID): 8 + 8 little-endian bytes, the
  array's length as a LEB128 varint (0x10), then the 16 bytes;
- the QoS string is ``rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:liv,lease_s,lease_ns`` with each
  number left empty when equal to rmw_zenoh's default (reliable, volatile, keep-last 42,
  infinite deadline, lifespan and lease, automatic liveliness).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from fleet.errors import DecodeError, FleetError

ADMIN_SPACE = "@ros2_lv"
#: rmw_zenoh on Humble has no type hashes and puts this string in their place.
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
GID_SIZE = 16
#: ``RMW_DURATION_INFINITE`` (rmw/types.h): seconds, nanoseconds.
DURATION_INFINITE = (9223372036, 999999999)


#: Entity codes of liveliness tokens: node, publisher, subscription, service, client.
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
ENTITY_KINDS = (NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT)


class Reliability(IntEnum):
    """rmw_qos_reliability_policy_e."""

    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2
    UNKNOWN = 3
    BEST_AVAILABLE = 4


class Durability(IntEnum):
    """rmw_qos_durability_policy_e."""

    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2
    UNKNOWN = 3
    BEST_AVAILABLE = 4


class History(IntEnum):
    """rmw_qos_history_policy_e."""

    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2
    UNKNOWN = 3


class Liveliness(IntEnum):
    """rmw_qos_liveliness_policy_e (2, manual by node, is deprecated and unused)."""

    SYSTEM_DEFAULT = 0
    AUTOMATIC = 1
    MANUAL_BY_TOPIC = 3
    UNKNOWN = 4
    BEST_AVAILABLE = 5


@dataclass(frozen=True)
class Qos:
    """A ROS 2 QoS profile as rmw_zenoh sees it; durations as (seconds, nanoseconds)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: Liveliness = Liveliness.AUTOMATIC
    liveliness_lease: tuple[int, int] = DURATION_INFINITE


#: rmw_zenoh's defaults (qos.cpp), against which the QoS string leaves fields empty.
RMW_ZENOH_DEFAULT_QOS = Qos()
#: rclcpp's SystemDefaultsQoS-like reliable profile with depth 10 (``QoS(10)``), e.g. cmd_vel.
RELIABLE_10 = Qos(depth=10)
#: ``rclcpp::SensorDataQoS()``: best effort, keep last 5 (TurtleBot3's scan uses it).
SENSOR_DATA = Qos(reliability=Reliability.BEST_EFFORT, depth=5)
#: A latched map (``/map`` from map_server): reliable, transient local, keep last 1.
LATCHED = Qos(durability=Durability.TRANSIENT_LOCAL, depth=1)


def qos_to_keyexpr(qos: Qos) -> str:
    """The QoS chunk of a liveliness token (liveliness_utils.cpp ``qos_to_keyexpr``)."""
    d = RMW_ZENOH_DEFAULT_QOS

    def part(value: int, default: int) -> str:
        return "" if value == default else str(int(value))

    return ":".join([
        part(qos.reliability, d.reliability),
        part(qos.durability, d.durability),
        part(qos.history, d.history) + "," + part(qos.depth, d.depth),
        part(qos.deadline[0], d.deadline[0]) + "," + part(qos.deadline[1], d.deadline[1]),
        part(qos.lifespan[0], d.lifespan[0]) + "," + part(qos.lifespan[1], d.lifespan[1]),
        part(qos.liveliness, d.liveliness) + "," + part(qos.liveliness_lease[0], d.liveliness_lease[0]) + ","
        + part(qos.liveliness_lease[1], d.liveliness_lease[1]),
    ])


def keyexpr_to_qos(text: str) -> Qos:
    """The inverse of :func:`qos_to_keyexpr`; raises FleetError on a malformed string."""
    d = RMW_ZENOH_DEFAULT_QOS
    parts = text.split(":")
    subs = [p.split(",") for p in parts]
    if len(parts) != 6 or [len(s) for s in subs] != [1, 1, 2, 2, 2, 3]:
        raise FleetError(f"malformed rmw_zenoh QoS string {text!r}", field="qos")

    def num(s: str, default: int) -> int:
        if s == "":
            return int(default)
        if not s.isdigit():
            raise FleetError(f"non-numeric part {s!r} in QoS string {text!r}", field="qos")
        return int(s)

    try:
        return Qos(
            reliability=Reliability(num(subs[0][0], d.reliability)),
            durability=Durability(num(subs[1][0], d.durability)),
            history=History(num(subs[2][0], d.history)),
            depth=num(subs[2][1], d.depth),
            deadline=(num(subs[3][0], d.deadline[0]), num(subs[3][1], d.deadline[1])),
            lifespan=(num(subs[4][0], d.lifespan[0]), num(subs[4][1], d.lifespan[1])),
            liveliness=Liveliness(num(subs[5][0], d.liveliness)),
            liveliness_lease=(num(subs[5][1], d.liveliness_lease[0]), num(subs[5][2], d.liveliness_lease[1])),
        )
    except ValueError as exc:
        raise FleetError(f"unknown policy in QoS string {text!r}: {exc}", field="qos") from None


def mangle(name: str) -> str:
    """A name as one key chunk: ``/`` becomes ``%`` (liveliness_utils.cpp ``mangle_name``)."""
    return name.replace("/", "%")


def demangle(chunk: str) -> str:
    """The inverse of :func:`mangle`."""
    return chunk.replace("%", "/")


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/LaserScan`` -> ``sensor_msgs::msg::dds_::LaserScan_`` (the name
    rosidl's typesupport gives rmw_zenoh, which it puts in keys and tokens)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise FleetError(f"not a ROS 2 type name (pkg/msg/Name): {ros_type!r}", field="type")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str:
    """The inverse of :func:`dds_type_name`."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        raise FleetError(f"not a DDS type name (pkg::msg::dds_::Name_): {dds_name!r}", field="type")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def fully_qualified(namespace: str, name: str) -> str:
    """ROS name resolution for plain relative or absolute names: ``("/robot_1", "scan")``
    -> ``/robot_1/scan``; an absolute ``name`` ignores the namespace. No ``~`` or remapping."""
    if name.startswith("/"):
        out = name
    else:
        ns = normalise_namespace(namespace)
        out = (ns.rstrip("/") + "/" + name) if ns != "/" else "/" + name
    if "//" in out or out.endswith("/") or not all(c.isalnum() or c in "_/" for c in out):
        raise FleetError(f"not a valid ROS 2 topic name: {out!r}", field="topic")
    return out


def normalise_namespace(namespace: str) -> str:
    """``robot_1`` or ``/robot_1/`` -> ``/robot_1``; empty -> ``/``."""
    ns = "/" + namespace.strip("/")
    if "//" in ns or not all(c.isalnum() or c in "_/" for c in ns):
        raise FleetError(f"not a valid ROS 2 namespace: {namespace!r}", field="namespace")
    return ns


def topic_keyexpr(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The data key of a topic (liveliness_utils.cpp ``TopicInfo``); ``topic`` fully qualified."""
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


@dataclass(frozen=True)
class NodeInfo:
    """A ROS node as rmw_zenoh announces it. ``zid``: the Zenoh session id as zenoh prints
    it; ``node_id``: the context's entity counter value given to the node."""

    domain_id: int
    zid: str
    node_id: int
    namespace: str
    name: str
    enclave: str = "/"


def node_token(node: NodeInfo) -> str:
    """The liveliness token of a node (kind NN, its own id twice)."""
    return "/".join([ADMIN_SPACE, str(node.domain_id), node.zid, str(node.node_id), str(node.node_id), "NN",
                     mangle(node.enclave), mangle(normalise_namespace(node.namespace)), mangle(node.name)])


def entity_token(node: NodeInfo, entity_id: int, kind: str, topic: str, ros_type: str, type_hash: str,
                 qos: Qos) -> str:
    """The liveliness token of a publisher (MP), subscription (MS), service (SS) or client
    (SC) of ``node``; ``topic`` fully qualified."""
    if kind not in ENTITY_KINDS or kind == "NN":
        raise FleetError(f"not a topic entity kind: {kind!r}", field="kind")
    return "/".join([ADMIN_SPACE, str(node.domain_id), node.zid, str(node.node_id), str(entity_id), kind,
                     mangle(node.enclave), mangle(normalise_namespace(node.namespace)), mangle(node.name),
                     mangle(topic), mangle(dds_type_name(ros_type)), mangle(type_hash), qos_to_keyexpr(qos)])


@dataclass(frozen=True)
class Token:
    """A parsed liveliness token."""

    domain_id: int
    zid: str
    node_id: int
    entity_id: int
    kind: str
    enclave: str
    namespace: str
    node_name: str
    topic: str = ""
    ros_type: str = ""
    type_hash: str = ""
    qos: Qos | None = None


def parse_token(token: str) -> Token:
    """Parse a liveliness token; raises FleetError naming what is wrong."""
    parts = token.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or any(p == "" for p in parts):
        raise FleetError(f"not an rmw_zenoh liveliness token: {token!r}", field="token")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise FleetError(f"unknown entity kind {kind!r} in {token!r}", field="token")
    if not (parts[1].isdigit() and parts[3].isdigit() and parts[4].isdigit()):
        raise FleetError(f"non-numeric domain or id in {token!r}", field="token")
    base: dict[str, Any] = {"domain_id": int(parts[1]), "zid": parts[2], "node_id": int(parts[3]),
                            "entity_id": int(parts[4]), "kind": kind, "enclave": demangle(parts[6]),
                            "namespace": demangle(parts[7]), "node_name": demangle(parts[8])}
    if kind == "NN":
        if len(parts) != 9:
            raise FleetError(f"node token with topic parts: {token!r}", field="token")
        return Token(**base)
    if len(parts) != 13:
        raise FleetError(f"topic entity token needs 13 parts, has {len(parts)}: {token!r}", field="token")
    return Token(**base, topic=demangle(parts[9]), ros_type=ros_type_name(demangle(parts[10])),
                 type_hash=demangle(parts[11]), qos=keyexpr_to_qos(parts[12]))


def gid_of(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from an entity's liveliness token."""
    import xxhash  # the [ros2] extra

    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


@dataclass(frozen=True)
class Attachment:
    """The per-sample attachment: sequence number (from 1), source timestamp (ns since the
    epoch), source GID (16 bytes)."""

    sequence_number: int
    source_timestamp_ns: int
    source_gid: bytes

    def encode(self) -> bytes:
        if len(self.source_gid) != GID_SIZE:
            raise FleetError(f"a GID has {GID_SIZE} bytes, not {len(self.source_gid)}", field="source_gid")
        return struct.pack("<qqB", self.sequence_number, self.source_timestamp_ns, GID_SIZE) + bytes(self.source_gid)

    @classmethod
    def decode(cls, payload: bytes) -> Attachment:
        if len(payload) != 33 or payload[16] != GID_SIZE:
            raise DecodeError(f"an rmw_zenoh attachment has 33 bytes with 0x10 at 16; got {len(payload)} bytes",
                              field="attachment")
        seq, stamp, _n = struct.unpack_from("<qqB", payload)
        return cls(seq, stamp, bytes(payload[17:33]))
