"""Synthetic ground truth and estimates for the metrics/report/outputs tests (no estimator)."""

from __future__ import annotations

import numpy as np
from shared import PAPER_SCENARIO

from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
from vo_mrcl.geometry import interpolate_se2, wrap_angle
from vo_mrcl.scenario import Scenario, load_scenario

T0_NS = 1_700_000_000_000_000_000


def scenario() -> Scenario:
    return load_scenario(PAPER_SCENARIO)


def moving_truth(duration_s: float = 60.0, rate_hz: float = 100.0) -> dict[str, Trajectory]:
    """robot1 circles LED 3, robot2 drives an ellipse around LED 2 (world frame)."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    stamps = T0_NS + np.round(t * 1e9).astype(np.int64)
    w = 2 * np.pi / 30.0
    p1 = np.stack([0.3 + 0.6 * np.sin(w * t), 1.75 - 0.6 * np.cos(w * t),
                   wrap_angle(w * t)], 1)
    p2 = np.stack([3.0 + 0.9 * np.sin(w * t), 0.7 - 0.4 * np.cos(w * t),
                   np.arctan2(0.4 * np.sin(w * t), 0.9 * np.cos(w * t))], 1)
    return {"robot1": Trajectory("robot1", stamps, p1), "robot2": Trajectory("robot2", stamps, p2)}


def noisy_estimates(truth: dict[str, Trajectory], method: str, sigma_m: float, seed: int,
                    rate_hz: float = 10.0, gap_s: tuple[float, float] | None = (20.0, 26.0),
                    bias_m: float = 0.0) -> Estimates:
    """Estimates at ``rate_hz`` with Gaussian noise of ``sigma_m`` per axis and matching
    covariances; no estimate (and 'no LED') during ``gap_s`` after the start."""
    rng = np.random.default_rng(seed)
    robots = {}
    for name, tr in truth.items():
        step = round(1e9 / rate_hz)
        # offset from the truth's sample times, so scoring must interpolate the truth
        stamps = np.arange(tr.stamps_ns[0] + step // 2 + 3_141_593, tr.stamps_ns[-1], step,
                           dtype=np.int64)
        observation_times = len(stamps)
        no_led = np.zeros((0, 2), np.int64)
        if gap_s is not None:
            a, b = (T0_NS + round(g * 1e9) for g in gap_s)
            keep = (stamps < a) | (stamps > b)
            stamps = stamps[keep]
            no_led = np.array([[a, b]], np.int64)
        true = interpolate_se2(tr.stamps_ns, tr.poses, stamps)
        noise = rng.normal(0.0, sigma_m, (len(stamps), 2)) + bias_m
        poses = true.copy()
        poses[:, :2] += noise
        poses[:, 2] = wrap_angle(poses[:, 2] + rng.normal(0.0, 0.02, len(stamps)))
        cov = np.zeros((len(stamps), 3, 3))
        cov[:, 0, 0] = cov[:, 1, 1] = sigma_m**2
        cov[:, 2, 2] = 0.02**2
        traj = Trajectory(name, stamps, poses, cov)
        robots[name] = RobotResult(traj, observation_times=observation_times,
                                   unsolved_times=observation_times - len(stamps),
                                   rejected_observations=3, no_led_intervals_ns=no_led)
    return Estimates(method, robots, {"seconds": 1.5, "array": np.arange(3)})


def static_truth(points: np.ndarray, captures: int, rest_s: float = 3.0, move_s: float = 2.0,
                 rate_hz: float = 100.0, jitter_m: float = 0.0005, seed: int = 0,
                 robot: str = "robot1") -> Trajectory:
    """The static protocol: visit each point ``captures`` times (leaving and returning between
    visits), resting ``rest_s`` each time; straight moves of ``move_s`` in between."""
    rng = np.random.default_rng(seed)
    waypoints = []
    for p in points:
        for _ in range(captures):
            waypoints.append(p)
    pieces_t, pieces_p = [], []
    t = 0.0
    dt = 1.0 / rate_hz
    prev = None
    for wp in waypoints:
        if prev is not None:
            # go out 0.3 m and come back, so each capture is a separate rest span
            mid = 0.5 * (prev + wp) + np.array([0.0, 0.3])
            for a, b in ((prev, mid), (mid, wp)):
                s = np.arange(0.0, move_s / 2, dt)
                pieces_t.append(t + s)
                pieces_p.append(a + (b - a) * (s / (move_s / 2))[:, None])
                t += move_s / 2
        s = np.arange(0.0, rest_s, dt)
        pieces_t.append(t + s)
        pieces_p.append(np.repeat(wp[None], len(s), 0) + rng.normal(0, jitter_m, (len(s), 2)))
        t += rest_s
        prev = wp
    tt = np.concatenate(pieces_t)
    xy = np.concatenate(pieces_p)
    stamps = T0_NS + np.round(tt * 1e9).astype(np.int64)
    poses = np.column_stack([xy, np.zeros(len(xy))])
    return Trajectory(robot, stamps, poses)
