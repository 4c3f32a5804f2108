"""Measurement models of the graph: the LED projection and the LED position in the camera frame.

The reference model lives here as pure functions with analytic Jacobians with respect to the
robot's ``Pose2`` in GTSAM's convention (right perturbation in the body frame,
``x' = x * Exp([vx, vy, w])``, tangent order ``(vx, vy, w)``; error = prediction - measurement).
It is the paper's camera model (eqs. 1-5: pinhole, LED centroid in pixels, LED in the camera frame)
made exact: the LED's known world point goes through the planar robot pose lifted to 3-D, the
camera extrinsic ``T_base_camera`` and the intrinsics with OpenCV ``k1 k2 p1 p2`` distortion.

The graph's hot path does not call Python per linearization: it uses GTSAM's C++
``PlanarProjectionFactor1`` (Pose2 robot, camera offset as Pose3, Cal3DS2, known landmark, pixel
measurement), which implements the same model; ``tests/test_factors.py`` shows that both give the
same errors and Jacobians. A front end that gives ``position_camera`` but no pixels is expressed
with the same C++ factor: the measured point becomes its normalized image coordinates
``(x/z, y/z)`` (an ideal camera with unit focal length and no distortion) and its 3x3
covariance is propagated to those two coordinates to first order. The depth ``z`` of an upward
camera carries no information on a planar pose beyond the map's LED height, so nothing is lost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from vo_mrcl.geometry import FloatArray
from vo_mrcl.scenario import Camera, NoiseSettings

MIN_DEPTH_M = 1e-6  # a point closer to the camera plane than this cannot be projected


@dataclass(frozen=True)
class Prediction:
    """A predicted measurement ``value`` (m,) and its Jacobian ``H`` (m, 3) wrt the Pose2."""

    value: FloatArray
    H: FloatArray


def _rz(yaw: float) -> FloatArray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def led_in_camera(pose: FloatArray, T_base_camera: FloatArray, led_world_m: FloatArray
                  ) -> Prediction:
    """LED point in the camera optical frame (the paper's (x_t_i, y_t_i, z_t_i), eq. 5).

    ``pose`` = T_world_base (x, y, yaw); ``T_base_camera`` (4, 4); ``led_world_m`` (3,).
    Returns the (3,) point and its (3, 3) Jacobian wrt the Pose2 tangent (vx, vy, w).
    """
    x, y, yaw = (float(v) for v in pose)
    R_wb = _rz(yaw)
    d = np.asarray(led_world_m, dtype=float) - np.array([x, y, 0.0])
    p_base = R_wb.T @ d
    # Body-frame perturbation: translation moves the base by R_wb [vx, vy], so p_base moves by
    # -[vx, vy]; a rotation w turns p_base by -w about z.
    dp_base = np.array([[-1.0, 0.0, p_base[1]], [0.0, -1.0, -p_base[0]], [0.0, 0.0, 0.0]])
    R_bc = T_base_camera[:3, :3]
    p_cam = R_bc.T @ (p_base - T_base_camera[:3, 3])
    return Prediction(p_cam, R_bc.T @ dp_base)


def normalized_from_camera(p_cam: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Normalized coordinates (..., 2) of camera-frame points (..., 3) and their (..., 2, 3)
    Jacobians."""
    p = np.asarray(p_cam, dtype=float)
    X, Y, Z = p[..., 0], p[..., 1], p[..., 2]
    if np.any(Z < MIN_DEPTH_M):
        raise ValueError(f"point behind the camera (z = {float(np.min(Z)):.3g} m)")
    zero = np.zeros_like(Z)
    J = np.stack([np.stack([1.0 / Z, zero, -X / Z**2], -1),
                  np.stack([zero, 1.0 / Z, -Y / Z**2], -1)], -2)
    return np.stack([X / Z, Y / Z], -1), J


def distort_with_jacobian(xy: FloatArray, distortion: tuple[float, float, float, float]
                          ) -> tuple[FloatArray, FloatArray]:
    """OpenCV radial-tangential distortion of normalized (..., 2) coordinates, with the
    (..., 2, 2) Jacobians."""
    k1, k2, p1, p2 = distortion
    xy = np.asarray(xy, dtype=float)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    dradial = k1 + 2.0 * k2 * r2  # d radial / d r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    cross = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    J = np.stack([
        np.stack([radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x, cross], -1),
        np.stack([cross, radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x], -1),
    ], -2)
    return np.stack([xd, yd], -1), J


