"""The paper's closed form (eqs. 1-15): each equation on a geometry worked out by hand, the four
yaw cases of Fig. 5, and the whole solver on exact logs (< 1 mm, < 0.01 deg)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from shared import PAPER_SCENARIO

from vo_mrcl.closed_form import (
    base_offset_in_camera,
    camera_levelling,
    camera_position,
    closed_form_poses,
    depth_from_radius,
    led_in_camera,
    pose_from_two_leds,
    robot_position,
    share_observation,
    solve_closed_form,
    to_paper_axes,
    yaw_from_two_leds,
    yaw_paper_cases,
)
from vo_mrcl.errors import EstimationError
from vo_mrcl.estimates import Trajectory
from vo_mrcl.geometry import planar_to_matrix, se2_compose, yaw_to_quat
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import Observations, OdometryTrack, RobotObservations, collect
from vo_mrcl.records import GroundTruth, LedObservation, Odometry
from vo_mrcl.scenario import Camera, Scenario, parse_scenario, with_settings

DEG = math.pi / 180.0


def paper_scenario(extra: str = "") -> Scenario:
    return parse_scenario(PAPER_SCENARIO.read_text() + extra, source="test.toml")


def camera() -> Camera:
    return paper_scenario().robots[0].camera


# --- eqs. 1-5 -----------------------------------------------------------------------------------


def test_led_in_camera_by_hand() -> None:
    cam = camera()  # fx = fy = 2500, cx = 1023.5, cy = 767.5, no distortion
    # 250 px right and 125 px up of the principal point, LED 2.7 m high, lens 0.2 m high:
    # H = 2.5 m, x = 250 / 2500 * 2.5 = 0.25, y = -125 / 2500 * 2.5 = -0.125.
    p = led_in_camera(1273.5, 642.5, cam, 2.7, 0.2)
    np.testing.assert_allclose(p, [0.25, -0.125, 2.5], atol=1e-12)
    # The paper's eq. 5 in its own axes: x = -i/f H, y = -j/f H with i = 250 px, j = -125 px.
    np.testing.assert_allclose(to_paper_axes(p), [-0.25, 0.125, 2.5], atol=1e-12)
    # Vectorized over pixels.
    many = led_in_camera(np.array([1023.5, 1273.5]), np.array([767.5, 642.5]), cam,
                         np.array([2.7, 2.7]), np.array([0.2, 0.2]))
    np.testing.assert_allclose(many, [[0.0, 0.0, 2.5], [0.25, -0.125, 2.5]], atol=1e-12)


def test_depth_from_radius_by_hand() -> None:
    # Eq. 3: a 0.09 m LED imaged with a 90 px radius by f = 2500 px is 2.5 m away.
    assert depth_from_radius(90.0, camera(), 0.09) == pytest.approx(2.5)


def test_led_in_camera_inverts_projection_with_distortion() -> None:
    cam = dataclasses.replace(camera(), distortion=(-0.2, 0.05, 0.001, -0.002))
    p_true = np.array([0.4, -0.3, 2.5])
    u, v = cam.project(p_true)
    np.testing.assert_allclose(led_in_camera(u, v, cam, 2.7, 0.2), p_true, atol=1e-9)


# --- eq. 9 -------------------------------------------------------------------------------------


def test_share_observation_by_hand() -> None:
    cam = camera()  # optical frame = Rz(-90 deg) in base, 0.2 m up
    T_oA_oB = np.array([3.0, -0.9, 0.0])
    # B at (1, 0, 90 deg) in its odom sees the LED at (0.1, 0.2, 2.5) in its camera:
    # base_B (0.2, -0.1, 2.7) -> odom_B (1.1, 0.2) -> odom_A (4.1, -0.7).
    p_b = np.array([0.1, 0.2, 2.5])
    T_oB_bB = np.array([1.0, 0.0, math.pi / 2])
    # A at its odom origin: camera_A = Rz(+90)(4.1, -0.7) = (0.7, 4.1), z = 2.5.
    p_a = share_observation(p_b, T_oB_bB, np.zeros(3), T_oA_oB, cam, cam)
    np.testing.assert_allclose(p_a, [0.7, 4.1, 2.5], atol=1e-12)
    # A at (0.5, 0.5, 180 deg): base_A = Rz(-180)(3.6, -1.2) = (-3.6, 1.2); camera (-1.2, -3.6).
    p_a2 = share_observation(p_b, T_oB_bB, np.array([0.5, 0.5, math.pi]), T_oA_oB, cam, cam)
    np.testing.assert_allclose(p_a2, [-1.2, -3.6, 2.5], atol=1e-12)
    # Vectorized over observations, and the same as a 4x4 chain written independently.
    both = share_observation(np.stack([p_b, p_b]), np.stack([T_oB_bB, T_oB_bB]),
                             np.stack([np.zeros(3), [0.5, 0.5, math.pi]]), T_oA_oB, cam, cam)
    np.testing.assert_allclose(both, [[0.7, 4.1, 2.5], [-1.2, -3.6, 2.5]], atol=1e-12)
    chain = (np.linalg.inv(planar_to_matrix([0.5, 0.5, math.pi]) @ cam.T_base_camera)
             @ planar_to_matrix(T_oA_oB) @ planar_to_matrix(T_oB_bB) @ cam.T_base_camera
             @ np.append(p_b, 1.0))
    np.testing.assert_allclose(p_a2, chain[:3], atol=1e-12)


# --- eqs. 10-11 and Fig. 5 -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("angle_deg", "case", "phi_deg"),
    [
        (-30.0, "a", 30.0),  # dx > 0, dy < 0: r = 30 from X_C, phi = theta + r
        (-120.0, "b", 120.0),  # dx < 0, dy < 0: r = 30 from Y_C, phi = theta + r + 90
        (150.0, "c", -150.0),  # dx < 0, dy > 0: r = 30 from X_C, phi = theta + r - 180
        (60.0, "d", -60.0),  # dx > 0, dy > 0: r = 30 from Y_C, phi = theta + r - 90
    ],
)
def test_yaw_four_cases_by_hand(angle_deg: float, case: str, phi_deg: float) -> None:
    # World LEDs along +X (theta = 0); the camera vector c1 - c2 (paper axes) at angle_deg.
    w1, w2 = np.array([1.0, 0.0]), np.array([0.0, 0.0])
    a = angle_deg * DEG
    c1, c2 = np.array([math.cos(a), math.sin(a)]), np.zeros(2)
    assert math.degrees(float(yaw_paper_cases(w1, w2, c1, c2))) == pytest.approx(phi_deg)
    assert math.degrees(float(yaw_from_two_leds(w1, w2, c1, c2))) == pytest.approx(phi_deg)
    # Same with theta = 90 deg (world vector along +Y): every yaw shifts by 90 deg.
    w1b = np.array([0.0, 1.0])
    expected = (phi_deg + 90.0 + 180.0) % 360.0 - 180.0
    assert math.degrees(float(yaw_paper_cases(w1b, w2, c1, c2))) == pytest.approx(expected)
    assert math.degrees(float(yaw_from_two_leds(w1b, w2, c1, c2))) == pytest.approx(expected)


def test_yaw_atan2_equals_paper_cases_everywhere() -> None:
    rng = np.random.default_rng(4)
    world = rng.uniform(-5, 5, (2000, 2, 3))
    cam = rng.uniform(-2, 2, (2000, 2, 3))
    # Every quadrant (and its boundaries) of the camera vector is hit.
    cam[:8, 1] = 0.0
    cam[:8, 0, :2] = [[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [-1, 1], [-1, -1], [1, -1]]
    d = cam[:, 0] - cam[:, 1]
    assert {(bool(x >= 0), bool(y >= 0)) for x, y in d[:, :2]} == {
        (True, True), (True, False), (False, True), (False, False)}
    paper = yaw_paper_cases(world[:, 0], world[:, 1], cam[:, 0], cam[:, 1])
    ours = yaw_from_two_leds(world[:, 0], world[:, 1], cam[:, 0], cam[:, 1])
    diff = (paper - ours + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(diff, 0.0, atol=1e-12)
    # In the contract's optical frame the paper's camera yaw is ours + 180 deg (rule 14).
    contract = to_paper_axes(cam)
    ours_c = yaw_from_two_leds(world[:, 0], world[:, 1], contract[:, 0], contract[:, 1])
    diff = (paper - (ours_c + math.pi) + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(diff, 0.0, atol=1e-12)


# --- eqs. 12-15 --------------------------------------------------------------------------------


def test_camera_and_robot_position_by_hand() -> None:
    # Camera centre (1, 1, 0.2) with yaw 90 deg under LEDs (3, 0.8, 2.7) and (0, 1.75, 2.7):
    # camera coordinates Rz(-90)(w - c): c1 = (-0.2, -2, 2.5), c2 = (0.75, 1, 2.5).
    w1, w2 = np.array([3.0, 0.8, 2.7]), np.array([0.0, 1.75, 2.7])
    c1, c2 = np.array([-0.2, -2.0, 2.5]), np.array([0.75, 1.0, 2.5])
    yaw = float(yaw_from_two_leds(w1, w2, c1, c2))
    assert math.degrees(yaw) == pytest.approx(90.0)
    # Eq. 12: X = 1.5 - (0 * 0.275 - 1 * -0.5) = 1.0; eq. 13: Y = 1.275 - 0.275 = 1.0.
    np.testing.assert_allclose(camera_position(w1, w2, c1, c2, yaw), [1.0, 1.0, 0.2], atol=1e-12)
    # Eq. 15 with the lens 5 cm ahead of the base centre: Delta = (0, -0.05, -0.2) in the
    # camera frame, rotated by 90 deg -> (0.05, 0, -0.2): the robot centre is (1.05, 1.0, 0).
    cam = dataclasses.replace(camera(), translation_base_camera_m=(0.05, 0.0, 0.2))
    offset = base_offset_in_camera(cam)
    np.testing.assert_allclose(offset, [0.0, -0.05, -0.2], atol=1e-12)
    np.testing.assert_allclose(robot_position([1.0, 1.0, 0.2], yaw, offset), [1.05, 1.0, 0.0],
                               atol=1e-12)
    # The chain: camera yaw 90 deg = base yaw 180 deg + the extrinsic's -90 deg.
    alpha, R_tilt = camera_levelling(cam)
    assert math.degrees(alpha) == pytest.approx(-90.0)
    np.testing.assert_allclose(R_tilt, np.eye(3), atol=1e-7)
    pose = pose_from_two_leds(w1, w2, c1, c2, cam)
    np.testing.assert_allclose(pose[:2], [1.05, 1.0], atol=1e-6)
    assert abs(abs(pose[2]) - math.pi) < 1e-6


def test_tilted_camera_is_levelled() -> None:
    # A camera tilted 10 deg about the base's x axis: the closed form still recovers the pose.
    tilt = 10 * DEG
    q = np.array([math.sin(tilt / 2), 0.0, 0.0, math.cos(tilt / 2)])
    qz = np.array([0.0, 0.0, math.sin(-math.pi / 4), math.cos(-math.pi / 4)])
    # q_total = qz * q (Hamilton product, xyzw)
    x1, y1, z1, w1_ = qz
    x2, y2, z2, w2_ = q
    quat = (w1_ * x2 + x1 * w2_ + y1 * z2 - z1 * y2, w1_ * y2 - x1 * z2 + y1 * w2_ + z1 * x2,
            w1_ * z2 + x1 * y2 - y1 * x2 + z1 * w2_, w1_ * w2_ - x1 * x2 - y1 * y2 - z1 * z2)
    cam = dataclasses.replace(camera(), quat_base_camera_xyzw=quat,
                              translation_base_camera_m=(0.03, 0.01, 0.2))
    T_wb = np.array([1.2, 1.1, 0.7])
    T_wc = planar_to_matrix(T_wb) @ cam.T_base_camera
    leds = np.array([[3.0, 0.8, 2.7], [0.0, 1.75, 2.7]])
    p_cam = (np.linalg.inv(T_wc) @ np.c_[leds, np.ones(2)].T).T[:, :3]
    uv = cam.project(p_cam)
    cam_z = T_wc[2, 3]
    p = led_in_camera(uv[:, 0], uv[:, 1], cam, leds[:, 2], np.full(2, cam_z))
    np.testing.assert_allclose(p, p_cam, atol=1e-9)
    np.testing.assert_allclose(pose_from_two_leds(leds[0], leds[1], p[0], p[1], cam), T_wb,
                               atol=1e-9)


# --- the solver on exact data -------------------------------------------------------------------

Motion = Callable[[float], np.ndarray]  # t (s) -> planar motion from the start, identity at 0


def wobble(ax: float, ay: float, ayaw: float, rate: float) -> Motion:
    return lambda t: np.array([ax * math.sin(rate * t), ay * (1 - math.cos(rate * t)),
                               ayaw * math.sin(0.8 * rate * t)])


def starts(scenario: Scenario, first) -> dict[str, np.ndarray]:
    """World start poses: roots at ``first`` (one pose, or a pose per root), the others by
    their relative poses."""
    out: dict[str, np.ndarray] = {}
    by_name = {r.name: r for r in scenario.robots}

    def resolve(name: str) -> np.ndarray:
        if name not in out:
            rel = by_name[name].initial_relative_pose
            if rel is None:
                out[name] = np.asarray(first[name] if isinstance(first, dict) else first, float)
            else:
                out[name] = se2_compose(resolve(rel.reference), rel.T_ref_odom)
        return out[name]

    for r in scenario.robots:
        resolve(r.name)
    return out


def exact_observation(scenario: Scenario, name: str, led_id: int, stamp_ns: int,
                      world_pose: Callable[[int], np.ndarray], pixel_time: bool,
                      pixels: bool = True) -> LedObservation:
    """The exact observation of an LED, projected from the pose at the image stamp, or (when
    ``pixel_time``) at the pixel's own exposure time (rolling shutter, contract rule 5)."""
    cam = scenario.robot(name).camera
    led = scenario.leds[led_id]
    t_ns = stamp_ns
    for _ in range(6 if pixel_time else 1):
        T_wc = planar_to_matrix(world_pose(t_ns)) @ cam.T_base_camera
        p = (np.linalg.inv(T_wc) @ np.append(led.position_world_m, 1.0))[:3]
        u, v = cam.project(p)
        assert 0 < u < cam.width - 1 and 0 < v < cam.height - 1, (name, led_id, u, v)
        if pixel_time:
            t_ns = stamp_ns + round((v * cam.row_time_s + 0.5 * cam.exposure_s) * 1e9)
    radius = cam.fx * led.radius_m / p[2]
    nan = float("nan")
    return LedObservation(name, stamp_ns, led_id, tuple(led.position_world_m), tuple(p),
                          float(u) if pixels else nan, float(v) if pixels else nan,
                          float(radius) if pixels else nan)


