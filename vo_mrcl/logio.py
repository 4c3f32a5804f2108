"""Streaming reader and atomic writer of vo_mrcl logs (MCAP, ROS 2 ``cdr`` messages).

The reader yields typed :mod:`vo_mrcl.records` in log-time order across topics, one chunk at a
time (the MCAP chunk index drives a merge, so memory holds only the chunks that overlap in time).
The writer takes the same records and writes the contract's topics and schemas; the file appears
under its final name only when it is complete.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, cast

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.writer import CompressionType
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer
from zstandard import ZstdError

from vo_mrcl.cdr import (
    FAST_DECODERS,
    decode_pose_columns,
    encode_led,
    encode_odometry,
    encode_pose_stamped,
    same_fields,
)
from vo_mrcl.errors import LogError, LogWriteError
from vo_mrcl.geometry import quat_to_yaw, yaw_to_quat
from vo_mrcl.records import (
    CameraInfo,
    GroundTruth,
    Image,
    LedObservation,
    Odometry,
    Record,
    StaticTransform,
)
from vo_mrcl.schemas import ros2_name, schema_text

SCENARIO_ATTACHMENT = "scenario.toml"
# What a damaged file makes the mcap library and its decompressors raise: lengths, CRCs and
# compressed frames all come from the bytes, and zstd/lz4 have their own error types. Only the
# library's parsing runs inside these handlers.
_DAMAGE = (McapError, struct.error, ValueError, EOFError, MemoryError, OverflowError,
           UnicodeDecodeError, KeyError, IndexError, RuntimeError, ZstdError)
MCAP_MAGIC = b"\x89MCAP0\r\n"

# Topic suffix after /<robot>/ -> (record type, ROS 2 type). Longest suffixes first.
TOPIC_KINDS: dict[str, tuple[type, str]] = {
    "camera/image_raw/compressed": (Image, "sensor_msgs/CompressedImage"),
    "camera/image_raw": (Image, "sensor_msgs/Image"),
    "camera/camera_info": (CameraInfo, "sensor_msgs/CameraInfo"),
    "ground_truth": (GroundTruth, "geometry_msgs/PoseStamped"),
    "odom": (Odometry, "nav_msgs/Odometry"),
    "led": (LedObservation, "vo_mrcl_msgs/LedObservation"),
}
TF_STATIC = "/tf_static"


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    robot: str  # '' for /tf_static and unknown topics
    kind: type | None  # record type, None for topics vo_mrcl does not read
    schema_name: str
    message_count: int


def parse_topic(topic: str) -> tuple[str, type | None, str]:
    """(robot, record type, expected ROS 2 type) of a contract topic; (``''``, None, '') if not."""
    if topic == TF_STATIC:
        return "", StaticTransform, "tf2_msgs/TFMessage"
    if topic.startswith("/"):
        for suffix, (kind, ros_type) in TOPIC_KINDS.items():
            tail = "/" + suffix
            if topic.endswith(tail) and len(topic) > len(tail) + 1:
                robot = topic[1 : -len(tail)]
                if "/" not in robot:
                    return robot, kind, ros_type
    return "", None, ""


def topic_for(record: Record) -> str:
    """The contract topic of a record."""
    if isinstance(record, StaticTransform):
        return TF_STATIC
    if isinstance(record, Image):
        return f"/{record.robot}/camera/image_raw" + ("/compressed" if record.compressed else "")
    suffix = {Odometry: "odom", LedObservation: "led", GroundTruth: "ground_truth",
              CameraInfo: "camera/camera_info"}[type(record)]
    return f"/{record.robot}/{suffix}"


# --- reading -----------------------------------------------------------------------------------

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OP_MESSAGE = 0x05
_MESSAGE_RECORD = struct.Struct("<BQHIQQ")  # both heads of a message record


def _chunk_data(chunk: Chunk) -> bytes:
    """The uncompressed, CRC-checked records of one chunk."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError("chunk CRC mismatch")
    return data


@dataclass
class PoseRows:
    """The messages of the columnar channels of one chunk, in record order: ``channel_ids``,
    ``log_times`` (N,), and where their data lie in ``data`` (``starts``, ``lengths`` (N,))."""

    data: bytes
    channel_ids: np.ndarray
    log_times: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray


