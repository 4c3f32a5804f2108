"""Noise scales from the data: the leverage-corrected median of whitened residuals recovers the
ratio of the true to the modelled noise (by hand, and on generated logs)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import _lm, seeded_problem, smooth_graph
from vo_mrcl.factors import ODOMETRY_COMPONENTS, odometry_variances
from vo_mrcl.geometry import compose_increments, se2_between
from vo_mrcl.graph import build_problem
from vo_mrcl.metrics import pose_errors
from vo_mrcl.noise_scale import (
    KERNEL_WIDTH_RANGE,
    LEG_SAMPLE,
    MIN_FACTORS,
    MIN_LEG_TRAVEL_M,
    MOVED_M_PER_RAD,
    huber_width,
    joint_marginals,
    led_contamination,
    leg_covariances,
    odometry_legs,
    robust_scale,
    travel_overlap,
)
from vo_mrcl.observations import Observations
from vo_mrcl.scenario import NoiseSettings, with_settings


def test_robust_scale_by_hand() -> None:
    rng = np.random.default_rng(0)
    # Residuals of factors that absorbed a share h of their error: |r|^2 ~ s^2 chi2 * (m - h)/m.
    for dof, s, h in [(2, 0.5, 0.0), (2, 2.0, 0.6), (3, 1.3, 1.5)]:
        q = s * s * chi2.rvs(dof, size=4000, random_state=rng) * (dof - h) / dof
        assert robust_scale(q, np.full(4000, h), dof) == pytest.approx(s, rel=0.05)
    # Absorbed factors carry no information: left out, and too few is no estimate.
    assert robust_scale(np.ones(100), np.full(100, 1.9), 2) is None
    assert robust_scale(np.ones(MIN_FACTORS - 1), np.zeros(MIN_FACTORS - 1), 2) is None


@pytest.mark.parametrize("claimed", [0.5, 1.0, 2.0])
def test_led_scale_is_the_true_over_the_claimed_pixel_noise(claimed: float) -> None:
    # The simulator's pixel noise is 0.5 px; the messages claim `claimed` times that.
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=5), seed=5)
    robots = {}
    for name, ro in obs.robots.items():
        leds = [dataclasses.replace(o, pixel_covariance=tuple(np.asarray(o.pixel_covariance)
                                                              * claimed ** 2))
                for o in ro.leds]
        robots[name] = dataclasses.replace(ro, leds=leds)
    noise = dataclasses.replace(sc.noise, pixel_sigma_floor=0.0)
    obs = dataclasses.replace(obs, robots=robots,
                              scenario=dataclasses.replace(sc, noise=noise))
    scales = smooth_graph(obs).info["noise_scales"]
    for name in obs.robots:
        # One-shot (the odometry model is not re-estimated with it): within 25 %.
        assert scales[name]["led"] == pytest.approx(1.0 / claimed, rel=0.25), scales


def test_joint_marginals_are_gtsams() -> None:
    # Pairs near and far apart, across robots and in either key order, against
    # gtsam.Marginals on the whole solved graph.
    obs = gs.simulate(gs.scenario(2), gs.moving_paths(2, 20.0, seed=3), seed=3)
    problem = seeded_problem(obs)
    graph = problem.graph()
    values, _ = _lm(graph, problem.values(problem.seeds), 50)
    r1, r2 = problem.active
    n = len(r1.stamps_ns)
    pairs = [(r1.key(0), r1.key(1)), (r1.key(3), r1.key(n - 1)), (r1.key(40), r2.key(9)),
             (r2.key(30), r2.key(2)), (r2.key(5), r2.key(6))]
    marginals = gtsam.Marginals(graph, values)
    for pair, C in zip(pairs, joint_marginals(graph, values, pairs), strict=True):
        want = marginals.jointMarginalCovariance(gtsam.KeyVector(pair)).fullMatrix()
        np.testing.assert_allclose(C, want, rtol=1e-6, atol=1e-9 * np.abs(want).max())
    assert joint_marginals(graph, values, []).shape == (0, 6, 6)


def test_legs_carry_the_increment_noise_to_their_end() -> None:
    # Monte Carlo: increments perturbed (right, Exp) with their variance terms, composed; the
    # composed motion's spread (tangent at the leg's motion) is the leg's covariance.
    rng = np.random.default_rng(1)
    inc = np.c_[rng.uniform(0.0, 0.05, 40), np.zeros(40), rng.uniform(-0.2, 0.2, 40)]
    terms = odometry_variances(np.hypot(inc[:, 0], inc[:, 1]), inc[:, 2], NoiseSettings())
    var = terms[0] + terms[1:].sum(0)
    chain = compose_increments(inc)
    motion = chain[-1]
    samples = []
    for _ in range(3000):
        noisy = [gtsam.Pose2(*z).compose(gtsam.Pose2.Expmap(rng.normal(size=3) * np.sqrt(v)))
                 for z, v in zip(inc, var, strict=True)]
        end = gtsam.Pose2()
        for z in noisy:
            end = end.compose(z)
        samples.append(gtsam.Pose2.Logmap(gtsam.Pose2(*motion).between(end)))
    legs = leg_covariances(chain, terms, np.array([0]), np.array([len(inc)])).sum(0)[0]
    np.testing.assert_allclose(np.cov(np.array(samples).T), legs, rtol=0.1,
                               atol=0.05 * np.sqrt(np.outer(np.diag(legs), np.diag(legs))).max())


def test_overlapping_legs_each_get_the_covariance_they_would_get_alone() -> None:
    rng = np.random.default_rng(2)
    inc = np.c_[rng.uniform(0.0, 0.05, 30), np.zeros(30), rng.uniform(-0.2, 0.2, 30)]
    terms = odometry_variances(np.hypot(inc[:, 0], inc[:, 1]), inc[:, 2], NoiseSettings())
    chain = compose_increments(inc)
    start, end = np.array([0, 5, 12]), np.array([20, 25, 30])
    together = leg_covariances(chain, terms, start, end)
    for k, (a, b) in enumerate(zip(start, end, strict=True)):
        alone = leg_covariances(chain[a:], terms[:, a:], np.array([0]), np.array([b - a]))
        np.testing.assert_allclose(together[:, k], alone[:, 0], rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("lo, hi, overlap", [([0, 1, 5], [1, 2, 6], 1.0),
                                             ([0, 1, 2], [2, 3, 4], 1.5),
                                             ([0, 0], [4, 4], 2.0)])
def test_overlap_is_summed_travel_over_covered_travel(lo: list, hi: list, overlap: float) -> None:
    assert travel_overlap(np.array(lo, float), np.array(hi, float)) == pytest.approx(overlap)


def _true_variances(obs: Observations, wheel_noise: float) -> tuple[float, float]:
    """Sums over every robot's true increments of the distance and yaw variances that wheel
    noise ``wheel_noise`` per sqrt(m) of each wheel's travel gives (observation_sim's model)."""
    d2 = y2 = 0.0
    for truth in obs.ground_truth.values():
        inc = se2_between(truth.poses[:-1], truth.poses[1:])
        travel = (np.abs(inc[:, 0] - 0.5 * gs.WHEEL_BASE * inc[:, 2])
                  + np.abs(inc[:, 0] + 0.5 * gs.WHEEL_BASE * inc[:, 2]))
        d2 += float(np.sum(wheel_noise ** 2 * travel / 4.0))
        y2 += float(np.sum(wheel_noise ** 2 * travel / gs.WHEEL_BASE ** 2))
    return d2, y2


def _model_variances(obs: Observations, noise: NoiseSettings, robot: str) -> tuple[float, float]:
    truth = obs.ground_truth[robot]
    inc = se2_between(truth.poses[:-1], truth.poses[1:])
    terms = odometry_variances(np.hypot(inc[:, 0], inc[:, 1]), inc[:, 2], noise)
    return float(terms[1, :, 0].sum()), float(terms[3:, :, 2].sum())


@pytest.mark.parametrize("claimed", [1 / 3, 3.0])
def test_odometry_noise_is_estimated_from_a_wrong_model(claimed: float) -> None:
    # The wheels' random error is known; the scenario's [noise] claims `claimed` times the
    # default sigmas. The rounds recover the distance and yaw random walks from the data.
    sc = gs.scenario(2)
    w = 0.004
    obs = gs.simulate(sc, gs.moving_paths(2, 60.0, seed=6), seed=6, wheel_noise=w)
    n = sc.noise
    wrong = dataclasses.replace(n, **{f: getattr(n, f) * claimed for f in ODOMETRY_COMPONENTS})
    est = smooth_graph(dataclasses.replace(obs, scenario=dataclasses.replace(sc, noise=wrong)))
    for name in obs.robots:
        one = dataclasses.replace(obs, ground_truth={name: obs.ground_truth[name]})
        true_d2, true_y2 = _true_variances(one, w)
        fitted = dataclasses.replace(wrong, **est.info["odometry_noise"][name])
        d2, y2 = _model_variances(obs, fitted, name)
        # Sigmas within 30 % (yaw) and a factor 2 (distance: it also takes up what the
        # interpolation of odometry at the camera times adds, and trades with the scale term).
        assert 0.5 < y2 / true_y2 < 1.7, (name, y2 / true_y2)
        assert 0.25 < d2 / true_d2 < 4.0, (name, d2 / true_d2)


def test_distance_noise_from_legs_longer_than_a_camera_frame() -> None:
    # Logs long enough for LEG_SAMPLE legs of MIN_LEG_TRAVEL_M: the distance random walk comes
    # out near the wheels' (from legs between consecutive camera frames it came out 2.4-4.8x
    # the true variance on these logs, a median of 3), the yaw random walk stays right.
    sc = gs.scenario(2)
    w = 0.004
    distance, yaw = [], []
    for seed in (6, 7, 8):
        obs = gs.simulate(sc, gs.moving_paths(2, 150.0, seed=seed), seed=seed, wheel_noise=w)
        n = sc.noise
        wrong = dataclasses.replace(n, **{f: getattr(n, f) * 3.0 for f in ODOMETRY_COMPONENTS})
        est = smooth_graph(dataclasses.replace(obs, scenario=dataclasses.replace(sc, noise=wrong)),
                           covariances=False)
        for name in obs.robots:
            one = dataclasses.replace(obs, ground_truth={name: obs.ground_truth[name]})
            true_d2, true_y2 = _true_variances(one, w)
            fitted = dataclasses.replace(wrong, **est.info["odometry_noise"][name])
            d2, y2 = _model_variances(obs, fitted, name)
            distance.append(d2 / true_d2)
            yaw.append(y2 / true_y2)
    assert 0.7 < np.median(distance) < 1.6, distance
    assert all(0.5 < d < 3.5 for d in distance), distance
    assert all(0.4 < y < 1.7 for y in yaw), yaw


def test_legs_span_the_minimum_travel_where_the_log_allows_it() -> None:
    # 150 s of motion: every leg travels at least MIN_LEG_TRAVEL_M; 20 s: consecutive frames.
    sc = gs.scenario(2)
    for seconds, long_legs in ((150.0, True), (20.0, False)):
        obs = gs.simulate(sc, gs.moving_paths(2, seconds, seed=6), seed=6, wheel_noise=0.004)
        problem = build_problem(obs)
        r = problem.robots["robot1"]
        legs = odometry_legs(problem, r)
        raw = problem.odometry(r)[0]
        travel = np.concatenate([[0.0], np.cumsum(np.hypot(raw[:, 0], raw[:, 1])
                                                  + MOVED_M_PER_RAD * np.abs(raw[:, 2]))])
        spans = travel[legs.end] - travel[legs.start]
        assert len(spans) == LEG_SAMPLE if long_legs else len(spans) > MIN_FACTORS
        assert (spans.min() >= MIN_LEG_TRAVEL_M) == long_legs, spans.min()
        assert 1.0 <= legs.overlap < 1.2, legs.overlap


def test_estimated_odometry_noise_improves_the_estimate() -> None:
    # On logs whose [noise] is off by 3x either way, estimating it gives a better estimate over
    # the logs (not on every 40 s realization: within 1.5x of not estimating on each).
    sc = gs.scenario(2)
    errors = []
    for seed, claimed in [(7, 3.0), (8, 1 / 3), (9, 3.0), (10, 1 / 3), (11, 3.0), (12, 1 / 3)]:
        obs = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=seed), seed=seed, wheel_noise=0.004)
        n = sc.noise
        wrong = dataclasses.replace(n, **{f: getattr(n, f) * claimed
                                          for f in ODOMETRY_COMPONENTS})
        pair = []
        for rounds in (0, 2):
            s2 = with_settings(dataclasses.replace(sc, noise=wrong),
                               graph={"odometry_noise_rounds": rounds})
            est = smooth_graph(dataclasses.replace(obs, scenario=s2), covariances=False)
            pair.append(np.mean([pose_errors(r.trajectory, obs.ground_truth[k])
                                 .horizontal_m.mean() for k, r in est.robots.items()]))
        errors.append(pair)
    e = np.array(errors)
    assert e[:, 1].mean() < 0.8 * e[:, 0].mean(), e
    assert np.all(e[:, 1] < 1.5 * e[:, 0]), e


@pytest.mark.parametrize("contamination, width", [(0.001, 2.630), (0.01, 1.945), (0.05, 1.399),
                                                  (0.1, 1.140)])
def test_huber_width_is_huber_minimax_table(contamination: float, width: float) -> None:
    # Huber (1964), the minimax width of the epsilon-contaminated normal.
    assert huber_width(contamination) == pytest.approx(width, abs=0.005)


def test_huber_width_clips_to_its_range() -> None:
    lo, hi = KERNEL_WIDTH_RANGE
    assert huber_width(0.0) == hi
    assert huber_width(0.4) == lo
    widths = [huber_width(e) for e in np.linspace(1e-4, 0.2, 30)]
    assert np.all(np.diff(widths) <= 0.0)


@pytest.mark.parametrize("share", [0.0, 0.02, 0.1])
def test_led_contamination_counts_the_gross_errors(share: float) -> None:
    rng = np.random.default_rng(1)
    n, scale = 5000, 1.7
    d = scale * np.sqrt(chi2.rvs(2, size=n, random_state=rng))
    bad = rng.random(n) < share
    d[bad] = scale * rng.uniform(10.0, 50.0, bad.sum())  # wrong IDs: metres off
    assert led_contamination(d) == pytest.approx(bad.mean(), abs=0.006)
    assert led_contamination(d[:MIN_FACTORS - 1]) is None


def test_the_batch_narrows_the_kernel_of_the_robot_with_wrong_ids() -> None:
    sc = gs.scenario(2)
    paths = gs.moving_paths(2, 60.0, seed=2)
    clean = gs.simulate(sc, paths, seed=2)
    dirty = gs.simulate(sc, paths, seed=2, wrong_id_fraction=0.08)
    k_clean = smooth_graph(clean, covariances=False).info["robust_k"]
    k_dirty = smooth_graph(dirty, covariances=False).info["robust_k"]
    hi = KERNEL_WIDTH_RANGE[1]
    for name in k_clean:
        # 8 % gross errors call for about 1.2 sigmas; clean data for a wide kernel.
        assert k_dirty[name] < 1.5 < k_clean[name] <= hi
