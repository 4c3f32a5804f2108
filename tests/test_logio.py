"""Log I/O: our writer against an independent reader, independent writers against our reader."""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.writer import Writer as Ros2Writer
from shared import write_log

from vo_mrcl.errors import LogError, LogWriteError
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.records import (
    CameraInfo,
    GroundTruth,
    Image,
    LedObservation,
    Odometry,
    StaticTransform,
)
from vo_mrcl.schemas import schema_text

SCENARIO = "# scenario text\n[camera]\nwidth = 4\n"


def _sample_records() -> list:
    grey = (np.arange(6 * 8, dtype=np.uint8) * 5).reshape(6, 8)
    return [
        Odometry("robot1", 1_000_000_000, 0.0, 0.0, 0.0, 0.0, 0.0),
        Odometry("robot1", 1_100_000_000, 0.01, 0.002, 0.05, 0.1, 0.5),
        Odometry("robot2", 1_050_000_000, -0.5, 0.25, -3.0, 0.2, -0.1),
        LedObservation("robot1", 1_020_000_000, 3, (0.0, 1.75, 2.7), (0.1, -0.2, 2.5),
                       1123.25, 567.5, 90.5, (0.25, 0.0, 0.0, 0.25), tuple(range(9))),
        LedObservation("robot2", 1_020_000_000, 0),
        Image.from_grey("robot1", 1_020_000_000, grey),
        Image.from_grey("robot2", 1_020_000_000, grey, compress="png"),
        GroundTruth("robot1", 1_000_000_000, (0.3, 1.6, 0.0), (0.0, 0.0, 0.0, 1.0)),
        CameraInfo("robot1", 1_000_000_000, 2048, 1536,
                   (2500.0, 0.0, 1023.5, 0.0, 2500.0, 767.5, 0.0, 0.0, 1.0), (0.0,) * 5),
    ]


def _write_sample(path: Path) -> list:
    records = _sample_records()
    write_log(path, records, SCENARIO, static=[StaticTransform(
        1_000_000_000, "robot1/base_footprint", "robot1/camera_optical", (0.0, 0.0, 0.2),
        (0.0, 0.0, -0.7071068, 0.7071068))])
    return records


