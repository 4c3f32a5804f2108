"""Statistical gating: chi-square quantiles, innovation statistics, Jacobians, ambiguity, and the
batch graph on drifting odometry with excursions (no robot lost, good data kept)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2
from shared import GRAPHS

from vo_mrcl import factors, gating
from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import smooth_graph
from vo_mrcl.factors import tilt_rotation
from vo_mrcl.geometry import se2_adjoint, se2_compose, se2_inverse
from vo_mrcl.graph import SPREAD_MAX, SPREAD_MIN_ROWS, build_problem, residual_spread
from vo_mrcl.logio import LogReader
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import collect
from vo_mrcl.scenario import load_scenario, parse_scenario
from vo_mrcl.simulate import excursion_windows, simulate
from vo_mrcl.streaming import run_online


@pytest.mark.parametrize("p", [0.9, 0.99, 0.999])
def test_chi2_threshold_matches_scipy(p: float) -> None:
    assert gating.chi2_threshold(p) == pytest.approx(chi2.ppf(p, 2), rel=1e-12)
    assert gating.chi2_threshold(p, 3) == pytest.approx(chi2.ppf(p, 3), rel=1e-12)
    with pytest.raises(ValueError, match="must be in"):
        gating.chi2_threshold(1.0)


def test_mahalanobis_by_hand() -> None:
    # Pose variance 0.04 in x only, H picks x: S = 0.04 + 0.01 = 0.05 on the first axis.
    H = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    P = np.diag([0.04, 0.0, 0.0])[None]
    R = np.eye(2)[None] * 0.01
    e = np.array([[0.1, 0.2]])
    assert gating.mahalanobis2(e, H, P, R)[0] == pytest.approx(0.01 / 0.05 + 0.04 / 0.01)


def _central_differences(f, poses: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Jacobian (M, m, 3) of f(poses) (M, m) wrt the body tangent of poses (x' = x Exp(d))."""
    cols = []
    for k in range(3):
        d = np.zeros((len(poses), 3))
        d[:, k] = eps
        cols.append((f(se2_compose(poses, d)) - f(se2_compose(poses, -d))) / (2 * eps))
    return np.stack(cols, -1)


def test_led_jacobians_match_numerical_derivatives_and_the_factor() -> None:
    # A tilted camera off the axis with distortion, pixel rows and normalized rows: the
    # gates' analytic Jacobians against central differences of the predictions, and the
    # pixel ones against the factor's (factors.project_led).
    obs = gs.simulate(gs.scenario(2), gs.moving_paths(2, 5.0, seed=1), seed=1)
    problem = build_problem(obs)
    r = problem.robots["robot1"]
    q = tilt_rotation(0.03, -0.02)
    cam = dataclasses.replace(problem.cameras["robot1"], distortion=(-0.08, 0.02, 1e-3, -2e-3),
                              translation_base_camera_m=(0.05, -0.03, 0.2))
    problem.cameras["robot1"] = dataclasses.replace(
        cam, quat_base_camera_xyzw=tuple(gtsam.Rot3(q @ cam.T_base_camera[:3, :3]).toQuaternion()
                                         .coeffs()))
    rows = np.arange(min(len(r.leds), 12))
    r.leds.kind[rows[::2]] = 1
    rng = np.random.default_rng(3)
    poses = r.odom[r.leds.node[rows]] + rng.normal(0.0, [0.2, 0.2, 0.5], (len(rows), 3))
    H = problem.led_jacobians(r, poses, rows)
    num = _central_differences(lambda p: problem.led_predictions(r, p, rows), poses)
    assert np.allclose(H, num, rtol=1e-5, atol=1e-6)
    for k in np.flatnonzero(r.leds.kind[rows] == 0):
        ref = factors.project_led(poses[k], problem.cameras["robot1"], r.leds.led_world[k])
        assert np.allclose(H[k], ref.H, rtol=1e-9, atol=1e-9)


def test_footprint_ambiguity_geometry() -> None:
    # Footprint predicted at (0, 0); another LED 1 m away along x.
    pose = np.zeros((1, 3))
    foot = np.zeros((1, 2))
    own = np.zeros((1, 2))
    leds = np.array([[0.0, 0.0], [1.0, 0.0]])
    tight = np.diag([0.01 ** 2, 0.01 ** 2, 1e-6])[None]
    wide = np.diag([1.0, 1.0, 1e-6])[None]
    thr = gating.chi2_threshold(0.999)
    assert not gating.footprint_ambiguous(pose, tight, foot, own, leds, thr)[0]
    assert gating.footprint_ambiguous(pose, wide, foot, own, leds, thr)[0]


def test_excursion_windows_follow_the_settings() -> None:
    sc = load_scenario(GRAPHS / "robust_two_robot.toml")
    w = excursion_windows(sc.simulation, 1200.0, np.random.default_rng(0))
    assert len(w) >= 5
    for a, b in w:
        assert 30.0 <= b - a <= 60.0
    gaps = [b0 - a1 for (_, a1), (b0, _) in itertools.pairwise(w)]
    assert all(60.0 <= g <= 180.0 for g in gaps)


