"""Convert UTIAS MRCLAM Dataset 6 (real recordings) into a vo_mrcl log.

Behind ``vo-mrcl convert mrclam [--data DIR] --out LOG.mcap [--one-at-a-time]
[--robots 1,2,3,4,5] [--start S --duration D] [--scenario-out graphs/mrclam6.toml]
[--odom-rate 50] [--relative-sigma 0.01,0.01,0.01] [--force]``. ``--data`` defaults to
``../shared/data/mrclam6`` next to the repository checkout. ``--start`` is in seconds after the
common start (the first instant at which every selected robot has odometry and ground truth);
``--duration`` limits the log length (default: to the end of the data).

What the log holds (contract: docs/log-format.md):

- ``/robotN/odom``: the recorded (v, w) integrated exactly along circular arcs, each command held
  until the next sample (zero-order hold). The robot's odom frame is its pose at its first
  message (rule 12: identity there). The raw commands are logged at ~100 Hz with gaps of up to
  1 s while the robot moves, so poses are written on a uniform grid (``--odom-rate``, default
  50 Hz) evaluated on the exact arcs: linear interpolation between grid poses is then accurate.
  ``--odom-rate 0`` writes one message per raw sample instead. twist = the held (v, w).
- ``/robotN/ground_truth``: the Vicon poses (Vicon frame = ``world``), every sample.
- ``/robotN/led``: one ``LedObservation`` per landmark sighting. ``led_id`` = the landmark's
  subject number (6-20, as in ``Landmark_Groundtruth.dat``), ``position_world`` from the map, u,
  v and radius NaN, ``pixel_covariance`` zeros, ``position_camera`` and ``position_covariance``
  from the range and bearing (below). Sightings of robots (subjects 1-5) and of barcodes not in
  ``Barcodes.dat`` are dropped and counted (a later issue may use robot sightings).
- ``/tf_static``: base_footprint -> camera_optical of every robot, as in the scenario.
- the scenario (also written to ``--scenario-out``) embedded as ``scenario.toml``.

The sensor model. MRCLAM's monocular camera gives range r and bearing b of a landmark tube in the
robot's horizontal plane. vo_mrcl's estimators expect an upward camera seeing points at a known
height, so the sighting is expressed as a point on a virtual ceiling ``LANDMARK_HEIGHT_M`` above
the camera: every landmark gets z = LANDMARK_HEIGHT_M in the map, the camera sits at the base
origin with the contract's upward rotation (optical z up, image down = robot forward), and

    offset_base = (r cos b, r sin b, z_L - t_z),   position_camera = R_bc^T offset_base.

The planar geometry is exact; the height is a convention that only sets the scale of the
normalized coordinates. The covariance is J diag(sr^2, sb^2) J^T in the base plane (J the
Jacobian of (r cos b, r sin b) w.r.t. (r, b)), a (1 mm)^2 z variance, rotated into the optical
frame. sr and sb are estimated per robot from the whole recording against the Vicon ground
truth (1.4826 x median absolute deviation; sightings where the ground truth has a gap > 0.1 s
are left out) and written into the scenario's header comments.

``--one-at-a-time`` emulates the single-LED regime: of the sightings of one image (same stamp)
the closest landmark is kept, and only if it is at least 0.5 s after the robot's previous kept
sighting; everything else is dropped and counted.

The initial relative poses (robot2..robotN relative to the first selected robot) come from the
ground truth: T_1_k = inverse(GT_1(t0_1)) * GT_k(t0_k) with t0_k robot k's first odometry
message in the log, GT linearly interpolated. Known properties of the data: Robot 1's ground
truth ends ~128 s before its odometry (its odometry is kept), Robot 4's has one ~2 s gap, and
the robots are moving at the start (contract rule 12 asks for rest; the data cannot give it).
"""

from __future__ import annotations

import heapq
import math
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.errors import ConversionError
from vo_mrcl.geometry import (
    FloatArray,
    compose_increments,
    float4,
    interpolate_se2,
    quat_to_rotation,
    se2_between,
    wrap_angle,
    yaw_to_quat,
)
from vo_mrcl.logio import LogWriter, topic_for
from vo_mrcl.records import GroundTruth, LedObservation, Odometry, Record, StaticTransform

