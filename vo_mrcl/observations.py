"""Time-ordered observations: what the estimators consume, collected from one pass over a log.

:func:`collect` streams a log once and keeps, per robot, the odometry track, the LED observations
(from ``/<robot>/led``, or from the front end run on the images as they stream by), the camera
frame times and the ground truth (for metrics only; estimators never read it). Images are
dropped as soon as they are processed, so memory grows with the number of poses, not the
number of pixels; and every per-message value is kept in flat numpy columns (odometry, ground
truth, :class:`LedTable`), not one Python object per message (~1 KB each): about 200 bytes per
LED observation and 32 per odometry or ground-truth sample.
"""

from __future__ import annotations

import dataclasses
import math
from array import array
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, overload

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.errors import LogError
from vo_mrcl.estimates import Trajectory
from vo_mrcl.geometry import FloatArray, interpolate_se2, quat_to_rotation, yaw_of_quat
from vo_mrcl.logio import LogReader, PoseBatch, PoseColumnsError, topic_for
from vo_mrcl.records import (
    CameraInfo,
    GroundTruth,
    Image,
    LedObservation,
    Odometry,
    Record,
    StaticTransform,
)
from vo_mrcl.scenario import Camera, Scenario

# A front end: (robot, image record) -> LED observations of that image.
Detector = Callable[[str, Image], list[LedObservation]]
# Progress callback: fraction of the log's time range read, in [0, 1].
Progress = Callable[[float], None]

MAP_TOLERANCE_M = 0.05  # position_world further than this from the map entry: counted
# A robot's stamps going back by more than this, in log-time order, is a clock reset: the
# log mixes two time bases that no sort can untangle, so it is an error (see collect()).
# Smaller disorder (late messages, duplicates) is sorted out.
CLOCK_RESET_NS = 1_000_000_000
# Odometry that moves farther than this between two samples, faster than the speed below,
# is two tracks merged: a clock reset in a log whose log times are the header stamps (sorted
# into each other), or an odometry reset (robot restarted). Ground robots stay far below.
MAX_ODOMETRY_JUMP_M = 1.0
MAX_ODOMETRY_SPEED_MPS = 10.0
MIN_RADIUS_PX = 0.5  # an LED image radius below this is no disk: treated as unknown (eq. 3)


@dataclass(frozen=True)
class OdometryTrack:
    """One robot's odometry: ``stamps_ns`` (N,) strictly increasing, ``poses`` (N, 3) =
    T_odom_base (x, y, yaw) as the robot's dead reckoning reported them (eqs. 6-8)."""

    robot: str
    stamps_ns: NDArray[np.int64]
    poses: FloatArray

    def __post_init__(self) -> None:
        if len(self.stamps_ns) == 0:
            raise LogError(f"/{self.robot}/odom: no messages; the topic is required")
        if self.poses.shape != (len(self.stamps_ns), 3):
            raise ValueError("poses must be (N, 3)")

    def pose_at(self, stamps_ns: Iterable[int] | NDArray[np.int64]) -> FloatArray:
        """T_odom_base (M, 3) interpolated at ``stamps_ns`` (clamped outside the track)."""
        q = np.asarray(stamps_ns, dtype=np.int64)
        if len(self.stamps_ns) == 1:
            return np.repeat(self.poses[:1], q.size, axis=0).reshape((*q.shape, 3))
        return interpolate_se2(self.stamps_ns, self.poses, q)

    @property
    def start_ns(self) -> int:
        return int(self.stamps_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.stamps_ns[-1])


# LedTable columns of ``LedTable.values`` (float64): where each LedObservation field sits.
_WORLD, _CAMERA, _U, _V, _RADIUS = slice(0, 3), slice(3, 6), 6, 7, 8
_PIXEL_COV, _POSITION_COV = slice(9, 13), slice(13, 22)
_N_VALUES = 22


class _Column:
    """A named read-only view of :attr:`LedTable.values`: ``columns`` of every row."""

    def __init__(self, columns: int | slice) -> None:
        self.columns = columns

    @overload
    def __get__(self, table: None, owner: type) -> _Column: ...

    @overload
    def __get__(self, table: LedTable, owner: type) -> FloatArray: ...

    def __get__(self, table: LedTable | None, owner: type) -> _Column | FloatArray:
        return self if table is None else table.values[:, self.columns]


