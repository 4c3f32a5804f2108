"""The factor graph of VO-MRCL: nodes, factors, seeds, gating and odometry calibration.

Variables: one ``Pose2`` T_world_base per robot per node time. Node times are the LED
observation times (image stamp + row ``v`` * row time + half the exposure, the paper's
rolling-shutter camera), the middle of every camera frame without an LED, and a steady
``node_rate_hz`` fill wherever frames are missing, so every frame of every robot has an estimate.

Factors (all C++, so linearization never calls Python):
- odometry: ``BetweenFactorPose2`` of the odometry's relative motion (eqs. 6-8) between
  consecutive nodes, interpolated at node times and corrected by the robot's odometry
  calibration; sigmas grow with distance and turn (:func:`vo_mrcl.factors.odometry_sigmas`);
- LED: ``PlanarProjectionFactor1`` on pixels, or on ``position_camera`` via normalized
  coordinates (:mod:`vo_mrcl.factors`), with a Huber or Cauchy kernel;
- initial relative pose (the paper's T21/Q21, eq. 9): a ``BetweenFactorPose2`` between the first
  poses of a robot and its reference robot, with the scenario's sigmas.

Systematic odometry error (wheel radius errors: distance scale, turn scale, turn per metre and
metres per turn) is estimated per robot by a Gauss-Newton step of the calibration jointly with
the poses (:meth:`Problem.calibration_system`: the poses eliminated by a sparse factorization),
between solves of the C++ graph; the same system gives the calibration's share of the pose
covariances. Where the scenario gives priors, the installation (LED positions, camera offsets
and tilts, :mod:`vo_mrcl.installation`) joins that system as further columns, stepped along the
directions the data inform and written back into the LED factors; its rounds come before the
first gate (:func:`calibrate_installation`).

Seeding: a given seed trajectory with its covariance (the batch passes the EKF's forward pass),
which also gates the LED observations (:meth:`Problem.seed_gate`); without one, odometry mapped
into the world by a robust 2-D alignment (Procrustes) of LED footprints in sliding windows.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from vo_mrcl import factors, gating
from vo_mrcl.estimates import Trajectory
from vo_mrcl.geometry import (
    FloatArray,
    body_covariances,
    se2_between,
    se2_compose,
    se2_inverse,
)
from vo_mrcl.installation import Installation, installation_report, observable_step
from vo_mrcl.observations import LedTable, Observations, RobotObservations
from vo_mrcl.scenario import Camera, NoiseSettings, odom_frames_in_root
from vo_mrcl.settings import GraphSettings

Progress = Callable[[float], None]

ROBOT_KEY_SHIFT = 40  # key = (robot index + 1) << 40 | node index
NODE_MASK = (1 << ROBOT_KEY_SHIFT) - 1
SEED_WINDOW_S = 10.0  # length of the windows in which odometry is aligned to the LED map
# Installation rounds before the first gate (see calibrate_installation), and the step, in prior
# sigmas, below which they stop.
INSTALLATION_ROUNDS = 1
INSTALLATION_STEP_TOL = 0.01
INSTALLATION_GATE_M = 0.25  # footprint this far from its LED: not the LED (installation rounds)
CALIB_PRIOR_SIGMA = (0.2, 0.2, 1.0, 0.05)  # weak ridge prior on the 4 calibration terms
MOUNTED_M_PER_RAD_SIGMA = 1e-3  # m per rad, where the camera mounting is estimated
NC = 4  # calibration terms per robot
SPREAD_MIN_ROWS = 30  # fewer LED residuals than this: no spread estimate (the model's)
SPREAD_MAX = 3.0  # widest residual spread the solution gate follows (model sigmas)
NO_CALIBRATION = (1.0, 1.0, 0.0, 0.0)  # distance scale, turn scale, rad per m, m per rad


def pose_key(robot_index: int, node: int) -> int:
    """GTSAM key of node ``node`` of robot ``robot_index``."""
    return ((robot_index + 1) << ROBOT_KEY_SHIFT) | node


@dataclass
class LedMeasurements:
    """One robot's LED measurements in arrays (M rows): ``node`` (M,) node index, ``led_world``
    (M, 3), ``kind`` (M,) 0 = pixel (u, v), 1 = normalized (x/z, y/z) from position_camera,
    ``value`` (M, 2), ``cov`` (M, 2, 2), ``footprint_base`` (M, 2) the LED's horizontal offset
    in the base frame (for seeding and gating), ``led_id`` (M,)."""

    node: NDArray[np.int64]
    led_world: FloatArray
    kind: NDArray[np.int64]
    value: FloatArray
    cov: FloatArray
    footprint_base: FloatArray
    led_id: NDArray[np.int64]
    active: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))

    def __post_init__(self) -> None:
        if self.active.shape != self.node.shape:
            self.active = np.ones(len(self.node), bool)

    def __len__(self) -> int:
        return len(self.node)


@dataclass
class RobotNodes:
    """One robot in the graph: node ``stamps_ns`` (N,), raw odometry ``odom`` (N, 3) =
    T_odom_base at the nodes, and its LED measurements."""

    name: str
    index: int
    stamps_ns: NDArray[np.int64]
    odom: FloatArray
    leds: LedMeasurements
    root: str
    T_root_odom: FloatArray
    calibration: FloatArray = field(default_factory=lambda: np.array(NO_CALIBRATION))
    # Multipliers of the [noise] random-walk variances (factors.ODOMETRY_COMPONENTS) that the
    # data showed (vo_mrcl.noise_scale).
    odometry_variance_scale: FloatArray = field(default_factory=lambda: np.ones(4))
    observable: bool = True
    reason: str = ""
    rejected: int = 0
    # Width of the robust kernel on this robot's LED factors, in sigmas (None: [graph]
    # robust_k, as online and the streaming estimator always use); the batch sets it from the
    # contamination of its residuals (noise_scale).
    robust_k: float | None = None

    def key(self, node: int) -> int:
        return pose_key(self.index, node)

    @property
    def keys(self) -> list[int]:
        return [pose_key(self.index, i) for i in range(len(self.stamps_ns))]

    def no_led_intervals(self, min_gap_ns: int) -> NDArray[np.int64]:
        """(K, 2) start/end of the stretches longer than ``min_gap_ns`` with no LED measurement."""
        t = np.unique(self.stamps_ns[self.leds.node[self.leds.active]])
        edges = np.concatenate([[self.stamps_ns[0]], t, [self.stamps_ns[-1]]])
        gaps = np.diff(edges)
        idx = np.flatnonzero(gaps > min_gap_ns)
        return np.stack([edges[idx], edges[idx + 1]], axis=-1).astype(np.int64).reshape(-1, 2)


# --- nodes and measurements -----------------------------------------------------------------


def node_stamps(ro: RobotObservations, node_rate_hz: float) -> NDArray[np.int64]:
    """Node times of one robot (see the module docstring), sorted and unique."""
    cam = ro.camera
    led_t = ro.pixel_stamps_ns()
    table = LedTable.of(ro.robot, ro.leds)
    middle = round((0.5 * cam.readout_s + 0.5 * cam.exposure_s) * 1e9)
    frame_t = np.asarray(ro.frame_stamps_ns, np.int64)
    frames = frame_t[~np.isin(frame_t, table.stamps_ns)] + middle
    t = np.unique(np.concatenate([led_t, frames]))
    step = round(1e9 / node_rate_hz)
    lo, hi = ro.odometry.start_ns, ro.odometry.end_ns
    if len(t) == 0:
        return np.arange(lo, hi + 1, step, dtype=np.int64)
    # Fill gaps in the frames (and the log's ends) with a steady rate: no hole in the output.
    edges = np.concatenate([[min(lo, t[0])], t, [max(hi, t[-1])]])
    fills = [np.arange(a + step, b - step // 2, step, dtype=np.int64)
             for a, b in itertools.pairwise(edges) if b - a > 1.5 * step]
    return np.unique(np.concatenate([t, *fills])) if fills else t


def footprints_in_base(camera, kind: NDArray[np.int64], value: FloatArray, led_z_m: FloatArray
                       ) -> FloatArray:
    """Horizontal offsets (M, 2) of LEDs from the base, from pixel (kind 0) or normalized (kind
    1) measurements (M, 2) and the LEDs' known heights (M,) (eqs. 3-5 with the camera's real
    extrinsic; NaN where the ray does not go up)."""
    T = camera.T_base_camera
    xy = np.asarray(value, float).copy()
    pix = kind == 0
    if np.any(pix):
        xy[pix] = camera.normalized(xy[pix])
    ray = np.c_[xy, np.ones(len(xy))] @ T[:3, :3].T
    up = ray[:, 2] > 1e-6
    s = np.where(up, (np.asarray(led_z_m) - T[2, 3]) / np.where(up, ray[:, 2], 1.0), np.nan)
    return T[:2, 3] + s[:, None] * ray[:, :2]


def led_measurements(ro: RobotObservations, stamps_ns: NDArray[np.int64], scenario,
                     noise: NoiseSettings) -> LedMeasurements:
    """LED measurements of one robot, attached to their nodes (columns of its LED table)."""
    m = LedTable.of(ro.robot, ro.leds)
    n = len(m)
    node = np.searchsorted(stamps_ns, ro.pixel_stamps_ns()).astype(np.int64)
    ids = m.led_ids.astype(np.int64)
    world = np.array([scenario.leds[int(i)].position_world_m for i in ids], float).reshape(n, 3)
    pixels = np.isfinite(m.u) & np.isfinite(m.v)
    kind = np.where(pixels, 0, 1).astype(np.int64)
    value = np.zeros((n, 2))
    cov = np.zeros((n, 2, 2))
    # Pixels: the message's covariance (zeros = the scenario default) plus a floor: a front
    # end fitting a clean simulated disk can claim 0.005 px; model errors do not shrink that
    # far, and such weights make the system ill-conditioned.
    value[pixels] = np.c_[m.u, m.v][pixels]
    pix_cov = m.pixel_covariance.reshape(n, 2, 2).copy()
    default = ~np.any(m.pixel_covariance != 0, axis=1)
    pix_cov[default] = np.eye(2) * noise.pixel_sigma ** 2
    cov[pixels] = pix_cov[pixels] + np.eye(2) * noise.pixel_sigma_floor ** 2
    # No pixels: position_camera (in front of the camera) with its covariance, as normalized
    # coordinates.
    keep = pixels.copy()
    for j in np.flatnonzero(~pixels):
        p = m.position_camera_m[j]
        if p[2] <= factors.MIN_DEPTH_M:
            continue
        pcov = m.position_covariance[j].reshape(3, 3)
        if not np.any(pcov):
            pcov = np.eye(3) * noise.position_camera_sigma ** 2
        value[j], cov[j] = factors.position_camera_measurement(p, pcov)
        keep[j] = True
    columns: tuple[np.ndarray, ...] = (node, world, kind, value, cov, ids)
    node, world, kind, value, cov, ids = (a[keep] for a in columns)
    foot = footprints_in_base(ro.camera, kind, value, world[:, 2])
    ok = np.all(np.isfinite(foot), axis=1)
    return LedMeasurements(node[ok], world[ok], kind[ok], value[ok], cov[ok], foot[ok], ids[ok])


# --- odometry increments and calibration ------------------------------------------------------


def odometry_increments(odom: FloatArray) -> FloatArray:
    """Relative motions (N-1, 3) between consecutive odometry poses (N, 3)."""
    return se2_between(odom[:-1], odom[1:])


def nodes_in(values: gtsam.Values, r: RobotNodes) -> tuple[NDArray[np.int64], FloatArray]:
    """The node indices (K,) of robot ``r``'s poses in ``values`` and those poses (K, 3)."""
    keys = np.asarray(values.keys(), dtype=np.int64)
    sel = (keys >> ROBOT_KEY_SHIFT) == r.index + 1
    return keys[sel] & NODE_MASK, gtsam.utilities.extractPose2(values)[sel]