# ../shared/data/mrclam6 beside the repository checkout (vo_mrcl/convert/ is two down).
DEFAULT_DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "mrclam6"
ROBOT_SUBJECTS = (1, 2, 3, 4, 5)  # subjects 1-5 are robots, 6-20 landmarks (Barcodes.dat)
LANDMARK_HEIGHT_M = 1.0  # virtual ceiling height of every landmark (see the module docstring)
TUBE_RADIUS_M = 0.05  # nominal landmark tube radius (unused by position_camera estimators)
CAMERA_TRANSLATION_M = (0.0, 0.0, 0.0)
CAMERA_QUAT_XYZW = (0.0, 0.0, -0.7071068, 0.7071068)  # contract's upward camera
Z_VARIANCE_M2 = 1e-6  # (1 mm)^2: the virtual height is exact by construction
ONE_AT_A_TIME_GAP_S = 0.5
GT_MAX_GAP_S = 0.1  # ground truth brackets wider than this are treated as missing
MAD_TO_SIGMA = 1.4826  # std of a Gaussian from its median absolute deviation
DEFAULT_ODOM_RATE_HZ = 50.0
DEFAULT_RELATIVE_SIGMA = (0.01, 0.01, 0.01)


# --- reading the dataset ----------------------------------------------------------------------


@dataclass(frozen=True)
class RobotData:
    """One robot's raw files; times in ns (N,), UNIX epoch."""

    subject: int
    odom_ns: NDArray[np.int64]
    odom_vw: FloatArray  # (N, 2): v m/s, w rad/s
    gt_ns: NDArray[np.int64]
    gt_pose: FloatArray  # (M, 3): x, y, theta in world (Vicon)
    meas_ns: NDArray[np.int64]
    meas_barcode: NDArray[np.int64]
    meas_rb: FloatArray  # (K, 2): range m, bearing rad

    @property
    def name(self) -> str:
        return f"robot{self.subject}"


@dataclass(frozen=True)
class Dataset:
    """The robots' files, the barcode table and the landmark map of one dataset folder."""

    robots: dict[int, RobotData]  # by subject number, in the order asked for
    barcode_subject: dict[int, int]  # barcode -> subject
    landmarks: dict[int, tuple[float, float]]  # subject -> (x, y) in world
    source: Path


def seconds_to_ns(t_s: NDArray[np.float64]) -> NDArray[np.int64]:
    """UNIX seconds (float, ms resolution in MRCLAM) to integer ns, rounded to the microsecond."""
    return np.round(np.asarray(t_s, float) * 1e6).astype(np.int64) * 1000


def read_table(path: Path, columns: int) -> FloatArray:
    """A whitespace-separated MRCLAM ``.dat`` file (``#`` header lines) as (N, columns)."""
    if not path.is_file():
        raise ConversionError(f"{path}: missing; give --data the MRCLAM dataset folder")
    try:
        table = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as err:
        raise ConversionError(f"{path}: not a numeric MRCLAM table ({err}); "
                              "use the unmodified dataset files") from err
    if table.size == 0:
        return np.zeros((0, columns))
    if table.shape[1] != columns:
        raise ConversionError(f"{path}: has {table.shape[1]} columns, expected {columns}; "
                              "use the unmodified dataset files")
    return table


