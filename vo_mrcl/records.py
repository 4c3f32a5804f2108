"""Typed records: what the log reader yields and the log writer takes.

One record per contract message (docs/log-format.md). Records hold plain numbers and numpy arrays;
they know nothing of CDR or MCAP. Every record carries ``robot`` (the topic namespace, empty for
``/tf_static``) and ``stamp_ns`` (``header.stamp``, nanoseconds).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vo_mrcl.errors import LogError
from vo_mrcl.geometry import FloatArray, quat_to_yaw

NAN3 = (float("nan"),) * 3


@dataclass(frozen=True, slots=True)
class Odometry:
    """``/<robot>/odom``: dead-reckoned pose of base_footprint in <robot>/odom, and (v, w)."""

    robot: str
    stamp_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float = 0.0
    w_radps: float = 0.0
    # The message's full 6x6 covariances are not used by the estimators; they round-trip as zeros.

    @property
    def pose(self) -> FloatArray:
        """T_odom_base as (x, y, yaw)."""
        return np.array([self.x_m, self.y_m, self.yaw_rad])


@dataclass(frozen=True, slots=True)
class Image:
    """``/<robot>/camera/image_raw`` or ``.../compressed``: the still-encoded image.

    ``encoding`` is the raw encoding (``mono8``, ``rgb8``, ...) or, for compressed images, the
    message's ``format`` string. Decoding is deferred to :meth:`grey` so that copying a log
    through costs no decode.
    """

    robot: str
    stamp_ns: int
    encoding: str
    data: bytes
    width: int = 0  # raw images only; 0 for compressed
    height: int = 0
    step: int = 0
    compressed: bool = False
    frame_id: str = ""

    def grey(self) -> np.ndarray:
        """The image as a (height, width) uint8 array."""
        import cv2  # here: logs of LED observations never need it (and it is slow to import)

        where = f"/{self.robot}/camera/image_raw{'/compressed' if self.compressed else ''}"
        if self.compressed:
            fmt = self.encoding.lower()
            if "png" not in fmt and "jpeg" not in fmt and "jpg" not in fmt:
                raise LogError(f"{where}: compressed format {self.encoding!r} unsupported; "
                               "use png or jpeg")
            buf = np.frombuffer(self.data, dtype=np.uint8)
            img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise LogError(f"{where} at {self.stamp_ns} ns: cannot decode the "
                               f"{self.encoding} image; the message is corrupt")
            return img
        channels = {"mono8": 1, "8uc1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
        enc = self.encoding.lower()
        if enc not in channels:
            raise LogError(f"{where}: encoding {self.encoding!r} unsupported; "
                           "use mono8, rgb8 or bgr8")
        n = channels[enc]
        step = self.step or self.width * n
        if self.width <= 0 or self.height <= 0 or step < self.width * n \
                or len(self.data) < step * self.height:
            raise LogError(f"{where} at {self.stamp_ns} ns: {len(self.data)} bytes do not hold "
                           f"a {self.width}x{self.height} {self.encoding} image; fix the writer")
        rows = np.frombuffer(self.data, dtype=np.uint8, count=step * self.height)
        img = rows.reshape(self.height, step)[:, : self.width * n]
        if n == 1:
            return img
        img = img.reshape(self.height, self.width, n)
        code = {
            "rgb8": cv2.COLOR_RGB2GRAY, "bgr8": cv2.COLOR_BGR2GRAY,
            "rgba8": cv2.COLOR_RGBA2GRAY, "bgra8": cv2.COLOR_BGRA2GRAY,
        }[enc]
        return cv2.cvtColor(np.ascontiguousarray(img), code)

    @staticmethod
    def from_grey(robot: str, stamp_ns: int, grey: np.ndarray, compress: str = "") -> Image:
        """Wrap a (height, width) uint8 array; ``compress`` = '' (raw), 'png' or 'jpeg'."""
        frame = f"{robot}/camera_optical"
        if not compress:
            h, w = grey.shape
            return Image(robot, stamp_ns, "mono8", np.ascontiguousarray(grey).tobytes(),
                         w, h, w, frame_id=frame)
        import cv2

        ext = ".png" if compress == "png" else ".jpg"
        ok, buf = cv2.imencode(ext, grey)
        if not ok:
            raise LogError(f"cannot encode an image as {compress}")
        return Image(robot, stamp_ns, compress, buf.tobytes(), compressed=True, frame_id=frame)


@dataclass(frozen=True, slots=True)
class LedObservation:
    """``/<robot>/led``: one LED seen in one image (the paper's shared ``led_msg``)."""

    robot: str
    stamp_ns: int  # image time (row 0)
    led_id: int  # 0 = not decoded
    position_world_m: tuple[float, float, float] = NAN3
    position_camera_m: tuple[float, float, float] = NAN3
    u: float = float("nan")
    v: float = float("nan")
    radius_px: float = float("nan")
    pixel_covariance: tuple[float, ...] = (0.0,) * 4  # row-major 2x2, px^2; zeros = default
    position_covariance: tuple[float, ...] = (0.0,) * 9  # row-major 3x3, m^2; zeros = unknown
    frame_id: str = ""

    @property
    def has_pixels(self) -> bool:
        return bool(np.isfinite(self.u) and np.isfinite(self.v))

    @property
    def pixel_cov(self) -> FloatArray:
        return np.asarray(self.pixel_covariance, dtype=float).reshape(2, 2)

    @property
    def position_cov(self) -> FloatArray:
        return np.asarray(self.position_covariance, dtype=float).reshape(3, 3)


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """``/<robot>/ground_truth``: true pose of base_footprint in world."""

    robot: str
    stamp_ns: int
    position_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]

    @property
    def pose(self) -> FloatArray:
        """T_world_base as (x, y, yaw)."""
        yaw = float(quat_to_yaw(self.quat_xyzw))
        return np.array([self.position_m[0], self.position_m[1], yaw])


@dataclass(frozen=True, slots=True)
class CameraInfo:
    """``/<robot>/camera/camera_info``."""

    robot: str
    stamp_ns: int
    width: int
    height: int
    k: tuple[float, ...]  # row-major 3x3
    d: tuple[float, ...]
    distortion_model: str = "plumb_bob"
    frame_id: str = ""


@dataclass(frozen=True, slots=True)
class StaticTransform:
    """One transform of ``/tf_static``: pose of ``child_frame`` in ``parent_frame``."""

    stamp_ns: int
    parent_frame: str
    child_frame: str
    translation_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    robot: str = field(default="")


Record = Odometry | Image | LedObservation | GroundTruth | CameraInfo | StaticTransform
