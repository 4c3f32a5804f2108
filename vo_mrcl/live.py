"""``vo-mrcl live``: the estimator on a live fleet, over Zenoh as ROS 2's ``rmw_zenoh`` does it.

Each robot's ``/<robot>/odom`` and ``/<robot>/led`` arrive on Zenoh threads, which only queue
them; one loop takes them in arrival order, one at a time: it drops duplicates (the same
payload again), decodes (a malformed payload is counted and reported once per topic, never
fatal), feeds the estimator, publishes ``/<robot>/estimate`` (PoseWithCovarianceStamped in
``world``) after each odometry message, ``/tf`` (``world`` -> ``<robot>/odom``), each robot's
recent ``/<robot>/path`` and a ``/vo_mrcl/status`` DiagnosticArray once a second, and writes
every message received and published to the recording. Robots may fall silent (their status
goes stale) and their publishers may restart (a new GID in the attachment; the status says so).
"""

from __future__ import annotations

import functools
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from mcap_ros2._dynamic import serialize_dynamic

from vo_mrcl.cdr import (
    decode_led,
    decode_odometry,
    decode_pose_stamped,
    encode_led,
    encode_path,
    encode_pose_with_covariance,
    encode_transforms,
)
from vo_mrcl.errors import VoMrclError
from vo_mrcl.geometry import yaw_to_quat
from vo_mrcl.live_frontend import IMAGE_INPUTS, Detections, FrontEnd
from vo_mrcl.logio import LogWriter
from vo_mrcl.records import GroundTruth, LedObservation, Odometry
from vo_mrcl.ros2_keys import full_type_name
from vo_mrcl.ros2_zenoh import Received, RosNode, RosPublisher
from vo_mrcl.scenario import Scenario
from vo_mrcl.schemas import schema_text
from vo_mrcl.streaming import PoseEstimate, StreamingEstimator

WORLD = "world"
STATUS_TOPIC = "/vo_mrcl/status"
# What live subscribes to per robot; ground truth (when a simulation or a motion-capture system
# publishes it) is only recorded, so that `vo-mrcl smooth` can score the recording.
INPUTS = {"odom": "nav_msgs/Odometry", "led": "vo_mrcl_msgs/LedObservation",
          "ground_truth": "geometry_msgs/PoseStamped"}
OK, WARN, STALE = 0, 1, 3  # diagnostic_msgs/DiagnosticStatus levels
Warn = Callable[[str], None]


class Estimator(Protocol):
    """What ``live`` needs of an estimator: messages one at a time, an estimate at any time."""

    def add_odometry(self, odom: Odometry) -> None: ...

    def add_led(self, obs: LedObservation) -> None: ...

    def estimate(self, robot: str) -> PoseEstimate | None: ...


@dataclass
class LiveSettings:
    stale_after_s: float = 2.0  # a robot with no message for this long is reported stale
    status_period_s: float = 1.0  # status and paths are published this often
    path_length: int = 600  # poses per /<robot>/path (the most recent ones)
    stamp_warning_s: float = 0.5  # warn once when stamps and arrival differ by more than this
    recent_payloads: int = 256  # per topic, for spotting duplicates
    queue_size: int = 100_000  # samples waiting for the loop; beyond it they are dropped
    latency_window: int = 10_000  # the status's latency percentiles cover this many samples


@dataclass
class TopicHealth:
    """Counts of one input topic."""

    received: int = 0
    malformed: int = 0
    duplicates: int = 0
    foreign: int = 0  # samples of another type or type hash on the topic
    restarts: int = 0  # publisher GID changes
    dropped: int = 0  # images the robot's front-end worker was too busy for
    last_arrival_ns: int = 0
    gid: bytes | None = None
    recent: deque[int] = field(default_factory=deque)
    recent_set: set[int] = field(default_factory=set)

    def seen_before(self, payload: bytes, keep: int) -> bool:
        """True if this exact payload came in recently; remembers it otherwise."""
        digest = hash(payload)
        if digest in self.recent_set:
            return True
        self.recent.append(digest)
        self.recent_set.add(digest)
        if len(self.recent) > keep:
            self.recent_set.discard(self.recent.popleft())
        return False