class LedTable(Sequence[LedObservation]):
    """One robot's LED observations as numpy columns: a read-only sequence of
    :class:`LedObservation` built on access (~200 bytes per row instead of ~1 KB per object).

    Columns (N rows): ``stamps_ns`` (N,) int64, ``led_ids`` (N,) int64, ``values`` (N, 22)
    float64 = position_world_m (3), position_camera_m (3), u, v, radius_px, pixel_covariance
    (4, row-major 2x2), position_covariance (9, row-major 3x3), and ``frame_index`` (N,) int32
    into ``frame_ids`` (the distinct ``frame_id`` strings). Named views: :attr:`u`,
    :attr:`position_world_m`, ... Slicing gives a table (views, no copy); indexing and
    iteration give records equal field by field, bit for bit, to the ones stored.
    """

    __slots__ = ("frame_ids", "frame_index", "led_ids", "robot", "stamps_ns", "values")

    def __init__(self, robot: str, stamps_ns: NDArray[np.int64], led_ids: NDArray[np.int64],
                 values: FloatArray, frame_index: NDArray[np.int32],
                 frame_ids: tuple[str, ...] = ("",)) -> None:
        n = len(stamps_ns)
        # Read-only views: the caller's arrays stay writable, the table's are not.
        arrays: tuple[np.ndarray, ...] = tuple(np.asarray(a, t).view() for a, t in (
            (stamps_ns, np.int64), (led_ids, np.int64), (values, np.float64),
            (frame_index, np.int32)))
        if arrays[1].shape != (n,) or arrays[2].shape != (n, _N_VALUES) \
                or arrays[3].shape != (n,) or arrays[0].shape != (n,):
            raise ValueError(f"LedTable: stamps_ns, led_ids, frame_index must be ({n},) and "
                             f"values ({n}, {_N_VALUES})")
        if n and (arrays[3].min() < 0 or arrays[3].max() >= len(frame_ids)):
            raise ValueError("LedTable: frame_index outside frame_ids")
        for a in arrays:
            a.flags.writeable = False
        self.robot = robot
        self.stamps_ns: NDArray[np.int64] = arrays[0]
        self.led_ids: NDArray[np.int64] = arrays[1]
        self.values: FloatArray = arrays[2]
        self.frame_index: NDArray[np.int32] = arrays[3]
        self.frame_ids = tuple(frame_ids)

    @classmethod
    def from_observations(cls, robot: str, observations: Iterable[LedObservation]) -> LedTable:
        """A table of ``observations`` (in their order); each must be ``robot``'s."""
        columns = _LedColumns(robot)
        for obs in observations:
            columns.append(obs)
        return columns.table()

    @classmethod
    def of(cls, robot: str, leds: Sequence[LedObservation]) -> LedTable:
        """``leds`` itself if it is a table, else a table of it (vectorized readers)."""
        return leds if isinstance(leds, LedTable) else cls.from_observations(robot, leds)

    # --- named column views (N,) or (N, k) --------------------------------------------------
    position_world_m = _Column(_WORLD)
    position_camera_m = _Column(_CAMERA)
    u = _Column(_U)
    v = _Column(_V)
    radius_px = _Column(_RADIUS)
    pixel_covariance = _Column(_PIXEL_COV)  # (N, 4): row-major 2x2, px^2; 0 = scenario default
    position_covariance = _Column(_POSITION_COV)  # (N, 9): row-major 3x3, m^2; 0 = unknown

    @property
    def nbytes(self) -> int:
        """Bytes held by the columns (the frame_id strings aside)."""
        return sum(a.nbytes for a in (self.stamps_ns, self.led_ids, self.values,
                                      self.frame_index))

    def shifted(self, delta_ns: int) -> LedTable:
        """The same rows with every stamp moved by ``delta_ns``."""
        return LedTable(self.robot, self.stamps_ns + delta_ns, self.led_ids, self.values,
                        self.frame_index, self.frame_ids)

    # --- Sequence ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.stamps_ns)

    @overload
    def __getitem__(self, index: int) -> LedObservation: ...

    @overload
    def __getitem__(self, index: slice) -> LedTable: ...

    def __getitem__(self, index: int | slice) -> LedObservation | LedTable:
        if isinstance(index, slice):
            return LedTable(self.robot, self.stamps_ns[index], self.led_ids[index],
                            self.values[index], self.frame_index[index], self.frame_ids)
        i = range(len(self))[index]  # IndexError and negative indices as for a list
        return self._record(int(self.stamps_ns[i]), int(self.led_ids[i]),
                            self.values[i].tolist(), int(self.frame_index[i]))

    def __iter__(self) -> Iterator[LedObservation]:
        step = 4096  # rows converted to Python numbers at a time: fast, and bounded memory
        for start in range(0, len(self), step):
            stop = start + step
            rows = zip(self.stamps_ns[start:stop].tolist(), self.led_ids[start:stop].tolist(),
                       self.values[start:stop].tolist(), self.frame_index[start:stop].tolist(),
                       strict=True)
            for stamp, led_id, values, frame in rows:
                yield self._record(stamp, led_id, values, frame)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LedTable | list | tuple):
            return NotImplemented
        return len(self) == len(other) and all(a == b for a, b in zip(self, other, strict=True))

    __hash__ = None  # type: ignore[assignment]  # mutable-looking, like a list

    def __repr__(self) -> str:
        return f"LedTable({self.robot!r}, {len(self)} observations)"

    def _record(self, stamp_ns: int, led_id: int, v: list[float], frame: int) -> LedObservation:
        return LedObservation(self.robot, stamp_ns, led_id, (v[0], v[1], v[2]),
                              (v[3], v[4], v[5]), v[6], v[7], v[8], tuple(v[9:13]),
                              tuple(v[13:22]), self.frame_ids[frame])


