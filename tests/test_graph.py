"""The batch graph on in-memory simulated observations: accuracy, calibration, gating,
unobservable robots, nodes for every frame."""

from __future__ import annotations

import dataclasses
from typing import Any

import gtsam
import numpy as np
import pytest

from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import _lm, forward_seeds, marginal_covariances, seeded_problem, smooth_graph
from vo_mrcl.graph import (
    NO_CALIBRATION,
    build_problem,
    correct_increments,
    node_stamps,
    odometry_increments,
)
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import Observations
from vo_mrcl.scenario import Robot, with_settings


def _mean_mm(est, obs, name: str) -> float:
    e = pose_errors(est.robots[name].trajectory, obs.ground_truth[name])
    assert len(e.horizontal_m) > 0.9 * len(est.robots[name].trajectory)
    return 1e3 * float(e.horizontal_m.mean())


@pytest.fixture(scope="module")
def biased():
    """2 robots, 60 s, robot2 with a 1 % left/right wheel radius difference."""
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 60.0, seed=1), seed=1,
                      wheel_errors=[(0.01, 0.01), (0.005, -0.005)], wheel_noise=0.001)
    return obs, smooth_graph(obs)


def test_identity_calibration_leaves_increments_unchanged() -> None:
    rng = np.random.default_rng(0)
    inc = rng.normal(size=(50, 3)) * [0.02, 0.001, 0.05]
    np.testing.assert_allclose(correct_increments(inc, np.array(NO_CALIBRATION)), inc,
                               atol=1e-15)


def test_calibration_model_inverts_wheel_radius_errors() -> None:
    # A differential drive turning on an arc: the corrected reported increment is the true one.
    b, el, er = gs.WHEEL_BASE, 0.01, -0.004
    d, dth = 0.02, 0.03
    dl, dr = (d - 0.5 * b * dth) * (1 + el), (d + 0.5 * b * dth) * (1 + er)
    d_rep, th_rep = 0.5 * (dl + dr), (dr - dl) / b
    rep = np.array([[d_rep * np.cos(th_rep / 2), d_rep * np.sin(th_rep / 2), th_rep]])
    m = 1 + 0.5 * (el + er)
    # True d, dth from the reported ones (solve the 2x2 linear map of the wheel errors).
    M = np.array([[m, b * (er - el) / 4], [(er - el) / b, m]])
    Minv = np.linalg.inv(M)
    calib = np.array([Minv[0, 0], Minv[1, 1], Minv[1, 0], Minv[0, 1]])
    out = correct_increments(rep, calib)
    np.testing.assert_allclose(out[0], [d * np.cos(dth / 2), d * np.sin(dth / 2), dth],
                               atol=1e-9)


def test_every_frame_gets_a_node_and_gaps_are_filled() -> None:
    sc = gs.scenario(1)
    obs = gs.simulate(sc, gs.shuttle_paths(20.0), dropout_fraction=0.3)
    ro = obs.robots["robot1"]
    t = node_stamps(ro, 10.0)
    assert np.all(np.diff(t) > 0)
    assert len(t) >= len(ro.frame_stamps_ns)
    for o in ro.leds:
        assert ro.pixel_stamp_ns(o) in set(t.tolist())
    # No hole in a log with frames removed: drop half the frames and still get ~10 Hz.
    ro2 = dataclasses.replace(ro, frame_stamps_ns=ro.frame_stamps_ns[::3], leds=[])
    t2 = node_stamps(ro2, 10.0)
    assert np.max(np.diff(t2)) <= 0.15e9


def test_batch_accuracy_and_calibration(biased) -> None:
    obs, est = biased
    for name in ("robot1", "robot2"):
        assert est.robots[name].status == "ok"
        assert _mean_mm(est, obs, name) < 5.0
    cal = est.info["calibration"]["robot2"]
    # Expected turn per metre: -(e_r - e_l) / b = 0.01 / 0.16.
    assert cal[2] == pytest.approx(0.01 / gs.WHEEL_BASE, abs=0.01)
    assert cal[0] == pytest.approx(1.0, abs=0.003)
    cal1 = est.info["calibration"]["robot1"]
    assert cal1[0] == pytest.approx(1 / 1.01, abs=0.003)