def correct_increments(inc: FloatArray, calib: FloatArray) -> FloatArray:
    """Apply a calibration (distance scale, turn scale, turn per metre, metres per turn) to
    odometry increments (K, 3).

    For a differential drive with wheel radius errors e_l, e_r and wheel separation b, the
    reported distance is d (1 + (e_l + e_r) / 2) + dtheta b (e_r - e_l) / 4 and the reported turn
    is dtheta (1 + (e_l + e_r) / 2) + d (e_r - e_l) / b: to first order, the true increment is a
    scale of the distance plus a distance per turn, and a scale of the turn plus a turn per
    distance.
    """
    s_d, s_a, c, k = calib
    d = np.sign(inc[:, 0]) * np.hypot(inc[:, 0], inc[:, 1])
    dth = s_a * inc[:, 2] + c * d
    rot = 0.5 * (dth - inc[:, 2])  # the chord direction turns by half the change in turn
    cr, sr = np.cos(rot), np.sin(rot)
    half = 0.5 * inc[:, 2]
    tx = s_d * inc[:, 0] + k * inc[:, 2] * np.cos(half)
    ty = s_d * inc[:, 1] + k * inc[:, 2] * np.sin(half)
    return np.stack([cr * tx - sr * ty, sr * tx + cr * ty, dth], axis=-1)


