"""Simulator of the paper's experiment: TurtleBot3 robots under modulated ceiling LEDs.

:func:`simulate` writes a contract log (MCAP) with wheel odometry, ground truth and either
rolling-shutter camera images (:mod:`vo_mrcl.render`) or, in detection-only mode, the LED
observations a perfect front end with Gaussian pixel noise would report.

Robots are TurtleBot3 Burger differential drives. Commands (v, w) are piecewise constant over one
odometry period, so the true motion over each period is an exact circular arc; ground truth and
odometry are integrated with the same arc formula (the paper's eq. (6) is its first-order
version), so with every error set to zero the odometry reproduces the true relative motion to
floating-point precision. Odometry errors (``[simulation]``, global for all robots): the odometry
believes wheel radii ``r * (1 + wheel_radius_error_left/right)`` and separation
``L * (1 + wheel_separation_error)``, so a +1 % radius error on both wheels reports 1 % more
distance; random error is per wheel, std ``wheel_noise_per_sqrt_m * sqrt(|ds|)`` per period;
optional encoder quantization; ``heading_source = "gyro"`` replaces the wheels' heading change by
a gyro with bias and per-sample rate noise ``gyro_noise_rad_s``.

Placement: the first robot without a reference (in file order, normally robot1) starts at
``start_pose_world``; every other robot starts at its reference's start composed with its
``initial_relative_pose``, plus a draw from N(0, sigma) when ``relative_pose_perturbation``
(contract rule 3). Further unlinked robots start next to an LED no robot placed before starts
under.

Protocols: ``static`` (the paper's first experiment: the first robot visits ``static_points``
random points where its camera fully sees its LED, stops and takes ``static_captures`` images at
each while the others stay parked and capture at the same instants) and ``moving`` (every robot
follows random waypoints near the LED it sees at the start, or anywhere in ``arena_m``, with
random cruise speeds; cameras run at ``camera_rate_hz``).

LED dropout: during the last ``dropout_fraction`` of every ``dropout_period_s`` no LED is visible
(images are taken but show no LED; no ``led`` messages), judged by the image stamp. Excursions:
each robot on its own spends stretches of ``excursion_s`` seconds seeing no LED, on average every
``excursion_interval_s`` (its odometry drifts meanwhile). ``camera_time_offset_s`` shifts every
image and LED stamp from the true capture time (a camera clock that is off).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from vo_mrcl.errors import LogWriteError, ScenarioError
from vo_mrcl.geometry import FloatArray, float3, float4, se2_compose, wrap_angle, yaw_to_quat
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.records import (
    CameraInfo,
    GroundTruth,
    Image,
    LedObservation,
    Odometry,
    StaticTransform,
)
from vo_mrcl.render import ImageFormation, camera_pose_world, project_led, render_image
from vo_mrcl.scenario import (
    CHOICES,
    Camera,
    Led,
    Robot,
    Scenario,
    SimulationSettings,
    parse_scenario,
    scenario_toml,
)

# TurtleBot3 Burger (ROBOTIS e-Manual): wheel radius, wheel separation, speed limits.
WHEEL_RADIUS_M = 0.033
WHEEL_SEPARATION_M = 0.160
MAX_LINEAR_MPS = 0.22
MAX_ANGULAR_RADPS = 2.84
MAX_LINEAR_ACCEL_MPS2 = 0.5  # the limits below keep the motion smooth and realistic
MAX_ANGULAR_ACCEL_RADPS2 = 3.0
TURN_RATE_RADPS = 1.2  # cruise turn rate of the point-to-point driver
PROTOCOLS = CHOICES["simulation.protocol"]

(_STREAM_PLACEMENT, _STREAM_PLAN, _STREAM_ODOM, _STREAM_PIXELS, _STREAM_IMAGE, _STREAM_AWAY,
 _STREAM_FAULTS) = range(7)
TRUE_SCENARIO_ATTACHMENT = "true_scenario.toml"  # the geometry simulated, when it has faults


@dataclass(frozen=True)
class SimulationSummary:
    """What :func:`simulate` wrote."""

    path: Path
    protocol: str
    seed: int
    duration_s: float
    counts: dict[str, int]  # messages per topic
    start_poses_world: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    true_relative_poses: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    capture_count: dict[str, int] = field(default_factory=dict)  # camera frames per robot
    excursions_s: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # per robot


# --- motion --------------------------------------------------------------------------------------


def arc_delta(ds_m: float, dtheta_rad: float) -> tuple[float, float]:
    """(dx, dy) in the start frame of a circular arc of length ``ds`` turning ``dtheta``."""
    if abs(dtheta_rad) < 1e-6:
        # Series of sin(t)/t and (1 - cos t)/t: exact to double precision for |t| < 1e-6.
        t2 = dtheta_rad * dtheta_rad
        return ds_m * (1.0 - t2 / 6.0), ds_m * dtheta_rad * (0.5 - t2 / 24.0)
    return (ds_m * math.sin(dtheta_rad) / dtheta_rad,
            ds_m * (1.0 - math.cos(dtheta_rad)) / dtheta_rad)


def integrate_arc(pose: tuple[float, float, float], ds_m: float, dtheta_rad: float
                  ) -> tuple[float, float, float]:
    """Pose after driving an arc (ds, dtheta) from planar ``pose`` (x, y, yaw)."""
    x, y, yaw = pose
    dx, dy = arc_delta(ds_m, dtheta_rad)
    c, s = math.cos(yaw), math.sin(yaw)
    new_yaw = yaw + dtheta_rad
    new_yaw = (new_yaw + math.pi) % (2.0 * math.pi) - math.pi
    return x + c * dx - s * dy, y + s * dx + c * dy, new_yaw


def wheel_increments(v_mps: float, w_radps: float, dt_s: float) -> tuple[float, float]:
    """Wheel rotation (left, right) in rad over ``dt`` for body velocities (v, w)."""
    half = 0.5 * WHEEL_SEPARATION_M * w_radps
    return (v_mps - half) * dt_s / WHEEL_RADIUS_M, (v_mps + half) * dt_s / WHEEL_RADIUS_M


def body_increments(dphi_left: float, dphi_right: float, radius_left: float,
                    radius_right: float, separation: float) -> tuple[float, float]:
    """(ds, dtheta) of a differential drive from wheel rotations and its geometry."""
    s_left = radius_left * dphi_left
    s_right = radius_right * dphi_right
    return 0.5 * (s_right + s_left), (s_right - s_left) / separation


class Trajectory:
    """True motion of one robot: wheel rotations per step and the poses they produce.

    Step ``k`` spans ``[k*dt, (k+1)*dt]`` with constant wheel speeds; ``poses[k]`` is
    T_world_base at ``k*dt``.
    """

    def __init__(self, start: tuple[float, float, float], dt_s: float) -> None:
        self.dt_s = dt_s
        self.poses: list[tuple[float, float, float]] = [start]
        self.dphi: list[tuple[float, float]] = []  # (left, right) rad per step
        self.delta: list[tuple[float, float]] = []  # (ds, dtheta) per step
        self.v = 0.0
        self.w = 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.poses[-1]

    @property
    def steps(self) -> int:
        return len(self.dphi)

    def step(self, v_mps: float, w_radps: float) -> None:
        """Append one step of commanded velocities (after the robot's limits)."""
        dt = self.dt_s
        # Acceleration limits, then the wheels' speed limit (|v| + |w| L/2 <= v_max).
        dv = MAX_LINEAR_ACCEL_MPS2 * dt
        dw = MAX_ANGULAR_ACCEL_RADPS2 * dt
        v = min(max(v_mps, self.v - dv), self.v + dv)
        w = min(max(w_radps, self.w - dw), self.w + dw)
        w = min(max(w, -MAX_ANGULAR_RADPS), MAX_ANGULAR_RADPS)
        wheel = abs(v) + abs(w) * 0.5 * WHEEL_SEPARATION_M
        if wheel > MAX_LINEAR_MPS:
            v *= MAX_LINEAR_MPS / wheel
            w *= MAX_LINEAR_MPS / wheel
        self.v, self.w = v, w
        dl, dr = wheel_increments(v, w, dt)
        ds, dth = body_increments(dl, dr, WHEEL_RADIUS_M, WHEEL_RADIUS_M, WHEEL_SEPARATION_M)
        self.dphi.append((dl, dr))
        self.delta.append((ds, dth))
        self.poses.append(integrate_arc(self.pose, ds, dth))

    def rest(self, steps: int) -> None:
        for _ in range(steps):
            self.step(0.0, 0.0)

    def pad_to(self, steps: int) -> None:
        self.rest(max(0, steps - self.steps))

    def truncate(self, steps: int) -> None:
        del self.dphi[steps:]
        del self.delta[steps:]
        del self.poses[steps + 1:]

    def pose_at(self, t_s: float) -> FloatArray:
        """T_world_base (3,) at time ``t_s`` since the start (exact within the step's arc)."""
        if t_s <= 0.0 or not self.delta:
            return np.array(self.poses[0])
        k = int(t_s // self.dt_s)
        if k >= len(self.delta):
            return np.array(self.poses[-1])
        tau = (t_s - k * self.dt_s) / self.dt_s
        ds, dth = self.delta[k]
        return np.array(integrate_arc(self.poses[k], ds * tau, dth * tau))

    # -- drivers --

    def turn_to(self, yaw_rad: float, max_steps: int) -> None:
        """Turn in place to ``yaw_rad`` with a trapezoidal rate profile, then stop."""
        dt = self.dt_s
        for _ in range(max_steps):
            err = float(wrap_angle(yaw_rad - self.pose[2]))
            if abs(err) < math.radians(0.1) and abs(self.w) < 1e-3:
                break
            # Largest rate from which the remaining angle still allows braking.
            brake = math.sqrt(max(0.0, 2.0 * MAX_ANGULAR_ACCEL_RADPS2 * (abs(err) - 0.5 *
                                                                         abs(self.w) * dt)))
            rate = min(TURN_RATE_RADPS, 0.9 * brake, abs(err) / dt)
            self.step(0.0, math.copysign(rate, err))
        self.stop(max_steps)

    def drive_to(self, x_m: float, y_m: float, speed_mps: float, max_steps: int) -> None:
        """Drive (mostly straight) to (x, y), correcting the heading, then stop."""
        dt = self.dt_s
        for _ in range(max_steps):
            x, y, yaw = self.pose
            dx, dy = x_m - x, y_m - y
            along = math.cos(yaw) * dx + math.sin(yaw) * dy
            if along < 0.002 and abs(self.v) < 1e-3:
                break
            brake = math.sqrt(max(0.0, 2.0 * MAX_LINEAR_ACCEL_MPS2 *
                                  max(0.0, along - 0.5 * abs(self.v) * dt)))
            v = max(0.0, min(speed_mps, 0.9 * brake, along / dt))
            heading = float(wrap_angle(math.atan2(dy, dx) - yaw)) if along > 0.05 else 0.0
            self.step(v, 2.0 * heading)
        self.stop(max_steps)

    def stop(self, max_steps: int) -> None:
        for _ in range(max_steps):
            if abs(self.v) < 1e-12 and abs(self.w) < 1e-12:
                return
            self.step(0.0, 0.0)

    def go_to(self, goal: tuple[float, float, float], speed_mps: float) -> None:
        """Turn towards ``goal``, drive there, turn to its yaw (the static protocol's moves)."""
        limit = int(60.0 / self.dt_s)
        x, y, _ = self.pose
        if math.hypot(goal[0] - x, goal[1] - y) > 0.01:
            self.turn_to(math.atan2(goal[1] - y, goal[0] - x), limit)
            self.drive_to(goal[0], goal[1], speed_mps, limit)
        self.turn_to(goal[2], limit)


# --- odometry ------------------------------------------------------------------------------------


def odometry_track(traj: Trajectory, settings: SimulationSettings, rng: np.random.Generator
                   ) -> tuple[list[tuple[float, float, float]], list[tuple[float, float]]]:
    """Dead-reckoned poses (steps + 1) from identity and the mean (v, w) of each step."""
    s = settings
    r_left = WHEEL_RADIUS_M * (1.0 + s.wheel_radius_error_left)
    r_right = WHEEL_RADIUS_M * (1.0 + s.wheel_radius_error_right)
    separation = WHEEL_SEPARATION_M * (1.0 + s.wheel_separation_error)
    ticks = s.encoder_ticks_per_rev
    tick_rad = 2.0 * math.pi / ticks if ticks > 0 else 0.0
    phi_true = [0.0, 0.0]
    phi_read = [0.0, 0.0]
    pose = (0.0, 0.0, 0.0)
    poses = [pose]
    twists = [(0.0, 0.0)]
    dt = traj.dt_s
    for (dl, dr), (_, dth_true) in zip(traj.dphi, traj.delta, strict=True):
        if tick_rad:
            phi_true[0] += dl
            phi_true[1] += dr
            read = [math.floor(p / tick_rad) * tick_rad for p in phi_true]
            dl, dr = read[0] - phi_read[0], read[1] - phi_read[1]
            phi_read = read
        ds, dth = body_increments(dl, dr, r_left, r_right, separation)
        if s.wheel_noise_per_sqrt_m > 0.0:
            s_left = r_left * dl + rng.normal(0.0, s.wheel_noise_per_sqrt_m *
                                              math.sqrt(abs(r_left * dl)))
            s_right = r_right * dr + rng.normal(0.0, s.wheel_noise_per_sqrt_m *
                                                math.sqrt(abs(r_right * dr)))
            ds, dth = 0.5 * (s_right + s_left), (s_right - s_left) / separation
        if s.heading_source == "gyro":
            rate_noise = rng.normal(0.0, s.gyro_noise_rad_s) if s.gyro_noise_rad_s > 0 else 0.0
            dth = dth_true + (s.gyro_bias_rad_s + rate_noise) * dt
        pose = integrate_arc(pose, ds, dth)
        poses.append(pose)
        twists.append((ds / dt, dth / dt))
    return poses, twists


# --- placement and plans -------------------------------------------------------------------------


def _rng(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, stream, index])))