class _LedColumns:
    """Growable LED columns (array.array: 8 bytes a number) for :func:`collect`."""

    def __init__(self, robot: str) -> None:
        self.robot = robot
        self.stamps = array("q")
        self.ids = array("q")
        self.values = array("d")
        self.frames = array("i")
        self.frame_ids: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self.stamps)

    def append(self, obs: LedObservation) -> None:
        if obs.robot != self.robot:
            raise ValueError(f"LedTable of {self.robot!r}: observation of {obs.robot!r}")
        row = (*obs.position_world_m, *obs.position_camera_m, obs.u, obs.v, obs.radius_px,
               *obs.pixel_covariance, *obs.position_covariance)
        if len(row) != _N_VALUES:
            raise ValueError(f"/{obs.robot}/led at {obs.stamp_ns} ns: position_world, "
                             "position_camera (3 each), pixel_covariance (4) and "
                             "position_covariance (9) have the wrong lengths")
        self.values.extend(row)
        self.stamps.append(obs.stamp_ns)
        self.ids.append(obs.led_id)
        self.frames.append(self.frame_ids.setdefault(obs.frame_id, len(self.frame_ids)))

    def table(self, order: NDArray[np.intp] | None = None) -> LedTable:
        """The rows as a table, in ``order`` if given (indices into the rows)."""
        stamps = np.frombuffer(self.stamps, np.int64) if self.stamps else np.zeros(0, np.int64)
        ids = np.frombuffer(self.ids, np.int64) if self.ids else np.zeros(0, np.int64)
        values = (np.frombuffer(self.values, np.float64) if self.values
                  else np.zeros(0)).reshape(-1, _N_VALUES)
        frames = np.frombuffer(self.frames, np.int32) if self.frames else np.zeros(0, np.int32)
        if order is None:
            order = np.arange(len(stamps))
        # Fancy indexing copies: the table owns its arrays, the buffers can go.
        return LedTable(self.robot, stamps[order], ids[order], values[order], frames[order],
                        tuple(self.frame_ids) or ("",))


@dataclass
class RobotObservations:
    robot: str
    camera: Camera
    odometry: OdometryTrack
    # Decoded, in the map; sorted by stamp. collect() gives a LedTable; any sequence will do.
    leds: Sequence[LedObservation]
    frame_stamps_ns: NDArray[np.int64]  # camera frames (image or LED message times), sorted
    undecoded: int = 0  # led_id 0
    unknown_ids: int = 0  # led_id not in the map
    map_mismatch: int = 0  # position_world disagrees with the map (kept, map wins)
    non_finite: int = 0  # observations with neither usable pixels nor a usable position
    bad_covariance: int = 0  # covariances that were not positive definite (default used)

    def pixel_stamp_ns(self, obs: LedObservation) -> int:
        """When the LED centre was exposed (contract rule 5): row ``v`` plus half the exposure."""
        if not np.isfinite(obs.v):
            return obs.stamp_ns + round(0.5 * self.camera.exposure_s * 1e9)
        offset_s = obs.v * self.camera.row_time_s + 0.5 * self.camera.exposure_s
        return obs.stamp_ns + round(offset_s * 1e9)

    def pixel_stamps_ns(self) -> NDArray[np.int64]:
        """:meth:`pixel_stamp_ns` of every observation in ``leds``, (N,) int64, same values."""
        table = LedTable.of(self.robot, self.leds)  # tests and tools may pass lists
        stamps, v = table.stamps_ns, table.v
        half = 0.5 * self.camera.exposure_s
        # Same float operations as pixel_stamp_ns, and np.rint rounds half to even as round().
        offset_s = np.where(np.isfinite(v), v * self.camera.row_time_s + half, half)
        offset_ns = np.where(np.isfinite(v), offset_s * 1e9, half * 1e9)
        return stamps + np.rint(offset_ns).astype(np.int64)


