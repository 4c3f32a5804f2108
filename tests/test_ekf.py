"""The EKF baseline (vo_mrcl.ekf): exactness, Jacobians vs numerical derivatives, gating, status."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vo_mrcl import factors
from vo_mrcl import observation_sim as gs
from vo_mrcl.ekf import (
    CALIB_WALK_PER_SQRT_M,
    measurement,
    propagate_jacobians,
    propagate_run,
    propagate_state,
    run_ekf,
    solve_ekf,
    world_jacobian,
)
from vo_mrcl.geometry import se2_between, se2_compose, wrap_angle
from vo_mrcl.metrics import pose_errors


@pytest.fixture(scope="module")
def noiseless():
    sc = gs.scenario(2)
    return gs.simulate(sc, gs.moving_paths(2, 40.0, seed=1), seed=1, pixel_noise=0.0)


def _errors(est, obs):
    return {n: pose_errors(r.trajectory, obs.ground_truth[n]) for n, r in est.robots.items()}


def test_noiseless_data_is_tracked_exactly(noiseless):
    est = solve_ekf(noiseless)
    assert est.method == "ekf"
    for name, e in _errors(est, noiseless).items():
        res = est.robots[name]
        assert res.status == "ok"
        assert res.rejected_observations == 0
        # Only the odometry's interpolation between samples is left (sub-millimetre).
        assert e.horizontal_m.max() < 2e-3, name
        assert np.abs(e.yaw_rad).max() < 2e-3, name
        assert len(e.horizontal_m) > 0.9 * len(res.trajectory)
        C = res.trajectory.covariances
        assert C is not None and np.all(np.linalg.eigvalsh(C) > 0)


def test_output_is_causal(noiseless):
    """The pose at time t does not change when everything after t is removed."""
    full = solve_ekf(noiseless)
    cut = noiseless.start_ns + 20_000_000_000
    robots = {}
    for name, ro in noiseless.robots.items():
        keep = ro.odometry.stamps_ns <= cut + 1_000_000_000
        odo = dataclasses.replace(ro.odometry, stamps_ns=ro.odometry.stamps_ns[keep],
                                  poses=ro.odometry.poses[keep])
        robots[name] = dataclasses.replace(
            ro, odometry=odo, leds=[o for o in ro.leds if o.stamp_ns <= cut],
            frame_stamps_ns=ro.frame_stamps_ns[ro.frame_stamps_ns <= cut])
    part = solve_ekf(dataclasses.replace(noiseless, robots=robots))
    for name in robots:
        a, b = full.robots[name].trajectory, part.robots[name].trajectory
        t = np.intersect1d(a.stamps_ns[a.stamps_ns <= cut - 200_000_000], b.stamps_ns)
        assert len(t) > 100
        pa = a.poses[np.searchsorted(a.stamps_ns, t)]
        pb = b.poses[np.searchsorted(b.stamps_ns, t)]
        np.testing.assert_allclose(pa, pb, atol=1e-9)


def _numerical(f, pose, eps=1e-7):
    J = np.zeros((len(f(pose)), 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        J[:, k] = (f(pose + d) - f(pose - d)) / (2 * eps)
    return J


@pytest.mark.parametrize("kind", [0, 1])
def test_measurement_jacobian_matches_numerical(kind):
    cam = gs.scenario(1).robot("robot1").camera
    led = np.array([3.0, 0.8, 2.7])
    pose = np.array([2.7, 1.1, 0.6])
    if kind == 0:
        z = factors.project_led(pose, cam, led).value + np.array([3.0, -2.0])
    else:
        z = np.array([0.05, -0.1])
    y, H = measurement(pose, cam, kind, led, z)

    def h(p):
        if kind == 0:
            return factors.project_led(p, cam, led).value
        pc = factors.led_in_camera(p, cam.T_base_camera, led).value
        return pc[:2] / pc[2]

    np.testing.assert_allclose(y, z - h(pose), atol=1e-12)
    # Additive world-frame perturbation of (x, y, yaw): what the filter's state error is.
    np.testing.assert_allclose(H, _numerical(h, pose), rtol=1e-5, atol=1e-6 * np.abs(H).max())


def test_world_jacobian_is_the_body_jacobian_rotated():
    H_body = np.array([[1.0, 2.0, 3.0]])
    yaw = 0.7
    # A world step along the robot's heading is a pure body-x step.
    step_world = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    np.testing.assert_allclose(world_jacobian(H_body, yaw) @ step_world, [1.0], atol=1e-12)


def test_calibrated_propagation_jacobian_matches_numerical():
    state = np.array([1.0, -2.0, 2.5, 0.02, 0.03, -0.1])
    inc = np.array([0.03, 0.002, -0.04])
    new, F = propagate_state(state, inc)
    d = np.hypot(inc[0], inc[1])
    u = np.array([1.02 * inc[0], 1.02 * inc[1], 1.03 * inc[2] - 0.1 * d])
    np.testing.assert_allclose(new[:3], se2_compose(state[:3], u), atol=1e-12)
    np.testing.assert_allclose(new[3:], state[3:])
    eps = 1e-7
    J = np.zeros((6, 6))
    for k in range(6):
        dv = np.zeros(6)
        dv[k] = eps
        hi, lo = propagate_state(state + dv, inc)[0], propagate_state(state - dv, inc)[0]
        J[:, k] = (hi - lo) / (2 * eps)
    np.testing.assert_allclose(F, J, atol=1e-7)


def test_a_run_is_its_steps():
    # propagate_run against propagate_state one step at a time: the states, Phi = F_K ... F_1
    # and P_j = F_j P F_j' + Q_j, Q_j the body noise R(heading) diag(q^2) R' and the
    # calibration's random walk over the step's distance.
    rng = np.random.default_rng(3)
    inc = rng.normal(size=(7, 3)) * [0.03, 0.005, 0.1]
    q = np.abs(rng.normal(size=(7, 3))) * 1e-3
    state = np.array([1.0, -2.0, 3.0, 0.02, -0.01, 0.05])
    A = rng.normal(size=(6, 6))
    P = A @ A.T * 1e-3
    states, covs, Phi = propagate_run(state, inc, q, P)
    x, want_Phi = state, np.eye(6)
    for j in range(len(inc)):
        c, s = np.cos(x[2]), np.sin(x[2])
        x, F = propagate_state(x, inc[j])
        R = np.array([[c, -s], [s, c]])
        Q = np.zeros((6, 6))
        Q[:2, :2] = R @ np.diag(q[j, :2] ** 2) @ R.T
        Q[2, 2] = q[j, 2] ** 2
        Q[3:, 3:] = np.diag(np.square(CALIB_WALK_PER_SQRT_M) * np.hypot(*inc[j, :2]))
        P = F @ P @ F.T + Q
        want_Phi = F @ want_Phi
        np.testing.assert_allclose(states[j], x, atol=1e-12)
        np.testing.assert_allclose(covs[j], P, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(Phi, want_Phi, atol=1e-12)


def test_propagation_jacobians_match_numerical():
    pose = np.array([1.0, -2.0, 2.5])
    inc = np.array([0.3, 0.05, -0.4])
    F, G = propagate_jacobians(pose, inc)

    def comp(p):
        out = se2_compose(p, inc)
        out[2] = wrap_angle(out[2] - pose[2] - inc[2]) + pose[2] + inc[2]
        return out

    def comp_inc(u):
        out = se2_compose(pose, u)
        out[2] = wrap_angle(out[2] - pose[2] - inc[2]) + pose[2] + inc[2]
        return out

    np.testing.assert_allclose(F, _numerical(comp, pose), atol=1e-7)
    np.testing.assert_allclose(G, _numerical(comp_inc, inc), atol=1e-7)


def test_gross_outlier_is_gated(noiseless):
    robot = noiseless.robots["robot2"]
    leds = list(robot.leds)
    j = len(leds) // 2
    leds[j] = dataclasses.replace(leds[j], u=leds[j].u + 150.0, v=leds[j].v - 120.0)
    bad = dataclasses.replace(noiseless, robots={**noiseless.robots,
                                                 "robot2": dataclasses.replace(robot, leds=leds)})
    res = run_ekf(bad).estimates
    assert res.robots["robot2"].rejected_observations == 1
    assert res.robots["robot1"].rejected_observations == 0
    for e in _errors(res, bad).values():
        assert e.horizontal_m.max() < 2e-3


def test_wrong_ids_are_rejected():
    sc = gs.scenario(2)
    paths = gs.moving_paths(2, 40.0, seed=3)
    clean = gs.simulate(sc, paths, seed=3)
    dirty = gs.simulate(sc, paths, seed=3, wrong_id_fraction=0.08)
    wrong = {n: sum(o.led_id != c.led_id for o, c in zip(r.leds, clean.robots[n].leds,
                                                         strict=True))
             for n, r in dirty.robots.items()}
    res = solve_ekf(dirty)
    for name, e in _errors(res, dirty).items():
        rej = res.robots[name].rejected_observations
        assert wrong[name] > 5
        assert 0.8 * wrong[name] <= rej <= wrong[name] + 3, (name, rej, wrong[name])
        assert e.horizontal_m.mean() < 0.01


def test_position_camera_measurements_and_odometry_calibration():
    """LEDs given as camera-frame points (no pixels), 1.5 % / -1 % wheel radius errors: the
    filter's calibration states keep it at the centimetre level while odometry drifts away."""
    sc = gs.scenario(2)
    paths = gs.moving_paths(2, 60.0, seed=2)
    obs = gs.simulate(sc, paths, seed=2, position_only=True,
                      wheel_errors=[(0.015, -0.01)] * 2)
    res = solve_ekf(obs)
    for name, e in _errors(res, obs).items():
        assert res.robots[name].status == "ok"
        assert e.horizontal_m.mean() < 0.03, name
        assert res.robots[name].rejected_observations < 5
    # Without LEDs the same odometry drifts by decimetres (what the filter corrects).
    _, P = paths[0]
    odo = obs.robots["robot1"].odometry
    dr = se2_compose(P[0], se2_between(odo.poses[0], odo.poses[-1]))
    assert np.hypot(*(dr[:2] - P[-1, :2])) > 0.1