class World:
    """Exact odometry, truth and LED observations of robots moving by ``motions``."""

    def __init__(self, scenario: Scenario, motions: dict[str, Motion],
                 sees: dict[str, list[int]], first=(0.3, 1.6, 0.0),
                 offsets_ms: dict[str, int] | None = None, duration_s: float = 3.0,
                 pixel_time: bool = False, missing: dict[str, set[int]] | None = None,
                 pixels: bool = True) -> None:
        self.scenario = scenario
        self.start = starts(scenario, first)
        self.motions = motions
        self.odom_ns = np.arange(0, round(duration_s * 1e9) + 1, 10_000_000, dtype=np.int64)
        self.frames: dict[str, np.ndarray] = {}
        self.leds: dict[str, list[LedObservation]] = {}
        for r in scenario.robots:
            off = (offsets_ms or {}).get(r.name, 0) * 1_000_000
            frames = np.arange(off, round((duration_s - 0.1) * 1e9), 100_000_000, dtype=np.int64)
            self.frames[r.name] = frames
            skip = (missing or {}).get(r.name, set())
            self.leds[r.name] = [
                exact_observation(scenario, r.name, i, int(f), self.pose_fn(r.name),
                                  pixel_time, pixels)
                for k, f in enumerate(frames) if k not in skip for i in sees.get(r.name, [])]

    def pose_fn(self, name: str) -> Callable[[int], np.ndarray]:
        return lambda t_ns: se2_compose(self.start[name], self.motions[name](t_ns * 1e-9))

    def odometry(self, name: str) -> np.ndarray:
        return np.stack([self.motions[name](t * 1e-9) for t in self.odom_ns])

    def truth(self, name: str) -> Trajectory:
        fn = self.pose_fn(name)
        return Trajectory(name, self.odom_ns, np.stack([fn(int(t)) for t in self.odom_ns]))

    def observations(self) -> Observations:
        robots = {}
        for r in self.scenario.robots:
            robots[r.name] = RobotObservations(
                r.name, r.camera, OdometryTrack(r.name, self.odom_ns, self.odometry(r.name)),
                sorted(self.leds[r.name], key=lambda o: o.stamp_ns), self.frames[r.name])
        truth = {r.name: self.truth(r.name) for r in self.scenario.robots}
        return Observations(self.scenario, robots, truth)

    def write(self, path: Path) -> None:
        with LogWriter(path, scenario_text=self.scenario.text) as log:
            for r in self.scenario.robots:
                odom, truth = self.odometry(r.name), self.truth(r.name)
                for t, o, g in zip(self.odom_ns, odom, truth.poses, strict=True):
                    log.write(Odometry(r.name, int(t), *map(float, o)))
                    log.write(GroundTruth(r.name, int(t), (float(g[0]), float(g[1]), 0.0),
                                          tuple(float(q) for q in yaw_to_quat(g[2]))))
                for obs in self.leds[r.name]:
                    log.write(obs)


