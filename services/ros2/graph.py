"""rmw_zenoh's names on the bus: topic keys, graph liveliness tokens, entity gids and the attachment.

As ROS 2 Jazzy's rmw_zenoh_cpp (0.2.4 and later) spells them, read from
ros2/rmw_zenoh (docs/design.md; rmw_zenoh_cpp/src/detail/liveliness_utils.cpp:
TopicInfo, Entity, qos_to_keyexpr, mangle_name; type_support_common.cpp:
_create_type_name; attachment_helpers.cpp: AttachmentData::serialize_to_zbytes).

- A topic's key: `<domain>/<topic without its leading and trailing slash>/<pkg>::msg::dds_::<Name>_/<RIHS01 hash>`.
- A node's token: `@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>`;
  a publisher's: `@ros2_lv/<domain>/<zid>/<nid>/<eid>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>`,
  each name mangled (`/` → `%`, so the root namespace and enclave are `%`).
- An entity's gid: XXH3-128 of its token's key, the low 64 bits then the high 64, each little endian.
- The attachment of each sample: positional fields as zenoh-ext's serializer writes them, the sequence
  number (int64 LE), the source timestamp (int64 LE, ns since the epoch), then the gid as a sequence
  (its length 16 as a one-byte LEB128, then the 16 bytes). Releases up to 0.2.3 put a string key
  before each field; 0.2.4 dropped them (rmw_zenoh #601).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import xxhash

ADMIN_SPACE = "@ros2_lv"
GID_BYTES = 16


@dataclass(frozen=True)
class RosType:
    """A ROS 2 message type, `pkg/msg/Name`, and its RIHS01 type hash."""

    name: str
    hash: str

    @property
    def dds_name(self) -> str:
        """`pkg::msg::dds_::Name_`: the type's name in keys and tokens (rmw_zenoh's _create_type_name)."""
        package, kind, message = self.name.split("/")
        return f"{package}::{kind}::dds_::{message}_"


class Reliability(IntEnum):  # rmw_qos_reliability_policy_e
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):  # rmw_qos_durability_policy_e
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):  # rmw_qos_history_policy_e
    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclass(frozen=True)
class Qos:
    """The QoS a token states; the defaults are rmw_zenoh's own (qos.cpp), written as empty fields."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 42

    def keyexpr(self) -> str:
        """`reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns`, defaults empty.

        Deadline, lifespan and liveliness are rmw_zenoh's defaults (infinite, automatic), so always empty.
        """
        default = Qos()
        field = lambda value, base: "" if value == base else str(int(value))
        return (
            f"{field(self.reliability, default.reliability)}:{field(self.durability, default.durability)}:"
            f"{field(self.history, default.history)},{field(self.depth, default.depth)}:,:,:,,"
        )


# What Nav2's map_server publishes a map with, and its static layer subscribes with: a late robot gets the map.
MAP_QOS = Qos(durability=Durability.TRANSIENT_LOCAL, depth=1)


def mangle(name: str) -> str:
    """A ROS name as one key chunk: every `/` as `%`."""
    return name.replace("/", "%")


def topic_key(domain_id: int, topic: str, ros_type: RosType) -> str:
    """The key a publisher puts its samples on."""
    return f"{domain_id}/{topic.strip('/')}/{ros_type.dds_name}/{ros_type.hash}"


@dataclass(frozen=True)
class Node:
    """A ROS node as the graph sees it: its domain, session, id within the session, namespace and name."""

    domain_id: int
    zid: str
    nid: int
    name: str
    namespace: str = "/"
    enclave: str = "/"

    def token(self) -> str:
        return "/".join(self._parts(self.nid, "NN"))

    def publisher_token(self, eid: int, topic: str, ros_type: RosType, qos: Qos) -> str:
        tail = (mangle(topic), ros_type.dds_name, ros_type.hash, qos.keyexpr())
        return "/".join((*self._parts(eid, "MP"), *tail))

    def _parts(self, eid: int, kind: str) -> tuple[str, ...]:
        names = (mangle(self.enclave), mangle(self.namespace), mangle(self.name))
        return (ADMIN_SPACE, str(self.domain_id), self.zid, str(self.nid), str(eid), kind, *names)


def entity_gid(token: str) -> bytes:
    """The 16-byte gid rmw_zenoh derives from an entity's token (Entity's constructor)."""
    return xxhash.xxh3_128(token.encode()).intdigest().to_bytes(GID_BYTES, "little")  # low64 LE, then high64 LE


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment of one sample: sequence number, source timestamp, gid."""
    if len(gid) != GID_BYTES:
        raise ValueError(f"a gid has {GID_BYTES} bytes, got {len(gid)}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, GID_BYTES) + gid
