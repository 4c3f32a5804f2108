"""A small in-memory simulator of Observations for the tests and benchmarks (no log, no images).

Independent of :mod:`vo_mrcl.simulate`, so the estimators' tests do not share its code. Robots
drive waypoint paths (turn in place, drive straight, optional stop) near the LEDs they should
see; odometry integrates the true increments with per-wheel radius errors and random
wheel noise; LED pixels are exact projections (``Camera.project``) at the rolling-shutter row
time, plus Gaussian pixel noise. Returns :class:`vo_mrcl.observations.Observations`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vo_mrcl.errors import ScenarioError
from vo_mrcl.estimates import Trajectory
from vo_mrcl.geometry import float3, interpolate_se2, se2_between, se2_compose
from vo_mrcl.observations import Observations, OdometryTrack, RobotObservations
from vo_mrcl.records import LedObservation
from vo_mrcl.scenario import RelativePose, Robot, Scenario, parse_scenario, with_settings

DT = 0.005
POSITION_SIGMA = np.array([0.001, 0.001, 0.01])
WHEEL_BASE = 0.16

PAPER_SCENARIO = Path(__file__).resolve().parents[1] / "graphs" / "paper_two_robot.toml"
_DISTORTION = ("distortion = [0.0, 0.0, 0.0, 0.0]", "distortion = [-0.05, 0.01, 0.0005, -0.0003]")
_OFFSET = ("translation = [0.0, 0.0, 0.20]", "translation = [0.02, -0.01, 0.20]")


@functools.cache
def base_toml() -> str:
    """The paper's layout (the checkout's graphs/paper_two_robot.toml) with lens distortion and
    a camera offset, so that the tests exercise both."""
    try:
        text = PAPER_SCENARIO.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(f"{PAPER_SCENARIO}: cannot read the paper's scenario ({err}); the "
                            "in-memory simulator runs from a repository checkout") from err
    for old, new in (_DISTORTION, _OFFSET):
        if text.count(old) != 1:
            raise ScenarioError(f"{PAPER_SCENARIO}: expected one `{old}` line to replace; "
                                "restore the file or update vo_mrcl/observation_sim.py")
        text = text.replace(old, new)
    return text


def scenario(n_robots: int = 2, **settings: Mapping[str, Any]) -> Scenario:
    """The paper's layout with ``n_robots`` (robot k > 1 referenced to robot1); ``settings``:
    values to override by table, as :func:`vo_mrcl.scenario.with_settings` takes them."""
    sc = parse_scenario(base_toml(), "observation_sim")
    robots = list(sc.robots)
    starts = robot_starts(n_robots)
    cam = robots[0].camera
    out = [robots[0]]
    for k in range(1, n_robots):
        d = starts[k] - starts[0]
        rel = RelativePose("robot1", (float(d[0]), float(d[1]), 0.0),
                           (0.0, 0.0, float(np.sin(d[2] / 2)), float(np.cos(d[2] / 2))),
                           (0.01, 0.01, 0.0175))
        out.append(Robot(f"robot{k + 1}", cam, rel))
    return with_settings(dataclasses.replace(sc, robots=tuple(out)), **settings)


LED_XY = {1: np.array([5.0, 0.8]), 2: np.array([3.0, 0.8]), 3: np.array([0.0, 1.75])}


def home_led(k: int) -> int:
    return [3, 2, 1][k % 3]


def robot_starts(n: int) -> np.ndarray:
    """Start poses: robot1 at (0.3, 1.6, 0), robot2 at T21 = (3, -0.9, 0) from it, others near
    their home LED (robot1's start is at the origin of its odom frame)."""
    out = []
    for k in range(n):
        c = LED_XY[home_led(k)]
        if k == 0:
            out.append([0.3, 1.6, 0.0])
        elif k == 1:
            out.append([3.3, 0.7, 0.0])
        else:
            ang = 2.0 * np.pi * k / max(n, 1)
            out.append([c[0] + 0.3 * np.cos(ang), c[1] + 0.3 * np.sin(ang), ang])
    return np.array(out)


def drive(waypoints: np.ndarray, start: np.ndarray, v: float = 0.2, w: float = 1.5,
          stop_s: float = 0.0, duration_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """True (times_s, poses) at DT of a unicycle steering through ``waypoints`` (K, 2) with
    rate-limited speed and turn rate (smooth, as real motion), stopping ``stop_s`` at each."""
    pose = np.array(start, float)
    poses = [pose.copy()]
    vel, om = 0.0, 0.0
    t_max = duration_s if duration_s is not None else np.inf
    for wp in waypoints:
        for _ in range(int(60 / DT)):
            d = wp - pose[:2]
            dist = float(np.hypot(*d))
            if dist < 0.02:
                break
            err = (np.arctan2(d[1], d[0]) - pose[2] + np.pi) % (2 * np.pi) - np.pi
            v_cmd = v * max(0.0, np.cos(err)) ** 2 * min(1.0, dist / 0.1)
            w_cmd = float(np.clip(2.0 * err, -w, w))
            vel += float(np.clip(v_cmd - vel, -0.5 * DT, 0.5 * DT))
            om += float(np.clip(w_cmd - om, -4.0 * DT, 4.0 * DT))
            pose = pose + np.array([vel * np.cos(pose[2] + 0.5 * om * DT) * DT,
                                    vel * np.sin(pose[2] + 0.5 * om * DT) * DT, om * DT])
            poses.append(pose.copy())
            if len(poses) * DT > t_max:
                break
        if stop_s > 0:
            while abs(vel) > 1e-4 or abs(om) > 1e-4:
                vel -= float(np.clip(vel, -0.5 * DT, 0.5 * DT))
                om -= float(np.clip(om, -4.0 * DT, 4.0 * DT))
                pose = pose + np.array([vel * np.cos(pose[2]) * DT, vel * np.sin(pose[2]) * DT,
                                        om * DT])
                poses.append(pose.copy())
            poses.extend([pose.copy()] * int(stop_s / DT))
        if len(poses) * DT > t_max:
            break
    P = np.array(poses)
    if duration_s is not None:
        P = P[: int(duration_s / DT) + 1]
    return np.arange(len(P)) * DT, P


def odometry_from(P: np.ndarray, e_left: float, e_right: float, noise_per_sqrt_m: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Dead reckoning (eqs. 6-8) from true poses with wheel radius errors, starting at 0."""
    inc = se2_between(P[:-1], P[1:])
    d = inc[:, 0]
    dth = inc[:, 2]
    dl = d - 0.5 * WHEEL_BASE * dth
    dr = d + 0.5 * WHEEL_BASE * dth
    sl = np.sqrt(np.abs(dl)) * noise_per_sqrt_m
    sr = np.sqrt(np.abs(dr)) * noise_per_sqrt_m
    dl = dl * (1 + e_left) + rng.normal(size=len(dl)) * sl
    dr = dr * (1 + e_right) + rng.normal(size=len(dr)) * sr
    d_rep = 0.5 * (dl + dr)
    th_rep = (dr - dl) / WHEEL_BASE
    out = np.zeros_like(P)
    yaw = np.concatenate([[0.0], np.cumsum(th_rep)])
    mid = yaw[:-1] + 0.5 * th_rep
    out[1:, 0] = np.cumsum(d_rep * np.cos(mid))
    out[1:, 1] = np.cumsum(d_rep * np.sin(mid))
    out[:, 2] = yaw
    return out


def simulate(sc: Scenario, paths: list[tuple[np.ndarray, np.ndarray]], *, seed: int = 0,
             pixel_noise: float = 0.5, wheel_errors: list[tuple[float, float]] | None = None,
             wheel_noise: float = 0.0, dropout_fraction: float = 0.0,
             dropout_period_s: float = 10.0, wrong_id_fraction: float = 0.0,
             camera_hz: float = 10.0, odom_hz: float = 30.0, t0_ns: int = 1_000_000_000_000,
             position_only: bool = False) -> Observations:
    """Observations of robots driving ``paths`` (times_s, true poses) in scenario ``sc``."""
    rng = np.random.default_rng(seed)
    rng_ids = np.random.default_rng(seed + 7919)  # own stream: outliers do not change the noise
    rng_pos = np.random.default_rng(seed + 104729)  # position_camera noise, also its own
    robots: dict[str, RobotObservations] = {}
    truth: dict[str, Trajectory] = {}
    ids = sorted(sc.leds)
    for k, robot in enumerate(sc.robots):
        t_s, P = paths[k]
        t_ns = t0_ns + np.round(t_s * 1e9).astype(np.int64)
        truth[robot.name] = Trajectory(robot.name, t_ns, P)
        el, er = wheel_errors[k] if wheel_errors else (0.0, 0.0)
        odom = odometry_from(P, el, er, wheel_noise, rng)
        step = max(1, round(1.0 / (odom_hz * DT)))
        track = OdometryTrack(robot.name, t_ns[::step].copy(), odom[::step].copy())
        cam = robot.camera
        frames = np.arange(t_ns[0] + 50_000_000, t_ns[-1] - 50_000_000,
                           int(1e9 / camera_hz), dtype=np.int64)
        leds: list[LedObservation] = []
        T_bc = cam.T_base_camera
        for led_id in ids:
            L = np.asarray(sc.leds[led_id].position_world_m)
            v = np.full(len(frames), cam.cy)
            for _ in range(3):
                tq = frames + np.round((v * cam.row_time_s + 0.5 * cam.exposure_s) * 1e9)
                Q = interpolate_se2(t_ns, P, tq.astype(np.int64))
                c, s = np.cos(Q[:, 2]), np.sin(Q[:, 2])
                dx, dy = L[0] - Q[:, 0], L[1] - Q[:, 1]
                pb = np.stack([c * dx + s * dy, -s * dx + c * dy, np.full(len(Q), L[2])], -1)
                pc = (pb - T_bc[:3, 3]) @ T_bc[:3, :3]
                uv = cam.project(pc)
                v = np.clip(uv[:, 1], 0, cam.height - 1)
            inside = (uv[:, 0] > 20) & (uv[:, 0] < cam.width - 20) & (uv[:, 1] > 20) & \
                (uv[:, 1] < cam.height - 20) & (pc[:, 2] > 0)
            if dropout_fraction > 0:
                phase = ((frames - t_ns[0]) / 1e9) % dropout_period_s
                inside &= phase >= dropout_fraction * dropout_period_s
            noisy = uv + rng.normal(size=uv.shape) * pixel_noise
            # Front ends without pixels: LED in the camera frame, 1 mm across, 1 cm in depth.
            pc_noisy = pc + rng_pos.normal(size=pc.shape) * POSITION_SIGMA
            for i in np.flatnonzero(inside):
                obs_id = led_id
                if wrong_id_fraction and rng_ids.random() < wrong_id_fraction:
                    obs_id = int(rng_ids.choice([j for j in ids if j != led_id]))
                if position_only:
                    leds.append(LedObservation(
                        robot.name, int(frames[i]), obs_id,
                        position_camera_m=float3(pc_noisy[i]),
                        position_covariance=tuple(np.diag(np.square(POSITION_SIGMA)).ravel())))
                    continue
                leds.append(LedObservation(
                    robot.name, int(frames[i]), obs_id, u=float(noisy[i, 0]),
                    v=float(noisy[i, 1]),
                    pixel_covariance=(pixel_noise ** 2, 0.0, 0.0, pixel_noise ** 2)))
        leds.sort(key=lambda o: o.stamp_ns)
        robots[robot.name] = RobotObservations(robot.name, cam, track, leds, frames)
    return Observations(sc, robots, truth)


def wander(center: np.ndarray, radius: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` random waypoints within ``radius`` of ``center``."""
    a = rng.uniform(0, 2 * np.pi, n)
    r = radius * np.sqrt(rng.uniform(0.05, 1.0, n))
    return center + np.c_[r * np.cos(a), r * np.sin(a)]


def moving_paths(n_robots: int, duration_s: float, seed: int = 0, radius: float = 0.55,
                 stop_s: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each robot wanders near its home LED for ``duration_s``."""
    rng = np.random.default_rng(seed + 100)
    starts = robot_starts(n_robots)
    out = []
    n_wp = int(duration_s / 2.0) + 10
    for k in range(n_robots):
        wps = wander(LED_XY[home_led(k)], radius, n_wp, rng)
        out.append(drive(wps, starts[k], stop_s=stop_s, duration_s=duration_s))
    return out


def static_paths(points: int = 35, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """The static protocol: each of 2 robots stops at ``points`` points near its LED (the
    paper's 35 points, 6 captures each: 0.6 s stops at 10 Hz)."""
    rng = np.random.default_rng(seed + 200)
    starts = robot_starts(2)
    out = []
    for k in range(2):
        wps = wander(LED_XY[home_led(k)], 0.5, points, rng)
        out.append(drive(wps, starts[k], stop_s=0.6))
    n = min(len(p[0]) for p in out)
    return [(t[:n], P[:n]) for t, P in out]


def shuttle_paths(duration_s: float, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """One robot alternating between LED 2 and LED 1 (one LED in view at a time)."""
    rng = np.random.default_rng(seed + 300)
    wps = []
    for i in range(int(duration_s / 4) + 10):
        wps.append(wander(LED_XY[2 if i % 2 == 0 else 1], 0.4, 1, rng)[0])
    start = np.array([3.3, 0.7, 0.0])
    return [drive(np.array(wps), start, duration_s=duration_s)]


def relative_start(sc: Scenario, starts: np.ndarray) -> np.ndarray:
    """World poses of the robots' odom frames (for checks)."""
    return np.array([se2_compose(starts[0], r.initial_relative_pose.T_ref_odom)
                     if r.initial_relative_pose else starts[0] for r in sc.robots])