def max_errors(estimates, observations: Observations) -> dict[str, tuple[float, float, int]]:
    out = {}
    for name, result in estimates.robots.items():
        err = pose_errors(result.trajectory, observations.ground_truth[name])
        out[name] = (float(np.max(err.horizontal_m)), float(np.max(np.abs(err.yaw_rad))),
                     len(err.stamps_ns))
    return out


PAPER_MOTIONS = {"robot1": wobble(0.15, 0.08, 0.4, 0.6), "robot2": wobble(-0.12, 0.06, -0.5, 0.7)}
PAPER_SEES = {"robot1": [3], "robot2": [2]}


def test_end_to_end_through_a_log(tmp_path: Path) -> None:
    scenario = paper_scenario()
    world = World(scenario, PAPER_MOTIONS, PAPER_SEES, offsets_ms={"robot2": 30})
    path = tmp_path / "exact.mcap"
    world.write(path)
    reader = LogReader(path)
    observations = collect(reader, parse_scenario(reader.scenario_text(), "log"))
    estimates = solve_closed_form(observations)
    assert estimates.method == "closed-form"
    for name, (pos, yaw, n) in max_errors(estimates, observations).items():
        assert n == len(world.frames[name]), name
        assert pos < 1e-3, (name, pos)
        assert math.degrees(yaw) < 0.01, (name, yaw)
        result = estimates.robots[name]
        assert result.status == "ok"
        assert result.observation_times == len(world.frames[name])
        assert result.unsolved_times == 0
    assert estimates.info["shared_pairs"] == {"robot1": {"robot2": 29}, "robot2": {"robot1": 29}}


