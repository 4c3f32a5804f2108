"""Per-robot clock offset between a robot's camera (LED and image stamps) and its odometry.

Sign convention: ``offset_s`` = camera stamp - odometry time of the same instant. An LED
observation stamped ``t`` was taken when the odometry's clock read ``t - offset_s``; the
simulator's ``[simulation] camera_time_offset_s`` is this offset (its camera stamps are the
true time plus it, its odometry the true time), and :func:`shift_camera_stamps` subtracts it
from every LED and frame stamp, putting the camera on the odometry's clock.

Method: footprint consistency. An LED's horizontal offset from the base (its footprint, from the
measurement and the LED's known height) mapped into the odometry frame through the odometry
pose at the sighting's time stays where the LED is, if the time is right. Sightings of one LED
id within ``SEGMENT_S`` form a segment whose footprints in the odometry frame must coincide; a
wrong offset spreads them along the robot's velocity changes (starts, stops, turns). The offset
minimizing the spread, each segment's centre eliminated, is found by a coarse scan of a robust
cost over +-``MAX_OFFSET_S`` and refined by robust (Huber) Gauss-Newton. No trajectory estimate,
no LED map position and no correct LED id is needed (a consistently wrong id is one LED too);
short segments keep the odometry's own drift small. A filter or smoother trajectory is not used
on purpose: it follows the mistimed LEDs and absorbs most of the offset (one Gauss-Newton step
on the EKF's trajectory recovers about a quarter of a 100 ms offset).

A constant velocity does not tell a time offset from a position offset, so a robot that barely
changes speed or heading while it sees LEDs has no information: its offset is reported as not
observable (standard deviation above ``OBSERVABLE_SIGMA_S``) and not applied.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.geometry import FloatArray
from vo_mrcl.graph import footprints_in_base, led_measurements
from vo_mrcl.observations import LedTable, Observations, OdometryTrack, RobotObservations
from vo_mrcl.scenario import Scenario

SEGMENT_S = 0.5  # sightings of one LED within this span are one segment
SEGMENT_GAP_S = 0.3  # a longer gap between sightings of the LED starts a new segment
MODEL_SIGMA_M = 0.002  # odometry error within a segment, added to each footprint's sigma
MAX_OFFSET_S = 1.0  # the scan covers offsets in +-this
SCAN_STEP_S = 0.05  # the refinement converges from half a step away (MRCLAM, the benchmarks)
HUBER_K = 1.345  # Huber kernel width, in robust sigmas of the whitened footprint residual
REJECT_K = 5.0  # residuals beyond this many robust sigmas get no weight (blunders, wrong ids)
CAP_CHI2 = 25.0  # the scan's cost caps each squared whitened residual here
MAX_ITERATIONS = 20
CONVERGED_S = 1e-5  # Gauss-Newton stops when its step is below this
OBSERVABLE_SIGMA_S = 0.01  # a standard deviation above this: the offset is not observable
# An offset is applied only if it is significant and above the level of noise: at least
# SIGNIFICANCE standard deviations and MIN_APPLIED_OFFSET_S (a 5 ms shift moves a robot at
# 0.2 m/s by 1 mm; with drifting odometry the estimate itself is off by 1-3 ms).
SIGNIFICANCE = 3.0
MIN_APPLIED_OFFSET_S = 0.005
CHI2_2DOF_MEDIAN = 2.0 * math.log(2.0)


@dataclass(frozen=True)
class OffsetEstimate:
    """One robot's camera-to-odometry offset (sign: see the module docstring).

    ``offset_s`` is NaN when not ``observable``; ``sigma_s`` is its standard deviation (inf when
    nothing constrains it); ``applied`` says whether :func:`align_clocks` shifted the stamps;
    ``sightings`` counts the LED observations in segments of two or more."""

    robot: str
    offset_s: float
    sigma_s: float
    observable: bool
    applied: bool
    sightings: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-able fields (non-finite numbers become None)."""
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {"offset_s": num(self.offset_s), "sigma_s": num(self.sigma_s),
                "observable": self.observable, "applied": self.applied,
                "sightings": self.sightings}


@dataclass(frozen=True)
class Segments:
    """One robot's sightings grouped by LED and time, as columns (M rows, S segments):
    ``stamps_ns`` (M,) pixel times on the camera clock, ``footprint_base_m`` (M, 2), ``weight``
    (M, 2, 2) information of the footprint, ``segment`` (M,) index, ``count`` (S,) rows each."""

    stamps_ns: NDArray[np.int64]
    footprint_base_m: FloatArray
    weight: FloatArray
    segment: NDArray[np.int64]
    count: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.stamps_ns)


