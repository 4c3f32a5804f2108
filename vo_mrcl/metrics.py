"""Accuracy of trajectories against ground truth. Never imports an estimator."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.estimates import Trajectory
from vo_mrcl.geometry import FloatArray, interpolate_se2, wrap_angle

MAX_TRUTH_GAP_NS = 200_000_000  # estimates farther than this from a truth sample are not scored


@dataclass(frozen=True)
class Errors:
    """Per-pose errors of an estimate: ``stamps_ns`` (M,), ``horizontal_m`` (M,), ``yaw_rad`` (M,)
    for the estimate poses that fall within the ground truth's coverage."""

    robot: str
    stamps_ns: NDArray[np.int64]
    horizontal_m: FloatArray
    yaw_rad: FloatArray
    index: NDArray[np.int64]  # index of each scored pose in the estimate


def pose_errors(estimate: Trajectory, truth: Trajectory) -> Errors:
    """Horizontal position and yaw errors, with the truth interpolated at the estimate times.

    Estimates outside the truth's time span, or farther than ``MAX_TRUTH_GAP_NS`` from the
    nearest truth sample (e.g. a gap in Vicon), are not scored.
    """
    if len(estimate) == 0 or len(truth) < 2:
        empty = np.zeros(0)
        return Errors(estimate.robot, np.zeros(0, np.int64), empty, empty, np.zeros(0, np.int64))
    t = estimate.stamps_ns
    inside = (t >= truth.stamps_ns[0]) & (t <= truth.stamps_ns[-1])
    pos = np.searchsorted(truth.stamps_ns, t).clip(1, len(truth) - 1)
    gap = np.minimum(np.abs(truth.stamps_ns[pos] - t), np.abs(t - truth.stamps_ns[pos - 1]))
    keep = np.flatnonzero(inside & (gap <= MAX_TRUTH_GAP_NS))
    true = interpolate_se2(truth.stamps_ns, truth.poses, t[keep])
    est = estimate.poses[keep]
    horizontal = np.hypot(est[:, 0] - true[:, 0], est[:, 1] - true[:, 1])
    yaw = wrap_angle(est[:, 2] - true[:, 2])
    return Errors(estimate.robot, t[keep], horizontal, yaw, keep)


def spread_sample(n: int, at_most: int | None) -> NDArray[np.int64]:
    """Indices of at most ``at_most`` of ``n`` samples, evenly spread with the first and the
    last kept (all of them when ``at_most`` is None or not smaller than ``n``)."""
    if at_most is None or n <= at_most:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, at_most).round().astype(np.int64))


# --- summary statistics ----------------------------------------------------------------------

NORMAL_975 = 1.959963984540054  # standard normal quantile at 0.975
CHI2_2DOF_95 = -2.0 * np.log(0.05)  # 95 % quantile of chi-square with 2 dof (closed form)


def _student_t_two_sided_prob(t: float, dof: int) -> float:
    """P(|T| <= t) for Student's t with an integer number of degrees of freedom.

    Integer dof have a finite closed form in theta = atan(t / sqrt(dof)): a cosine power series
    (even dof) or the same plus the Cauchy term 2 theta / pi (odd dof).
    """
    theta = np.arctan(t / np.sqrt(dof))
    c2 = np.cos(theta) ** 2
    s = np.sin(theta)
    if dof % 2 == 0:
        # sin(theta) * sum_{k=0}^{dof/2-1} c^{2k} prod_{j=1}^{k} (2j-1)/(2j)
        k = np.arange(1, dof // 2)
        coef = np.cumprod((2 * k - 1) / (2 * k) * c2) if len(k) else np.zeros(0)
        return float(s * (1.0 + coef.sum()))
    # (2/pi) (theta + sin(theta) cos(theta) sum_{k=0}^{(dof-3)/2} c^{2k} prod_{j=1}^{k} 2j/(2j+1))
    if dof == 1:
        return float(2.0 * theta / np.pi)
    k = np.arange(1, (dof - 1) // 2)
    coef = np.cumprod((2 * k) / (2 * k + 1) * c2) if len(k) else np.zeros(0)
    return float(2.0 / np.pi * (theta + s * np.cos(theta) * (1.0 + coef.sum())))


@functools.lru_cache(maxsize=1024)
def student_t_quantile_975(dof: int) -> float:
    """The 0.975 quantile of Student's t (the half-width factor of a two-sided 95 % interval).

    Exact (bisection on the closed-form CDF) up to 10 000 dof; above, the Cornish-Fisher
    expansion in 1/dof, whose first omitted term is below 1e-12 there.
    """
    if dof < 1:
        return float("nan")
    if dof > 10_000:
        z = NORMAL_975
        return float(z + (z**3 + z) / (4 * dof) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * dof**2)
                     + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * dof**3))
    if dof == 1:
        return float(np.tan(np.pi * 0.475))  # Cauchy: exact
    lo, hi = 0.0, 20.0  # t(0.975, 2) = 4.30 is the largest for dof >= 2
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if _student_t_two_sided_prob(mid, dof) < 0.95:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13:
            break
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class ErrorStats:
    """Summary of horizontal position errors (metres) and yaw errors (radians).

    ``ci95_low_m``/``ci95_high_m``: 95 % confidence interval of the mean horizontal error,
    mean +- t(0.975, n-1) s / sqrt(n) with the sample standard deviation s (Student t, as the
    paper's "confidence interval (95 % confidence level)"). Percentiles interpolate linearly
    between order statistics (numpy's default). ``coverage``: fraction of the times the method
    had to produce an estimate at which it did (NaN when unknown). All NaN when ``n`` is 0.
    """

    n: int
    mean_m: float
    median_m: float
    rmse_m: float
    std_m: float
    p90_m: float
    p95_m: float
    max_m: float
    ci95_low_m: float
    ci95_high_m: float
    yaw_rmse_rad: float
    coverage: float = float("nan")

    def to_dict(self) -> dict[str, float | int | None]:
        """JSON-ready dict; NaN becomes None."""
        out: dict[str, float | int | None] = {}
        for key, value in self.__dict__.items():
            out[key] = None if isinstance(value, float) and not np.isfinite(value) else value
        return out

    @staticmethod
    def from_dict(data: dict[str, float | int | None]) -> ErrorStats:
        values: dict[str, Any] = {k: (float("nan") if v is None else v) for k, v in data.items()}
        values["n"] = int(values.get("n", 0))
        return ErrorStats(**values)


