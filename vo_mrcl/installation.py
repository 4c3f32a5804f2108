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

from vo_mrcl.factors import tilt_rotation
from vo_mrcl.geometry import FloatArray, rotation_to_quat
from vo_mrcl.scenario import Camera, Scenario

MOUNT_TERMS = ("offset_x_m", "offset_y_m", "roll_rad", "pitch_rad")
LED_TERMS = ("x_m", "y_m")


def mounted_camera(camera: Camera, mount: FloatArray) -> Camera:
    """``camera`` with its extrinsic corrected by ``mount`` = (dx, dy, roll, pitch): the
    translation moved by (dx, dy) in the base frame and the rotation tilted by R_tilt."""
    dx, dy, roll, pitch = (float(v) for v in mount)
    tx, ty, tz = camera.translation_base_camera_m
    R = tilt_rotation(roll, pitch) @ camera.T_base_camera[:3, :3]
    q = rotation_to_quat(R)
    return dataclasses.replace(camera, translation_base_camera_m=(tx + dx, ty + dy, tz),
                               quat_base_camera_xyzw=tuple(float(v) for v in q))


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
                   mount=np.zeros((len(robots), 4)))

    @property
    def enabled(self) -> bool:
        return bool(self.led_ids or self.robots)

    @property
    def size(self) -> int:
        return 2 * len(self.led_ids) + 4 * len(self.robots)

    def led_column(self, led_id: int) -> int | None:
        """First column of LED ``led_id``'s (x, y) in the parameter vector, None if fixed."""
        return 2 * self.led_ids.index(led_id) if led_id in self.led_ids else None

    def mount_column(self, robot: str) -> int | None:
        """First column of robot ``robot``'s mounting terms, None if fixed."""
        if robot not in self.robots:
            return None
        return 2 * len(self.led_ids) + 4 * self.robots.index(robot)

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

    def led_world_m(self, led_id: int, nominal_m: FloatArray) -> FloatArray:
        """The corrected world position (3,) of an LED whose map position is ``nominal_m``."""
        out = np.array(nominal_m, float)
        col = self.led_column(led_id)
        if col is not None:
            out[:2] += self.led_shift_m[col // 2]
        return out

    def camera(self, robot: str, nominal: Camera) -> Camera:
        """Robot ``robot``'s corrected camera (``nominal`` if its mounting is fixed)."""
        col = self.mount_column(robot)
        if col is None:
            return nominal
        return mounted_camera(nominal, self.mount[self.robots.index(robot)])

    def corrected_scenario(self, scenario: Scenario) -> Scenario:
        """``scenario`` with the estimated LED positions and camera mountings written in (the
        priors kept, so the corrected scenario can be refined by another log)."""
        leds = {i: dataclasses.replace(led, position_world_m=tuple(
            float(v) for v in self.led_world_m(i, led.position_world_m)))
            for i, led in scenario.leds.items()}
        robots = tuple(dataclasses.replace(r, camera=self.camera(r.name, r.camera))
                       for r in scenario.robots)
        return dataclasses.replace(scenario, leds=leds, robots=robots)