def increment_sensitivity(raw_inc: FloatArray, calib: FloatArray) -> FloatArray:
    """d(tangent of the corrected increment)/d(calibration), (K, 3, 4), by central differences
    (the correction is smooth and cheap, so this is exact to ~1e-10)."""
    base = correct_increments(raw_inc, calib)
    c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
    out = np.zeros((len(raw_inc), 3, 4))
    for j, eps in enumerate((1e-6, 1e-6, 1e-6, 1e-6)):
        d = np.zeros(4)
        d[j] = eps
        hi = correct_increments(raw_inc, calib + d)
        lo = correct_increments(raw_inc, calib - d)
        dt = (hi[:, :2] - lo[:, :2]) / (2 * eps)
        # Right perturbation Z' = Z Exp(delta): the translation part is in Z's own frame.
        out[:, 0, j] = c * dt[:, 0] + s * dt[:, 1]
        out[:, 1, j] = -s * dt[:, 0] + c * dt[:, 1]
        out[:, 2, j] = (hi[:, 2] - lo[:, 2]) / (2 * eps)
    return out


# --- seeding ------------------------------------------------------------------------------------


def _procrustes(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Planar rigid transform (x, y, yaw) minimizing |T(src) - dst| (K >= 2 points)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    yaw = math.atan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]),
                     np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    c, s = math.cos(yaw), math.sin(yaw)
    t = md - np.array([c * ms[0] - s * ms[1], s * ms[0] + c * ms[1]])
    return np.array([t[0], t[1], yaw])


def _robust_alignment(src: FloatArray, dst: FloatArray, prev: FloatArray | None
                      ) -> FloatArray | None:
    """Alignment of footprints to LEDs, trimming outliers (wrong IDs). ``None`` if the points
    do not fix a rotation and there is no previous alignment to keep it from."""
    keep = np.ones(len(src), bool)
    T = None
    for _ in range(4):
        spread = np.ptp(dst[keep], axis=0).max() if keep.sum() else 0.0
        if keep.sum() >= 2 and spread > 0.2:
            T = _procrustes(src[keep], dst[keep])
        elif prev is not None and keep.sum() >= 1:
            # One LED only: keep the previous rotation, fit the translation.
            moved = se2_compose(np.array([0.0, 0.0, prev[2]]),
                                np.c_[src[keep], np.zeros(keep.sum())])[:, :2]
            t = np.median(dst[keep] - moved, axis=0)
            T = np.array([t[0], t[1], prev[2]])
        else:
            return None
        fitted = se2_compose(T, np.c_[src, np.zeros(len(src))])[:, :2]
        res = np.hypot(*(fitted - dst).T)
        new_keep = res < max(0.15, 3.0 * np.median(res[keep]))
        if np.array_equal(new_keep, keep) or new_keep.sum() < 1:
            break
        keep = new_keep
    return T