def error_stats(horizontal_m: np.ndarray, yaw_rad: np.ndarray | None = None,
                coverage: float = float("nan")) -> ErrorStats:
    """:class:`ErrorStats` of horizontal errors (n,) and yaw errors (n,) or None."""
    e = np.asarray(horizontal_m, dtype=float).ravel()
    n = len(e)
    nan = float("nan")
    if n == 0:
        return ErrorStats(0, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, coverage)
    mean = float(e.mean())
    std = float(e.std(ddof=1)) if n > 1 else nan
    half = student_t_quantile_975(n - 1) * std / np.sqrt(n) if n > 1 else nan
    yaw = np.asarray(yaw_rad, dtype=float).ravel() if yaw_rad is not None else np.zeros(0)
    return ErrorStats(
        n=n, mean_m=mean, median_m=float(np.median(e)),
        rmse_m=float(np.sqrt(np.mean(e * e))), std_m=std,
        p90_m=float(np.percentile(e, 90)), p95_m=float(np.percentile(e, 95)),
        max_m=float(e.max()), ci95_low_m=mean - half, ci95_high_m=mean + half,
        yaw_rmse_rad=float(np.sqrt(np.mean(yaw * yaw))) if len(yaw) else nan,
        coverage=coverage)


def coverage_fraction(observation_times: int, unsolved_times: int) -> float:
    """Fraction of observation times with an estimate; NaN if there were none."""
    if observation_times <= 0:
        return float("nan")
    return (observation_times - unsolved_times) / observation_times


def stats_of_errors(errors: Errors | list[Errors], coverage: float = float("nan")) -> ErrorStats:
    """:class:`ErrorStats` of one robot's :class:`Errors`, or of several pooled (overall)."""
    items = errors if isinstance(errors, list) else [errors]
    if not items:
        return error_stats(np.zeros(0), None, coverage)
    return error_stats(np.concatenate([e.horizontal_m for e in items]),
                       np.concatenate([e.yaw_rad for e in items]), coverage)


# --- NEES ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Nees:
    """Normalized estimation error squared of the horizontal position, e^T P_xy^-1 e per pose.

    For a consistent estimator it follows chi-square with 2 dof: mean 2, and about 95 % of the
    values below ``CHI2_2DOF_95`` (5.99).
    """

    robot: str
    stamps_ns: NDArray[np.int64]
    values: FloatArray

    @property
    def mean(self) -> float:
        return float(self.values.mean()) if len(self.values) else float("nan")

    @property
    def fraction_within_95(self) -> float:
        if not len(self.values):
            return float("nan")
        return float(np.mean(self.values <= CHI2_2DOF_95))