def load_dataset(data_dir: Path, subjects: Sequence[int] = ROBOT_SUBJECTS) -> Dataset:
    """Read Barcodes.dat, Landmark_Groundtruth.dat and the three files of each robot."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ConversionError(f"{data_dir}: no such dataset folder; pass --data DIR")
    barcodes = read_table(data_dir / "Barcodes.dat", 2)
    barcode_subject = {int(b): int(s) for s, b in barcodes}
    marks = read_table(data_dir / "Landmark_Groundtruth.dat", 5)
    landmarks = {int(row[0]): (float(row[1]), float(row[2])) for row in marks}
    robots: dict[int, RobotData] = {}
    for s in subjects:
        odom = read_table(data_dir / f"Robot{s}_Odometry.dat", 3)
        gt = read_table(data_dir / f"Robot{s}_Groundtruth.dat", 4)
        meas = read_table(data_dir / f"Robot{s}_Measurement.dat", 4)
        if len(odom) == 0:
            raise ConversionError(f"{data_dir / f'Robot{s}_Odometry.dat'}: no samples; "
                                  "every converted robot needs odometry")
        gt_order = np.argsort(gt[:, 0], kind="stable")
        robots[s] = RobotData(
            subject=s,
            odom_ns=seconds_to_ns(odom[:, 0]), odom_vw=odom[:, 1:3].copy(),
            gt_ns=seconds_to_ns(gt[gt_order, 0]), gt_pose=gt[gt_order, 1:4].copy(),
            meas_ns=seconds_to_ns(meas[:, 0]), meas_barcode=meas[:, 1].astype(np.int64),
            meas_rb=meas[:, 2:4].copy(),
        )
    return Dataset(robots, barcode_subject, landmarks, data_dir)


# --- odometry: exact arc integration (the paper's eqs. 6-8 with a circular arc per step) -------


def arc_increment(v_mps: FloatArray, w_radps: FloatArray, dt_s: FloatArray) -> FloatArray:
    """(..., 3) body-frame motion (dx, dy, dyaw) of constant (v, w) held for ``dt_s``."""
    v, w, dt = np.broadcast_arrays(np.asarray(v_mps, float), np.asarray(w_radps, float),
                                   np.asarray(dt_s, float))
    dth = w * dt
    ds = v * dt
    # sin(x)/x and (1 - cos x)/x = (x/2) (sin(x/2)/(x/2))^2, stable at x = 0.
    sinc = np.sinc(dth / np.pi)
    half = np.sinc(dth / (2.0 * np.pi))
    return np.stack([ds * sinc, ds * 0.5 * dth * half * half, dth], axis=-1)


def integrate_odometry(stamps_ns: NDArray[np.int64], vw: FloatArray,
                       query_ns: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
    """Dead-reckoned poses (M, 3) T_odom_base at ``query_ns`` and the held (v, w) (M, 2).

    The odom frame is the pose at ``stamps_ns[0]``; each sample's (v, w) holds until the next
    sample (queries after the last one keep the last command). ``stamps_ns`` non-decreasing;
    queries must be >= ``stamps_ns[0]``.
    """
    t = np.asarray(stamps_ns, np.int64)
    q = np.asarray(query_ns, np.int64)
    if len(q) and q.min() < t[0]:
        raise ValueError("queries before the first odometry sample")
    dt = np.diff(t).astype(float) * 1e-9
    inc = arc_increment(vw[:-1, 0], vw[:-1, 1], dt)
    x, y, yaw = compose_increments(inc).T  # yaw: unwrapped heading at each sample
    i = np.searchsorted(t, q, side="right") - 1  # last sample at or before the query
    rest = arc_increment(vw[i, 0], vw[i, 1], (q - t[i]).astype(float) * 1e-9)
    c, s = np.cos(yaw[i]), np.sin(yaw[i])
    poses = np.stack([x[i] + c * rest[:, 0] - s * rest[:, 1],
                      y[i] + s * rest[:, 0] + c * rest[:, 1],
                      wrap_angle(yaw[i] + rest[:, 2])], axis=-1)
    return poses, vw[i].copy()


def odometry_query_times(stamps_ns: NDArray[np.int64], start_ns: int, end_ns: int,
                         rate_hz: float) -> NDArray[np.int64]:
    """Message times: a uniform grid from ``start_ns`` (rate > 0) or the raw samples (rate 0),
    up to the last sample and ``end_ns``."""
    last = min(int(stamps_ns[-1]), end_ns)
    if rate_hz > 0:
        step = round(1e9 / rate_hz)
        return np.arange(start_ns, last + 1, step, dtype=np.int64)
    keep = (stamps_ns >= start_ns) & (stamps_ns <= last)
    return np.unique(stamps_ns[keep])


# --- ground truth ------------------------------------------------------------------------------


def ground_truth_at(robot: RobotData, query_ns: NDArray[np.int64],
                    max_gap_s: float = GT_MAX_GAP_S) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Vicon poses (M, 3) interpolated at ``query_ns`` and whether each is valid (inside the
    recording and not across a gap wider than ``max_gap_s``)."""
    q = np.asarray(query_ns, np.int64)
    t = robot.gt_ns
    if len(t) < 2:
        return np.full((len(q), 3), np.nan), np.zeros(len(q), bool)
    i = np.clip(np.searchsorted(t, q, side="right"), 1, len(t) - 1)
    inside = (q >= t[0]) & (q <= t[-1])
    valid = inside & ((t[i] - t[i - 1]) <= int(max_gap_s * 1e9))
    return interpolate_se2(t, robot.gt_pose, q), valid