def test_exact_in_memory_is_exact_to_micrometres() -> None:
    world = World(paper_scenario(), PAPER_MOTIONS, PAPER_SEES, offsets_ms={"robot2": 40})
    observations = world.observations()
    for depth in ("radius", "height"):
        obs = with_closed_form(observations, depth=depth)
        for name, (pos, yaw, _) in max_errors(solve_closed_form(obs), obs).items():
            assert pos < 1e-6 and yaw < 1e-8, (depth, name, pos, yaw)


def test_position_camera_is_used_without_pixels() -> None:
    world = World(paper_scenario(), PAPER_MOTIONS, PAPER_SEES, pixels=False)
    observations = world.observations()
    assert not observations.robots["robot1"].leds[0].has_pixels
    for name, (pos, yaw, n) in max_errors(solve_closed_form(observations), observations).items():
        assert n == len(world.frames[name])
        assert pos < 1e-6 and yaw < 1e-8, (name, pos, yaw)


def with_closed_form(observations: Observations, **changes) -> Observations:
    return dataclasses.replace(observations, scenario=with_settings(observations.scenario,
                                                                    closed_form=changes))


def test_pixel_timing_compensates_the_rolling_shutter() -> None:
    fast = {"robot1": wobble(0.2, 0.1, 0.8, 2.5), "robot2": wobble(-0.2, 0.1, -0.8, 2.2)}
    world = World(paper_scenario(), fast, PAPER_SEES, offsets_ms={"robot2": 30},
                  pixel_time=True)
    observations = world.observations()
    paper = max_errors(solve_closed_form(observations), observations)
    pixel = max_errors(solve_closed_form(with_closed_form(observations, timing="pixel")),
                       observations)
    # What remains with pixel timing is the linear interpolation of the 100 Hz odometry and
    # truth on curved motion (tens of micrometres); the image-stamp timing errs by millimetres.
    for name in paper:
        assert pixel[name][0] < 5e-5 and pixel[name][1] < 2e-5, (name, pixel[name])
        assert paper[name][0] > 50 * pixel[name][0], (name, paper[name], pixel[name])
        assert paper[name][1] > 50 * pixel[name][1], (name, paper[name], pixel[name])


