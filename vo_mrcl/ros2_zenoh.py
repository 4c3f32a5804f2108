"""Live I/O over Zenoh, as ROS 2's ``rmw_zenoh`` does it: sessions, and ROS 2 endpoints.

A :class:`RosNode` is a Zenoh session dressed as a ROS 2 node: its publishers put CDR payloads
on rmw_zenoh's key expressions with rmw_zenoh's attachment, and every node, publisher and
subscription holds a liveliness token, so ``ros2 topic list`` on an ``rmw_zenoh_cpp`` system
sees them and its nodes exchange messages with them. :mod:`vo_mrcl.play` and
:mod:`vo_mrcl.live` are built on it.

Security: a session listens on loopback only, with multicast scouting off, unless the caller
passes other endpoints or a Zenoh configuration file (TLS, authentication, access control).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from vo_mrcl.errors import VoMrclError
from vo_mrcl.ros2_keys import Attachment, Node, Qos, gid_of, topic_key

LOOPBACK_PORT = 7447  # where `live` listens and `play` connects by default (rmw_zenoh's port)
DEFAULT_LIVE_LISTEN = (f"tcp/127.0.0.1:{LOOPBACK_PORT}",)
DEFAULT_PLAY_CONNECT = (f"tcp/127.0.0.1:{LOOPBACK_PORT}",)
_SECURE_PROTOCOLS = ("tls/", "quic/", "unixsock-stream/")
DEFAULT_QOS = Qos()  # reliable, volatile, keep last 10: what ROS 2 nodes use by default


class LiveError(VoMrclError):
    """A Zenoh session cannot be opened or configured (endpoint, config file)."""


def _is_loopback(endpoint: str) -> bool:
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


def session_config(connect: list[str], listen: list[str], config_file: Path | None
                   ) -> tuple[zenoh.Config, list[str]]:
    """A peer's Zenoh configuration and the warnings it deserves.

    ``config_file`` (JSON5, Zenoh's format) is read first; ``connect``/``listen`` endpoints
    replace its endpoints when given. Without a file the session listens only where told (not
    on every interface, as Zenoh would) and multicast scouting is off: a fleet's robots should
    not find an estimator by accident, nor it them."""
    try:
        config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except (zenoh.ZError, OSError, ValueError) as err:
        raise LiveError(f"{config_file}: not a Zenoh configuration ({err}); see Zenoh's "
                        "DEFAULT_CONFIG.json5 for the format") from err
    try:
        if config_file is None:  # Zenoh's own default would listen on every interface
            config.insert_json5("mode", json.dumps("peer"))
            config.insert_json5("scouting/multicast/enabled", "false")
        if connect or config_file is None:
            config.insert_json5("connect/endpoints", json.dumps(connect))
        if listen or config_file is None:
            config.insert_json5("listen/endpoints", json.dumps(listen))
    except (zenoh.ZError, ValueError) as err:
        raise LiveError(f"Zenoh endpoints {connect + listen}: {err}; write them as "
                        "tcp/HOST:PORT or tls/HOST:PORT") from err
    warnings = [
        f"listening on {e} without TLS: anyone who can reach it can publish odometry and LED "
        "observations; use --zenoh-config with TLS and authentication on a shared network"
        for e in listen if not _is_loopback(e) and not e.startswith(_SECURE_PROTOCOLS)]
    return config, warnings


def open_session(config: zenoh.Config, what: str) -> zenoh.Session:
    """Open a Zenoh session; a busy port or bad endpoint is a :class:`LiveError`."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        raise LiveError(f"{what}: cannot open the Zenoh session ({err}); check that the "
                        "--listen port is free and the --connect endpoint is right") from err


