"""Damaged logs: read what is readable, say how much, never crash."""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from vo_mrcl.logio import LogReader
from vo_mrcl.records import Odometry
from vo_mrcl.schemas import schema_text

N = 600


def _odometry(t: int, x: float) -> dict:
    return {
        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "r/odom"},
        "child_frame_id": "r/base_footprint",
        "pose": {"pose": {"position": {"x": x, "y": 0.0, "z": 0.0},
                          "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                 "covariance": [0.0] * 36},
        "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                            "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                  "covariance": [0.0] * 36},
    }


def _write(path: Path) -> None:
    """N odometry messages in many small uncompressed chunks."""
    with open(path, "wb") as f:
        writer = Ros2Writer(f, chunk_size=8000, compression=CompressionType.NONE)
        schema = writer.register_msgdef("nav_msgs/msg/Odometry", schema_text("nav_msgs/Odometry"))
        for i in range(N):
            t = 10**9 + i * 10**7
            writer.write_message("/r/odom", schema, _odometry(t, float(i)), log_time=t,
                                 publish_time=t)
        writer.finish()


def test_truncated_log_reads_its_readable_part_with_a_warning(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    _write(path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])  # no summary, cut mid-chunk
    with LogReader(path) as log:
        xs = [r.x_m for r in log.records() if isinstance(r, Odometry)]
        warnings = list(log.warnings)
    assert 0.4 * N < len(xs) < 0.65 * N
    assert xs == [float(i) for i in range(len(xs))]  # a clean, ordered prefix
    assert len(warnings) == 1
    assert f"read {len(xs)} messages" in warnings[0] and str(path) in warnings[0]


def test_chunk_with_a_bad_crc_is_skipped_and_named(tmp_path: Path) -> None:
    path = tmp_path / "crc.mcap"
    _write(path)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 3
    victim = chunks[2]
    data = bytearray(path.read_bytes())
    # Flip a byte in the chunk's records (well past its header), leaving lengths intact.
    pos = victim.chunk_start_offset + victim.chunk_length - 40
    data[pos] ^= 0xFF
    path.write_bytes(bytes(data))
    with LogReader(path) as log:
        xs = [r.x_m for r in log.records()]
        warnings = list(log.warnings)
    assert len(warnings) == 1 and f"chunk at byte {victim.chunk_start_offset}" in warnings[0]
    lost = N - len(xs)
    assert 0 < lost < N / 3
    assert xs == sorted(xs)