def test_pairing_tolerance_and_counting() -> None:
    # robot1 frames at 0, 100, ... 2800 ms, robot2's 30 ms later; robot1 has no LED in its
    # frames 5-9 (500-900 ms): they count as unsolved and form one no-LED interval.
    world = World(paper_scenario(), PAPER_MOTIONS, PAPER_SEES, offsets_ms={"robot2": 30},
                  missing={"robot1": {5, 6, 7, 8, 9}})
    observations = world.observations()
    estimates = solve_closed_form(observations)
    r1, r2 = estimates.robots["robot1"], estimates.robots["robot2"]
    assert r1.observation_times == 29 and r1.unsolved_times == 5 and len(r1.trajectory) == 24
    np.testing.assert_array_equal(r1.no_led_intervals_ns,
                                  [[world.frames["robot1"][5], world.frames["robot1"][9]]])
    # robot2's frames 5-9 (530-930 ms) have no robot1 observation within 50 ms (frame 9's
    # nearest is at 1000 ms, 70 ms away): no solution, counted; robot2 saw its LED throughout.
    assert r2.observation_times == 29 and r2.unsolved_times == 5 and len(r2.trajectory) == 24
    assert len(r2.no_led_intervals_ns) == 0
    assert 930_000_000 not in set(r2.trajectory.stamps_ns.tolist())
    # With 80 ms, frame 9 pairs with robot1's 1000 ms frame; 530-830 ms stay unsolved.
    loose = solve_closed_form(observations, tolerance_s=0.08)
    assert loose.robots["robot2"].unsolved_times == 4
    assert loose.info["pairing_tolerance_s"] == 0.08
    # The seed table: every frame, None where unsolved.
    table = closed_form_poses(observations)
    assert len(table["robot2"]) == 29
    assert table["robot2"][930_000_000] is None
    np.testing.assert_allclose(table["robot2"][30_000_000], r2.trajectory.poses[0])


