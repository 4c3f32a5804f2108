"""Fast CDR decoders and encoders for the high-rate messages (odometry, LED observations, poses).

The generic ros2msg decoder of mcap_ros2 walks the schema for every message, which dominates the
time to read an hour-long log. For the three message types that arrive at high rate, the layout
is fixed by their definitions, so a few ``struct.unpack_from`` calls do the job. They are used
only when the log's schema declares exactly our fields (:func:`same_fields`); anything else goes
through the generic decoder.

CDR (XCDR1): a 4-byte encapsulation header (byte 1 = 1 for little endian), then fields aligned to
their own size, counted from the end of that header.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vo_mrcl.geometry import yaw_of_quat
from vo_mrcl.records import GroundTruth, LedObservation, Odometry, Record
from vo_mrcl.schemas import DEFINITIONS


def _fields(text: str) -> list[tuple[str, str]]:
    """(type, name) of the top-level fields of a ros2msg text; constants and comments dropped."""
    out = []
    for raw in text.split("=" * 80)[0].splitlines():
        line = raw.split("#", 1)[0].strip()
        parts = line.split()
        if len(parts) < 2 or "=" in line:  # blank, or a constant such as `int32 ADD=0`
            continue
        kind = parts[0].split("/")[-1]  # pkg/msg/Name, pkg/Name and Name all match
        out.append((kind, parts[1]))
    return out


def same_fields(schema_text: str, short: str) -> bool:
    """True if a log's schema text declares the same top-level fields as our ``short`` type."""
    return _fields(schema_text) == _fields(DEFINITIONS[short])


@dataclass(frozen=True)
class _Layouts:
    """The fixed parts of the fast types in one byte order, compiled once."""

    head: struct.Struct  # std_msgs/Header: stamp (sec, nanosec) and the frame id's length
    u32: struct.Struct
    pose: struct.Struct  # position (3) and orientation (4)
    twist: struct.Struct
    led: struct.Struct  # the 22 doubles of an LedObservation after led_id

    @classmethod
    def of(cls, e: str) -> _Layouts:
        return cls(*(struct.Struct(e + f) for f in ("iII", "I", "7d", "6d", "22d")))


_LITTLE, _BIG = _Layouts.of("<"), _Layouts.of(">")


def _align(pos: int, n: int) -> int:
    rel = pos - 4
    return pos + (-rel % n)


def _string_end(data: bytes, length: int, pos: int) -> int:
    """End of the string of ``length`` bytes (with its NUL) at ``pos``; checks it is UTF-8."""
    end = pos + length
    if length == 0 or end > len(data):
        raise ValueError("bad string length")
    data[pos:end - 1].decode("utf-8")
    return end


def _header(data: bytes) -> tuple[_Layouts, int, int]:
    """Byte order, stamp (ns) and the end of the frame id of the std_msgs/Header that every
    fast type starts with."""
    if len(data) < 4:
        raise ValueError("message shorter than the CDR header")
    lay = _LITTLE if data[1] & 1 else _BIG
    sec, nanosec, length = lay.head.unpack_from(data, 4)
    return lay, sec * 1_000_000_000 + nanosec, _string_end(data, length, 16)


# A channel's messages have the same frame ids, so the same offsets: the decoders below keep
# the last layout seen (per type and byte order) as one struct, and a message whose string
# lengths and bytes match it takes one unpack. Any other goes field by field, and its layout
# is kept for the next. Each string kept has been checked to be UTF-8.
_UTF8_CHECKED: set[bytes] = set()
_LAST_LAYOUT: dict[tuple[str, bool], tuple[tuple[int, ...], struct.Struct]] = {}


def _checked(text: bytes) -> None:
    """Remember ``text`` (a string with its NUL) as checked; at most a few per log."""
    if len(_UTF8_CHECKED) < 1024:
        _UTF8_CHECKED.add(text)


def _odometry_layout(little: bool, lengths: tuple[int, ...]) -> struct.Struct:
    """nav_msgs/Odometry from the stamp on, for frame ids of ``lengths`` bytes (with NUL):
    stamp, frame id, child frame id, pose, twist (covariances skipped, but present)."""
    n1, n2 = lengths
    pad1 = -(12 + n1) % 4
    pad2 = -(12 + n1 + pad1 + 4 + n2) % 8
    return struct.Struct(("<" if little else ">") +
                         f"iII{n1}s{pad1}xI{n2}s{pad2}x7d288x6d288x")


