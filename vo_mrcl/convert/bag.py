"""Convert a ROS 1 ``.bag`` or a rosbag2 folder (sqlite3 or mcap storage) into a vo_mrcl log.

Behind ``vo-mrcl convert bag INPUT [INPUT ...] --out LOG.mcap [--map /old=/new ...]
[--scenario FILE] [--force]``. INPUT is one rosbag2 folder (the one holding ``metadata.yaml``)
or one or more ROS 1 ``.bag`` files (split bags are merged). Needs the ``rosbags`` package
(``pip install 'vo-mrcl[bag]'``).

How topics are converted (after renaming):

- Contract topics (``/<robot>/odom``, ``/<robot>/ground_truth``, ``/<robot>/led``,
  ``/<robot>/camera/image_raw[/compressed]``, ``/<robot>/camera/camera_info``, ``/tf_static``)
  of the matching type (nav_msgs/Odometry, geometry_msgs/PoseStamped,
  vo_mrcl_msgs/LedObservation, sensor_msgs/Image or CompressedImage, sensor_msgs/CameraInfo,
  tf2_msgs/TFMessage) are decoded into vo_mrcl records and written by
  ``vo_mrcl.logio.LogWriter``: ROS 2 schemas, ``log_time`` = ``header.stamp`` (contract), frame
  ids normalised to the contract's (``<robot>/odom``, ``<robot>/base_footprint``, ``world``);
  covariances of Odometry are not kept. A contract topic with another type is an error (remap
  it away with ``--map``).
- Any other topic is copied as a ROS 2 (CDR) message stamped with its bag time: a ROS 2 bag's
  messages byte for byte with the bag's own definitions; a ROS 1 bag's messages converted to the
  ROS 2 Humble type of the same name (Header.seq dropped, CameraInfo D/K/R/P -> d/k/r/p, ...).
  A ROS 1 type the ROS 2 Humble typestore does not know is skipped and listed.

The output is read back by ``vo_mrcl.logio.LogReader`` (and by rosbags, ros2 bag, Foxglove).
See docs/convert.md.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Schema

from vo_mrcl.errors import ConversionError
from vo_mrcl.logio import LogWriter, parse_topic, to_records
from vo_mrcl.records import (
    CameraInfo,
    GroundTruth,
    Image,
    LedObservation,
    Odometry,
    StaticTransform,
)
from vo_mrcl.scenario import parse_scenario
from vo_mrcl.schemas import schema_text

LED_TYPE = "vo_mrcl_msgs/msg/LedObservation"
# ROS type of each record kind on its contract topic (rosbags spells ROS 1 types the same way).
RECORD_TYPES: dict[str, type] = {
    "nav_msgs/msg/Odometry": Odometry,
    "geometry_msgs/msg/PoseStamped": GroundTruth,
    LED_TYPE: LedObservation,
    "sensor_msgs/msg/Image": Image,
    "sensor_msgs/msg/CompressedImage": Image,
    "sensor_msgs/msg/CameraInfo": CameraInfo,
    "tf2_msgs/msg/TFMessage": StaticTransform,
}


@dataclass
class BagSummary:
    """What a conversion wrote, copied and skipped, for the command's closing summary."""

    messages: Counter = field(default_factory=Counter)  # output topic -> messages written
    converted: set[str] = field(default_factory=set)  # output topics written as records
    copied: set[str] = field(default_factory=set)  # output topics copied as ROS 2 messages
    skipped: dict[str, str] = field(default_factory=dict)  # input topic -> its unknown type
    unused_maps: list[str] = field(default_factory=list)
    seconds: float = 0.0


def parse_mappings(items: Sequence[str]) -> dict[str, str]:
    """``['/old=/new', ...]`` -> {old: new}; each side a topic name starting with ``/``."""
    out: dict[str, str] = {}
    for item in items:
        old, sep, new = item.partition("=")
        if not sep or not old.startswith("/") or not new.startswith("/") or len(new) < 2:
            raise ConversionError(f"--map {item!r}: write it as /old/topic=/new/topic")
        if old in out and out[old] != new:
            raise ConversionError(f"--map {item!r}: {old} is already mapped to {out[old]}")
        out[old] = new
    return out


