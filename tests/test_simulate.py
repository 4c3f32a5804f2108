"""The simulator: odometry exactness and drift, protocols, detections, dropout, determinism, and
its logs read back by vo_mrcl's reader and by rosbags (an independent reader)."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from shared import GRAPHS

from vo_mrcl.errors import LogWriteError, ScenarioError
from vo_mrcl.geometry import se2_between, se2_compose
from vo_mrcl.logio import LogReader
from vo_mrcl.records import GroundTruth, Image, LedObservation, Odometry
from vo_mrcl.render import project_led
from vo_mrcl.scenario import load_scenario, parse_scenario
from vo_mrcl.simulate import (
    MAX_LINEAR_MPS,
    Trajectory,
    integrate_arc,
    odometry_track,
    simulate,
)


def with_sim(scenario, **settings):
    return replace(scenario, simulation=replace(scenario.simulation, **settings))


def read(path, kind, robot=None):
    with LogReader(path) as log:
        return [r for r in log.records(kinds={kind}, robots=[robot] if robot else None)]


def raw_bytes(path):
    with LogReader(path) as log:
        return [(c.topic, m.log_time, bytes(m.data)) for _, c, m in log.raw_messages()]


# --- odometry ----------------------------------------------------------------------------------


def test_noise_free_odometry_reproduces_ground_truth(tmp_path, paper):
    out = tmp_path / "run.mcap"
    simulate(paper, out, protocol="moving", duration_s=12.0, detections_only=True, seed=4)
    for robot in paper.names:
        odom = read(out, Odometry, robot)
        truth = read(out, GroundTruth, robot)
        assert [o.stamp_ns for o in odom] == [g.stamp_ns for g in truth]
        first = odom[0]
        assert (first.x_m, first.y_m, first.yaw_rad, first.v_mps, first.w_radps) == (0, 0, 0, 0, 0)
        assert odom[5].v_mps == 0.0  # at rest at the start (contract rule 12)
        gt = np.array([g.pose for g in truth])
        rel = se2_between(gt[0], gt)
        pose = np.array([o.pose for o in odom])
        assert np.max(np.hypot(*(pose[:, :2] - rel[:, :2]).T)) < 1e-9
        assert np.max(np.abs(np.angle(np.exp(1j * (pose[:, 2] - rel[:, 2]))))) < 1e-9
        # The twist of message k is the mean (v, w) since message k-1: integrating it as arcs
        # gives the same poses.
        integrated = [(0.0, 0.0, 0.0)]
        for prev, cur in itertools.pairwise(odom):
            dt = (cur.stamp_ns - prev.stamp_ns) * 1e-9
            integrated.append(integrate_arc(integrated[-1], cur.v_mps * dt, cur.w_radps * dt))
        assert np.max(np.abs(np.array(integrated)[:, :2] - rel[:, :2])) < 1e-9
        assert np.ptp(gt[:, 0]) + np.ptp(gt[:, 1]) > 0.2  # the robots did move


def test_trajectory_respects_turtlebot_limits(tmp_path, paper):
    out = tmp_path / "run.mcap"
    simulate(paper, out, protocol="moving", duration_s=20.0, detections_only=True, seed=2)
    odom = read(out, Odometry, "robot1")
    v = np.array([o.v_mps for o in odom])
    w = np.array([o.w_radps for o in odom])
    assert np.all(np.abs(v) + np.abs(w) * 0.08 <= MAX_LINEAR_MPS + 1e-9)
    dt = 1.0 / paper.simulation.odom_rate_hz
    assert np.max(np.abs(np.diff(v))) / dt <= 0.5 + 1e-6


def straight_line(distance_m, dt=1 / 30):
    traj = Trajectory((0.0, 0.0, 0.0), dt)
    traj.rest(5)
    traj.drive_to(distance_m, 0.0, 0.2, 10000)
    return traj


def test_wheel_radius_error_scales_distance(paper):
    traj = straight_line(1.0)
    assert traj.pose[0] == pytest.approx(1.0, abs=0.003)
    sim = replace(paper.simulation, wheel_radius_error_left=0.01, wheel_radius_error_right=0.01)
    poses, _ = odometry_track(traj, sim, np.random.default_rng(0))
    assert poses[-1][0] == pytest.approx(1.01 * traj.pose[0], rel=1e-9)
    # Unequal radii: left 1 % larger turns the odometry right by (dsR - dsL) / L.
    sim = replace(paper.simulation, wheel_radius_error_left=0.01)
    poses, _ = odometry_track(traj, sim, np.random.default_rng(0))
    assert poses[-1][2] == pytest.approx(-0.01 * traj.pose[0] / 0.160, rel=1e-6)


def test_separation_error_scales_turns(paper):
    traj = Trajectory((0.0, 0.0, 0.0), 1 / 30)
    for target in (1.5, 3.0, -2.0):
        traj.turn_to(target, 10000)
    turned = sum(d[1] for d in traj.delta)
    sim = replace(paper.simulation, wheel_separation_error=0.05)
    poses, _ = odometry_track(traj, sim, np.random.default_rng(0))
    odom_turned = sum(t[1] for t in odometry_track(traj, sim, np.random.default_rng(0))[1]) / 30
    assert odom_turned == pytest.approx(turned / 1.05, rel=1e-9)
    assert abs(poses[-1][0]) < 1e-12  # turning in place does not translate


def test_radius_error_in_a_log_gives_the_expected_drift(tmp_path, paper):
    scenario = with_sim(paper, wheel_radius_error_left=0.01, wheel_radius_error_right=0.01)
    out = tmp_path / "run.mcap"
    simulate(scenario, out, protocol="moving", duration_s=15.0, detections_only=True, seed=1)
    odom = np.array([o.pose for o in read(out, Odometry, "robot1")])
    gt = np.array([g.pose for g in read(out, GroundTruth, "robot1")])
    length_odom = np.sum(np.hypot(*np.diff(odom[:, :2], axis=0).T))
    length_true = np.sum(np.hypot(*np.diff(gt[:, :2], axis=0).T))
    assert length_odom / length_true == pytest.approx(1.01, abs=1e-4)


def test_odometry_noise_and_gyro_change_the_track(paper):
    traj = straight_line(0.5)
    clean, _ = odometry_track(traj, paper.simulation, np.random.default_rng(0))
    noisy, _ = odometry_track(traj, replace(paper.simulation, wheel_noise_per_sqrt_m=0.01),
                              np.random.default_rng(0))
    assert 1e-6 < abs(noisy[-1][2] - clean[-1][2]) < 0.5
    sim = replace(paper.simulation, heading_source="gyro", gyro_bias_rad_s=0.01)
    gyro, _ = odometry_track(traj, sim, np.random.default_rng(0))
    duration = traj.steps / 30
    assert gyro[-1][2] == pytest.approx(0.01 * duration, rel=1e-6)
    ticks, _ = odometry_track(traj, replace(paper.simulation, encoder_ticks_per_rev=4096),
                              np.random.default_rng(0))
    # Quantization error is below one tick of wheel travel.
    assert abs(ticks[-1][0] - clean[-1][0]) <= 2 * math.pi * 0.033 / 4096 + 1e-12


# --- placement -----------------------------------------------------------------------------------


def test_relative_pose_perturbation(tmp_path, paper):
    exact = simulate(with_sim(paper, relative_pose_perturbation=False), tmp_path / "a.mcap",
                     protocol="moving", duration_s=2.0, detections_only=True)
    nominal = paper.robot("robot2").initial_relative_pose.T_ref_odom
    expected = se2_compose(np.array(paper.simulation.start_pose_world), nominal)
    np.testing.assert_allclose(exact.start_poses_world["robot2"], expected, atol=1e-12)
    diffs = []
    summaries = []
    for seed in range(8):
        s = simulate(paper, tmp_path / f"p{seed}.mcap", protocol="moving", duration_s=1.0,
                     detections_only=True, seed=seed)
        summaries.append(s)
        diffs.append(np.array(s.true_relative_poses["robot2"]) - nominal)
    diffs = np.abs(np.array(diffs))
    assert np.all(diffs.max(axis=0) > 0)
    assert np.all(diffs.max(axis=0) < 5 * np.array([0.01, 0.01, 0.0175]))
    # Ground truth starts where the summary says.
    gt = read(tmp_path / "p0.mcap", GroundTruth, "robot2")[0]
    np.testing.assert_allclose(gt.pose, summaries[0].start_poses_world["robot2"], atol=1e-12)


# --- protocols and detections --------------------------------------------------------------------


def test_static_protocol_35_points_6_captures(tmp_path, paper):
    out = tmp_path / "static.mcap"
    summary = simulate(paper, out, protocol="static", detections_only=True, seed=0)
    assert summary.capture_count["robot1"] == 35 * 6
    assert summary.capture_count["robot2"] == 35 * 6
    leds1 = read(out, LedObservation, "robot1")
    leds2 = read(out, LedObservation, "robot2")
    assert len(leds1) == 210 and {o.led_id for o in leds1} == {3}  # robot1 sees LED 3 only
    assert len(leds2) == 210 and {o.led_id for o in leds2} == {2}  # robot2 sees LED 2 only
    assert [o.stamp_ns for o in leds1] == [o.stamp_ns for o in leds2]  # shared instants
    # 35 distinct stops, each held for its 6 captures.
    gt = read(out, GroundTruth, "robot1")
    stamps = np.array([g.stamp_ns for g in gt])
    poses = np.array([g.pose for g in gt])
    stops = []
    for obs in leds1:
        k = np.searchsorted(stamps, obs.stamp_ns)
        stops.append(poses[k])
    stops = np.round(np.array(stops), 6)
    assert len({tuple(p) for p in stops}) == 35
    assert summary.counts["/robot1/odom"] == summary.counts["/robot2/odom"] == len(gt)


def test_detections_are_within_noise_of_the_projection(tmp_path, paper):
    sigma = 0.5
    scenario = with_sim(paper, static_points=4, static_captures=6, pixel_noise_px=sigma)
    out = tmp_path / "det.mcap"
    simulate(scenario, out, protocol="static", detections_only=True, seed=3)
    residuals = []
    for name in paper.names:
        cam = paper.robot(name).camera
        gt = read(out, GroundTruth, name)
        stamps = np.array([g.stamp_ns for g in gt])
        for obs in read(out, LedObservation, name):
            pose = gt[np.searchsorted(stamps, obs.stamp_ns)].pose  # robots stand still
            p = project_led(cam, paper.leds[obs.led_id], pose)
            residuals.append((obs.u - p.u, obs.v - p.v))
            assert obs.radius_px == pytest.approx(p.radius_px, abs=1e-6)
            np.testing.assert_allclose(obs.pixel_covariance, [sigma**2, 0, 0, sigma**2])
            assert obs.position_world_m == paper.leds[obs.led_id].position_world_m
            # position_camera from the noisy pixel at the known depth.
            depth = obs.position_camera_m[2]
            assert depth == pytest.approx(2.5)
            uv = cam.project(np.array(obs.position_camera_m))
            np.testing.assert_allclose(uv, [obs.u, obs.v], atol=1e-6)
            assert obs.frame_id == f"{name}/camera_optical"
    r = np.array(residuals)
    assert len(r) == 2 * 4 * 6
    assert np.max(np.abs(r)) < 5 * sigma
    assert np.std(r) == pytest.approx(sigma, rel=0.3)


def test_moving_detections_use_the_pose_at_the_pixel_time(tmp_path, paper):
    scenario = with_sim(paper, pixel_noise_px=0.0)
    out = tmp_path / "mov.mcap"
    simulate(scenario, out, protocol="moving", duration_s=8.0, detections_only=True, seed=5)
    cam = paper.robot("robot1").camera
    gt = read(out, GroundTruth, "robot1")
    stamps = np.array([g.stamp_ns for g in gt])
    poses = np.array([g.pose for g in gt])
    worst = 0.0
    for obs in read(out, LedObservation, "robot1"):
        t = obs.stamp_ns + int((obs.v * cam.row_time_s + 0.5 * cam.exposure_s) * 1e9)
        k = np.searchsorted(stamps, t) - 1
        a = (t - stamps[k]) / (stamps[k + 1] - stamps[k])
        dyaw = math.remainder(poses[k + 1, 2] - poses[k, 2], 2 * math.pi)
        pose = poses[k] + a * np.array([*(poses[k + 1, :2] - poses[k, :2]), dyaw])
        p = project_led(cam, paper.leds[obs.led_id], pose)
        worst = max(worst, math.hypot(obs.u - p.u, obs.v - p.v))
    assert worst < 0.05  # linear interpolation of a 33 ms arc vs the exact pose


def test_dropout_windows_have_no_led(tmp_path, paper):
    scenario = with_sim(paper, dropout_period_s=4.0)
    out = tmp_path / "drop.mcap"
    summary = simulate(scenario, out, protocol="moving", duration_s=12.0, detections_only=True,
                       dropout_fraction=0.25, seed=0)
    start_ns = round(paper.simulation.start_time_s * 1e9)
    obs = read(out, LedObservation)
    phases = np.array([((o.stamp_ns - start_ns) * 1e-9) % 4.0 for o in obs])
    assert np.all(phases < 3.0 - 1e-9)
    assert len(obs) > 0.6 * sum(summary.capture_count.values())


def test_excursions_hide_the_leds_and_the_camera_offset_moves_their_stamps(tmp_path, paper):
    plain, shifted = tmp_path / "plain.mcap", tmp_path / "shifted.mcap"
    away = with_sim(paper, excursion_interval_s=6.0, excursion_s=(2.0, 3.0))
    summary = simulate(away, plain, protocol="moving", duration_s=20.0, detections_only=True,
                       seed=2)
    simulate(with_sim(away, camera_time_offset_s=0.1), shifted, protocol="moving",
             duration_s=20.0, detections_only=True, seed=2)
    start_ns = round(paper.simulation.start_time_s * 1e9)
    for robot in paper.robots:
        windows = summary.excursions_s[robot.name]
        assert windows and all(2.0 <= b - a <= 3.0 for a, b in windows)
        t = [(o.stamp_ns - start_ns) * 1e-9 for o in read(plain, LedObservation, robot.name)]
        assert t and not any(a <= x < b for x in t for a, b in windows)
    # Same captures, same visibility (judged by the true time); stamps later by 100 ms exactly.
    a, b = read(plain, LedObservation), read(shifted, LedObservation)
    assert len(a) == len(b) > 0
    assert all(y.stamp_ns - x.stamp_ns == 100_000_000 and y.u == x.u
               for x, y in zip(a, b, strict=True))
    odometry = [[o.stamp_ns for o in read(p, Odometry)] for p in (plain, shifted)]
    assert odometry[0] == odometry[1]


def test_images_show_the_led_and_dropout_hides_it(tmp_path):
    scenario = small_camera_scenario()
    out = tmp_path / "img.mcap"
    summary = simulate(scenario, out, protocol="moving", duration_s=3.0, seed=1,
                       dropout_fraction=0.5)
    images = read(out, Image, "robot1")
    assert len(images) == summary.capture_count["robot1"] == 30
    gt = read(out, GroundTruth, "robot1")
    stamps = np.array([g.stamp_ns for g in gt])
    start_ns = round(scenario.simulation.start_time_s * 1e9)
    cam = scenario.robot("robot1").camera
    seen = hidden = 0
    for image in images:
        grey = image.grey()
        assert grey.shape == (cam.height, cam.width)
        if ((image.stamp_ns - start_ns) * 1e-9) % 2.0 >= 1.0:
            assert grey.max() < 50
            hidden += 1
            continue
        pose = gt[np.searchsorted(stamps, image.stamp_ns)].pose
        p = project_led(cam, scenario.leds[1], pose)
        bright = np.argwhere(grey > 100)
        assert bright.size
        # Stripes remove whole rows, so compare the column centre and the row extent.
        assert np.median(bright[:, 1]) == pytest.approx(p.u, abs=2.0)
        assert bright[:, 0].min() >= p.v - p.radius_px - 3
        assert bright[:, 0].max() <= p.v + p.radius_px + 3
        seen += 1
    assert seen > 0 and hidden > 0


def small_camera_scenario():
    text = """