def seed_tree(robots: list[RobotNodes]) -> dict[str, FloatArray]:
    """Seed poses (N, 3) for the robots of one relative-pose tree.

    Each LED footprint, mapped through the odometry and the scenario's relative poses into the
    root robot's odom frame, must land on its LED in the world: a robust Procrustes per window
    of ``SEED_WINDOW_S`` gives T_world_rootodom piecewise, so odometry drift stays local.
    """
    src, dst, times = [], [], []
    for r in robots:
        m = r.leds
        if not len(m):
            continue
        inc_poses = r.odom[m.node]
        base_in_root = se2_compose(r.T_root_odom, inc_poses)
        q = se2_compose(base_in_root, np.c_[m.footprint_base, np.zeros(len(m))])[:, :2]
        src.append(q)
        dst.append(m.led_world[:, :2])
        times.append(r.stamps_ns[m.node])
    out: dict[str, FloatArray] = {}
    if not src:
        return out
    S, D, Tm = np.concatenate(src), np.concatenate(dst), np.concatenate(times)
    t0 = int(Tm.min())
    win = ((Tm - t0) // int(SEED_WINDOW_S * 1e9)).astype(np.int64)
    global_T = _robust_alignment(S, D, None)
    aligned: dict[int, FloatArray] = {}
    prev = global_T
    for w in np.unique(win):
        sel = win == w
        T = _robust_alignment(S[sel], D[sel], prev)
        if T is not None:
            aligned[int(w)] = T
            prev = T
    if not aligned:
        return out
    wins = np.array(sorted(aligned))
    for r in robots:
        w_node = ((r.stamps_ns - t0) // int(SEED_WINDOW_S * 1e9)).astype(np.int64)
        nearest = wins[np.clip(np.searchsorted(wins, w_node), 0, len(wins) - 1)]
        Tw = np.stack([aligned[int(w)] for w in nearest])
        out[r.name] = se2_compose(se2_compose(Tw, r.T_root_odom), r.odom)
    return out


def residual_spread(res: FloatArray) -> float:
    """The spread of whitened LED residual norms ``res`` (M,) at a solution, in model sigmas,
    never below 1: the median against a clean chi-square(2)'s. A residual holds the
    measurement's noise and the estimate's error; where the estimate is worse than the model
    claims (odometry noisier than its [noise], real data), a gate in model sigmas would throw
    away good observations the estimate cannot follow without them. At most ``SPREAD_MAX``:
    a robot whose typical residual is wider than that does not have noisy odometry, its
    observations contradict it (e.g. every ID wrong), and the gate must not widen to them."""
    if len(res) < SPREAD_MIN_ROWS:
        return 1.0
    return min(max(1.0, gating.median_scale(res)), SPREAD_MAX)


def footprint_misses(m: LedMeasurements, poses: FloatArray, rows: NDArray[np.int64]
                     ) -> FloatArray:
    """LED minus footprint (M, 2), horizontally, of LED ``rows`` seen from ``poses`` (M, 3)."""
    q = se2_compose(poses, np.c_[m.footprint_base[rows], np.zeros(len(rows))])[:, :2]
    return m.led_world[rows, :2] - q


def footprint_residuals(r: RobotNodes, poses: FloatArray) -> FloatArray:
    """Horizontal distance (M,) between each LED and its footprint seen from ``poses``."""
    rows = np.arange(len(r.leds))
    return np.hypot(*footprint_misses(r.leds, poses[r.leds.node], rows).T)


def seed_on_nodes(r: RobotNodes, traj: Trajectory) -> tuple[FloatArray, FloatArray] | None:
    """Poses (N, 3) and body covariances (N, 3, 3) of a seed trajectory at ``r``'s nodes.

    The trajectory (a forward filter's) holds every node from its start on; nodes before it
    follow its first pose back along the odometry, with unknown (NaN) covariance. ``None`` when
    the trajectory is not such a suffix of the nodes.
    """
    first = len(r.stamps_ns) - len(traj)
    if not len(traj) or first < 0 or not np.array_equal(r.stamps_ns[first:], traj.stamps_ns):
        return None
    P = np.empty((len(r.stamps_ns), 3))
    C = np.full((len(r.stamps_ns), 3, 3), np.nan)
    P[first:] = traj.poses
    P[:first] = se2_compose(traj.poses[0][None], se2_between(r.odom[first][None],
                                                            r.odom[:first]))
    if traj.covariances is not None:
        C[first:] = body_covariances(traj.poses, traj.covariances)
    return P, C


def led_places(tree: list[RobotNodes], active_only: bool = False) -> set[tuple[float, float]]:
    """The distinct LED positions (mm-rounded x, y) a tree's robots observed (or kept active):
    a tree needs two to fix position and yaw (one LED leaves the yaw about it free)."""
    out: set[tuple[float, float]] = set()
    for r in tree:
        world = r.leds.led_world[r.leds.active] if active_only else r.leds.led_world
        out.update((float(x), float(y)) for x, y in np.round(world[:, :2], 3))
    return out


def footprint_gate(problem: Problem, tree: list[RobotNodes], distance_m: float) -> None:
    """Deactivate LED measurements whose footprint, seen from the seed, lands farther than
    ``distance_m`` from its LED (the fallback gate when there is no seed covariance)."""
    for r in tree:
        if len(r.leds):
            r.leds.active = footprint_residuals(r, problem.seeds[r.name]) <= distance_m
            r.rejected = int(np.sum(~r.leds.active))


# --- the problem --------------------------------------------------------------------------------


@dataclass
class Problem:
    """Everything the batch and online estimators need, built once from Observations."""

    robots: dict[str, RobotNodes]
    noise: NoiseSettings
    settings: GraphSettings  # [graph]: node rate, kernel, gates and LM iterations, online too
    cameras: dict[str, Camera]
    seeds: dict[str, FloatArray]
    links: list[tuple[str, str, FloatArray, FloatArray]]  # (ref, child, T21, sigma)
    info: dict = field(default_factory=dict)
    map_xy: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (L, 2) every map LED
    # LED positions and camera mountings estimated with the poses (off: nothing has a prior).
    installation: Installation = field(default_factory=Installation)
    _led_cache: dict = field(default_factory=dict)
    _odo_models: dict = field(default_factory=dict)
    _odo_cache: dict = field(default_factory=dict)

    @property
    def active(self) -> list[RobotNodes]:
        return [r for r in self.robots.values() if r.observable]

    # -- factors --

    def kernel_width(self, r: RobotNodes) -> float:
        return self.settings.robust_k if r.robust_k is None else r.robust_k

    def led_noise(self, cov: FloatArray, robust: bool = True, k: float | None = None
                  ) -> gtsam.noiseModel.Base:
        base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float))
        kernel = self.settings.robust_kernel.lower()
        if not robust or kernel == "none":
            return base
        width = self.settings.robust_k if k is None else k
        est: gtsam.noiseModel.mEstimator.Base
        if kernel == "cauchy":
            est = gtsam.noiseModel.mEstimator.Cauchy.Create(width)
        else:
            est = gtsam.noiseModel.mEstimator.Huber.Create(width)
        return gtsam.noiseModel.Robust.Create(est, base)

    def led_factors(self, r: RobotNodes, rows: NDArray[np.int64] | None = None,
                    robust: bool = True) -> list[gtsam.NonlinearFactor]:
        """C++ LED factors of robot ``r`` (active measurements, or the given ``rows``)."""
        cam = self.cameras[r.name]
        offset, cal = factors.camera_offset(cam), factors.calibration(cam)
        m = r.leds
        idx = np.flatnonzero(m.active) if rows is None else rows
        cache: dict[bytes, gtsam.noiseModel.Base] = {}
        out = []
        for i in idx:
            ck = m.cov[i].tobytes()
            model = cache.get(ck)
            if model is None:
                model = cache[ck] = self.led_noise(m.cov[i], robust, self.kernel_width(r))
            key = r.key(int(m.node[i]))
            if m.kind[i] == 0:
                out.append(factors.pixel_factor(key, m.led_world[i], m.value[i], offset, cal,
                                                model))
            else:
                out.append(factors.position_camera_factor(key, m.led_world[i], m.value[i],
                                                          offset, model))
        return out

    def odometry(self, r: RobotNodes) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(raw increments, corrected increments, sigmas), each (N-1, 3)."""
        raw = odometry_increments(r.odom)
        corr = correct_increments(raw, r.calibration)
        sig = factors.odometry_sigmas(np.hypot(raw[:, 0], raw[:, 1]), raw[:, 2], self.noise,
                                      r.odometry_variance_scale)
        return raw, corr, sig

    def odometry_factors(self, r: RobotNodes, increments: NDArray[np.int64] | None = None
                         ) -> list[gtsam.NonlinearFactor]:
        """Between factors of consecutive nodes (increment i joins nodes i and i + 1): all of
        them, or those of the given ``increments``."""
        _, corr, sig = self.odometry(r)
        # Sigmas do not depend on the calibration: built once per noise model.
        cache_key = (r.name, r.odometry_variance_scale.tobytes())
        models = self._odo_models.get(cache_key)
        if models is None:
            models = self._odo_models[cache_key] = [gtsam.noiseModel.Diagonal.Sigmas(s)
                                                    for s in sig]
        base = (r.index + 1) << ROBOT_KEY_SHIFT
        Between, Pose2 = gtsam.BetweenFactorPose2, gtsam.Pose2
        which = range(len(corr)) if increments is None else [int(i) for i in increments]
        rows = corr.tolist()
        return [Between(base | i, base | (i + 1), Pose2(*rows[i]), models[i]) for i in which]

    def cached_odometry_factors(self, r: RobotNodes) -> list[gtsam.NonlinearFactor]:
        """:meth:`odometry_factors`, rebuilt only when the calibration or the noise changed."""
        key = r.calibration.tobytes() + r.odometry_variance_scale.tobytes()
        hit = self._odo_cache.get(r.name)
        if hit is None or hit[0] != key:
            hit = self._odo_cache[r.name] = (key, self.odometry_factors(r))
        return hit[1]

    def cached_led_factors(self, r: RobotNodes) -> list[gtsam.NonlinearFactor]:
        """:meth:`led_factors` of the active rows, rebuilt only when gating changed them."""
        mask = r.leds.active.tobytes() + np.float64(self.kernel_width(r)).tobytes()
        hit = self._led_cache.get(r.name)
        if hit is None or hit[0] != mask:
            hit = self._led_cache[r.name] = (mask, self.led_factors(r))
        return hit[1]

    def link_factors(self) -> list[gtsam.NonlinearFactor]:
        """Initial relative poses (T21/Q21, eq. 9) as between factors of the first poses."""
        out: list[gtsam.NonlinearFactor] = []
        for ref, child, T21, sigma in self.links:
            a, b = self.robots[ref], self.robots[child]
            if not (a.observable and b.observable):
                continue
            A, B = se2_inverse(a.odom[0]), b.odom[0]
            Z = se2_compose(se2_compose(A, T21), B)
            # Propagate the sigmas of T21 (x, y, yaw in the reference's odom frame) to the
            # tangent of the between measurement (linear in the perturbation).
            J = np.zeros((3, 3))
            eps = 1e-6
            Zi = gtsam.Pose2(*Z).inverse()
            for k in range(3):
                d = np.zeros(3)
                d[k] = eps
                Zk = se2_compose(se2_compose(A, T21 + d), B)
                J[:, k] = gtsam.Pose2.Logmap(Zi.compose(gtsam.Pose2(*Zk))) / eps
            cov = J @ np.diag(np.square(sigma)) @ J.T
            out.append(gtsam.BetweenFactorPose2(a.key(0), b.key(0), gtsam.Pose2(*Z),
                                                gtsam.noiseModel.Gaussian.Covariance(cov)))
        return out

    def graph(self, robust: bool = True) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for r in self.active:
            for f in self.cached_odometry_factors(r):
                g.add(f)
            for f in (self.cached_led_factors(r) if robust else
                      self.led_factors(r, robust=False)):
                g.add(f)
        for f in self.link_factors():
            g.add(f)
        return g

    def values(self, poses: dict[str, FloatArray]) -> gtsam.Values:
        v = gtsam.Values()
        for r in self.active:
            P = poses[r.name]
            for i in range(len(P)):
                v.insert(r.key(i), gtsam.Pose2(P[i, 0], P[i, 1], P[i, 2]))
        return v

    # -- reading results, gating, calibration --

    def poses_from(self, values: gtsam.Values, r: RobotNodes) -> FloatArray:
        """Poses (N, 3) of robot ``r`` in ``values`` (vectorized read of all Pose2)."""
        P = np.zeros((len(r.stamps_ns), 3))
        nodes, poses = nodes_in(values, r)
        P[nodes] = poses
        return P

    def led_predictions(self, r: RobotNodes, poses: FloatArray, rows: NDArray[np.int64]
                        ) -> FloatArray:
        """Predicted measurements (M, 2) of LED ``rows`` from ``poses`` (M, 3), one per row:
        pixels (kind 0) or normalized coordinates (kind 1), vectorized."""
        cam = self.cameras[r.name]
        _, pc = self._leds_in_base_and_camera(r, poses, rows)
        return np.where((r.leds.kind[rows] == 0)[:, None], cam.project(pc),
                        pc[:, :2] / pc[:, 2:3])

    def _leds_in_base_and_camera(self, r: RobotNodes, poses: FloatArray,
                                 rows: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
        """LED ``rows`` in the base frame (M, 3) and in the camera's optical frame (M, 3) from
        ``poses`` (M, 3): :func:`factors.led_in_camera`, vectorized."""
        T = self.cameras[r.name].T_base_camera
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        d = r.leds.led_world[rows] - np.c_[poses[:, :2], np.zeros(len(rows))]
        pb = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
        return pb, (pb - T[:3, 3]) @ T[:3, :3]

    def led_jacobians(self, r: RobotNodes, poses: FloatArray, rows: NDArray[np.int64]
                      ) -> FloatArray:
        """Jacobians (M, 2, 3) of :meth:`led_predictions` wrt the body tangent of ``poses``
        (GTSAM's x' = x Exp(delta)), analytic and vectorized: the chain of
        :func:`factors.project_led` (eqs. 1-5) for pixels, of its first two links for
        normalized coordinates."""
        cam = self.cameras[r.name]
        pb, pc = self._leds_in_base_and_camera(r, poses, rows)
        dpb = np.zeros((len(rows), 3, 3))  # the LED in the base frame (factors.led_in_camera)
        dpb[:, 0, 0] = dpb[:, 1, 1] = -1.0
        dpb[:, 0, 2], dpb[:, 1, 2] = pb[:, 1], -pb[:, 0]
        Hc = np.einsum("ji,mjk->mik", cam.T_base_camera[:3, :3], dpb)
        # factors.normalized_from_camera's Jacobian, without its refusal of points behind the
        # camera: a gate tests whatever a wild prediction gives.
        X, Y, Z = pc[:, 0], pc[:, 1], pc[:, 2]
        Jn = np.zeros((len(rows), 2, 3))
        Jn[:, 0, 0] = Jn[:, 1, 1] = 1.0 / Z
        Jn[:, 0, 2], Jn[:, 1, 2] = -X / Z**2, -Y / Z**2
        Hn = Jn @ Hc
        _, Jd = factors.distort_with_jacobian(np.stack([X / Z, Y / Z], -1), cam.distortion)
        Hp = np.array([cam.fx, cam.fy])[None, :, None] * (Jd @ Hn)
        return np.where((r.leds.kind[rows] == 0)[:, None, None], Hp, Hn)

    def whitened_residuals(self, r: RobotNodes, poses: FloatArray) -> FloatArray:
        """Mahalanobis norm (M,) of every LED measurement's error at ``poses`` (vectorized)."""
        m = r.leds
        if not len(m):
            return np.zeros(0)
        rows = np.arange(len(m))
        e = self.led_predictions(r, poses[m.node], rows) - m.value
        sol = np.linalg.solve(m.cov, e[..., None])[..., 0]
        return np.sqrt(np.maximum(np.sum(e * sol, axis=1), 0.0))

    def innovation_test(self, r: RobotNodes, poses: FloatArray, covs_body: FloatArray,
                        rows: NDArray[np.int64]) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Chi-square statistic (M,) of LED ``rows`` against their prediction from ``poses``
        (M, 3) with body covariances ``covs_body`` (M, 3, 3), and whether another map LED is
        as plausible (M,) (see :mod:`vo_mrcl.gating`)."""
        m = r.leds
        e = m.value[rows] - self.led_predictions(r, poses, rows)
        H = self.led_jacobians(r, poses, rows)
        d2 = gating.mahalanobis2(e, H, covs_body, m.cov[rows])
        both = gating.footprint_ambiguous(poses, covs_body, m.footprint_base[rows],
                                          m.led_world[rows, :2], self.map_xy,
                                          self.gate_threshold)
        return d2, both

    @property
    def gate_threshold(self) -> float:
        return gating.chi2_threshold(self.settings.gate_probability)

    def seed_gate(self, r: RobotNodes, covs_body: FloatArray) -> gating.GateCounts:
        """Initial LED activity of ``r``: the chi-square test at the seed, whose body
        covariances (N, 3, 3) say how far it may be off (NaN: unknown, accept)."""
        m = r.leds
        counts = gating.GateCounts()
        if not len(m):
            return counts
        known = np.all(np.isfinite(covs_body[m.node].reshape(len(m), -1)), axis=1)
        rows = np.flatnonzero(known)
        active = np.ones(len(m), bool)
        if len(rows):
            node = m.node[rows]
            d2, both = self.innovation_test(r, self.seeds[r.name][node], covs_body[node], rows)
            ok = d2 <= self.gate_threshold
            active[rows] = ok
            counts.by_id = int(np.sum(ok & both))
        counts.accepted = int(np.sum(active)) - counts.by_id
        counts.rejected = int(np.sum(~active))
        r.leds.active = active
        r.rejected = counts.rejected
        return counts

    def gate(self, poses: dict[str, FloatArray]) -> int:
        """Deactivate LED measurements whose whitened residual exceeds ``gate_sigma`` at the
        solved poses (implausible IDs or blunders), in units of the robot's residual spread
        where that is wider than the model's (:func:`residual_spread`); returns how many
        changed state."""
        changed = 0
        for r in self.active:
            if not len(r.leds):
                continue
            res = self.whitened_residuals(r, poses[r.name])
            new = res <= self.settings.gate_sigma * residual_spread(res)
            changed += int(np.sum(new != r.leds.active))
            r.leds.active = new
            r.rejected = int(np.sum(~new))
        return changed

    def calibration_system(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                           tree: list[RobotNodes]) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The odometry calibration of every robot of ``tree`` jointly with the poses, as
        (Y (n, 4R), Schur complement (4R, 4R), right-hand side (4R,)).

        The graph (built by :meth:`graph` for ``tree``) is linearized in C++ and exported as a
        sparse Jacobian A (columns: the poses in key order); the calibration columns B are added
        for the odometry rows and the poses are eliminated by a sparse factorization of
        H = A'A: Y = H^-1 A'B is how the poses move with the calibration, the Schur complement
        B'B - B'A Y (plus the ridge prior) the calibration's information with the poses free.
        Cost: one sparse factorization, linear in the number of poses for chains.

        With installation parameters (:class:`~vo_mrcl.installation.Installation`), their
        columns follow the odometry calibration's (the free ones, in the installation's order)
        with their priors, so both are estimated jointly with the poses.
        """
        Y, schur, rhs = self._calibration_solution(graph, values, tree)
        return Y[:, :-1], schur, rhs

    def _calibration_solution(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                              tree: list[RobotNodes]) -> tuple[FloatArray, FloatArray, FloatArray]:
        """:meth:`calibration_system`, with H^-1 A'b (the poses' Gauss-Newton step with the
        calibration held) as Y's last column."""
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        # Only the sparse matrix is kept: the linearized graph and the triplets go before the
        # factorization, which is this step's (and the whole batch's) memory peak.
        S = graph.linearize(values).sparseJacobian_()
        rows, cols, vals = S[0].astype(np.int64) - 1, S[1].astype(np.int64) - 1, S[2]
        del S
        n = values.dim()
        m = int(rows.max()) + 1
        is_b = cols == n
        b = np.zeros(m)
        b[rows[is_b]] = vals[is_b]
        A = sp.csc_matrix((vals[~is_b], (rows[~is_b], cols[~is_b])), shape=(m, n))
        del rows, cols, vals, is_b
        B = self._calibration_columns(tree, m)
        R = len(tree)
        prior = np.concatenate([self.calibration_prior_sigma(r) ** -2.0 for r in tree])
        theta = np.concatenate([r.calibration for r in tree])
        theta0 = np.tile(NO_CALIBRATION, R)
        inst = self.installation
        if inst.enabled:
            free = inst.free
            B = sp.hstack([B, self._installation_columns(tree, values, m)]).tocsc()
            prior = np.concatenate([prior, inst.prior_sigma[free] ** -2.0])
            theta = np.concatenate([theta, inst.vector[free]])
            theta0 = np.concatenate([theta0, np.zeros(int(free.sum()))])
        lu = spla.splu((A.T @ A).tocsc(), permc_spec="COLAMD")
        AtB = _flush_tiny((A.T @ B).toarray())
        Y = _flush_tiny(lu.solve(np.column_stack([AtB, A.T @ b])))
        schur = (B.T @ B).toarray() - AtB.T @ Y[:, :-1] + np.diag(prior)
        rhs = B.T @ b - AtB.T @ Y[:, -1] - prior * (theta - theta0)
        return Y, schur, rhs

    def calibration_prior_sigma(self, r: RobotNodes) -> FloatArray:
        """Ridge prior sigmas (4,) of ``r``'s odometry calibration. A camera mounted off the
        axis sideways moves forward and back as the robot turns, exactly as the metres-per-
        radian term does, so where the mounting is estimated that term is held near none: a
        differential drive's comes from unequal wheel radii and is under a millimetre per
        radian, a hand-placed camera is off by centimetres."""
        sigma = np.array(CALIB_PRIOR_SIGMA, float)
        if self.installation.mount_column(r.name) is not None:
            sigma[3] = MOUNTED_M_PER_RAD_SIGMA
        return sigma

    def _calibration_columns(self, tree: list[RobotNodes], m: int) -> Any:  # scipy csc_matrix
        """Whitened Jacobian (m, 4R) of the linearized graph's rows in the calibration terms:
        nonzero on the odometry rows, which come first in each robot's block of factors."""
        import scipy.sparse as sp

        rows, cols, vals = [], [], []
        row = 0
        for k, r in enumerate(tree):
            raw, _, sig = self.odometry(r)
            # Whitened error of a between factor moves by -delta / sigma.
            W = -increment_sensitivity(raw, r.calibration) / sig[:, :, None]  # (K, 3, 4)
            K = len(raw)
            rr = row + 3 * np.arange(K)[:, None, None] + np.arange(3)[None, :, None]
            cc = NC * k + np.arange(NC)[None, None, :]
            rows.append(np.broadcast_to(rr, W.shape).ravel())
            cols.append(np.broadcast_to(cc, W.shape).ravel())
            vals.append(W.ravel())
            row += 3 * K + 2 * int(r.leds.active.sum())
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(m, NC * len(tree)))

    def led_row_weights(self, r: RobotNodes, poses: FloatArray, rows: NDArray[np.int64]
                        ) -> FloatArray:
        """Whitening matrices (M, 2, 2) of LED ``rows`` as the C++ factors linearize them at
        ``poses`` (N, 3): sqrt(kernel weight) * R with R'R = cov^-1 (upper Cholesky factor,
        as GTSAM's Gaussian model), the kernel weight at the whitened error's norm."""
        m = r.leds
        R = np.swapaxes(np.linalg.cholesky(np.linalg.inv(m.cov[rows])), 1, 2)
        e = self.led_predictions(r, poses[m.node[rows]], rows) - m.value[rows]
        d = np.linalg.norm(np.einsum("mij,mj->mi", R, e), axis=1)
        k = self.kernel_width(r)
        kernel = self.settings.robust_kernel.lower()
        if kernel == "huber":
            w = np.where(d <= k, 1.0, k / np.maximum(d, 1e-300))
        elif kernel == "cauchy":
            w = 1.0 / (1.0 + (d / k) ** 2)
        else:
            w = np.ones(len(rows))
        return np.sqrt(w)[:, None, None] * R

    def _installation_columns(self, tree: list[RobotNodes], values: gtsam.Values, m: int
                              ) -> Any:  # scipy csc_matrix
        """Whitened Jacobian (m, P) of the linearized graph's LED rows in the installation's
        free parameters (:func:`vo_mrcl.factors.installation_jacobians`); the LED rows of a
        robot follow its odometry rows."""
        import scipy.sparse as sp

        inst = self.installation
        index = np.cumsum(inst.free) - 1  # parameter -> column among the free ones
        rows, cols, vals = [], [], []
        row = 0
        for r in tree:
            act = np.flatnonzero(r.leds.active)
            first = row + 3 * (len(r.stamps_ns) - 1)
            row = first + 2 * len(act)
            if not len(act):
                continue
            lm = r.leds
            poses = self.poses_from(values, r)
            J_led, J_mount = factors.installation_jacobians(
                poses[lm.node[act]], inst.map_cameras[r.name], inst.robot_mount(r.name),
                lm.led_world[act], lm.kind[act])
            W = self.led_row_weights(r, poses, act)
            rr = first + 2 * np.arange(len(act))[:, None] + np.arange(2)[None, :]  # (M, 2)
            led_col = inst.led_columns(lm.led_id[act])
            blocks = [(W @ J_led, led_col[:, None] + np.arange(2)[None, :], led_col >= 0)]
            mc = inst.mount_column(r.name)
            if mc is not None:
                blocks.append((W @ J_mount, np.broadcast_to(mc + np.arange(4), (len(act), 4)),
                               np.ones(len(act), bool)))
            for Jw, cc, use in blocks:
                keep = np.broadcast_to(use[:, None, None] &
                                       inst.free[np.clip(cc, 0, None)][:, None, :], Jw.shape)
                full_r = np.broadcast_to(rr[:, :, None], Jw.shape)
                full_c = np.broadcast_to(index[np.clip(cc, 0, None)][:, None, :], Jw.shape)
                rows.append(full_r[keep])
                cols.append(full_c[keep])
                vals.append(Jw[keep])
        n = int(inst.free.sum())
        if not rows:
            return sp.csc_matrix((m, n))
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(m, n))

    def apply_installation(self) -> None:
        """Write the installation's current corrections into the LED measurements and the
        cameras every factor and prediction uses (the LED factors are rebuilt)."""
        inst = self.installation
        for r in self.robots.values():
            if len(r.leds):
                r.leds.led_world = inst.led_rows_world_m(r.leds.led_id)
            if r.name in inst.map_cameras:
                self.cameras[r.name] = inst.camera(r.name)
        self._led_cache.clear()

    def joint_step(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                   tree: list[RobotNodes], significance: float = 0.0
                   ) -> tuple[FloatArray, gtsam.Values]:
        """Gauss-Newton step (R, 4) of every robot's odometry calibration, jointly with the
        poses, and ``values`` moved by the poses' part of that step (the solution it predicts:
        where a solve from the new calibration lands, to first order). With ``significance``
        > 0, a term the data do not show to differ from none by that many standard errors is
        set to none (the batch: four terms fitted to the noise of exact odometry made it worse,
        e.g. 1.17 against 0.47 mm on ten robots), and the poses follow the step as taken. The
        installation's parameters, which have priors, take their part of the same step
        (:meth:`step_installation`)."""
        Y, schur, rhs = self._calibration_solution(graph, values, tree)
        theta = np.concatenate([r.calibration for r in tree])
        none = np.tile(NO_CALIBRATION, len(tree))
        n = NC * len(tree)
        full = self.solve_calibration(schur, rhs, n)
        new = theta + full[:n]
        if significance > 0:
            sigma = np.sqrt(np.diag(np.linalg.inv(schur)))[:n]
            new = np.where(np.abs(new - none) > significance * sigma, new, none)
        self.step_installation(full[n:])
        # The normal equations' first block row: H dx + A'B dtheta = A'b.
        dx = Y[:, -1] - Y[:, :-1] @ np.concatenate([new - theta, full[n:]])
        return (new - theta).reshape(len(tree), NC), retract_poses(values, tree, dx)

    def solve_calibration(self, schur: FloatArray, rhs: FloatArray, n_odometry: int
                          ) -> FloatArray:
        """The step of :meth:`calibration_system`: plain Gauss-Newton for the odometry
        calibration, restricted to what the data observe for the installation's parameters
        (:func:`vo_mrcl.installation.observable_step`)."""
        if len(rhs) == n_odometry:
            return np.asarray(np.linalg.solve(schur, rhs), float)  # numpy's stub says floating
        sigma = self.installation.prior_sigma[self.installation.free]
        return observable_step(schur, rhs, n_odometry, sigma,
                               self.installation.min_information)

    def step_installation(self, step_free: FloatArray) -> None:
        """Move the installation's free parameters by ``step_free`` and apply them."""
        if not len(step_free):
            return
        step = np.zeros(self.installation.size)
        step[self.installation.free] = step_free
        self.installation.add(step)
        self.apply_installation()

    def report_installation(self, schur: FloatArray, tree: list[RobotNodes]) -> None:
        """Put the installation as ``tree``'s calibration system ``schur`` estimates it into
        ``info["installation"]``: each camera of the tree's robots, and each LED from the tree
        that informs it most (another tree's robots may see it better)."""
        report = installation_report(self.installation, schur, NC * len(tree))
        names = {r.name for r in tree}
        old = self.info.get("installation", {"leds": [], "cameras": []})
        cameras = [c for c in old["cameras"] if c["robot"] not in names] + [
            c for c in report["cameras"] if c["robot"] in names]
        best = {row["id"]: row for row in old["leds"]}
        for row in report["leds"]:
            mine = best.get(row["id"])
            if mine is None or np.nansum(row["sigma_ratio"]) < np.nansum(mine["sigma_ratio"]):
                best[row["id"]] = row
        self.info["installation"] = {"leds": [best[i] for i in sorted(best)],
                                     "cameras": sorted(cameras, key=lambda c: c["robot"])}

    def calibration_covariances(self, Y: FloatArray, schur: FloatArray,
                                tree: list[RobotNodes]) -> dict[str, FloatArray]:
        """What the calibration's own uncertainty adds to each pose's marginal covariance
        (body frame, N x 3 x 3 per robot) from the calibration system (``Y``, ``schur``) of
        :meth:`calibration_system`: Y_i S^-1 Y_i' (the block inverse of the joint
        information), which marginals that hold the calibration fixed leave out."""
        cov = np.linalg.inv(schur)
        # The sparse Jacobian's columns: every pose of the tree, in key order.
        keys = sorted(k for r in tree for k in r.keys)
        col = {k: 3 * i for i, k in enumerate(keys)}
        out = {}
        for r in tree:
            idx = np.array([col[k] for k in r.keys])[:, None] + np.arange(3)
            Yr = Y[idx]  # (N, 3, 4R)
            out[r.name] = np.einsum("nia,ab,njb->nij", Yr, cov, Yr)
        return out