@dataclass
class Observations:
    scenario: Scenario
    robots: dict[str, RobotObservations]
    ground_truth: dict[str, Trajectory] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    source: str = ""

    @property
    def start_ns(self) -> int:
        return min(r.odometry.start_ns for r in self.robots.values())

    @property
    def end_ns(self) -> int:
        return max(r.odometry.end_ns for r in self.robots.values())


class _Collector:
    """Per-robot accumulators: flat typed arrays (8 bytes a number), turned into numpy at the
    end; a list of tuples would take ~150 bytes a sample (issue 7)."""

    def __init__(self, robot: str) -> None:
        self.odom_ns = array("q")
        self.odom = array("d")  # x, y, yaw per sample
        self.leds = _LedColumns(robot)
        self.frames = array("q")
        self.gt_ns = array("q")
        self.gt = array("d")  # x, y, yaw per sample
        self.images = 0
        self.undecoded = 0
        self.unknown_ids = 0
        self.map_mismatch = 0
        self.non_finite = 0
        self.bad_covariance = 0
        self.newest: dict[type, int] = {}  # record type -> largest stamp so far (clock resets)


def collect(reader: LogReader, scenario: Scenario, detector: Detector | None = None,
            progress: Progress | None = None) -> Observations:
    """Read odometry, LED observations, frames and ground truth of every scenario robot.

    Robots with a ``/<robot>/led`` topic use it; robots with only images run ``detector`` on
    each image (a :class:`LogError` if there is none). Observations whose ``led_id`` is 0 or not
    in the map, or with neither finite pixels nor a finite position, are counted and dropped.

    Clock resets: a robot's odometry, LED, image or ground-truth stamps that go back by more
    than :data:`CLOCK_RESET_NS` in log-time order are a :class:`LogError` naming the topic and
    the times (split the log at the reset, or fix the robot's clock); shorter disorder and
    duplicates are sorted out. A reset shows in the stream when the log time is the
    recorder's clock (``ros2 bag record``); where the log times are the header stamps (the
    contract) the reader sorts the two time bases into each other, and the odometry then jumps
    between tracks: more than :data:`MAX_ODOMETRY_JUMP_M` faster than
    :data:`MAX_ODOMETRY_SPEED_MPS` is a :class:`LogError` too.
    """
    names, has_led, uses_detector, warnings = _plan(reader, scenario, detector)
    acc = None
    if not uses_detector:
        # Any error is raised by the reading record by record: the first in log order is the
        # one to name. (The front end is never run twice: its row time learns from images.)
        read_warnings = len(reader.warnings)
        try:
            acc, notes = _read_columns(reader, scenario, names, has_led, progress)
        except (PoseColumnsError, LogError):
            del reader.warnings[read_warnings:]
    if acc is None:
        acc, notes = _read_records(reader, scenario, names, has_led, detector, progress)
    return _observations(reader, scenario, acc, [*warnings, *notes], progress)


def _plan(reader: LogReader, scenario: Scenario, detector: Detector | None
          ) -> tuple[list[str], dict[str, bool], bool, list[str]]:
    """Which robots have an LED topic, whether any needs the front end, and the warning about
    log robots the scenario does not have; a :class:`LogError` where a topic is missing."""
    present = {t.topic for t in reader.topics()}
    log_robots = [r for r in reader.robots() if r]
    names = scenario.names
    warnings: list[str] = []
    extra = [r for r in log_robots if r not in names]
    if extra:
        warnings.append(f"{reader.path}: robots {', '.join(extra)} are in the log but not in "
                        f"the scenario ({scenario.source}); they are ignored")
    for name in names:
        if f"/{name}/odom" not in present:
            raise LogError(f"{reader.path}: required topic /{name}/odom is missing (robot "
                           f"{name!r} of {scenario.source}); record it or remove the robot "
                           f"from the scenario; topics present: "
                           f"{', '.join(sorted(present)) or 'none'}")
    has_led = {name: f"/{name}/led" in present for name in names}
    has_images = {name: any(t in present for t in (f"/{name}/camera/image_raw",
                                                    f"/{name}/camera/image_raw/compressed"))
                  for name in names}
    for name in names:
        if not has_led[name] and has_images[name] and detector is None:
            raise LogError(f"{reader.path}: robot {name!r} has images but no /{name}/led "
                           "topic; run `vo-mrcl detect` first")
    uses_detector = any(has_images[n] and not has_led[n] for n in names)
    return names, has_led, uses_detector, warnings