THREE_ROBOTS = """
[[robots]]
name = "robot3"
[robots.initial_relative_pose]
reference = "robot2"
translation = [2.0, 0.1, 0.0]
quaternion = [0.0, 0.0, 0.0, 1.0]
sigma = [0.01, 0.01, 0.0175]
"""


def test_n_robots_pair_with_the_longest_baseline() -> None:
    # robot3 (chained robot3 -> robot2 -> robot1) sits under LED 1 (5, 0.8).
    # Baselines: LED3-LED1 5.09 m > LED3-LED2 3.15 m > LED2-LED1 2.0 m.
    scenario = paper_scenario(THREE_ROBOTS)
    motions = {**PAPER_MOTIONS, "robot3": wobble(0.1, 0.05, 0.3, 0.5)}
    world = World(scenario, motions, {**PAPER_SEES, "robot3": [1]},
                  offsets_ms={"robot2": 30, "robot3": 10})
    observations = world.observations()
    estimates = solve_closed_form(observations)
    assert estimates.info["shared_pairs"] == {
        "robot1": {"robot3": 29}, "robot2": {"robot1": 29}, "robot3": {"robot1": 29}}
    for name, (pos, yaw, n) in max_errors(estimates, observations).items():
        assert n == 29 and pos < 1e-6 and yaw < 1e-8, (name, pos, yaw)


