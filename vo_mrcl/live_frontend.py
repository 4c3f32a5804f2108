"""The LED front end of ``vo-mrcl live --images``: each robot's camera images detected in a
worker process of its own, beside the estimator.

One process per robot keeps that robot's row-time tracker (:class:`vo_mrcl.frontend.
RowTimedDetector`) in one place and lets detection use the other cores while the live loop
estimates. A robot whose worker is still busy with ``max_pending`` images has the next one
dropped and counted: in real time a late frame is worth less than the next one. Results come
back on the executor's thread and go to ``on_result`` (live queues them like samples).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field

from vo_mrcl.records import Image, LedObservation
from vo_mrcl.scenario import Scenario

IMAGE_INPUTS = {"camera/image_raw": "sensor_msgs/Image",
                "camera/image_raw/compressed": "sensor_msgs/CompressedImage"}
_worker: dict[str, object] = {}  # the worker process's detector and decoders


@dataclass(frozen=True)
class Detections:
    """The LEDs a worker found in one image, or why it found none (``error``)."""

    robot: str
    topic: str
    stamp_ns: int
    observations: list[LedObservation]
    published_ns: int  # the image's publication (its attachment's source time)
    token: int = 0  # the number :meth:`FrontEnd.submit` gave the image
    error: str = ""  # starts with "malformed" when the payload is no image


def _start_worker(scenario_text: str, source: str) -> None:
    from mcap_ros2._dynamic import generate_dynamic

    from vo_mrcl.pipeline import image_detector
    from vo_mrcl.scenario import parse_scenario
    from vo_mrcl.schemas import schema_text

    scenario = parse_scenario(scenario_text, source)
    _worker["detect"] = image_detector(scenario, "live")
    for short in IMAGE_INPUTS.values():
        name = short.replace("/", "/msg/")
        _worker[short] = generate_dynamic(name, schema_text(short))[name]


def _image_of(robot: str, topic: str, payload: bytes) -> Image:
    from vo_mrcl.logio import to_records

    short = IMAGE_INPUTS["camera/image_raw/compressed" if topic.endswith("/compressed")
                         else "camera/image_raw"]
    message = _worker[short](payload)  # type: ignore[operator]
    return to_records(Image, robot, topic, message)[0]  # type: ignore[return-value]


def _detect(robot: str, topic: str, payload: bytes, published_ns: int, token: int
            ) -> Detections:
    """In the worker: decode the CDR image, detect its LEDs."""
    try:
        image = _image_of(robot, topic, payload)
    except Exception as err:  # bytes off the network
        return Detections(robot, topic, 0, [], published_ns, token,
                          f"malformed image ({type(err).__name__}: {err})")
    try:
        found = _worker["detect"](robot, image)  # type: ignore[operator]
    except Exception as err:  # the front end's errors name the image; the run goes on
        return Detections(robot, topic, image.stamp_ns, [], published_ns, token, str(err))
    return Detections(robot, topic, image.stamp_ns, found, published_ns, token)


@dataclass
class FrontEnd:
    """One worker process per robot; :meth:`submit` an image's payload, results arrive at
    ``on_result`` (set by the live loop that owns it)."""

    scenario: Scenario
    on_result: Callable[[Detections], None] = lambda result: None
    max_pending: int = 2
    workers: dict[str, ProcessPoolExecutor] = field(default_factory=dict)
    pending: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        spawn = multiprocessing.get_context("spawn")  # no fork of a process with Zenoh threads
        for robot in self.scenario.names:
            self.workers[robot] = ProcessPoolExecutor(
                1, mp_context=spawn, initializer=_start_worker,
                initargs=(self.scenario.text, str(self.scenario.source)))
            self.pending[robot] = 0
            self.dropped[robot] = 0

    def warm_up(self, timeout_s: float = 60.0) -> None:
        """Wait until every worker has started (imports, the detector): the first images
        would otherwise wait for it."""
        futures = [w.submit(time.time_ns) for w in self.workers.values()]
        for future in futures:
            future.result(timeout=timeout_s)

    def submit(self, robot: str, topic: str, payload: bytes, published_ns: int,
               token: int = 0) -> bool:
        """Queue one image for ``robot``'s worker; False (and counted) when it is busy."""
        with self._lock:
            if self.pending[robot] >= self.max_pending:
                self.dropped[robot] += 1
                return False
            self.pending[robot] += 1
        future = self.workers[robot].submit(_detect, robot, topic, payload, published_ns, token)
        future.add_done_callback(
            lambda f: self._done(f, Detections(robot, topic, 0, [], published_ns, token)))
        return True

    def _done(self, future: Future, empty: Detections) -> None:
        with self._lock:
            self.pending[empty.robot] -= 1
        if future.cancelled():
            return
        error = future.exception()
        if error is not None:  # the worker died (e.g. out of memory): the image is lost
            self.on_result(dataclasses.replace(empty, error=f"front-end worker failed ({error})"))
        else:
            self.on_result(future.result())

    def close(self) -> None:
        for worker in self.workers.values():
            worker.shutdown(wait=True, cancel_futures=True)