[camera]
width = 320
height = 240
fx = 400.0
fy = 400.0
cx = 159.5
cy = 119.5
distortion = [0.0, 0.0, 0.0, 0.0]
row_time = 2.0e-5
exposure = 2.0e-5
[camera.extrinsic]
translation = [0.0, 0.0, 0.20]
quaternion = [0.0, 0.0, -0.7071068, 0.7071068]
[[leds]]
id = 1
position = [0.0, 0.0, 2.7]
radius = 0.09
frequency = 1000.0
[[robots]]
name = "robot1"
[simulation]
start_pose_world = [0.1, 0.05, 0.0]
waypoint_radius_m = 0.3
arena_m = [-1.0, -1.0, 1.0, 1.0]
read_noise_dn = 0.3
dropout_period_s = 2.0
"""
    return parse_scenario(text, "small.toml")


# --- determinism, errors, independent reader -----------------------------------------------------


def test_same_seed_same_bytes_other_seed_differs(tmp_path, paper):
    kwargs = dict(protocol="moving", duration_s=4.0, detections_only=True)
    simulate(paper, tmp_path / "a.mcap", seed=7, **kwargs)
    simulate(paper, tmp_path / "b.mcap", seed=7, **kwargs)
    simulate(paper, tmp_path / "c.mcap", seed=8, **kwargs)
    a, b, c = (raw_bytes(tmp_path / f"{n}.mcap") for n in "abc")
    assert a == b
    assert a != c
    small = small_camera_scenario()
    simulate(small, tmp_path / "i1.mcap", protocol="moving", duration_s=1.0, seed=3)
    simulate(small, tmp_path / "i2.mcap", protocol="moving", duration_s=1.0, seed=3)
    assert raw_bytes(tmp_path / "i1.mcap") == raw_bytes(tmp_path / "i2.mcap")


def test_bad_arguments_raise_one_line_errors(tmp_path, paper):
    with pytest.raises(ScenarioError, match=r"simulation\.protocol"):
        simulate(paper, tmp_path / "x.mcap", protocol="dance")
    with pytest.raises(LogWriteError, match="compress"):
        simulate(paper, tmp_path / "x.mcap", compress="gif")
    with pytest.raises(ScenarioError, match="dropout_fraction"):
        simulate(paper, tmp_path / "x.mcap", dropout_fraction=1.5)
    with pytest.raises(ScenarioError, match="excursion_s"):
        simulate(with_sim(paper, excursion_s=(5.0, 1.0)), tmp_path / "x.mcap")
    with pytest.raises(ScenarioError, match="heading_source"):
        simulate(with_sim(paper, heading_source="compass"), tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


def test_rosbags_reads_every_message(tmp_path, paper):
    rosbags = pytest.importorskip("rosbags.highlevel")
    from rosbags.typesys import Stores, get_typestore

    det = tmp_path / "det.mcap"
    img = tmp_path / "img.mcap"
    counts_det = simulate(paper, det, protocol="moving", duration_s=3.0, detections_only=True,
                          seed=2).counts
    counts_img = simulate(small_camera_scenario(), img, protocol="moving", duration_s=1.0,
                          seed=2).counts
    store = get_typestore(Stores.ROS2_HUMBLE)
    for path, counts in ((det, counts_det), (img, counts_img)):
        seen: dict[str, int] = {}
        first: dict[str, object] = {}
        with rosbags.AnyReader([path], default_typestore=store) as reader:
            for conn, _, raw in reader.messages():
                seen[conn.topic] = seen.get(conn.topic, 0) + 1
                if conn.topic not in first:
                    first[conn.topic] = reader.deserialize(raw, conn.msgtype)
        assert seen == counts
        with LogReader(path) as log:
            assert log.scenario_text() == (paper.text if path == det
                                           else small_camera_scenario().text)
        if path == det:
            led = first["/robot1/led"]
            ours = read(det, LedObservation, "robot1")[0]
            assert (led.led_id, led.u, led.v, led.radius) == (ours.led_id, ours.u, ours.v,
                                                              ours.radius_px)
            assert led.position_world.z == 2.7
            odom = first["/robot2/odom"]
            assert odom.child_frame_id == "robot2/base_footprint"
            tf = first["/tf_static"]
            assert [t.child_frame_id for t in tf.transforms] == ["robot1/camera_optical",
                                                                "robot2/camera_optical"]
            info = first["/robot1/camera/camera_info"]
            assert list(info.k) == pytest.approx([2500, 0, 1023.5, 0, 2500, 767.5, 0, 0, 1])
        else:
            msg = first["/robot1/camera/image_raw/compressed"]
            assert msg.format == "png"
            ours = read(img, Image, "robot1")[0]
            assert bytes(msg.data) == ours.data


def test_large_room_scenario_runs(tmp_path):
    scenario = load_scenario(GRAPHS / "large_room.toml")
    assert len(scenario.robots) >= 4 and len(scenario.leds) >= 8
    summary = simulate(scenario, tmp_path / "big.mcap", duration_s=6.0, detections_only=True,
                       seed=0)
    assert summary.protocol == "moving"
    for name in scenario.names:
        assert summary.counts.get(f"/{name}/led", 0) > 0.5 * summary.capture_count[name]


def test_raw_and_jpeg_images_and_progress(tmp_path):
    scenario = small_camera_scenario()
    fractions: list[float] = []
    summary = simulate(scenario, tmp_path / "raw.mcap", protocol="moving", duration_s=1.0,
                       compress="", seed=0, progress=fractions.append)
    assert summary.counts["/robot1/camera/image_raw"] == 10
    assert fractions[-1] == 1.0 and fractions == sorted(fractions)
    raw = read(tmp_path / "raw.mcap", Image)
    assert raw[0].encoding == "mono8" and not raw[0].compressed
    assert raw[0].grey().shape == (240, 320)
    simulate(scenario, tmp_path / "jpg.mcap", protocol="moving", duration_s=1.0,
             compress="jpeg", seed=0)
    jpg = read(tmp_path / "jpg.mcap", Image)
    assert jpg[0].encoding == "jpeg"
    # Same seed, same pixels up to JPEG loss.
    diff = np.abs(jpg[0].grey().astype(int) - raw[0].grey().astype(int))
    assert diff.mean() < 2.0


def test_static_duration_truncates(tmp_path, paper):
    summary = simulate(paper, tmp_path / "short.mcap", protocol="static", duration_s=30.0,
                       detections_only=True, seed=0)
    assert summary.duration_s == pytest.approx(30.0, abs=0.05)
    assert 0 < summary.capture_count["robot1"] < 210
    assert summary.counts["/robot1/led"] == summary.capture_count["robot1"]


def test_unlinked_robot_starts_under_an_led_of_its_own(tmp_path):
    text = (GRAPHS / "large_room.toml").read_text()
    i = text.index('name = "robot4"')
    j = text.index("\n[simulation]")
    scenario = parse_scenario(text[:i] + 'name = "robot4"\n' + text[j:], "unlinked.toml")
    assert scenario.robot("robot4").initial_relative_pose is None
    summary = simulate(scenario, tmp_path / "u.mcap", duration_s=3.0, detections_only=True)
    ids = {o.led_id for o in read(tmp_path / "u.mcap", LedObservation, "robot4")}
    others = {o.led_id for name in ("robot1", "robot2", "robot3")
              for o in read(tmp_path / "u.mcap", LedObservation, name)}
    assert ids and not ids & others
    assert summary.counts["/robot4/led"] == summary.capture_count["robot4"]
