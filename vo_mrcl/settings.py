"""Settings by stage: one small frozen dataclass per optional table of the scenario.

Each table's keys and defaults are the fields of its class (:data:`SECTIONS`): adding a field is
all it takes to add a setting. String settings must be one of :data:`CHOICES`, bounded numbers
inside :data:`BOUNDS` and ordered lists pass :data:`ORDERED`; :mod:`vo_mrcl.scenario` checks them
at load time. A setting several stages use lives in one table only, named in each class's
docstring: the graph's table holds the node rate, the robust kernel and the gates, which the
online estimator (iSAM2 on the same graph) and the EKF (the graph's forward seed) read there.

The flat ``[solver]`` table of older scenarios maps onto the stages through :data:`SOLVER_KEYS`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

from vo_mrcl.errors import FrontEndError


@dataclass(frozen=True)
class NoiseSettings:
    """Measurement noise every estimator assumes (``[noise]``).

    The batch graph re-estimates the odometry terms from the data unless ``[graph]
    odometry_noise_rounds = 0``; the robust kernel and the gates are ``[graph]`` settings.
    """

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
class GraphSettings:
    """The factor graph and its batch solve (``[graph]``).

    Home of the settings the estimators share: the node rate, the LED factors' robust kernel
    (``robust_kernel``, ``robust_k``), the chi-square gate of innovations
    (``gate_probability``), the footprint gate (``gate_distance_m``) and the LM iterations.
    The online estimator runs iSAM2 on this graph and the EKF estimates at its nodes with its
    gate, so ``[online]`` and ``[ekf]`` do not repeat them.
    """

    node_rate_hz: float = 10.0  # node rate for logs without camera frames (online, EKF too)
    robust_kernel: str = "huber"  # huber | cauchy | none (online too)
    robust_k: float = 1.345  # kernel width in sigmas (online too)
    robust_k_from_data: bool = True  # huber: each robot's width from its outliers' share
    gate_probability: float = 0.999  # chi-square gate of innovations (online, EKF too)
    gate_sigma: float = 5.0  # reject LED residuals above this many sigmas at the solution
    gate_distance_m: float = 0.5  # footprint this far from its LED: reject (online too)
    lm_max_iterations: int = 50  # Levenberg-Marquardt iterations per round (online too)
    calibration_rounds: int = 1  # solve/refit rounds of the odometry calibration (0 = off)
    estimate_time_offset: bool = True  # estimate and remove camera clock offsets
    odometry_noise_rounds: int = 2  # rounds re-estimating each robot's [noise] (0: as given)
    # LED positions and camera mountings with priors are estimated along the directions where
    # the log carries at least this many times the prior's information (lower, e.g. 9, where
    # only the initial relative poses tie the LEDs together, as in the paper's setup)
    installation_min_information: float = 99.0


@dataclass(frozen=True)
class OnlineSettings:
    """The online estimator, iSAM2 on the graph (``[online]``); kernel, gates, node rate and LM
    iterations are ``[graph]`` settings."""

    fixed_lag_s: float = 60.0  # the smoothing window (s); 0 = full iSAM2, no window
    calibration_period_s: float = 30.0  # refit the odometry calibration this often (0 = off)
    # with each refit, re-estimate each robot's odometry noise (false: [noise] as given)
    estimate_odometry_noise: bool = True


@dataclass(frozen=True)
class EkfSettings:
    """The EKF over all robots (``[ekf]``): the graph's forward seed and a filter baseline. It has
    no settings of its own: it estimates at ``[graph] node_rate_hz`` and gates with ``[graph]
    gate_probability``, so the LEDs it accepts are the ones the graph starts from."""


@dataclass(frozen=True)
class ClosedFormSettings:
    """The paper's closed form, eqs. 1-15 (``[closed_form]``)."""

    pairing_tolerance_s: float = 0.05  # max time between paired observations
    timing: str = "image"  # odometry at the image stamp (paper) | at the LED's pixel row
    depth: str = "radius"  # LED depth from its image radius, eq. 3 | from the map height


@dataclass(frozen=True)
class FrontEndSettings:
    """The LED front end, images to LED observations (``[frontend]``); the defaults are what
    the benchmark measures. Values are checked against :data:`BOUNDS` on construction."""

    subsample: int = 0  # ROI search subsampling factor; 0 = from the smallest expected LED
    max_subsample: int = 8
    min_contrast_dn: float = 20.0  # LED plateau above background, grey levels
    threshold_sigma: float = 8.0  # binarization threshold in background noise sigmas
    min_radius_px: float = 3.0  # smaller blobs are not LEDs
    min_fill: float = 0.35  # closed blob area / area of its bounding ellipse (disk template)
    border_margin_px: float = 0.0  # fitted rim this far inside the outer pixel centres (rule 8)
    lit_level: float = 0.75  # rows at least this lit (of the envelope) give chords
    stripe_floor: float = 0.03  # lit/dark split of the row profile, fraction of the contrast
    period_tolerance: float = 0.06  # relative period error accepted for an ID
    period_sigma_floor: float = 0.01  # relative period sigma never believed below this
    min_id_confidence: float = 0.9  # below this the LED is reported with led_id = 0
    min_period_chi2: float = 16.0  # cost of the runner-up LED's period fit, residual variances
    radius_height_tolerance: float = 0.15  # eq. (3) vs map height, relative
    pixel_sigma_floor_px: float = 0.005  # added to the fit sigma (calibrated on simulated images)
    saturated_dn: float = 250.0  # a band mean at least this is clipped (uint8 images)
    row_time_min_leds: int = 3  # decoded LEDs before a measured row time replaces the camera's

    def __post_init__(self) -> None:
        for f in fields(self):
            bound = BOUNDS.get(f"frontend.{f.name}")
            value = getattr(self, f.name)
            if bound is not None and not bound.holds(value):
                raise FrontEndError(f"FrontEndSettings.{f.name} = {value!r} is out of range; "
                                    f"give a value {bound.describe()}")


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