# --- the conversion (records from messages: vo_mrcl.logio.to_records) ---------------------


def _ros2_typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(schema_text("vo_mrcl_msgs/LedObservation"), LED_TYPE))
    return store


class _Copier:
    """Copies non-contract topics into the log as ROS 2 messages (see the module docstring)."""

    def __init__(self, log: LogWriter, reader: Any, ros2: Any) -> None:
        self.log = log
        self.reader = reader
        self.ros2 = ros2
        self.cache: dict[str, object] = {}
        self.schemas: dict[str, Schema] = {}
        self.channels: dict[str, Channel] = {}
        self.convert: dict[int, Any] = {}  # connection id -> raw bytes -> CDR bytes, or None

    def usable(self, connection: Any) -> bool:
        """Whether the connection's type can be written as a ROS 2 message."""
        if self.reader.is2:
            return connection.msgtype in self.reader.typestore.fielddefs or \
                connection.msgtype in self.ros2.fielddefs
        return connection.msgtype in self.ros2.fielddefs

    def _schema(self, msgtype: str) -> Schema:
        schema = self.schemas.get(msgtype)
        if schema is None:
            store = self.reader.typestore if (
                self.reader.is2 and msgtype in self.reader.typestore.fielddefs) else self.ros2
            text, _ = store.generate_msgdef(msgtype, ros_version=2)
            schema = Schema(id=len(self.schemas) + 1, name=msgtype, encoding="ros2msg",
                            data=text.encode("utf-8"))
            self.schemas[msgtype] = schema
        return schema

    def _converter(self, connection: Any) -> Any:
        from rosbags.convert.converter import is_same_wireformat, migrate_message

        if self.reader.is2:
            return bytes
        src, msgtype = self.reader.typestore, connection.msgtype
        if is_same_wireformat(src, self.ros2, msgtype, msgtype):
            return lambda raw: bytes(self.ros2.ros1_to_cdr(raw, msgtype))

        def migrate(raw: bytes) -> bytes:
            msg = src.deserialize_ros1(raw, msgtype)
            new = migrate_message(src, self.ros2, msgtype, msgtype, self.cache, msg)
            return bytes(self.ros2.serialize_cdr(new, msgtype))
        return migrate

    def copy(self, connection: Any, topic: str, stamp_ns: int, raw: bytes) -> None:
        conv = self.convert.get(connection.id)
        if conv is None:
            conv = self.convert[connection.id] = self._converter(connection)
        schema = self._schema(connection.msgtype)
        key = f"{topic}\0{connection.msgtype}"
        channel = self.channels.get(key)
        if channel is None:
            channel = Channel(id=len(self.channels) + 1, schema_id=schema.id, topic=topic,
                              message_encoding="cdr", metadata={})
            self.channels[key] = channel
        self.log.copy_raw(schema, channel, Message(channel_id=channel.id, sequence=0,
                                                   log_time=stamp_ns, publish_time=stamp_ns,
                                                   data=conv(raw)))


def _open_reader(inputs: Sequence[Path], ros2: Any) -> Any:
    from rosbags.highlevel import AnyReader

    paths = [Path(p) for p in inputs]
    for p in paths:
        if not p.exists():
            raise ConversionError(f"{p}: no such bag; give a ROS 1 .bag file or a rosbag2 folder")
        if p.is_file() and p.suffix != ".bag":
            raise ConversionError(f"{p}: not a .bag file; give a ROS 1 .bag or a rosbag2 folder "
                           "(the folder that holds metadata.yaml)")
    if len(paths) > 1 and any(p.is_dir() for p in paths):
        raise ConversionError("give one rosbag2 folder, or one or more ROS 1 .bag files, not a mix")
    try:
        return AnyReader(paths, default_typestore=ros2)
    except Exception as err:  # rosbags raises its own error types per format
        raise ConversionError(f"{', '.join(map(str, paths))}: cannot read the bag ({err}); give a "
                       "complete ROS 1 .bag or rosbag2 folder") from err


def _require_rosbags() -> None:
    """Fail with the install command when the optional ``rosbags`` package is missing."""
    try:
        import rosbags  # noqa: F401
    except ImportError as err:
        raise ConversionError("reading bags needs the rosbags package; install it with "
                              "pip install 'vo-mrcl[bag]'") from err