def test_single_led_robot_is_unlocalized():
    """One robot near LED 3 sees only that LED: the yaw about it is unobservable."""
    sc = gs.scenario(1)
    obs = gs.simulate(sc, gs.moving_paths(1, 20.0, radius=0.3), pixel_noise=0.0)
    assert {o.led_id for o in obs.robots["robot1"].leds} == {3}
    res = solve_ekf(obs).robots["robot1"]
    assert res.status == "unlocalized"
    assert "one LED" in res.reason
    assert len(res.trajectory) == 0
    assert res.unsolved_times == res.observation_times > 0


def test_propagation_run_is_the_steps_one_by_one():
    from vo_mrcl.ekf import CALIB_WALK_PER_SQRT_M, propagate_run

    rng = np.random.default_rng(3)
    state = np.array([1.0, -2.0, 3.0, 0.02, 0.03, -0.1])
    inc = np.c_[rng.uniform(0.0, 0.05, 7), rng.normal(0, 0.003, 7), rng.normal(0, 0.05, 7)]
    q = rng.uniform(0.001, 0.01, (7, 3))
    A = rng.normal(size=(6, 6))
    P0 = A @ A.T * 1e-3
    states, covs, Phi = propagate_run(state, inc, q, P0)
    x, P, chain = state.copy(), P0.copy(), np.eye(6)
    for j in range(len(inc)):
        c, s = np.cos(x[2]), np.sin(x[2])
        G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        x, F = propagate_state(x, inc[j])
        P = F @ P @ F.T
        P[:3, :3] += G @ np.diag(q[j] ** 2) @ G.T
        P[3:, 3:] += np.diag(np.square(CALIB_WALK_PER_SQRT_M) * np.hypot(*inc[j, :2]))
        chain = F @ chain
        np.testing.assert_allclose(states[j], x, atol=1e-12)
        np.testing.assert_allclose(covs[j], P, atol=1e-15)
    np.testing.assert_allclose(Phi, chain, atol=1e-12)
