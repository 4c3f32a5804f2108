"""Planar and 3-D geometry shared by every stage: quaternions, SE(2) poses, the pinhole camera.

Conventions (see docs/log-format.md): quaternions are ``quat_xyzw``; a planar pose is an array
``(x_m, y_m, yaw_rad)``; ``T_a_b`` is the pose of frame ``b`` in frame ``a`` so that
``p_a = T_a_b * p_b``. Functions accept a single pose of shape (3,) or a stack of shape (N, 3).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Float3 = tuple[float, float, float]  # the fixed-length tuples that records and scenarios hold
Float4 = tuple[float, float, float, float]


def float3(values: ArrayLike) -> Float3:
    """Three numbers as a ``Float3`` (a position, a translation); ValueError if not three."""
    x, y, z = (float(v) for v in np.asarray(values, dtype=float).ravel())
    return (x, y, z)


def float4(values: ArrayLike) -> Float4:
    """Four numbers as a ``Float4`` (a quat_xyzw, distortion k1 k2 p1 p2); ValueError if not
    four."""
    x, y, z, w = (float(v) for v in np.asarray(values, dtype=float).ravel())
    return (x, y, z, w)


def wrap_angle(angle_rad: ArrayLike) -> FloatArray:
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# --- quaternions -------------------------------------------------------------------------------


def quat_to_rotation(quat_xyzw: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) of a unit quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat(R: ArrayLike) -> FloatArray:
    """Unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix (3, 3)."""
    m = np.asarray(R, dtype=float)
    tr = np.trace(m)
    # Shepperd's method: pick the largest diagonal term for numerical stability.
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    quat = np.asarray(q)
    return quat if quat[3] >= 0 else -quat


def yaw_to_quat(yaw_rad: ArrayLike) -> FloatArray:
    """Quaternion(s) (..., 4) of a rotation about z (the paper's eq. 8)."""
    half = 0.5 * np.asarray(yaw_rad, dtype=float)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def quat_to_yaw(quat_xyzw: ArrayLike) -> FloatArray:
    """Yaw (rotation about z) of quaternion(s) (..., 4)."""
    q = np.asarray(quat_xyzw, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_of_quat(x: float, y: float, z: float, w: float) -> float:
    """:func:`quat_to_yaw` of one quaternion, without numpy (per-message decoding)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# --- SE(2) -------------------------------------------------------------------------------------


def se2_compose(T_a_b: ArrayLike, T_b_c: ArrayLike) -> FloatArray:
    """T_a_c = T_a_b * T_b_c for poses (x, y, yaw); broadcasts over leading dimensions."""
    a = np.asarray(T_a_b, dtype=float)
    b = np.asarray(T_b_c, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def se2_inverse(T_a_b: ArrayLike) -> FloatArray:
    """T_b_a of poses (x, y, yaw)."""
    a = np.asarray(T_a_b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def se2_between(T_w_a: ArrayLike, T_w_b: ArrayLike) -> FloatArray:
    """T_a_b = inverse(T_w_a) * T_w_b."""
    return se2_compose(se2_inverse(T_w_a), T_w_b)


def compose_increments(inc: ArrayLike) -> FloatArray:
    """Poses (K+1, 3) reached by composing planar increments (K, 3) from the origin; the yaw
    is left unwrapped (the running sum of the turns)."""
    inc = np.asarray(inc, dtype=float)
    yaw = np.concatenate([[0.0], np.cumsum(inc[:, 2])])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    x = np.concatenate([[0.0], np.cumsum(c * inc[:, 0] - s * inc[:, 1])])
    y = np.concatenate([[0.0], np.cumsum(s * inc[:, 0] + c * inc[:, 1])])
    return np.stack([x, y, yaw], -1)


def se2_adjoint(T_a_b: ArrayLike) -> FloatArray:
    """Adjoints (..., 3, 3) of poses (x, y, yaw), T Exp(d) = Exp(Ad d) T, in GTSAM's tangent
    order (vx, vy, w): they carry a body-tangent error across a motion."""
    a = np.asarray(T_a_b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    Ad = np.zeros((*a.shape[:-1], 3, 3))
    Ad[..., 0, 0], Ad[..., 0, 1], Ad[..., 1, 0], Ad[..., 1, 1] = c, -s, s, c
    Ad[..., 0, 2], Ad[..., 1, 2], Ad[..., 2, 2] = a[..., 1], -a[..., 0], 1.0
    return Ad


def _planar_rotations(poses: FloatArray) -> FloatArray:
    """blockdiag(R(yaw), 1) (N, 3, 3) of poses (N, 3): body tangent (vx, vy, w) to world."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    R = np.zeros((len(poses), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def world_covariances(poses: FloatArray, cov_body: FloatArray) -> FloatArray:
    """Covariances (N, 3, 3) of (x, y, yaw) in world from GTSAM's body-tangent ones."""
    R = _planar_rotations(poses)
    return R @ cov_body @ np.transpose(R, (0, 2, 1))


def body_covariances(poses: FloatArray, cov_world: FloatArray) -> FloatArray:
    """The inverse of :func:`world_covariances`: body-tangent covariances (N, 3, 3)."""
    R = _planar_rotations(poses)
    return np.transpose(R, (0, 2, 1)) @ cov_world @ R


def se2_transform_points(T_a_b: ArrayLike, p_b: ArrayLike) -> FloatArray:
    """Points (..., 2) in frame b expressed in frame a."""
    a = np.asarray(T_a_b, dtype=float)
    p = np.asarray(p_b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [a[..., 0] + c * p[..., 0] - s * p[..., 1], a[..., 1] + s * p[..., 0] + c * p[..., 1]],
        axis=-1,
    )


def interpolate_se2(
    stamps_ns: NDArray[np.int64], poses: FloatArray, query_ns: ArrayLike
) -> FloatArray:
    """Poses (M, 3) at ``query_ns`` by linear interpolation of (N, 3) ``poses``.

    Yaw is unwrapped before interpolating so that a turn through +-pi interpolates the short way.
    Queries outside the stamps are clamped to the first or last pose.
    """
    q = np.asarray(query_ns, dtype=np.int64)
    t = (stamps_ns - stamps_ns[0]).astype(float)
    tq = (q - stamps_ns[0]).astype(float)
    yaw = np.unwrap(poses[:, 2])
    out = np.stack(
        [np.interp(tq, t, poses[:, 0]), np.interp(tq, t, poses[:, 1]), np.interp(tq, t, yaw)],
        axis=-1,
    )
    out[..., 2] = wrap_angle(out[..., 2])
    return out


# --- rigid transforms in 3-D --------------------------------------------------------------------


def planar_to_matrix(T_w_b: ArrayLike, z_m: float = 0.0) -> FloatArray:
    """Homogeneous 4x4 matrix of a planar pose (x, y, yaw) lifted to height ``z_m``."""
    x, y, yaw = np.asarray(T_w_b, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z_m], [0, 0, 0, 1.0]])