def project_led(pose: FloatArray, camera: Camera, led_world_m: FloatArray) -> Prediction:
    """Pixel (u, v) of the LED seen from ``pose`` (eqs. 1-5 with distortion) and its (2, 3)
    Jacobian wrt the Pose2 tangent. The reference for ``PlanarProjectionFactor1``."""
    pc = led_in_camera(pose, camera.T_base_camera, led_world_m)
    xy, J_n = normalized_from_camera(pc.value)
    xyd, J_d = distort_with_jacobian(xy, camera.distortion)
    F = np.diag([camera.fx, camera.fy])
    uv = F @ xyd + np.array([camera.cx, camera.cy])
    return Prediction(uv, F @ J_d @ J_n @ pc.H)


def pixel_error(pose: FloatArray, camera: Camera, led_world_m: FloatArray, uv: FloatArray
                ) -> Prediction:
    """Error h(pose) - (u, v) of one LED observation (GTSAM's sign), with its Jacobian."""
    pred = project_led(pose, camera, led_world_m)
    return Prediction(pred.value - np.asarray(uv, dtype=float), pred.H)


def pixel_error_one(pose: FloatArray, camera: Camera, led_world_m: FloatArray, uv: FloatArray
                    ) -> Prediction:
    """:func:`pixel_error` of one observation in Python floats: a filter updates with one LED
    at a time, where numpy's cost per call on 3-vectors is most of the work (same model and
    Jacobian; ``tests/test_factors.py`` compares the two)."""
    x, y, yaw = (float(v) for v in pose)
    T = camera.T_base_camera.tolist()
    lx, ly, lz = (float(v) for v in led_world_m)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = lx - x, ly - y
    # The LED in the base frame, minus the camera's offset; its Jacobian wrt (vx, vy, w) is
    # [[-1, 0, by], [0, -1, -bx], [0, 0, 0]] (see led_in_camera).
    bx, by = c * dx + s * dy, -s * dx + c * dy
    qx, qy, qz = bx - T[0][3], by - T[1][3], lz - T[2][3]
    # p_cam = R_bc' q, and its Jacobian rows R_bc[:, i]' d(base).
    X = T[0][0] * qx + T[1][0] * qy + T[2][0] * qz
    Y = T[0][1] * qx + T[1][1] * qy + T[2][1] * qz
    Z = T[0][2] * qx + T[1][2] * qy + T[2][2] * qz
    if Z < MIN_DEPTH_M:
        raise ValueError(f"point behind the camera (z = {Z:.3g} m)")
    Hc = [(-T[0][i], -T[1][i], T[0][i] * by - T[1][i] * bx) for i in range(3)]
    # Normalized coordinates and their Jacobian composed with Hc.
    xn, yn = X / Z, Y / Z
    Nx = [(Hc[0][j] - xn * Hc[2][j]) / Z for j in range(3)]
    Ny = [(Hc[1][j] - yn * Hc[2][j]) / Z for j in range(3)]
    k1, k2, p1, p2 = camera.distortion
    r2 = xn * xn + yn * yn
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    dradial = k1 + 2.0 * k2 * r2
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    cross = 2 * xn * yn * dradial + 2 * p1 * xn + 2 * p2 * yn
    a = radial + 2 * xn * xn * dradial + 2 * p1 * yn + 6 * p2 * xn
    d = radial + 2 * yn * yn * dradial + 6 * p1 * yn + 2 * p2 * xn
    fx, fy = camera.fx, camera.fy
    H = np.array([[fx * (a * Nx[j] + cross * Ny[j]) for j in range(3)],
                  [fy * (cross * Nx[j] + d * Ny[j]) for j in range(3)]])
    u_px, v_px = (float(v) for v in uv)
    value = np.array([fx * xd + camera.cx - u_px, fy * yd + camera.cy - v_px])
    return Prediction(value, H)


