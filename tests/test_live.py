"""Live I/O in one process: Zenoh sessions as ROS 2 nodes (keys, attachments, tokens) and the
receiving loop's handling of each sample (duplicates, malformed payloads, restarts, silence,
estimates, /tf and the recording), over real sessions on loopback."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from shared import free_port, wait_until

from vo_mrcl.cdr import encode_led, encode_odometry
from vo_mrcl.geometry import se2_compose, yaw_to_quat
from vo_mrcl.live import STALE, WARN, Live, LiveSettings
from vo_mrcl.logio import LogReader
from vo_mrcl.records import LedObservation, Odometry
from vo_mrcl.ros2_keys import Attachment, Node, Qos, topic_key
from vo_mrcl.ros2_zenoh import LiveError, Received, open_node, session_config
from vo_mrcl.streaming import PoseEstimate


def odom_payload(robot: str, stamp_ns: int, pose: tuple[float, float, float]) -> bytes:
    record = Odometry(robot, stamp_ns, *pose)
    return encode_odometry(record, tuple(yaw_to_quat(pose[2])))


@pytest.fixture
def pair():
    """Two nodes on loopback: ``robot`` connects to ``base``, which listens."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    base = open_node("vo_mrcl_live", [], [endpoint], None)
    robot = open_node("robot_driver", [endpoint], [], None)
    yield base, robot
    robot.close()
    base.close()


def test_sessions_listen_only_where_told_without_multicast(tmp_path: Path):
    config, warnings = session_config([], ["tcp/127.0.0.1:7447"], None)
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert warnings == []
    config, _ = session_config(["tcp/127.0.0.1:7447"], [], None)
    assert json.loads(config.get_json("listen/endpoints")) == []  # not Zenoh's every interface
    _, warnings = session_config([], ["tcp/0.0.0.0:7447", "tls/0.0.0.0:7448"], None)
    assert len(warnings) == 1 and "tcp/0.0.0.0:7447" in warnings[0] and "TLS" in warnings[0]
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(LiveError, match=r"zenoh\.json5"):
        session_config([], [], bad)


def test_node_publishes_on_rmw_zenoh_keys_with_attachments_and_tokens(pair):
    base, robot = pair
    got: list[zenoh.Sample] = []
    sub = base.session.declare_subscriber("0/robot1/odom/**", got.append)
    pub = robot.publisher("/robot1/odom", "nav_msgs/msg/Odometry")
    assert wait_until(pub.has_subscribers)
    for k in range(3):
        pub.put(odom_payload("robot1", 10 + k, (k, 0.0, 0.0)))
    assert wait_until(lambda: len(got) == 3)
    sub.undeclare()
    assert {str(s.key_expr) for s in got} == {topic_key("/robot1/odom", "nav_msgs/msg/Odometry")}
    attachments = [Attachment.decode(s.attachment.to_bytes()) for s in got]
    assert [a.sequence_number for a in attachments] == [1, 2, 3]
    assert len({a.gid for a in attachments}) == 1
    assert all(abs(a.source_stamp_ns - time.time_ns()) < 10e9 for a in attachments)
    tokens = {str(r.ok.key_expr) for r in base.session.liveliness().get("@ros2_lv/0/**")}
    node = Node(str(robot.session.zid()), "robot_driver")
    assert node.token() in tokens
    assert node.endpoint_token("MP", 1, "/robot1/odom", "nav_msgs/msg/Odometry", Qos()) in tokens


def test_samples_of_another_type_hash_are_reported_not_taken(pair):
    base, robot = pair
    taken: list[Received] = []
    foreign: list[tuple[str, str]] = []
    base.subscribe("/robot1/odom", "nav_msgs/msg/Odometry", taken.append,
                   lambda topic, key: foreign.append((topic, key)))
    other = topic_key("/robot1/odom", "nav_msgs/msg/Odometry", rihs01="RIHS01_" + "0" * 64)
    good = robot.publisher("/robot1/odom", "nav_msgs/msg/Odometry")
    assert wait_until(good.has_subscribers)
    robot.session.put(other, b"whatever")
    good.put(odom_payload("robot1", 5, (0.0, 0.0, 0.0)))
    assert wait_until(lambda: taken and foreign)
    assert foreign == [("/robot1/odom", other)]
    assert len(taken) == 1 and taken[0].attachment.sequence_number == 1


class ShiftedOdometry:
    """A test estimator that believes each robot's odom frame is at ``T_world_odom`` and
    keeps every message it is given: what live publishes must follow from what it returns."""

    def __init__(self, T_world_odom: tuple[float, float, float]) -> None:
        self.T_world_odom = np.asarray(T_world_odom)
        self.odometry: dict[str, Odometry] = {}
        self.leds: list[LedObservation] = []

    def add_odometry(self, odom: Odometry) -> None:
        self.odometry[odom.robot] = odom

    def add_led(self, obs: LedObservation) -> None:
        self.leds.append(obs)

    def estimate(self, robot: str) -> PoseEstimate | None:
        odom = self.odometry.get(robot)
        if odom is None:
            return None
        x, y, yaw = se2_compose(self.T_world_odom, odom.pose)
        return PoseEstimate(robot, odom.stamp_ns, float(x), float(y), float(yaw),
                            np.diag([0.01, 0.02, 0.03]), "ok")


