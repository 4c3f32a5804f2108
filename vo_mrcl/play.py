"""``vo-mrcl play``: a log's robot topics published onto Zenoh in real time, like ``ros2 bag
play`` on an ``rmw_zenoh`` system, so that ``vo-mrcl live`` (or any ROS 2 node) can be driven
from any recording.

Payloads go out as the log holds them (CDR); each topic's key carries the type hash of the
log's own embedded definition, which is what the recording robot's publishers used. Messages
are paced by log time divided by ``rate``; the log is streamed, never held whole.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Schema

from vo_mrcl.errors import LogError
from vo_mrcl.logio import TF_STATIC, LogReader, parse_topic
from vo_mrcl.ros2_keys import Qos, definitions_of_schema, full_type_name, type_hash
from vo_mrcl.ros2_zenoh import RosNode, RosPublisher, open_node

LINGER_S = 0.5
STATIC_QOS = Qos(1, durability=1)  # transient local, depth 1: how tf2 publishes /tf_static
Warn = Callable[[str], None]


@dataclass
class PlayStats:
    """What was published: messages per topic, and how far behind schedule the worst one was."""

    published: dict[str, int] = field(default_factory=dict)
    max_lateness_s: float = 0.0
    duration_s: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.published.values())


def robot_topics(reader: LogReader, robots: Iterable[str] | None) -> list[str]:
    """The log's contract topics of ``robots`` (all robots if None), and /tf_static."""
    wanted = set(robots) if robots is not None else None
    topics = []
    for info in reader.topics():
        if info.topic == TF_STATIC or (info.robot and (wanted is None or info.robot in wanted)):
            topics.append(info.topic)
    missing = (wanted or set()) - {parse_topic(t)[0] for t in topics}
    if missing:
        raise LogError(f"{reader.path}: no topics of robot(s) {', '.join(sorted(missing))}; "
                       f"the log has {', '.join(reader.robots()) or 'none'}")
    return topics


def _schema_hash(schema: Schema | None, warn: Warn) -> str | None:
    """The RIHS01 hash of a log's embedded definition; None (our own definition's hash is used)
    when the log has none or it cannot be read."""
    if schema is None or schema.encoding != "ros2msg":
        return None
    try:
        text = schema.data.decode("utf-8")
        return type_hash(schema.name, definitions_of_schema(schema.name, text))
    except (ValueError, KeyError, UnicodeDecodeError) as err:
        warn(f"{schema.name}: cannot hash the log's definition ({err}); publishing with "
             "vo_mrcl's own definition's hash")
        return None


class _Publishers:
    """One ROS 2 publisher per topic of the log, made on first use."""

    def __init__(self, node: RosNode, warn: Warn) -> None:
        self.node, self.warn = node, warn
        self.by_channel: dict[int, RosPublisher] = {}

    def of(self, schema: Schema | None, channel: Channel) -> RosPublisher:
        pub = self.by_channel.get(channel.id)
        if pub is None:
            ros_type = full_type_name(schema.name if schema else parse_topic(channel.topic)[2])
            qos = STATIC_QOS if channel.topic == TF_STATIC else Qos()
            pub = self.node.publisher(channel.topic, ros_type, qos,
                                      rihs01=_schema_hash(schema, self.warn))
            self.by_channel[channel.id] = pub
        return pub


def wait_for_subscribers(publishers: list[RosPublisher], timeout_s: float) -> bool:
    """Wait until every publisher has a subscriber (or ``timeout_s``); True if they all do."""
    deadline = time.monotonic() + timeout_s
    while not all(p.has_subscribers() for p in publishers):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def play(log: Path, node: RosNode, *, rate: float = 1.0, robots: Iterable[str] | None = None,
         wait_s: float = 0.0, stop: threading.Event | None = None,
         warn: Warn = lambda text: None) -> PlayStats:
    """Publish ``log``'s robot topics in log-time order at ``rate`` x real time. With
    ``wait_s`` > 0, first wait up to that long for each robot's odometry to have a subscriber
    (a live estimator started at the same moment would otherwise miss the start)."""
    if rate <= 0:
        raise LogError(f"--rate {rate}: must be > 0 (1 = real time)")
    stop = stop or threading.Event()
    stats = PlayStats()
    with LogReader(log) as reader:
        topics = robot_topics(reader, robots)
        publishers = _Publishers(node, warn)
        if wait_s > 0:
            _declare_all(reader, topics, publishers)
            odometry = [p for p in publishers.by_channel.values() if p.topic.endswith("/odom")]
            if not wait_for_subscribers(odometry, wait_s):
                warn(f"no subscriber for some robots' odometry after {wait_s:g} s; "
                     "playing anyway")
        start_wall = time.monotonic()
        first_log_ns: int | None = None
        for schema, channel, message in reader.raw_messages(topics):
            if stop.is_set():
                break
            first_log_ns = message.log_time if first_log_ns is None else first_log_ns
            due = start_wall + (message.log_time - first_log_ns) / 1e9 / rate
            lateness = time.monotonic() - due
            if lateness < 0:
                stop.wait(-lateness)
            stats.max_lateness_s = max(stats.max_lateness_s, lateness)
            publishers.of(schema, channel).put(message.data)
            stats.published[channel.topic] = stats.published.get(channel.topic, 0) + 1
        warnings = list(reader.warnings)
    for text in warnings:
        warn(text)
    stats.duration_s = time.monotonic() - start_wall
    return stats


def _declare_all(reader: LogReader, topics: list[str], publishers: _Publishers) -> None:
    """Declare the publishers of ``topics`` before the first message (so subscribers can be
    waited for), from the log's summary of schemas and channels."""
    summary = reader._summary  # the parsed summary: its channels and schemas
    if summary is None:
        return
    for channel in summary.channels.values():
        if channel.topic in topics:
            publishers.of(summary.schemas.get(channel.schema_id), channel)


def play_log(log: Path, connect: list[str], listen: list[str], config_file: Path | None, *,
             rate: float = 1.0, robots: Iterable[str] | None = None, wait_s: float = 0.0,
             domain_id: int = 0, stop: threading.Event | None = None,
             warn: Warn = lambda text: None) -> PlayStats:
    """:func:`play` on a session of its own (node ``vo_mrcl_play``), closed at the end."""
    node = open_node("vo_mrcl_play", connect, listen, config_file, domain_id, warn)
    try:
        stats = play(log, node, rate=rate, robots=robots, wait_s=wait_s, stop=stop, warn=warn)
        time.sleep(LINGER_S)  # closing at once can lose the last samples still in flight
        return stats
    finally:
        node.close()