def normalized_error(pose: FloatArray, T_base_camera: FloatArray, led_world_m: FloatArray,
                     xy_measured: FloatArray) -> Prediction:
    """Error of the position_camera factor in normalized coordinates, with its Jacobian."""
    pc = led_in_camera(pose, T_base_camera, led_world_m)
    xy, J_n = normalized_from_camera(pc.value)
    return Prediction(xy - np.asarray(xy_measured, dtype=float), J_n @ pc.H)


# --- the installation: LED map and camera mounting (vo_mrcl.installation) ----------------------


def _rx(a: float) -> tuple[FloatArray, FloatArray]:
    c, s = np.cos(a), np.sin(a)
    return (np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]),
            np.array([[0.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s]]))


def _ry(a: float) -> tuple[FloatArray, FloatArray]:
    c, s = np.cos(a), np.sin(a)
    return (np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]),
            np.array([[-s, 0.0, c], [0.0, 0.0, 0.0], [-c, 0.0, -s]]))


def tilt_rotation(roll_rad: float, pitch_rad: float) -> FloatArray:
    """R_tilt = Rx(roll) @ Ry(pitch) (3, 3): how a camera's mounting is tilted in the base
    frame (applied before the nominal rotation: R_base_camera = R_tilt @ R_nominal)."""
    return _rx(roll_rad)[0] @ _ry(pitch_rad)[0]


def installation_jacobians(poses: FloatArray, camera: Camera, mount: FloatArray,
                           led_world_m: FloatArray, kind: NDArray[np.int64]
                           ) -> tuple[FloatArray, FloatArray]:
    """Jacobians of M LED measurements (pixels where ``kind`` is 0, normalized coordinates
    where 1) in the LED's horizontal position, (M, 2, 2), and in the mounting correction
    ``mount`` = (dx, dy, roll, pitch) of the nominal ``camera``, (M, 2, 4).

    The model is :func:`led_in_camera` with T_base_camera = (R_tilt R0, t0 + (dx, dy, 0)):
    p_cam = R0' R_tilt' (p_base - t), p_base = R_wb' (led - (x, y, 0)). ``poses`` (M, 3),
    ``led_world_m`` (M, 3).
    """
    dx, dy, roll, pitch = (float(v) for v in mount)
    Rx, dRx = _rx(roll)
    Ry, dRy = _ry(pitch)
    R0 = camera.T_base_camera[:3, :3]
    R = Rx @ Ry @ R0
    t = camera.T_base_camera[:3, 3] + np.array([dx, dy, 0.0])
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    d = np.asarray(led_world_m, float) - np.c_[poses[:, :2], np.zeros(len(poses))]
    p_base = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
    p_cam = (p_base - t) @ R
    # d p_base / d led_xy: the columns of R_wb' for x and y.
    dpb_dled = np.stack([np.stack([c, -s, np.zeros_like(c)], -1),
                         np.stack([s, c, np.zeros_like(c)], -1)], -1)  # (M, 3, 2)
    J_led = np.einsum("ji,mjk->mik", R, dpb_dled)
    J_mount = np.empty((len(poses), 3, 4))
    J_mount[:, :, 0] = -R[0]  # d p_cam / d dx = -R' e_x
    J_mount[:, :, 1] = -R[1]
    J_mount[:, :, 2] = (p_base - t) @ (dRx @ Ry @ R0)
    J_mount[:, :, 3] = (p_base - t) @ (Rx @ dRy @ R0)
    xy, J_n = normalized_from_camera(p_cam)
    _, J_d = distort_with_jacobian(xy, camera.distortion)
    J_pix = np.diag([camera.fx, camera.fy]) @ J_d @ J_n
    J_meas = np.where((np.asarray(kind) == 0)[:, None, None], J_pix, J_n)  # (M, 2, 3)
    return J_meas @ J_led, J_meas @ J_mount


# --- C++ factor construction --------------------------------------------------------------------