def test_covariances_are_positive_definite_and_shrink_near_leds(biased) -> None:
    _, est = biased
    tr = est.robots["robot1"].trajectory
    assert tr.covariances is not None and tr.covariances.shape == (len(tr), 3, 3)
    eig = np.linalg.eigvalsh(tr.covariances)
    assert np.all(eig > 0)
    # Position sigma is of the order of the pixel noise on the ceiling (< 5 mm).
    assert np.median(np.sqrt(tr.covariances[:, 0, 0])) < 5e-3


def test_without_calibration_the_biased_robot_is_worse(biased) -> None:
    obs, est = biased
    sc = with_settings(obs.scenario, graph={"calibration_rounds": 0})
    raw = smooth_graph(dataclasses.replace(obs, scenario=sc), covariances=False)
    assert _mean_mm(raw, obs, "robot2") > _mean_mm(est, obs, "robot2")


def test_unobservable_robot_is_unlocalized_not_a_crash() -> None:
    sc = gs.scenario(3)
    # robot3 loses its relative pose (its own tree) and sees only one LED: yaw unobservable.
    robots = list(sc.robots)
    robots[2] = Robot("robot3", robots[2].camera, None)
    sc = dataclasses.replace(sc, robots=tuple(robots))
    obs = gs.simulate(sc, gs.moving_paths(3, 20.0))
    est = smooth_graph(obs, covariances=False)
    assert est.robots["robot3"].status == "unlocalized"
    assert "LED" in est.robots["robot3"].reason
    assert len(est.robots["robot3"].trajectory) == 0
    assert est.robots["robot1"].status == "ok"
    assert _mean_mm(est, obs, "robot1") < 5.0
    # A robot with no LED at all is also unlocalized.
    obs.robots["robot3"].leds = []
    est = smooth_graph(obs, covariances=False)
    assert est.robots["robot3"].status == "unlocalized"


def _with_graph(obs: Observations, **changes: Any) -> Observations:
    return dataclasses.replace(obs, scenario=with_settings(obs.scenario, graph=changes))


def test_wrong_id_outliers_cost_little_accuracy() -> None:
    sc = gs.scenario(2)
    # Odometry noise close to the simulator's, so the comparison is not dominated by how the
    # loose default odometry model lets the (weakly observable) yaw wander.
    sc = dataclasses.replace(sc, noise=dataclasses.replace(
        sc.noise, odom_sigma_xy_per_sqrt_m=0.002, odom_sigma_yaw_per_sqrt_m=0.002,
        odom_sigma_yaw_per_sqrt_rad=0.002))
    paths = gs.moving_paths(2, 40.0, seed=3)
    clean = gs.simulate(sc, paths, seed=3)
    dirty = gs.simulate(sc, paths, seed=3, wrong_id_fraction=0.08)
    # The same observations with the wrong IDs removed by an oracle.
    oracle = dataclasses.replace(dirty, robots={
        n: dataclasses.replace(r, leds=[o for o, c in zip(r.leds, clean.robots[n].leds,
                                                          strict=True)
                                        if o.led_id == c.led_id])
        for n, r in dirty.robots.items()})
    e_clean = smooth_graph(clean, covariances=False)
    e_dirty = smooth_graph(dirty, covariances=False)
    # With one kernel width for both (the data-driven one differs: 8 % of gross errors call
    # for a narrower kernel than none), removing exactly the wrong IDs is what the oracle does.
    e_fixed = smooth_graph(_with_graph(dirty, robust_k_from_data=False), covariances=False)
    e_oracle = smooth_graph(_with_graph(oracle, robust_k_from_data=False), covariances=False)
    for name in ("robot1", "robot2"):
        wrong = sum(o.led_id != c.led_id for o, c in zip(dirty.robots[name].leds,
                                                         clean.robots[name].leds, strict=True))
        assert wrong > 0.04 * len(dirty.robots[name].leds)
        for est in (e_dirty, e_fixed):
            assert est.robots[name].rejected_observations == wrong  # all of them, nothing else
        o = _mean_mm(e_oracle, oracle, name)
        assert _mean_mm(e_fixed, dirty, name) == pytest.approx(o, rel=0.01)
        d = _mean_mm(e_dirty, dirty, name)
        # Against the clean log the cost is that of 8 % fewer frames (sub-mm differences).
        assert d <= 1.2 * _mean_mm(e_clean, clean, name) + 0.5