def test_equal_baselines_pair_with_the_closest_in_time() -> None:
    # robot3 parked 0.1 m from robot2, also under LED 2, 10 ms from robot1's frames (robot2: 30).
    extra = THREE_ROBOTS.replace("[2.0, 0.1, 0.0]", "[0.1, 0.0, 0.0]")
    scenario = paper_scenario(extra)
    motions = {**PAPER_MOTIONS, "robot3": wobble(0.05, 0.02, 0.1, 0.5)}
    world = World(scenario, motions, {**PAPER_SEES, "robot3": [2]},
                  offsets_ms={"robot2": 30, "robot3": 10})
    estimates = solve_closed_form(world.observations())
    assert estimates.info["shared_pairs"]["robot1"] == {"robot3": 29}


UNLINKED = """
[[leds]]
id = 4
position = [4.40, 0.80, 2.70]
radius = 0.09
frequency = 2600.0

[[robots]]
name = "robot4"

[[robots]]
name = "robot5"
"""


def test_unlinked_robots() -> None:
    # robot4 (no link) sees LEDs 1 and 4 in every image: solved from its own pair. robot5 (no
    # link) sees only LED 1: unlocalized, with the reason.
    scenario = paper_scenario(UNLINKED)
    motions = {**PAPER_MOTIONS, "robot4": wobble(0.05, 0.03, 0.1, 0.5),
               "robot5": wobble(0.05, 0.03, 0.1, 0.5)}
    world = World(scenario, motions, {**PAPER_SEES, "robot4": [1, 4], "robot5": [1]},
                  first={"robot1": (0.3, 1.6, 0.0), "robot4": (4.7, 0.8, math.pi / 2),
                         "robot5": (5.0, 0.9, 0.0)},
                  offsets_ms={"robot2": 30})
    observations = world.observations()
    estimates = solve_closed_form(observations)
    r4, r5 = estimates.robots["robot4"], estimates.robots["robot5"]
    assert r4.status == "ok" and r4.unsolved_times == 0
    assert estimates.info["own_pairs"]["robot4"] == 29
    assert estimates.info["shared_pairs"]["robot4"] == {}
    err = pose_errors(r4.trajectory, observations.ground_truth["robot4"])
    assert np.max(err.horizontal_m) < 1e-6 and np.max(np.abs(err.yaw_rad)) < 1e-8
    assert r5.status == "unlocalized" and len(r5.trajectory) == 0
    assert r5.unsolved_times == r5.observation_times == 29
    assert "not linked" in r5.reason and "robot5" in r5.reason
    # The linked pair is unaffected (robot4's LEDs are not theirs to pair with).
    assert estimates.info["shared_pairs"]["robot1"] == {"robot2": 29}