@dataclass
class RobotState:
    """Per robot: its inputs' health, its latest odometry and estimates."""

    topics: dict[str, TopicHealth] = field(
        default_factory=lambda: {name: TopicHealth() for name in INPUTS})
    last_odometry: Odometry | None = None
    estimates: deque[PoseEstimate] = field(default_factory=deque)
    events: list[str] = field(default_factory=list)  # since the last status
    stamp_warned: bool = False
    status: str = "none"  # the estimator's word on the robot (ok, degraded, unlocalized)

    def last_arrival_ns(self) -> int:
        return max(t.last_arrival_ns for t in self.topics.values())


def _encoder(short: str) -> Callable[[dict], bytes]:
    return serialize_dynamic(full_type_name(short), schema_text(short))[full_type_name(short)]


def _header(stamp_ns: int, frame_id: str) -> dict:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id}


def _world_from_odom(T_world_base: tuple[float, float, float],
                     T_odom_base: tuple[float, float, float]) -> tuple[float, float, float]:
    """T_world_odom = T_world_base * T_odom_base^-1, in plain floats (once per estimate)."""
    yaw = T_world_base[2] - T_odom_base[2]
    c, s = math.cos(yaw), math.sin(yaw)
    x = T_world_base[0] - (c * T_odom_base[0] - s * T_odom_base[1])
    y = T_world_base[1] - (s * T_odom_base[0] + c * T_odom_base[1])
    return x, y, math.atan2(math.sin(yaw), math.cos(yaw))


def _covariance6(covariance3: np.ndarray) -> tuple[float, ...]:
    """The row-major 6x6 (x, y, z, roll, pitch, yaw) covariance of a planar one; an unknown
    (NaN) one is written as ROS does: -1 in the first element."""
    cov3 = [float(v) for v in np.ravel(covariance3)]
    cov6 = [0.0] * 36
    if not all(math.isfinite(v) for v in cov3):
        cov6[0] = -1.0
        return tuple(cov6)
    for i, row in enumerate((0, 1, 5)):
        for j, col in enumerate((0, 1, 5)):
            cov6[6 * row + col] = cov3[3 * i + j]
    return tuple(cov6)


def _finite_odometry(odom: Odometry) -> bool:
    return all(math.isfinite(v) for v in (odom.x_m, odom.y_m, odom.yaw_rad, odom.v_mps,
                                          odom.w_radps)) and odom.stamp_ns > 0


def _usable_led(obs: LedObservation) -> bool:
    return obs.stamp_ns > 0 and (obs.has_pixels or all(
        math.isfinite(v) for v in obs.position_camera_m))


class View(Protocol):
    """A live view (:class:`vo_mrcl.live_view.LiveView`): told of every estimate, and once a
    second of each robot's recent ones."""

    def on_estimate(self, est: PoseEstimate) -> None: ...

    def on_periodic(self, paths: dict[str, deque[PoseEstimate]], stamp_ns: int) -> None: ...