_KINDS = {Odometry, LedObservation, GroundTruth, Image, CameraInfo, StaticTransform}


def _read_records(reader: LogReader, scenario: Scenario, names: list[str],
                  has_led: dict[str, bool], detector: Detector | None,
                  progress: Progress | None) -> tuple[dict[str, _Collector], list[str]]:
    """Every record of the robots through :func:`_add_record`, one at a time: the
    accumulators and the calibration warnings."""
    acc = {name: _Collector(name) for name in names}
    notes: list[str] = []
    time_range = reader.time_range_ns()
    last_report = 0
    for count, record in enumerate(reader.records(kinds=_KINDS, robots=names)):
        _add_record(acc, record, scenario, has_led, detector, notes, reader.path)
        if progress is not None and time_range and count - last_report >= 2000:
            last_report = count
            span = max(1, time_range[1] - time_range[0])
            progress(min(1.0, (record.stamp_ns - time_range[0]) / span))
    return acc, notes


def _read_columns(reader: LogReader, scenario: Scenario, names: list[str],
                  has_led: dict[str, bool], progress: Progress | None
                  ) -> tuple[dict[str, _Collector], list[str]]:
    """:func:`_read_records` with the odometry and ground truth read as columns
    (:meth:`LogReader.records_and_poses`), the same values. Raises :class:`PoseColumnsError`
    where they do not fit, or where they hold an error (a clock reset, non-finite odometry),
    for the reading record by record to report."""
    acc = {name: _Collector(name) for name in names}
    notes: list[str] = []
    batches: dict[tuple[str, type], list[PoseBatch]] = {}
    time_range = reader.time_range_ns()

    def take(batch: PoseBatch) -> None:
        batches.setdefault((batch.robot, batch.kind), []).append(batch)
        if progress is not None and time_range:
            span = max(1, time_range[1] - time_range[0])
            progress(min(1.0, (int(batch.log_times[-1]) - time_range[0]) / span))

    for record in reader.records_and_poses(_KINDS, names, take):
        _add_record(acc, record, scenario, has_led, None, notes, reader.path)
    for (robot, kind), parts in batches.items():
        log_times = np.concatenate([b.log_times for b in parts])
        order = np.argsort(log_times, kind="stable")  # the order records() yields them
        stamps = np.concatenate([b.stamps_ns for b in parts])[order]
        poses = np.concatenate([b.poses for b in parts])[order]
        newest = np.maximum.accumulate(stamps)
        if np.any(newest[:-1] - stamps[1:] > CLOCK_RESET_NS) or (
                kind is Odometry and not np.all(np.isfinite(poses))):
            raise PoseColumnsError(f"/{robot}: clock reset or non-finite pose")
        a = acc[robot]
        if kind is Odometry:
            a.odom_ns.frombytes(stamps.tobytes())
            a.odom.frombytes(poses.tobytes())
        else:
            a.gt_ns.frombytes(stamps.tobytes())
            a.gt.frombytes(poses.tobytes())
    return acc, notes


