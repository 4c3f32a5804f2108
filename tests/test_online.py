"""Online (iSAM2) estimation: agreement with batch, filtered/smoothed outputs, latency records,
fixed-lag variant, unobservable robots."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from shared import GRAPHS

from vo_mrcl import observation_sim as gs
from vo_mrcl import online as online_module
from vo_mrcl.batch import smooth_graph
from vo_mrcl.geometry import se2_between
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import OdometryTrack
from vo_mrcl.online import MARGINALIZE_EVERY
from vo_mrcl.pipeline import read_observations
from vo_mrcl.scenario import Robot, load_scenario, with_settings
from vo_mrcl.simulate import simulate
from vo_mrcl.streaming import run_online, run_streaming


@pytest.fixture(scope="module")
def run():
    # The same graph in both: neither calibration nor noise estimated.
    sc = gs.scenario(2, graph={"calibration_rounds": 0, "odometry_noise_rounds": 0},
                     online={"calibration_period_s": 0.0})
    obs = gs.simulate(sc, gs.moving_paths(2, 30.0, seed=2), seed=2, wheel_noise=0.001)
    return obs, smooth_graph(obs, covariances=False), run_online(obs, fixed_lag_s=0.0)


def test_batch_and_online_agree_on_the_smoothed_trajectory(run) -> None:
    # The same nodes, and online one more: its first, at the robot's first odometry message.
    obs, batch, online = run
    for name in ("robot1", "robot2"):
        a = batch.robots[name].trajectory
        b = online.smoothed.robots[name].trajectory
        assert b.stamps_ns[0] == obs.robots[name].odometry.start_ns < a.stamps_ns[0]
        np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns[1:])
        d = np.hypot(*(a.poses[:, :2] - b.poses[1:, :2]).T)
        assert d.max() < 1e-3, f"{name}: max difference {d.max() * 1e3:.2f} mm"


def test_filtered_estimate_covers_every_node_and_is_causal(run) -> None:
    obs, batch, online = run
    assert online.filtered.method == "online-filtered" and online.smoothed.method == "online"
    for name in ("robot1", "robot2"):
        f = online.filtered.robots[name].trajectory
        assert len(f) == len(batch.robots[name].trajectory) + 1  # and its first node
        assert np.all(np.isfinite(f.poses))
        ef = pose_errors(f, obs.ground_truth[name]).horizontal_m.mean()
        es = pose_errors(online.smoothed.robots[name].trajectory,
                         obs.ground_truth[name]).horizontal_m.mean()
        assert ef < 0.02 and es < 0.02
    assert len(online.latencies_s) == online.smoothed.info["updates"]
    assert np.all(online.latencies_s > 0)
    assert np.all(np.diff(online.update_stamps_ns) >= 0)  # fed in time order


def test_smoothed_covariances(run) -> None:
    _, _, online = run
    C = online.smoothed.robots["robot1"].trajectory.covariances
    assert C is not None and np.all(np.linalg.eigvalsh(C) > 0)


def test_fixed_lag_variant_gives_every_pose() -> None:
    sc = gs.scenario(2, graph={"calibration_rounds": 0}, online={"calibration_period_s": 0.0})
    obs = gs.simulate(sc, gs.moving_paths(2, 20.0, seed=4), seed=4)
    res = run_online(obs, fixed_lag_s=3.0, covariances=False)
    for name in ("robot1", "robot2"):
        tr = res.smoothed.robots[name].trajectory
        assert np.all(np.isfinite(tr.poses))
        assert pose_errors(tr, obs.ground_truth[name]).horizontal_m.mean() < 0.02


def test_fixed_lag_smooths_the_gaps_and_is_never_worse_than_the_filter() -> None:
    # 12 s of every 30 s without LEDs and a random wheel error: the filter dead-reckons
    # through each gap; a lag longer than the gap corrects it once the LEDs are back, a short
    # lag less so. Per robot the smoothed estimate is never worse than the filter (to 1 %),
    # per log over both robots never worse than the short lag's, over all logs better than the
    # filter. The window stays bounded.
    sc = gs.scenario(2, graph={"calibration_rounds": 0}, online={"calibration_period_s": 0.0})
    total = {"long": 0.0, "filtered": 0.0}
    for seed in (1, 2, 3):
        obs = gs.simulate(sc, gs.moving_paths(2, 120.0, seed=seed), seed=seed,
                          wheel_noise=0.005, dropout_fraction=0.4, dropout_period_s=30.0)
        long = run_online(obs, fixed_lag_s=20.0, covariances=False)
        short = run_online(obs, fixed_lag_s=1.0, covariances=False)
        both = {"long": 0.0, "short": 0.0}
        for name in ("robot1", "robot2"):
            truth = obs.ground_truth[name]
            err = {k: pose_errors(t.robots[name].trajectory, truth).horizontal_m.mean()
                   for k, t in (("long", long.smoothed), ("short", short.smoothed),
                                ("filtered", long.filtered))}
            assert err["long"] <= 1.01 * err["filtered"], (seed, name, err)
            both["long"] += err["long"]
            both["short"] += err["short"]
            total["long"] += err["long"]
            total["filtered"] += err["filtered"]
        assert both["long"] <= both["short"], (seed, both)
        rate_hz = len(long.smoothed.robots["robot1"].trajectory) / 120.0
        bound = 2 * 20.0 * (1 + MARGINALIZE_EVERY) * rate_hz * 1.2  # full history: 2 * 120 s
        assert 0 < long.smoothed.info["window_poses_max"] <= bound
    assert total["long"] < 0.95 * total["filtered"], total


def test_fixed_lag_holds_a_blind_stretch_longer_than_the_lag_until_the_next_sighting(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The robustness scenario's drifting wheels; robot1 sees no LED from 40 s to 80 s, four
    # lags of 10 s. Its poses in that stretch wait in the window for its next sighting, which
    # corrects them as a smoother should; retired at the lag (MAX_HOLD_LAGS = 1) they keep
    # most of the filter's drift. The window stays within the hold's bound.
    sc = with_settings(load_scenario(GRAPHS / "robust_two_robot.toml"),
                       simulation={"excursion_interval_s": 0.0, "dropout_fraction": 0.0})
    path = tmp_path / "drift.mcap"
    simulate(sc, path, protocol="moving", duration_s=120.0, seed=1, detections_only=True)
    obs, _ = read_observations(path, sc)
    ro = obs.robots["robot1"]
    t0 = int(ro.odometry.stamps_ns[0])
    blind = (t0 + 40 * 10**9, t0 + 80 * 10**9)
    seen = [o for o in ro.leds if not blind[0] <= o.stamp_ns <= blind[1]]
    obs = dataclasses.replace(obs, robots={**obs.robots,
                                           "robot1": dataclasses.replace(ro, leds=seen)})
    err = {}
    for hold in (online_module.MAX_HOLD_LAGS, 1.0):
        monkeypatch.setattr(online_module, "MAX_HOLD_LAGS", hold)
        res = run_online(obs, fixed_lag_s=10.0, covariances=False)
        e = pose_errors(res.smoothed.robots["robot1"].trajectory, obs.ground_truth["robot1"])
        inside = (e.stamps_ns > blind[0]) & (e.stamps_ns < blind[1])
        err[hold] = float(e.horizontal_m[inside].mean())
        rate_hz = len(res.smoothed.robots["robot1"].trajectory) / 120.0
        bound = 2 * 10.0 * (hold + MARGINALIZE_EVERY) * rate_hz * 1.2
        assert res.smoothed.info["window_poses_max"] <= bound
    held, retired = err.values()
    assert held < 0.7 * retired, err


@pytest.mark.parametrize("n_robots, seed", [(2, 7), (3, 8)])
def test_the_batch_graph_is_never_worse_than_the_filter(n_robots: int, seed: int) -> None:
    # Drifting wheels (1 %) and LEDs missing 30 % of the time: the batch smoother sees the
    # whole log, the filter only the past.
    sc = gs.scenario(n_robots)
    obs = gs.simulate(sc, gs.moving_paths(n_robots, 90.0, seed=seed), seed=seed,
                      wheel_errors=[(0.01, -0.005)] * n_robots, wheel_noise=0.002,
                      dropout_fraction=0.3)
    batch = smooth_graph(obs, covariances=False)
    filtered = run_online(obs, covariances=False).filtered
    err = {k: np.mean(np.concatenate([
        pose_errors(e.robots[n].trajectory, obs.ground_truth[n]).horizontal_m
        for n in obs.robots])) for k, e in (("batch", batch), ("filtered", filtered))}
    assert err["batch"] <= err["filtered"], err


def test_online_unobservable_robot() -> None:
    sc = gs.scenario(3, graph={"calibration_rounds": 0})
    robots = list(sc.robots)
    robots[2] = Robot("robot3", robots[2].camera, None)
    sc = dataclasses.replace(sc, robots=tuple(robots))
    obs = gs.simulate(sc, gs.moving_paths(3, 10.0))
    res = run_online(obs, covariances=False)
    assert res.smoothed.robots["robot3"].status == "unlocalized"
    assert res.filtered.robots["robot3"].status == "unlocalized"
    assert res.smoothed.robots["robot1"].status == "ok"


def test_online_odometry_calibration_is_estimated_causally() -> None:
    sc = gs.scenario(2, graph={"calibration_rounds": 0}, online={"calibration_period_s": 10.0})
    obs = gs.simulate(sc, gs.moving_paths(2, 60.0, seed=6), seed=6,
                      wheel_errors=[(0.02, 0.02), (0.02, 0.02)])
    res = run_online(obs, covariances=False)
    assert res.smoothed.info["calibration_refits"] >= 4
    for name in ("robot1", "robot2"):
        s_d = res.smoothed.info["calibration"][name][0]
        assert s_d == pytest.approx(1 / 1.02, abs=0.004)
    off = dataclasses.replace(obs, scenario=with_settings(
        sc, online={"calibration_period_s": 0.0}))
    raw = run_online(off, covariances=False)
    err = {k: pose_errors(e.smoothed.robots["robot1"].trajectory,
                          obs.ground_truth["robot1"]).horizontal_m.mean()
           for k, e in (("cal", res), ("raw", raw))}
    assert err["cal"] < err["raw"]


def test_online_estimates_the_odometry_noise_it_was_not_told() -> None:
    # Wheels noisier than [noise] says: each wheel 0.4 % per sqrt(m), so the yaw random walk is
    # sqrt(2) 0.004 / 0.16 = 0.035 rad per sqrt(m) against the scenario's 0.01. The refits must
    # raise it (to the online ceiling of 10x the variance, 0.0316) and the estimate improve; with
    # the estimation off, [noise] stays as given. The streaming estimator refits the same way.
    online = {"calibration_period_s": 10.0}
    sc = gs.scenario(2, online=online)
    obs = gs.simulate(sc, gs.moving_paths(2, 120.0, seed=2), seed=2, wheel_noise=0.004,
                      dropout_fraction=0.3)
    fixed = dataclasses.replace(obs, scenario=with_settings(
        sc, online={**online, "estimate_odometry_noise": False}))
    runs = {"on": run_online(obs, covariances=False).smoothed,
            "off": run_online(fixed, covariances=False).smoothed,
            "streaming": run_streaming(obs)[0]}
    claimed = sc.noise.odom_sigma_yaw_per_sqrt_m
    for name in ("robot1", "robot2"):
        for run in ("on", "streaming"):
            yaw = runs[run].info["odometry_noise"][name]["odom_sigma_yaw_per_sqrt_m"]
            assert yaw > 2.0 * claimed, (run, name, yaw)
        assert runs["off"].info["odometry_noise"][name]["odom_sigma_yaw_per_sqrt_m"] == claimed
    err = {run: np.mean([pose_errors(e.robots[n].trajectory, obs.ground_truth[n]).horizontal_m
                         .mean() for n in ("robot1", "robot2")]) for run, e in runs.items()}
    assert err["on"] < 0.9 * err["off"]
    assert err["streaming"] < 0.9 * err["off"]


def test_online_waits_for_a_chained_robots_reference_to_start() -> None:
    # robot3 is referenced to robot2, whose log starts 0.5 s after robot3's: robot3's first
    # poses carry one LED each and no relative pose yet, so they must wait for robot2 (fed
    # alone they make the system indeterminate).
    sc = gs.scenario(3, graph={"calibration_rounds": 0}, online={"calibration_period_s": 0.0})
    r1, r2, r3 = sc.robots
    T12, T13 = r2.initial_relative_pose.T_ref_odom, r3.initial_relative_pose.T_ref_odom
    T23 = se2_between(T12, T13)
    rel = dataclasses.replace(r3.initial_relative_pose, reference="robot2",
                              translation_m=(float(T23[0]), float(T23[1]), 0.0),
                              quat_xyzw=(0.0, 0.0, float(np.sin(T23[2] / 2)),
                                         float(np.cos(T23[2] / 2))))
    sc = dataclasses.replace(sc, robots=(r1, r2, dataclasses.replace(r3,
                                                                     initial_relative_pose=rel)))
    obs = gs.simulate(sc, gs.moving_paths(3, 20.0, seed=5), seed=5)
    ro = obs.robots["robot2"]
    late = ro.odometry.start_ns + 500_000_000
    keep = ro.odometry.stamps_ns >= late
    obs.robots["robot2"] = dataclasses.replace(
        ro, odometry=OdometryTrack("robot2", ro.odometry.stamps_ns[keep],
                                   ro.odometry.poses[keep]),
        leds=[o for o in ro.leds if o.stamp_ns >= late],
        frame_stamps_ns=ro.frame_stamps_ns[ro.frame_stamps_ns >= late])
    assert obs.robots["robot3"].odometry.start_ns < late
    for lag in (0.0, 3.0):
        res = run_online(obs, fixed_lag_s=lag, covariances=False)
        for name in ("robot1", "robot2", "robot3"):
            r = res.smoothed.robots[name]
            assert r.status == "ok", (lag, name, r.reason)
            err = pose_errors(r.trajectory, obs.ground_truth[name]).horizontal_m
            assert err.mean() < 0.02, (lag, name, err.mean())


def test_marginal_prior_is_what_the_removed_factors_say_about_the_kept_pose() -> None:
    # A chain x0..x3 with a prior on x0: marginalizing x0 and x1 leaves, on x2, the marginal
    # of the factors that touched them (prior, x0-x1, x1-x2) alone, as GTSAM's Marginals of
    # that subgraph computes it; its mean is that subgraph's optimum.
    import gtsam

    from vo_mrcl.online import _marginal_priors

    model = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.02, 0.01]))
    gone = gtsam.NonlinearFactorGraph()
    gone.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(0.0, 0.0, 0.1), model))
    gone.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(1.0, 0.0, 0.3), model))
    gone.add(gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(1.0, 0.2, -0.2), model))
    values = gtsam.Values()
    for k, p in enumerate([(0.01, 0.0, 0.1), (1.0, 0.1, 0.42), (1.9, 0.7, 0.18)]):
        values.insert(k, gtsam.Pose2(*p))
    best = gtsam.LevenbergMarquardtOptimizer(gone, values).optimize()
    (prior,) = _marginal_priors(gone, best, {0, 1})  # at the estimate, as the engine does
    assert list(prior.keys()) == [2]
    expected_cov = gtsam.Marginals(gone, best).marginalCovariance(2)
    # The prior's information at its mean equals the subgraph's marginal information on x2.
    solo = gtsam.NonlinearFactorGraph()
    solo.add(prior)
    at = gtsam.Values()
    at.insert(2, best.atPose2(2))
    np.testing.assert_allclose(gtsam.Marginals(solo, at).marginalCovariance(2), expected_cov,
                               rtol=1e-6, atol=1e-12)
    mean = prior.prior()
    assert np.allclose([mean.x(), mean.y(), mean.theta()],
                       [best.atPose2(2).x(), best.atPose2(2).y(), best.atPose2(2).theta()],
                       atol=1e-6)
    # Away from the optimum the prior's mean is one Gauss-Newton step towards it.
    (near,) = _marginal_priors(gone, values, {0, 1})
    start = np.array([1.9, 0.7, 0.18])
    step_to = np.array([near.prior().x(), near.prior().y(), near.prior().theta()])
    optimum = np.array([best.atPose2(2).x(), best.atPose2(2).y(), best.atPose2(2).theta()])
    assert np.linalg.norm(step_to - optimum) < 0.1 * np.linalg.norm(start - optimum)
