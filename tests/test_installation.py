"""The installation model: scenario priors and their TOML round trip, the mounting correction
and its Jacobians against numerical derivatives, and the simulator's installation faults."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from shared import GRAPHS

from vo_mrcl.errors import ScenarioError
from vo_mrcl.factors import installation_jacobians, led_in_camera, tilt_rotation
from vo_mrcl.geometry import interpolate_se2
from vo_mrcl.installation import Installation, mount_of, mounted_camera
from vo_mrcl.logio import LogReader
from vo_mrcl.records import GroundTruth, LedObservation
from vo_mrcl.scenario import load_scenario, parse_scenario, scenario_toml
from vo_mrcl.simulate import InstallationFaults, read_true_scenario, simulate


def _bare(sc):
    return dataclasses.replace(sc, source="", text="", warnings=())


# --- scenario ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper_two_robot.toml", "robust_four_robot.toml",
                                  "large_room.toml"])
def test_scenario_toml_reads_back_to_the_same_scenario(name: str) -> None:
    sc = load_scenario(GRAPHS / name)
    assert _bare(parse_scenario(scenario_toml(sc, "a header"), "x")) == _bare(sc)


def test_priors_parse_and_round_trip(paper) -> None:
    led = dataclasses.replace(paper.leds[1], position_sigma_m=0.03)
    cam = dataclasses.replace(paper.robots[1].camera, extrinsic_sigma=(0.02, 0.02, 0.01, 0.01))
    sc = dataclasses.replace(paper, leds={**paper.leds, 1: led},
                             robots=(paper.robots[0], dataclasses.replace(paper.robots[1],
                                                                          camera=cam)))
    back = parse_scenario(scenario_toml(sc), "x")
    assert back.leds[1].position_sigma_m == 0.03 and back.leds[2].position_sigma_m == 0.0
    assert back.robots[1].camera.extrinsic_sigma == (0.02, 0.02, 0.01, 0.01)
    assert back.robots[0].camera.extrinsic_sigma == (0.0, 0.0, 0.0, 0.0)
    inst = Installation.from_scenario(back)
    assert inst.led_ids == [1] and inst.robots == ["robot2"] and inst.size == 6


def test_negative_prior_sigma_is_an_error_naming_the_key(paper) -> None:
    text = scenario_toml(paper).replace("frequency = 1000.0", "frequency = 1000.0\n"
                                        "position_sigma = -0.01", 1)
    with pytest.raises(ScenarioError, match=r"leds\[0\]\.position_sigma: must be >= 0"):
        parse_scenario(text, "bad.toml")


# --- mounting model and Jacobians --------------------------------------------------------------


def test_one_degree_of_tilt_moves_the_footprint_by_its_tangent(paper) -> None:
    """An LED 2.5 m above the camera, tilted 1 degree: the camera sees it where an untilted
    camera would see an LED 2.5 * tan(1 deg) = 4.36 cm away."""
    cam = paper.robots[0].camera
    tilted = mounted_camera(cam, np.array([0.0, 0.0, 0.0, math.radians(1.0)]))
    led = np.array([0.0, 0.0, 2.7])
    pose = np.zeros(3)
    p_tilted = led_in_camera(pose, tilted.T_base_camera, led).value
    xy = p_tilted[:2] / p_tilted[2] * 2.5
    assert math.hypot(*xy) == pytest.approx(2.5 * math.tan(math.radians(1.0)), rel=1e-6)
    assert np.allclose(mounted_camera(cam, np.zeros(4)).T_base_camera, cam.T_base_camera)
    assert np.allclose(tilt_rotation(0.1, -0.2), tilt_rotation(0.1, 0.0) @
                       tilt_rotation(0.0, -0.2))


def _prediction(pose, camera, mount, led, kind):
    cam = mounted_camera(camera, mount)
    p = led_in_camera(pose, cam.T_base_camera, led).value
    return cam.project(p) if kind == 0 else p[:2] / p[2]


@pytest.mark.parametrize("kind", [0, 1])
def test_installation_jacobians_match_numerical_derivatives(paper, kind: int) -> None:
    cam = dataclasses.replace(paper.robots[0].camera, distortion=(-0.05, 0.01, 5e-4, -3e-4),
                              translation_base_camera_m=(0.03, -0.01, 0.2))
    rng = np.random.default_rng(5)
    poses = np.c_[rng.uniform(-0.3, 0.3, (4, 2)), rng.uniform(-3, 3, 4)]
    leds = np.c_[rng.uniform(-0.2, 0.2, (4, 2)), np.full(4, 2.7)]
    mount = np.array([0.01, -0.02, 0.015, -0.01])
    J_led, J_mount = installation_jacobians(poses, cam, mount, leds, np.full(4, kind))
    eps = 1e-7
    for m in range(4):
        for k in range(2):
            d = np.zeros(3)
            d[k] = eps
            num = (_prediction(poses[m], cam, mount, leds[m] + d, kind) -
                   _prediction(poses[m], cam, mount, leds[m] - d, kind)) / (2 * eps)
            assert np.allclose(J_led[m, :, k], num, rtol=1e-5, atol=1e-6)
        for k in range(4):
            d = np.zeros(4)
            d[k] = eps
            num = (_prediction(poses[m], cam, mount + d, leds[m], kind) -
                   _prediction(poses[m], cam, mount - d, leds[m], kind)) / (2 * eps)
            assert np.allclose(J_mount[m, :, k], num, rtol=1e-5, atol=1e-6)


# --- simulator faults --------------------------------------------------------------------------


def test_faulty_log_images_the_true_geometry_and_embeds_the_nominal_one(tmp_path, paper
                                                                         ) -> None:
    faults = InstallationFaults(tilt_deg=1.0, offset_error_m=0.02, map_error_m=0.03)
    bad, good = tmp_path / "faulty.mcap", tmp_path / "exact.mcap"
    for path, f in ((bad, faults), (good, None)):
        simulate(paper, path, protocol="moving", duration_s=8.0, detections_only=True, seed=2,
                 faults=f)
    true = read_true_scenario(bad)
    assert true is not None and read_true_scenario(good) is None
    with LogReader(bad) as log:
        believed = parse_scenario(log.scenario_text() or "", "embedded")
        leds = list(log.records(kinds={LedObservation}))
        truth_bad = list(log.records(kinds={GroundTruth}))
    with LogReader(good) as log:
        truth_good = list(log.records(kinds={GroundTruth}))
    # The same motion, only the installation differs.
    assert np.array_equal([g.pose for g in truth_bad], [g.pose for g in truth_good])
    for led_id, led in believed.leds.items():
        assert led.position_world_m == paper.leds[led_id].position_world_m
        assert led.position_sigma_m == 0.03
        assert 0 < np.linalg.norm(np.subtract(true.leds[led_id].position_world_m,
                                              led.position_world_m)) < 0.2
    for nominal, actual, belief in zip(paper.robots, true.robots, believed.robots, strict=True):
        assert belief.camera.T_base_camera.tolist() == nominal.camera.T_base_camera.tolist()
        assert belief.camera.extrinsic_sigma == pytest.approx((0.02, 0.02, math.radians(1),
                                                               math.radians(1)))
        shift = np.subtract(actual.camera.translation_base_camera_m,
                            nominal.camera.translation_base_camera_m)
        assert math.hypot(*shift[:2]) == pytest.approx(0.02) and shift[2] == 0.0
        axis = actual.camera.T_base_camera[:3, 2] @ nominal.camera.T_base_camera[:3, 2]
        assert math.degrees(math.acos(axis)) == pytest.approx(1.0, abs=1e-3)
    # Every reported position_world is the map's, the pixel the true camera's.
    miss = {"true": [], "nominal": []}
    for obs in leds:
        assert obs.position_world_m == believed.leds[obs.led_id].position_world_m
        robot = [g for g in truth_bad if g.robot == obs.robot]
        cam = true.robot(obs.robot).camera
        t_ns = obs.stamp_ns + round((obs.v * cam.row_time_s + 0.5 * cam.exposure_s) * 1e9)
        pose = interpolate_se2(np.array([g.stamp_ns for g in robot]),
                               np.array([g.pose for g in robot]), np.array([t_ns]))[0]
        led = np.array(true.leds[obs.led_id].position_world_m)
        for name, sc in (("true", true), ("nominal", believed)):
            c = sc.robot(obs.robot).camera
            uv = c.project(led_in_camera(pose, c.T_base_camera, led).value)
            miss[name].append(math.hypot(uv[0] - obs.u, uv[1] - obs.v))
    assert np.mean(miss["true"]) < 2.0 < 20.0 < np.mean(miss["nominal"])


def test_negative_fault_is_an_error() -> None:
    with pytest.raises(ScenarioError, match="tilt_deg"):
        InstallationFaults(tilt_deg=-1.0)


def test_mount_of_inverts_mounted_camera(paper) -> None:
    cam = paper.robots[0].camera
    mount = np.array([0.012, -0.007, math.radians(0.8), math.radians(-0.5)])
    assert mount_of(cam, mounted_camera(cam, mount)) == pytest.approx(mount, abs=1e-12)
