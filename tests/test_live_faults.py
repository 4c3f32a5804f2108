"""Faults a live fleet meets, with the streaming estimator: a robot's publisher restarted, a robot
silent for 10 s, a burst of duplicated and reordered messages, and `live` itself restarted
mid-run (in separate processes)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from shared import PAPER_SCENARIO, REPO, free_port

from vo_mrcl.live import STALE, Live
from vo_mrcl.logio import LogReader
from vo_mrcl.ros2_keys import Attachment
from vo_mrcl.ros2_zenoh import Received, open_node
from vo_mrcl.scenario import load_scenario
from vo_mrcl.streaming import PoseEstimate, StreamingEstimator

TOPICS = [f"/{r}/{n}" for r in ("robot1", "robot2") for n in ("odom", "led")]


@pytest.fixture(scope="module")
def log_20s(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vo_mrcl.simulate import simulate

    path = tmp_path_factory.mktemp("faults") / "two_robots_20s.mcap"
    simulate(load_scenario(PAPER_SCENARIO), path, protocol="moving", seed=7,
             detections_only=True, duration_s=20.0)
    return path


def messages(log: Path) -> list[tuple[str, bytes, int]]:
    with LogReader(log) as reader:
        return [(c.topic, m.data, m.log_time) for _, c, m in reader.raw_messages(TOPICS)]


class Recorder:
    """Collects what live publishes for each robot, through the estimator it wraps."""

    def __init__(self, estimator: StreamingEstimator) -> None:
        self.estimator = estimator
        self.published: dict[str, list[PoseEstimate]] = {"robot1": [], "robot2": []}

    @property
    def late(self) -> dict[str, int]:
        return self.estimator.late

    def add_odometry(self, odom) -> None:
        self.estimator.add_odometry(odom)

    def add_led(self, obs) -> None:
        self.estimator.add_led(obs)

    def estimate(self, robot: str) -> PoseEstimate:
        est = self.estimator.estimate(robot)
        if np.isfinite(est.x_m):
            self.published[robot].append(est)
        return est


@pytest.fixture
def live_of():
    node = open_node("vo_mrcl_live", [], [], None)
    made: list[Live] = []

    def make() -> tuple[Live, Recorder]:
        recorder = Recorder(StreamingEstimator(load_scenario(PAPER_SCENARIO)))
        live = Live(node, ["robot1", "robot2"], recorder, warn=lambda text: None)
        made.append(live)
        return live, recorder

    yield make
    node.close()


def feed(live: Live, items: list[tuple[str, bytes, int]], restarted_at_ns: int | None = None
         ) -> None:
    """Each message as it would arrive (at its stamp), from publishers whose GID is the topic's;
    robot1's publishers get new GIDs from ``restarted_at_ns`` on (a new driver process)."""
    for seq, (topic, payload, stamp) in enumerate(items, 1):
        new = restarted_at_ns is not None and stamp >= restarted_at_ns and "robot1" in topic
        gid = (topic + ("/new" if new else "")).encode().ljust(16, b".")[-16:]
        live.handle(Received(topic, topic, payload, Attachment(seq, stamp, gid), stamp))


def test_publisher_restart_is_reported_and_the_estimate_resumes(log_20s: Path, live_of):
    live, recorder = live_of()
    items = messages(log_20s)
    t_kill = items[0][2] + 8 * 10**9
    t_back = t_kill + 10**9  # robot1's driver is down for a second, then a new process
    down = [m for m in items if m[0].startswith("/robot1/") and t_kill <= m[2] < t_back]
    feed(live, [m for m in items if m not in down], restarted_at_ns=t_back)
    status = live._robot_status("robot1", items[-1][2])
    assert "/robot1/odom publisher restarted" in status["message"]
    assert live.state["robot1"].topics["odom"].restarts == 1
    assert live.state["robot2"].topics["odom"].restarts == 0
    resumed = [e for e in recorder.published["robot1"] if e.stamp_ns >= t_back]
    assert len(resumed) > 0.8 * 30 * (items[-1][2] - t_back) / 1e9
    assert resumed[-1].status == "ok"