# --- footprints in the odometry frame ------------------------------------------------------------


@dataclass(frozen=True)
class UnwrappedOdometry:
    """An odometry track with its yaw unwrapped once, interpolated linearly as
    :meth:`OdometryTrack.pose_at` does (clamped outside), for the many evaluations of a scan."""

    stamps_ns: NDArray[np.int64]
    poses: FloatArray  # (N, 3) x, y, continuous yaw

    @classmethod
    def of(cls, track: OdometryTrack) -> UnwrappedOdometry:
        poses = track.poses.copy()
        poses[:, 2] = np.unwrap(poses[:, 2])
        return cls(track.stamps_ns, poses)

    def pose_at(self, stamps_ns: NDArray[np.int64]) -> FloatArray:
        """Poses (M, 3) at ``stamps_ns``; yaw continuous (not wrapped)."""
        t = (self.stamps_ns - self.stamps_ns[0]).astype(float)
        q = (np.asarray(stamps_ns, np.int64) - self.stamps_ns[0]).astype(float)
        return np.stack([np.interp(q, t, self.poses[:, k]) for k in range(3)], axis=-1)

    def rates_at(self, stamps_ns: NDArray[np.int64]) -> FloatArray:
        """d(x, y, yaw)/dt (M, 3) per second of the interpolation: the sample interval starting
        at or before each time; zero outside the track."""
        t = self.stamps_ns
        out = np.zeros((len(stamps_ns), 3))
        if len(t) < 2:
            return out
        k = np.searchsorted(t, stamps_ns, side="right") - 1
        inside = (k >= 0) & (k < len(t) - 1)
        k = k[inside]
        out[inside] = (self.poses[k + 1] - self.poses[k]) / ((t[k + 1] - t[k]) * 1e-9)[:, None]
        return out


def footprints_in_odom(odometry: UnwrappedOdometry, stamps_ns: NDArray[np.int64],
                       footprint_base_m: FloatArray, offset_s: float) -> FloatArray:
    """LED footprints (M, 2) in the odometry frame, through the odometry pose at each camera
    stamp minus ``offset_s``."""
    P = odometry.pose_at(stamps_ns - round(offset_s * 1e9))
    c, s = np.cos(P[:, 2]), np.sin(P[:, 2])
    bx, by = footprint_base_m[:, 0], footprint_base_m[:, 1]
    return np.stack([P[:, 0] + c * bx - s * by, P[:, 1] + s * bx + c * by], axis=-1)


def footprint_rates(odometry: UnwrappedOdometry, stamps_ns: NDArray[np.int64],
                    footprint_base_m: FloatArray, offset_s: float) -> FloatArray:
    """d :func:`footprints_in_odom` / d offset_s (M, 2): minus the velocity of the body point at
    the footprint (translation plus yaw rate times the rotated offset)."""
    q = stamps_ns - round(offset_s * 1e9)
    yaw = odometry.pose_at(q)[:, 2]
    rate = odometry.rates_at(q)
    c, s = np.cos(yaw), np.sin(yaw)
    bx, by = footprint_base_m[:, 0], footprint_base_m[:, 1]
    vx = rate[:, 0] - rate[:, 2] * (s * bx + c * by)
    vy = rate[:, 1] + rate[:, 2] * (c * bx - s * by)
    return -np.stack([vx, vy], axis=-1)


# --- segments ------------------------------------------------------------------------------------


def footprint_covariances(ro: RobotObservations, kind: NDArray[np.int64], value: FloatArray,
                          cov: FloatArray, led_z_m: FloatArray) -> FloatArray:
    """Covariances (M, 2, 2) of the footprints from the measurement covariances (M, 2, 2), by a
    numerical Jacobian of :func:`vo_mrcl.graph.footprints_in_base` (pixels or normalized)."""
    base = footprints_in_base(ro.camera, kind, value, led_z_m)
    step = np.where(kind == 0, 1e-2, 1e-5)
    J = np.zeros((len(kind), 2, 2))
    for k in range(2):
        moved = value.copy()
        moved[:, k] += step
        J[:, :, k] = (footprints_in_base(ro.camera, kind, moved, led_z_m) - base) / step[:, None]
    return J @ cov @ np.transpose(J, (0, 2, 1))