def _start_poses(scenario: Scenario, rng: np.random.Generator
                 ) -> tuple[dict[str, tuple[float, float, float]],
                            dict[str, tuple[float, float, float]]]:
    """World start poses and the true T_ref_odom of every linked robot."""
    sim = scenario.simulation
    by_name = {r.name: r for r in scenario.robots}
    starts: dict[str, tuple[float, float, float]] = {}
    relative: dict[str, tuple[float, float, float]] = {}
    # Draw every perturbation in file order first so that results do not depend on the order
    # in which the chain is resolved.
    for robot in scenario.robots:
        rel = robot.initial_relative_pose
        if rel is None:
            continue
        nominal = rel.T_ref_odom
        noise = rng.normal(0.0, 1.0, 3) * np.asarray(rel.sigma)
        true = nominal + noise if sim.relative_pose_perturbation else nominal
        relative[robot.name] = (float(true[0]), float(true[1]), float(wrap_angle(true[2])))

    def resolve(name: str) -> tuple[float, float, float]:
        if name not in starts:
            rel = by_name[name].initial_relative_pose
            assert rel is not None
            T = se2_compose(np.array(resolve(rel.reference)), np.array(relative[name]))
            starts[name] = (float(T[0]), float(T[1]), float(T[2]))
        return starts[name]

    def root_of(name: str) -> str:
        rel = by_name[name].initial_relative_pose
        return name if rel is None else root_of(rel.reference)

    roots = [r.name for r in scenario.robots if r.initial_relative_pose is None]
    for i, root in enumerate(roots):
        if i == 0:
            starts[root] = float3(sim.start_pose_world)
        else:
            # An unlinked robot (scenarios normally link all): next to the first LED that no
            # robot placed so far starts under, so that it sees an LED of its own.
            used = {_nearest_led(scenario, pose).id for pose in starts.values()}
            free = [led for led in scenario.leds.values() if led.id not in used] or list(
                scenario.leds.values())
            led = free[0]
            starts[root] = (led.position_world_m[0] + 0.2, led.position_world_m[1], 0.0)
        for robot in scenario.robots:
            if root_of(robot.name) == root:
                resolve(robot.name)
    return starts, relative