def _add_record(acc: dict[str, _Collector], record: Record, scenario: Scenario,
                has_led: dict[str, bool], detector: Detector | None, notes: list[str],
                path: object) -> None:
    """One record into its robot's accumulator (see :func:`collect`); calibration records
    are checked against the scenario, their warnings added to ``notes``."""
    kind = type(record)  # the high-rate kinds first
    if kind is not Odometry and kind is not GroundTruth and \
            isinstance(record, CameraInfo | StaticTransform):
        note = check_calibration(record, scenario, path)
        if note and note not in notes:
            notes.append(note)
        return
    a = acc.get(record.robot)
    if a is None:
        return
    _check_clock(a, record, path)
    if type(record) is Odometry:  # not kind: mypy narrows only this spelling
        x, y, yaw = record.x_m, record.y_m, record.yaw_rad
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            raise LogError(f"{path}: /{record.robot}/odom at {record.stamp_ns} ns: "
                           "non-finite pose; fix the odometry source")
        a.odom_ns.append(record.stamp_ns)
        a.odom.extend((x, y, yaw))
    elif isinstance(record, GroundTruth):
        a.gt_ns.append(record.stamp_ns)
        position, q = record.position_m, record.quat_xyzw
        a.gt.extend((position[0], position[1], yaw_of_quat(*q)))
    elif isinstance(record, LedObservation):
        if has_led[record.robot]:
            a.frames.append(record.stamp_ns)
            _add_led(a, record, scenario)
    elif isinstance(record, Image) and not has_led[record.robot]:
        a.frames.append(record.stamp_ns)
        assert detector is not None
        for obs in detector(record.robot, record):
            _add_led(a, obs, scenario)


def _observations(reader: LogReader, scenario: Scenario, acc: dict[str, _Collector],
                  warnings: list[str], progress: Progress | None) -> Observations:
    """The observations of every robot from its accumulator (sorted, checked)."""
    robots: dict[str, RobotObservations] = {}
    truth: dict[str, Trajectory] = {}
    for name in scenario.names:
        a = acc[name]
        if not a.odom_ns:
            raise LogError(f"{reader.path}: /{name}/odom has no messages; the topic is required")
        stamps, poses = _strictly_increasing(a.odom_ns, a.odom)
        _check_odometry_jumps(name, stamps, poses, reader.path)
        led_stamps = np.frombuffer(a.leds.stamps, np.int64) if a.leds else np.zeros(0, np.int64)
        leds = a.leds.table(np.argsort(led_stamps, kind="stable"))  # as sorted(key=stamp)
        a.leds = _LedColumns(name)  # the buffers go now, not at the end of collect()
        # The robot's own sensors on the fleet's clock ([[robots]] clock_offset_s).
        offset_ns = scenario.robot(name).clock_offset_ns
        frames = np.unique(np.frombuffer(a.frames, np.int64)) if a.frames \
            else np.zeros(0, np.int64)
        robots[name] = RobotObservations(
            robot=name, camera=scenario.robot(name).camera,
            odometry=OdometryTrack(name, stamps - offset_ns, poses),
            leds=leds.shifted(-offset_ns) if offset_ns else leds,
            frame_stamps_ns=frames - offset_ns,
            undecoded=a.undecoded, unknown_ids=a.unknown_ids, map_mismatch=a.map_mismatch,
            non_finite=a.non_finite, bad_covariance=a.bad_covariance)
        if a.gt_ns:
            gt_stamps, gt_poses = _strictly_increasing(a.gt_ns, a.gt)
            truth[name] = Trajectory(name, gt_stamps, gt_poses)
        warnings += led_count_warnings(str(reader.path), name, LedCounts(
            a.undecoded, a.unknown_ids, a.map_mismatch, a.non_finite, a.bad_covariance))
    if progress is not None:
        progress(1.0)
    return Observations(scenario, robots, truth, warnings, str(reader.path))