# --- the sensor model ----------------------------------------------------------------------------


def camera_rotation() -> FloatArray:
    """R_base_camera (3, 3) of the scenario's extrinsic (quaternion normalised, rule 11)."""
    q = np.asarray(CAMERA_QUAT_XYZW, float)
    return quat_to_rotation(q / np.linalg.norm(q))


def sighting_to_camera(range_m: FloatArray, bearing_rad: FloatArray,
                       landmark_z_m: float = LANDMARK_HEIGHT_M) -> FloatArray:
    """position_camera (K, 3) of range/bearing sightings (see the module docstring)."""
    r = np.asarray(range_m, float)
    b = np.asarray(bearing_rad, float)
    offset = np.stack([r * np.cos(b), r * np.sin(b),
                       np.full_like(r, landmark_z_m - CAMERA_TRANSLATION_M[2])], axis=-1)
    return offset @ camera_rotation()  # rows: R^T offset


def sighting_covariance(range_m: FloatArray, bearing_rad: FloatArray, sigma_range_m: float,
                        sigma_bearing_rad: float) -> FloatArray:
    """(K, 3, 3) covariance of :func:`sighting_to_camera` in the optical frame, m^2."""
    r = np.asarray(range_m, float)
    b = np.asarray(bearing_rad, float)
    c, s = np.cos(b), np.sin(b)
    J = np.zeros((len(r), 3, 2))
    J[:, 0, 0], J[:, 0, 1] = c, -r * s
    J[:, 1, 0], J[:, 1, 1] = s, r * c
    S = np.diag([sigma_range_m ** 2, sigma_bearing_rad ** 2])
    cov_base = J @ S @ J.transpose(0, 2, 1)
    cov_base[:, 2, 2] = Z_VARIANCE_M2
    R = camera_rotation()
    return R.T @ cov_base @ R


@dataclass(frozen=True)
class NoiseEstimate:
    """Robust range/bearing error statistics of one robot's landmark sightings vs Vicon."""

    sigma_range_m: float
    sigma_bearing_rad: float
    median_range_error_m: float
    median_bearing_error_rad: float
    count: int


def sighting_errors(robot: RobotData, dataset: Dataset) -> tuple[FloatArray, FloatArray]:
    """Range and bearing errors (measured - predicted from Vicon and the map) of every
    landmark sighting that has valid ground truth."""
    subj = np.array([dataset.barcode_subject.get(int(b), 0) for b in robot.meas_barcode])
    is_mark = np.array([s in dataset.landmarks and s not in ROBOT_SUBJECTS for s in subj],
                       bool)
    if not is_mark.any():
        return np.zeros(0), np.zeros(0)
    pose, valid = ground_truth_at(robot, robot.meas_ns[is_mark])
    marks = np.array([dataset.landmarks[int(s)] for s in subj[is_mark]]).reshape(-1, 2)
    d = marks - pose[:, :2]
    r_hat = np.hypot(d[:, 0], d[:, 1])
    b_hat = np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2]
    rb = robot.meas_rb[is_mark]
    e_r = rb[:, 0] - r_hat
    e_b = wrap_angle(rb[:, 1] - b_hat)
    return e_r[valid], e_b[valid]


def robust_sigma(errors: FloatArray) -> float:
    """1.4826 x median absolute deviation from the median."""
    e = np.asarray(errors, float)
    return float(MAD_TO_SIGMA * np.median(np.abs(e - np.median(e))))


