"""Metrics against hand-computed values: error statistics, Student t, NEES, bins, rest points."""

from __future__ import annotations

import math

import numpy as np
import pytest
import synth_estimates as synth

from vo_mrcl.estimates import Trajectory
from vo_mrcl.geometry import interpolate_se2, wrap_angle
from vo_mrcl.metrics import (
    CHI2_2DOF_95,
    Errors,
    ErrorStats,
    bin_errors,
    coverage_fraction,
    error_stats,
    fraction_at_rest,
    pose_errors,
    position_nees,
    rest_intervals,
    rest_points,
    stats_of_errors,
    student_t_quantile_975,
)

SEC = 1_000_000_000


def _line(n: int = 101, y: float = 0.0, yaw: float = 0.0, robot: str = "r") -> Trajectory:
    """1 m/s along x for 10 s, sampled at 10 Hz (denser than metrics.MAX_TRUTH_GAP_NS)."""
    stamps = np.arange(n, dtype=np.int64) * (SEC // 10)
    poses = np.column_stack([np.arange(n) / 10.0, np.full(n, y), np.full(n, yaw)])
    return Trajectory(robot, stamps, poses)


def test_error_stats_by_hand() -> None:
    e = np.array([0.05, 0.01, 0.04, 0.02, 0.03])  # sorted: 1..5 cm
    s = error_stats(e, np.array([0.1, -0.1, 0.1, -0.1, 0.0]), coverage=0.8)
    assert s.n == 5
    assert s.mean_m == pytest.approx(0.03, abs=1e-15)
    assert s.median_m == pytest.approx(0.03, abs=1e-15)
    assert s.rmse_m == pytest.approx(math.sqrt((1 + 4 + 9 + 16 + 25) / 5) / 100, abs=1e-15)
    assert s.std_m == pytest.approx(math.sqrt(2.5) / 100, abs=1e-15)
    # linear interpolation between order statistics: rank 0.9 * 4 = 3.6 -> 4.6 cm
    assert s.p90_m == pytest.approx(0.046, abs=1e-15)
    assert s.p95_m == pytest.approx(0.048, abs=1e-15)
    assert s.max_m == pytest.approx(0.05)
    # t(0.975, 4) = 2.776445 (tables); half width = t * s / sqrt(n)
    half = 2.7764451051977987 * (math.sqrt(2.5) / 100) / math.sqrt(5)
    assert s.ci95_low_m == pytest.approx(0.03 - half, abs=1e-12)
    assert s.ci95_high_m == pytest.approx(0.03 + half, abs=1e-12)
    assert s.yaw_rmse_rad == pytest.approx(math.sqrt(0.04 / 5))
    assert s.coverage == 0.8


def test_error_stats_degenerate() -> None:
    empty = error_stats(np.zeros(0))
    assert empty.n == 0 and math.isnan(empty.mean_m) and math.isnan(empty.ci95_low_m)
    one = error_stats(np.array([0.02]))
    assert one.mean_m == 0.02 and one.max_m == 0.02
    assert math.isnan(one.ci95_low_m) and math.isnan(one.std_m)  # no interval from one sample
    assert math.isnan(one.yaw_rmse_rad)  # no yaw given
    d = empty.to_dict()
    assert d["mean_m"] is None and d["n"] == 0
    assert ErrorStats.from_dict(error_stats(np.array([0.01, 0.03])).to_dict()).mean_m == 0.02


@pytest.mark.parametrize(("dof", "table"), [
    (1, 12.706204736174707), (2, 4.302652729749464), (4, 2.7764451051977987),
    (5, 2.5705818356363146), (10, 2.2281388519862744), (30, 2.0422724563012373),
    (100, 1.9839715184496334), (209, 1.971379),
])
def test_student_t_quantile_against_tables(dof: int, table: float) -> None:
    assert student_t_quantile_975(dof) == pytest.approx(table, abs=2e-6)


def test_student_t_quantile_against_scipy() -> None:
    stats = pytest.importorskip("scipy.stats", reason="scipy is only a cross-check here")
    for dof in (3, 7, 50, 999, 9_999, 10_001, 50_000, 1_000_000):
        assert student_t_quantile_975(dof) == pytest.approx(stats.t.ppf(0.975, dof), abs=1e-9)
    assert math.isnan(student_t_quantile_975(0))


def test_ci_covers_true_mean_about_95_percent() -> None:
    rng = np.random.default_rng(4)
    hits = 0
    trials = 2000
    for _ in range(trials):
        s = error_stats(rng.normal(1.0, 0.3, 6))  # 6 samples: t, not normal, matters
        hits += s.ci95_low_m <= 1.0 <= s.ci95_high_m
    assert abs(hits / trials - 0.95) < 0.015


def test_pose_errors_known_offset_and_yaw_wrap() -> None:
    truth = _line(yaw=math.pi - 0.01)
    est = Trajectory("r", np.array([SEC // 2, 3 * SEC, 5 * SEC + 250_000_000], np.int64),
                     np.array([[0.5, 0.1, -math.pi + 0.01], [3.0, -0.1, math.pi - 0.01],
                               [5.25, 0.0, math.pi - 0.01]]))
    err = pose_errors(est, truth)
    np.testing.assert_allclose(err.horizontal_m, [0.1, 0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(err.yaw_rad, [0.02, 0.0, 0.0], atol=1e-9)  # wrapped, not 2 pi


def test_coverage_and_pooling() -> None:
    assert coverage_fraction(10, 3) == 0.7
    assert math.isnan(coverage_fraction(0, 0))
    a = Errors("a", np.array([0], np.int64), np.array([0.01]), np.array([0.0]),
               np.array([0], np.int64))
    b = Errors("b", np.arange(3, dtype=np.int64), np.full(3, 0.03), np.zeros(3),
               np.arange(3, dtype=np.int64))
    overall = stats_of_errors([a, b])
    assert overall.n == 4
    assert overall.mean_m == pytest.approx(0.025)  # pooled, not the mean of the two means
    assert stats_of_errors([]).n == 0


def test_nees_by_hand() -> None:
    truth = _line()
    stamps = np.array([2 * SEC, 4 * SEC, 6 * SEC], np.int64)
    poses = np.array([[2.1, 0.2, 0.0], [4.0, 0.0, 0.0], [6.3, 0.0, 0.0]])
    cov = np.zeros((3, 3, 3))
    cov[0] = np.diag([0.01, 0.04, 1.0])  # (0.1, 0.2) error -> 1 + 1
    R = np.array([[math.cos(0.5), -math.sin(0.5)], [math.sin(0.5), math.cos(0.5)]])
    cov[1, :2, :2] = R @ np.diag([0.02, 0.005]) @ R.T  # zero error -> 0
    cov[2, :2, :2] = [[0.0, 0.0], [0.0, 0.0]]  # not positive definite: skipped
    nees = position_nees(Trajectory("r", stamps, poses, cov), truth)
    np.testing.assert_allclose(nees.values, [2.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(nees.stamps_ns, stamps[:2])
    # a general covariance against a linear solve
    P = np.array([[0.03, 0.01], [0.01, 0.02]])
    cov2 = np.zeros((1, 3, 3))
    cov2[0, :2, :2] = P
    e = np.array([0.05, -0.07])
    est = Trajectory("r", np.array([3 * SEC], np.int64), np.array([[3 + e[0], e[1], 0.0]]), cov2)
    assert position_nees(est, truth).values[0] == pytest.approx(e @ np.linalg.solve(P, e))
    assert len(position_nees(Trajectory("r", stamps, poses), truth).values) == 0


def test_nees_of_consistent_estimates_is_chi2_2dof() -> None:
    truth = synth.moving_truth(60.0)
    est = synth.noisy_estimates(truth, "m", 0.03, seed=7, gap_s=None)
    values = np.concatenate([position_nees(r.trajectory, truth[name]).values
                             for name, r in est.robots.items()])
    assert len(values) > 1000
    assert values.mean() == pytest.approx(2.0, abs=0.15)
    assert np.mean(values <= CHI2_2DOF_95) == pytest.approx(0.95, abs=0.015)
    assert pytest.approx(5.991464547107979) == CHI2_2DOF_95  # -2 ln 0.05


def test_bin_errors_by_hand() -> None:
    stamps = np.arange(10, dtype=np.int64) * SEC
    e = np.arange(1, 11, dtype=float)
    err = Errors("r", stamps, e, np.zeros(10), np.arange(10, dtype=np.int64))
    b = bin_errors(err, 5.0)
    np.testing.assert_array_equal(b.count, [5, 5])
    np.testing.assert_allclose(b.mean_m, [3.0, 8.0])
    np.testing.assert_allclose(b.max_m, [5.0, 10.0])
    np.testing.assert_array_equal(b.start_ns, [0, 5 * SEC])
    wide = bin_errors(err, 5.0, start_ns=0, end_ns=19 * SEC)
    np.testing.assert_array_equal(wide.count, [5, 5, 0, 0])
    assert np.isnan(wide.mean_m[2]) and np.isnan(wide.max_m[3])
    with pytest.raises(ValueError):
        bin_errors(err, 0.0)


def test_rest_intervals_and_points() -> None:
    points = np.array([[0.5, 1.0], [1.5, 1.2], [2.0, 0.5], [0.8, 2.0]])
    truth = synth.static_truth(points, captures=3, rest_s=3.0, move_s=2.0)
    spans = rest_intervals(truth)
    assert len(spans) == 12  # 4 points x 3 visits
    assert np.all(spans[:, 1] - spans[:, 0] >= 2.5 * SEC)
    # estimates at 2 Hz with a per-point bias of (k+1) cm in x
    stamps = np.arange(truth.stamps_ns[0], truth.stamps_ns[-1], SEC // 2, dtype=np.int64)
    poses = interpolate_se2(truth.stamps_ns, truth.poses, stamps)
    nearest = np.argmin(np.linalg.norm(poses[:, None, :2] - points[None], axis=2), axis=1)
    poses[:, 0] += 0.01 * (nearest + 1)
    rp = rest_points(Trajectory("robot1", stamps, poses), truth)
    assert len(rp) == 4
    for k, p in enumerate(rp):
        np.testing.assert_allclose(p.position_m, points[k], atol=1e-3)
        assert len(p.intervals_ns) == 3
        assert p.stats.n >= 3 * 5  # 3 visits x >= 5 estimates at 2 Hz in 3 s
        assert p.stats.mean_m == pytest.approx(0.01 * (k + 1), abs=1e-3)
    # 12 rests of 3 s in 58 s; dense estimates so the share is the time share
    dense = np.arange(truth.stamps_ns[0], truth.stamps_ns[-1], SEC // 50, dtype=np.int64)
    est = Trajectory("robot1", dense, interpolate_se2(truth.stamps_ns, truth.poses, dense))
    assert fraction_at_rest(pose_errors(est, truth), truth) == pytest.approx(36 / 58, abs=0.01)


def _greedy_rests(truth: Trajectory, radius_m: float, yaw_tol_rad: float, min_s: float
                  ) -> np.ndarray:
    """rest_intervals' definition, sample by sample."""
    xy, yaw, t = truth.poses[:, :2], truth.poses[:, 2], truth.stamps_ns
    out, i, n = [], 0, len(truth)
    while i < n:
        j = i + 1
        while j < n and np.hypot(*(xy[j] - xy[i])) <= radius_m and \
                abs(float(wrap_angle(yaw[j] - yaw[i]))) <= yaw_tol_rad:
            j += 1
        if t[j - 1] - t[i] >= min_s * SEC:
            out.append((t[i], t[j - 1]))
        i = j
    return np.asarray(out, np.int64).reshape(-1, 2)


def test_rest_intervals_follow_their_definition_on_mixed_motion() -> None:
    # Rests with sub-radius jitter, creeping (spans longer than the look-ahead), turns on the
    # spot and fast drives, at 100 Hz.
    rng = np.random.default_rng(4)
    speeds = rng.choice([0.0, 0.0, 0.02, 0.3, 1.0], size=40)  # m/s per 1.5 s segment
    turns = rng.choice([0.0, 0.0, 0.05, 1.0], size=40)  # rad/s
    dt = 0.01
    v = np.repeat(speeds, 150) * dt
    w = np.repeat(turns, 150) * dt
    yaw = np.cumsum(w)
    xy = np.cumsum(np.c_[v * np.cos(yaw), v * np.sin(yaw)], axis=0)
    xy += rng.normal(0.0, 0.0008, xy.shape)
    truth = Trajectory("r", (np.arange(len(v)) * dt * SEC).astype(np.int64),
                       np.c_[xy, wrap_angle(yaw)])
    for radius, min_s in [(0.005, 0.5), (0.02, 0.2), (0.005, 0.0)]:
        expected = _greedy_rests(truth, radius, 0.01, min_s)
        assert len(expected) > 3
        np.testing.assert_array_equal(
            rest_intervals(truth, radius_m=radius, min_duration_s=min_s), expected)


def test_moving_truth_has_no_rest() -> None:
    truth = synth.moving_truth(30.0)["robot1"]
    assert len(rest_intervals(truth)) == 0


def _rest_and_move(stops: list[tuple[float, float, float]], rest_s: float = 2.0,
                   move_s: float = 2.0) -> Trajectory:
    """Rest at each (x, y, yaw) for ``rest_s``, with a 0.5 m detour of ``move_s`` between."""
    rate = 100
    t, poses = [], []
    clock = 0.0
    for k, stop in enumerate(stops):
        if k:
            prev = np.array(stops[k - 1])
            s = np.arange(0.0, 1.0, 1.0 / (move_s * rate))
            out = prev + np.array([0.0, 0.5, 0.0])
            path = np.where(s[:, None] < 0.5, prev + (out - prev) * 2 * s[:, None],
                            out + (np.array(stop) - out) * (2 * s[:, None] - 1))
            t.extend(clock + s * move_s)
            poses.extend(path)
            clock += move_s
        s = np.arange(0.0, rest_s, 1.0 / rate)
        t.extend(clock + s)
        poses.extend([stop] * len(s))
        clock += rest_s
    return Trajectory("r", np.round(np.asarray(t) * SEC).astype(np.int64), np.asarray(poses))


def test_rest_points_split_by_heading_and_trim_log_ends() -> None:
    stops = [(0.0, 0.0, 0.0),  # the log's start: no estimates, not a protocol point
             (1.0, 1.0, 0.0), (1.01, 1.0, 1.0),  # 1 cm apart, other heading: two points
             (1.0, 1.005, 0.02),  # back at the first point: a second visit
             (2.0, 2.0, 0.0),  # missed: no estimate, kept
             (3.0, 3.0, 0.0)]
    truth = _rest_and_move(stops)
    spans = rest_intervals(truth)
    assert len(spans) == len(stops)
    stamps = np.concatenate([np.linspace(a + SEC // 4, b - SEC // 4, 4).astype(np.int64)
                             for k, (a, b) in enumerate(spans) if k not in (0, 4)])
    est = Trajectory("r", stamps, interpolate_se2(truth.stamps_ns, truth.poses, stamps))
    points = rest_points(est, truth)
    assert [len(p.intervals_ns) for p in points] == [2, 1, 1, 1]
    assert [p.stats.n for p in points] == [8, 4, 0, 4]
    np.testing.assert_allclose(points[1].position_m, [1.01, 1.0], atol=1e-9)
    assert [p.index for p in points] == [0, 1, 2, 3]
    merged = rest_points(est, truth, merge_yaw_rad=2.0)
    assert [len(p.intervals_ns) for p in merged] == [3, 1, 1]


def test_metrics_and_report_never_import_an_estimator() -> None:
    import subprocess
    import sys

    code = ("import sys, vo_mrcl.metrics, vo_mrcl.report, vo_mrcl.outputs\n"
            "bad = [m for m in ('vo_mrcl.closed_form', 'vo_mrcl.graph', 'vo_mrcl.factors',\n"
            "       'vo_mrcl.batch', 'vo_mrcl.online', 'vo_mrcl.pipeline', 'vo_mrcl.cli')\n"
            "       if m in sys.modules]\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_spread_sample_keeps_the_ends_and_spreads_evenly() -> None:
    from vo_mrcl.metrics import spread_sample

    assert spread_sample(5, 10).tolist() == [0, 1, 2, 3, 4]
    assert spread_sample(5, None).tolist() == [0, 1, 2, 3, 4]
    assert spread_sample(11, 3).tolist() == [0, 5, 10]
    k = spread_sample(100_000, 4000)
    assert len(k) == 4000 and k[0] == 0 and k[-1] == 99_999 and np.all(np.diff(k) > 0)
    assert np.ptp(np.diff(k)) <= 1  # even: gaps differ by at most one sample
