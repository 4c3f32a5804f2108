"""Images through live's front-end workers (one process per robot): the LEDs they find are
the ones the front end finds in this process, they reach the estimator and the recording, a
busy worker drops (and counts) images, and a malformed image is counted, not fatal."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from shared import PAPER_SCENARIO

from vo_mrcl.live import Live
from vo_mrcl.live_frontend import Detections, FrontEnd
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.records import Image, LedObservation
from vo_mrcl.ros2_keys import Attachment
from vo_mrcl.ros2_zenoh import Received, open_node
from vo_mrcl.scenario import load_scenario

IMAGE_TOPICS = [f"/robot{k}/camera/image_raw/compressed" for k in (1, 2)]


@pytest.fixture(scope="module")
def image_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vo_mrcl.simulate import simulate

    path = tmp_path_factory.mktemp("images") / "two_robots_images.mcap"
    simulate(load_scenario(PAPER_SCENARIO), path, protocol="moving", seed=2, duration_s=1.0)
    return path


class Keeper:
    """A test estimator that keeps the LED observations it is given."""

    def __init__(self) -> None:
        self.leds: list[LedObservation] = []

    def add_odometry(self, odom) -> None:
        pass

    def add_led(self, obs: LedObservation) -> None:
        self.leds.append(obs)

    def estimate(self, robot: str) -> None:
        return None


def drain(live: Live, expected: int, timeout_s: float = 60.0) -> int:
    """Handle the workers' results as they come; the number of results handled."""
    done, deadline = 0, time.monotonic() + timeout_s
    while done < expected and time.monotonic() < deadline:
        try:
            item = live.queue.get(timeout=0.1)
        except Exception:
            continue
        live.handle(item)
        done += isinstance(item, Detections)
    return done


def test_images_are_detected_in_workers_like_in_process(tmp_path: Path, image_log: Path):
    from vo_mrcl.pipeline import image_detector

    scenario = load_scenario(PAPER_SCENARIO)
    with LogReader(image_log) as reader:
        images = [(c.topic, m.data) for _, c, m in reader.raw_messages(IMAGE_TOPICS)]
        records = [r for r in reader.records(kinds={Image})]
    assert len(images) >= 10
    detect = image_detector(scenario)
    expected = sorted((o.robot, o.stamp_ns, o.led_id, round(o.u, 6), round(o.v, 6))
                      for r in records for o in detect(r.robot, r))
    assert expected
    node = open_node("vo_mrcl_live", [], [], None)
    frontend = FrontEnd(scenario, max_pending=len(images))
    frontend.warm_up()
    keeper = Keeper()
    writer = LogWriter(tmp_path / "rec.mcap")
    live = Live(node, ["robot1", "robot2"], keeper, writer, frontend=frontend)
    try:
        now = time.time_ns()
        for seq, (topic, data) in enumerate(images, 1):
            live.handle(Received(topic, topic, data, Attachment(seq, now, b"i" * 16), now))
        junk = b"\x00\x01\x00\x00" + bytes(range(60))  # long enough to look like a header
        live.handle(Received(IMAGE_TOPICS[0], IMAGE_TOPICS[0], junk, None, now + 1))
        assert drain(live, len(images) + 1) == len(images) + 1
        status = live._own_status()
    finally:
        frontend.close()
        writer.close()
        node.close()
    got = sorted((o.robot, o.stamp_ns, o.led_id, round(o.u, 6), round(o.v, 6))
                 for o in keeper.leds)
    assert got == expected
    assert live.state["robot1"].topics["camera/image_raw/compressed"].malformed == 1
    values = {kv["key"]: kv["value"] for kv in status["values"]}
    assert float(values["frontend_latency_p50_ms"]) > 0
    with LogReader(tmp_path / "rec.mcap") as reader:
        counts = {t.topic: t.message_count for t in reader.topics()}
        recorded = [r for r in reader.records(kinds={LedObservation})]
    assert sum(counts[t] for t in IMAGE_TOPICS) == len(images)  # not the malformed one
    assert len(recorded) == len(expected)


def test_a_busy_worker_drops_images_and_counts_them(image_log: Path):
    scenario = load_scenario(PAPER_SCENARIO)
    with LogReader(image_log) as reader:
        images = [(c.topic, m.data) for _, c, m in reader.raw_messages(IMAGE_TOPICS[:1])]
    node = open_node("vo_mrcl_live", [], [], None)
    frontend = FrontEnd(scenario, max_pending=1)
    live = Live(node, ["robot1", "robot2"], Keeper(), frontend=frontend)
    try:
        now = time.time_ns()
        for topic, data in images[:4]:  # at once: the worker takes one, the rest find it busy
            live.handle(Received(topic, topic, data, None, now))
        dropped = live.state["robot1"].topics["camera/image_raw/compressed"].dropped
        assert drain(live, 4 - dropped) == 4 - dropped
    finally:
        frontend.close()
        node.close()
    assert dropped == 3 and frontend.dropped["robot1"] == 3


def test_a_foreign_image_publisher_is_reported_not_fatal() -> None:
    scenario = load_scenario(PAPER_SCENARIO)
    node = open_node("vo_mrcl_live", [], [], None)
    frontend = FrontEnd(scenario, max_pending=1)
    warnings: list[str] = []
    live = Live(node, ["robot1", "robot2"], Keeper(), warn=warnings.append, frontend=frontend)
    try:
        topic = "/robot1/camera/image_raw/compressed"
        live._on_foreign(topic, "0/robot1/camera/image_raw/compressed/other_msgs::Image_/RIHS01_0")
        live._report_foreign()
    finally:
        frontend.close()
        node.close()
    assert live.state["robot1"].topics["camera/image_raw/compressed"].foreign == 1
    assert [w for w in warnings if topic in w and "CompressedImage" in w]
