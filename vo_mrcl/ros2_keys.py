"""The names ROS 2's ``rmw_zenoh`` puts on the wire, so a ROS 2 system can talk to vo_mrcl.

rmw_zenoh (its docs/design.md) maps a topic to the Zenoh key expression
``<domain_id>/<topic>/<DDS type name>/<type hash>``, announces every node, publisher and
subscription with a liveliness token under the hermetic prefix ``@ros2_lv``, and attaches to
each sample its sequence number, source time and publisher GID. The type hash is REP-2016's
RIHS01: SHA-256 of the JSON form of the type's description (its fields and, sorted by name,
those of every type it contains), without default values, constants or comments. A type whose
hash differs from the one ROS 2 computes is on another key and never matches, so the hashes are
computed here from the same definitions the logs embed (:mod:`vo_mrcl.schemas`).
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from vo_mrcl.schemas import DEFINITIONS

ADMIN_SPACE = "@ros2_lv"
EMPTY = "%"  # what rmw_zenoh writes for an empty namespace or enclave
GID_SIZE = 16

# type_description_interfaces/msg/FieldType ids of the primitive types of a .msg file
# (``char`` is uint8 and ``byte`` an octet in ROS 2's IDL mapping).
_PRIMITIVE_IDS = {
    "int8": 2, "uint8": 3, "char": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
    "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "bool": 15, "byte": 16,
    "string": 17, "wstring": 18,
}
_NESTED_ID = 1
_BOUNDED_STRING_IDS = {"string": 21, "wstring": 22}
_ARRAY, _BOUNDED_SEQUENCE, _SEQUENCE = 48, 96, 144  # added to the element's id
_FIELD_RE = re.compile(
    r"^(?P<base>[A-Za-z0-9_/]+?)(?:<=(?P<strcap>\d+))?(?:\[(?P<bound><=)?(?P<size>\d*)\])?$")


def full_type_name(short: str) -> str:
    """``nav_msgs/Odometry`` (or ``nav_msgs/msg/Odometry``) -> ``nav_msgs/msg/Odometry``."""
    parts = short.split("/")
    return short if len(parts) == 3 else f"{parts[0]}/msg/{parts[1]}"


def short_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs/Odometry``, the key of :data:`DEFINITIONS`."""
    parts = ros_type.split("/")
    return ros_type if len(parts) == 2 else f"{parts[0]}/{parts[-1]}"


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_``, the name in the key."""
    pkg, kind, name = full_type_name(ros_type).split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def _field_type(token: str, where: str) -> dict[str, object]:
    """The FieldType of one .msg type token (``float64[36]``, ``string<=8``, ``pkg/Name[]``)."""
    match = _FIELD_RE.match(token)
    if match is None:
        raise ValueError(f"{where}: cannot read the field type {token!r}")
    base, strcap = match["base"], match["strcap"]
    nested = ""
    if base in _PRIMITIVE_IDS:
        type_id = _BOUNDED_STRING_IDS[base] if strcap else _PRIMITIVE_IDS[base]
    elif "/" in base:
        type_id, nested = _NESTED_ID, full_type_name(base)
    else:
        raise ValueError(f"{where}: type {base!r} needs its package (pkg/Name)")
    capacity = 0
    if match["size"] is not None and match.group(0).endswith("]"):
        if match["bound"]:
            type_id, capacity = type_id + _BOUNDED_SEQUENCE, int(match["size"])
        elif match["size"]:
            type_id, capacity = type_id + _ARRAY, int(match["size"])
        else:
            type_id += _SEQUENCE
    return {"type_id": type_id, "capacity": capacity,
            "string_capacity": int(strcap) if strcap else 0, "nested_type_name": nested}


def _description(short: str, definitions: Mapping[str, str]) -> dict[str, object]:
    """One IndividualTypeDescription (default values left out, as the hash wants them)."""
    name = full_type_name(short)
    fields = []
    for raw in definitions[short].splitlines():
        line = raw.split("#", 1)[0].strip()
        parts = line.split()
        if len(parts) < 2 or "=" in parts[1] or (len(parts) > 2 and parts[2].startswith("=")):
            continue  # blank, or a constant (`int32 ADD=0`): constants are not hashed
        fields.append({"name": parts[1], "type": _field_type(parts[0], name)})
    if not fields:  # rosidl gives an empty message one placeholder member
        fields.append({"name": "structure_needs_at_least_one_member",
                       "type": _field_type("uint8", name)})
    return {"type_name": name, "fields": fields}


def type_description(short: str, definitions: Mapping[str, str] = DEFINITIONS
                     ) -> dict[str, object]:
    """The TypeDescription of ``short``: its own description and those of every type it
    contains, directly or not, sorted by type name."""
    own = _description(short, definitions)
    seen: dict[str, dict[str, object]] = {}
    pending: list[dict[str, Any]] = [own]
    while pending:
        for field in pending.pop()["fields"]:
            nested = field["type"]["nested_type_name"]
            if nested and nested not in seen:
                seen[nested] = _description(short_type_name(nested), definitions)
                pending.append(seen[nested])
    return {"type_description": own,
            "referenced_type_descriptions": [seen[k] for k in sorted(seen)]}


def definitions_of_schema(ros_type: str, text: str) -> dict[str, str]:
    """The definitions (short name -> text) in an MCAP ``ros2msg`` schema: the type's own text,
    then each dependency after a ``====`` line and ``MSG: pkg/Name``. Hashing these gives the
    hash of the type as the recorder knew it, which is what its publishers used."""
    blocks = re.split(r"^=+\s*$", text, flags=re.MULTILINE)
    out = {short_type_name(ros_type): blocks[0]}
    for block in blocks[1:]:
        head, _, body = block.strip("\n").partition("\n")
        if not head.startswith("MSG:"):
            raise ValueError(f"{ros_type}: schema block without its 'MSG: pkg/Name' line")
        out[short_type_name(head[4:].strip())] = body
    return out


def type_hash(ros_type: str, definitions: Mapping[str, str] = DEFINITIONS) -> str:
    """RIHS01 hash of a message type, e.g. ``RIHS01_df66...`` for ``std_msgs/msg/String``.

    REP-2016 hashes the description serialized as JSON with ", " and ": " separators and no
    indentation, in the field order of the type_description_interfaces messages."""
    text = json.dumps(type_description(short_type_name(ros_type), definitions),
                      ensure_ascii=True, allow_nan=False, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def _strip(name: str) -> str:
    return name.strip("/")


def topic_key(topic: str, ros_type: str, domain_id: int = 0,
              definitions: Mapping[str, str] = DEFINITIONS, rihs01: str | None = None) -> str:
    """The key expression rmw_zenoh publishes ``topic`` (fully qualified) of ``ros_type`` on;
    ``rihs01`` gives the hash instead of computing it from ``definitions``."""
    return (f"{domain_id}/{_strip(topic)}/{dds_type_name(ros_type)}/"
            f"{rihs01 or type_hash(ros_type, definitions)}")


def mangle(name: str) -> str:
    """A ROS name as one key chunk: each ``/`` becomes ``%``; empty is ``%``."""
    return name.replace("/", "%") or EMPTY


@dataclass(frozen=True)
class Qos:
    """The QoS of an endpoint as its liveliness token writes it. ``None`` is the rmw default
    (reliable, volatile, keep last), written as an empty field; otherwise rmw's enum values:
    reliability 1 reliable / 2 best effort, durability 1 transient local / 2 volatile,
    history 1 keep last / 2 keep all."""

    depth: int = 10
    reliability: int | None = None
    durability: int | None = None
    history: int | None = None

    def key(self) -> str:
        """``<reliability>:<durability>:<history>,<depth>:<deadline>:<lifespan>:<liveliness>``
        with deadline, lifespan and liveliness always the defaults (vo_mrcl sets none)."""
        def opt(value: int | None) -> str:
            return "" if value is None else str(value)

        return (f"{opt(self.reliability)}:{opt(self.durability)}:{opt(self.history)},"
                f"{self.depth}:,:,:,,")


@dataclass(frozen=True)
class Node:
    """A ROS 2 node as rmw_zenoh announces it: its session, its id in the session, name."""

    session_id: str  # the Zenoh session id, hex
    name: str
    namespace: str = ""
    node_id: int = 0
    domain_id: int = 0
    enclave: str = ""

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.session_id}/{self.node_id}/{entity_id}/"
                f"{kind}/{mangle(self.enclave)}/{mangle(self.namespace)}/{self.name}")

    def token(self) -> str:
        """The node's own liveliness token (kind ``NN``; its entity id is its node id)."""
        return self._prefix(self.node_id, "NN")

    def endpoint_token(self, kind: str, entity_id: int, topic: str, ros_type: str,
                       qos: Qos, definitions: Mapping[str, str] = DEFINITIONS,
                       rihs01: str | None = None) -> str:
        """Token of a publisher (``MP``) or subscription (``MS``) of this node on ``topic``."""
        if kind not in ("MP", "MS", "SS", "SC"):
            raise ValueError(f"entity kind {kind!r}: use MP, MS, SS or SC")
        return (f"{self._prefix(entity_id, kind)}/{mangle(topic)}/{dds_type_name(ros_type)}/"
                f"{rihs01 or type_hash(ros_type, definitions)}/{qos.key()}")