# Every optional settings table: its name in the TOML (and on the Scenario) and its class.
SECTIONS: dict[str, type] = {
    "noise": NoiseSettings,
    "graph": GraphSettings,
    "online": OnlineSettings,
    "ekf": EkfSettings,
    "closed_form": ClosedFormSettings,
    "frontend": FrontEndSettings,
    "simulation": SimulationSettings,
}
# Tables where an unknown key is an error. [simulation] only warns: estimators never read it,
# so a log simulated with a misspelt key still gives estimates.
STRICT = frozenset(SECTIONS) - {"simulation"}

# The flat [solver] table of older scenarios: each key's table and name there.
SOLVER_KEYS: dict[str, tuple[str, str]] = {
    **{name: ("graph", name) for name in (
        "node_rate_hz", "robust_kernel", "robust_k", "robust_k_from_data", "gate_probability",
        "gate_sigma", "gate_distance_m", "lm_max_iterations", "calibration_rounds",
        "estimate_time_offset", "odometry_noise_rounds", "installation_min_information")},
    "fixed_lag_s": ("online", "fixed_lag_s"),
    "online_calibration_period_s": ("online", "calibration_period_s"),
    "pairing_tolerance_s": ("closed_form", "pairing_tolerance_s"),
    "closed_form_timing": ("closed_form", "timing"),
    "closed_form_depth": ("closed_form", "depth"),
}


# --- allowed values ----------------------------------------------------------------------------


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
PROBABILITY = Bound(0.0, 1.0, low_inclusive=False, high_inclusive=False)  # (0, 1)
UNIT = Bound(0.0, 1.0)  # [0, 1]
RELATIVE_ERROR = Bound(-1.0, low_inclusive=False)  # a radius or length scale stays positive

# String settings ("table.key") and their allowed values. robust_kernel is compared without
# case, as the graph reads it; the others exactly.
CHOICES: dict[str, tuple[str, ...]] = {
    "graph.robust_kernel": ("huber", "cauchy", "none"),
    "closed_form.timing": ("image", "pixel"),
    "closed_form.depth": ("radius", "height"),
    "simulation.protocol": ("static", "moving"),
    "simulation.heading_source": ("wheels", "gyro"),
    "simulation.moving_region": ("led", "arena"),
}
CASE_INSENSITIVE = frozenset({"graph.robust_kernel"})

# Number settings ("table.key") with a range outside which they mean nothing.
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
    "graph.node_rate_hz": POSITIVE,
    "graph.robust_k": POSITIVE,
    "graph.gate_probability": PROBABILITY,
    "graph.gate_sigma": POSITIVE,
    "graph.gate_distance_m": POSITIVE,
    "graph.lm_max_iterations": AT_LEAST_ONE,
    "graph.calibration_rounds": NON_NEGATIVE,
    "graph.odometry_noise_rounds": NON_NEGATIVE,
    "graph.installation_min_information": NON_NEGATIVE,
    "online.fixed_lag_s": NON_NEGATIVE,
    "online.calibration_period_s": NON_NEGATIVE,
    "closed_form.pairing_tolerance_s": NON_NEGATIVE,
    "frontend.subsample": NON_NEGATIVE,
    "frontend.max_subsample": AT_LEAST_ONE,
    "frontend.min_contrast_dn": POSITIVE,
    "frontend.threshold_sigma": POSITIVE,
    "frontend.min_radius_px": POSITIVE,
    "frontend.min_fill": Bound(0.0, 1.0, low_inclusive=False),
    "frontend.border_margin_px": NON_NEGATIVE,
    "frontend.lit_level": Bound(0.5, 1.0, low_inclusive=False, high_inclusive=False),
    "frontend.stripe_floor": Bound(0.0, 0.5, low_inclusive=False, high_inclusive=False),
    "frontend.period_tolerance": Bound(0.0, 0.5, low_inclusive=False, high_inclusive=False),
    "frontend.period_sigma_floor": POSITIVE,
    "frontend.min_id_confidence": UNIT,
    "frontend.min_period_chi2": NON_NEGATIVE,
    "frontend.radius_height_tolerance": POSITIVE,
    "frontend.pixel_sigma_floor_px": NON_NEGATIVE,
    "frontend.saturated_dn": POSITIVE,
    "frontend.row_time_min_leds": AT_LEAST_ONE,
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

# List settings ("table.key") whose entries must be ordered: (test, what it needs).
ORDERED: dict[str, tuple[Callable[[tuple[float, ...]], bool], str]] = {
    "simulation.excursion_s": (lambda v: 0.0 <= v[0] <= v[1], "0 <= min <= max"),
    "simulation.arena_m": (lambda v: v[0] < v[2] and v[1] < v[3],
                           "x_min < x_max and y_min < y_max"),
}