@pytest.fixture(scope="module")
def drifting_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 minutes of graphs/robust_two_robot.toml: 1.5 % wheel radius error, 30 % dropouts and
    a 30-45 s excursion per robot every ~60 s."""
    sc = load_scenario(GRAPHS / "robust_two_robot.toml")
    sim = dataclasses.replace(sc.simulation, excursion_interval_s=60.0,
                              excursion_s=(30.0, 45.0))
    path = tmp_path_factory.mktemp("robust") / "drift.mcap"
    simulate(dataclasses.replace(sc, simulation=sim), path, protocol="moving",
             duration_s=240.0, seed=4, detections_only=True)
    return path


def test_batch_keeps_every_robot_through_excursions(drifting_log: Path) -> None:
    reader = LogReader(drifting_log)
    obs = collect(reader, parse_scenario(reader.scenario_text(), str(drifting_log)))
    est = smooth_graph(obs, covariances=False)
    n_led = {n: len(r.leds) for n, r in obs.robots.items()}
    for name, res in est.robots.items():
        assert res.status == "ok"
        e = pose_errors(res.trajectory, obs.ground_truth[name]).horizontal_m
        assert e.max() < 0.15 and e.mean() < 0.03, (name, e.mean(), e.max())
        # No wrong IDs in this log: the gates keep (nearly) all of it.
        assert res.rejected_observations <= 0.02 * n_led[name]
    gate = est.info["seed_gate"]
    assert gate["accepted"] + gate["accepted_by_id"] + gate["rejected"] == sum(n_led.values())
    assert math.isfinite(est.info["total_s"])


def test_contradicting_ids_are_never_a_wrong_ok(paper_log: Path) -> None:
    # Every LED robot2 reports claims LED 1 (2 m from the one it sees), with LED 1's position:
    # robot2's observations agree with each other but contradict T21 and robot1's LED. Whatever
    # the gates side with, no robot may be reported ok far from the truth.
    path = paper_log
    reader = LogReader(path)
    obs = collect(reader, parse_scenario(reader.scenario_text(), str(path)))
    led1 = tuple(obs.scenario.leds[1].position_world_m)
    robot2 = obs.robots["robot2"]
    bad = dataclasses.replace(robot2, leds=[dataclasses.replace(o, led_id=1,
                                                                position_world_m=led1)
                                            for o in robot2.leds])
    obs = dataclasses.replace(obs, robots={**obs.robots, "robot2": bad})
    est = smooth_graph(obs, covariances=False)
    for name, res in est.robots.items():
        if res.status == "ok":
            e = pose_errors(res.trajectory, obs.ground_truth[name]).horizontal_m
            assert e.mean() < 0.1, (name, e.mean())
        else:
            assert "rejected" in res.reason or "underdetermined" in res.reason, res.reason
    assert est.robots["robot2"].status == "unlocalized"


def test_online_covariance_is_carried_by_gtsams_adjoint() -> None:
    # x_i = x_{i-1} z: a body error d of x_{i-1} is Ad(z^-1) d at x_i (what online propagates).
    rng = np.random.default_rng(1)
    zs = rng.normal(size=(20, 3))
    batch = se2_adjoint(zs)  # vectorized over the poses
    for z, Ad in zip(zs, batch, strict=True):
        assert np.allclose(Ad, gtsam.Pose2(*z).AdjointMap())
        A = se2_adjoint(se2_inverse(z))
        assert np.allclose(A, gtsam.Pose2(*z).inverse().AdjointMap())
        d = 1e-6 * rng.normal(size=3)
        moved = gtsam.Pose2(*z).inverse().compose(gtsam.Pose2.Expmap(d)).compose(gtsam.Pose2(*z))
        assert np.allclose(gtsam.Pose2.Logmap(moved), A @ d, atol=1e-12)


def test_online_keeps_every_robot_through_excursions(drifting_log: Path) -> None:
    # The footprint-distance gate lost robot1 here for good (1.4 m mean, 523 rejected).
    reader = LogReader(drifting_log)
    obs = collect(reader, parse_scenario(reader.scenario_text(), str(drifting_log)))
    res = run_online(obs, fixed_lag_s=3.0, covariances=False)
    for name, r in res.smoothed.robots.items():
        e = pose_errors(r.trajectory, obs.ground_truth[name]).horizontal_m
        assert e.mean() < 0.15 and e.max() < 0.5, (name, e.mean(), e.max())
        # A filter that had to re-localize a robot says so (its covariance was too confident).
        assert r.status == "ok" or "re-localized" in r.reason, r.reason
        assert r.rejected_observations <= 0.05 * len(obs.robots[name].leds)
    gate = res.smoothed.info["gate"]
    assert gate["accepted"] + gate["accepted_by_id"] + gate["rejected"] == \
        sum(len(r.leds) for r in obs.robots.values())


def test_residual_spread_is_the_scale_of_wider_residuals() -> None:
    rng = np.random.default_rng(4)
    for s in (0.5, 1.0, 2.0, 2.8, 3.5, 10.0):
        res = s * np.sqrt(chi2.rvs(2, size=4000, random_state=rng))
        assert residual_spread(res) == pytest.approx(min(max(1.0, s), SPREAD_MAX), rel=0.05)
    assert residual_spread(np.full(SPREAD_MIN_ROWS - 1, 9.0)) == 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_odometry_noisier_than_claimed_keeps_the_good_observations(seed: int) -> None:
    # Wheels 20x noisier than the scenario's [noise] says, no gross errors: the estimate between
    # LEDs is worse than the model claims, and a gate in model sigmas threw away what it could
    # not follow (the 60 s 4-robot large room: 10 % of them, 10.2 against 6.3 mm).
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 60.0, seed=seed), seed=seed, wheel_noise=0.01,
                      dropout_fraction=0.3)
    est = smooth_graph(obs, covariances=False)
    total = sum(len(r.leds) for r in obs.robots.values())
    rejected = sum(res.rejected_observations for res in est.robots.values())
    assert rejected <= 0.01 * total