def _parse_chunk(chunk: Chunk, columnar: frozenset[int] = frozenset()
                 ) -> tuple[list[Message], PoseRows]:
    """The Message records of one chunk, CRC-checked, but those of the ``columnar`` channels,
    which are only located (:class:`PoseRows`). One struct unpack per message: mcap's own chunk
    reader reads every field through a stream object, several times slower."""
    data = _chunk_data(chunk)
    messages: list[Message] = []
    located: list[tuple[int, int, int, int]] = []  # channel, log time, start, length
    pos, end = 0, len(data)
    whole = end - _MESSAGE_RECORD.size  # up to here both heads of a message fit in the chunk
    while pos < end:
        if pos <= whole:
            opcode, length, channel_id, sequence, log_time, publish_time = \
                _MESSAGE_RECORD.unpack_from(data, pos)
        else:
            opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        pos += _RECORD_HEAD.size
        if length > end - pos:
            raise McapError("a record runs past the end of its chunk")
        if opcode == _OP_MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise McapError("a message record is shorter than its header")
            if channel_id in columnar:
                located.append((channel_id, log_time, pos + _MESSAGE_HEAD.size,
                                length - _MESSAGE_HEAD.size))
            else:
                messages.append(Message(channel_id=channel_id, sequence=sequence,
                                        log_time=log_time, publish_time=publish_time,
                                        data=data[pos + _MESSAGE_HEAD.size: pos + length]))
        pos += length
    try:
        cols = np.array(located, np.int64).reshape(-1, 4)
    except OverflowError as err:  # a log time past 2262: the record-by-record reading takes it
        raise PoseColumnsError("log time beyond int64") from err
    return messages, PoseRows(data, cols[:, 0], cols[:, 1], cols[:, 2], cols[:, 3])


_NO_ROWS = PoseRows(b"", *np.zeros((4, 0), np.int64))
POSE_KINDS: dict[type, str] = {Odometry: "nav_msgs/Odometry",
                               GroundTruth: "geometry_msgs/PoseStamped"}


class PoseColumnsError(Exception):
    """The log's odometry or ground truth cannot be read as columns (see
    :meth:`LogReader.records_and_poses`): read it record by record. A signal between the
    reader and :func:`vo_mrcl.observations.collect`, never a user's error."""


@dataclass
class PoseBatch:
    """One chunk's messages of one robot's odometry or ground truth (``kind``), sorted by log
    time as :meth:`LogReader.records` yields them: ``log_times`` and header ``stamps_ns`` (N,),
    ``poses`` (N, 3) = x, y, yaw (the odometry's pose, the ground truth's planar part)."""

    robot: str
    kind: type
    log_times: np.ndarray
    stamps_ns: np.ndarray
    poses: np.ndarray


def _pose_batches(rows: PoseRows, groups: Mapping[int, tuple[str, type]]) -> list[PoseBatch]:
    """The :class:`PoseBatch` of every (robot, kind) of ``groups`` in one chunk's ``rows``."""
    buf = np.frombuffer(rows.data, np.uint8)
    by_group: dict[tuple[str, type], list[int]] = {}
    for cid in np.unique(rows.channel_ids).tolist():
        by_group.setdefault(groups[cid], []).append(cid)
    out = []
    for (robot, kind), cids in by_group.items():
        where = np.flatnonzero(np.isin(rows.channel_ids, cids))
        where = where[np.argsort(rows.log_times[where], kind="stable")]
        stamps = np.empty(len(where), np.int64)
        poses = np.empty((len(where), 3))
        for cid in cids:
            mine = rows.channel_ids[where] == cid
            at = where[mine]
            length = int(rows.lengths[at[0]])
            if np.any(rows.lengths[at] != length) or length < 4:
                raise PoseColumnsError("message lengths")
            decoded = decode_pose_columns(POSE_KINDS[kind], buf, rows.starts[at], length)
            if decoded is None:
                raise PoseColumnsError("message layout")
            stamps[mine], poses[mine] = decoded
        out.append(PoseBatch(robot, kind, rows.log_times[where], stamps, poses))
    return out