def position_nees(estimate: Trajectory, truth: Trajectory) -> Nees:
    """Horizontal-position NEES of an estimate with covariances (empty if it has none).

    Poses whose 2x2 position covariance is not positive definite are skipped.
    """
    errors = pose_errors(estimate, truth)
    if estimate.covariances is None or len(errors.index) == 0:
        return Nees(estimate.robot, np.zeros(0, np.int64), np.zeros(0))
    true = interpolate_se2(truth.stamps_ns, truth.poses, errors.stamps_ns)
    d = estimate.poses[errors.index, :2] - true[:, :2]
    P = estimate.covariances[errors.index, :2, :2]
    det = P[:, 0, 0] * P[:, 1, 1] - P[:, 0, 1] * P[:, 1, 0]
    ok = (det > 0) & (P[:, 0, 0] > 0) & np.all(np.isfinite(P), axis=(1, 2))
    # e^T P^-1 e with the closed-form 2x2 inverse
    q = (P[:, 1, 1] * d[:, 0] ** 2 - (P[:, 0, 1] + P[:, 1, 0]) * d[:, 0] * d[:, 1]
         + P[:, 0, 0] * d[:, 1] ** 2)
    return Nees(estimate.robot, errors.stamps_ns[ok], q[ok] / det[ok])


# --- error over time -------------------------------------------------------------------------


@dataclass(frozen=True)
class BinnedErrors:
    """Horizontal errors in time bins: ``start_ns`` (B,) bin starts, ``count`` (B,), and the
    ``mean_m``/``max_m`` (B,) of each bin (NaN when empty)."""

    start_ns: NDArray[np.int64]
    bin_ns: int
    count: NDArray[np.int64]
    mean_m: FloatArray
    max_m: FloatArray