def rigid_matrix(translation_m: ArrayLike, quat_xyzw: ArrayLike) -> FloatArray:
    """Homogeneous 4x4 matrix from a translation and a unit quaternion."""
    T = np.eye(4)
    T[:3, :3] = quat_to_rotation(quat_xyzw)
    T[:3, 3] = np.asarray(translation_m, dtype=float)
    return T


# --- pinhole camera with OpenCV k1 k2 p1 p2 distortion -----------------------------------------


def distort_normalized(xy: ArrayLike, distortion: ArrayLike) -> FloatArray:
    """Apply radial-tangential distortion (k1, k2, p1, p2) to normalized coordinates (..., 2)."""
    p = np.asarray(xy, dtype=float)
    k1, k2, p1, p2 = np.asarray(distortion, dtype=float)[:4]
    x, y = p[..., 0], p[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalized(xy_distorted: ArrayLike, distortion: ArrayLike) -> FloatArray:
    """Invert :func:`distort_normalized` by fixed-point iteration (converges for real lenses),
    at most 20 steps, ending once no point moves by more than 1e-15 (1e-12 px at f = 1000)."""
    pd = np.asarray(xy_distorted, dtype=float)
    if not np.any(np.asarray(distortion, dtype=float)[:4]):
        return pd.copy()
    p = pd.copy()
    for _ in range(20):
        step = distort_normalized(p, distortion) - pd
        p = p - step
        if not np.any(np.abs(step) > 1e-15):
            break
    return p