def _pose_stamped_layout(little: bool, lengths: tuple[int, ...]) -> struct.Struct:
    """geometry_msgs/PoseStamped from the stamp on, for a frame id of ``lengths[0]`` bytes."""
    (n1,) = lengths
    return struct.Struct(("<" if little else ">") + f"iII{n1}s{-(12 + n1) % 8}x7d")


def _unpack_known(kind: str, data: bytes) -> tuple | None:
    """The fields of ``data`` by the last layout of ``kind``, if it fits (else None)."""
    if len(data) < 4:
        return None
    last = _LAST_LAYOUT.get((kind, bool(data[1] & 1)))
    if last is None:
        return None
    lengths, layout = last
    try:
        v = layout.unpack_from(data, 4)
    except struct.error:
        return None
    for k, n in enumerate(lengths):
        if v[2 + 2 * k] != n or v[3 + 2 * k] not in _UTF8_CHECKED:
            return None
    return v


def decode_odometry(robot: str, data: bytes) -> Odometry:
    v = _unpack_known("odometry", data)
    if v is not None:
        x, y, _z, qx, qy, qz, qw = v[6:13]
        return Odometry(robot, v[0] * 1_000_000_000 + v[1], x, y, yaw_of_quat(qx, qy, qz, qw),
                        v[13], v[18])
    lay, stamp, pos = _header(data)
    frame_end = pos
    pos = _align(pos, 4)
    (length,) = lay.u32.unpack_from(data, pos)
    child_end = _string_end(data, length, pos + 4)
    pos = _align(child_end, 8)  # after child_frame_id
    x, y, _z, qx, qy, qz, qw = lay.pose.unpack_from(data, pos)
    pos += 8 * (7 + 36)
    v_mps, _, _, _, _, w = lay.twist.unpack_from(data, pos)
    if pos + 8 * (6 + 36) > len(data):
        raise ValueError("truncated Odometry")
    little = lay is _LITTLE
    lengths = (frame_end - 16, length)
    _checked(data[16:frame_end])
    _checked(data[child_end - length:child_end])
    _LAST_LAYOUT["odometry", little] = (lengths, _odometry_layout(little, lengths))
    return Odometry(robot, stamp, x, y, yaw_of_quat(qx, qy, qz, qw), v_mps, w)


def decode_led(robot: str, data: bytes) -> LedObservation:
    lay, stamp, pos = _header(data)
    frame_id = data[16:pos - 1].decode("utf-8")
    pos = _align(pos, 4)
    (led_id,) = lay.u32.unpack_from(data, pos)
    v = lay.led.unpack_from(data, _align(pos + 4, 8))
    return LedObservation(robot, stamp, led_id, v[0:3], v[3:6], v[6], v[7], v[8], v[9:13],
                          v[13:22], frame_id)


def decode_pose_stamped(robot: str, data: bytes) -> GroundTruth:
    v = _unpack_known("pose_stamped", data)
    if v is not None:
        return GroundTruth(robot, v[0] * 1_000_000_000 + v[1], v[4:7], v[7:11])
    lay, stamp, pos = _header(data)
    x, y, z, qx, qy, qz, qw = lay.pose.unpack_from(data, _align(pos, 8))
    little = lay is _LITTLE
    _checked(data[16:pos])
    _LAST_LAYOUT["pose_stamped", little] = ((pos - 16,), _pose_stamped_layout(little,
                                                                             (pos - 16,)))
    return GroundTruth(robot, stamp, (x, y, z), (qx, qy, qz, qw))


FAST_DECODERS: dict[str, Callable[[str, bytes], Record]] = {
    "nav_msgs/Odometry": decode_odometry,
    "vo_mrcl_msgs/LedObservation": decode_led,
    "geometry_msgs/PoseStamped": decode_pose_stamped,
}


# --- encoders (the writer's hot path: simulated and converted logs are mostly these) ------------

_ENCAPSULATION_LE = b"\x00\x01\x00\x00"