def bin_errors(errors: Errors, bin_s: float, start_ns: int | None = None,
               end_ns: int | None = None) -> BinnedErrors:
    """Bin errors over time in bins of ``bin_s`` seconds from ``start_ns`` (default: first)."""
    if bin_s <= 0:
        raise ValueError("bin_s must be > 0")
    bin_ns = max(1, round(bin_s * 1e9))
    t = errors.stamps_ns
    t0 = int(start_ns if start_ns is not None else (t[0] if len(t) else 0))
    t1 = int(end_ns if end_ns is not None else (t[-1] if len(t) else t0))
    nbins = max(1, (t1 - t0) // bin_ns + 1)
    keep = (t >= t0) & (t <= t1)
    idx = ((t[keep] - t0) // bin_ns).astype(np.int64)
    e = errors.horizontal_m[keep]
    count = np.bincount(idx, minlength=nbins).astype(np.int64)
    total = np.bincount(idx, weights=e, minlength=nbins)
    mx = np.full(nbins, -np.inf)
    np.maximum.at(mx, idx, e)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    mx[count == 0] = np.nan
    return BinnedErrors(t0 + bin_ns * np.arange(nbins, dtype=np.int64), bin_ns, count, mean, mx)


# --- static protocol: per-point statistics ---------------------------------------------------


@dataclass(frozen=True)
class RestPoint:
    """A place where the robot stood still (possibly several visits): the truth's median position
    ``position_m`` (2,), the rest ``intervals_ns`` (K, 2), and the statistics of the estimates
    made there."""

    robot: str
    index: int
    position_m: FloatArray
    intervals_ns: NDArray[np.int64]
    stats: ErrorStats


REST_LOOKAHEAD = 16  # samples ahead tested for every start at once (rest_intervals)


def _first_outside(xy: FloatArray, yaw: FloatArray, radius_m: float, yaw_tol_rad: float,
                   ahead: int) -> NDArray[np.int64]:
    """Per sample i, the first sample j in (i, i + ahead] outside the tolerance of sample i,
    -1 if none: one vectorized test per offset, of the samples still inside (a moving robot
    leaves a few-millimetre tolerance within a sample or two)."""
    n = len(xy)
    first = np.full(n, -1, np.int64)
    todo = np.arange(n)
    for d in range(1, ahead + 1):
        todo = todo[todo + d < n]
        if not len(todo):
            break
        k = todo + d
        moved = (np.hypot(*(xy[k] - xy[todo]).T) > radius_m) | (
            np.abs(wrap_angle(yaw[k] - yaw[todo])) > yaw_tol_rad)
        first[todo[moved]] = k[moved]
        todo = todo[~moved]
    return first


def rest_intervals(truth: Trajectory, radius_m: float = 0.005, yaw_tol_rad: float = 0.01,
                   min_duration_s: float = 0.5) -> NDArray[np.int64]:
    """(K, 2) start/end ns of the spans where the truth stays within ``radius_m`` and
    ``yaw_tol_rad`` of the span's first sample for at least ``min_duration_s``.

    Greedy: a span grows until a sample leaves the tolerance, then a new span starts there.
    """
    out: list[tuple[int, int]] = []
    n = len(truth)
    xy = truth.poses[:, :2]
    yaw = truth.poses[:, 2]
    min_ns = min_duration_s * 1e9
    # A sample whose successor is already outside starts a one-sample span: skipped at once
    # when spans need a duration (a moving robot is made of such samples).
    step_out = np.r_[(np.hypot(*np.diff(xy, axis=0).T) > radius_m)
                     | (np.abs(wrap_angle(np.diff(yaw))) > yaw_tol_rad), False][:n]
    starts = np.flatnonzero(~step_out) if min_ns > 0 else np.arange(n)
    at = np.searchsorted(starts, np.arange(n))
    next_start = np.append(starts, n)[at]  # the first start at or after each sample
    first = _first_outside(xy, yaw, radius_m, yaw_tol_rad, REST_LOOKAHEAD)
    stamps = truth.stamps_ns
    i = 0
    while i < n:
        i = int(next_start[i])
        if i >= n:
            break
        j = int(first[i]) if first[i] >= 0 else _first_outside_beyond(xy, yaw, radius_m,
                                                                      yaw_tol_rad, i)
        if stamps[j - 1] - stamps[i] >= min_ns:
            out.append((int(stamps[i]), int(stamps[j - 1])))
        i = j if j > i else i + 1
    return np.asarray(out, np.int64).reshape(-1, 2)


def _first_outside_beyond(xy: FloatArray, yaw: FloatArray, radius_m: float,
                          yaw_tol_rad: float, i: int) -> int:
    """The first sample after ``i`` outside the tolerance of sample ``i`` (``len(xy)`` if
    none), for a rest longer than the look-ahead: windows that double until a sample leaves,
    linear in the log length overall (scanning xy[i:] at every i was quadratic on hour-long
    logs)."""
    n = len(xy)
    width = 64
    while True:
        end = min(n, i + width)
        moved = (np.hypot(*(xy[i:end] - xy[i]).T) > radius_m) | (
            np.abs(wrap_angle(yaw[i:end] - yaw[i])) > yaw_tol_rad)
        stop = np.flatnonzero(moved)
        if len(stop):
            return i + int(stop[0])
        if end == n:
            return n
        width *= 2


def rest_points(estimate: Trajectory, truth: Trajectory, *, merge_radius_m: float = 0.02,
                merge_yaw_rad: float = 0.35, radius_m: float = 0.005,
                min_duration_s: float = 0.5) -> list[RestPoint]:
    """Per-point statistics of a static-protocol run (the paper's 35 points x 6 measurements).

    Rest spans of the truth (:func:`rest_intervals`) whose mean positions lie within
    ``merge_radius_m`` of each other, with headings within ``merge_yaw_rad``, are one point
    (revisits); each estimate scored by
    :func:`pose_errors` during a span counts for its point. Points without estimates are kept
    (``stats.n`` = 0) so a missed point shows, except rests before the first or after the last
    estimate (the log's start and end, not protocol points).
    """
    intervals = rest_intervals(truth, radius_m=radius_m, min_duration_s=min_duration_s)
    errors = pose_errors(estimate, truth)
    centres: list[FloatArray] = []
    members: list[list[int]] = []
    for k, (a, b) in enumerate(intervals):
        sel = (truth.stamps_ns >= a) & (truth.stamps_ns <= b)
        c = np.r_[np.median(truth.poses[sel, :2], axis=0), truth.poses[sel, 2][0]]
        for m, centre in enumerate(centres):
            if (np.hypot(*(centre[:2] - c[:2])) <= merge_radius_m
                    and abs(float(wrap_angle(centre[2] - c[2]))) <= merge_yaw_rad):
                members[m].append(k)
                break
        else:
            centres.append(c)
            members.append([k])
    points: list[RestPoint] = []
    first, last = (errors.stamps_ns[0], errors.stamps_ns[-1]) if len(errors.stamps_ns) else (0, 0)
    for ks in members:
        spans = intervals[ks]
        inside = np.zeros(len(errors.stamps_ns), bool)
        for a, b in spans:
            inside |= (errors.stamps_ns >= a) & (errors.stamps_ns <= b)
        sel = np.zeros(len(truth), bool)
        for a, b in spans:
            sel |= (truth.stamps_ns >= a) & (truth.stamps_ns <= b)
        if not inside.any() and len(errors.stamps_ns) and (
                spans[:, 1].max() < first or spans[:, 0].min() > last):
            continue
        points.append(RestPoint(truth.robot, len(points), np.median(truth.poses[sel, :2], axis=0),
                                spans, error_stats(errors.horizontal_m[inside],
                                                   errors.yaw_rad[inside])))
    return points


def fraction_at_rest(errors: Errors, truth: Trajectory, **kwargs: float) -> float:
    """Fraction of the scored estimates made while the truth was at rest (static protocol
    logs have nearly all their estimates at rest)."""
    if len(errors.stamps_ns) == 0:
        return float("nan")
    intervals = rest_intervals(truth, **kwargs)
    inside = np.zeros(len(errors.stamps_ns), bool)
    for a, b in intervals:
        inside |= (errors.stamps_ns >= a) & (errors.stamps_ns <= b)
    return float(inside.mean())