def _nearest_led(scenario: Scenario, pose: tuple[float, float, float]) -> Led:
    return min(scenario.leds.values(), key=lambda led: math.hypot(
        led.position_world_m[0] - pose[0], led.position_world_m[1] - pose[1]))


def _home_led(scenario: Scenario, robot: Robot, pose: tuple[float, float, float]) -> Led:
    """The LED a robot 'belongs' to: the fully visible one nearest the image centre, else the
    nearest LED."""
    cam = robot.camera
    best: tuple[float, Led] | None = None
    for led in scenario.leds.values():
        proj = project_led(cam, led, np.array(pose))
        if proj.fully_visible:
            d = math.hypot(proj.u - cam.cx, proj.v - cam.cy)
            if best is None or d < best[0]:
                best = (d, led)
    return best[1] if best is not None else _nearest_led(scenario, pose)


def _sees(camera: Camera, led: Led, pose: tuple[float, float, float], margin: float) -> bool:
    """Whether the LED, its radius inflated by ``margin``, is fully visible from ``pose``."""
    big = replace(led, radius_m=led.radius_m * margin)
    return project_led(camera, big, np.array(pose)).fully_visible


def _in_arena(sim: SimulationSettings, x: float, y: float) -> bool:
    x0, y0, x1, y1 = sim.arena_m
    return x0 <= x <= x1 and y0 <= y <= y1


