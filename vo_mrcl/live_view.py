"""The Foxglove live view of ``vo-mrcl live --foxglove-port``: a Foxglove WebSocket server
(Foxglove SDK) showing the LED map, each robot's estimate with its covariance ellipse, and
its recent path, in ``world``.

Channels: ``/vo_mrcl/scene`` (``foxglove.SceneUpdate``: LEDs, robots, 2-sigma ellipses, paths,
once a second) and ``/<robot>/pose`` (``foxglove.PoseInFrame`` as JSON, at every estimate).
The server listens on loopback unless another host is given.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import foxglove
import numpy as np
from foxglove.channels import SceneUpdateChannel
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from vo_mrcl.live import WORLD
from vo_mrcl.ros2_zenoh import LiveError
from vo_mrcl.scenario import Scenario
from vo_mrcl.streaming import PoseEstimate

SCENE_TOPIC = "/vo_mrcl/scene"
ELLIPSE_SIGMAS = 2.0  # the covariance ellipse drawn at this many sigmas
_POSE_SCHEMA = {
    "type": "object", "title": "foxglove.PoseInFrame",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                        "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {
            "position": {"type": "object", "properties": {
                k: {"type": "number"} for k in "xyz"}},
            "orientation": {"type": "object", "properties": {
                k: {"type": "number"} for k in "xyzw"}}}},
    },
}
_LED_COLOR = Color(r=1.0, g=0.85, b=0.2, a=1.0)
_ROBOT_RGB = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
              (0.58, 0.4, 0.74)]


def _stamp(stamp_ns: int) -> Timestamp:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return Timestamp(sec, nsec)


def _yaw_quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def ellipse_of(covariance: object) -> tuple[float, float, float] | None:
    """(major, minor diameters in m, angle of the major axis in rad) of the x-y block of a
    3x3 covariance at :data:`ELLIPSE_SIGMAS`; None when it is unknown."""
    cov = np.asarray(covariance, float).reshape(3, 3)[:2, :2]
    if not np.all(np.isfinite(cov)):
        return None
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    values = np.clip(values, 0.0, None)
    major = vectors[:, 1]
    return (2 * ELLIPSE_SIGMAS * math.sqrt(values[1]), 2 * ELLIPSE_SIGMAS * math.sqrt(values[0]),
            math.atan2(major[1], major[0]))


class LiveView:
    """A Foxglove WebSocket server fed by :class:`vo_mrcl.live.Live`."""

    def __init__(self, scenario: Scenario, port: int, host: str = "127.0.0.1") -> None:
        self.scenario = scenario
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name="vo_mrcl live", host=host, port=port,
                                            context=self.context)
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=self.context)
        self.poses = {r.name: foxglove.Channel(f"/{r.name}/pose", schema=_POSE_SCHEMA,
                                               message_encoding="json", context=self.context)
                      for r in scenario.robots}
        self.colors = {r.name: _ROBOT_RGB[k % len(_ROBOT_RGB)]
                       for k, r in enumerate(scenario.robots)}

    @property
    def port(self) -> int:
        return self.server.port

    def on_estimate(self, est: PoseEstimate) -> None:
        """One estimate as a PoseInFrame on ``/<robot>/pose``."""
        sec, nsec = divmod(est.stamp_ns, 1_000_000_000)
        half = 0.5 * est.yaw_rad
        self.poses[est.robot].log({
            "timestamp": {"sec": sec, "nsec": nsec}, "frame_id": WORLD,
            "pose": {"position": {"x": est.x_m, "y": est.y_m, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half),
                                     "w": math.cos(half)}}},
            log_time=est.stamp_ns)

    def on_periodic(self, paths: Mapping[str, Iterable[PoseEstimate]], stamp_ns: int) -> None:
        """The whole scene: LEDs, and each robot's latest pose, ellipse and path."""
        entities = [self._leds(stamp_ns)]
        for robot, estimates in paths.items():
            poses = list(estimates)
            if poses:
                entities.append(self._robot(robot, poses, stamp_ns))
        self.scene.log(SceneUpdate(entities=entities), log_time=stamp_ns)

    def _leds(self, stamp_ns: int) -> SceneEntity:
        spheres, texts = [], []
        for led in self.scenario.leds.values():
            x, y, z = led.position_world_m
            d = 2 * led.radius_m
            spheres.append(SpherePrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z),
                                                     orientation=_yaw_quat(0.0)),
                                           size=Vector3(x=d, y=d, z=0.02), color=_LED_COLOR))
            texts.append(TextPrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z + 0.1),
                                                 orientation=_yaw_quat(0.0)),
                                       billboard=True, font_size=14.0, scale_invariant=True,
                                       color=_LED_COLOR, text=f"LED {led.id}"))
        return SceneEntity(timestamp=_stamp(stamp_ns), frame_id=WORLD, id="leds",
                           spheres=spheres, texts=texts)

    def _robot(self, robot: str, poses: list[PoseEstimate], stamp_ns: int) -> SceneEntity:
        last, (r, g, b) = poses[-1], self.colors[robot]
        color = Color(r=r, g=g, b=b, a=1.0)
        where = Pose(position=Vector3(x=last.x_m, y=last.y_m, z=0.0),
                     orientation=_yaw_quat(last.yaw_rad))
        arrows = [ArrowPrimitive(pose=where, shaft_length=0.2, shaft_diameter=0.04,
                                 head_length=0.08, head_diameter=0.1, color=color)]
        spheres = []
        ellipse = ellipse_of(last.covariance)
        if ellipse is not None:
            major, minor, angle = ellipse
            spheres.append(SpherePrimitive(
                pose=Pose(position=Vector3(x=last.x_m, y=last.y_m, z=0.0),
                          orientation=_yaw_quat(angle)),
                size=Vector3(x=max(major, 1e-3), y=max(minor, 1e-3), z=0.005),
                color=Color(r=r, g=g, b=b, a=0.35)))
        line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=2.0,
                             scale_invariant=True, color=color,
                             points=[Point3(x=p.x_m, y=p.y_m, z=0.0) for p in poses])
        return SceneEntity(timestamp=_stamp(stamp_ns), frame_id=WORLD, id=robot,
                           arrows=arrows, spheres=spheres, lines=[line])

    def close(self) -> None:
        self.server.stop()


def open_view(scenario: Scenario, port: int, host: str = "127.0.0.1") -> LiveView:
    """A :class:`LiveView`; a port in use is a :class:`LiveError`."""
    try:
        return LiveView(scenario, port, host)
    except (RuntimeError, OSError) as err:
        raise LiveError(f"--foxglove-port {port}: cannot serve the live view ({err}); choose "
                        "a free port") from err
