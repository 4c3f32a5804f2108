"""End to end in separate processes over loopback: ``vo-mrcl play`` of a small generated
2-robot log -> ``vo-mrcl live`` -> a subscriber in the test; and TLS: a session with a
self-signed certificate generated here exchanges messages, a peer without the credentials
gets nothing in and nothing out."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap_ros2._dynamic import generate_dynamic
from shared import PAPER_SCENARIO, REPO, free_port, wait_until

from vo_mrcl.logio import LogReader
from vo_mrcl.ros2_zenoh import Received, open_node
from vo_mrcl.schemas import schema_text

INPUT_TOPICS = [f"/{robot}/{name}" for robot in ("robot1", "robot2")
                for name in ("odom", "led", "ground_truth")]






def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "vo_mrcl.cli", "--quiet", *args]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vo_mrcl.scenario import load_scenario
    from vo_mrcl.simulate import simulate

    path = tmp_path_factory.mktemp("live") / "two_robots_4s.mcap"
    simulate(load_scenario(PAPER_SCENARIO), path, protocol="moving", seed=5,
             detections_only=True, duration_s=4.0)
    return path


def payloads_by_topic(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    with LogReader(path) as reader:
        for _, channel, message in reader.raw_messages(INPUT_TOPICS):
            out.setdefault(channel.topic, []).append(message.data)
    return out


def status_values(received: list[Received]) -> dict[str, dict[str, str]]:
    """The newest /vo_mrcl/status: robot -> its key/values."""
    name = "diagnostic_msgs/msg/DiagnosticArray"
    decode = generate_dynamic(name, schema_text("diagnostic_msgs/DiagnosticArray"))[name]
    message = decode(received[-1].payload)
    return {s.hardware_id: {kv.key: kv.value for kv in s.values} for s in message.status}


def test_play_to_live_to_a_subscriber(tmp_path: Path, small_log: Path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    record = tmp_path / "recorded.mcap"
    live = subprocess.Popen(cli("live", "--scenario", str(PAPER_SCENARIO), "--listen", endpoint,
                                "--record", str(record), "--no-estimator"),
                            env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        listener = open_node("test_listener", [endpoint], [], None)
        statuses: list[Received] = []
        listener.subscribe("/vo_mrcl/status", "diagnostic_msgs/msg/DiagnosticArray",
                           statuses.append)
        assert wait_until(lambda: statuses, 30), "live never published a status"
        play = subprocess.run(cli("play", str(small_log), "--connect", endpoint, "--wait", "20",
                                  "--rate", "2"),
                              env=env(), capture_output=True, text=True, timeout=120)
        assert play.returncode == 0, play.stderr
        # A malformed payload from a stranger on the robot's topic: counted, never a crash.
        bad = listener.publisher("/robot1/odom", "nav_msgs/msg/Odometry")
        bad.put(b"\x00\x01\x00\x00not an odometry message")
        expected = payloads_by_topic(small_log)
        assert wait_until(lambda: status_values(statuses)["robot1"]["odom_malformed"] == "1", 10)
        values = status_values(statuses)
        for robot in ("robot1", "robot2"):
            assert values[robot]["odom_received"] == str(
                len(expected[f"/{robot}/odom"]) + (robot == "robot1"))
            assert values[robot]["led_received"] == str(len(expected[f"/{robot}/led"]))
            assert values[robot]["odom_duplicates"] == "0"
        listener.close()
    finally:
        live.send_signal(signal.SIGINT)
        out, err = live.communicate(timeout=30)
    assert live.returncode == 0, err
    assert "1 malformed" in out and "wrote" in out
    assert payloads_by_topic(record) == expected  # every input, byte for byte, in order
    check_rosbags_reads(record)


def check_rosbags_reads(path: Path) -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as bag:
        topics = {c.topic for c in bag.connections}
        n = sum(1 for conn, _, raw in bag.messages() if bag.deserialize(raw, conn.msgtype))
    assert set(INPUT_TOPICS) | {"/vo_mrcl/status"} <= topics and n > 0


# --- TLS -----------------------------------------------------------------------------------------


def make_certificates(folder: Path) -> None:
    """A self-signed CA and two leaf certificates it signs (server and client), for 127.0.0.1."""
    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "1", "-subj", "/CN=vo-mrcl test CA")
    (folder / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                    "basicConstraints=CA:FALSE\n")
    for name in ("server", "client"):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.csr", "-subj", "/CN=localhost")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "1", "-extfile", "ext.cnf")


def tls_config(path: Path, folder: Path, side: str, endpoint: str, credentials: bool) -> Path:
    """A Zenoh JSON5 configuration: ``side`` listen (mutual TLS required) or connect (with
    the client certificate if ``credentials``; without, a peer that trusts the server)."""
    tls: dict[str, object] = {"root_ca_certificate": str(folder / "ca.pem"),
                              "enable_mtls": side == "listen" or credentials}
    if side == "listen":
        tls |= {"listen_private_key": str(folder / "server.key"),
                "listen_certificate": str(folder / "server.pem")}
    elif credentials:
        tls |= {"connect_private_key": str(folder / "client.key"),
                "connect_certificate": str(folder / "client.pem")}
    path.write_text(json.dumps({
        "mode": "peer", "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": [endpoint] if side == "listen" else []},
        "connect": {"endpoints": [endpoint] if side == "connect" else []},
        "transport": {"link": {"tls": tls}}}))
    return path


def test_tls_session_exchanges_messages_and_a_stranger_gets_nothing(tmp_path: Path):
    make_certificates(tmp_path)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    base = open_node("vo_mrcl_live", [], [],
                     tls_config(tmp_path / "base.json5", tmp_path, "listen", endpoint, True))
    robot = open_node("robot", [], [],
                      tls_config(tmp_path / "robot.json5", tmp_path, "connect", endpoint, True))
    stranger = open_node("stranger", [], [], tls_config(
        tmp_path / "stranger.json5", tmp_path, "connect", endpoint, credentials=False))
    plain = open_node("plain", [endpoint.replace("tls/", "tcp/")], [], None)
    try:
        at_base: list[Received] = []
        base.subscribe("/robot1/odom", "nav_msgs/msg/Odometry", at_base.append)
        heard = {name: [] for name in ("robot", "stranger", "plain")}
        for name, node in (("robot", robot), ("stranger", stranger), ("plain", plain)):
            node.subscribe("/robot1/estimate", "geometry_msgs/msg/PoseWithCovarianceStamped",
                           heard[name].append)
        senders = {name: node.publisher("/robot1/odom", "nav_msgs/msg/Odometry")
                   for name, node in (("robot", robot), ("stranger", stranger), ("plain", plain))}
        estimate = base.publisher("/robot1/estimate",
                                  "geometry_msgs/msg/PoseWithCovarianceStamped")
        assert wait_until(estimate.has_subscribers, 20)
        time.sleep(1.0)  # time for the strangers to try (and fail) to connect
        for name, pub in senders.items():
            pub.put(name.encode())
        for _ in range(5):
            estimate.put(b"estimate")
        assert wait_until(lambda: len(heard["robot"]) == 5 and at_base, 10)
        time.sleep(0.5)
        assert [s.payload for s in at_base] == [b"robot"]
        assert heard["stranger"] == [] and heard["plain"] == []
    finally:
        for node in (plain, stranger, robot, base):
            node.close()


# --- estimates ----------------------------------------------------------------------------------


def estimates_of(received: list[Received]) -> dict[int, tuple[float, float]]:
    """stamp -> (x, y) of PoseWithCovarianceStamped payloads."""
    name = "geometry_msgs/msg/PoseWithCovarianceStamped"
    decode = generate_dynamic(name, schema_text("geometry_msgs/PoseWithCovarianceStamped"))[name]
    out = {}
    for sample in received:
        m = decode(sample.payload)
        out[m.header.stamp.sec * 10**9 + m.header.stamp.nanosec] = (
            m.pose.pose.position.x, m.pose.pose.position.y)
    return out


def test_live_estimates_match_the_streaming_estimator_and_online(tmp_path: Path,
                                                                 small_log: Path):
    import numpy as np

    from vo_mrcl.pipeline import online
    from vo_mrcl.records import LedObservation, Odometry
    from vo_mrcl.scenario import load_scenario
    from vo_mrcl.streaming import StreamingEstimator

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    live = subprocess.Popen(cli("live", "--scenario", str(PAPER_SCENARIO), "--listen", endpoint),
                            env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    got: dict[str, list[Received]] = {"robot1": [], "robot2": []}
    try:
        listener = open_node("test_listener", [endpoint], [], None)
        for robot, samples in got.items():
            listener.subscribe(f"/{robot}/estimate",
                               "geometry_msgs/msg/PoseWithCovarianceStamped", samples.append)
        statuses: list[Received] = []
        listener.subscribe("/vo_mrcl/status", "diagnostic_msgs/msg/DiagnosticArray",
                           statuses.append)
        assert wait_until(lambda: statuses, 30), "live never published a status"
        play = subprocess.run(cli("play", str(small_log), "--connect", endpoint, "--wait", "20"),
                              env=env(), capture_output=True, text=True, timeout=120)
        assert play.returncode == 0, play.stderr
        time.sleep(1.0)
        listener.close()
    finally:
        live.send_signal(signal.SIGINT)
        _, err = live.communicate(timeout=30)
    assert live.returncode == 0, err
    # The same messages in log order through the same estimator, in this process.
    offline = StreamingEstimator(load_scenario(PAPER_SCENARIO))
    expected: dict[str, dict[int, tuple[float, float]]] = {"robot1": {}, "robot2": {}}
    with LogReader(small_log) as reader:
        for record in reader.records(kinds={Odometry, LedObservation}):
            offline.add(record)
            if isinstance(record, Odometry):
                e = offline.estimate(record.robot)
                if np.isfinite(e.x_m):
                    expected[record.robot][e.stamp_ns] = (e.x_m, e.y_m)
    run = online(small_log, tmp_path / "online", figures=False)
    assert run is not None
    for robot in ("robot1", "robot2"):
        live_xy = estimates_of(got[robot])
        assert len(live_xy) > 0.8 * len(expected[robot]) > 0
        common = sorted(set(live_xy) & set(expected[robot]))
        assert len(common) > 0.8 * len(live_xy)
        gap = [np.hypot(*np.subtract(live_xy[t], expected[robot][t])) for t in common]
        assert max(gap) < 0.01, f"{robot}: live differs from the estimator by {max(gap):.4f} m"
        # Beside `vo-mrcl online`'s filtered estimate at its node times (within live's span).
        tum = np.loadtxt(tmp_path / "online" / "methods" / "online-filtered" / f"{robot}.tum")
        stamps = np.array(sorted(live_xy), float)
        xy = np.array([live_xy[t] for t in sorted(live_xy)])
        t_node = tum[:, 0] * 1e9
        inside = (t_node >= stamps[0]) & (t_node <= stamps[-1])
        assert inside.sum() > 10
        dx = np.interp(t_node[inside], stamps, xy[:, 0]) - tum[inside, 1]
        dy = np.interp(t_node[inside], stamps, xy[:, 1]) - tum[inside, 2]
        assert np.max(np.hypot(dx, dy)) < 0.01