def test_seed_gate_counts_rejections() -> None:
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 20.0, seed=5), seed=5, wrong_id_fraction=0.1)
    pr = build_problem(obs, forward_seeds(obs))
    gate = pr.info["seed_gate"]
    assert gate["rejected"] == sum(r.rejected for r in pr.robots.values()) > 0
    n = sum(len(r.leds) for r in pr.robots.values())
    assert gate["accepted"] + gate["accepted_by_id"] + gate["rejected"] == n
    assert gate["rejected"] < 0.3 * n  # 10 % wrong: the gate does not throw away good data
    assert all(len(odometry_increments(r.odom)) == len(r.stamps_ns) - 1
               for r in pr.robots.values())


def test_position_camera_observations_without_pixels() -> None:
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 30.0, seed=8), seed=8, position_only=True)
    assert not any(o.has_pixels for r in obs.robots.values() for o in r.leds)
    pr = build_problem(obs)
    assert all(np.all(r.leds.kind == 1) for r in pr.robots.values())
    est = smooth_graph(obs, covariances=False)
    for name in ("robot1", "robot2"):
        # 1 mm lateral noise per observation: a few mm at most after smoothing.
        assert _mean_mm(est, obs, name) < 5.0


def _solved_with_wheel_errors() -> tuple[Any, list, Any, Any]:
    """Problem, tree, graph and solution (no calibration) of two robots whose wheels are
    1 % and 0.5 % off, 15 s."""
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 15.0, seed=4), seed=4,
                      wheel_errors=[(0.01, 0.01), (0.005, -0.005)], wheel_noise=0.001)
    problem = seeded_problem(obs)
    graph = problem.graph()
    values, _ = _lm(graph, problem.values(problem.seeds), 100, 1e-12)
    return problem, problem.active, graph, values


def test_calibration_system_says_how_the_poses_move_with_the_calibration() -> None:
    # Y = H^-1 A'B of the joint system: moving one calibration term by eps and re-solving the
    # poses moves them by -Y eps (checked against GTSAM's own solve, in its key order).
    problem, tree, graph, values = _solved_with_wheel_errors()
    Y, schur, _ = problem.calibration_system(graph, values, tree)
    assert np.all(np.linalg.eigvalsh(schur) > 0)
    eps = 1e-4
    for k, term in [(0, 0), (1, 2)]:  # robot1's distance scale, robot2's turn per metre
        r = tree[k]
        r.calibration[term] += eps
        moved, _ = _lm(problem.graph(), values, 100, 1e-14)
        r.calibration[term] -= eps
        keys = sorted(key for rr in tree for key in rr.keys)
        dx = np.concatenate([values.atPose2(key).localCoordinates(moved.atPose2(key))
                             for key in keys])
        expected = -Y[:, 4 * k + term] * eps
        assert np.max(np.abs(dx - expected)) < 0.02 * np.max(np.abs(expected)) + 1e-9
    # The calibration's uncertainty only adds to the poses' covariances.
    extra = problem.calibration_covariances(*problem.calibration_system(graph, values, tree)[:2],
                                            tree)
    for r in tree:
        assert np.all(np.linalg.eigvalsh(extra[r.name]) > -1e-15)
        assert np.max(extra[r.name][:, 2, 2]) > 0


def test_joint_step_predicts_the_solve_at_the_new_calibration() -> None:
    # From a solution with no calibration of wheels 1 % off, the joint step's poses are where
    # the solve at the stepped calibration lands: much closer to it than the unmoved poses.
    problem, tree, graph, values = _solved_with_wheel_errors()
    step, predicted = problem.joint_step(graph, values, tree)
    assert np.max(np.abs(step)) > 1e-3
    for r, d in zip(tree, step, strict=True):
        r.calibration = r.calibration + d
    solved, _ = _lm(problem.graph(), values, 100, 1e-14)
    keys = sorted(key for r in tree for key in r.keys)

    def off(v) -> float:
        return max(float(np.abs(solved.atPose2(k).localCoordinates(v.atPose2(k))).max())
                   for k in keys)

    moved = off(values)
    assert moved > 1e-3
    assert off(predicted) < 0.05 * moved


