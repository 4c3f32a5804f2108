"""The scenario: LED map, robots, cameras, initial relative poses, noise and solver settings.

A scenario is a TOML file (format in docs/log-format.md, contract in the project's spec). Loading
validates every key and returns frozen, typed objects; any problem raises
:class:`~vo_mrcl.errors.ScenarioError` with the file, the key and the fix in one line. Unknown keys
are not an error: they are listed in :attr:`Scenario.warnings` for the caller to show.

Optional sections (``[noise]``, ``[solver]``, ``[simulation]``) are flat tables whose keys and
defaults are the fields of :class:`NoiseSettings`, :class:`SolverSettings` and
:class:`SimulationSettings`: adding a field there is all it takes to add a setting. String
settings must be one of :data:`CHOICES` and bounded numbers inside :data:`BOUNDS`, so a typo
fails at load time instead of silently meaning a default.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np

from vo_mrcl.errors import ScenarioError
from vo_mrcl.geometry import (
    Float4,
    FloatArray,
    distort_normalized,
    float3,
    float4,
    quat_to_rotation,
    quat_to_yaw,
    rigid_matrix,
    undistort_normalized,
)

QUAT_NORM_TOLERANCE = 1e-3  # contract rule 11


# --- typed objects -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """Intrinsics, rolling-shutter timing and mounting of one robot's upward camera."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float]  # k1 k2 p1 p2 (OpenCV order)
    row_time_s: float
    exposure_s: float
    translation_base_camera_m: tuple[float, float, float]  # camera_optical in base_footprint
    quat_base_camera_xyzw: tuple[float, float, float, float]
    # 1-sigma of the mounting as measured by hand: horizontal offset x, y (m, base frame) and
    # tilt roll, pitch (rad, about the base x and y axes); 0 = exact (not estimated).
    extrinsic_sigma: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> FloatArray:
        """Camera matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @functools.cached_property
    def T_base_camera(self) -> FloatArray:
        """Homogeneous (4, 4) pose of ``camera_optical`` in ``base_footprint`` (read-only)."""
        T = rigid_matrix(self.translation_base_camera_m, self.quat_base_camera_xyzw)
        T.setflags(write=False)
        return T

    @property
    def readout_s(self) -> float:
        """Time from the start of row 0 to the start of the last row."""
        return (self.height - 1) * self.row_time_s

    def project(self, p_camera: np.ndarray) -> FloatArray:
        """Pixels (..., 2) of points (..., 3) in the optical frame (z > 0 in front)."""
        p = np.asarray(p_camera, dtype=float)
        xy = p[..., :2] / p[..., 2:3]
        xy = distort_normalized(xy, self.distortion)
        return np.stack([self.fx * xy[..., 0] + self.cx, self.fy * xy[..., 1] + self.cy], axis=-1)

    def normalized(self, uv: np.ndarray) -> FloatArray:
        """Undistorted normalized coordinates (..., 2) of pixels (..., 2): x/z, y/z."""
        px = np.asarray(uv, dtype=float)
        xy = np.stack([(px[..., 0] - self.cx) / self.fx, (px[..., 1] - self.cy) / self.fy], -1)
        return undistort_normalized(xy, self.distortion)


@dataclass(frozen=True)
class Led:
    """One ceiling LED: a horizontal disk modulated by a 50 % square wave."""

    id: int
    position_world_m: tuple[float, float, float]
    radius_m: float
    frequency_hz: float
    position_sigma_m: float = 0.0  # 1-sigma of the surveyed x and y (each); 0 = exact, fixed


@dataclass(frozen=True)
class RelativePose:
    """Pose of a robot's odom frame in its reference robot's odom frame (the paper's T21, Q21)."""

    reference: str
    translation_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    sigma: tuple[float, float, float]  # 1-sigma of x (m), y (m), yaw (rad)

    @property
    def T_ref_odom(self) -> FloatArray:
        """Planar pose (x, y, yaw) of this robot's odom frame in the reference's odom frame."""
        return np.array(
            [self.translation_m[0], self.translation_m[1], float(quat_to_yaw(self.quat_xyzw))]
        )


@dataclass(frozen=True)
class Robot:
    name: str
    camera: Camera
    initial_relative_pose: RelativePose | None = None


@dataclass(frozen=True)
class NoiseSettings:
    """Measurement noise the estimators assume (all optional, ``[noise]``)."""

    pixel_sigma: float = 1.0  # px, used when a message's pixel_covariance is all zero
    pixel_sigma_floor: float = 0.05  # px, added in quadrature to every message's pixel sigma
    position_camera_sigma: float = 0.02  # m, used when position_covariance is all zero
    odom_sigma_xy_floor: float = 1e-4  # m, per odometry factor
    odom_sigma_xy_per_sqrt_m: float = 0.01  # m per sqrt(m travelled)
    odom_sigma_yaw_floor: float = 1e-4  # rad, per odometry factor
    odom_sigma_yaw_per_sqrt_m: float = 0.01  # rad per sqrt(m travelled)
    odom_sigma_yaw_per_sqrt_rad: float = 0.01  # rad per sqrt(rad turned)
    odom_sigma_lateral_per_sqrt_m: float = 0.001  # m per sqrt(m) sideways: wheels barely slip


@dataclass(frozen=True)
class SolverSettings:
    """Estimator settings (all optional, ``[solver]``)."""

    robust_kernel: str = "huber"  # huber | cauchy | none
    robust_k: float = 1.345  # kernel width in sigmas
    robust_k_from_data: bool = True  # graph, huber: each robot's width from its outliers' share
    gate_sigma: float = 5.0  # graph: reject LED residuals above this many sigmas at the solution
    gate_probability: float = 0.999  # chi-square gate of innovations against their prediction
    node_rate_hz: float = 10.0  # node rate for logs without camera frames
    pairing_tolerance_s: float = 0.05  # closed form: max time between paired observations
    closed_form_timing: str = "image"  # closed form: odometry at the image stamp (paper) | pixel
    closed_form_depth: str = "radius"  # closed form: LED depth from its radius, eq. 3 | height
    fixed_lag_s: float = 60.0  # online: the smoothing window (s); 0 = full iSAM2, no window
    gate_distance_m: float = 0.5  # online, graph fallback: footprint this far from its LED: reject
    calibration_rounds: int = 1  # graph: solve/refit rounds of the odometry calibration (0 = off)
    lm_max_iterations: int = 50  # graph: Levenberg-Marquardt iterations per round
    online_calibration_period_s: float = 30.0  # online: refit odometry calibration (0 = off)
    estimate_time_offset: bool = True  # graph: estimate and remove camera clock offsets
    # graph: rounds re-estimating each robot's odometry noise from the data (0: [noise] as given)
    odometry_noise_rounds: int = 2
    # graph: LED positions and camera mountings with priors are estimated along the directions
    # where the log carries at least this many times the prior's information (lower, e.g. 9,
    # where only the initial relative poses tie the LEDs together, as in the paper's setup)
    installation_min_information: float = 99.0


@dataclass(frozen=True)
class SimulationSettings:
    """Ground-truth settings the simulator uses (``[simulation]``); estimators never read them."""

    protocol: str = "static"  # static | moving
    duration_s: float = 60.0  # moving protocol length
    camera_rate_hz: float = 10.0
    odom_rate_hz: float = 30.0
    static_points: int = 35
    static_captures: int = 6
    # Start pose of the first robot in world; the others follow from the relative poses.
    start_pose_world: tuple[float, float, float] = (0.3, 1.6, 0.0)
    # Region (x_min, y_min, x_max, y_max) the moving protocol keeps the robots in.
    arena_m: tuple[float, float, float, float] = (-1.0, 0.0, 6.0, 3.0)
    # Wheel odometry errors: systematic (relative radius error per wheel, separation error)
    # and random (std of the relative error per metre travelled, per wheel).
    wheel_radius_error_left: float = 0.0
    wheel_radius_error_right: float = 0.0
    wheel_separation_error: float = 0.0
    wheel_noise_per_sqrt_m: float = 0.0
    heading_source: str = "wheels"  # wheels | gyro
    gyro_bias_rad_s: float = 0.0
    gyro_noise_rad_s: float = 0.0
    # LED observations in detection-only mode.
    pixel_noise_px: float = 0.5
    # Image formation.
    led_gain: float = 230.0  # DN for a fully exposed row
    ambient_dn: float = 2.0
    read_noise_dn: float = 0.6
    blur_sigma_px: float = 0.7
    # LED dropout: seconds of each ``dropout_period_s`` with no LED visible (0 = none).
    dropout_fraction: float = 0.0
    dropout_period_s: float = 10.0
    # Excursions: each robot now and then spends excursion_s (min, max) seconds where its camera
    # sees no LED (away from every LED), on average every excursion_interval_s (0 = none).
    excursion_interval_s: float = 0.0
    excursion_s: tuple[float, float] = (30.0, 60.0)
    # Camera clock offset: LED/image stamps are the true capture time plus this (s); the
    # odometry is on the true time. vo_mrcl.time_offset estimates it with the same sign.
    camera_time_offset_s: float = 0.0
    # More image formation (vo_mrcl.render.ImageFormation).
    electrons_per_dn: float = 4.0  # LED shot noise variance = led_dn / electrons_per_dn; 0 = off
    supersampling: int = 4  # sub-samples per pixel and axis for the LED disk's coverage
    pose_block_rows: int = 1  # image rows sharing one pose (1 = rolling shutter per row)
    png_compression: int = 1  # cv2 PNG level 0-9 of simulated compressed images
    # Simulated robots, trajectories and timing (vo_mrcl.simulate).
    relative_pose_perturbation: bool = True  # true relative pose = nominal + N(0, sigma)
    encoder_ticks_per_rev: int = 0  # wheel encoder quantization (TurtleBot3: 4096); 0 = none
    waypoint_radius_m: float = 0.6  # waypoints/static points within this of the robot's LED
    moving_region: str = "led"  # led (near the LED seen at start) | arena (anywhere in arena_m)
    start_rest_s: float = 1.0  # robots stand still this long at the start (contract rule 12)
    settle_s: float = 0.5  # static protocol: wait after stopping before the first capture
    start_time_s: float = 1.7e9  # stamp of the first message (s since the epoch)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``robots`` keep the file's order; ``leds`` are keyed by id."""

    source: str
    robots: tuple[Robot, ...]
    leds: Mapping[int, Led]
    noise: NoiseSettings = field(default_factory=NoiseSettings)
    solver: SolverSettings = field(default_factory=SolverSettings)
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    text: str = ""
    warnings: tuple[str, ...] = ()

    def robot(self, name: str) -> Robot:
        for robot in self.robots:
            if robot.name == name:
                return robot
        raise ScenarioError(f"{self.source}: no robot named {name!r}; robots are {self.names}")

    @property
    def names(self) -> list[str]:
        return [robot.name for robot in self.robots]


# --- allowed values of the settings ------------------------------------------------------------


@dataclass(frozen=True)
class Bound:
    """An interval a number setting must lie in; ``None`` leaves that side open-ended."""

    low: float | None = None
    high: float | None = None
    low_inclusive: bool = True
    high_inclusive: bool = True

    def holds(self, value: float) -> bool:
        if self.low is not None and (value < self.low or
                                     (value == self.low and not self.low_inclusive)):
            return False
        return self.high is None or not (value > self.high or
                                         (value == self.high and not self.high_inclusive))

    def describe(self) -> str:
        if self.high is None:
            return f"{'>=' if self.low_inclusive else '>'} {self.low:g}"
        if self.low is None:
            return f"{'<=' if self.high_inclusive else '<'} {self.high:g}"
        return (f"in {'[' if self.low_inclusive else '('}{self.low:g}, "
                f"{self.high:g}{']' if self.high_inclusive else ')'}")


POSITIVE = Bound(0.0, low_inclusive=False)
NON_NEGATIVE = Bound(0.0)
AT_LEAST_ONE = Bound(1.0)
FRACTION = Bound(0.0, 1.0, high_inclusive=False)  # [0, 1)
RELATIVE_ERROR = Bound(-1.0, low_inclusive=False)  # a radius or length scale stays positive

# String settings ("section.key") and their allowed values. robust_kernel is compared without
# case, as the graph reads it; the others exactly.
CHOICES: dict[str, tuple[str, ...]] = {
    "solver.robust_kernel": ("huber", "cauchy", "none"),
    "solver.closed_form_timing": ("image", "pixel"),
    "solver.closed_form_depth": ("radius", "height"),
    "simulation.protocol": ("static", "moving"),
    "simulation.heading_source": ("wheels", "gyro"),
    "simulation.moving_region": ("led", "arena"),
}
CASE_INSENSITIVE = frozenset({"solver.robust_kernel"})

# Number settings ("section.key") with a range outside which they mean nothing.
BOUNDS: dict[str, Bound] = {
    "noise.pixel_sigma": POSITIVE,
    "noise.pixel_sigma_floor": NON_NEGATIVE,
    "noise.position_camera_sigma": POSITIVE,
    "noise.odom_sigma_xy_floor": POSITIVE,
    "noise.odom_sigma_xy_per_sqrt_m": NON_NEGATIVE,
    "noise.odom_sigma_yaw_floor": POSITIVE,
    "noise.odom_sigma_yaw_per_sqrt_m": NON_NEGATIVE,
    "noise.odom_sigma_yaw_per_sqrt_rad": NON_NEGATIVE,
    "noise.odom_sigma_lateral_per_sqrt_m": NON_NEGATIVE,
    "solver.robust_k": POSITIVE,
    "solver.gate_sigma": POSITIVE,
    "solver.gate_probability": Bound(0.0, 1.0, low_inclusive=False, high_inclusive=False),
    "solver.node_rate_hz": POSITIVE,
    "solver.pairing_tolerance_s": NON_NEGATIVE,
    "solver.fixed_lag_s": NON_NEGATIVE,
    "solver.gate_distance_m": POSITIVE,
    "solver.calibration_rounds": NON_NEGATIVE,
    "solver.odometry_noise_rounds": NON_NEGATIVE,
    "solver.lm_max_iterations": AT_LEAST_ONE,
    "solver.installation_min_information": NON_NEGATIVE,
    "solver.online_calibration_period_s": NON_NEGATIVE,
    "simulation.duration_s": POSITIVE,
    "simulation.camera_rate_hz": POSITIVE,
    "simulation.odom_rate_hz": POSITIVE,
    "simulation.static_points": AT_LEAST_ONE,
    "simulation.static_captures": AT_LEAST_ONE,
    "simulation.wheel_radius_error_left": RELATIVE_ERROR,
    "simulation.wheel_radius_error_right": RELATIVE_ERROR,
    "simulation.wheel_separation_error": RELATIVE_ERROR,
    "simulation.wheel_noise_per_sqrt_m": NON_NEGATIVE,
    "simulation.gyro_noise_rad_s": NON_NEGATIVE,
    "simulation.pixel_noise_px": NON_NEGATIVE,
    "simulation.led_gain": NON_NEGATIVE,
    "simulation.ambient_dn": NON_NEGATIVE,
    "simulation.read_noise_dn": NON_NEGATIVE,
    "simulation.blur_sigma_px": NON_NEGATIVE,
    "simulation.dropout_fraction": FRACTION,
    "simulation.dropout_period_s": POSITIVE,
    "simulation.excursion_interval_s": NON_NEGATIVE,
    "simulation.electrons_per_dn": NON_NEGATIVE,
    "simulation.supersampling": AT_LEAST_ONE,
    "simulation.pose_block_rows": AT_LEAST_ONE,
    "simulation.png_compression": Bound(0.0, 9.0),
    "simulation.encoder_ticks_per_rev": NON_NEGATIVE,
    "simulation.waypoint_radius_m": POSITIVE,
    "simulation.start_rest_s": NON_NEGATIVE,
    "simulation.settle_s": NON_NEGATIVE,
    "simulation.start_time_s": NON_NEGATIVE,
}

# List settings ("section.key") whose entries must be ordered: (test, what it needs).
ORDERED: dict[str, tuple[Callable[[tuple[float, ...]], bool], str]] = {
    "simulation.excursion_s": (lambda v: 0.0 <= v[0] <= v[1], "0 <= min <= max"),
    "simulation.arena_m": (lambda v: v[0] < v[2] and v[1] < v[3],
                           "x_min < x_max and y_min < y_max"),
}


# --- loading -----------------------------------------------------------------------------------


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ScenarioError(f"{p}: no such scenario file; check the path") from err
    except IsADirectoryError as err:
        raise ScenarioError(f"{p}: is a directory; give a scenario .toml file") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{p}: cannot read the scenario ({err}); check the file") from err
    return parse_scenario(text, source=str(p))


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    """Validate scenario TOML ``text``; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{source}: not valid TOML ({err}); fix the syntax") from err
    return _Parser(source).scenario(data, text)


class _Parser:
    """Walks the TOML tree, keeping the key path for messages and collecting warnings."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.warnings: list[str] = []

    def fail(self, key: str, problem: str, fix: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {key}: {problem}; {fix}")

    # -- primitive getters --

    def table(self, data: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
        if key not in data:
            full = _join(where, key)
            raise self.fail(full, "missing table", f"add a [{full}] table")
        value = data[key]
        if not isinstance(value, dict):
            raise self.fail(_join(where, key), "must be a table", "write it as [section]")
        return value

    def get(self, data: Mapping[str, Any], key: str, where: str, kind: type) -> Any:
        if key not in data:
            raise self.fail(_join(where, key), "missing required key", f"add `{key} = ...`")
        return self.check(data[key], _join(where, key), kind)

    def check(self, value: Any, key: str, kind: type) -> Any:
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise self.fail(key, f"must be a number, got {_show(value)}", "give a number")
            if not math.isfinite(value):
                raise self.fail(key, f"must be finite, got {value}", "give a finite number")
            return float(value)
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.fail(key, f"must be an integer, got {_show(value)}", "give an integer")
            return value
        if kind is str:
            if not isinstance(value, str):
                raise self.fail(key, f"must be a string, got {_show(value)}", 'quote it: "..."')
            return value
        if kind is bool:
            if not isinstance(value, bool):
                raise self.fail(key, f"must be true or false, got {_show(value)}",
                                "write true or false")
            return value
        raise TypeError(kind)

    def vector(self, data: Mapping[str, Any], key: str, where: str, n: int) -> tuple[float, ...]:
        if key not in data:
            raise self.fail(_join(where, key), "missing required key", f"add `{key} = [...]`")
        value = data[key]
        full = _join(where, key)
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(full, f"must be a list of {n} numbers, got {_show(value)}",
                            f"give {n} numbers")
        return tuple(self.check(v, f"{full}[{i}]", float) for i, v in enumerate(value))

    def positive(self, value: float, key: str) -> float:
        if value <= 0:
            raise self.fail(key, f"must be > 0, got {value}", "give a positive value")
        return value

    def quaternion(self, data: Mapping[str, Any], key: str, where: str) -> Float4:
        q = np.array(self.vector(data, key, where, 4))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            raise self.fail(_join(where, key), f"quaternion norm is {norm:.6f}, not 1",
                            "give a unit quaternion in x y z w order")
        return float4(q / norm)

    def unknown(self, data: Mapping[str, Any], known: set[str], where: str) -> None:
        extra = sorted(set(data) - known)
        if extra:
            label = f"[{where}]" if where else "top level"
            self.warnings.append(
                f"{self.source}: {label}: unknown key(s) {', '.join(extra)} ignored; "
                "check their spelling"
            )

    # -- sections --

    def camera(self, data: Mapping[str, Any], where: str) -> Camera:
        keys = {"width", "height", "fx", "fy", "cx", "cy", "distortion", "row_time", "exposure"}
        self.unknown(data, keys | {"extrinsic"}, where)
        width = self.get(data, "width", where, int)
        height = self.get(data, "height", where, int)
        for name, value in (("width", width), ("height", height)):
            self.positive(value, _join(where, name))
        fx, fy, cx, cy = (self.get(data, k, where, float) for k in ("fx", "fy", "cx", "cy"))
        self.positive(fx, _join(where, "fx"))
        self.positive(fy, _join(where, "fy"))
        distortion = float4(self.vector(data, "distortion", where, 4))
        row_time = self.positive(self.get(data, "row_time", where, float), _join(where, "row_time"))
        exposure = self.positive(self.get(data, "exposure", where, float), _join(where, "exposure"))
        ext_where = _join(where, "extrinsic")
        extrinsic = self.table(data, "extrinsic", where)
        self.unknown(extrinsic, {"translation", "quaternion", "sigma"}, ext_where)
        sigma: Float4 = (0.0, 0.0, 0.0, 0.0)
        if "sigma" in extrinsic:
            sigma = float4(self.vector(extrinsic, "sigma", ext_where, 4))
            for i, value in enumerate(sigma):
                if value < 0:
                    raise self.fail(f"{_join(ext_where, 'sigma')}[{i}]", f"must be >= 0, got "
                                    f"{value}", "give 1-sigma of x, y (m), roll, pitch (rad); "
                                    "0 = exact")
        return Camera(
            width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy,
            distortion=distortion,
            row_time_s=row_time, exposure_s=exposure,
            translation_base_camera_m=float3(self.vector(extrinsic, "translation", ext_where, 3)),
            quat_base_camera_xyzw=self.quaternion(extrinsic, "quaternion", ext_where),
            extrinsic_sigma=sigma,
        )

    def led(self, data: Any, where: str) -> Led:
        if not isinstance(data, dict):
            raise self.fail(where, "must be a table", "write each LED as a [[leds]] table")
        self.unknown(data, {"id", "position", "radius", "frequency", "position_sigma"}, where)
        sigma = 0.0
        if "position_sigma" in data:
            sigma = self.get(data, "position_sigma", where, float)
            if sigma < 0:
                raise self.fail(_join(where, "position_sigma"), f"must be >= 0, got {sigma}",
                                "give the 1-sigma of the surveyed x and y in metres; 0 = exact")
        led_id = self.get(data, "id", where, int)
        if led_id <= 0:
            raise self.fail(_join(where, "id"), f"must be a positive integer, got {led_id}",
                            "number LEDs from 1 (0 means 'not decoded' in logs)")
        return Led(
            id=led_id,
            position_world_m=float3(self.vector(data, "position", where, 3)),
            radius_m=self.positive(self.get(data, "radius", where, float), _join(where, "radius")),
            frequency_hz=self.positive(
                self.get(data, "frequency", where, float), _join(where, "frequency")
            ),
            position_sigma_m=sigma,
        )

    def relative_pose(self, data: Any, where: str) -> RelativePose:
        if not isinstance(data, dict):
            raise self.fail(where, "must be a table", "write it as [robots.initial_relative_pose]")
        self.unknown(data, {"reference", "translation", "quaternion", "sigma"}, where)
        sigma = float3(self.vector(data, "sigma", where, 3))
        for i, s in enumerate(sigma):
            if s <= 0:
                raise self.fail(f"{_join(where, 'sigma')}[{i}]", f"must be > 0, got {s}",
                                "give positive 1-sigma values for x, y (m) and yaw (rad)")
        return RelativePose(
            reference=self.get(data, "reference", where, str),
            translation_m=float3(self.vector(data, "translation", where, 3)),
            quat_xyzw=self.quaternion(data, "quaternion", where),
            sigma=sigma,
        )

    def settings(self, data: Mapping[str, Any], key: str, cls: type) -> Any:
        """A flat optional section whose keys are the fields of dataclass ``cls``."""
        if key not in data:
            return cls()
        table = self.table(data, key, "")
        hints = get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        self.unknown(table, set(fields), key)
        values: dict[str, Any] = {}
        for name in fields:
            if name not in table:
                continue
            kind = hints[name]
            full = _join(key, name)
            if kind in (int, float, str, bool):
                values[name] = self.allowed(self.check(table[name], full, kind), full)
            else:  # fixed-length tuple of floats
                n = len(getattr(cls(), name))
                values[name] = self.vector(table, name, key, n)
                test, needs = ORDERED.get(full, (None, ""))
                if test is not None and not test(values[name]):
                    raise self.fail(full, f"needs {needs}, got {list(values[name])}",
                                    "fix the order of the values")
        return cls(**values)

    def allowed(self, value: Any, key: str) -> Any:
        """``value`` of setting ``key`` if :data:`CHOICES` / :data:`BOUNDS` allow it."""
        choices = CHOICES.get(key)
        if choices is not None:
            seen = value.lower() if key in CASE_INSENSITIVE else value
            if seen not in choices:
                raise self.fail(key, f"unknown value {value!r}",
                                f"use one of {', '.join(choices)}")
        bound = BOUNDS.get(key)
        if bound is not None and not bound.holds(value):
            raise self.fail(key, f"must be {bound.describe()}, got {value}",
                            f"give a value {bound.describe()}")
        return value

    def scenario(self, data: Mapping[str, Any], text: str) -> Scenario:
        self.unknown(data, {"camera", "leds", "robots", "noise", "solver", "simulation"}, "")
        camera_table = self.table(data, "camera", "")
        default_camera = self.camera(camera_table, "camera")

        led_list = data.get("leds")
        if not isinstance(led_list, list) or not led_list:
            raise self.fail("leds", "missing or empty", "add at least one [[leds]] table")
        leds: dict[int, Led] = {}
        for i, entry in enumerate(led_list):
            led = self.led(entry, f"leds[{i}]")
            if led.id in leds:
                raise self.fail(f"leds[{i}].id", f"duplicate LED id {led.id}",
                                "give every LED a unique id")
            leds[led.id] = led

        robot_list = data.get("robots")
        if not isinstance(robot_list, list) or not robot_list:
            raise self.fail("robots", "missing or empty", "add at least one [[robots]] table")
        robots: list[Robot] = []
        for i, entry in enumerate(robot_list):
            where = f"robots[{i}]"
            if not isinstance(entry, dict):
                raise self.fail(where, "must be a table", "write each robot as [[robots]]")
            self.unknown(entry, {"name", "camera", "initial_relative_pose"}, where)
            name = self.get(entry, "name", where, str)
            if not name or "/" in name or name.strip() != name:
                raise self.fail(_join(where, "name"), f"invalid robot name {name!r}",
                                "use a topic-safe name such as robot1")
            if name in (r.name for r in robots):
                raise self.fail(_join(where, "name"), f"duplicate robot name {name!r}",
                                "give every robot a unique name")
            camera = default_camera
            if "camera" in entry:
                camera = self.robot_camera(camera_table, entry["camera"], f"{where}.camera")
            rel = None
            if "initial_relative_pose" in entry:
                rel = self.relative_pose(entry["initial_relative_pose"],
                                         f"{where}.initial_relative_pose")
            robots.append(Robot(name=name, camera=camera, initial_relative_pose=rel))
        self.check_links(robots)

        return Scenario(
            source=self.source,
            robots=tuple(robots),
            leds=leds,
            noise=self.settings(data, "noise", NoiseSettings),
            solver=self.settings(data, "solver", SolverSettings),
            simulation=self.settings(data, "simulation", SimulationSettings),
            text=text,
            warnings=tuple(self.warnings),
        )

    def robot_camera(self, default: Mapping[str, Any], override: Any, where: str) -> Camera:
        """Contract rule 1: merge key by key; an extrinsic table replaces the default whole."""
        if not isinstance(override, dict):
            raise self.fail(where, "must be a table", "write it as [robots.camera]")
        merged = dict(default)
        merged.update(override)
        return self.camera(merged, where)

    def check_links(self, robots: list[Robot]) -> None:
        """Contract rule 2: references name another robot and form no cycle."""
        names = [r.name for r in robots]
        parent = {
            r.name: r.initial_relative_pose.reference
            for r in robots
            if r.initial_relative_pose is not None
        }
        for i, robot in enumerate(robots):
            ref = parent.get(robot.name)
            key = f"robots[{i}].initial_relative_pose.reference"
            if ref is None:
                continue
            if ref == robot.name:
                raise self.fail(key, f"{robot.name!r} refers to itself", "name another robot")
            if ref not in names:
                raise self.fail(key, f"unknown reference robot {ref!r}",
                                f"use one of {', '.join(names)}")
        for i, robot in enumerate(robots):
            seen = [robot.name]
            node = robot.name
            while node in parent:
                node = parent[node]
                if node in seen:
                    chain = " -> ".join([*seen, node])
                    raise self.fail(f"robots[{i}].initial_relative_pose.reference",
                                    f"relative poses form a cycle ({chain})",
                                    "remove one reference so the links form a tree")
                seen.append(node)


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


# --- derived quantities used by several stages ---------------------------------------------------


def odom_frames_in_root(scenario: Scenario) -> dict[str, tuple[str, FloatArray, FloatArray]]:
    """For every robot: (root robot, T_root_odom (x, y, yaw), sigma (3,) of the chained link).

    Chains robot3 -> robot2 -> robot1 are composed; a robot with no link is its own root with the
    identity. Sigmas of chained links add in quadrature (a first-order approximation only used
    for seeding and reporting; the graph keeps each link as its own factor).
    """
    from vo_mrcl.geometry import se2_compose  # local: geometry is a leaf module

    by_name = {r.name: r for r in scenario.robots}
    out: dict[str, tuple[str, FloatArray, FloatArray]] = {}
    for robot in scenario.robots:
        T = np.zeros(3)
        var = np.zeros(3)
        node = robot
        while node.initial_relative_pose is not None:
            rel = node.initial_relative_pose
            T = se2_compose(rel.T_ref_odom, T)
            var = var + np.square(rel.sigma)
            node = by_name[rel.reference]
        out[robot.name] = (node.name, T, np.sqrt(var))
    return out


def camera_rotation_is_upward(camera: Camera) -> bool:
    """True if the optical axis points up (within 30 degrees), as the paper's method assumes."""
    R = quat_to_rotation(camera.quat_base_camera_xyzw)
    return bool(R[2, 2] > math.cos(math.radians(30)))


# --- writing -------------------------------------------------------------------------------------


def scenario_toml(scenario: Scenario, header: str = "") -> str:
    """TOML text of ``scenario`` that :func:`parse_scenario` reads back to the same objects.

    Every robot's camera is written out whole (``[robots.camera]``, contract rule 1) when it
    differs from the first robot's, which is the default ``[camera]``; settings sections hold
    only the values that differ from their defaults. ``header`` becomes leading ``#`` lines.
    """
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    default = scenario.robots[0].camera
    lines += ["[camera]", *_camera_lines(default, "camera"), ""]
    for led in sorted(scenario.leds.values(), key=lambda item: item.id):
        lines += ["[[leds]]", f"id = {led.id}", f"position = {_toml_value(led.position_world_m)}",
                  f"radius = {led.radius_m!r}", f"frequency = {led.frequency_hz!r}"]
        if led.position_sigma_m > 0:
            lines.append(f"position_sigma = {led.position_sigma_m!r}")
        lines.append("")
    for robot in scenario.robots:
        lines += ["[[robots]]", f"name = {_toml_value(robot.name)}"]
        if robot.camera != default:
            lines += ["[robots.camera]", *_camera_lines(robot.camera, "robots.camera")]
        rel = robot.initial_relative_pose
        if rel is not None:
            lines += ["[robots.initial_relative_pose]",
                      f"reference = {_toml_value(rel.reference)}",
                      f"translation = {_toml_value(rel.translation_m)}",
                      f"quaternion = {_toml_value(rel.quat_xyzw)}",
                      f"sigma = {_toml_value(rel.sigma)}"]
        lines.append("")
    for key, settings in (("noise", scenario.noise), ("solver", scenario.solver),
                          ("simulation", scenario.simulation)):
        changed = [(f.name, getattr(settings, f.name)) for f in dataclasses.fields(settings)
                   if getattr(settings, f.name) != getattr(type(settings)(), f.name)]
        if changed:
            lines += [f"[{key}]", *(f"{name} = {_toml_value(v)}" for name, v in changed), ""]
    return "\n".join(lines)


def _camera_lines(camera: Camera, where: str) -> list[str]:
    out = [f"width = {camera.width}", f"height = {camera.height}", f"fx = {camera.fx!r}",
           f"fy = {camera.fy!r}", f"cx = {camera.cx!r}", f"cy = {camera.cy!r}",
           f"distortion = {_toml_value(camera.distortion)}",
           f"row_time = {camera.row_time_s!r}", f"exposure = {camera.exposure_s!r}",
           f"[{where}.extrinsic]",
           f"translation = {_toml_value(camera.translation_base_camera_m)}",
           f"quaternion = {_toml_value(camera.quat_base_camera_xyzw)}"]
    if any(s > 0 for s in camera.extrinsic_sigma):
        out.append(f"sigma = {_toml_value(camera.extrinsic_sigma)}")
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(float(value)) if isinstance(value, float) else repr(value)
