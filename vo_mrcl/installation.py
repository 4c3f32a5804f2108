"""What a real installation gets wrong: the LED map and each camera's mounting.

The paper (eqs. 1-5) takes the LED map as exact and puts the camera on the robot's axis looking
straight up. Here both may be off, with 1-sigma priors from the scenario:

- each LED's horizontal position (``[[leds]] position_sigma``): a surveyed map is a few
  centimetres off per LED;
- each robot's camera mounting (``[camera.extrinsic] sigma``): the horizontal offset (x, y in
  ``base_footprint``) and the tilt (roll, pitch about the base's x and y axes), applied as
  ``R_base_camera = R_tilt(roll, pitch) @ R_nominal`` with ``R_tilt = Rx(roll) @ Ry(pitch)``.

:class:`Installation` holds the parameters the graph estimates, as corrections to the
scenario (all zero at the start = the scenario as given); :func:`mounted_camera` is the one
place a mounting correction becomes a camera, for the estimator and the simulator alike.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.factors import tilt_rotation
from vo_mrcl.geometry import FloatArray, float4, rotation_to_quat
from vo_mrcl.scenario import Camera, Scenario

MOUNT_TERMS = ("offset_x_m", "offset_y_m", "roll_rad", "pitch_rad")


def mounted_camera(camera: Camera, mount: FloatArray) -> Camera:
    """``camera`` with its extrinsic corrected by ``mount`` = (dx, dy, roll, pitch): the
    translation moved by (dx, dy) in the base frame and the rotation tilted by R_tilt."""
    dx, dy, roll, pitch = (float(v) for v in mount)
    tx, ty, tz = camera.translation_base_camera_m
    R = tilt_rotation(roll, pitch) @ camera.T_base_camera[:3, :3]
    q = rotation_to_quat(R)
    return dataclasses.replace(camera, translation_base_camera_m=(tx + dx, ty + dy, tz),
                               quat_base_camera_xyzw=float4(q))


@dataclass
class Installation:
    """The calibration parameters of one problem: which LEDs and robots have priors, their
    prior sigmas and the current corrections.

    ``led_ids`` (L,) with ``led_sigma_m`` (L,) and ``led_shift_m`` (L, 2); ``robots`` (R,) with
    ``mount_sigma`` (R, 4) and ``mount`` (R, 4) in :data:`MOUNT_TERMS` order. Parameter vector
    order: the LEDs' (x, y), then the robots' four mounting terms.
    """

    led_ids: list[int] = field(default_factory=list)
    led_sigma_m: FloatArray = field(default_factory=lambda: np.zeros(0))
    led_shift_m: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    robots: list[str] = field(default_factory=list)
    mount_sigma: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    mount: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    # The scenario's geometry the corrections apply to: the LED map by id and each robot's
    # camera as the observations have it.
    map_world_m: dict[int, FloatArray] = field(default_factory=dict)
    map_cameras: dict[str, Camera] = field(default_factory=dict)
    # Directions with less data information than this many times the prior's are not
    # estimated ([graph] installation_min_information).
    min_information: float = 99.0

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> Installation:
        """The parameters the scenario's priors ask for: LEDs with ``position_sigma`` > 0 and
        robots whose extrinsic ``sigma`` has a nonzero entry (its zero entries stay fixed)."""
        leds = [led for led in sorted(scenario.leds.values(), key=lambda item: item.id)
                if led.position_sigma_m > 0]
        robots = [r for r in scenario.robots if any(s > 0 for s in r.camera.extrinsic_sigma)]
        return cls(led_ids=[led.id for led in leds],
                   led_sigma_m=np.array([led.position_sigma_m for led in leds], float),
                   led_shift_m=np.zeros((len(leds), 2)),
                   robots=[r.name for r in robots],
                   mount_sigma=np.array([r.camera.extrinsic_sigma for r in robots],
                                        float).reshape(-1, 4),
                   mount=np.zeros((len(robots), 4)),
                   map_world_m={i: np.array(led.position_world_m, float)
                                for i, led in scenario.leds.items()},
                   map_cameras={r.name: r.camera for r in scenario.robots},
                   min_information=scenario.graph.installation_min_information)

    @property
    def enabled(self) -> bool:
        return bool(self.led_ids or self.robots)

    @property
    def size(self) -> int:
        return 2 * len(self.led_ids) + 4 * len(self.robots)

    def led_column(self, led_id: int) -> int | None:
        """First column of LED ``led_id``'s (x, y) in the parameter vector, None if fixed."""
        return 2 * self.led_ids.index(led_id) if led_id in self.led_ids else None

    def led_columns(self, led_ids: NDArray[np.int64]) -> NDArray[np.int64]:
        """First columns (M,) of the LEDs of measurements ``led_ids`` (M,); -1 where fixed."""
        column = {led_id: 2 * k for k, led_id in enumerate(self.led_ids)}
        return np.array([column.get(int(i), -1) for i in led_ids], np.int64)

    def mount_column(self, robot: str) -> int | None:
        """First column of robot ``robot``'s mounting terms, None if fixed."""
        if robot not in self.robots:
            return None
        return 2 * len(self.led_ids) + 4 * self.robots.index(robot)

    @property
    def free(self) -> NDArray[np.bool_]:
        """Which parameters (P,) are estimated: those with a prior sigma > 0."""
        return self.prior_sigma > 0

    @property
    def prior_sigma(self) -> FloatArray:
        """1-sigma (P,) of every parameter's prior; 0 for a term the scenario fixes."""
        return np.concatenate([np.repeat(self.led_sigma_m, 2), self.mount_sigma.ravel()])

    @property
    def vector(self) -> FloatArray:
        """The current corrections (P,)."""
        return np.concatenate([self.led_shift_m.ravel(), self.mount.ravel()])

    def add(self, step: FloatArray) -> None:
        """Apply a step (P,) to the corrections; terms with a zero prior sigma stay fixed."""
        step = np.where(self.prior_sigma > 0, np.asarray(step, float), 0.0)
        n = 2 * len(self.led_ids)
        self.led_shift_m = self.led_shift_m + step[:n].reshape(-1, 2)
        self.mount = self.mount + step[n:].reshape(-1, 4)

    def led_world_m(self, led_id: int) -> FloatArray:
        """The corrected world position (3,) of LED ``led_id``."""
        out = np.array(self.map_world_m[led_id], float)
        col = self.led_column(led_id)
        if col is not None:
            out[:2] += self.led_shift_m[col // 2]
        return out

    def led_rows_world_m(self, led_ids: NDArray[np.int64]) -> FloatArray:
        """Corrected world positions (M, 3) of measurements of LEDs ``led_ids`` (M,)."""
        table = {int(i): self.led_world_m(int(i)) for i in np.unique(led_ids)}
        return np.array([table[int(i)] for i in led_ids], float).reshape(-1, 3)

    def robot_mount(self, robot: str) -> FloatArray:
        """Robot ``robot``'s current mounting correction (4,), zeros if it is fixed."""
        return self.mount[self.robots.index(robot)] if robot in self.robots else np.zeros(4)

    def camera(self, robot: str) -> Camera:
        """Robot ``robot``'s corrected camera."""
        base = self.map_cameras[robot]
        if robot not in self.robots:
            return base
        return mounted_camera(base, self.robot_mount(robot))


def mount_of(nominal: Camera, actual: Camera) -> FloatArray:
    """The mounting correction (dx, dy, roll, pitch) that turns ``nominal`` into ``actual``
    (the inverse of :func:`mounted_camera`, for scoring against a simulation's truth)."""
    R = actual.T_base_camera[:3, :3] @ nominal.T_base_camera[:3, :3].T  # = Rx(roll) Ry(pitch)
    pitch = float(np.arcsin(np.clip(R[0, 2], -1.0, 1.0)))
    roll = float(np.arctan2(-R[1, 2], R[2, 2]))
    d = np.subtract(actual.translation_base_camera_m, nominal.translation_base_camera_m)
    return np.array([d[0], d[1], roll, pitch])


def without_priors(scenario: Scenario) -> Scenario:
    """``scenario`` with every installation prior set to 0 (the map and mountings exact)."""
    leds = {i: dataclasses.replace(led, position_sigma_m=0.0) for i, led in scenario.leds.items()}
    robots = tuple(dataclasses.replace(r, camera=dataclasses.replace(
        r.camera, extrinsic_sigma=(0.0, 0.0, 0.0, 0.0))) for r in scenario.robots)
    return dataclasses.replace(scenario, leds=leds, robots=robots)


# --- observability and the report ----------------------------------------------------------------

# A parameter is observable from a log when the data shrink its prior's 1-sigma to at most this
# fraction (the data carry at least 99 times the prior's information about it).
OBSERVABLE_SIGMA_RATIO = 0.05
NOT_OBSERVABLE = "not observable from this log"


@dataclass(frozen=True)
class Directions:
    """The installation's data information in prior units: S~ = D S D = V diag(ratio) V', with
    D the prior sigmas (P,) and S the data information of the parameters (P, P) with every
    other unknown (poses, odometry calibration) eliminated; ``ratio`` (P,) is each direction's
    data-to-prior information ratio, ``V`` (P, P) the directions (columns)."""

    sigma: FloatArray
    ratio: FloatArray
    V: FloatArray

    @classmethod
    def of(cls, schur: FloatArray, n_other: int, sigma: FloatArray) -> Directions:
        """From the calibration system ``schur`` (with priors) whose last P unknowns are the
        installation's free parameters with prior sigmas ``sigma``."""
        n = n_other
        D = np.asarray(sigma, float)
        S = schur[n:, n:] - np.diag(D ** -2.0)
        if n:
            S = S - schur[n:, :n] @ np.linalg.solve(schur[:n, :n], schur[:n, n:])
        ratio, V = np.linalg.eigh(D[:, None] * S * D[None, :])
        return cls(D, np.maximum(ratio, 0.0), V)

    def estimated(self, min_information: float) -> NDArray[np.bool_]:
        """Which directions are estimated: those with a data-to-prior information ratio of
        at least ``min_information``; the others keep their values instead of following the
        noise."""
        return self.ratio >= min_information

    def covariance(self, min_information: float) -> FloatArray:
        """Covariance (P, P) of the parameters as estimated: the posterior along the estimated
        directions, the prior along the others (which are held)."""
        shrink = np.where(self.estimated(min_information), 1.0 / (1.0 + self.ratio), 1.0)
        return (self.sigma[:, None] * self.V) @ np.diag(shrink) @ (self.V.T * self.sigma)


def observable_step(schur: FloatArray, rhs: FloatArray, n_other: int, sigma: FloatArray,
                    min_information: float) -> FloatArray:
    """Gauss-Newton step (n_other + P,) of the calibration system ``schur`` (with priors) and
    ``rhs``, whose last P unknowns are installation parameters with prior sigmas ``sigma``
    (P,), restricted to the directions the data inform at least ``min_information`` times
    as much as the prior (:class:`Directions`): along the others (the map's datum, a tilt
    and an offset that LEDs at one height cannot tell apart) the parameters keep their
    values."""
    n = n_other
    d = Directions.of(schur, n, sigma)
    V = d.V[:, d.estimated(min_information)]
    T = np.zeros((len(rhs), n + V.shape[1]))
    T[:n, :n] = np.eye(n)
    T[n:, n:] = d.sigma[:, None] * V
    return T @ np.linalg.solve(T.T @ schur @ T, T.T @ rhs)


def map_gauge(inst: Installation) -> FloatArray:
    """Directions (P, 3) in the parameters that move every estimated LED rigidly (x, y, and a
    turn about their centroid): the map's datum, which no log observes when every LED of the
    map is estimated (moving all LEDs and all robots together changes no measurement)."""
    G = np.zeros((inst.size, 3))
    if not inst.led_ids or len(inst.led_ids) < len(inst.map_world_m):
        return G[:, :0]
    xy = np.array([inst.map_world_m[i][:2] for i in inst.led_ids])
    c = xy - xy.mean(0)
    G[0:2 * len(xy):2, 0] = 1.0
    G[1:2 * len(xy):2, 1] = 1.0
    G[0:2 * len(xy):2, 2] = -c[:, 1]
    G[1:2 * len(xy):2, 2] = c[:, 0]
    return G


def relative_to_datum(cov: FloatArray, prior_var: FloatArray, G: FloatArray) -> FloatArray:
    """``cov`` (P, P) of the parameters after removing the rigid map motion that best fits them
    (weighted by the prior information ``1 / prior_var``): M cov M' with
    M = I - G (G' W G)^-1 G' W. Unchanged when there is no datum (``G`` has no columns)."""
    if G.shape[1] == 0:
        return cov
    W = np.diag(np.where(prior_var > 0, 1.0 / np.where(prior_var > 0, prior_var, 1.0), 0.0))
    M = np.eye(len(cov)) - G @ np.linalg.solve(G.T @ W @ G, G.T @ W)
    return M @ cov @ M.T


def observability(inst: Installation, P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Sigma ratio (P,) of every parameter as estimated (covariance ``P``, every parameter) to
    its prior (NaN for fixed ones), and whether each is observable (P,): ratio at most
    :data:`OBSERVABLE_SIGMA_RATIO`. A parameter with a part along a held direction keeps that
    part's prior uncertainty, so it is observable only when the data determine it alone, not
    just a combination with others. LED positions are judged relative to the map's datum
    (:func:`map_gauge`): what a log can fix is the map's shape, not where it lies."""
    free = inst.free
    prior_var = inst.prior_sigma ** 2
    G = map_gauge(inst)
    post = np.diag(relative_to_datum(P, prior_var, G))
    prior = np.diag(relative_to_datum(np.diag(prior_var), prior_var, G))
    ratio = np.full(inst.size, np.nan)
    ok = free & (prior > 1e-6 * np.maximum(prior_var, 1e-300))
    ratio[ok] = np.sqrt(np.maximum(post[ok], 0.0) / prior[ok])
    return ratio, np.nan_to_num(ratio, nan=np.inf) <= OBSERVABLE_SIGMA_RATIO


def installation_report(inst: Installation, schur: FloatArray, n_other: int) -> dict:
    """Every estimated LED and camera mounting from the calibration system ``schur`` (its
    last unknowns the installation's free parameters): estimate, covariance as estimated,
    shift from the scenario, prior sigma, sigma ratio to the prior and the verdict
    (``observable``, with :data:`NOT_OBSERVABLE` as the reason where the log does not
    determine it)."""
    directions = Directions.of(schur, n_other, inst.prior_sigma[inst.free])
    free = inst.free
    P = np.zeros((inst.size, inst.size))
    P[np.ix_(free, free)] = directions.covariance(inst.min_information)
    ratio, observable = observability(inst, P)
    leds = []
    for k, led_id in enumerate(inst.led_ids):
        s = slice(2 * k, 2 * k + 2)
        leds.append({
            "id": led_id, "map_m": inst.map_world_m[led_id].tolist(),
            "estimate_m": inst.led_world_m(led_id).tolist(),
            "shift_m": inst.led_shift_m[k].tolist(), "covariance_m2": P[s, s].tolist(),
            "prior_sigma_m": float(inst.led_sigma_m[k]),
            "sigma_ratio": ratio[s].tolist(), "observable": bool(np.all(observable[s])),
            "reason": "" if np.all(observable[s]) else NOT_OBSERVABLE})
    cameras = []
    for k, robot in enumerate(inst.robots):
        c = 2 * len(inst.led_ids) + 4 * k
        s = slice(c, c + 4)
        cameras.append({
            "robot": robot, "terms": list(MOUNT_TERMS),
            "offset_m": inst.mount[k, :2].tolist(), "tilt_rad": inst.mount[k, 2:].tolist(),
            "tilt_deg": np.degrees(inst.mount[k, 2:]).tolist(), "covariance": P[s, s].tolist(),
            "prior_sigma": inst.mount_sigma[k].tolist(), "sigma_ratio": ratio[s].tolist(),
            "observable": [bool(v) for v in observable[s]],
            "reason": [("" if o else NOT_OBSERVABLE) if f else "fixed by the scenario"
                       for o, f in zip(observable[s], free[s], strict=True)]})
    return {"leds": leds, "cameras": cameras}


def scenario_from_report(scenario: Scenario, report: dict) -> Scenario:
    """``scenario`` corrected by an installation report (:func:`installation_report`): every
    estimated LED position and camera mounting takes its estimate and, as its new prior sigma,
    its sigma as estimated (the prior's where the log did not inform it), so another log can
    refine the result. Terms the scenario fixed stay fixed."""
    leds = dict(scenario.leds)
    for row in report.get("leds", []):
        led = leds.get(int(row["id"]))
        if led is None:
            continue
        x, y = row["estimate_m"][:2]
        sigma = float(np.sqrt(np.max(np.diag(np.array(row["covariance_m2"])))))
        leds[led.id] = dataclasses.replace(
            led, position_world_m=(float(x), float(y), led.position_world_m[2]),
            position_sigma_m=sigma)
    robots = list(scenario.robots)
    for row in report.get("cameras", []):
        k = next(i for i, r in enumerate(robots) if r.name == row["robot"])
        mount_sigma = np.sqrt(np.maximum(np.diag(np.array(row["covariance"])), 0.0))
        camera = mounted_camera(robots[k].camera, np.r_[row["offset_m"], row["tilt_rad"]])
        robots[k] = dataclasses.replace(robots[k], camera=dataclasses.replace(
            camera, extrinsic_sigma=float4(mount_sigma)))
    return dataclasses.replace(scenario, leds=leds, robots=tuple(robots))