def test_ten_seconds_of_silence_from_one_robot(log_20s: Path, live_of):
    live, recorder = live_of()
    items = messages(log_20s)
    t0 = items[0][2]
    quiet = (t0 + 5 * 10**9, t0 + 15 * 10**9)
    silent = [m for m in items if m[0].startswith("/robot2/") and quiet[0] <= m[2] < quiet[1]]
    feed(live, [m for m in items if m[2] < quiet[0] + 10**9 * 10 and m not in silent])
    at = quiet[0] + 10 * 10**9 - 1  # 10 s into the silence
    assert live._robot_status("robot2", at)["level"] == STALE
    assert "no message for" in live._robot_status("robot2", at)["message"]
    assert live._robot_status("robot1", at)["level"] == 0
    feed(live, [m for m in items if m[2] >= quiet[1]])
    assert live._robot_status("robot2", items[-1][2])["level"] == 0
    back = [e for e in recorder.published["robot2"] if e.stamp_ns >= quiet[1]]
    assert back and back[-1].status in ("ok", "degraded")
    robot1 = [e.stamp_ns for e in recorder.published["robot1"]]
    assert sum(quiet[0] <= s < quiet[1] for s in robot1) > 0.8 * 30 * 10  # robot1 carried on


def test_a_burst_of_duplicated_and_reordered_messages(log_20s: Path, live_of):
    items = messages(log_20s)
    t0 = items[0][2]
    burst = [k for k, m in enumerate(items) if t0 + 6 * 10**9 <= m[2] < t0 + 7 * 10**9]
    shuffled = list(items)
    lo, hi = burst[0], burst[-1] + 1
    rng = random.Random(3)
    window = items[lo:hi] * 2  # every message twice
    # Reordered by up to 100 ms: sorted by stamp plus a random delay.
    window.sort(key=lambda m: m[2] + rng.uniform(0, 1e8))
    shuffled[lo:hi] = window
    clean_live, clean = live_of()
    feed(clean_live, items)
    messy_live, messy = live_of()
    feed(messy_live, shuffled)
    duplicates = sum(h.duplicates for s in messy_live.state.values() for h in s.topics.values())
    assert duplicates == hi - lo
    values = {kv["key"]: kv["value"] for kv in messy_live._robot_status("robot1", 0)["values"]}
    assert values["odom_late"] == values["led_late"] == "0"  # reordered within the latency
    old = next(m for m in items if m[0] == "/robot1/odom")  # 20 s late, long out of the window
    before = messy_live.state["robot1"].topics["odom"].duplicates
    feed(messy_live, [old])
    values = {kv["key"]: kv["value"] for kv in messy_live._robot_status("robot1", 0)["values"]}
    assert values["odom_late"] == "1"  # the estimator's count, not taken for a duplicate
    assert messy_live.state["robot1"].topics["odom"].duplicates == before
    for robot in ("robot1", "robot2"):
        a, b = clean.published[robot][-1], messy.published[robot][-1]
        assert a.stamp_ns == b.stamp_ns
        assert np.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < 0.01




def test_live_restarted_mid_run(tmp_path: Path, log_20s: Path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def start_live(record: Path) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "vo_mrcl.cli", "--quiet", "live", "--scenario",
             str(PAPER_SCENARIO), "--listen", endpoint, "--record", str(record)],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    first = start_live(tmp_path / "first.mcap")
    time.sleep(1.0)
    play = subprocess.Popen(
        [sys.executable, "-m", "vo_mrcl.cli", "--quiet", "play", str(log_20s), "--connect",
         endpoint, "--wait", "30", "--rate", "1"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(8.0)
    first.send_signal(signal.SIGINT)
    _, err = first.communicate(timeout=30)
    assert first.returncode == 0, err
    second = start_live(tmp_path / "second.mcap")
    _, err = play.communicate(timeout=120)
    assert play.returncode == 0, err
    second.send_signal(signal.SIGINT)
    _, err = second.communicate(timeout=30)
    assert second.returncode == 0, err
    counts = []
    for name in ("first", "second"):
        with LogReader(tmp_path / f"{name}.mcap") as reader:
            counts.append({t.topic: t.message_count for t in reader.topics()})
    with LogReader(log_20s) as reader:
        expected = {t.topic: t.message_count for t in reader.topics() if t.topic in TOPICS}
    for topic, n in expected.items():
        got = counts[0].get(topic, 0) + counts[1].get(topic, 0)
        assert got > 0.7 * n, f"{topic}: {got} of {n} recorded across the restart"
        assert counts[1].get(topic, 0) > 0.1 * n  # the second live took over
    assert counts[0].get("/robot1/estimate", 0) > 0  # the first estimated before it stopped
    assert counts[1].get("/robot1/estimate", 0) > 0  # and the second estimates again