def retract_poses(values: gtsam.Values, tree: list[RobotNodes], dx: FloatArray) -> gtsam.Values:
    """``values`` moved by the tangent step ``dx`` (3 per pose of ``tree``, the poses in key
    order as in the calibration system's columns)."""
    step = gtsam.VectorValues()
    for i, k in enumerate(sorted(k for r in tree for k in r.keys)):
        step.insert(k, dx[3 * i:3 * i + 3])
    return values.retract(step)


TINY = 1e-150  # below this an entry of the calibration system's dense blocks is zero


def _flush_tiny(X: FloatArray) -> FloatArray:
    """``X`` with entries below :data:`TINY` in magnitude set to zero: the poses far from a
    robot's calibration terms hold such values, and their products underflow to subnormal
    numbers, which the CPU multiplies tens of times slower (0.5 s against 0.01 s for the
    Schur complement of three robots over 180 s)."""
    return np.where(np.abs(X) < TINY, 0.0, X)


def calibrate_installation(problem: Problem, tree: list[RobotNodes], values: gtsam.Values,
                           solve: Callable[[gtsam.NonlinearFactorGraph, gtsam.Values],
                                           gtsam.Values]) -> gtsam.Values:
    """Step the installation's parameters (jointly with the poses and the odometry
    calibration, :meth:`Problem.calibration_system`) a few rounds before any gating: a tilted
    camera or a misplaced LED leaves residuals that the gate at the first solution would
    reject, taking the very observations that show the fault with them. The seed's gate saw
    the faults as outliers too, so the LED observations are judged again first, by their
    footprint at the solution, as far off as a faulty installation can put it (wrong ids land
    metres away). Returns the values of the last solve, before the last step (the caller
    solves the graph the step made)."""
    inst = problem.installation
    sigma = inst.prior_sigma[inst.free]
    values = solve(problem.graph(), values)
    for r in tree:
        if len(r.leds):
            r.leds.active = footprint_residuals(r, problem.poses_from(values, r)) <= \
                INSTALLATION_GATE_M
    for k in range(INSTALLATION_ROUNDS):
        _, schur, rhs = problem.calibration_system(problem.graph(), values, tree)
        step = problem.solve_calibration(schur, rhs, NC * len(tree))[NC * len(tree):]
        problem.step_installation(step)
        if k + 1 == INSTALLATION_ROUNDS or \
                np.max(np.abs(step) / sigma, initial=0.0) < INSTALLATION_STEP_TOL:
            break
        values = solve(problem.graph(), values)
    return values