def segment_index(stamps_ns: NDArray[np.int64], led_ids: NDArray[np.int64]
                  ) -> NDArray[np.int64]:
    """Segment (M,) of each sighting, rows sorted by (LED id, time): a new segment at a new id,
    after a gap over ``SEGMENT_GAP_S`` or once the segment spans ``SEGMENT_S``."""
    out = np.zeros(len(stamps_ns), np.int64)
    current, start = 0, 0
    for i in range(1, len(stamps_ns)):
        if (led_ids[i] != led_ids[i - 1] or stamps_ns[i] - stamps_ns[i - 1] > SEGMENT_GAP_S * 1e9
                or stamps_ns[i] - stamps_ns[start] > SEGMENT_S * 1e9):
            current, start = current + 1, i
        out[i] = current
    return out


def sighting_segments(ro: RobotObservations, scenario: Scenario) -> Segments:
    """The robot's usable LED sightings (as the graph reads them) in segments of two or more."""
    stamps = np.unique(ro.pixel_stamps_ns())
    m = led_measurements(ro, stamps, scenario, scenario.noise)
    t = stamps[m.node]
    order = np.lexsort((t, m.led_id))
    seg = segment_index(t[order], m.led_id[order])
    count = np.bincount(seg) if len(seg) else np.zeros(0, np.int64)
    keep = order[count[seg] >= 2]
    seg = np.unique(seg[count[seg] >= 2], return_inverse=True)[1].astype(np.int64)
    C = footprint_covariances(ro, m.kind[keep], m.value[keep], m.cov[keep],
                              m.led_world[keep, 2])
    weight = np.asarray(np.linalg.inv(C + np.eye(2) * MODEL_SIGMA_M ** 2), np.float64)
    return Segments(t[keep], m.footprint_base[keep], weight, seg, np.bincount(seg))


def _centered(x: FloatArray, W: FloatArray, segments: Segments) -> FloatArray:
    """``x`` (M, 2) minus its segment's mean weighted by ``W`` (M, 2, 2)."""
    n, seg = len(segments.count), segments.segment
    Wx = (W @ x[..., None])[..., 0]
    sum_W = np.stack([np.bincount(seg, W[:, i, j], n) for i in range(2) for j in range(2)],
                     -1).reshape(n, 2, 2)
    sum_Wx = np.stack([np.bincount(seg, Wx[:, i], n) for i in range(2)], -1)
    # A segment whose rows all have zero weight has no centre: the tiny ridge gives it 0.
    mean = np.linalg.solve(sum_W + 1e-9 * np.eye(2), sum_Wx[..., None])[..., 0]
    return x - mean[seg]


def _chi2(e: FloatArray, W: FloatArray) -> FloatArray:
    return np.einsum("ni,nij,nj->n", e, W, e)


# --- estimation ----------------------------------------------------------------------------------


def scan_cost(segments: Segments, odometry: UnwrappedOdometry, offset_s: float) -> float:
    """Robust spread of the footprints at ``offset_s``: squared whitened residuals about each
    segment's centre, each capped at ``CAP_CHI2`` (wrong ids and blunders cost a constant)."""
    f = footprints_in_odom(odometry, segments.stamps_ns, segments.footprint_base_m, offset_s)
    r2 = _chi2(_centered(f, segments.weight, segments), segments.weight)
    return float(np.sum(np.minimum(r2, CAP_CHI2)))


def _robust_weights(r2: FloatArray, segments: Segments) -> tuple[FloatArray, float]:
    """Huber weights (M,) and the robust scale (median of the squared whitened residuals,
    corrected for each segment's eliminated centre)."""
    dof = 1.0 - 1.0 / segments.count[segments.segment]
    scale = math.sqrt(max(float(np.median(r2 / dof)) / CHI2_2DOF_MEDIAN, 1e-12))
    r = np.sqrt(r2) / scale
    w = np.where(r <= HUBER_K, 1.0, HUBER_K / np.maximum(r, 1e-300))
    return np.where(r > REJECT_K, 0.0, w), scale


def _clustered_sigma(g: FloatArray, W: FloatArray, e: FloatArray, segments: Segments,
                     information: float) -> float:
    """Standard deviation of the Gauss-Newton offset with each segment's residuals allowed to
    be correlated (the sandwich estimate over segments): odometry drift within a segment
    moves its footprints together."""
    score = np.bincount(segments.segment, np.einsum("ni,nij,nj->n", g, W, e),
                        len(segments.count))
    return math.sqrt(float(np.sum(score ** 2))) / information