_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample: the publisher's sequence number (from 1), the
    source time (ns since the UNIX epoch) and the publisher's 16-byte GID."""

    sequence_number: int
    source_stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        """8 bytes sequence, 8 bytes time (both int64 little endian), the GID length, the GID."""
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(self.gid)}")
        return _ATTACHMENT.pack(self.sequence_number, self.source_stamp_ns, GID_SIZE, self.gid)

    @staticmethod
    def decode(data: bytes) -> Attachment:
        """The attachment of a received sample; ValueError if it is not rmw_zenoh's."""
        if len(data) != _ATTACHMENT.size:
            raise ValueError(f"attachment of {len(data)} bytes; rmw_zenoh's has "
                             f"{_ATTACHMENT.size}")
        sequence, stamp, length, gid = _ATTACHMENT.unpack(data)
        if length != GID_SIZE:
            raise ValueError(f"attachment GID length {length}; rmw_zenoh's is {GID_SIZE}")
        return Attachment(sequence, stamp, gid)


def gid_of(session_id: str, entity_id: int) -> bytes:
    """A publisher GID unique to its session and entity (rmw_zenoh derives its own by hashing
    the entity; any 16 bytes that no other publisher uses will do)."""
    return hashlib.sha256(f"{session_id}/{entity_id}".encode()).digest()[:GID_SIZE]