class Live:
    """The receiving side: subscriptions, the one processing loop and the publications.

    ``estimator`` None runs without estimates (inputs are still checked, recorded and
    reported). ``recorder`` (a :class:`LogWriter`, closed by the caller) gets every message
    received and published, by its header stamp."""

    def __init__(self, node: RosNode, robots: list[str], estimator: Estimator | None = None,
                 recorder: LogWriter | None = None, settings: LiveSettings | None = None,
                 warn: Warn = lambda text: None, view: View | None = None,
                 frontend: FrontEnd | None = None) -> None:
        self.node, self.robots, self.estimator, self.view = node, robots, estimator, view
        self.frontend = frontend
        self.recorder, self.settings, self.warn = recorder, settings or LiveSettings(), warn
        self.inputs = {**INPUTS, **(IMAGE_INPUTS if frontend is not None else {})}
        self.state = {robot: RobotState({name: TopicHealth() for name in self.inputs})
                      for robot in robots}
        self.queue: queue.Queue[Received | Detections] = queue.Queue(self.settings.queue_size)
        self.frontend_latencies_ns: deque[int] = deque(maxlen=self.settings.latency_window)
        self.overflow = 0
        self.latest_stamp_ns = 0  # the newest header stamp received
        self.latencies_ns: deque[int] = deque(maxlen=self.settings.latency_window)
        self._foreign: list[tuple[str, str]] = []  # appended on Zenoh threads
        self._warned: set[str] = set()
        self._encode_status = _encoder("diagnostic_msgs/DiagnosticArray")
        self._publishers: dict[str, RosPublisher] = {}
        self._images: dict[int, bytes] = {}  # at the front end, to be recorded, by token
        self._image_token = 0
        for robot in robots:
            for name, short in self.inputs.items():
                node.subscribe(f"/{robot}/{name}", full_type_name(short), self._enqueue,
                               self._on_foreign)
            self._publisher(f"/{robot}/estimate", "geometry_msgs/PoseWithCovarianceStamped")
            self._publisher(f"/{robot}/path", "nav_msgs/Path")
        if frontend is not None:
            frontend.on_result = self._enqueue
        self._publisher("/tf", "tf2_msgs/TFMessage")
        self._publisher(STATUS_TOPIC, "diagnostic_msgs/DiagnosticArray")

    def _publisher(self, topic: str, short: str) -> None:
        self._publishers[topic] = self.node.publisher(topic, full_type_name(short))

    # -- Zenoh threads: queue only --

    def _enqueue(self, sample: Received | Detections) -> None:
        try:
            self.queue.put_nowait(sample)
        except queue.Full:
            self.overflow += 1
            if isinstance(sample, Detections):  # its image waits for it: not any more
                self._images.pop(sample.token, None)

    def _on_foreign(self, topic: str, key: str) -> None:
        self._foreign.append((topic, key))

    # -- the loop --

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Process samples until ``stop`` is set (or ``duration_s`` has passed)."""
        end = None if duration_s is None else time.monotonic() + duration_s
        next_status = time.monotonic() + self.settings.status_period_s
        while not stop.is_set() and (end is None or time.monotonic() < end):
            try:
                sample = self.queue.get(timeout=0.05)
            except queue.Empty:
                sample = None
            if sample is not None:
                self.handle(sample)
            if time.monotonic() >= next_status:
                next_status += self.settings.status_period_s
                self.publish_periodic()
        while True:  # what arrived before the stop is still processed
            try:
                self.handle(self.queue.get_nowait())
            except queue.Empty:
                break
        self.publish_periodic()

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warn(text)

    def handle(self, sample: Received | Detections) -> None:
        """One received sample: deduplicate, decode, check, record, estimate, publish."""
        if isinstance(sample, Detections):
            self._take_detections(sample)
            return
        robot, name = sample.topic[1:].split("/", 1)
        health = self.state[robot].topics[name]
        health.received += 1
        health.last_arrival_ns = sample.arrival_ns
        if name in IMAGE_INPUTS:
            self._take_image(robot, name, sample, health)
            return
        if health.seen_before(sample.payload, self.settings.recent_payloads):
            health.duplicates += 1
            return
        self._check_publisher(robot, sample, health)
        record = self._decode(robot, name, sample, health)
        if record is None:
            return
        self._check_stamp(robot, record.stamp_ns, sample.arrival_ns)
        self.latest_stamp_ns = max(self.latest_stamp_ns, record.stamp_ns)
        if self.recorder is not None:
            self.recorder.write_encoded(sample.topic, INPUTS[name], sample.payload,
                                        record.stamp_ns)
        if isinstance(record, Odometry):
            self.state[robot].last_odometry = record
            self._estimate(robot, lambda est: est.add_odometry(record))
            self._publish_estimate(robot)
        elif isinstance(record, LedObservation):
            self._estimate(robot, lambda est: est.add_led(record))
        if sample.attachment is not None:  # publication (robot's clock) to handled (ours)
            self.latencies_ns.append(time.time_ns() - sample.attachment.source_stamp_ns)

    def _take_image(self, robot: str, name: str, sample: Received, health: TopicHealth
                    ) -> None:
        """An image goes to the robot's front-end worker (and, as it came, to the recording)."""
        self._check_publisher(robot, sample, health)
        published = sample.attachment.source_stamp_ns if sample.attachment else sample.arrival_ns
        assert self.frontend is not None
        self._image_token += 1
        if not self.frontend.submit(robot, sample.topic, sample.payload, published,
                                    self._image_token):
            health.dropped += 1
        elif self.recorder is not None:  # recorded once the worker has read it
            self._images[self._image_token] = sample.payload

    def _take_detections(self, result: Detections) -> None:
        """The LEDs a worker found: to the estimator, and to the recording as ``/<robot>/led``
        (not published: that would come back to this loop as input)."""
        name = result.topic[1:].split("/", 1)[1]
        health = self.state[result.robot].topics[name]
        payload = self._images.pop(result.token, None)
        if payload is not None and self.recorder is not None \
                and not result.error.startswith("malformed"):
            self.recorder.write_encoded(result.topic, IMAGE_INPUTS[name], payload,
                                        result.stamp_ns)
        if result.error:
            health.malformed += 1
            self._warn_once(f"frontend {result.topic}", f"{result.topic}: {result.error}; "
                            "such images are counted in the status")
            return
        self.frontend_latencies_ns.append(time.time_ns() - result.published_ns)
        for obs in result.observations:
            if self.recorder is not None:
                self.recorder.write_encoded(f"/{result.robot}/led", INPUTS["led"],
                                            encode_led(obs), obs.stamp_ns)
            self._estimate(result.robot, functools.partial(_add_led, obs=obs))

    def _decode(self, robot: str, name: str, sample: Received, health: TopicHealth
                ) -> Odometry | LedObservation | GroundTruth | None:
        record: Odometry | LedObservation | GroundTruth
        try:
            if name == "odom":
                record = decode_odometry(robot, sample.payload)
                ok = _finite_odometry(record)
            elif name == "led":
                record = decode_led(robot, sample.payload)
                ok = _usable_led(record)
            else:
                record = decode_pose_stamped(robot, sample.payload)
                ok = record.stamp_ns > 0
            if not ok:
                raise ValueError("non-finite or missing values")
        except Exception as err:  # bytes off the network: any failure to decode is malformed
            health.malformed += 1
            self._warn_once(f"malformed {sample.topic}",
                            f"{sample.topic}: malformed {INPUTS[name]} payload of "
                            f"{len(sample.payload)} bytes ({type(err).__name__}: {err}); it and "
                            "any like it are dropped and counted in the status")
            return None
        return record

    def _check_publisher(self, robot: str, sample: Received, health: TopicHealth) -> None:
        if sample.attachment is None:
            return
        gid = sample.attachment.gid
        if health.gid is not None and gid != health.gid:
            health.restarts += 1
            self.state[robot].events.append(f"{sample.topic} publisher restarted")
        health.gid = gid

    def _check_stamp(self, robot: str, stamp_ns: int, arrival_ns: int) -> None:
        state = self.state[robot]
        offset_s = (arrival_ns - stamp_ns) / 1e9
        if not state.stamp_warned and abs(offset_s) > self.settings.stamp_warning_s:
            state.stamp_warned = True
            self.warn(f"/{robot}: messages arrive {offset_s:+.3f} s after their header.stamp "
                      f"(more than {self.settings.stamp_warning_s} s): the robot's clock is "
                      "off, the network is slow, or a replayed log kept its recorded stamps; "
                      "estimates use header.stamp")

    def _estimate(self, robot: str, feed: Callable[[Estimator], None]) -> None:
        if self.estimator is None:
            return
        try:
            feed(self.estimator)
        except VoMrclError as err:
            self._warn_once(f"estimator {robot}", f"/{robot}: the estimator refused a "
                            f"message ({err}); later refusals are not reported")

    # -- publications --

    def _put(self, topic: str, short: str, payload: bytes, stamp_ns: int) -> None:
        self._publishers[topic].put(payload)
        if self.recorder is not None:
            self.recorder.write_encoded(topic, short, payload, stamp_ns)

    def _publish_estimate(self, robot: str) -> None:
        """``/<robot>/estimate`` and ``/tf`` (world -> <robot>/odom at the estimate's time)."""
        if self.estimator is None:
            return
        est = self.estimator.estimate(robot)
        state = self.state[robot]
        state.status = est.status if est is not None else "none"
        if est is None or not all(math.isfinite(v) for v in (est.x_m, est.y_m, est.yaw_rad)):
            return  # not localized yet: nothing to publish
        if state.estimates and state.estimates[-1].stamp_ns == est.stamp_ns:
            return
        state.estimates.append(est)
        if len(state.estimates) > self.settings.path_length:
            state.estimates.popleft()
        quat = (0.0, 0.0, math.sin(0.5 * est.yaw_rad), math.cos(0.5 * est.yaw_rad))
        payload = encode_pose_with_covariance(est.stamp_ns, WORLD, (est.x_m, est.y_m, 0.0), quat,
                                              _covariance6(est.covariance))
        self._put(f"/{robot}/estimate", "geometry_msgs/PoseWithCovarianceStamped", payload,
                  est.stamp_ns)
        if self.view is not None:
            self.view.on_estimate(est)
        odom = state.last_odometry
        if odom is not None:
            self._publish_tf(robot, est, odom)

    def _publish_tf(self, robot: str, est: PoseEstimate, odom: Odometry) -> None:
        x, y, yaw = _world_from_odom((est.x_m, est.y_m, est.yaw_rad),
                                     (odom.x_m, odom.y_m, odom.yaw_rad))
        quat = (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))
        self._put("/tf", "tf2_msgs/TFMessage",
                  encode_transforms(est.stamp_ns, WORLD, [(f"{robot}/odom", (x, y, 0.0), quat)]),
                  est.stamp_ns)

    def publish_periodic(self) -> None:
        """Every robot's path, then the status of all robots."""
        for robot in self.robots:
            self._publish_path(robot)
        self._report_foreign()
        now_ns = time.time_ns()
        statuses = [self._robot_status(robot, now_ns) for robot in self.robots]
        statuses.append(self._own_status())
        stamp_ns = self.latest_stamp_ns or now_ns  # the fleet's clock, as the estimates use
        message = {"header": _header(stamp_ns, ""), "status": statuses}
        self._put(STATUS_TOPIC, "diagnostic_msgs/DiagnosticArray",
                  self._encode_status(message), stamp_ns)
        if self.view is not None:
            self.view.on_periodic({r: self.state[r].estimates for r in self.robots}, stamp_ns)

    def _publish_path(self, robot: str) -> None:
        poses = self.state[robot].estimates
        if not poses:
            return
        stamps = np.array([p.stamp_ns for p in poses], np.int64)
        positions = np.array([[p.x_m, p.y_m, 0.0] for p in poses])
        quats = yaw_to_quat(np.array([p.yaw_rad for p in poses]))
        self._put(f"/{robot}/path", "nav_msgs/Path",
                  encode_path(int(stamps[-1]), WORLD, stamps, positions, quats),
                  int(stamps[-1]))

    def _report_foreign(self) -> None:
        while self._foreign:
            topic, key = self._foreign.pop()
            robot, name = topic[1:].split("/", 1)
            self.state[robot].topics[name].foreign += 1
            self._warn_once(f"foreign {topic}", (
                f"{topic}: a publisher uses key {key}, not vo_mrcl's type or type hash "
                f"({self.inputs[name]}); its message definition differs, so its samples are "
                "ignored: publish the contract's definition"))

    def _own_status(self) -> dict:
        """The loop's own DiagnosticStatus: its backlog, what it dropped, and the latency from
        a sample's publication (its attachment's source time) to the end of its handling,
        over the last ``latency_window`` samples (meaningful with synchronized clocks)."""
        values = {"queue": str(self.queue.qsize()), "dropped_overload": str(self.overflow)}
        for prefix, window in (("", self.latencies_ns),
                               ("frontend_", self.frontend_latencies_ns)):
            if window:
                ms = np.percentile(np.fromiter(window, np.int64), [50, 99]) / 1e6
                values |= {f"{prefix}latency_p50_ms": f"{ms[0]:.3f}",
                           f"{prefix}latency_p99_ms": f"{ms[1]:.3f}"}
        level = WARN if self.overflow else OK
        return {"level": level, "name": "vo_mrcl/live", "hardware_id": self.node.name,
                "message": f"{self.overflow} samples dropped: the loop fell behind"
                if self.overflow else "ok",
                "values": [{"key": k, "value": v} for k, v in values.items()]}

    def _robot_status(self, robot: str, now_ns: int) -> dict:
        """One DiagnosticStatus: level OK, WARN (problems since the last status) or STALE."""
        state = self.state[robot]
        last = state.last_arrival_ns()
        age_s = (now_ns - last) / 1e9 if last else math.inf
        problems = list(state.events)
        state.events.clear()
        level = OK
        if age_s > self.settings.stale_after_s:
            level, problems = STALE, [f"no message for {age_s:.1f} s", *problems]
        elif problems:
            level = WARN
        values = {"estimate": state.status, "last_message_age_s": f"{age_s:.3f}"}
        late = getattr(self.estimator, "late", {})  # the streaming estimator's, by topic
        for name, health in state.topics.items():
            if name in ("odom", "led"):  # later than the estimator's latency: dropped there
                values[f"{name}_late"] = str(late.get(f"/{robot}/{name}", 0))
            counters = ("received", "malformed", "duplicates", "foreign", "restarts")
            for counter in counters + (("dropped",) if name in IMAGE_INPUTS else ()):
                values[f"{name}_{counter}"] = str(getattr(health, counter))
        return {"level": level, "name": f"vo_mrcl/{robot}", "hardware_id": robot,
                "message": "; ".join(problems) or "ok",
                "values": [{"key": k, "value": v} for k, v in values.items()]}