class LogReader:
    """Read a vo_mrcl log without loading it into memory.

    >>> with LogReader("run.mcap") as log:
    ...     for record in log.records(kinds={Odometry, LedObservation}):
    ...         ...
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file = _open_log(self.path)
        self.size_bytes = self.path.stat().st_size
        self.warnings: list[str] = []  # damage found while reading, for the caller to show
        self._reader = SeekingReader(self._file, validate_crcs=True)
        try:
            self._summary = self._reader.get_summary()
        except (*_DAMAGE, OSError):  # OSError: a file too short to hold a footer
            # No usable footer or summary (a recorder that died): read front to back instead.
            self._summary = None
        self._topics: list[TopicInfo] | None = None
        self._decoders: dict[int, Any] = {}
        self._fast: dict[int, Any] = {}
        self._topics_by_channel: dict[int, tuple[str, type | None, str]] = {}
        self._factory = DecoderFactory()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    # -- what is in the log --

    @property
    def has_index(self) -> bool:
        # A summary without channels (repeat_channels off) cannot drive the merge: scan instead.
        return (self._summary is not None and bool(self._summary.chunk_indexes)
                and bool(self._summary.channels))

    def topics(self) -> list[TopicInfo]:
        """Every topic with its schema and message count (from the summary; 0 if unindexed)."""
        if self._topics is None:
            self._topics = self._list_topics()
        return self._topics

    def _list_topics(self) -> list[TopicInfo]:
        if not self.has_index:
            return self._scan_topics()
        assert self._summary is not None
        counts = self._summary.statistics.channel_message_counts if (
            self._summary.statistics) else {}
        out = []
        for cid, channel in sorted(self._summary.channels.items()):
            schema = self._summary.schemas.get(channel.schema_id)
            robot, kind, _ = parse_topic(channel.topic)
            out.append(TopicInfo(channel.topic, robot, kind, schema.name if schema else "",
                                 counts.get(cid, 0)))
        return out

    def _scan_topics(self) -> list[TopicInfo]:
        self._file.seek(0)
        seen: dict[str, TopicInfo] = {}
        counts: dict[str, int] = {}
        try:
            for schema, channel, _ in NonSeekingReader(
                    _bounded(self._file, self.size_bytes)).iter_messages(
                    log_time_order=False):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic not in seen:
                    robot, kind, _ = parse_topic(channel.topic)
                    seen[channel.topic] = TopicInfo(channel.topic, robot, kind,
                                                    schema.name if schema else "", 0)
        except _DAMAGE:
            pass  # a truncated log: report what was readable
        return [TopicInfo(t.topic, t.robot, t.kind, t.schema_name, counts[t.topic])
                for t in seen.values()]

    def robots(self) -> list[str]:
        """Robot namespaces that have at least one contract topic, in first-seen order."""
        names: list[str] = []
        for info in self.topics():
            if info.robot and info.robot not in names:
                names.append(info.robot)
        return names

    def time_range_ns(self) -> tuple[int, int] | None:
        stats = self._summary.statistics if self._summary else None
        if stats is None or stats.message_count == 0:
            return None
        return stats.message_start_time, stats.message_end_time

    def scenario_text(self) -> str | None:
        """The embedded ``scenario.toml`` attachment, or None."""
        return self.attachment_text(SCENARIO_ATTACHMENT)

    def attachment_text(self, name: str) -> str | None:
        """The UTF-8 text of the attachment called ``name``, or None."""
        if self._summary is not None:
            if not any(i.name == name for i in self._summary.attachment_indexes):
                return None
            reader: Any = self._reader
        else:
            self._file.seek(0)
            reader = NonSeekingReader(_bounded(self._file, self.size_bytes))
        try:
            for attachment in reader.iter_attachments():
                if attachment.name == name:
                    return attachment.data.decode("utf-8")
        except UnicodeDecodeError as err:
            raise LogError(f"{self.path}: attachment {name} is not UTF-8 text; "
                           "re-embed it") from err
        except (*_DAMAGE, OSError):
            return None  # damaged before the attachment: treated as absent
        return None

    # -- messages --

    def raw_messages(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """(schema, channel, message) in log-time order, undecoded (for copying a log through)."""
        wanted = set(topics) if topics is not None else None
        if self.has_index:
            yield from self._merge_chunks(wanted)
        else:
            yield from _reorder(self._scan_messages(wanted))

    def _merge_chunks(
        self, wanted: set[str] | None, columnar: frozenset[int] = frozenset(),
        take_rows: Callable[[Any, PoseRows], None] | None = None,
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Merge chunks by log time via the chunk index: a chunk is loaded only once no message
        before its start time is pending, so memory holds just the chunks that overlap. Each
        loaded chunk is one run sorted by log time (ties in chunk order), and the runs are
        merged a stretch at a time: chunks written in time order need no per-message heap.
        The messages of the ``columnar`` channels are not merged but given to
        ``take_rows(chunk index, rows)`` as each chunk is loaded."""
        assert self._summary is not None
        summary = self._summary
        wanted_ids = None if wanted is None else {
            cid for cid, ch in summary.channels.items() if ch.topic in wanted}
        chunks = sorted(
            (c for c in summary.chunk_indexes
             if wanted_ids is None or not c.message_index_offsets
             or wanted_ids & set(c.message_index_offsets)),
            key=lambda c: (c.message_start_time, c.chunk_start_offset))
        sources = {cid: (summary.schemas.get(ch.schema_id), ch)
                   for cid, ch in summary.channels.items()}
        runs: list[tuple[int, int, int, list[Message]]] = []  # (next time, chunk, position, run)
        i = 0
        while i < len(chunks) or runs:
            while i < len(chunks) and (not runs or chunks[i].message_start_time <= runs[0][0]):
                messages, rows = self._chunk_messages(chunks[i], columnar)
                if take_rows is not None and len(rows.log_times):
                    take_rows(chunks[i], rows)
                run = [m for m in messages if wanted_ids is None or m.channel_id in wanted_ids]
                run.sort(key=lambda m: m.log_time)
                if run:
                    heapq.heappush(runs, (run[0].log_time, i, 0, run))
                i += 1
            if not runs:
                continue
            _, k, pos, run = heapq.heappop(runs)
            # This run goes first up to the next run's head (ties to the earlier chunk) and
            # to the start of the next chunk, which must be loaded before anything after it.
            other = (runs[0][0], runs[0][1]) if runs else None
            start = chunks[i].message_start_time if i < len(chunks) else None
            while pos < len(run):
                message = run[pos]
                t = message.log_time
                if (other is not None and (t, k) > other) or (start is not None and t >= start):
                    break
                pos += 1
                schema, channel = sources[message.channel_id]
                yield schema, channel, message
            if pos < len(run):
                heapq.heappush(runs, (run[pos].log_time, k, pos, run))

    def _chunk_messages(self, index: Any, columnar: frozenset[int] = frozenset()
                        ) -> tuple[list[Message], PoseRows]:
        """Messages of one chunk, those of the ``columnar`` channels located only
        (:func:`_parse_chunk`); a chunk that fails its CRC or cannot be read is skipped with a
        warning naming what was lost."""
        try:
            end = index.chunk_start_offset + index.chunk_length
            if index.chunk_start_offset < 0 or end > self.size_bytes:
                raise ValueError("chunk index points past the end of the file")
            self._file.seek(index.chunk_start_offset + 1 + 8)
            body = io.BytesIO(self._file.read(index.chunk_length - 9))
            chunk = Chunk.read(ReadDataStream(body))
            return _parse_chunk(chunk, columnar)
        except _DAMAGE as err:
            self.warnings.append(
                f"{self.path}: chunk at byte {index.chunk_start_offset} "
                f"({index.message_start_time / 1e9:.3f}-{index.message_end_time / 1e9:.3f} s) "
                f"is unreadable ({type(err).__name__}); its messages are skipped")
            return [], _NO_ROWS

    def _scan_messages(
        self, wanted: set[str] | None
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Front-to-back read of a log without a usable index; stops at the first damage with a
        warning that says how much was read."""
        self._file.seek(0)
        count = 0
        last_ns = None
        good_bytes = 0
        stream = NonSeekingReader(_bounded(self._file, self.size_bytes),
                                  validate_crcs=True).iter_messages(
            topics=list(wanted) if wanted is not None else None, log_time_order=False)
        try:
            for item in stream:
                count += 1
                last_ns = item[2].log_time
                good_bytes = self._file.tell()  # chunks are read whole: the end of this one
                yield item
        except _DAMAGE as err:
            upto = f", up to log time {last_ns / 1e9:.3f} s" if last_ns is not None else ""
            self.warnings.append(
                f"{self.path}: damaged or truncated ({type(err).__name__}); read {count} "
                f"messages (the first {100.0 * good_bytes / max(1, self.size_bytes):.0f} % of "
                f"the file{upto}), the rest is ignored")

    def records(
        self, kinds: Iterable[type] | None = None, robots: Iterable[str] | None = None
    ) -> Iterator[Record]:
        """Typed records of the contract topics in log-time order; other topics are skipped."""
        selected = self._selected_topics(kinds, robots)
        if not selected:
            return
        for schema, channel, message in self.raw_messages(selected):
            # The channel's fast decoder, once decode() has set it up: the high-rate topics
            # skip the per-message lookups.
            record = self._fast_record(channel, message)
            if record is not None:
                yield record
            else:
                yield from self.decode(schema, channel, message)

    def _selected_topics(self, kinds: Iterable[type] | None,
                         robots: Iterable[str] | None) -> list[str]:
        """The contract topics of ``kinds`` and ``robots`` (None: all) in the log."""
        kind_set = set(kinds) if kinds is not None else None
        robot_set = set(robots) if robots is not None else None
        selected = []
        for info in self.topics():
            if info.kind is None:
                continue
            if kind_set is not None and info.kind not in kind_set:
                continue
            if robot_set is not None and info.robot and info.robot not in robot_set:
                continue
            selected.append(info.topic)
        return selected

    def records_and_poses(self, kinds: Iterable[type], robots: Iterable[str] | None,
                          take: Callable[[PoseBatch], None]) -> Iterator[Record]:
        """:meth:`records`, but the odometry and ground truth go to ``take`` a chunk at a time,
        decoded as columns (:class:`PoseBatch`; one robot's batches, concatenated and stably
        sorted by log time, are in the order :meth:`records` yields them). Reading a record
        per message costs several times more than the rest of collecting them.

        Raises :class:`PoseColumnsError` where they do not fit that: a log without an index, a
        channel whose schema the fast decoders do not take, a message of another length or
        frame id than its chunk's first on its channel, or a chunk whose index says it starts
        after one of its messages; read with :meth:`records` then."""
        selected = self._selected_topics(kinds, robots)
        if not self.has_index:
            raise PoseColumnsError("no index")
        assert self._summary is not None
        groups: dict[int, tuple[str, type]] = {}  # columnar channel -> (robot, kind)
        for cid, channel in self._summary.channels.items():
            robot, kind, ros_type = parse_topic(channel.topic)
            if channel.topic not in selected or kind not in POSE_KINDS:
                continue
            self._topics_by_channel[cid] = (robot, kind, ros_type)
            self._decoder_for(self._summary.schemas.get(channel.schema_id), channel, ros_type)
            if cid not in self._fast:
                raise PoseColumnsError(f"{channel.topic}: schema")
            groups[cid] = (robot, kind)

        def take_rows(index: Any, rows: PoseRows) -> None:
            if int(rows.log_times.min()) < index.message_start_time:
                raise PoseColumnsError("chunk index")
            for batch in _pose_batches(rows, groups):
                take(batch)

        for schema, channel, message in self._merge_chunks(set(selected), frozenset(groups),
                                                           take_rows):
            record = self._fast_record(channel, message)
            if record is not None:
                yield record
            else:
                yield from self.decode(schema, channel, message)

    def _fast_record(self, channel: Channel, message: Message) -> Record | None:
        """The record of ``message`` by its channel's fast decoder (:mod:`vo_mrcl.cdr`); None
        when the channel has none or the bytes do not fit it (the generic decoder then says
        what is wrong)."""
        fast = self._fast.get(channel.id)
        if fast is None:
            return None
        try:
            return fast(self._topics_by_channel[channel.id][0], message.data)
        except (struct.error, ValueError, UnicodeDecodeError):
            return None

    def decode(self, schema: Schema | None, channel: Channel, message: Message) -> list[Record]:
        """The typed record(s) of one raw message (a TFMessage gives one per transform)."""
        parsed = self._topics_by_channel.get(channel.id)
        if parsed is None:
            parsed = self._topics_by_channel[channel.id] = parse_topic(channel.topic)
        robot, kind, ros_type = parsed
        if kind is None:
            return []
        decoder = self._decoders.get(channel.id)
        if decoder is None:
            decoder = self._decoder_for(schema, channel, ros_type)
        record = self._fast_record(channel, message)
        if record is not None:
            return [record]
        try:
            msg = decoder(message.data)
            return to_records(kind, robot, channel.topic, msg)
        except LogError:
            raise
        except Exception as err:  # the CDR decoder raises many types on bad bytes
            raise LogError(f"{self.path}: {channel.topic} at log time {message.log_time} ns: "
                           f"cannot decode the message ({type(err).__name__}: {err}); "
                           "the message does not match its schema") from err

    def _decoder_for(self, schema: Schema | None, channel: Channel, ros_type: str) -> Any:
        expected = {ros_type, ros2_name(ros_type)}
        if schema is None or channel.message_encoding != "cdr" or schema.encoding != "ros2msg":
            raise LogError(f"{self.path}: {channel.topic}: needs ros2msg/cdr messages of type "
                           f"{ros2_name(ros_type)}; record the topic as ROS 2 messages")
        if schema.name not in expected:
            raise LogError(f"{self.path}: {channel.topic}: has type {schema.name}, expected "
                           f"{ros2_name(ros_type)}; remap the topic or fix the recorder")
        try:
            decoder = self._factory.decoder_for("cdr", schema)
        except Exception as err:
            raise LogError(f"{self.path}: {channel.topic}: cannot parse schema {schema.name} "
                           f"({err}); fix the embedded message definition") from err
        if decoder is None:
            raise LogError(f"{self.path}: {channel.topic}: no decoder for {schema.name}")
        self._decoders[channel.id] = decoder
        if ros_type in FAST_DECODERS and same_fields(schema.data.decode("utf-8", "replace"),
                                                     ros_type):
            self._fast[channel.id] = FAST_DECODERS[ros_type]
        return decoder


class _Bounded:
    """A file view whose reads never ask for more than the file holds (a corrupt length field
    must not make the reader allocate gigabytes)."""

    def __init__(self, handle: IO[bytes], size: int) -> None:
        self._handle = handle
        self._size = size

    def read(self, n: int = -1) -> bytes:
        remaining = max(0, self._size - self._handle.tell())
        return self._handle.read(remaining if n < 0 else min(n, remaining))

    def tell(self) -> int:
        return self._handle.tell()

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._handle.seek(offset, whence)

    def seekable(self) -> bool:
        return False


def _bounded(handle: IO[bytes], size: int) -> IO[bytes]:
    """A ``_Bounded`` view typed as mcap's NonSeekingReader asks (IO[bytes]); that reader only
    calls read() on it."""
    return cast(IO[bytes], _Bounded(handle, size))


def _open_log(path: Path) -> IO[bytes]:
    if path.is_dir():
        raise LogError(f"{path}: is a directory; give an .mcap file "
                       "(convert rosbag2 folders with vo-mrcl convert bag)")
    try:
        handle = open(path, "rb")  # noqa: SIM115 - owned by LogReader
    except FileNotFoundError as err:
        raise LogError(f"{path}: no such log file; check the path") from err
    except PermissionError as err:
        raise LogError(f"{path}: permission denied; make the log readable") from err
    except OSError as err:
        raise LogError(f"{path}: cannot open the log ({err.strerror})") from err
    magic = handle.read(len(MCAP_MAGIC))
    if magic != MCAP_MAGIC:
        handle.close()
        what = "empty" if not magic else "not an MCAP file"
        raise LogError(f"{path}: {what}; give a log recorded as MCAP "
                       "(ros2 bag record -s mcap, or convert it with tools/)")
    handle.seek(0)
    return handle


def _reorder(
    stream: Iterator[tuple[Schema | None, Channel, Message]], window_ns: int = 5_000_000_000
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Sort an unindexed stream by log time, assuming no message is more than ``window_ns`` late.

    Bounded memory: only the messages of the last ``window_ns`` of log time are held.
    """
    heap: list[tuple[int, int, tuple[Schema | None, Channel, Message]]] = []
    newest = None
    for seq, item in enumerate(stream):
        t = item[2].log_time
        newest = t if newest is None else max(newest, t)
        heapq.heappush(heap, (t, seq, item))
        while heap and heap[0][0] < newest - window_ns:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


def _field(msg: Any, name: str) -> Any:
    """A field by its ROS 2 name, or its ROS 1 spelling (CameraInfo's D and K)."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _xyz(p: Any) -> tuple[float, float, float]:
    return (float(p.x), float(p.y), float(p.z))


def _xyzw(q: Any) -> tuple[float, float, float, float]:
    return (float(q.x), float(q.y), float(q.z), float(q.w))


def to_records(kind: type, robot: str, topic: str, msg: Any) -> list[Record]:
    """The typed record(s) of one decoded message (mcap_ros2 or rosbags objects alike)."""
    if kind is Odometry:
        pose = msg.pose.pose
        return [Odometry(robot, _stamp_ns(msg.header), float(pose.position.x),
                         float(pose.position.y), float(quat_to_yaw(_xyzw(pose.orientation))),
                         float(msg.twist.twist.linear.x), float(msg.twist.twist.angular.z))]
    if kind is LedObservation:
        return [LedObservation(
            robot, _stamp_ns(msg.header), int(msg.led_id), _xyz(msg.position_world),
            _xyz(msg.position_camera), float(msg.u), float(msg.v), float(msg.radius),
            tuple(float(c) for c in msg.pixel_covariance),
            tuple(float(c) for c in msg.position_covariance), msg.header.frame_id)]
    if kind is Image:
        if topic.endswith("/compressed"):
            return [Image(robot, _stamp_ns(msg.header), msg.format, bytes(msg.data),
                          compressed=True, frame_id=msg.header.frame_id)]
        return [Image(robot, _stamp_ns(msg.header), msg.encoding, bytes(msg.data),
                      int(msg.width), int(msg.height), int(msg.step),
                      frame_id=msg.header.frame_id)]
    if kind is GroundTruth:
        return [GroundTruth(robot, _stamp_ns(msg.header), _xyz(msg.pose.position),
                            _xyzw(msg.pose.orientation))]
    if kind is CameraInfo:
        return [CameraInfo(robot, _stamp_ns(msg.header), int(msg.width), int(msg.height),
                           tuple(float(v) for v in _field(msg, "k")),
                           tuple(float(v) for v in _field(msg, "d")),
                           msg.distortion_model, msg.header.frame_id)]
    if kind is StaticTransform:
        return [StaticTransform(_stamp_ns(tf.header), tf.header.frame_id, tf.child_frame_id,
                                _xyz(tf.transform.translation), _xyzw(tf.transform.rotation),
                                robot=tf.child_frame_id.split("/")[0]
                                if "/" in tf.child_frame_id else "")
                for tf in msg.transforms]
    raise AssertionError(kind)


# --- writing -----------------------------------------------------------------------------------


def _header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000},
            "frame_id": frame_id}


def _point(p: Iterable[float]) -> dict[str, float]:
    x, y, z = p
    return {"x": x, "y": y, "z": z}


def _quat(q: Iterable[float]) -> dict[str, float]:
    x, y, z, w = q
    return {"x": x, "y": y, "z": z, "w": w}


def _to_message(record: Record) -> tuple[str, dict[str, Any]]:
    """(short ROS 2 type, message dict) of a record."""
    if isinstance(record, Odometry):
        quat = yaw_to_quat(record.yaw_rad)
        return "nav_msgs/Odometry", {
            "header": _header(record.stamp_ns, f"{record.robot}/odom"),
            "child_frame_id": f"{record.robot}/base_footprint",
            "pose": {"pose": {"position": _point((record.x_m, record.y_m, 0.0)),
                              "orientation": _quat(quat)}, "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": _point((record.v_mps, 0.0, 0.0)),
                                "angular": _point((0.0, 0.0, record.w_radps))},
                      "covariance": [0.0] * 36},
        }
    if isinstance(record, LedObservation):
        return "vo_mrcl_msgs/LedObservation", {
            "header": _header(record.stamp_ns,
                              record.frame_id or f"{record.robot}/camera_optical"),
            "led_id": record.led_id,
            "position_world": _point(record.position_world_m),
            "position_camera": _point(record.position_camera_m),
            "u": record.u, "v": record.v, "radius": record.radius_px,
            "pixel_covariance": list(record.pixel_covariance),
            "position_covariance": list(record.position_covariance),
        }
    if isinstance(record, Image):
        frame = record.frame_id or f"{record.robot}/camera_optical"
        if record.compressed:
            return "sensor_msgs/CompressedImage", {
                "header": _header(record.stamp_ns, frame), "format": record.encoding,
                "data": record.data}
        return "sensor_msgs/Image", {
            "header": _header(record.stamp_ns, frame), "height": record.height,
            "width": record.width, "encoding": record.encoding, "is_bigendian": 0,
            "step": record.step or record.width, "data": record.data}
    if isinstance(record, GroundTruth):
        return "geometry_msgs/PoseStamped", {
            "header": _header(record.stamp_ns, "world"),
            "pose": {"position": _point(record.position_m),
                     "orientation": _quat(record.quat_xyzw)}}
    if isinstance(record, CameraInfo):
        fx, _, cx, _, fy, cy, _, _, _ = record.k
        return "sensor_msgs/CameraInfo", {
            "header": _header(record.stamp_ns,
                              record.frame_id or f"{record.robot}/camera_optical"),
            "height": record.height, "width": record.width,
            "distortion_model": record.distortion_model, "d": list(record.d),
            "k": list(record.k), "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                    "do_rectify": False}}
    if isinstance(record, StaticTransform):
        return "tf2_msgs/TFMessage", {"transforms": [_transform(record)]}
    raise TypeError(f"not a record: {record!r}")


def _transform(tf: StaticTransform) -> dict[str, Any]:
    return {"header": _header(tf.stamp_ns, tf.parent_frame), "child_frame_id": tf.child_frame,
            "transform": {"translation": _point(tf.translation_m),
                          "rotation": _quat(tf.quat_xyzw)}}


class LogWriter:
    """Write records to an MCAP log atomically: ``path`` appears only after :meth:`close`.

    Used as a context manager; if the block raises, the partial file is removed.
    """

    def __init__(self, path: str | Path, scenario_text: str | None = None,
                 overwrite: bool = False, chunk_size: int = 1 << 20,
                 attachments: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise LogWriteError(f"{self.path}: already exists; remove it or pass --force")
        if self.path.is_dir():
            raise LogWriteError(f"{self.path}: is a directory; give a file name ending .mcap")
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")
        try:
            self._file = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
        except OSError as err:
            raise LogWriteError(f"{self.path}: cannot create ({err.strerror}); check the "
                                "folder exists and is writable") from err
        self._schemas: dict[str, Schema] = {}
        self._raw_schemas: dict[int, int] = {}
        self._fast_channels: dict[str, int] = {}
        self._raw_channels: dict[int, int] = {}
        self._done = False
        try:  # the header and the attachment are written at once: the disk may be full already
            self._writer = Ros2Writer(self._file, chunk_size=chunk_size,
                                      compression=CompressionType.ZSTD)
            if scenario_text is not None:
                self._writer.add_attachment(0, 0, SCENARIO_ATTACHMENT, "application/toml",
                                            scenario_text.encode("utf-8"))
            for name, text in (attachments or {}).items():  # further TOML texts, by name
                self._writer.add_attachment(0, 0, name, "application/toml", text.encode("utf-8"))
        except OSError as err:
            self.abort()
            raise LogWriteError(f"{self.path}: write failed ({err.strerror}); "
                                "free disk space and run again") from err

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _schema(self, short: str) -> Schema:
        schema = self._schemas.get(short)
        if schema is None:
            schema = self._writer.register_msgdef(ros2_name(short), schema_text(short))
            self._schemas[short] = schema
        return schema

    def write(self, record: Record, topic: str | None = None) -> None:
        """Write one record on its contract topic (or ``topic``)."""
        if isinstance(record, Odometry | LedObservation | GroundTruth):
            self._write_fast(record, topic or topic_for(record))
            return
        short, message = _to_message(record)
        self.write_message(topic or topic_for(record), short, message, record.stamp_ns)

    def _write_fast(self, record: Odometry | LedObservation | GroundTruth, topic: str) -> None:
        """The high-rate types through the struct-based encoders of :mod:`vo_mrcl.cdr`."""
        if isinstance(record, Odometry):
            short = "nav_msgs/Odometry"
            data = encode_odometry(record, tuple(yaw_to_quat(record.yaw_rad)))
        elif isinstance(record, LedObservation):
            short, data = "vo_mrcl_msgs/LedObservation", encode_led(record)
        else:
            short, data = "geometry_msgs/PoseStamped", encode_pose_stamped(record)
        self.write_encoded(topic, short, data, record.stamp_ns)

    def write_encoded(self, topic: str, short_type: str, data: bytes, stamp_ns: int) -> None:
        """Write a message already encoded as CDR (e.g. by :mod:`vo_mrcl.cdr`)."""
        channel = self._fast_channels.get(topic)
        inner = self._writer._writer  # the underlying mcap.writer.Writer
        try:
            if channel is None:
                schema = self._schema(short_type)
                channel = inner.register_channel(topic, "cdr", schema.id)
                self._fast_channels[topic] = channel
            inner.add_message(channel, stamp_ns, data, stamp_ns)
        except OSError as err:
            self.abort()
            raise LogWriteError(f"{self.path}: write failed ({err.strerror}); "
                                "free disk space and run again") from err

    def write_static_transforms(self, transforms: list[StaticTransform]) -> None:
        """All static transforms in one ``/tf_static`` message, as tf2 publishes them."""
        message = {"transforms": [_transform(tf) for tf in transforms]}
        self.write_message(TF_STATIC, "tf2_msgs/TFMessage", message,
                           min(tf.stamp_ns for tf in transforms))

    def write_message(self, topic: str, short_type: str, message: dict[str, Any],
                      stamp_ns: int) -> None:
        """Write any message of :data:`vo_mrcl.schemas.DEFINITIONS` given as a dict."""
        try:
            self._writer.write_message(topic, self._schema(short_type), message,
                                       log_time=stamp_ns, publish_time=stamp_ns)
        except OSError as err:
            self.abort()
            raise LogWriteError(f"{self.path}: write failed ({err.strerror}); "
                                "free disk space and run again") from err

    def copy_raw(self, schema: Schema | None, channel: Channel, message: Message) -> None:
        """Copy a message read by :meth:`LogReader.raw_messages` through unchanged."""
        inner = self._writer._writer  # the underlying mcap.writer.Writer
        try:
            if schema is not None and schema.id not in self._raw_schemas:
                self._raw_schemas[schema.id] = inner.register_schema(
                    schema.name, schema.encoding, schema.data)
            if channel.id not in self._raw_channels:
                self._raw_channels[channel.id] = inner.register_channel(
                    channel.topic, channel.message_encoding,
                    self._raw_schemas.get(channel.schema_id, 0), dict(channel.metadata))
            inner.add_message(self._raw_channels[channel.id], message.log_time,
                              message.data, message.publish_time, message.sequence)
        except OSError as err:
            self.abort()
            raise LogWriteError(f"{self.path}: write failed ({err.strerror}); "
                                "free disk space and run again") from err

    def close(self) -> None:
        if self._done:
            return
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._tmp, self.path)
        except OSError as err:
            self.abort()
            raise LogWriteError(f"{self.path}: could not finish writing ({err.strerror}); "
                                "free disk space and run again") from err
        self._done = True

    def abort(self) -> None:
        """Drop the partial output."""
        if self._done:
            return
        self._done = True
        with contextlib.suppress(OSError):
            self._file.close()
        self._tmp.unlink(missing_ok=True)