def test_camera_not_upward_is_unlocalized() -> None:
    world = World(paper_scenario(), PAPER_MOTIONS, PAPER_SEES, offsets_ms={"robot2": 30})
    observations = world.observations()
    r1 = observations.robots["robot1"]
    s = math.sin(math.pi / 4)
    r1.camera = dataclasses.replace(r1.camera, quat_base_camera_xyzw=(s, 0.0, 0.0, s))
    estimates = solve_closed_form(observations)
    assert estimates.robots["robot1"].status == "unlocalized"
    assert "upward" in estimates.robots["robot1"].reason
    assert estimates.robots["robot2"].status == "unlocalized"
    assert "second LED" in estimates.robots["robot2"].reason


def test_bad_settings_are_one_line_errors() -> None:
    observations = World(paper_scenario(), PAPER_MOTIONS, PAPER_SEES,
                         duration_s=0.5).observations()
    with pytest.raises(EstimationError, match=r"\[closed_form\] timing = .row. is unknown"):
        solve_closed_form(with_closed_form(observations, timing="row"))
    with pytest.raises(EstimationError, match=r"\[closed_form\] depth = .stereo. is unknown"):
        solve_closed_form(with_closed_form(observations, depth="stereo"))
    with pytest.raises(EstimationError, match="pairing_tolerance_s"):
        solve_closed_form(observations, tolerance_s=-1.0)


def test_depth_modes_use_radius_or_height() -> None:
    # A detector whose radius reads 2 % large: eq. 3 puts the LEDs 2 % closer (errors of
    # millimetres), the camera-height mode ignores the radius and stays exact.
    world = World(paper_scenario(), PAPER_MOTIONS, PAPER_SEES, offsets_ms={"robot2": 30})
    observations = world.observations()
    for robot in observations.robots.values():
        robot.leds = [dataclasses.replace(o, radius_px=o.radius_px * 1.02) for o in robot.leds]
    radius = max_errors(solve_closed_form(observations), observations)
    height = max_errors(solve_closed_form(with_closed_form(observations, depth="height")),
                        observations)
    for name in radius:
        assert radius[name][0] > 2e-3, (name, radius[name])
        assert height[name][0] < 1e-6, (name, height[name])


@pytest.mark.parametrize(("protocol", "duration_s", "timing", "max_mm", "max_deg"), [
    ("static", 30.0, "image", 1.0, 0.01),  # at rest during captures: the paper's timing is exact
    ("moving", 15.0, "pixel", 1.0, 0.01),  # moving: rolling shutter compensated
    ("moving", 15.0, "image", 20.0, 0.5),  # moving, the paper's timing: millimetres
])
def test_noiseless_simulated_log(tmp_path: Path, protocol: str, duration_s: float, timing: str,
                                 max_mm: float, max_deg: float) -> None:
    simulate = pytest.importorskip("vo_mrcl.simulate").simulate
    scenario = paper_scenario()
    sim = dataclasses.replace(scenario.simulation, pixel_noise_px=0.0,
                              relative_pose_perturbation=False)
    scenario = with_settings(dataclasses.replace(scenario, simulation=sim),
                             closed_form={"timing": timing})
    path = tmp_path / "noiseless.mcap"
    simulate(scenario, path, protocol=protocol, seed=3, detections_only=True,
             duration_s=duration_s)
    observations = collect(LogReader(path), scenario)
    estimates = solve_closed_form(observations)
    worst = max_errors(estimates, observations)
    for name, (pos, yaw, n) in worst.items():
        assert n > 10 and estimates.robots[name].unsolved_times == 0, (name, n)
        assert pos * 1e3 < max_mm and math.degrees(yaw) < max_deg, (name, pos, yaw)
    if timing == "image" and protocol == "moving":
        assert max(pos for pos, _, _ in worst.values()) > 1e-4  # the shutter shows