def _put_header(parts: list[bytes], length: int, stamp_ns: int, frame_id: str) -> int:
    """Append a std_msgs/Header; returns the new length of the body (after the 4-byte prefix)."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    name = frame_id.encode("utf-8") + b"\x00"
    parts.append(struct.pack("<iII", sec, nanosec, len(name)))
    parts.append(name)
    return length + 12 + len(name)


def _put_string(parts: list[bytes], length: int, text: str) -> int:
    pad = -length % 4
    data = text.encode("utf-8") + b"\x00"
    parts.append(b"\x00" * pad + struct.pack("<I", len(data)) + data)
    return length + pad + 4 + len(data)


def _pad_to(parts: list[bytes], length: int, n: int) -> int:
    pad = -length % n
    parts.append(b"\x00" * pad)
    return length + pad


def encode_odometry(record: Odometry, quat_xyzw: tuple[float, ...]) -> bytes:
    parts = [_ENCAPSULATION_LE]
    n = _put_header(parts, 0, record.stamp_ns, f"{record.robot}/odom")
    n = _put_string(parts, n, f"{record.robot}/base_footprint")
    _pad_to(parts, n, 8)
    parts.append(struct.pack("<7d", record.x_m, record.y_m, 0.0, *quat_xyzw))
    parts.append(bytes(8 * 36))
    parts.append(struct.pack("<6d", record.v_mps, 0.0, 0.0, 0.0, 0.0, record.w_radps))
    parts.append(bytes(8 * 36))
    return b"".join(parts)


def encode_led(record: LedObservation) -> bytes:
    parts = [_ENCAPSULATION_LE]
    frame = record.frame_id or f"{record.robot}/camera_optical"
    n = _put_header(parts, 0, record.stamp_ns, frame)
    n = _pad_to(parts, n, 4)
    parts.append(struct.pack("<I", record.led_id))
    _pad_to(parts, n + 4, 8)
    parts.append(struct.pack("<22d", *record.position_world_m, *record.position_camera_m,
                             record.u, record.v, record.radius_px, *record.pixel_covariance,
                             *record.position_covariance))
    return b"".join(parts)


def encode_pose_stamped(record: GroundTruth, frame_id: str = "world") -> bytes:
    parts = [_ENCAPSULATION_LE]
    n = _put_header(parts, 0, record.stamp_ns, frame_id)
    _pad_to(parts, n, 8)
    parts.append(struct.pack("<7d", *record.position_m, *record.quat_xyzw))
    return b"".join(parts)


def _stamped(stamps_ns: np.ndarray, frame_id: str, values: np.ndarray, at: int) -> np.ndarray:
    """N stamped elements in one record array: a std_msgs/Header (stamp, ``frame_id``), the
    padding to 8 and the doubles ``values`` (N, m), each element starting at a body offset of
    ``at`` modulo 8. With one frame id every element has the same layout, so N are encoded at
    once instead of in N rounds of packing."""
    name = frame_id.encode("utf-8") + b"\x00"
    pad = -(at + 12 + len(name)) % 8
    layout = [("sec", "<i4"), ("nanosec", "<u4"), ("length", "<u4"), ("name", f"V{len(name)}"),
              *([("pad", f"V{pad}")] if pad else []), ("values", "<f8", (values.shape[1],))]
    rows = np.zeros(len(stamps_ns), np.dtype(layout))
    rows["sec"], rows["nanosec"] = np.divmod(np.asarray(stamps_ns, np.int64), 1_000_000_000)
    rows["length"] = len(name)
    rows["name"] = np.void(name)
    rows["values"] = values
    return rows


def encode_poses_with_covariance(stamps_ns: np.ndarray, frame_id: str, positions_m: np.ndarray,
                                  quats_xyzw: np.ndarray, covariances: np.ndarray
                                  ) -> list[bytes]:
    """``geometry_msgs/PoseWithCovarianceStamped`` of N poses (``positions_m`` (N, 3),
    ``quats_xyzw`` (N, 4), row-major ``covariances`` (N, 36)): the estimate messages of an
    output log."""
    rows = _stamped(stamps_ns, frame_id,
                    np.concatenate([positions_m, quats_xyzw, covariances], axis=1), 0)
    data, size = rows.tobytes(), rows.dtype.itemsize
    return [_ENCAPSULATION_LE + data[k:k + size] for k in range(0, len(data), size)]


def encode_path(stamp_ns: int, frame_id: str, stamps_ns: np.ndarray, positions_m: np.ndarray,
                quats_xyzw: np.ndarray) -> bytes:
    """``nav_msgs/Path`` of N poses (``positions_m`` (N, 3), ``quats_xyzw`` (N, 4)), every
    PoseStamped in ``frame_id``. Each pose ends 8-aligned, so only the first can have other
    padding than the rest."""
    parts = [_ENCAPSULATION_LE]
    n = _put_header(parts, 0, stamp_ns, frame_id)
    n = _pad_to(parts, n, 4)
    parts.append(struct.pack("<I", len(stamps_ns)))
    values = np.concatenate([positions_m, quats_xyzw], axis=1)
    at = (n + 4) % 8
    parts.append(_stamped(stamps_ns[:1], frame_id, values[:1], at).tobytes())
    parts.append(_stamped(stamps_ns[1:], frame_id, values[1:], 0).tobytes())
    return b"".join(parts)


def encode_transforms(stamp_ns: int, parent_frame: str, transforms: list[tuple[str, tuple[
        float, ...], tuple[float, ...]]]) -> bytes:
    """``tf2_msgs/TFMessage`` of transforms (child frame, translation (3), quat_xyzw (4)), all
    from ``parent_frame`` at ``stamp_ns``: the live /tf, at estimate rate."""
    parts = [_ENCAPSULATION_LE, struct.pack("<I", len(transforms))]
    n = 4
    for child, translation, quat in transforms:
        n = _pad_to(parts, n, 4)
        n = _put_header(parts, n, stamp_ns, parent_frame)
        n = _put_string(parts, n, child)
        n = _pad_to(parts, n, 8)
        parts.append(struct.pack("<7d", *translation, *quat))
        n += 56
    return b"".join(parts)


def encode_pose_with_covariance(stamp_ns: int, frame_id: str, position_m: tuple[float, ...],
                                quat_xyzw: tuple[float, ...], covariance: tuple[float, ...]
                                ) -> bytes:
    """One ``geometry_msgs/PoseWithCovarianceStamped`` (row-major 6x6 ``covariance``): the
    live estimate, once per odometry message (the batch encoder's arrays cost more for one)."""
    parts = [_ENCAPSULATION_LE]
    n = _put_header(parts, 0, stamp_ns, frame_id)
    _pad_to(parts, n, 8)
    parts.append(struct.pack("<43d", *position_m, *quat_xyzw, *covariance))
    return b"".join(parts)


# --- columnar decoding (a chunk's odometry or ground truth at once) ------------------------------


def _pose_offset(short: str, lay: _Layouts, data: bytes) -> int:
    """Byte offset of the pose (position, orientation) in a message of type ``short`` whose
    frame ids are those of ``data``."""
    (n1,) = lay.u32.unpack_from(data, 12)
    if short == "geometry_msgs/PoseStamped":
        return _align(16 + n1, 8)
    (n2,) = lay.u32.unpack_from(data, _align(16 + n1, 4))
    return _align(_align(16 + n1, 4) + 4 + n2, 8)


def decode_pose_columns(short: str, buf: np.ndarray, starts: np.ndarray, length: int
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """Header stamps (N,) int64 and planar poses (N, 3) = x, y, yaw of N messages of type
    ``short`` (nav_msgs/Odometry or geometry_msgs/PoseStamped), each ``length`` bytes of
    ``buf`` (uint8) from ``starts`` (N,); the values :data:`FAST_DECODERS` give. None unless
    the first message decodes and every other has its byte order, frame ids and padding (then
    decode them one by one)."""
    first = buf[starts[0]:starts[0] + length].tobytes()
    try:
        FAST_DECODERS[short]("", first)
        lay = _LITTLE if first[1] & 1 else _BIG
        pose_at = _pose_offset(short, lay, first)
    except (struct.error, ValueError, UnicodeDecodeError):
        return None
    if pose_at + 56 > length:
        return None
    rows = buf[starts[:, None] + np.arange(pose_at + 56)]  # what the decoders read
    fixed = np.r_[0:4, 12:pose_at]  # everything before the pose but the stamp
    if not np.array_equal(rows[:, fixed], np.broadcast_to(rows[0, fixed], (len(rows),
                                                                           len(fixed)))):
        return None
    e = "<" if lay is _LITTLE else ">"
    sec = rows[:, 4:8].copy().view(e + "i4")[:, 0].astype(np.int64)
    nanosec = rows[:, 8:12].copy().view(e + "u4")[:, 0].astype(np.int64)
    x, y, _z, qx, qy, qz, qw = rows[:, pose_at:pose_at + 56].copy().view(e + "f8").T
    # yaw_of_quat's operations, element by element.
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return sec * 1_000_000_000 + nanosec, np.stack([x, y, yaw], axis=1)
