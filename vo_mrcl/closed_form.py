"""The paper's closed-form cooperative localization (VO-MRCL, Sec. II-B): the project's baseline.

For every image of robot A the method needs two LEDs in A's camera frame. The first is A's own
observation (eqs. 1-5). The second is A's own if it saw two LEDs in that image; otherwise another
robot B's observation of a different LED, taken within the pairing tolerance and moved into A's
camera frame through the initial relative pose (T21, Q21) and both robots' odometry (eqs. 6-9).
The two LED vectors in world and in A's camera give the camera yaw (eqs. 10-11), the camera
centre (eqs. 12-14) and the robot position (eq. 15).

Frames follow the contract, not the paper's figures. ``camera_optical`` has z along the optical
axis, x to the right of the image and y down it; the paper's camera axes are that frame rotated
180 deg about the optical axis (its eq. 5 minus signs, contract rule 14), see :func:`to_paper_axes`.
The formulas are written for the *levelled camera frame*: the optical frame rotated so that its
z is vertical while it keeps the camera's heading. With the extrinsic rotation
``R_base_camera = Rz(alpha) @ R_tilt`` (alpha its yaw), a point is levelled by ``R_tilt @ p``;
the levelled frame is ``Rz(alpha)`` in base_footprint. For the paper's upward cameras
``R_tilt`` is the identity and alpha = -90 deg, so the levelled frame *is* the optical frame and
the robot's yaw is the camera yaw minus alpha.

Choices (see :func:`solve_closed_form`; the keys are ``[closed_form]`` settings): pairing by image
stamp within ``pairing_tolerance_s`` (0.05 s), nothing beyond it; among several partners the
longest LED baseline; odometry read at the image stamp (``timing = "image"``, as the paper)
or at each LED's pixel time (``"pixel"``, contract rule 5); LED depth from its image radius
(``depth = "radius"``, eq. 3) or from the camera height of the extrinsic on a flat
floor (``"height"``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vo_mrcl.errors import EstimationError
from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
from vo_mrcl.geometry import (
    FloatArray,
    quat_to_rotation,
    quat_to_yaw,
    se2_between,
    se2_compose,
    se2_inverse,
    se2_transform_points,
    wrap_angle,
)
from vo_mrcl.observations import LedTable, Observations, RobotObservations
from vo_mrcl.scenario import (
    CHOICES,
    Camera,
    Scenario,
    camera_rotation_is_upward,
    odom_frames_in_root,
)

METHOD = "closed-form"
TIMINGS = CHOICES["closed_form.timing"]
DEPTHS = CHOICES["closed_form.depth"]
MIN_CAMERA_BASELINE_M = 1e-6  # two LED centres closer than this in the camera give no yaw


# --- camera frames ------------------------------------------------------------------------------


def to_paper_axes(p_camera: ArrayLike) -> FloatArray:
    """Points (..., 3) of the contract's optical frame in the paper's camera axes (x, y negated).

    The paper's eq. 5 (x = -i/f H, y = -j/f H) is the contract's x = (u - cx)/fx z after this
    180 deg rotation about the optical axis. The map is its own inverse.
    """
    p = np.array(p_camera, dtype=float)
    p[..., 0] *= -1.0
    p[..., 1] *= -1.0
    return p


def camera_levelling(camera: Camera) -> tuple[float, FloatArray]:
    """(alpha_rad, R_tilt (3, 3)) with ``R_base_camera = Rz(alpha) @ R_tilt``.

    ``R_tilt @ p_optical`` is the point in the levelled camera frame (z vertical, the camera's
    heading); alpha is the extrinsic's yaw (-pi/2 in the paper's scenario, where R_tilt = I).
    """
    alpha = float(quat_to_yaw(camera.quat_base_camera_xyzw))
    c, s = math.cos(alpha), math.sin(alpha)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return alpha, Rz.T @ quat_to_rotation(camera.quat_base_camera_xyzw)


def camera_height_m(camera: Camera) -> float:
    """Height of the optical centre above the floor (base_footprint at z = 0): the paper's
    Z_t_c of eq. 6 for a robot on a flat floor."""
    return float(camera.translation_base_camera_m[2])


def base_offset_in_camera(camera: Camera) -> FloatArray:
    """The paper's (dx, dy, dz) of eq. 15: base_footprint's origin in the levelled camera frame."""
    alpha, _ = camera_levelling(camera)
    c, s = math.cos(alpha), math.sin(alpha)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return -(Rz.T @ np.asarray(camera.translation_base_camera_m, dtype=float))


# --- eqs. 1-5: one LED in the camera frame ------------------------------------------------------


def depth_from_radius(radius_px: ArrayLike, camera: Camera, led_radius_m: float) -> FloatArray:
    """Eq. 3: vertical distance H (...,) from the lens centre to the LED, H = f / r * R.

    ``radius_px`` (...,) is the LED's image radius; f is the mean of fx and fy. Exact for a
    horizontal disk seen by an upward, distortion-free camera (parallel planes image to a
    scaled copy).
    """
    r = np.asarray(radius_px, dtype=float)
    return 0.5 * (camera.fx + camera.fy) * led_radius_m / r


def led_in_camera(u: ArrayLike, v: ArrayLike, camera: Camera, led_height_m: ArrayLike,
                  camera_height_m: ArrayLike) -> FloatArray:
    """Eqs. 1-2 and 4-5: LED centre (..., 3) in the optical frame from its pixel (u, v) (...,).

    Pixels are undistorted and normalized (eqs. 1-2: i/f = (u - cx)/fx, j/f = (v - cy)/fy), and
    the ray is scaled so that the LED is ``H = led_height_m - camera_height_m`` above the lens
    centre (eq. 4) along the vertical: x = i/f H, y = j/f H, z = H for an upward camera (eq. 5
    in the contract's axes; a tilted camera is handled through its levelling rotation).
    """
    uv = np.stack(np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float)), axis=-1)
    xy = camera.normalized(uv)
    ray = np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1)
    _, R_tilt = camera_levelling(camera)
    vertical = ray @ R_tilt[2]  # levelled z of the unit-depth ray
    H = np.asarray(led_height_m, float) - np.asarray(camera_height_m, float)
    return ray * (H / vertical)[..., None]


# --- eqs. 6-9: another robot's LED in this robot's camera frame --------------------------------


def share_observation(p_camera_b: ArrayLike, T_odomB_baseB: ArrayLike, T_odomA_baseA: ArrayLike,
                      T_odomA_odomB: ArrayLike, camera_a: Camera, camera_b: Camera) -> FloatArray:
    """Eq. 9: LED (..., 3) seen in robot B's optical frame, expressed in robot A's optical frame.

    ``T_odomB_baseB`` and ``T_odomA_baseA`` (..., 3) are the robots' odometry poses (eqs. 6-8)
    at the times of B's observation and of A's image; ``T_odomA_odomB`` (3,) or (..., 3) is the
    initial relative pose (T21, Q21; chains composed, e.g. by ``odom_frames_in_root``). Base
    frames are at floor height; the cameras' extrinsics carry the lens offsets. With A = B and the
    identity link this moves an observation along one robot's own odometry.
    """
    p = np.asarray(p_camera_b, dtype=float)
    R_b = quat_to_rotation(camera_b.quat_base_camera_xyzw)
    t_b = np.asarray(camera_b.translation_base_camera_m, dtype=float)
    p_base_b = p @ R_b.T + t_b
    T_baseA_baseB = se2_compose(se2_inverse(T_odomA_baseA),
                                se2_compose(T_odomA_odomB, T_odomB_baseB))
    xy = se2_transform_points(T_baseA_baseB, p_base_b[..., :2])
    p_base_a = np.concatenate([xy, p_base_b[..., 2:]], axis=-1)
    R_a = quat_to_rotation(camera_a.quat_base_camera_xyzw)
    t_a = np.asarray(camera_a.translation_base_camera_m, dtype=float)
    return (p_base_a - t_a) @ R_a  # R_a^T (p - t_a), row vectors


# --- eqs. 10-15: pose from two LEDs --------------------------------------------------------------


def yaw_from_two_leds(world_1: ArrayLike, world_2: ArrayLike, cam_1: ArrayLike,
                      cam_2: ArrayLike) -> FloatArray:
    """Eqs. 10-11 with one two-argument arctangent: yaw (...,) of the camera frame in world.

    ``world_i`` (..., >=2) are the LEDs' world positions, ``cam_i`` (..., >=2) the same LEDs in a
    frame with z vertical (the levelled camera frame). theta = atan2 of the world vector
    L1 - L2 (eq. 10), minus the signed angle of the camera vector (eq. 11 without the absolute
    value, which makes the four cases of Fig. 5 unnecessary); wrapped to [-pi, pi).
    """
    w1, w2 = np.asarray(world_1, float), np.asarray(world_2, float)
    c1, c2 = np.asarray(cam_1, float), np.asarray(cam_2, float)
    theta = np.arctan2(w1[..., 1] - w2[..., 1], w1[..., 0] - w2[..., 0])
    angle_camera = np.arctan2(c1[..., 1] - c2[..., 1], c1[..., 0] - c2[..., 0])
    return wrap_angle(theta - angle_camera)


def yaw_paper_cases(world_1: ArrayLike, world_2: ArrayLike, cam_1_paper: ArrayLike,
                    cam_2_paper: ArrayLike) -> FloatArray:
    """The paper's Fig. 5 literally, for testing :func:`yaw_from_two_leds`: yaw (...,), radians.

    ``cam_i_paper`` are in the paper's camera axes (:func:`to_paper_axes`); the result is the
    yaw of those axes (the contract's camera yaw + pi). theta = atan2(Y1 - Y2, X1 - X2) (eq. 10);
    r in [0, 90 deg] is the angle of the camera vector (dx, dy) = c1 - c2 from the axis at the
    start of its quadrant going clockwise (eq. 11's |atan| for cases a and c, the same angle
    taken from the Y_C axis for b and d; Fig. 5 is not in our copy of the paper, and this is the
    only reading under which its four formulas agree with eqs. 12-13):
    (a) dx >= 0, dy <= 0: phi = theta + r;         (b) dx < 0, dy < 0: phi = theta + r + 90;
    (c) dx < 0, dy >= 0:  phi = theta + r - 180;   (d) dx >= 0, dy > 0: phi = theta + r - 90.
    The result is wrapped to [-pi, pi) (the paper states phi in [-180, 180]).
    """
    w1, w2 = np.asarray(world_1, float), np.asarray(world_2, float)
    c1, c2 = np.asarray(cam_1_paper, float), np.asarray(cam_2_paper, float)
    theta = np.arctan2(w1[..., 1] - w2[..., 1], w1[..., 0] - w2[..., 0])
    dx, dy = c1[..., 0] - c2[..., 0], c1[..., 1] - c2[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        r_from_x = np.abs(np.arctan(dy / dx))  # acute angle to the X_C axis
        r_from_y = np.abs(np.arctan(dx / dy))  # acute angle to the Y_C axis
    half = 0.5 * np.pi
    case_a = (dx >= 0) & (dy <= 0)
    case_b = (dx < 0) & (dy < 0)
    case_c = (dx < 0) & (dy >= 0)
    phi = np.select(
        [case_a, case_b, case_c],
        [theta + r_from_x, theta + r_from_y + half, theta + r_from_x - np.pi],
        default=theta + r_from_y - half,  # case (d)
    )
    return wrap_angle(phi)


def camera_position(world_1: ArrayLike, world_2: ArrayLike, cam_1: ArrayLike, cam_2: ArrayLike,
                    yaw_rad: ArrayLike) -> FloatArray:
    """Eqs. 12-14: the camera centre (..., 3) in world from two LEDs and the camera yaw (...,).

    Horizontal: LED midpoint in world minus the camera-frame midpoint rotated by yaw (eqs. 12-13).
    Height: mean of Z_L - z (eq. 4; the third row of the paper's eq. 14 is misprinted).
    ``cam_i`` (..., 3) are in the levelled camera frame.
    """
    mw = 0.5 * (np.asarray(world_1, float) + np.asarray(world_2, float))
    mc = 0.5 * (np.asarray(cam_1, float) + np.asarray(cam_2, float))
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    x = mw[..., 0] - (c * mc[..., 0] - s * mc[..., 1])
    y = mw[..., 1] - (s * mc[..., 0] + c * mc[..., 1])
    return np.stack([x, y, mw[..., 2] - mc[..., 2]], axis=-1)


def robot_position(camera_position_world: ArrayLike, yaw_rad: ArrayLike,
                   offset_m: ArrayLike) -> FloatArray:
    """Eq. 15: the robot's position (..., 3) = camera centre + Rz(yaw) (dx, dy, dz).

    ``offset_m`` (3,) is the robot centre relative to the lens centre in the levelled camera
    frame (:func:`base_offset_in_camera`); ``yaw_rad`` (...,) is the camera yaw.
    """
    p = np.asarray(camera_position_world, float)
    d = np.asarray(offset_m, float)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    x, y, z = np.broadcast_arrays(p[..., 0] + c * d[0] - s * d[1],
                                  p[..., 1] + s * d[0] + c * d[1], p[..., 2] + d[2])
    return np.stack([x, y, z], axis=-1)


def pose_from_two_leds(world_1: ArrayLike, world_2: ArrayLike, cam_1: ArrayLike,
                       cam_2: ArrayLike, camera: Camera) -> FloatArray:
    """Eqs. 10-15 chained: T_world_base (..., 3) = (x, y, yaw) of the robot.

    ``cam_i`` (..., 3) are the LEDs in this robot's optical frame (own or shared by eq. 9).
    """
    alpha, R_tilt = camera_levelling(camera)
    c1 = np.asarray(cam_1, float) @ R_tilt.T
    c2 = np.asarray(cam_2, float) @ R_tilt.T
    yaw_camera = yaw_from_two_leds(world_1, world_2, c1, c2)
    centre = camera_position(world_1, world_2, c1, c2, yaw_camera)
    base = robot_position(centre, yaw_camera, base_offset_in_camera(camera))
    return np.stack([base[..., 0], base[..., 1], wrap_angle(yaw_camera - alpha)], axis=-1)


# --- the solver -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Prepared:
    """One robot's LED observations as arrays (N = observations, sorted by image stamp)."""

    stamps_ns: NDArray[np.int64]  # image stamps (pairing)
    ref_ns: NDArray[np.int64]  # times the odometry is read at (image stamp or pixel time)
    led_ids: NDArray[np.int64]
    world: FloatArray  # (N, 3) LED centres from the map
    p_camera: FloatArray  # (N, 3) LED centres in the optical frame (eqs. 1-5)
    T_odom_base: FloatArray  # (N, 3) odometry at ref_ns (eqs. 6-8)


def _prepare(robot: RobotObservations, scenario: Scenario, timing: str, depth: str) -> _Prepared:
    # Columns, not one LedObservation object per row: the same numbers (issue 7).
    obs = LedTable.of(robot.robot, robot.leds)
    n = len(obs)
    camera = robot.camera
    stamps = obs.stamps_ns.copy()
    # pixel_stamps_ns() = [robot.pixel_stamp_ns(o) for o in obs], vectorized.
    ref = robot.pixel_stamps_ns() if timing == "pixel" else stamps.copy()
    ids = obs.led_ids.copy()
    leds = [scenario.leds[i] for i in ids.tolist()]
    world = np.asarray([led.position_world_m for led in leds], float).reshape(n, 3)
    p_camera = obs.position_camera_m.copy()
    pixels = np.isfinite(obs.u) & np.isfinite(obs.v)  # LedObservation.has_pixels
    if np.any(pixels):
        u = obs.u[pixels]
        v = obs.v[pixels]
        radius = obs.radius_px[pixels]
        led_radius = np.asarray([led.radius_m for led in leds], float)[pixels]
        led_z = world[pixels, 2]
        cam_z = np.full(len(u), camera_height_m(camera))
        if depth == "radius":  # eq. 3 and 4: Z_t_c = Z_L - f R / r; the extrinsic if no radius
            ok = np.isfinite(radius) & (radius > 0)
            cam_z[ok] = led_z[ok] - depth_from_radius(radius[ok], camera, 1.0) * led_radius[ok]
        p_camera[pixels] = led_in_camera(u, v, camera, led_z, cam_z)
    T = robot.odometry.pose_at(ref) if n else np.zeros((0, 3))
    return _Prepared(stamps, ref, ids, world, p_camera, T.reshape(n, 3))


def _settings(observations: Observations, tolerance_s: float | None) -> tuple[float, str, str]:
    settings = observations.scenario.closed_form
    source = observations.scenario.source
    tol = settings.pairing_tolerance_s if tolerance_s is None else float(tolerance_s)
    if not math.isfinite(tol) or tol < 0:
        raise EstimationError(f"{source}: [closed_form] pairing_tolerance_s = {tol} is invalid; "
                              "give a time >= 0 in seconds")
    timing, depth = settings.timing, settings.depth
    if timing not in TIMINGS:
        raise EstimationError(f"{source}: [closed_form] timing = {timing!r} is unknown; "
                              f"use one of {', '.join(TIMINGS)}")
    if depth not in DEPTHS:
        raise EstimationError(f"{source}: [closed_form] depth = {depth!r} is unknown; "
                              f"use one of {', '.join(DEPTHS)}")
    return tol, timing, depth


def _no_led_intervals(frames: NDArray[np.int64], seen: NDArray[np.bool_]) -> NDArray[np.int64]:
    """(K, 2) first/last frame stamp of each run of frames with no LED of the robot's own."""
    runs: list[tuple[int, int]] = []
    start = None
    for k, has in enumerate(seen):
        if not has and start is None:
            start = k
        if has and start is not None:
            runs.append((int(frames[start]), int(frames[k - 1])))
            start = None
    if start is not None:
        runs.append((int(frames[start]), int(frames[-1])))
    return np.asarray(runs, np.int64).reshape(-1, 2)


def solve_closed_form(observations: Observations, tolerance_s: float | None = None) -> Estimates:
    """The paper's closed form at every camera frame of every robot (method ``closed-form``).

    Per frame time f of robot A (``frame_stamps_ns`` and its LED stamps):

    * A saw two or more different LEDs in the image: the pair with the longest horizontal
      baseline is used directly (no relative pose needed; also for robots with no link).
    * A saw one LED: candidates are the observations of a *different* LED by any robot linked to
      A (same root of the ``initial_relative_pose`` chain), whose image stamp is within
      ``tolerance_s`` of f (default ``[closed_form] pairing_tolerance_s``, 0.05 s). The one with the
      longest LED baseline wins (yaw error from a given error of the shared LED falls as
      1/baseline); ties go to the smallest time offset, then the scenario's robot order. Beyond
      the tolerance there is no solution for f: the paper pairs synchronized messages, and the
      factor graph, not the baseline, is where older information is used.
    * A saw no LED, or had no candidate: f has no estimate and is counted in ``unsolved_times``.

    The partner's observation is moved into A's camera by eq. 9 with each robot's odometry read
    at its own observation time: the image stamp (``[closed_form] timing = "image"``, the paper's
    choice and the default) or the LED's pixel exposure time (``"pixel"``); in the latter case
    the pose solved at the own LED's pixel time is moved back to f along A's odometry.
    Estimates are at the frame stamps, in world; robots with no estimate at all are
    ``unlocalized`` with the reason.
    """
    tol, timing, depth = _settings(observations, tolerance_s)
    scenario = observations.scenario
    tol_ns = round(tol * 1e9)
    links = odom_frames_in_root(scenario)
    names = [n for n in scenario.names if n in observations.robots]
    upward = {n: camera_rotation_is_upward(observations.robots[n].camera) for n in names}
    prepared = {n: _prepare(observations.robots[n], scenario, timing, depth) for n in names}
    led_xy = {i: np.asarray(led.position_world_m[:2]) for i, led in scenario.leds.items()}

    def baseline(i: int, j: int) -> float:
        return float(np.hypot(*(led_xy[i] - led_xy[j])))

    results: dict[str, RobotResult] = {}
    partner_counts: dict[str, dict[str, int]] = {}
    own_pairs: dict[str, int] = {}
    for name in names:
        robot = observations.robots[name]
        mine = prepared[name]
        root = links[name][0]
        linked = [p for p in names if p != name and links[p][0] == root]
        partners = [p for p in linked if upward[p]]
        frames = np.union1d(robot.frame_stamps_ns, mine.stamps_ns).astype(np.int64)
        lo = np.searchsorted(mine.stamps_ns, frames, "left")
        hi = np.searchsorted(mine.stamps_ns, frames, "right")
        seen = hi > lo
        pairs, counts = ([], {}) if not upward[name] else _pairs(
            name, frames, lo, hi, prepared, partners, tol_ns, baseline)
        stamps, poses = _solve_pairs(name, pairs, frames, prepared, observations, links)
        good = np.all(np.isfinite(poses), axis=1)
        stamps, poses = stamps[good], poses[good]
        own_pairs[name] = counts.pop(name, 0)
        partner_counts[name] = counts
        status, reason = "ok", ""
        if len(stamps) == 0:
            status = "unlocalized"
            reason = _reason(name, upward[name], len(mine.stamps_ns), bool(linked), tol)
        results[name] = RobotResult(
            trajectory=Trajectory(name, stamps, poses),
            status=status, reason=reason,
            observation_times=len(frames), unsolved_times=len(frames) - len(stamps),
            no_led_intervals_ns=_no_led_intervals(frames, seen),
        )
    info = {"pairing_tolerance_s": tol, "timing": timing, "depth": depth,
            "own_pairs": own_pairs, "shared_pairs": partner_counts}
    return Estimates(METHOD, results, info)


def _pairs(name: str, frames: NDArray[np.int64], lo: NDArray[np.intp], hi: NDArray[np.intp],
           prepared: dict[str, _Prepared], partners: list[str], tol_ns: int,
           baseline: Callable[[int, int], float]
           ) -> tuple[list[tuple[int, int, str, int]], dict[str, int]]:
    """The pair of LED observations of every frame of robot ``name`` (see
    :func:`solve_closed_form`): (frame index, own observation, partner robot, partner
    observation), the own observations of frame k being ``lo[k]:hi[k]``; and how many pairs
    each robot (``name`` for its own) gave."""
    mine = prepared[name]
    pairs: list[tuple[int, int, str, int]] = []
    counts: dict[str, int] = {}
    for k, f in enumerate(frames):
        own = list(range(lo[k], hi[k]))
        if not own:
            continue
        first: dict[int, int] = {}
        for j in own:
            first.setdefault(int(mine.led_ids[j]), j)
        if len(first) >= 2:
            items = list(first.items())
            best = max(((baseline(a[0], b[0]), a[1], b[1]) for x, a in enumerate(items)
                        for b in items[x + 1:]), key=lambda c: c[0])
            pairs.append((k, best[1], name, best[2]))
            counts[name] = counts.get(name, 0) + 1
            continue
        own_id, own_j = next(iter(first.items()))
        choice: tuple[float, int, int, str, int] | None = None
        for order, partner in enumerate(partners):
            theirs = prepared[partner]
            a = np.searchsorted(theirs.stamps_ns, f - tol_ns, "left")
            b = np.searchsorted(theirs.stamps_ns, f + tol_ns, "right")
            for j in range(a, b):
                led = int(theirs.led_ids[j])
                if led == own_id:
                    continue
                key = (-baseline(own_id, led), abs(int(theirs.stamps_ns[j]) - int(f)),
                       order, partner, j)
                if choice is None or key[:3] < choice[:3]:
                    choice = key
        if choice is not None:
            pairs.append((k, own_j, choice[3], choice[4]))
            counts[choice[3]] = counts.get(choice[3], 0) + 1
    return pairs, counts


def _solve_pairs(name: str, pairs: list[tuple[int, int, str, int]], frames: NDArray[np.int64],
                 prepared: dict[str, _Prepared], observations: Observations,
                 links: dict[str, tuple[str, FloatArray, FloatArray]]
                 ) -> tuple[NDArray[np.int64], FloatArray]:
    """Poses (M, 3) at the paired frames' stamps (M,), computed per partner in one batch."""
    if not pairs:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    mine = prepared[name]
    camera = observations.robots[name].camera
    out_k = np.asarray([p[0] for p in pairs], np.int64)
    own = np.asarray([p[1] for p in pairs], np.int64)
    poses = np.full((len(pairs), 3), np.nan)
    partner_of = np.asarray([p[2] for p in pairs])
    other = np.asarray([p[3] for p in pairs], np.int64)
    for partner in dict.fromkeys(p[2] for p in pairs):
        sel = np.flatnonzero(partner_of == partner)
        theirs = prepared[partner]
        T_oA_oB = se2_between(links[name][1], links[partner][1])
        shared = share_observation(theirs.p_camera[other[sel]], theirs.T_odom_base[other[sel]],
                                   mine.T_odom_base[own[sel]], T_oA_oB, camera,
                                   observations.robots[partner].camera)
        p_own = mine.p_camera[own[sel]]
        gap = np.hypot(*(p_own[:, :2] - shared[:, :2]).T)
        pose = pose_from_two_leds(mine.world[own[sel]], theirs.world[other[sel]], p_own,
                                  shared, camera)
        pose[gap < MIN_CAMERA_BASELINE_M] = np.nan
        poses[sel] = pose
    # The pose holds at the own LED's odometry time; move it to the frame stamp (no-op for
    # "image" timing) along the robot's own odometry.
    stamps = frames[out_k]
    delta = se2_between(mine.T_odom_base[own], observations.robots[name].odometry.pose_at(stamps))
    return stamps, se2_compose(poses, delta)


def _reason(name: str, upward: bool, n_leds: int, linked: bool, tol: float) -> str:
    if not upward:
        return (f"{name}: the camera's optical axis is more than 30 deg from vertical; the "
                "closed form needs an upward camera")
    if n_leds == 0:
        return f"{name}: no decoded LED observations"
    if not linked:
        return (f"{name}: not linked to another robot by an initial_relative_pose and never saw "
                "two LEDs in one image")
    return (f"{name}: no image with a second LED, of its own or from a linked robot with an "
            f"upward camera within {tol:g} s")


def closed_form_poses(observations: Observations, tolerance_s: float | None = None
                      ) -> dict[str, dict[int, FloatArray | None]]:
    """Per robot, per frame stamp: the closed-form T_world_base (3,) or None (graph seeding)."""
    estimates = solve_closed_form(observations, tolerance_s)
    out: dict[str, dict[int, FloatArray | None]] = {}
    for name, result in estimates.robots.items():
        robot = observations.robots[name]
        stamps = np.union1d(robot.frame_stamps_ns,
                            LedTable.of(name, robot.leds).stamps_ns)
        table: dict[int, FloatArray | None] = {int(t): None for t in stamps}
        traj = result.trajectory
        for t, pose in zip(traj.stamps_ns, traj.poses, strict=True):
            table[int(t)] = pose.copy()
        out[name] = table
    return out