def check_calibration(record: CameraInfo | StaticTransform, scenario: Scenario,
                      path: object) -> str | None:
    """CameraInfo and /tf_static, when present, must agree with the scenario (the contract).
    A camera whose scenario extrinsic has a ``sigma`` (estimated, or corrected by ``smooth
    --write-map``) may differ from the /tf_static the log was recorded with: the warning to
    give, the scenario's extrinsic used."""
    names = scenario.names
    if isinstance(record, CameraInfo):
        if record.robot not in names:
            return None
        cam = scenario.robot(record.robot).camera
        topic = f"/{record.robot}/camera/camera_info"
        if (record.width, record.height) != (cam.width, cam.height):
            raise LogError(f"{path}: {topic}: size {record.width}x{record.height} disagrees "
                           f"with the scenario's {cam.width}x{cam.height}; fix the scenario "
                           "or pass --scenario")
        k = np.asarray(record.k, float).reshape(3, 3)
        if not np.allclose(k, cam.K, rtol=1e-6, atol=1e-6):
            raise LogError(f"{path}: {topic}: k = {k.ravel().tolist()} disagrees with the "
                           f"scenario's fx, fy, cx, cy; fix the scenario or pass --scenario")
        d = np.zeros(5)
        d[: min(5, len(record.d))] = np.asarray(record.d[:5], float)
        if not np.allclose(d[:4], cam.distortion, atol=1e-9) or abs(d[4]) > 1e-12:
            raise LogError(f"{path}: {topic}: d = {list(record.d)} disagrees with the scenario's "
                           "distortion (k1 k2 p1 p2, k3 = 0); fix the scenario")
        return None
    robot = record.child_frame.split("/")[0]
    if robot not in names or record.child_frame != f"{robot}/camera_optical" \
            or record.parent_frame != f"{robot}/base_footprint":
        return None
    cam = scenario.robot(robot).camera
    dt = np.linalg.norm(np.subtract(record.translation_m, cam.translation_base_camera_m))
    R = quat_to_rotation(np.asarray(record.quat_xyzw) / np.linalg.norm(record.quat_xyzw))
    angle = np.arccos(np.clip((np.trace(R.T @ cam.T_base_camera[:3, :3]) - 1) / 2, -1, 1))
    if dt <= 1e-3 and angle <= 1e-3:
        return None
    where = (f"{path}: /tf_static: {record.parent_frame} -> {record.child_frame} is "
             f"{dt * 1000:.1f} mm / {np.degrees(angle):.2f} deg from the scenario's camera "
             "extrinsic")
    if any(sigma > 0 for sigma in cam.extrinsic_sigma):
        return f"{where}; the scenario's (it has a sigma: calibrated) is used"
    raise LogError(f"{where}; fix [camera.extrinsic] or the log")


def _check_clock(a: _Collector, record: Record, path: object) -> None:
    """A LogError if ``record``'s stamp is a clock reset on its topic (see :func:`collect`)."""
    newest = a.newest.get(type(record))
    if newest is None or record.stamp_ns > newest:
        a.newest[type(record)] = record.stamp_ns
    elif newest - record.stamp_ns > CLOCK_RESET_NS:
        raise LogError(f"{path}: {topic_for(record)}: header stamp jumps back "
                       f"{(newest - record.stamp_ns) / 1e9:.3f} s (to {record.stamp_ns} ns "
                       f"after {newest} ns): a clock reset mixes two time bases; split the "
                       "log at the reset (e.g. mcap filter) or fix the robot's clock")


def _check_odometry_jumps(robot: str, stamps_ns: NDArray[np.int64], poses: FloatArray,
                          path: object) -> None:
    """A LogError at the first implausible odometry jump (see MAX_ODOMETRY_JUMP_M)."""
    if len(stamps_ns) < 2:
        return
    step_m = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    dt_s = np.diff(stamps_ns) / 1e9
    bad = np.flatnonzero((step_m > MAX_ODOMETRY_JUMP_M) & (step_m > MAX_ODOMETRY_SPEED_MPS * dt_s))
    if bad.size:
        k = int(bad[0])
        raise LogError(f"{path}: /{robot}/odom: the pose jumps {step_m[k]:.2f} m in "
                       f"{dt_s[k]:.3f} s at {int(stamps_ns[k + 1])} ns: a clock reset or an "
                       "odometry reset merges two tracks; split the log there or fix the "
                       "odometry source")


def _add_led(a: _Collector, obs: LedObservation, scenario: Scenario) -> None:
    usable = screen_led(obs, scenario, a)
    if usable is not None:
        a.leds.append(usable)


def screen_led(obs: LedObservation, scenario: Scenario, counts: _Collector | LedCounts
               ) -> LedObservation | None:
    """The observation as an estimator may use it (unusable parts cleared: see
    :func:`_sanitized`), or None when it is undecoded, not in the map or unusable; what was
    wrong is counted in ``counts`` (any object with :class:`_Collector`'s counters)."""
    if obs.led_id == 0:
        counts.undecoded += 1
        return None
    led = scenario.leds.get(obs.led_id)
    if led is None:
        counts.unknown_ids += 1
        return None
    clean = _sanitized(obs, scenario.robot(obs.robot).camera, counts)
    if clean is None:
        counts.non_finite += 1
        return None
    world = [float(c) for c in clean.position_world_m]
    if all(map(math.isfinite, world)) and math.sqrt(sum(
            (a - b) ** 2 for a, b in zip(world, led.position_world_m, strict=True))) > \
            MAP_TOLERANCE_M:
        counts.map_mismatch += 1
    return clean


@dataclass
class LedCounts:
    """LED observations dropped or repaired by :func:`screen_led`, by cause."""

    undecoded: int = 0
    unknown_ids: int = 0
    map_mismatch: int = 0
    non_finite: int = 0
    bad_covariance: int = 0


