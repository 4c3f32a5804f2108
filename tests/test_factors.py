"""The LED measurement model: analytic Jacobians vs numerical derivatives, and vs GTSAM's C++
PlanarProjectionFactor1 (errors and Jacobians), on known geometry."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from vo_mrcl import factors
from vo_mrcl.observation_sim import base_toml
from vo_mrcl.scenario import parse_scenario


def _camera(tilted: bool = True):
    cam = parse_scenario(base_toml()).robots[0].camera
    if tilted:  # a slightly tilted, rotated camera with strong distortion
        q = np.array([0.04, -0.03, -0.70, 0.71])
        cam = dataclasses.replace(cam, quat_base_camera_xyzw=tuple(q / np.linalg.norm(q)),
                                  distortion=(-0.2, 0.05, 0.002, -0.003))
    return cam


def _numerical(f, pose: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d f(pose * Exp(xi)) / d xi at xi = 0 (GTSAM's Pose2 tangent), central differences."""
    P = gtsam.Pose2(*pose)
    cols = []
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        hi, lo = P.retract(d), P.retract(-d)
        cols.append((f(np.array([hi.x(), hi.y(), hi.theta()]))
                     - f(np.array([lo.x(), lo.y(), lo.theta()]))) / (2 * eps))
    return np.stack(cols, axis=-1)


LED = np.array([3.0, 0.8, 2.7])
POSES = [np.array([2.7, 1.0, 0.4]), np.array([3.2, 0.5, -2.5]), np.array([2.9, 0.9, 3.1])]


def test_led_straight_above_the_camera_projects_to_the_principal_point() -> None:
    cam = _camera(tilted=False)
    T = cam.T_base_camera
    # Base at the LED's xy minus the camera offset (yaw 0): the camera is right below it.
    pose = np.array([LED[0] - T[0, 3], LED[1] - T[1, 3], 0.0])
    uv = factors.project_led(pose, cam, LED).value
    np.testing.assert_allclose(uv, [cam.cx, cam.cy], atol=1e-9)
    p = factors.led_in_camera(pose, T, LED).value
    np.testing.assert_allclose(p, [0.0, 0.0, LED[2] - T[2, 3]], atol=1e-12)


@pytest.mark.parametrize("pose", POSES)
def test_pixel_jacobian_matches_numerical_derivative(pose: np.ndarray) -> None:
    cam = _camera()
    pred = factors.project_led(pose, cam, LED)
    num = _numerical(lambda p: factors.project_led(p, cam, LED).value, pose)
    np.testing.assert_allclose(pred.H, num, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(pred.value, cam.project(factors.led_in_camera(
        pose, cam.T_base_camera, LED).value), atol=1e-9)


@pytest.mark.parametrize("pose", POSES)
def test_normalized_and_camera_point_jacobians(pose: np.ndarray) -> None:
    cam = _camera()
    T = cam.T_base_camera
    pc = factors.led_in_camera(pose, T, LED)
    np.testing.assert_allclose(pc.H, _numerical(
        lambda p: factors.led_in_camera(p, T, LED).value, pose), atol=1e-7)
    xy = np.array([0.1, -0.05])
    e = factors.normalized_error(pose, T, LED, xy)
    np.testing.assert_allclose(e.H, _numerical(
        lambda p: factors.normalized_error(p, T, LED, xy).value, pose), atol=1e-7)


@pytest.mark.parametrize("pose", POSES)
def test_pixel_error_in_floats_matches_the_reference(pose: np.ndarray) -> None:
    cam = _camera()
    uv = np.array([1000.0, 700.0])
    ref = factors.pixel_error(pose, cam, LED, uv)
    one = factors.pixel_error_one(pose, cam, LED, uv)
    np.testing.assert_allclose(one.value, ref.value, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(one.H, ref.H, rtol=1e-12, atol=1e-9)


def test_pixel_error_in_floats_refuses_a_point_behind_the_camera() -> None:
    cam = _camera(tilted=False)
    with pytest.raises(ValueError, match="behind the camera"):
        factors.pixel_error_one(np.zeros(3), cam, np.array([0.0, 0.0, -1.0]), np.zeros(2))


def test_distortion_jacobian() -> None:
    dist = (-0.2, 0.05, 0.002, -0.003)
    xy = np.array([0.3, -0.2])
    _, J = factors.distort_with_jacobian(xy, dist)
    eps = 1e-7
    num = np.stack([(factors.distort_with_jacobian(xy + d, dist)[0]
                     - factors.distort_with_jacobian(xy - d, dist)[0]) / (2 * eps)
                    for d in np.eye(2) * eps], axis=-1)
    np.testing.assert_allclose(J, num, atol=1e-7)


@pytest.mark.parametrize("pose", POSES)
def test_cpp_planar_projection_factor_matches_reference(pose: np.ndarray) -> None:
    cam = _camera()
    uv = np.array([1000.0, 700.0])
    ref = factors.pixel_error(pose, cam, LED, uv)
    f = factors.pixel_factor(7, LED, uv, factors.camera_offset(cam), factors.calibration(cam),
                             gtsam.noiseModel.Unit.Create(2))
    v = gtsam.Values()
    v.insert(7, gtsam.Pose2(*pose))
    np.testing.assert_allclose(f.unwhitenedError(v), ref.value, rtol=1e-9, atol=1e-7)
    A, b = f.linearize(v).jacobian()
    np.testing.assert_allclose(A, ref.H, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(-b, ref.value, rtol=1e-9, atol=1e-7)


@pytest.mark.parametrize("pose", POSES)
def test_position_camera_factor_matches_reference(pose: np.ndarray) -> None:
    cam = _camera()
    T = cam.T_base_camera
    p_meas = factors.led_in_camera(pose, T, LED).value + np.array([0.01, -0.02, 0.03])
    xy, cov = factors.position_camera_measurement(p_meas, np.diag([1e-4, 2e-4, 4e-4]))
    ref = factors.normalized_error(pose, T, LED, xy)
    f = factors.position_camera_factor(3, LED, xy, factors.camera_offset(cam),
                                       gtsam.noiseModel.Unit.Create(2))
    v = gtsam.Values()
    v.insert(3, gtsam.Pose2(*pose))
    np.testing.assert_allclose(f.unwhitenedError(v), ref.value, atol=1e-12)
    A, _ = f.linearize(v).jacobian()
    np.testing.assert_allclose(A, ref.H, atol=1e-9)
    # The covariance is J S J^T with J the Jacobian of (x/z, y/z): check one entry by hand.
    X, _Y, Z = p_meas
    expected_xx = 1e-4 / Z**2 + (X / Z**2) ** 2 * 4e-4
    assert cov[0, 0] == pytest.approx(expected_xx, rel=1e-12)


def test_odometry_sigmas_grow_with_distance_and_turn() -> None:
    noise = parse_scenario(base_toml()).noise
    s = factors.odometry_sigmas(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), noise)
    assert s[0, 0] == pytest.approx(noise.odom_sigma_xy_floor)
    assert s[1, 0] == pytest.approx(np.hypot(noise.odom_sigma_xy_floor,
                                             noise.odom_sigma_xy_per_sqrt_m))
    assert s[2, 2] > s[0, 2] and s[1, 2] > s[0, 2]
