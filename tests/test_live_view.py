"""The Foxglove live view: a Foxglove WebSocket client (subprotocol foxglove.sdk.v1) connects,
subscribes, decodes the estimates live publishes, and gets the scene."""

from __future__ import annotations

import json
import struct
import time

import numpy as np
from shared import free_port
from test_live import ShiftedOdometry, odom_payload, sample
from websockets.sync.client import connect

from vo_mrcl.live import Live
from vo_mrcl.live_view import SCENE_TOPIC, ellipse_of, open_view
from vo_mrcl.ros2_zenoh import open_node

SUBPROTOCOL = "foxglove.sdk.v1"  # the SDK server's name for the Foxglove WebSocket protocol




def advertised(ws, topics: set[str], timeout_s: float = 10.0) -> dict[str, dict]:
    """The server's channel advertisements for ``topics``."""
    channels: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    while not topics <= set(channels) and time.monotonic() < deadline:
        message = ws.recv(timeout=timeout_s)
        if isinstance(message, str):
            body = json.loads(message)
            if body.get("op") == "advertise":
                channels |= {c["topic"]: c for c in body["channels"]}
    return channels


def messages(ws, count: int, timeout_s: float = 10.0) -> dict[int, list[bytes]]:
    """``count`` binary message-data frames, by subscription id."""
    got: dict[int, list[bytes]] = {}
    deadline = time.monotonic() + timeout_s
    while sum(map(len, got.values())) < count and time.monotonic() < deadline:
        frame = ws.recv(timeout=timeout_s)
        if isinstance(frame, bytes) and frame[0] == 0x01:  # message data
            sub, _stamp = struct.unpack_from("<IQ", frame, 1)
            got.setdefault(sub, []).append(frame[13:])
    return got


def test_a_foxglove_client_subscribes_and_decodes_estimates(paper):
    view = open_view(paper, free_port())
    node = open_node("vo_mrcl_live", [], [], None)
    estimator = ShiftedOdometry((1.0, 2.0, 0.5))
    live = Live(node, ["robot1", "robot2"], estimator, view=view)
    try:
        with connect(f"ws://127.0.0.1:{view.port}", subprotocols=[SUBPROTOCOL]) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            channels = advertised(ws, {"/robot1/pose", SCENE_TOPIC})
            assert channels["/robot1/pose"]["encoding"] == "json"
            assert channels[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 7, "channelId": channels["/robot1/pose"]["id"]},
                {"id": 8, "channelId": channels[SCENE_TOPIC]["id"]}]}))
            time.sleep(0.5)  # the subscription reaches the server
            t0 = 1_700_000_000_000_000_000
            for k in range(3):
                stamp = t0 + k * 10**8
                live.handle(sample("/robot1/odom", odom_payload("robot1", stamp,
                                                                (0.1 * k, 0.0, 0.0)), stamp))
            live.publish_periodic()
            got = messages(ws, 4)
    finally:
        view.close()
        node.close()
    poses = [json.loads(p) for p in got[7]]
    assert len(poses) == 3 and all(p["frame_id"] == "world" for p in poses)
    assert poses[-1]["timestamp"] == {"sec": 1_700_000_000, "nsec": 2 * 10**8}
    expected = estimator.estimate("robot1")
    assert abs(poses[-1]["pose"]["position"]["x"] - expected.x_m) < 1e-9
    assert abs(poses[-1]["pose"]["position"]["y"] - expected.y_m) < 1e-9
    assert len(got[8]) == 1 and len(got[8][0]) > 100  # the scene, protobuf-encoded


def test_covariance_ellipse_axes():
    major, minor, angle = ellipse_of(np.diag([0.04, 0.01, 0.1]))  # sigmas 0.2 m and 0.1 m
    assert np.isclose(major, 0.8) and np.isclose(minor, 0.4) and np.isclose(abs(angle), 0.0)
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s], [s, c]])
    cov = np.zeros((3, 3))
    cov[:2, :2] = R @ np.diag([0.09, 0.0025]) @ R.T
    major, minor, angle = ellipse_of(cov)
    assert np.isclose(major, 1.2) and np.isclose(minor, 0.2)
    assert np.isclose(np.cos(2 * (angle - 0.3)), 1.0)  # the axis, either direction
    assert ellipse_of(np.full((3, 3), np.nan)) is None