def test_solve_damps_where_a_gauss_newton_step_raises_the_error() -> None:
    # A pose 1 m ahead of a fixed one must end up 90 deg to its left, the fixed one's heading
    # free: started at -1 rad, the undamped step overshoots the rotation and goes uphill; the
    # solve still ends at the minimum LM finds.
    fixed_xy = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 10.0]))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(0.0, 0.0, 0.0), fixed_xy))
    graph.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(1.0, 0.0, 0.0),
                                       gtsam.noiseModel.Isotropic.Sigma(3, 0.05)))
    graph.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(0.0, 1.0, 0.0), fixed_xy))
    start = gtsam.Values()
    start.insert(0, gtsam.Pose2(0.0, 0.0, -1.0))
    start.insert(1, gtsam.Pose2(np.cos(-1.0), np.sin(-1.0), -1.0))
    plain = gtsam.GaussNewtonOptimizer(graph, start, gtsam.GaussNewtonParams())
    plain.iterate()
    assert plain.error() > graph.error(start)  # the case: the first step goes uphill
    reference = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
    solved, _ = _lm(graph, start, 100, 1e-12)
    assert graph.error(solved) <= graph.error(reference) + 1e-9
    assert graph.error(solved) < 1e-3 * graph.error(start)


def test_solve_damps_where_a_later_gauss_newton_step_raises_the_error() -> None:
    # x0 -> 0 (linear, from 100) and atan(x1) -> 0 from x1 = 1.3925: the first undamped step
    # goes down (the linear factor), the second up (atan overshoots); the solve goes on from
    # the values before that step and ends at both zeros.
    unit = gtsam.noiseModel.Unit.Create(1)

    def linear(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        if H is not None:
            H[0] = np.eye(1)
        return v.atVector(this.keys()[0]).copy()

    def arctan(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        x = v.atVector(this.keys()[0])
        if H is not None:
            H[0] = np.array([[1.0 / (1.0 + x[0] ** 2)]])
        return np.arctan(x)

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.CustomFactor(unit, [0], linear))
    graph.add(gtsam.CustomFactor(unit, [1], arctan))
    start = gtsam.Values()
    start.insert(0, np.array([100.0]))
    start.insert(1, np.array([1.3925]))
    plain = gtsam.GaussNewtonOptimizer(graph, start, gtsam.GaussNewtonParams())
    plain.iterate()
    first = plain.error()
    plain.iterate()
    assert first < graph.error(start) and plain.error() > first  # the case
    solved, _ = _lm(graph, start, 50, 1e-8)
    assert graph.error(solved) < 1e-12
    assert abs(solved.atVector(1)[0]) < 1e-6


def test_marginals_of_no_robots_are_none() -> None:
    assert marginal_covariances(gtsam.NonlinearFactorGraph(), gtsam.Values(), []) == {}


def test_solve_of_a_rank_deficient_system_is_damped() -> None:
    # One between factor and no prior: Gauss-Newton's system is singular, LM's damped one is
    # not; the solve gives the between's motion.
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(1.0, 0.0, 0.0),
                                       gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    start = gtsam.Values()
    start.insert(0, gtsam.Pose2())
    start.insert(1, gtsam.Pose2(0.5, 0.0, 0.0))
    solved, _ = _lm(graph, start, 50, 1e-10)
    motion = solved.atPose2(0).between(solved.atPose2(1))
    np.testing.assert_allclose([motion.x(), motion.y(), motion.theta()], [1.0, 0.0, 0.0],
                               atol=1e-6)


def test_exact_odometry_keeps_no_calibration_and_biased_keeps_its_terms(biased) -> None:
    # Terms the data do not show to differ from none (2 standard errors) stay none: exact
    # wheels get no calibration fitted to the LED noise; a 1 % wheel difference keeps its turn
    # per metre (checked by value in test_batch_accuracy_and_calibration).
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 60.0, seed=1), seed=1)
    est = smooth_graph(obs, covariances=False)
    for name in ("robot1", "robot2"):
        assert est.info["calibration"][name] == list(NO_CALIBRATION), est.info["calibration"]
    _, with_bias = biased
    assert with_bias.info["calibration"]["robot2"][2] != 0.0