def test_round_trip_through_our_reader_is_exact_and_time_ordered(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    written = _write_sample(path)
    with LogReader(path) as log:
        assert log.scenario_text() == SCENARIO
        assert log.robots() == ["robot1", "robot2"] or set(log.robots()) == {"robot1", "robot2"}
        read = list(log.records())
    stamps = [r.stamp_ns for r in read]
    assert stamps == sorted(stamps)
    tf = [r for r in read if isinstance(r, StaticTransform)]
    assert len(tf) == 1 and tf[0].child_frame == "robot1/camera_optical"
    others = [r for r in read if not isinstance(r, StaticTransform)]
    key = lambda r: (type(r).__name__, r.robot, r.stamp_ns)  # noqa: E731
    assert len(others) == len(written)
    for a, b in zip(sorted(others, key=key), sorted(written, key=key), strict=True):
        if isinstance(a, LedObservation) and a.led_id == 0:
            assert b.led_id == 0 and np.isnan(a.u)
            continue
        if isinstance(a, Odometry):
            assert a.yaw_rad == pytest.approx(b.yaw_rad, abs=1e-12)
            assert (a.x_m, a.y_m, a.v_mps, a.w_radps) == (b.x_m, b.y_m, b.v_mps, b.w_radps)
            continue
        if isinstance(a, Image):
            np.testing.assert_array_equal(a.grey(), b.grey())
            continue
        if getattr(b, "frame_id", None) == "":  # the writer fills the contract's frame
            b = dataclasses.replace(b, frame_id=a.frame_id)
        assert a == b


def test_rosbags_reads_every_message_we_write(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "log.mcap"
    written = _write_sample(path)
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([path], default_typestore=typestore) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        messages = {}
        for connection, _, raw in reader.messages():
            messages.setdefault(connection.topic, []).append(
                reader.deserialize(raw, connection.msgtype))
    assert counts["/robot1/odom"] == 2
    assert counts["/robot1/led"] == 1 and counts["/robot2/led"] == 1
    assert counts["/tf_static"] == 1
    assert sum(counts.values()) == len(written) + 1
    led = messages["/robot1/led"][0]
    assert led.led_id == 3 and led.u == 1123.25 and led.radius == 90.5
    assert list(led.position_covariance) == list(range(9))
    odom = messages["/robot1/odom"][1]
    assert odom.child_frame_id == "robot1/base_footprint"
    assert odom.header.frame_id == "robot1/odom"
    assert odom.pose.pose.position.x == 0.01 and odom.twist.twist.angular.z == 0.5
    raw = messages["/robot1/camera/image_raw"][0]
    assert (raw.width, raw.height, raw.encoding) == (8, 6, "mono8")
    assert bytes(raw.data) == written[5].data
    info = messages["/robot1/camera/camera_info"][0]
    assert next(iter(info.k)) == 2500.0 and info.distortion_model == "plumb_bob"


def _odometry_dict(stamp_ns: int, x: float, yaw: float) -> dict:
    return {
        "header": {"stamp": {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9},
                   "frame_id": "r/odom"},
        "child_frame_id": "r/base_footprint",
        "pose": {"pose": {"position": {"x": x, "y": 0.0, "z": 0.0},
                          "orientation": {"x": 0.0, "y": 0.0, "z": np.sin(yaw / 2),
                                          "w": np.cos(yaw / 2)}},
                 "covariance": [0.0] * 36},
        "twist": {"twist": {"linear": {"x": 0.1, "y": 0.0, "z": 0.0},
                            "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                  "covariance": [0.0] * 36},
    }


def test_log_written_with_mcap_ros2_directly_is_read_in_time_order(tmp_path: Path) -> None:
    """Another tool's log: its own schema text, messages out of order within a chunk."""
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        odom = writer.register_msgdef("nav_msgs/msg/Odometry", schema_text("nav_msgs/Odometry"))
        led = writer.register_msgdef("vo_mrcl_msgs/msg/LedObservation",
                                     schema_text("vo_mrcl_msgs/LedObservation"))
        for stamp in (3, 1, 2):  # out of order, as the contract allows
            t = stamp * 10**8
            writer.write_message("/r/odom", odom, _odometry_dict(t, stamp * 0.1, 0.1 * stamp),
                                 log_time=t, publish_time=t)
        writer.write_message("/r/led", led, {
            "header": {"stamp": {"sec": 0, "nanosec": 150_000_000}, "frame_id": "r/camera_optical"},
            "led_id": 2, "position_world": {"x": 3.0, "y": 0.8, "z": 2.7},
            "position_camera": {"x": 0.0, "y": 0.0, "z": 2.5}, "u": 10.0, "v": 20.0,
            "radius": 5.0, "pixel_covariance": [1.0, 0, 0, 1.0], "position_covariance": [0.0] * 9,
        }, log_time=150_000_000, publish_time=150_000_000)
        writer.finish()
    with LogReader(path) as log:
        assert log.scenario_text() is None
        records = list(log.records())
    assert [r.stamp_ns for r in records] == [100_000_000, 150_000_000, 200_000_000, 300_000_000]
    assert isinstance(records[1], LedObservation) and records[1].led_id == 2
    assert records[3].x_m == pytest.approx(0.3) and records[3].yaw_rad == pytest.approx(0.3)


def test_log_written_by_rosbags_is_read(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    typestore.register(get_types_from_msg(schema_text("vo_mrcl_msgs/LedObservation"),
                                          "vo_mrcl_msgs/msg/LedObservation"))
    Header = typestore.types["std_msgs/msg/Header"]
    Time = typestore.types["builtin_interfaces/msg/Time"]
    Point = typestore.types["geometry_msgs/msg/Point"]
    Led = typestore.types["vo_mrcl_msgs/msg/LedObservation"]
    Pose = typestore.types["geometry_msgs/msg/Pose"]
    PoseStamped = typestore.types["geometry_msgs/msg/PoseStamped"]
    Quaternion = typestore.types["geometry_msgs/msg/Quaternion"]
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c_led = writer.add_connection("/robot1/led", Led.__msgtype__, typestore=typestore)
        c_gt = writer.add_connection("/robot1/ground_truth", PoseStamped.__msgtype__,
                                     typestore=typestore)
        for i in range(3):
            t = 1_000_000_000 + i * 100_000_000
            header = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9),
                            frame_id="robot1/camera_optical")
            msg = Led(header=header, led_id=3, position_world=Point(x=0.0, y=1.75, z=2.7),
                      position_camera=Point(x=0.1 * i, y=0.0, z=2.5), u=1000.0 + i, v=700.0,
                      radius=90.0, pixel_covariance=np.zeros(4), position_covariance=np.zeros(9))
            writer.write(c_led, t, typestore.serialize_cdr(msg, Led.__msgtype__))
            gt = PoseStamped(header=Header(stamp=header.stamp, frame_id="world"),
                             pose=Pose(position=Point(x=float(i), y=0.0, z=0.0),
                                       orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
            writer.write(c_gt, t, typestore.serialize_cdr(gt, PoseStamped.__msgtype__))
    files = list(bag.glob("*.mcap"))
    assert len(files) == 1
    with LogReader(files[0]) as log:
        records = list(log.records())
    leds = [r for r in records if isinstance(r, LedObservation)]
    truth = [r for r in records if isinstance(r, GroundTruth)]
    assert [r.u for r in leds] == [1000.0, 1001.0, 1002.0]
    assert leds[2].position_camera_m == pytest.approx((0.2, 0.0, 2.5))
    assert [r.position_m[0] for r in truth] == [0.0, 1.0, 2.0]


def test_unindexed_log_is_read_in_order(tmp_path: Path) -> None:
    """A log with no summary (e.g. a recorder that died) still reads, sorted by log time."""
    path = tmp_path / "noindex.mcap"
    with open(path, "wb") as f:
        writer = McapWriter(f, use_summary_offsets=False, index_types=IndexType.NONE,
                            use_statistics=False, repeat_channels=False, repeat_schemas=False)
        writer.start(profile="ros2", library="test")
        encode = serialize_dynamic("nav_msgs/msg/Odometry",
                                   schema_text("nav_msgs/Odometry"))["nav_msgs/msg/Odometry"]
        sid = writer.register_schema("nav_msgs/msg/Odometry", "ros2msg",
                                     schema_text("nav_msgs/Odometry").encode())
        cid = writer.register_channel("/r/odom", "cdr", sid)
        for stamp in (2, 1, 3):
            t = stamp * 10**8
            writer.add_message(cid, t, encode(_odometry_dict(t, float(stamp), 0.0)), t)
        writer.finish()
    with LogReader(path) as log:
        assert not log.has_index
        assert [r.x_m for r in log.records()] == [1.0, 2.0, 3.0]


def test_not_an_mcap_empty_and_directory(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path, fragment in ((text, "not an MCAP file"), (empty, "empty"),
                           (tmp_path, "is a directory"), (tmp_path / "x.mcap", "no such log")):
        with pytest.raises(LogError) as info:
            LogReader(path)
        assert str(path) in str(info.value) and fragment in str(info.value)
        assert "\n" not in str(info.value)


def test_wrong_schema_on_a_known_topic_names_it(tmp_path: Path) -> None:
    path = tmp_path / "wrong.mcap"
    with LogWriter(path) as log:
        log.write(GroundTruth("robot1", 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
                  topic="/robot1/odom")
    with LogReader(path) as log, pytest.raises(LogError) as info:
        list(log.records())
    assert "/robot1/odom" in str(info.value) and "nav_msgs/msg/Odometry" in str(info.value)


def test_writer_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError), LogWriter(path) as log:
        log.write(Odometry("r", 1, 0.0, 0.0, 0.0))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    _write_sample(path)
    before = path.read_bytes()
    with pytest.raises(LogWriteError, match="already exists"):
        LogWriter(path)
    assert path.read_bytes() == before


def test_fast_decoders_agree_with_the_generic_decoder(tmp_path: Path) -> None:
    """The struct-based decoders of the high-rate topics give what mcap_ros2's decoder gives."""
    from mcap_ros2.decoder import DecoderFactory

    from vo_mrcl import logio
    from vo_mrcl.cdr import FAST_DECODERS

    path = tmp_path / "log.mcap"
    _write_sample(path)
    factory = DecoderFactory()
    checked = set()
    with LogReader(path) as log:
        for schema, channel, message in log.raw_messages():
            robot, kind, ros_type = logio.parse_topic(channel.topic)
            if ros_type not in FAST_DECODERS:
                continue
            generic = logio.to_records(kind, robot, channel.topic,
                                        factory.decoder_for("cdr", schema)(message.data))[0]
            fast = FAST_DECODERS[ros_type](robot, message.data)
            if isinstance(fast, LedObservation) and fast.led_id == 0:
                assert generic.led_id == 0 and np.isnan(generic.u) and np.isnan(fast.u)
            else:
                assert fast == generic
            checked.add(ros_type)
    assert checked == set(FAST_DECODERS)


def _odometry_cdr(order: str, frame: str, child: str, stamp_ns: int, pose: tuple) -> bytes:
    """nav_msgs/Odometry in CDR of byte order ``order`` ('<' or '>'), written field by field
    (alignment counted after the 4-byte encapsulation header)."""
    body = b""

    def put(fmt: str, *values: object, align: int) -> None:
        nonlocal body
        body += b"\x00" * (-len(body) % align) + struct.pack(order + fmt, *values)

    for k, text in enumerate((frame, child)):
        if k == 0:
            put("iI", stamp_ns // 10**9, stamp_ns % 10**9, align=4)
        data = text.encode() + b"\x00"
        put("I", len(data), align=4)
        body += data
    x, y, yaw = pose
    put("7d", x, y, 0.0, 0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2), align=8)
    put("36d", *[0.0] * 36, align=8)
    put("6d", 0.2, 0.0, 0.0, 0.0, 0.0, -0.1, align=8)
    put("36d", *[0.0] * 36, align=8)
    return (b"\x00\x01" if order == "<" else b"\x00\x00") + b"\x00\x00" + body


@pytest.mark.parametrize("frame", ["r/odom", "robot12/odom", "ab"])
def test_fast_odometry_decoder_reads_either_byte_order(frame: str) -> None:
    from vo_mrcl.cdr import decode_odometry

    pose = (1.5, -2.25, 0.7)
    for order in "<>":
        rec = decode_odometry("r", _odometry_cdr(order, frame, frame + "_child", 3 * 10**9 + 7,
                                                 pose))
        assert (rec.stamp_ns, rec.x_m, rec.y_m, rec.v_mps, rec.w_radps) == (
            3 * 10**9 + 7, 1.5, -2.25, 0.2, -0.1)
        assert rec.yaw_rad == pytest.approx(0.7, abs=1e-12)
    with pytest.raises((struct.error, ValueError)):  # the reader's cue for the generic decoder
        decode_odometry("r", _odometry_cdr("<", frame, "c", 0, pose)[:-300])


def test_fast_odometry_decoder_reuses_a_layout_only_where_it_fits() -> None:
    from vo_mrcl.cdr import decode_odometry

    # Runs of one layout (all but the first message of a run take the kept layout), then
    # frame ids and byte orders alternating (none does): each message reads its own fields.
    frames = ("r/odom", "robot12/odom")
    cases = [(order, frame, k) for order in "<>" for frame in frames for k in range(3)]
    cases += [(order, frame, k) for k in range(3) for order in "<>" for frame in frames]
    for order, frame, k in cases:
        pose = (0.5 + k, -1.0 - k, 0.1 * k)
        rec = decode_odometry("r", _odometry_cdr(order, frame, "base", 10**9 * k + 3, pose))
        assert (rec.stamp_ns, rec.x_m, rec.y_m) == (10**9 * k + 3, 0.5 + k, -1.0 - k)
        assert rec.yaw_rad == pytest.approx(0.1 * k, abs=1e-12)
    good = _odometry_cdr("<", "r/odom", "base", 5, (1.0, 2.0, 0.3))
    decode_odometry("r", good)  # the kept layout is this one's
    with pytest.raises((struct.error, ValueError)):  # same layout, truncated
        decode_odometry("r", good[:-8])
    bad = good.replace(b"r/odom", b"r/\xffdom")  # same lengths, not UTF-8
    with pytest.raises(UnicodeDecodeError):
        decode_odometry("r", bad)


def test_fast_pose_decoder_reuses_a_layout_only_where_it_fits() -> None:
    from vo_mrcl.cdr import decode_pose_stamped

    def pose_cdr(frame: str, x: float) -> bytes:
        name = frame.encode() + b"\x00"
        body = struct.pack("<iII", 1, 2, len(name)) + name
        body += b"\x00" * (-len(body) % 8) + struct.pack("<7d", x, 2.0, 0.3, 0.0, 0.0, 0.0, 1.0)
        return b"\x00\x01\x00\x00" + body

    for k, frame in enumerate(["world", "world", "map", "world", "map"]):
        rec = decode_pose_stamped("r", pose_cdr(frame, float(k)))
        assert rec.stamp_ns == 10**9 + 2
        assert rec.position_m == (float(k), 2.0, 0.3)
        assert rec.quat_xyzw == (0.0, 0.0, 0.0, 1.0)
    with pytest.raises((struct.error, ValueError)):
        decode_pose_stamped("r", pose_cdr("map", 1.0)[:-1])


def test_fast_encoders_write_the_bytes_the_generic_encoder_writes() -> None:
    from vo_mrcl import logio
    from vo_mrcl.cdr import encode_led, encode_odometry, encode_pose_stamped
    from vo_mrcl.geometry import yaw_to_quat
    from vo_mrcl.schemas import ros2_name

    records = [r for r in _sample_records() if isinstance(r, Odometry | LedObservation |
                                                          GroundTruth)]
    assert len(records) == 6
    for record in records:
        short, message = logio._to_message(record)
        generic = serialize_dynamic(ros2_name(short), schema_text(short))[ros2_name(short)]
        if isinstance(record, Odometry):
            fast = encode_odometry(record, tuple(yaw_to_quat(record.yaw_rad)))
        elif isinstance(record, LedObservation):
            fast = encode_led(record)
        else:
            fast = encode_pose_stamped(record)
        assert fast == generic(message), short


def test_overlapping_chunks_merge_in_log_time_order(tmp_path: Path) -> None:
    """Small chunks whose log times overlap (each written out of order): messages come in
    log-time order."""
    rng = np.random.default_rng(4)
    times = [int(t) for t in np.arange(400) * 10_000_000 + rng.integers(0, 800_000_000, 400)]
    assert len(set(times)) == len(times)
    path = tmp_path / "overlap.mcap"
    with open(path, "wb") as f:
        writer = Ros2Writer(f, chunk_size=1500)
        odom = writer.register_msgdef("nav_msgs/msg/Odometry", schema_text("nav_msgs/Odometry"))
        for k, t in enumerate(times):
            writer.write_message(f"/r{k % 2}/odom", odom, _odometry_dict(t, 0.01 * k, 0.0),
                                 log_time=t, publish_time=k)
        writer.finish()
    with LogReader(path) as log:
        assert log.has_index
        order = [m.publish_time for _, _, m in log.raw_messages()]
        only = [m.publish_time for _, _, m in log.raw_messages(["/r1/odom"])]
    expected = np.argsort(times, kind="stable")
    assert order == expected.tolist()
    assert only == [k for k in expected.tolist() if k % 2 == 1]


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_every_chunk_compression_reads_the_same(tmp_path: Path, compression: str) -> None:
    """Chunks compressed as another recorder may choose, small enough that many are merged."""
    kind = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
            "zstd": CompressionType.ZSTD}[compression]
    path = tmp_path / f"{compression}.mcap"
    stamps = [int(t) for t in np.arange(1, 301) * 10_000_000]
    with open(path, "wb") as f:
        writer = Ros2Writer(f, chunk_size=2000, compression=kind)
        odom = writer.register_msgdef("nav_msgs/msg/Odometry", schema_text("nav_msgs/Odometry"))
        for k, t in enumerate(stamps):
            writer.write_message("/r/odom", odom, _odometry_dict(t, 0.01 * k, 0.002 * k),
                                 log_time=t, publish_time=t)
        writer.finish()
    with LogReader(path) as log:
        assert log.has_index
        records = list(log.records())
        assert not log.warnings
    assert [r.stamp_ns for r in records] == stamps
    assert [r.x_m for r in records] == pytest.approx([0.01 * k for k in range(300)])
    assert [r.yaw_rad for r in records] == pytest.approx([0.002 * k for k in range(300)])