def sample(topic: str, payload: bytes, arrival_ns: int, gid: bytes = b"a" * 16,
           seq: int = 1) -> Received:
    return Received(topic, topic, payload, Attachment(seq, arrival_ns, gid), arrival_ns)


def test_each_sample_is_checked_recorded_estimated_and_published(tmp_path: Path):
    from vo_mrcl.logio import LogWriter

    node = open_node("vo_mrcl_live", [], [], None)
    warnings: list[str] = []
    estimator = ShiftedOdometry((2.0, 1.0, 0.5))
    writer = LogWriter(tmp_path / "rec.mcap")
    live = Live(node, ["robot1", "robot2"], estimator, writer,
                LiveSettings(stale_after_s=1.0), warnings.append)
    t0 = 1_000_000_000_000
    odom = [odom_payload("robot1", t0 + k * 10**8, (0.1 * k, 0.0, 0.05 * k)) for k in range(5)]
    led = encode_led(LedObservation("robot1", t0, 3, (0.0, 1.75, 2.7), (0.1, 0.2, 2.5),
                                    1000.0, 700.0, 30.0))
    live.handle(sample("/robot1/odom", odom[0], t0))
    live.handle(sample("/robot1/odom", odom[0], t0))  # a duplicate
    for k in range(3):
        live.handle(sample("/robot1/odom", b"\x00\x01\x00\x00garbage" * k, t0))  # malformed
    live.handle(sample("/robot1/led", led, t0))
    live.handle(sample("/robot1/odom", odom[1], t0 + 10**8))
    live.handle(sample("/robot1/odom", odom[2], t0 + 2 * 10**8, gid=b"b" * 16))  # restarted
    live.handle(sample("/robot2/odom", odom_payload("robot2", t0, (0, 0, 0)), t0 + 2 * 10**9))
    health = live.state["robot1"].topics["odom"]
    assert (health.received, health.duplicates, health.malformed, health.restarts) == (7, 1, 3, 1)
    assert [w for w in warnings if "malformed" in w] and \
        len([w for w in warnings if "malformed" in w]) == 1
    assert len(estimator.leds) == 1 and estimator.leds[0].led_id == 3
    assert [w for w in warnings if "/robot2" in w and "+2.000 s" in w]  # stamp vs arrival
    statuses = [live._robot_status(r, t0 + 2 * 10**9 + 10**8) for r in ("robot1", "robot2")]
    assert statuses[0]["level"] == STALE and "restarted" in statuses[0]["message"]
    assert statuses[1]["level"] == 0
    live.handle(sample("/robot1/odom", odom[3], t0 + 2 * 10**9, gid=b"c" * 16))
    assert live._robot_status("robot1", t0 + 2 * 10**9)["level"] == WARN
    live.publish_periodic()
    writer.close()
    node.close()
    check_recording(tmp_path / "rec.mcap", estimator.T_world_odom)


def check_recording(path: Path, T_world_odom: np.ndarray) -> None:
    """Inputs as received (minus the duplicate and the malformed ones), estimates that are the
    test estimator's, /tf = T_world_odom, and a path: read back by our reader and rosbags."""
    from rosbags.highlevel import AnyReader

    with LogReader(path) as reader:
        odom = [r for r in reader.records(kinds={Odometry})]
        counts = {t.topic: t.message_count for t in reader.topics()}
    assert len([o for o in odom if o.robot == "robot1"]) == 4
    assert counts["/robot1/estimate"] == 4 and counts["/robot1/led"] == 1
    assert counts["/robot1/path"] == 1 and counts["/vo_mrcl/status"] == 1
    with AnyReader([path]) as bag:
        messages = {}
        for conn, _, raw in bag.messages():
            messages.setdefault(conn.topic, []).append(bag.deserialize(raw, conn.msgtype))
    last = messages["/robot1/estimate"][-1].pose
    expected = se2_compose(T_world_odom, [0.3, 0.0, 0.15])
    assert math.isclose(last.pose.position.x, expected[0], abs_tol=1e-9)
    assert math.isclose(last.pose.position.y, expected[1], abs_tol=1e-9)
    assert last.covariance[0] == 0.01 and last.covariance[7] == 0.02 and \
        last.covariance[35] == 0.03
    tf = messages["/tf"][-1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("world", "robot1/odom")
    assert math.isclose(tf.transform.translation.x, T_world_odom[0], abs_tol=1e-9)
    assert math.isclose(tf.transform.translation.y, T_world_odom[1], abs_tol=1e-9)
    assert math.isclose(2 * math.atan2(tf.transform.rotation.z, tf.transform.rotation.w),
                        T_world_odom[2], abs_tol=1e-9)
    assert len(messages["/robot1/path"][-1].poses) == 4
    status = messages["/vo_mrcl/status"][-1].status
    values = {kv.key: kv.value for kv in status[0].values}
    assert values["odom_malformed"] == "3" and values["odom_duplicates"] == "1"
    own = {kv.key: kv.value for kv in status[-1].values}
    assert status[-1].name == "vo_mrcl/live" and own["dropped_overload"] == "0"
    assert float(own["latency_p99_ms"]) >= float(own["latency_p50_ms"]) >= 0