@dataclass
class RosPublisher:
    """One ROS 2 publisher: a Zenoh publisher on the topic's key, its liveliness token, its
    sequence number and GID for the attachment."""

    topic: str
    ros_type: str
    key: str
    publisher: zenoh.Publisher
    token: zenoh.LivelinessToken
    gid: bytes
    sequence: int = 0

    def put(self, payload: bytes) -> None:
        """Publish one CDR payload (with its 4-byte encapsulation header)."""
        self.sequence += 1
        attachment = Attachment(self.sequence, time.time_ns(), self.gid).encode()
        self.publisher.put(payload, attachment=attachment)

    def has_subscribers(self) -> bool:
        # zenoh's stub says matching_status is a bool; it is a MatchingStatus.
        return bool(self.publisher.matching_status.matching)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Received:
    """One sample as a subscription got it: its topic, payload, rmw_zenoh attachment (None if
    the publisher sent none or another kind) and local arrival time."""

    topic: str
    key: str
    payload: bytes
    attachment: Attachment | None
    arrival_ns: int


OnSample = Callable[[Received], None]
OnForeign = Callable[[str, str], None]  # (topic, key) of a sample of another type or hash


@dataclass
class RosNode:
    """A Zenoh session announced as a ROS 2 node (``@ros2_lv/...`` tokens)."""

    session: zenoh.Session
    name: str
    domain_id: int = 0
    node: Node = field(init=False)
    _next_entity: int = 0
    _keep: list[object] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.node = Node(str(self.session.zid()), self.name, domain_id=self.domain_id)
        self._keep.append(self.session.liveliness().declare_token(self.node.token()))

    def _entity_id(self) -> int:
        self._next_entity += 1
        return self._next_entity

    def publisher(self, topic: str, ros_type: str, qos: Qos = DEFAULT_QOS,
                  rihs01: str | None = None) -> RosPublisher:
        """A publisher of ``ros_type`` on ``topic``; ``rihs01`` overrides the type hash (a log's
        own schema may hash differently from ours)."""
        key = topic_key(topic, ros_type, self.domain_id, rihs01=rihs01)
        entity = self._entity_id()
        token = self.session.liveliness().declare_token(
            self.node.endpoint_token("MP", entity, topic, ros_type, qos, rihs01=rihs01))
        return RosPublisher(topic, ros_type, key, self.session.declare_publisher(key), token,
                            gid_of(self.node.session_id, entity))

    def subscribe(self, topic: str, ros_type: str, on_sample: OnSample,
                  on_foreign: OnForeign | None = None, qos: Qos = DEFAULT_QOS) -> None:
        """Deliver every sample of ``ros_type`` on ``topic`` to ``on_sample`` (on a Zenoh
        thread). Samples on the topic with another type name or hash go to ``on_foreign``: a
        publisher whose message definition differs from ours."""
        key = topic_key(topic, ros_type, self.domain_id)
        pattern = key.rsplit("/", 2)[0] + "/*/*"

        def deliver(sample: zenoh.Sample) -> None:
            got = str(sample.key_expr)
            if got != key:
                if on_foreign is not None:
                    on_foreign(topic, got)
                return
            on_sample(Received(topic, got, sample.payload.to_bytes(),
                               _attachment_of(sample), time.time_ns()))

        self._keep.append(self.session.declare_subscriber(pattern, deliver))
        self._keep.append(self.session.liveliness().declare_token(
            self.node.endpoint_token("MS", self._entity_id(), topic, ros_type, qos)))

    def close(self) -> None:
        """Withdraw every token and entity, then close the session."""
        for item in reversed(self._keep):
            item.undeclare()  # type: ignore[attr-defined]
        self._keep.clear()
        self.session.close()


def _attachment_of(sample: zenoh.Sample) -> Attachment | None:
    if sample.attachment is None:
        return None
    try:
        return Attachment.decode(sample.attachment.to_bytes())
    except ValueError:
        return None


def open_node(name: str, connect: list[str], listen: list[str], config_file: Path | None,
              domain_id: int = 0, warn: Callable[[str], None] = lambda text: None) -> RosNode:
    """A session from :func:`session_config`, announced as ROS 2 node ``name``."""
    config, warnings = session_config(connect, listen, config_file)
    for text in warnings:
        warn(text)
    return RosNode(open_session(config, name), name, domain_id)