def convert_bag(inputs: Sequence[Path], out_path: Path, mapping: dict[str, str] | None = None,
                scenario_text: str | None = None, overwrite: bool = False) -> BagSummary:
    """Convert the bag(s) ``inputs`` into the vo_mrcl log ``out_path`` (written atomically)."""
    _require_rosbags()
    from rosbags.highlevel import AnyReaderError

    started = time.perf_counter()
    mapping = dict(mapping or {})
    if scenario_text is not None:
        parse_scenario(scenario_text, source="--scenario")  # refuse a broken scenario early
    ros2 = _ros2_typestore()
    summary = BagSummary()
    reader = _open_reader(inputs, ros2)
    try:
        reader.open()
    except (AnyReaderError, OSError, ValueError) as err:
        raise ConversionError(f"{', '.join(map(str, inputs))}: cannot open the bag ({err}); "
                       "check it is a complete ROS 1 bag or rosbag2 folder") from err
    try:
        in_topics = {c.topic for c in reader.connections}
        summary.unused_maps = sorted(old for old in mapping if old not in in_topics)
        plan: dict[int, tuple[str, type | None, str]] = {}  # connection -> (topic, kind, robot)
        for c in reader.connections:
            topic = mapping.get(c.topic, c.topic)
            robot, kind, ros_type = parse_topic(topic)
            if kind is not None:
                want = RECORD_TYPES.get(c.msgtype)
                compressed_ok = (c.msgtype == "sensor_msgs/msg/CompressedImage") == \
                    topic.endswith("/compressed")
                if want is not kind or (kind is Image and not compressed_ok):
                    raise ConversionError(
                        f"{c.topic}: type {c.msgtype} cannot go on contract topic {topic} "
                        f"(needs {ros_type}); remap it with --map {c.topic}=/other/name")
            plan[c.id] = (topic, kind, robot)
        with LogWriter(out_path, scenario_text=scenario_text, overwrite=overwrite) as log:
            copier = _Copier(log, reader, ros2)
            for c in reader.connections:
                topic, kind, _ = plan[c.id]
                if kind is None and not copier.usable(c):
                    summary.skipped[c.topic] = c.msgtype
            wanted = [c for c in reader.connections if c.topic not in summary.skipped]
            stream = reader.messages(connections=wanted) if wanted else iter(())
            for connection, stamp_ns, raw in stream:
                topic, kind, robot = plan[connection.id]
                if kind is None:
                    copier.copy(connection, topic, stamp_ns, raw)
                    summary.copied.add(topic)
                    summary.messages[topic] += 1
                    continue
                try:
                    msg = reader.deserialize(raw, connection.msgtype)
                    records = to_records(kind, robot, topic, msg)
                except (AnyReaderError, AttributeError, TypeError, ValueError) as err:
                    raise ConversionError(f"{connection.topic} at bag time {stamp_ns} ns: cannot "
                                   f"decode {connection.msgtype} ({err}); the message does "
                                   "not match its definition") from err
                if kind is StaticTransform:
                    if records:
                        log.write_static_transforms(
                            [r for r in records if isinstance(r, StaticTransform)])
                else:
                    for record in records:
                        log.write(record, topic=topic)
                summary.converted.add(topic)
                summary.messages[topic] += 1
    finally:
        reader.close()
    summary.seconds = time.perf_counter() - started
    return summary


def format_summary(summary: BagSummary) -> str:
    """The conversion's per-topic counts, skipped types and unused ``--map`` entries as text."""
    lines = [f"converted in {summary.seconds:.1f} s; messages per output topic:"]
    for topic, n in sorted(summary.messages.items()):
        how = "record" if topic in summary.converted else "copied"
        lines.append(f"  {topic}: {n} ({how})")
    if summary.skipped:
        lines.append("skipped (type unknown to the ROS 2 typestore):")
        lines += [f"  {t}: {ty}" for t, ty in sorted(summary.skipped.items())]
    if summary.unused_maps:
        lines.append(f"--map for topics not in the bag: {', '.join(summary.unused_maps)}")
    return "\n".join(lines)