def _random_point(scenario: Scenario, robot: Robot, led: Led, region: str,
                  rng: np.random.Generator, need_visible: bool) -> tuple[float, float, float]:
    """A random pose in the robot's region (near ``led`` or the arena) seeing ``led`` if asked."""
    sim = scenario.simulation
    x0, y0, x1, y1 = sim.arena_m
    for _ in range(20000):
        if region == "led":
            r = sim.waypoint_radius_m * math.sqrt(rng.random())
            a = rng.uniform(-math.pi, math.pi)
            x = led.position_world_m[0] + r * math.cos(a)
            y = led.position_world_m[1] + r * math.sin(a)
        else:
            x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        yaw = float(rng.uniform(-math.pi, math.pi))
        if not _in_arena(sim, x, y):
            continue
        if need_visible and not _sees(robot.camera, led, (x, y, yaw), 1.3):
            continue
        return (float(x), float(y), yaw)
    raise ScenarioError(
        f"{scenario.source}: simulation.waypoint_radius_m: found no pose for {robot.name} "
        f"inside arena_m from which its camera fully sees LED {led.id}; enlarge arena_m or "
        "change the robot's start")


@dataclass
class _Plan:
    trajectories: dict[str, Trajectory]
    captures_ns: dict[str, list[int]]  # image times since the start, per robot


def _static_plan(scenario: Scenario, starts: dict[str, tuple[float, float, float]],
                 dt_ns: int, cam_dt_ns: int, rng: np.random.Generator) -> _Plan:
    """The paper's static series: the first robot visits random points; all capture there."""
    sim = scenario.simulation
    dt_s = dt_ns * 1e-9
    mover = scenario.robots[0]
    traj = Trajectory(starts[mover.name], dt_s)
    traj.rest(math.ceil(sim.start_rest_s / dt_s))
    led = _home_led(scenario, mover, starts[mover.name])
    camera = mover.camera
    exposure_ns = math.ceil((camera.readout_s + camera.exposure_s) * 1e9)
    hold_ns = (sim.static_captures - 1) * cam_dt_ns + exposure_ns
    captures: list[int] = []
    for _ in range(sim.static_points):
        goal = _random_point(scenario, mover, led, "led" if sim.moving_region == "led"
                             else "arena", rng, need_visible=True)
        traj.go_to(goal, float(rng.uniform(0.08, 0.2)))
        traj.rest(math.ceil(sim.settle_s / dt_s))
        start_ns = traj.steps * dt_ns
        captures.extend(start_ns + j * cam_dt_ns for j in range(sim.static_captures))
        traj.rest(math.ceil(hold_ns / dt_ns) + 1)
    traj.rest(1)
    trajectories = {mover.name: traj}
    for robot in scenario.robots[1:]:
        parked = Trajectory(starts[robot.name], dt_s)
        parked.pad_to(traj.steps)
        trajectories[robot.name] = parked
    return _Plan(trajectories, {r.name: list(captures) for r in scenario.robots})


def _moving_plan(scenario: Scenario, starts: dict[str, tuple[float, float, float]],
                 dt_ns: int, cam_dt_ns: int, duration_s: float, seed: int) -> _Plan:
    """Random waypoint paths for every robot, cameras running throughout."""
    sim = scenario.simulation
    dt_s = dt_ns * 1e-9
    steps = round(duration_s / dt_s)
    trajectories: dict[str, Trajectory] = {}
    for index, robot in enumerate(scenario.robots):
        rng = _rng(seed, _STREAM_PLAN, index)
        traj = Trajectory(starts[robot.name], dt_s)
        traj.rest(min(steps, math.ceil(sim.start_rest_s / dt_s)))
        led = _home_led(scenario, robot, starts[robot.name])
        goal = _random_point(scenario, robot, led, sim.moving_region, rng, need_visible=False)
        speed = float(rng.uniform(0.05, 0.2))
        while traj.steps < steps:
            x, y, yaw = traj.pose
            dx, dy = goal[0] - x, goal[1] - y
            if math.hypot(dx, dy) < 0.12:
                goal = _random_point(scenario, robot, led, sim.moving_region, rng,
                                     need_visible=False)
                speed = float(rng.uniform(0.05, 0.2))
                continue
            heading = float(wrap_angle(math.atan2(dy, dx) - yaw))
            w = max(-TURN_RATE_RADPS, min(TURN_RATE_RADPS, 2.0 * heading))
            v = speed * max(0.0, math.cos(heading)) ** 2
            traj.step(v, w)
        traj.truncate(steps)
        trajectories[robot.name] = traj
    readout_ns = math.ceil((scenario.robots[0].camera.readout_s + 1e-3) * 1e9)
    frames = list(range(0, max(0, steps * dt_ns - readout_ns), cam_dt_ns))
    return _Plan(trajectories, {r.name: list(frames) for r in scenario.robots})