def summary_lines(live: Live) -> list[str]:
    """One line per robot: what came in and what was wrong with it."""
    lines = []
    for robot, state in live.state.items():
        parts = [f"{name} {h.received} received, {h.malformed} malformed, {h.duplicates} "
                 f"duplicates" for name, h in state.topics.items()]
        lines.append(f"/{robot}: " + "; ".join(parts) + f"; {len(state.estimates)} estimates "
                     "kept")
    if live.overflow:
        lines.append(f"{live.overflow} samples dropped: the loop fell behind")
    return lines


def run_live(scenario: Scenario, node: RosNode, stop: threading.Event, *,
             record: Path | None = None, overwrite: bool = False,
             estimator: Estimator | None = None, duration_s: float | None = None,
             settings: LiveSettings | None = None, warn: Warn = lambda text: None,
             view: View | None = None, frontend: FrontEnd | None = None) -> Live:
    """Run ``live`` on ``node`` for ``scenario``'s robots until ``stop`` (or ``duration_s``);
    the recording (with the scenario embedded) is complete when this returns."""
    robots = [r.name for r in scenario.robots]
    writer = LogWriter(record, scenario.text, overwrite=overwrite) if record else None
    try:
        live = Live(node, robots, estimator, writer, settings, warn, view, frontend)
        live.run(stop, duration_s)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is not None:
        writer.close()
    return live


def make_estimator(scenario: Scenario) -> Estimator:
    """The streaming estimator (:mod:`vo_mrcl.streaming`) for ``scenario``'s fleet, with the
    scenario's fixed lag."""
    return StreamingEstimator(scenario)


def _add_led(estimator: Estimator, obs: LedObservation) -> None:
    estimator.add_led(obs)