IDEAL_CALIBRATION = gtsam.Cal3DS2(1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def calibration(camera: Camera) -> gtsam.Cal3DS2:
    """GTSAM's Cal3DS2 of a scenario camera (zero skew; k1 k2 p1 p2 in OpenCV order)."""
    k1, k2, p1, p2 = camera.distortion
    return gtsam.Cal3DS2(camera.fx, camera.fy, 0.0, camera.cx, camera.cy, k1, k2, p1, p2)


def camera_offset(camera: Camera) -> gtsam.Pose3:
    """The camera extrinsic T_base_camera as GTSAM's Pose3 (the factor's ``bTc``)."""
    return gtsam.Pose3(camera.T_base_camera)


def pixel_factor(key: int, led_world_m: FloatArray, uv: FloatArray, offset: gtsam.Pose3,
                 cal: gtsam.Cal3DS2, model: gtsam.noiseModel.Base) -> gtsam.NonlinearFactor:
    """C++ LED projection factor on Pose2 ``key`` (same model as :func:`pixel_error`)."""
    return gtsam.PlanarProjectionFactor1(key, np.asarray(led_world_m, dtype=float),
                                         np.asarray(uv, dtype=float), offset, cal, model)


def position_camera_measurement(p_cam: FloatArray, cov: FloatArray
                                ) -> tuple[FloatArray, FloatArray]:
    """Normalized coordinates (2,) of a measured camera-frame LED point and their (2, 2)
    covariance, propagated to first order from the point's (3, 3) covariance."""
    xy, J = normalized_from_camera(np.asarray(p_cam, dtype=float))
    return xy, J @ np.asarray(cov, dtype=float) @ J.T


def position_camera_factor(key: int, led_world_m: FloatArray, xy: FloatArray,
                           offset: gtsam.Pose3, model: gtsam.noiseModel.Base
                           ) -> gtsam.NonlinearFactor:
    """C++ factor for an LED position in the camera frame, given as normalized ``xy`` (see
    :func:`position_camera_measurement`); same model as :func:`normalized_error`."""
    return gtsam.PlanarProjectionFactor1(key, np.asarray(led_world_m, dtype=float),
                                         np.asarray(xy, dtype=float), offset,
                                         IDEAL_CALIBRATION, model)


def odometry_variances(distance_m: FloatArray, turn_rad: FloatArray, noise: NoiseSettings
                       ) -> FloatArray:
    """Variance terms (5, K, 3) of odometry increments (body x, y, yaw): the floors, then one
    term per random-walk component (:data:`ODOMETRY_COMPONENTS`), each on its own axis.

    Random wheel errors add up like a random walk, so variances are linear in distance and
    turn; the floors keep very short increments from being infinitely certain. Sideways (body
    y) motion of a differential drive only comes from the heading change within the
    increment, so it is far more certain than the distance.
    """
    d = np.abs(np.asarray(distance_m, dtype=float))
    a = np.abs(np.asarray(turn_rad, dtype=float))
    out = np.zeros((5, len(d), 3))
    out[0, :, :2] = noise.odom_sigma_xy_floor ** 2
    out[0, :, 2] = noise.odom_sigma_yaw_floor ** 2
    out[1, :, 0] = noise.odom_sigma_xy_per_sqrt_m ** 2 * d
    out[2, :, 1] = noise.odom_sigma_lateral_per_sqrt_m ** 2 * d
    out[3, :, 2] = noise.odom_sigma_yaw_per_sqrt_m ** 2 * d
    out[4, :, 2] = noise.odom_sigma_yaw_per_sqrt_rad ** 2 * a
    return out


# The random-walk terms of the odometry noise, as scaled by a robot's variance scales (4,).
ODOMETRY_COMPONENTS = ("odom_sigma_xy_per_sqrt_m", "odom_sigma_lateral_per_sqrt_m",
                       "odom_sigma_yaw_per_sqrt_m", "odom_sigma_yaw_per_sqrt_rad")


def odometry_sigmas(distance_m: FloatArray, turn_rad: FloatArray, noise: NoiseSettings,
                    variance_scale: FloatArray | None = None) -> FloatArray:
    """Sigmas (K, 3) of odometry increments (see :func:`odometry_variances`), with the
    random-walk components' variances multiplied by ``variance_scale`` (4,) if given."""
    terms = odometry_variances(distance_m, turn_rad, noise)
    scale = np.ones(4) if variance_scale is None else np.asarray(variance_scale, float)
    return np.sqrt(terms[0] + np.tensordot(scale, terms[1:], axes=1))