# --- installation faults -------------------------------------------------------------------------


@dataclass(frozen=True)
class InstallationFaults:
    """What a real installation gets wrong (``vo-mrcl simulate --tilt-deg ...``): every camera
    tilted ``tilt_deg`` from its nominal mounting and offset ``offset_error_m`` horizontally,
    each in a random direction per robot; every LED's x and y off by N(0, ``map_error_m``)."""

    tilt_deg: float = 0.0
    offset_error_m: float = 0.0
    map_error_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("tilt_deg", "offset_error_m", "map_error_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ScenarioError(f"{name}={value}: must be >= 0; give a fault magnitude")

    @property
    def any(self) -> bool:
        return self.tilt_deg > 0 or self.offset_error_m > 0 or self.map_error_m > 0


def faulty_installation(nominal: Scenario, faults: InstallationFaults,
                        rng: np.random.Generator) -> tuple[Scenario, Scenario]:
    """(true, believed) scenarios: the true one has the faults drawn from ``rng`` (the
    simulator images it); the believed one is ``nominal`` with priors matching the faults
    (``[[leds]] position_sigma`` = the map error, ``[camera.extrinsic] sigma`` = the offset
    error and the tilt per axis), which is what the log embeds."""
    from vo_mrcl.installation import mounted_camera  # installation needs factors: import late

    tilt = math.radians(faults.tilt_deg)
    true_leds, believed_leds = {}, {}
    for led_id in sorted(nominal.leds):
        led = nominal.leds[led_id]
        err = rng.normal(0.0, 1.0, 2) * faults.map_error_m
        x, y, z = led.position_world_m
        true_leds[led_id] = replace(led, position_world_m=(x + float(err[0]),
                                                           y + float(err[1]), z))
        believed_leds[led_id] = replace(led, position_sigma_m=faults.map_error_m)
    sigma = (faults.offset_error_m, faults.offset_error_m, tilt, tilt)
    true_robots, believed_robots = [], []
    for robot in nominal.robots:
        a_tilt, a_offset = rng.uniform(-math.pi, math.pi, 2)
        mount = (faults.offset_error_m * math.cos(a_offset),
                 faults.offset_error_m * math.sin(a_offset),
                 tilt * math.cos(a_tilt), tilt * math.sin(a_tilt))
        true_robots.append(replace(robot, camera=mounted_camera(robot.camera,
                                                                np.array(mount))))
        believed_robots.append(replace(robot, camera=replace(robot.camera,
                                                             extrinsic_sigma=sigma)))
    true = replace(nominal, leds=true_leds, robots=tuple(true_robots))
    believed = replace(nominal, leds=believed_leds, robots=tuple(believed_robots))
    return true, replace(believed, text=scenario_toml(believed, FAULT_HEADER))


FAULT_HEADER = ("Simulated with installation faults: the LED map and camera extrinsics below are\n"
                "the nominal ones, with priors; the true ones are in the true_scenario.toml "
                "attachment.")


def read_true_scenario(log_path: str | Path) -> Scenario | None:
    """The geometry a simulated log was made with (its ``true_scenario.toml``), None if the
    simulation had no installation faults."""
    with LogReader(log_path) as log:
        text = log.attachment_text(TRUE_SCENARIO_ATTACHMENT)
    if text is None:
        return None
    return parse_scenario(text, f"{log_path}:{TRUE_SCENARIO_ATTACHMENT}")


# --- the simulation ------------------------------------------------------------------------------


def _check_settings(scenario: Scenario, protocol: str, compress: str) -> None:
    sim = scenario.simulation
    src = scenario.source

    def bad(key: str, problem: str, fix: str) -> ScenarioError:
        return ScenarioError(f"{src}: simulation.{key}: {problem}; {fix}")

    if protocol not in PROTOCOLS:
        raise bad("protocol", f"unknown protocol {protocol!r}", "use static or moving")
    if sim.heading_source not in CHOICES["simulation.heading_source"]:
        raise bad("heading_source", f"unknown source {sim.heading_source!r}",
                  "use wheels or gyro")
    if sim.moving_region not in CHOICES["simulation.moving_region"]:
        raise bad("moving_region", f"unknown region {sim.moving_region!r}", "use led or arena")
    lo, hi = sim.excursion_s
    if sim.excursion_interval_s < 0 or not 0.0 <= lo <= hi:
        raise bad("excursion_s", f"needs 0 <= min <= max and excursion_interval_s >= 0, got "
                  f"{sim.excursion_s} and {sim.excursion_interval_s}", "fix the two values")
    for key in ("camera_rate_hz", "odom_rate_hz", "dropout_period_s", "waypoint_radius_m"):
        if getattr(sim, key) <= 0:
            raise bad(key, f"must be > 0, got {getattr(sim, key)}", "give a positive value")
    for key in ("static_points", "static_captures"):
        if getattr(sim, key) < 1:
            raise bad(key, f"must be >= 1, got {getattr(sim, key)}", "give a positive integer")
    if not 0.0 <= sim.dropout_fraction < 1.0:
        raise bad("dropout_fraction", f"must be in [0, 1), got {sim.dropout_fraction}",
                  "give a fraction such as 0.2")
    if not 0 <= sim.png_compression <= 9:
        raise bad("png_compression", f"must be 0-9, got {sim.png_compression}",
                  "give a cv2 PNG level such as 1 (fast) or 6 (small)")
    if sim.encoder_ticks_per_rev < 0:
        raise bad("encoder_ticks_per_rev", f"must be >= 0, got {sim.encoder_ticks_per_rev}",
                  "give 0 (off) or the encoder resolution, e.g. 4096")
    x0, y0, x1, y1 = sim.arena_m
    if x1 <= x0 or y1 <= y0:
        raise bad("arena_m", "needs x_min < x_max and y_min < y_max", "fix the order")
    if compress not in ("", "png", "jpeg"):
        raise LogWriteError(f"compress={compress!r}: unsupported image compression; "
                            "use png, jpeg or '' (raw mono8)")


def excursion_windows(sim: SimulationSettings, end_s: float, rng: np.random.Generator
                      ) -> list[tuple[float, float]]:
    """One robot's excursions (start, end) in seconds since the start: gaps drawn uniformly
    in [0.5, 1.5] x ``excursion_interval_s``, durations uniformly in ``excursion_s``."""
    if sim.excursion_interval_s <= 0.0:
        return []
    lo, hi = sim.excursion_s
    out: list[tuple[float, float]] = []
    t = sim.start_rest_s + float(rng.uniform(0.5, 1.5)) * sim.excursion_interval_s
    while t < end_s:
        d = float(rng.uniform(lo, hi))
        out.append((t, t + d))
        t += d + float(rng.uniform(0.5, 1.5)) * sim.excursion_interval_s
    return out


def _in_windows(windows: list[tuple[float, float]], t_s: float) -> bool:
    return any(a <= t_s < b for a, b in windows)


def _pose_after(traj: Trajectory, t0_s: float, t_s: float) -> FloatArray:
    """T_world_base ``t_s`` after ``t0_s``: render_image's poses count from its exposure start."""
    return traj.pose_at(t0_s + t_s)


def _in_dropout(sim: SimulationSettings, t_s: float) -> bool:
    if sim.dropout_fraction <= 0.0:
        return False
    phase = t_s % sim.dropout_period_s
    return phase >= (1.0 - sim.dropout_fraction) * sim.dropout_period_s


def _detections(scenario: Scenario, robot: Robot, traj: Trajectory, t_img_s: float,
                stamp_ns: int, sigma_px: float, rng: np.random.Generator,
                map_world_m: dict[int, tuple[float, float, float]]) -> list[LedObservation]:
    """Noisy observations of every fully visible LED of ``scenario`` (the true geometry) seen
    by ``robot`` (its true camera), each projected from the pose at its own pixel time (stamp +
    v*row_time + exposure/2, contract rule 5); ``position_world`` is the map's
    (``map_world_m``), as a front end reports it."""
    cam = robot.camera
    out: list[LedObservation] = []
    for led in sorted(scenario.leds.values(), key=lambda item: item.id):
        t = t_img_s + 0.5 * cam.exposure_s + 0.5 * cam.readout_s
        proj = None
        for _ in range(4):  # fixed point: the pose depends on the row the LED lands on
            proj = project_led(cam, led, traj.pose_at(t))
            if not math.isfinite(proj.v):
                break
            t = t_img_s + min(max(proj.v, 0.0), cam.height - 1) * cam.row_time_s \
                + 0.5 * cam.exposure_s
        assert proj is not None
        if not proj.fully_visible:
            continue
        u = proj.u + float(rng.normal(0.0, sigma_px)) if sigma_px > 0 else proj.u
        v = proj.v + float(rng.normal(0.0, sigma_px)) if sigma_px > 0 else proj.v
        # position_camera from the noisy pixel and the known height (the paper's eqs. 3-5,
        # in the contract's optical frame): depth = LED height - camera height.
        T_wc = camera_pose_world(cam, traj.pose_at(t))
        depth = led.position_world_m[2] - float(T_wc[2, 3])
        xn, yn = cam.normalized(np.array([u, v]))
        var_px = sigma_px * sigma_px
        var_x = (sigma_px * depth / cam.fx) ** 2
        var_y = (sigma_px * depth / cam.fy) ** 2
        out.append(LedObservation(
            robot=robot.name, stamp_ns=stamp_ns, led_id=led.id,
            position_world_m=float3(map_world_m[led.id]),
            position_camera_m=(float(xn * depth), float(yn * depth), float(depth)),
            u=float(u), v=float(v), radius_px=float(proj.radius_px),
            pixel_covariance=(var_px, 0.0, 0.0, var_px),
            position_covariance=(var_x, 0.0, 0.0, 0.0, var_y, 0.0, 0.0, 0.0, 1e-6),
            frame_id=f"{robot.name}/camera_optical",
        ))
    return out


def _encode(robot: str, stamp_ns: int, grey: np.ndarray, compress: str, level: int) -> Image:
    if not compress:
        return Image.from_grey(robot, stamp_ns, grey)
    if compress == "png":
        ok, buf = cv2.imencode(".png", grey, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    else:
        ok, buf = cv2.imencode(".jpg", grey, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise LogWriteError(f"/{robot}/camera/image_raw/compressed: cannot encode as {compress}")
    return Image(robot, stamp_ns, compress, buf.tobytes(), compressed=True,
                 frame_id=f"{robot}/camera_optical")


def simulate(
    scenario: Scenario,
    out_path: str | Path,
    *,
    protocol: str | None = None,
    seed: int = 0,
    detections_only: bool = False,
    duration_s: float | None = None,
    compress: str = "png",
    dropout_fraction: float | None = None,
    progress: Callable[[float], None] | None = None,
    overwrite: bool = False,
    faults: InstallationFaults | None = None,
) -> SimulationSummary:
    """Simulate ``scenario`` and write the log to ``out_path`` (atomically).

    ``protocol``, ``duration_s`` and ``dropout_fraction`` override the scenario's
    ``[simulation]`` values (for ``static``, ``duration_s`` only truncates the run). Images are
    PNG (``compress="png"``), JPEG (``"jpeg"``) or raw mono8 (``""``); with ``detections_only``
    the log has ``/<robot>/led`` messages instead of images. The same seed gives the same
    messages; the trajectories do not depend on ``detections_only`` or ``compress``.
    ``progress`` is called with the fraction done. With ``faults``, the cameras and LEDs imaged
    are the faulty ones (:func:`faulty_installation`) while the trajectories, the embedded
    scenario, ``/tf_static``, ``camera_info`` and ``position_world`` keep the nominal
    geometry; the true one goes into the ``true_scenario.toml`` attachment.
    """
    sim = scenario.simulation
    if dropout_fraction is not None:
        sim = replace(sim, dropout_fraction=float(dropout_fraction))
        scenario = replace(scenario, simulation=sim)
    protocol = protocol or sim.protocol
    _check_settings(scenario, protocol, compress)
    formation = ImageFormation.from_settings(sim)  # validates the image settings up front
    if duration_s is not None and duration_s <= 0:
        raise ScenarioError(f"duration_s={duration_s}: must be > 0; give a positive duration")

    dt_ns = round(1e9 / sim.odom_rate_hz)
    starts, relative = _start_poses(scenario, _rng(seed, _STREAM_PLACEMENT))
    plan, steps = _planned(scenario, protocol, starts, dt_ns, duration_s, seed)
    end_ns = steps * dt_ns
    sensors = _sensors(scenario, plan, dt_ns, end_ns, seed, formation, faults)
    # Events: (time since start, order, robot index, kind); odometry precedes frames at a tie.
    events: list[tuple[int, int, int]] = []
    for index, robot in enumerate(scenario.robots):
        events.extend((k * dt_ns, 0, index) for k in range(steps + 1))
        events.extend((t, 1, index) for t in plan.captures_ns[robot.name])
    events.sort()

    with LogWriter(out_path, scenario_text=sensors.scenario.text, overwrite=overwrite,
                   attachments=sensors.attachments) as log:
        sensors.write_fixed(log)
        every = max(1, len(events) // 100)
        for n, (t_ns, kind, index) in enumerate(events):
            if kind == 0:
                sensors.write_odometry(log, index, t_ns)
            else:
                sensors.write_frame(log, index, t_ns, detections_only, compress)
            if progress is not None and n % every == 0:
                progress(n / len(events))
    if progress is not None:
        progress(1.0)
    return SimulationSummary(
        path=Path(out_path), protocol=protocol, seed=seed, duration_s=end_ns * 1e-9,
        counts=sensors.counts, start_poses_world=starts, true_relative_poses=relative,
        capture_count={name: len(frames) for name, frames in plan.captures_ns.items()},
        excursions_s=sensors.away,
    )


def _planned(scenario: Scenario, protocol: str, starts: dict[str, tuple[float, float, float]],
             dt_ns: int, duration_s: float | None, seed: int) -> tuple[_Plan, int]:
    """The protocol's plan and its number of odometry steps (the shortest robot's); captures
    whose readout would end after the last step are dropped."""
    sim = scenario.simulation
    cam_dt_ns = round(1e9 / sim.camera_rate_hz)
    if protocol == "static":
        plan = _static_plan(scenario, starts, dt_ns, cam_dt_ns, _rng(seed, _STREAM_PLAN))
        if duration_s is not None:
            keep = round(duration_s * 1e9 / dt_ns)
            for traj in plan.trajectories.values():
                traj.truncate(keep)
    else:
        plan = _moving_plan(scenario, starts, dt_ns, cam_dt_ns,
                            duration_s if duration_s is not None else sim.duration_s, seed)
    steps = min(t.steps for t in plan.trajectories.values())
    end_ns = steps * dt_ns
    for name, frames in plan.captures_ns.items():
        readout_ns = math.ceil((scenario.robot(name).camera.readout_s + 1e-3) * 1e9)
        plan.captures_ns[name] = [t for t in frames if t + readout_ns <= end_ns]
    return plan, steps


def _sensors(scenario: Scenario, plan: _Plan, dt_ns: int, end_ns: int, seed: int,
             formation: ImageFormation, faults: InstallationFaults | None) -> _Sensors:
    """Each robot's odometry, occlusions and random streams along ``plan``, and the installation
    its camera sees (``faults`` applied, the truth then attached)."""
    sim = scenario.simulation
    away = {r.name: excursion_windows(sim, end_ns * 1e-9, _rng(seed, _STREAM_AWAY, i))
            for i, r in enumerate(scenario.robots)}
    odometry = {robot.name: odometry_track(plan.trajectories[robot.name], sim,
                                           _rng(seed, _STREAM_ODOM, index))
                for index, robot in enumerate(scenario.robots)}
    pixel_rngs = [_rng(seed, _STREAM_PIXELS, i) for i in range(len(scenario.robots))]
    image_rngs = [_rng(seed, _STREAM_IMAGE, i) for i in range(len(scenario.robots))]
    truth, attachments = scenario, {}
    if faults is not None and faults.any:
        truth, scenario = faulty_installation(scenario, faults, _rng(seed, _STREAM_FAULTS))
        attachments[TRUE_SCENARIO_ATTACHMENT] = scenario_toml(truth)
    return _Sensors(scenario, truth, attachments, plan, odometry, away, pixel_rngs, image_rngs,
                    formation, dt_ns, round(sim.start_time_s * 1e9),
                    round(sim.camera_time_offset_s * 1e9))


@dataclass
class _Sensors:
    """What :func:`simulate` draws the log's messages from, and the messages counted by topic.

    ``scenario`` is the nominal installation (embedded, ``/tf_static``, ``camera_info``, each
    observation's ``position_world``); ``truth`` is the one the cameras see."""

    scenario: Scenario
    truth: Scenario
    attachments: dict[str, str]
    plan: _Plan
    odometry: dict[str, tuple[list[tuple[float, float, float]], list[tuple[float, float]]]]
    away: dict[str, list[tuple[float, float]]]  # per robot: excursions (s since the start)
    pixel_rngs: list[np.random.Generator]
    image_rngs: list[np.random.Generator]
    formation: ImageFormation
    dt_ns: int
    start_ns: int
    camera_offset_ns: int
    counts: dict[str, int] = field(default_factory=dict)
    leds: list[Led] = field(init=False)  # the LEDs as imaged (truth), by id
    map_world: dict[int, tuple[float, float, float]] = field(init=False)  # nominal positions

    def __post_init__(self) -> None:
        self.leds = [self.truth.leds[k] for k in sorted(self.truth.leds)]
        self.map_world = {k: led.position_world_m for k, led in self.scenario.leds.items()}

    def count(self, topic: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def write_fixed(self, log: LogWriter) -> None:
        """``/tf_static`` (one message for every robot's camera) and each ``camera_info``."""
        transforms = []
        for robot in self.scenario.robots:
            cam = robot.camera
            transforms.append(StaticTransform(
                self.start_ns, f"{robot.name}/base_footprint", f"{robot.name}/camera_optical",
                cam.translation_base_camera_m, cam.quat_base_camera_xyzw, robot=robot.name))
        log.write_static_transforms(transforms)
        self.count("/tf_static")
        for robot in self.scenario.robots:
            cam = robot.camera
            log.write(CameraInfo(robot.name, self.start_ns, cam.width, cam.height,
                                 tuple(float(v) for v in cam.K.ravel()),
                                 (*cam.distortion, 0.0), "plumb_bob",
                                 f"{robot.name}/camera_optical"))
            self.count(f"/{robot.name}/camera/camera_info")

    def write_odometry(self, log: LogWriter, index: int, t_ns: int) -> None:
        """Robot ``index``'s odometry and ground truth ``t_ns`` after the start."""
        name = self.scenario.robots[index].name
        stamp = self.start_ns + t_ns
        k = t_ns // self.dt_ns
        poses, twists = self.odometry[name]
        x, y, yaw = poses[k]
        log.write(Odometry(name, stamp, x, y, yaw, twists[k][0], twists[k][1]))
        self.count(f"/{name}/odom")
        gx, gy, gyaw = self.plan.trajectories[name].poses[k]
        log.write(GroundTruth(name, stamp, (gx, gy, 0.0), float4(yaw_to_quat(gyaw))))
        self.count(f"/{name}/ground_truth")

    def write_frame(self, log: LogWriter, index: int, t_ns: int, detections_only: bool,
                    compress: str) -> None:
        """Robot ``index``'s camera frame ``t_ns`` after the start: its LED observations, or
        its image (empty of LEDs while occluded)."""
        sim = self.scenario.simulation
        name = self.scenario.robots[index].name
        traj = self.plan.trajectories[name]
        t_s = t_ns * 1e-9
        stamp = self.start_ns + t_ns + self.camera_offset_ns
        occluded = _in_dropout(sim, t_s) or _in_windows(self.away[name], t_s)
        if detections_only:
            if occluded:
                return
            for obs in _detections(self.truth, self.truth.robots[index], traj, t_s, stamp,
                                   sim.pixel_noise_px, self.pixel_rngs[index], self.map_world):
                log.write(obs)
                self.count(f"/{name}/led")
            return
        rng = self.image_rngs[index]
        phases = {led.id: float(rng.uniform(0.0, 1.0 / led.frequency_hz)) for led in self.leds}
        grey = render_image(self.truth.robots[index].camera, [] if occluded else self.leds,
                            functools.partial(_pose_after, traj, t_s), phases, self.formation,
                            rng)
        log.write(_encode(name, stamp, grey, compress, sim.png_compression))
        self.count("/" + name + ("/camera/image_raw/compressed" if compress
                                 else "/camera/image_raw"))