def gauss_newton_step(segments: Segments, odometry: UnwrappedOdometry, offset_s: float
                      ) -> tuple[float, float]:
    """One robust Gauss-Newton step on the offset at ``offset_s``: (step_s, sigma_s).

    Residuals are the footprints about their segment's weighted centre, with Huber weights at
    the robust scale; the Jacobian is :func:`footprint_rates` about its centre (the centres
    eliminated: variable projection). ``sigma_s`` is the larger of the information's (scaled by
    the robust residual scale) and the segment-clustered one; inf without information.
    """
    f = footprints_in_odom(odometry, segments.stamps_ns, segments.footprint_base_m, offset_s)
    W = segments.weight
    w, scale = _robust_weights(_chi2(_centered(f, W, segments), W), segments)
    Ww = W * w[:, None, None]
    e = _centered(f, Ww, segments)
    g = _centered(footprint_rates(odometry, segments.stamps_ns, segments.footprint_base_m,
                                  offset_s), Ww, segments)
    information = float(np.sum(_chi2(g, Ww)))
    if not information > 0.0:
        return 0.0, math.inf
    step = -float(np.einsum("ni,nij,nj->", g, Ww, e)) / information
    sigma = max(scale / math.sqrt(information),
                _clustered_sigma(g, Ww, e, segments, information))
    return step, sigma


def refine(segments: Segments, odometry: UnwrappedOdometry, offset_s: float
           ) -> tuple[float, float]:
    """Gauss-Newton from ``offset_s`` until a step is below ``CONVERGED_S``: (offset_s, sigma_s)
    (see :func:`gauss_newton_step`)."""
    sigma = math.inf
    for _ in range(MAX_ITERATIONS):
        step, sigma = gauss_newton_step(segments, odometry, offset_s)
        offset_s = float(np.clip(offset_s + step, -MAX_OFFSET_S, MAX_OFFSET_S))
        if abs(step) < CONVERGED_S or not math.isfinite(sigma):
            break
    return offset_s, sigma


def estimate_robot_offset(ro: RobotObservations, scenario: Scenario) -> OffsetEstimate:
    """The offset of one robot (see the module docstring); not observable without segments."""
    segments = sighting_segments(ro, scenario)
    if len(segments.count) == 0:
        return OffsetEstimate(ro.robot, math.nan, math.inf, False, False, 0)
    grid = np.arange(-MAX_OFFSET_S, MAX_OFFSET_S + 0.5 * SCAN_STEP_S, SCAN_STEP_S)
    odometry = UnwrappedOdometry.of(ro.odometry)
    costs = [scan_cost(segments, odometry, float(d)) for d in grid]
    offset_s, sigma_s = refine(segments, odometry, float(grid[int(np.argmin(costs))]))
    observable = sigma_s <= OBSERVABLE_SIGMA_S
    applied = observable and abs(offset_s) >= max(MIN_APPLIED_OFFSET_S, SIGNIFICANCE * sigma_s)
    return OffsetEstimate(ro.robot, offset_s if observable else math.nan, sigma_s, observable,
                          applied, len(segments))


def estimate_time_offsets(observations: Observations) -> dict[str, OffsetEstimate]:
    """:func:`estimate_robot_offset` of every robot."""
    return {name: estimate_robot_offset(ro, observations.scenario)
            for name, ro in observations.robots.items()}


# --- applying offsets ----------------------------------------------------------------------------


def shift_camera_stamps(observations: Observations, offsets_s: Mapping[str, float]
                        ) -> Observations:
    """New observations with each listed robot's LED and frame stamps minus its offset (onto
    the odometry's clock); everything else is shared, nothing is modified."""
    robots = dict(observations.robots)
    for name, offset_s in offsets_s.items():
        ro = robots[name]
        shift_ns = round(offset_s * 1e9)
        table = LedTable.of(name, ro.leds)
        leds = LedTable(name, table.stamps_ns - shift_ns, table.led_ids, table.values,
                        table.frame_index, table.frame_ids)
        frames = np.asarray(ro.frame_stamps_ns, np.int64) - shift_ns
        robots[name] = dataclasses.replace(ro, leds=leds, frame_stamps_ns=frames)
    return dataclasses.replace(observations, robots=robots,
                               warnings=list(observations.warnings))


def align_clocks(observations: Observations
                 ) -> tuple[Observations, dict[str, OffsetEstimate]]:
    """Estimate every robot's offset and shift the stamps of those worth applying (see
    ``SIGNIFICANCE`` and ``MIN_APPLIED_OFFSET_S``); returns the new observations and the
    estimates. Trajectories estimated from the result are stamped on the odometry's clock."""
    estimates = estimate_time_offsets(observations)
    offsets = {name: e.offset_s for name, e in estimates.items() if e.applied}
    return shift_camera_stamps(observations, offsets), estimates