def estimate_noise(robot: RobotData, dataset: Dataset) -> NoiseEstimate:
    """Per-robot range and bearing sigmas from the whole recording (MAD, robust to outliers)."""
    e_r, e_b = sighting_errors(robot, dataset)
    if len(e_r) < 10:
        raise ConversionError(f"{dataset.source}: Robot{robot.subject}: only {len(e_r)} landmark "
                              "sightings with ground truth; cannot estimate the sensor noise")
    return NoiseEstimate(robust_sigma(e_r), robust_sigma(e_b), float(np.median(e_r)),
                         float(np.median(e_b)), len(e_r))


def one_at_a_time(stamps_ns: NDArray[np.int64], range_m: FloatArray,
                  gap_s: float = ONE_AT_A_TIME_GAP_S) -> NDArray[np.bool_]:
    """Keep mask: the closest sighting of an image, if >= ``gap_s`` after the last kept one.

    ``stamps_ns`` sorted; sightings with the same stamp belong to one image.
    """
    keep = np.zeros(len(stamps_ns), bool)
    gap = round(gap_s * 1e9)
    last: int | None = None
    i = 0
    n = len(stamps_ns)
    while i < n:
        j = i
        while j < n and stamps_ns[j] == stamps_ns[i]:
            j += 1
        if last is None or int(stamps_ns[i]) - last >= gap:
            k = i + int(np.argmin(range_m[i:j]))
            keep[k] = True
            last = int(stamps_ns[i])
        i = j
    return keep


# --- the conversion ------------------------------------------------------------------------------


@dataclass
class ConversionSummary:
    """What a conversion wrote and estimated, for the command's closing summary."""

    start_ns: int
    end_ns: int
    messages: Counter = field(default_factory=Counter)  # topic -> count
    sightings: dict[str, Counter] = field(default_factory=dict)  # robot -> kept/dropped counts
    noise: dict[str, NoiseEstimate] = field(default_factory=dict)
    relative_poses: dict[str, FloatArray] = field(default_factory=dict)  # T_ref_odom (x, y, yaw)
    reference: str = ""
    odom_start_ns: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


@dataclass(frozen=True)
class ConversionOptions:
    """The ``convert mrclam`` options that shape the log (see the module docstring)."""

    start_s: float = 0.0  # after the common start
    duration_s: float | None = None
    one_at_a_time: bool = False
    odom_rate_hz: float = DEFAULT_ODOM_RATE_HZ
    relative_sigma: tuple[float, float, float] = DEFAULT_RELATIVE_SIGMA


def common_start_ns(dataset: Dataset) -> int:
    """First instant at which every robot has odometry and ground truth."""
    starts = []
    for r in dataset.robots.values():
        starts.append(int(r.odom_ns[0]))
        if len(r.gt_ns):
            starts.append(int(r.gt_ns[0]))
    return max(starts)


