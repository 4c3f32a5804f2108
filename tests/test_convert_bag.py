"""vo_mrcl.convert.bag and ``vo-mrcl convert bag``: small ROS 1 and rosbag2 bags written with
rosbags, converted, read back with vo_mrcl's LogReader and, for copied topics, with rosbags' own
MCAP reader."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from shared import PAPER_SCENARIO
from typer.testing import CliRunner

from vo_mrcl.cli import app
from vo_mrcl.convert import bag as cb
from vo_mrcl.errors import ConversionError, ScenarioError
from vo_mrcl.logio import LogReader
from vo_mrcl.records import (
    CameraInfo,
    GroundTruth,
    Image,
    LedObservation,
    Odometry,
    StaticTransform,
)
from vo_mrcl.scenario import parse_scenario

LED_ROS1 = ("std_msgs/Header header\nuint32 led_id\ngeometry_msgs/Point position_world\n"
            "geometry_msgs/Point position_camera\nfloat64 u\nfloat64 v\nfloat64 radius\n"
            "float64[4] pixel_covariance\nfloat64[9] position_covariance\n")
T0 = 1_700_000_000_000_000_000
PNG = cv2.imencode(".png", np.arange(12, dtype=np.uint8).reshape(3, 4) * 20)[1].tobytes()
SCENARIO = PAPER_SCENARIO.read_text()


def _typestore(ros1: bool):
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(LED_ROS1, "vo_mrcl_msgs/msg/LedObservation"))
    store.register(get_types_from_msg("int32 x\nstring note\n", "my_msgs/msg/Foo"))
    if "tf2_msgs/msg/TFMessage" not in store.types:  # not in rosbags' ROS 1 Noetic store
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n",
                                          "tf2_msgs/msg/TFMessage"))
    return store


def _messages(store, ros1: bool, i: int) -> dict[str, tuple[str, object, int]]:
    """topic -> (type, message, bag time) for sample ``i``; header stamps 5 ms before bag time."""
    T = store.types
    stamp_ns = T0 + i * 100_000_000
    bag_ns = stamp_ns + 5_000_000

    def header(frame: str):
        time = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if ros1:
            return T["std_msgs/msg/Header"](seq=i, stamp=time, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=time, frame_id=frame)

    P, Q, V = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], \
        T["geometry_msgs/msg/Vector3"]
    yaw = 0.5 + 0.1 * i
    quat = Q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    pose = T["geometry_msgs/msg/Pose"](position=P(x=1.0 + i, y=2.0, z=0.0), orientation=quat)
    odom = T["nav_msgs/msg/Odometry"](
        header=header("odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V(x=0.2, y=0.0, z=0.0),
                                               angular=V(x=0.0, y=0.0, z=-0.1)),
            covariance=np.zeros(36)))
    gt = T["geometry_msgs/msg/PoseStamped"](header=header("map"), pose=pose)
    led = T["vo_mrcl_msgs/msg/LedObservation"](
        header=header("robot1/camera_optical"), led_id=3, position_world=P(x=0.0, y=1.75, z=2.7),
        position_camera=P(x=0.1 * i, y=0.2, z=2.5), u=1000.5 + i, v=700.25, radius=90.0,
        pixel_covariance=np.array([1.0, 0.0, 0.0, 2.0]),
        position_covariance=np.arange(9, dtype=float))
    raw = T["sensor_msgs/msg/Image"](header=header("cam"), height=3, width=4, encoding="mono8",
                                     is_bigendian=0, step=4,
                                     data=np.arange(12, dtype=np.uint8) + i)
    comp = T["sensor_msgs/msg/CompressedImage"](header=header("cam"), format="png",
                                                data=np.frombuffer(PNG, np.uint8))
    k = np.array([2500.0, 0, 1023.5, 0, 2500.0, 767.5, 0, 0, 1])
    info_fields = dict(header=header("cam"), height=1536, width=2048,
                       distortion_model="plumb_bob",
                       binning_x=0, binning_y=0,
                       roi=T["sensor_msgs/msg/RegionOfInterest"](
                           x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    arrays = {"d": np.array([0.01, 0.0, 0.0, 0.0, 0.0]), "k": k, "r": np.eye(3).ravel(),
              "p": np.zeros(12)}
    info_fields.update({(n.upper() if ros1 else n): a for n, a in arrays.items()})
    info = T["sensor_msgs/msg/CameraInfo"](**info_fields)
    tf = T["geometry_msgs/msg/TransformStamped"](
        header=header("robot1/base_footprint"), child_frame_id="robot1/camera_optical",
        transform=T["geometry_msgs/msg/Transform"](
            translation=V(x=0.0, y=0.0, z=0.2),
            rotation=Q(x=0.0, y=0.0, z=-0.7071068, w=0.7071068)))
    out = {
        "/r1/odom": ("nav_msgs/msg/Odometry", odom, bag_ns),
        "/vicon/robot1": ("geometry_msgs/msg/PoseStamped", gt, bag_ns),
        "/robot1/led": ("vo_mrcl_msgs/msg/LedObservation", led, bag_ns),
        "/robot1/camera/image_raw": ("sensor_msgs/msg/Image", raw, bag_ns),
        "/robot1/camera/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", comp, bag_ns),
        "/robot1/camera/camera_info": ("sensor_msgs/msg/CameraInfo", info, bag_ns),
        "/cam2/camera_info": ("sensor_msgs/msg/CameraInfo", info, bag_ns),  # copied, not a record
        "/chatter": ("std_msgs/msg/String", T["std_msgs/msg/String"](data=f"hello {i}"), bag_ns),
        "/foo": ("my_msgs/msg/Foo", T["my_msgs/msg/Foo"](x=i, note="n"), bag_ns),
    }
    if i == 0:
        out["/tf_static"] = ("tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](
            transforms=[tf]), bag_ns)
    return out


def write_ros1(path: Path, n: int = 3) -> None:
    from rosbags.rosbag1 import Writer

    store = _typestore(ros1=True)
    with Writer(path) as writer:
        conns = {}
        for i in range(n):
            for topic, (msgtype, msg, t) in _messages(store, True, i).items():
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
                writer.write(conns[topic], t, store.serialize_ros1(msg, msgtype))


def write_ros2(path: Path, storage: str, n: int = 3) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _typestore(ros1=False)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        for i in range(n):
            for topic, (msgtype, msg, t) in _messages(store, False, i).items():
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
                writer.write(conns[topic], t, store.serialize_cdr(msg, msgtype))


MAP = ["/r1/odom=/robot1/odom", "/vicon/robot1=/robot1/ground_truth", "/absent=/robot9/odom"]


def _check_log(out: Path, summary, foo_copied: bool) -> None:
    assert summary.unused_maps == ["/absent"]
    with LogReader(out) as log:
        assert list(parse_scenario(log.scenario_text()).names) == ["robot1", "robot2"]
        topics = {t.topic: t.message_count for t in log.topics()}
        records = list(log.records())
        raw_times = {(c.topic, m.log_time) for _, c, m in log.raw_messages()}
    assert "/r1/odom" not in topics and "/vicon/robot1" not in topics
    for topic in ("/robot1/odom", "/robot1/ground_truth", "/robot1/led", "/chatter",
                  "/robot1/camera/image_raw", "/robot1/camera/image_raw/compressed",
                  "/robot1/camera/camera_info"):
        assert topics[topic] == 3, topic
    assert topics["/tf_static"] == 1
    assert ("/foo" in topics) == foo_copied
    assert ("/foo" in summary.skipped) == (not foo_copied)
    stamps = [T0 + i * 100_000_000 for i in range(3)]

    def of(kind):
        return [r for r in records if isinstance(r, kind)]
    odom = of(Odometry)
    assert [r.stamp_ns for r in odom] == stamps  # header stamps, not bag times
    assert {("/robot1/odom", s) for s in stamps} <= raw_times
    assert all(r.robot == "robot1" for r in odom)
    assert [r.x_m for r in odom] == pytest.approx([1.0, 2.0, 3.0])
    assert [r.yaw_rad for r in odom] == pytest.approx([0.5, 0.6, 0.7])
    assert odom[0].v_mps == pytest.approx(0.2) and odom[0].w_radps == pytest.approx(-0.1)
    gt = of(GroundTruth)
    assert [r.pose[0] for r in gt] == pytest.approx([1.0, 2.0, 3.0])
    assert gt[2].pose[2] == pytest.approx(0.7)
    led = of(LedObservation)
    assert [r.u for r in led] == [1000.5, 1001.5, 1002.5]
    assert led[1].position_camera_m == pytest.approx((0.1, 0.2, 2.5))
    assert led[0].position_covariance == tuple(float(v) for v in range(9))
    assert led[0].pixel_covariance == (1.0, 0.0, 0.0, 2.0) and led[0].led_id == 3
    images = of(Image)
    raw = [r for r in images if not r.compressed]
    comp = [r for r in images if r.compressed]
    assert raw[1].grey().tolist() == (np.arange(12).reshape(3, 4) + 1).tolist()
    assert comp[0].grey().tolist() == (np.arange(12).reshape(3, 4) * 20).tolist()
    info = of(CameraInfo)
    assert info[0].k[0] == 2500.0 and info[0].k[5] == 767.5 and info[0].d[0] == 0.01
    assert (info[0].width, info[0].height) == (2048, 1536)
    tf = of(StaticTransform)
    assert len(tf) == 1 and tf[0].child_frame == "robot1/camera_optical"
    assert tf[0].translation_m == pytest.approx((0.0, 0.0, 0.2))
    # Copied topics, through an independent reader (rosbags reads the MCAP as a rosbag2 file).
    from rosbags.highlevel import AnyReader

    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections
                 if c.topic in ("/chatter", "/foo", "/cam2/camera_info")]
        texts = {}
        for c, t, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, c.msgtype)
            texts.setdefault(c.topic, []).append((t, msg))
    assert [m.data for _, m in texts["/chatter"]] == ["hello 0", "hello 1", "hello 2"]
    assert [t for t, _ in texts["/chatter"]] == [s + 5_000_000 for s in stamps]  # bag time
    infos = [m for _, m in texts["/cam2/camera_info"]]
    assert [m.header.stamp.nanosec for m in infos] == [s % 10**9 for s in stamps]
    assert infos[0].header.frame_id == "cam" and list(infos[0].k)[2] == 1023.5
    assert list(infos[0].d) == [0.01, 0.0, 0.0, 0.0, 0.0] and infos[0].width == 2048
    if foo_copied:
        assert [m.x for _, m in texts["/foo"]] == [0, 1, 2]


def test_ros1_bag(tmp_path: Path) -> None:
    bag = tmp_path / "in.bag"
    write_ros1(bag)
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "out.mcap"
    args = [str(bag), "--out", str(out), "--scenario", str(scenario)]
    for m in MAP:
        args += ["--map", m]
    result = CliRunner().invoke(app, ["--quiet", "convert", "bag", *args])
    assert result.exit_code == 0, result.output
    summary = cb.convert_bag([bag], tmp_path / "again.mcap", cb.parse_mappings(MAP), SCENARIO)
    assert summary.skipped == {"/foo": "my_msgs/msg/Foo"}
    _check_log(out, summary, foo_copied=False)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag2(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "bag2"
    write_ros2(bag, storage)
    out = tmp_path / "out.mcap"
    summary = cb.convert_bag([bag], out, cb.parse_mappings(MAP), SCENARIO)
    _check_log(out, summary, foo_copied=True)
    assert summary.converted >= {"/robot1/odom", "/tf_static", "/robot1/led"}
    assert "/chatter" in summary.copied


def test_errors(tmp_path: Path) -> None:
    bag = tmp_path / "in.bag"
    write_ros1(bag, n=1)
    with pytest.raises(ConversionError, match="remap it with --map"):
        cb.convert_bag([bag], tmp_path / "x.mcap", {"/chatter": "/robot1/odom"})
    assert not (tmp_path / "x.mcap").exists()
    with pytest.raises(ConversionError, match="no such bag"):
        cb.convert_bag([tmp_path / "missing.bag"], tmp_path / "y.mcap")
    (tmp_path / "x.toml").write_text("")
    with pytest.raises(ConversionError, match=r"not a \.bag file"):
        cb.convert_bag([tmp_path / "x.toml"], tmp_path / "y.mcap")
    with pytest.raises(ConversionError, match="/old/topic=/new/topic"):
        cb.parse_mappings(["chatter=/x"])
    with pytest.raises(ScenarioError, match="camera"):
        cb.convert_bag([bag], tmp_path / "z.mcap", scenario_text="[camera]\n")


def test_cli_error_is_one_line_exit_2(tmp_path: Path) -> None:
    missing = tmp_path / "missing.bag"
    result = CliRunner().invoke(app, ["--quiet", "convert", "bag", str(missing), "--out",
                                      str(tmp_path / "o.mcap"), "--map", "/a=/b"])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and str(missing) in lines[0] and "no such bag" in lines[0]
    assert "Traceback" not in result.output and not (tmp_path / "o.mcap").exists()
    result = CliRunner().invoke(app, ["--quiet", "convert", "bag", str(missing), "--out",
                                      str(tmp_path / "o.mcap"), "--map", "chatter=/x"])
    assert result.exit_code == 2 and "--map 'chatter=/x'" in result.output


def test_missing_rosbags_names_the_extra(tmp_path: Path, monkeypatch) -> None:
    bag = tmp_path / "in.bag"
    write_ros1(bag, n=1)
    monkeypatch.setitem(sys.modules, "rosbags", None)  # `import rosbags` now fails
    result = CliRunner().invoke(app, ["--quiet", "convert", "bag", str(bag), "--out",
                                      str(tmp_path / "o.mcap")])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "needs the rosbags package" in result.output
    assert "pip install 'vo-mrcl[bag]'" in result.output
    assert not (tmp_path / "o.mcap").exists()