def led_count_warnings(source: str, robot: str, counts: LedCounts) -> list[str]:
    """The warnings that say how many of ``robot``'s LED observations were dropped or
    repaired, and why (undecoded ones are normal and not warned about)."""
    causes = (
        (counts.unknown_ids, "observations have an led_id not in the scenario's map; they are "
         "ignored"),
        (counts.non_finite, "observations have neither finite pixels in the image nor a finite "
         "position_camera in front of the camera; they are ignored"),
        (counts.bad_covariance, "covariances are not finite and positive definite; the "
         "scenario's [noise] defaults are used"),
        (counts.map_mismatch, "observations give a position_world that disagrees with the map; "
         "the map is used"))
    return [f"{source}: /{robot}/led: {n} {what}" for n, what in causes if n]


def _valid_covariance(values: tuple[float, ...], n: int) -> bool:
    """All zero (= use the default), or a finite symmetric positive-definite n x n matrix
    (n = 2 or 3; row-major). Plain arithmetic: it runs for every message."""
    if len(values) != n * n or not all(map(math.isfinite, values)):
        return False
    if not any(values):
        return True
    m = [float(v) for v in values]
    scale = max(map(abs, m))
    for i in range(n):
        for j in range(i):
            upper, lower = m[i + n * j], m[j + n * i]
            if abs(upper - lower) > 1e-12 * scale + 1e-6 * min(abs(upper), abs(lower)):
                return False
    # Positive definite <=> every pivot of the LDL^T factorization (lower triangle) is > 0.
    if n == 2:
        a, b, d = m[0], m[2], m[3]
        return a > 0 and d - b * b / a > 0
    a, b, d, c, e, f = m[0], m[3], m[4], m[6], m[7], m[8]
    if not a > 0:
        return False
    d2 = d - b * b / a
    if not d2 > 0:
        return False
    e2 = e - c * b / a
    return f - c * c / a - e2 * e2 / d2 > 0


def _sanitized(obs: LedObservation, camera: Camera, a: _Collector | LedCounts
               ) -> LedObservation | None:
    """The observation with unusable parts cleared, or None if nothing usable is left.

    Pixels must be finite and inside the image (with one image of margin: a centroid can sit
    just off the edge), else they are set to NaN and ``position_camera`` is used (the
    contract's rule); ``position_camera`` must be finite with the LED in front of the camera.
    A covariance that is not finite and positive definite is replaced by zeros (= the
    scenario default) and counted in ``bad_covariance``; a radius outside
    [:data:`MIN_RADIUS_PX`, image size] becomes NaN (unknown). Without this a single bad
    message can give a singular system or, through the rolling-shutter time of row ``v``, a
    node span of years.
    """
    changes: dict[str, Any] = {}
    u, v = obs.u, obs.v
    finite = math.isfinite  # plain floats: this runs for every observation
    pixels_ok = bool(finite(u) and finite(v)
                     and -camera.width <= u <= 2 * camera.width
                     and -camera.height <= v <= 2 * camera.height)
    if not pixels_ok and (finite(u) or finite(v)):
        changes["u"] = changes["v"] = float("nan")
    p = [float(c) for c in obs.position_camera_m]
    position_ok = all(map(finite, p)) and p[2] > 0
    if not pixels_ok and not position_ok:
        return None
    if not _valid_covariance(obs.pixel_covariance, 2):
        changes["pixel_covariance"] = (0.0,) * 4
        a.bad_covariance += 1
    if not _valid_covariance(obs.position_covariance, 3):
        changes["position_covariance"] = (0.0,) * 9
        a.bad_covariance += 1
    r = obs.radius_px
    if not math.isnan(r) and not (MIN_RADIUS_PX <= r <= max(camera.width, camera.height)):
        changes["radius_px"] = float("nan")
    return dataclasses.replace(obs, **changes) if changes else obs


def _strictly_increasing(stamps: array[int], values: array[float]
                         ) -> tuple[NDArray[np.int64], FloatArray]:
    """Sort by stamp and keep the first of duplicated stamps; ``values`` is flat (x, y, yaw)."""
    t = np.frombuffer(stamps, np.int64) if stamps else np.zeros(0, np.int64)
    v = (np.frombuffer(values, np.float64) if values else np.zeros(0)).reshape(-1, 3)
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return t[keep], v[keep]