def scenario_text(dataset: Dataset, summary: ConversionSummary,
                  options: ConversionOptions) -> str:
    """The scenario TOML of a conversion (map, camera, robots, relative poses, notes)."""
    lines = [
        "# UTIAS MRCLAM Dataset 6 converted by vo-mrcl convert mrclam (vo_mrcl/convert/mrclam.py).",
        "# Range/bearing sightings become position_camera points on a virtual ceiling",
        f"# {LANDMARK_HEIGHT_M} m above an upward camera at the base origin; LED ids are the",
        "# landmark subject numbers (6-20); radius and frequency are nominal placeholders.",
        "# Camera intrinsics are dummies (the log has no pixels).",
        f"# Log start {summary.start_ns} ns (UNIX), end {summary.end_ns} ns; odometry at "
        + (f"{options.odom_rate_hz:g} Hz (exact arcs)" if options.odom_rate_hz > 0
           else "the raw sample times") + ".",
        "# one-at-a-time: " + ("on (closest landmark, >= 0.5 s apart)" if options.one_at_a_time
                               else "off (all landmark sightings)") + ".",
        "# Sensor noise per robot, robust (1.4826 MAD) vs Vicon over the whole recording:",
    ]
    for name, n in summary.noise.items():
        lines.append(f"#   {name}: sigma_range {n.sigma_range_m:.4f} m, sigma_bearing "
                     f"{n.sigma_bearing_rad:.4f} rad, median error {n.median_range_error_m:+.4f}"
                     f" m / {n.median_bearing_error_rad:+.4f} rad, {n.count} sightings")
    lines += [
        "",
        "[camera]",
        "width = 640",
        "height = 480",
        "fx = 500.0",
        "fy = 500.0",
        "cx = 319.5",
        "cy = 239.5",
        "distortion = [0.0, 0.0, 0.0, 0.0]",
        "row_time = 1.0e-9  # no rolling shutter: sightings are stamped at the image time",
        "exposure = 1.0e-6",
        "",
        "[camera.extrinsic]",
        f"translation = {_toml_list(CAMERA_TRANSLATION_M)}",
        f"quaternion = {_toml_list(CAMERA_QUAT_XYZW)}",
    ]
    for k, subject in enumerate(sorted(dataset.landmarks)):
        if subject in ROBOT_SUBJECTS:
            continue
        x, y = dataset.landmarks[subject]
        lines += ["", "[[leds]]", f"id = {subject}",
                  f"position = {_toml_list((x, y, LANDMARK_HEIGHT_M))}",
                  f"radius = {TUBE_RADIUS_M}", f"frequency = {1000.0 + 100.0 * k}"]
    for r in dataset.robots.values():
        lines += ["", "[[robots]]", f'name = "{r.name}"']
        rel = summary.relative_poses.get(r.name)
        if rel is not None:
            q = yaw_to_quat(rel[2])
            lines += ["[robots.initial_relative_pose]", f'reference = "{summary.reference}"',
                      f"translation = {_toml_list((rel[0], rel[1], 0.0))}",
                      f"quaternion = {_toml_list(q)}",
                      f"sigma = {_toml_list(options.relative_sigma)}"]
    return "\n".join(lines) + "\n"


def _toml_list(values: Sequence[float] | FloatArray) -> str:
    return "[" + ", ".join(repr(round(float(v), 9)) for v in values) + "]"


def _odometry_records(robot: RobotData, start_ns: int, end_ns: int,
                      rate_hz: float) -> tuple[int, Iterator[Record]]:
    i0 = int(np.searchsorted(robot.odom_ns, start_ns, side="left"))
    if i0 >= len(robot.odom_ns) or robot.odom_ns[i0] > end_ns:
        raise ConversionError(f"Robot{robot.subject}: no odometry between the log start and end;"
                              " choose another --start/--duration")
    t = robot.odom_ns[i0:]
    vw = robot.odom_vw[i0:]
    t0 = int(t[0])
    query = odometry_query_times(t, t0, end_ns, rate_hz)
    poses, held = integrate_odometry(t, vw, query)

    def gen() -> Iterator[Record]:
        name = robot.name
        for k in range(len(query)):
            yield Odometry(name, int(query[k]), float(poses[k, 0]), float(poses[k, 1]),
                           float(poses[k, 2]), float(held[k, 0]), float(held[k, 1]))
    return t0, gen()


def _ground_truth_records(robot: RobotData, start_ns: int, end_ns: int) -> Iterator[Record]:
    keep = (robot.gt_ns >= start_ns) & (robot.gt_ns <= end_ns)
    t = robot.gt_ns[keep]
    p = robot.gt_pose[keep]
    q = yaw_to_quat(p[:, 2])
    for k in range(len(t)):
        yield GroundTruth(robot.name, int(t[k]), (float(p[k, 0]), float(p[k, 1]), 0.0),
                          (0.0, 0.0, float(q[k, 2]), float(q[k, 3])))