def build_problem(observations: Observations,
                  seeds: dict[str, Trajectory] | None = None) -> Problem:
    """Nodes, measurements, seeds and observability of every robot (no GTSAM solve).

    ``seeds`` (robot -> trajectory with world covariances at node times, e.g. from a forward
    filter) replace the odometry alignment and gate the LED observations by the chi-square test
    against them; without, every LED observation starts active.
    """
    sc = observations.scenario
    roots = odom_frames_in_root(sc)
    robots: dict[str, RobotNodes] = {}
    cameras = {}
    for index, robot in enumerate(sc.robots):
        ro = observations.robots[robot.name]
        stamps = node_stamps(ro, sc.graph.node_rate_hz)
        odom = ro.odometry.pose_at(stamps)
        leds = led_measurements(ro, stamps, sc, sc.noise)
        root, T_root_odom, _ = roots[robot.name]
        robots[robot.name] = RobotNodes(robot.name, index, stamps, odom, leds, root, T_root_odom)
        cameras[robot.name] = ro.camera
    links = [(r.initial_relative_pose.reference, r.name, r.initial_relative_pose.T_ref_odom,
              np.asarray(r.initial_relative_pose.sigma, float))
             for r in sc.robots if r.initial_relative_pose is not None]
    # Observability per tree (the relative poses join robots): see led_places.
    trees: dict[str, list[RobotNodes]] = {}
    for r in robots.values():
        trees.setdefault(r.root, []).append(r)
    seeds = seeds or {}
    all_seeds: dict[str, FloatArray] = {}
    covs: dict[str, FloatArray] = {}
    for tree in trees.values():
        places = led_places(tree)
        if len(places) < 2:
            why = ("no LED observation" if not places else
                   "only one LED position seen (yaw about it is unobservable)")
            for r in tree:
                r.observable = False
                r.reason = f"{why} in robots {', '.join(t.name for t in tree)}"
            continue
        for r in tree:
            given = seed_on_nodes(r, seeds[r.name]) if r.name in seeds else None
            if given is not None:
                all_seeds[r.name], covs[r.name] = given
        if any(r.name not in all_seeds for r in tree):
            aligned = seed_tree(tree)
            all_seeds.update({k: v for k, v in aligned.items() if k not in all_seeds})
        for r in tree:
            if r.name not in all_seeds:
                r.observable = False
                r.reason = "LED footprints do not fix the odometry frame"
    map_xy = np.array([led.position_world_m[:2] for led in sc.leds.values()], float)
    installation = Installation.from_scenario(sc)
    installation.map_cameras = dict(cameras)
    problem = Problem(robots, sc.noise, sc.graph, cameras, all_seeds, links, map_xy=map_xy,
                      installation=installation)
    counts = gating.GateCounts()
    for name, C in covs.items():
        if robots[name].observable:
            counts.add(problem.seed_gate(robots[name], C))
    problem.info["seed_gate"] = counts.as_dict()
    return problem