def _sighting_records(robot: RobotData, dataset: Dataset, start_ns: int, end_ns: int,
                      noise: NoiseEstimate, single: bool, counts: Counter) -> list[Record]:
    window = (robot.meas_ns >= start_ns) & (robot.meas_ns <= end_ns)
    idx = np.nonzero(window)[0]
    marks: list[int] = []
    for i in idx:
        subject = dataset.barcode_subject.get(int(robot.meas_barcode[i]))
        if subject is None:
            counts["unknown_barcode"] += 1
        elif subject in ROBOT_SUBJECTS:
            counts["robot_sighting"] += 1
        elif subject not in dataset.landmarks:
            counts["landmark_not_in_map"] += 1
        else:
            marks.append(int(i))
    sel = np.asarray(marks, np.int64)
    order = np.argsort(robot.meas_ns[sel], kind="stable")
    sel = sel[order]
    if single and len(sel):
        keep = one_at_a_time(robot.meas_ns[sel], robot.meas_rb[sel, 0])
        counts["one_at_a_time_dropped"] += int((~keep).sum())
        sel = sel[keep]
    counts["kept"] += len(sel)
    rb = robot.meas_rb[sel]
    pc = sighting_to_camera(rb[:, 0], rb[:, 1])
    cov = sighting_covariance(rb[:, 0], rb[:, 1], noise.sigma_range_m, noise.sigma_bearing_rad)
    out: list[Record] = []
    nan = float("nan")
    for k, i in enumerate(sel):
        subject = dataset.barcode_subject[int(robot.meas_barcode[i])]
        x, y = dataset.landmarks[subject]
        out.append(LedObservation(
            robot.name, int(robot.meas_ns[i]), subject, (x, y, LANDMARK_HEIGHT_M),
            (float(pc[k, 0]), float(pc[k, 1]), float(pc[k, 2])), nan, nan, nan,
            (0.0,) * 4, tuple(float(c) for c in cov[k].ravel())))
    return out


def convert(dataset: Dataset, out_path: Path, options: ConversionOptions = ConversionOptions(),
            overwrite: bool = False) -> tuple[ConversionSummary, str]:
    """Write the log; returns the summary and the scenario text (also embedded in the log)."""
    started = time.perf_counter()
    base = common_start_ns(dataset)
    start_ns = base + round(options.start_s * 1e9)
    last = max(int(r.odom_ns[-1]) for r in dataset.robots.values())
    end_ns = last if options.duration_s is None else min(
        last, start_ns + round(options.duration_s * 1e9))
    if end_ns <= start_ns:
        raise ConversionError(f"{dataset.source}: --start {options.start_s} s is past the end of "
                              f"the data ({(last - base) * 1e-9:.1f} s after the common start)")
    summary = ConversionSummary(start_ns, end_ns)
    streams: list[Iterator[Record]] = []
    sightings: dict[str, list[Record]] = {}
    for robot in dataset.robots.values():
        summary.noise[robot.name] = estimate_noise(robot, dataset)
        t0, odo = _odometry_records(robot, start_ns, end_ns, options.odom_rate_hz)
        summary.odom_start_ns[robot.name] = t0
        streams.append(odo)
        streams.append(_ground_truth_records(robot, t0, end_ns))
        counts: Counter = Counter()
        sightings[robot.name] = _sighting_records(robot, dataset, t0, end_ns,
                                                  summary.noise[robot.name],
                                                  options.one_at_a_time, counts)
        summary.sightings[robot.name] = counts
        streams.append(iter(sightings[robot.name]))

    # Initial relative poses from the ground truth at each robot's first odometry message.
    robots = list(dataset.robots.values())
    ref = robots[0]
    summary.reference = ref.name
    gt0: dict[str, FloatArray] = {}
    for robot in robots:
        t0 = summary.odom_start_ns[robot.name]
        pose, valid = ground_truth_at(robot, np.array([t0], np.int64))
        if len(robots) > 1 and not valid[0]:
            raise ConversionError(f"{dataset.source}: Robot{robot.subject} has no ground truth "
                                  f"at its first odometry message ({t0} ns); choose another "
                                  "--start")
        gt0[robot.name] = pose[0]
    for robot in robots[1:]:
        summary.relative_poses[robot.name] = se2_between(gt0[ref.name], gt0[robot.name])

    text = scenario_text(dataset, summary, options)
    q = np.asarray(CAMERA_QUAT_XYZW)
    quat = float4(q / np.linalg.norm(q))
    transforms = [StaticTransform(start_ns, f"{r.name}/base_footprint",
                                  f"{r.name}/camera_optical", CAMERA_TRANSLATION_M,
                                  quat, robot=r.name)
                  for r in robots]
    with LogWriter(out_path, scenario_text=text, overwrite=overwrite) as log:
        log.write_static_transforms(transforms)
        summary.messages["/tf_static"] += 1
        for record in heapq.merge(*streams, key=lambda r: r.stamp_ns):
            log.write(record)
            summary.messages[topic_for(record)] += 1
    summary.seconds = time.perf_counter() - started
    return summary, text


# --- option values and the whole job (the CLI's ``convert mrclam``) -------------------------------


def _floats(text: str, n: int, flag: str) -> tuple[float, ...]:
    """``n`` positive comma-separated numbers of option ``flag``."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n or not all(math.isfinite(v) and v > 0 for v in values):
        raise ConversionError(f"{flag} {text!r}: give {n} positive numbers separated by commas")
    return values


def parse_robots(text: str) -> list[int]:
    """``--robots`` text such as ``1,2,3`` as distinct MRCLAM robot subjects (1-5)."""
    try:
        subjects = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        subjects = []
    if not subjects or any(s not in ROBOT_SUBJECTS for s in subjects) or \
            len(set(subjects)) != len(subjects):
        raise ConversionError(f"--robots {text!r}: give distinct robot numbers from 1-5, e.g. "
                              "1,2,3,4,5")
    return subjects


def parse_relative_sigma(text: str) -> tuple[float, float, float]:
    """``--relative-sigma`` text ``x,y,yaw`` (m, m, rad) as three positive numbers."""
    x, y, yaw = _floats(text, 3, "--relative-sigma")
    return x, y, yaw


def check_options(options: ConversionOptions) -> None:
    """Refuse option values no conversion can use (one line naming the option)."""
    if options.start_s < 0 or (options.duration_s is not None and options.duration_s <= 0):
        raise ConversionError("--start must be >= 0 and --duration > 0")
    if options.odom_rate_hz < 0:
        raise ConversionError("--odom-rate must be >= 0 (0 = raw sample times)")


def convert_mrclam(data_dir: Path, out_path: Path, robots: str = "1,2,3,4,5",
                   options: ConversionOptions = ConversionOptions(),
                   scenario_out: Path | None = None,
                   overwrite: bool = False) -> tuple[ConversionSummary, str]:
    """Check the options, read the dataset, write the log and (optionally) the scenario file.

    ``robots`` is the ``--robots`` text; ``scenario_out`` receives the embedded scenario TOML
    (written atomically, refused if it exists unless ``overwrite``).
    """
    from vo_mrcl.estimates import write_text_atomic

    check_options(options)
    if scenario_out is not None and scenario_out.exists() and not overwrite:
        raise ConversionError(f"{scenario_out}: already exists; pass --force")
    dataset = load_dataset(data_dir, parse_robots(robots))
    summary, text = convert(dataset, out_path, options, overwrite=overwrite)
    if scenario_out is not None:
        write_text_atomic(scenario_out, text)
    return summary, text


def format_summary(summary: ConversionSummary) -> str:
    """Counts, noise estimates and initial relative poses of a conversion as text."""
    lines = [f"log {summary.start_ns} .. {summary.end_ns} ns "
             f"({(summary.end_ns - summary.start_ns) * 1e-9:.1f} s), "
             f"converted in {summary.seconds:.1f} s"]
    lines.append("messages per topic:")
    lines += [f"  {topic}: {n}" for topic, n in sorted(summary.messages.items())]
    lines.append("sightings (kept / robots skipped / unknown barcodes / one-at-a-time dropped):")
    for name, c in summary.sightings.items():
        lines.append(f"  {name}: {c['kept']} / {c['robot_sighting']} / {c['unknown_barcode']} / "
                     f"{c['one_at_a_time_dropped']}")
    lines.append("noise (robust, whole recording): sigma_range m, sigma_bearing rad, "
                 "median errors, count")
    for name, n in summary.noise.items():
        lines.append(f"  {name}: {n.sigma_range_m:.4f}, {n.sigma_bearing_rad:.4f}, "
                     f"{n.median_range_error_m:+.4f} m, {n.median_bearing_error_rad:+.4f} rad, "
                     f"{n.count}")
    lines.append(f"initial relative poses (x m, y m, yaw rad) in {summary.reference}/odom:")
    for name, T in summary.relative_poses.items():
        lines.append(f"  {name}: {T[0]:+.4f}, {T[1]:+.4f}, {T[2]:+.4f}")
    return "\n".join(lines)
