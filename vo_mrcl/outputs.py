"""The output folder of a run, written atomically, and read back for ``vo-mrcl report DIR...``.

Layout of ``DIR`` (every file is written into ``DIR.partial-<pid>``, which is renamed to ``DIR``
only when complete; the online run's TUM files grow there as ``<name>.tum.partial`` while it
runs, :class:`OnlinePoseFiles`, so a run that dies leaves its poses so far under those names)::

    <robot>.tum                        primary method's estimate (TUM: t x y z qx qy qz qw)
    ground_truth/<robot>.tum           truth at the primary's scored stamps (for evo_ape)
    ground_truth/full/<robot>.tum      truth as logged (used to rebuild reports)
    methods/<method>/<robot>.tum       every method (the primary too, and the online filter)
    methods/<method>/<robot>.truth.tum truth at that method's scored stamps
    methods/<method>/covariances.npz   (N, 3, 3) (x, y, yaw) covariances per robot
    estimates.json                     per method: status, counts, no-LED intervals, info
    estimates.mcap                     ROS 2 messages for Foxglove / rosbags (see below)
    report.json, *.png                 the report (vo_mrcl.report)
    scenario.toml, settings.json       the scenario text and the settings used

``estimates.mcap``: ``/<robot>/estimate`` (``geometry_msgs/msg/PoseWithCovarianceStamped``, one
per pose), ``/<robot>/estimate_online`` (the online filter's estimate, when given),
``/<robot>/path`` and ``/<robot>/path_online`` (``nav_msgs/msg/Path``, once, at the end),
``/<robot>/truth_path`` (the ground truth as a Path), other methods under
``/<method>/<robot>/...``, and ``/led_map`` (``visualization_msgs/msg/MarkerArray``), all in
frame ``world``. The truth TUM files are written with the estimate's z so that evo's 3-D APE
equals the horizontal error.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import json
import os
import re
import shutil
from array import array
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from vo_mrcl.cdr import encode_path, encode_poses_with_covariance
from vo_mrcl.errors import LogError, LogWriteError
from vo_mrcl.estimates import (
    Estimates,
    RobotResult,
    Trajectory,
    format_tum,
    read_tum,
    write_text_atomic,
    write_tum,
)
from vo_mrcl.figure_worker import FigureWorker
from vo_mrcl.geometry import interpolate_se2, wrap_angle, yaw_to_quat
from vo_mrcl.logio import LogWriter
from vo_mrcl.metrics import pose_errors, spread_sample
from vo_mrcl.plots import write_figures
from vo_mrcl.report import Report, build_report, report_to_json
from vo_mrcl.scenario import Scenario, parse_scenario
from vo_mrcl.settings import SECTIONS

if TYPE_CHECKING:
    from vo_mrcl.streaming import NodePoses

OUTPUT_VERSION = 1
ESTIMATES_JSON = "estimates.json"
REPORT_JSON = "report.json"
ESTIMATES_MCAP = "estimates.mcap"
# Variance given to the pose components a planar estimate does not estimate (z, roll, pitch).
UNESTIMATED_VARIANCE = 1e6
PAYLOAD_BLOCK = 1024  # pose messages encoded at once: fast, and bounded memory on long runs
MAX_TRUTH_PATH_POSES = 5000  # the truth Path is decimated to at most this many poses
POSE_FILE_BLOCK = 256  # online poses formatted and appended at a time (a robot's ~25 s)


@dataclass
class OutputSummary:
    """What :func:`write_output_dir` wrote."""

    path: Path
    files: list[str]
    report: Report


@dataclass
class OutputDir:
    """An output folder read back: every method, the truth and scenario if saved."""

    path: Path
    estimates: list[Estimates]
    primary: str
    online: str | None
    truth: dict[str, Trajectory] | None
    scenario: Scenario | None
    settings: dict[str, Any] = field(default_factory=dict)
    report_json: dict[str, Any] | None = None


# --- writing ---------------------------------------------------------------------------------


def safe_name(name: str) -> str:
    """A file/folder-safe form of a method name."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return cleaned or "estimate"


def _topic_name(name: str) -> str:
    """A ROS-topic-safe token (letters, digits, underscores, not starting with a digit)."""
    token = re.sub(r"[^A-Za-z0-9_]+", "_", name).strip("_") or "estimate"
    return token if not token[0].isdigit() else f"m_{token}"


def check_output_dir(out: Path, inputs: Sequence[str | Path], overwrite: bool) -> None:
    resolved = out.resolve()
    for item in inputs:
        src = Path(item).resolve()
        if src == resolved:
            raise LogWriteError(f"{out}: is the input log; give another output folder")
        if resolved in src.parents:
            raise LogWriteError(f"{out}: contains the input {item}; give another output folder")
    if out.exists() and not out.is_dir():
        raise LogWriteError(f"{out}: exists and is not a folder; give another output folder")
    if out.exists() and not overwrite:
        raise LogWriteError(f"{out}: already exists; remove it or pass --force")
    if not out.parent.exists():
        raise LogWriteError(f"{out.parent}: no such folder; create it first")
    # Checked before the job runs, so that a long estimate is not lost at the end.
    if not os.access(out.parent, os.W_OK | os.X_OK):
        raise LogWriteError(f"{out.parent}: not writable, so {out.name} cannot be created; "
                            "give an output folder in a writable place")


def folder_write_error(out: Path, why: str) -> LogWriteError:
    """The one-line error for an output folder that could not be written."""
    return LogWriteError(f"{out}: cannot write the output folder ({why}); check space and "
                         "permissions")


def write_output_dir(
    out_dir: str | Path,
    estimates: Estimates | Sequence[Estimates],
    *,
    truth: Mapping[str, Trajectory] | None = None,
    scenario: Scenario | None = None,
    settings: Mapping[str, Any] | None = None,
    online: Estimates | None = None,
    report: Report | None = None,
    inputs: Sequence[str | Path] = (),
    overwrite: bool = False,
    figures: bool = True,
    figure_worker: FigureWorker | None = None,
    streamed: OnlinePoseFiles | None = None,
) -> OutputSummary:
    """Write the output folder ``out_dir`` atomically (layout in the module docstring).

    ``estimates``: the primary method first, then any others; ``online``: the online mode's
    filtered estimate (written as ``/<robot>/estimate_online`` and scored as a method);
    ``report``: built with :func:`vo_mrcl.report.build_report` when None; ``inputs``: the input
    log(s), never overwritten. Refuses an existing ``out_dir`` unless ``overwrite``, which
    replaces it only once the new folder is complete. ``figure_worker``: draws the figures
    while the other files are written (:mod:`vo_mrcl.figure_worker`). ``streamed``: the TUM
    files an online run wrote into the partial folder as it went (:class:`OnlinePoseFiles`),
    renamed into place where they hold the estimate. Raises :class:`LogWriteError`.
    """
    out = Path(out_dir).resolve()  # "." or "x/" have no name to derive the partial from
    methods = [estimates] if isinstance(estimates, Estimates) else list(estimates)
    if not methods:
        raise ValueError("write_output_dir needs at least one Estimates")
    everything = methods + ([online] if online is not None else [])
    folders = _method_folders(everything)
    check_output_dir(out, inputs, overwrite)
    if report is None:
        report = build_report(everything, truth, scenario)

    tmp = partial_dir(out)
    if streamed is not None and streamed.folder != tmp:
        raise ValueError(f"streamed files are in {streamed.folder}, not in {tmp}")
    if tmp.exists() and streamed is None:
        shutil.rmtree(tmp)
    try:
        tmp.mkdir(exist_ok=streamed is not None)
        if figures and figure_worker is not None:
            figure_worker.submit(report, tmp)
        try:
            _write_contents(tmp, methods, online, folders, truth, scenario, settings, report,
                            figures, figure_worker, streamed)
        finally:
            if figure_worker is not None:
                figure_worker.close()  # before the partial folder may be removed
        if streamed is not None:
            streamed.close()  # what it streamed and the writer did not take goes
        files = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file())
        _commit(tmp, out, overwrite)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise folder_write_error(out, err.strerror or str(err)) from err
    except LogWriteError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        cause = err.__cause__
        if str(tmp) not in str(err):
            raise
        # A file inside the partial folder failed: name the folder the user asked for.
        why = getattr(cause, "strerror", None) or str(cause or err)
        raise folder_write_error(out, why) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return OutputSummary(out, files, report)


def partial_dir(out_dir: str | Path) -> Path:
    """The folder ``out_dir`` is written into until complete: ``<out_dir>.partial-<pid>``."""
    out = Path(out_dir).resolve()
    return out.with_name(f"{out.name}.partial-{os.getpid()}")


def _method_folders(methods: list[Estimates]) -> list[str]:
    out: list[str] = []
    for est in methods:
        name, k = safe_name(est.method), 2
        while name in out:
            name, k = f"{safe_name(est.method)}-{k}", k + 1
        out.append(name)
    return out


def _commit(tmp: Path, out: Path, overwrite: bool) -> None:
    """Rename the finished ``tmp`` to ``out``; an old ``out`` is moved aside first and removed
    after, so ``out`` is always either the old or the new complete folder."""
    if out.exists():
        if not overwrite:
            raise LogWriteError(f"{out}: already exists; remove it or pass --force")
        old = out.with_name(f"{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        try:
            os.replace(tmp, out)
        except OSError:
            os.replace(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def _write_contents(tmp: Path, methods: list[Estimates], online: Estimates | None,
                    folders: list[str], truth: Mapping[str, Trajectory] | None,
                    scenario: Scenario | None, settings: Mapping[str, Any] | None,
                    report: Report, figures: bool, figure_worker: FigureWorker | None,
                    streamed: OnlinePoseFiles | None) -> None:
    everything = methods + ([online] if online is not None else [])
    primary = methods[0]
    if truth:
        (tmp / "ground_truth" / "full").mkdir(parents=True)
        for name, tr in truth.items():
            write_tum(tmp / "ground_truth" / "full" / f"{name}.tum", tr)
    for est, folder in zip(everything, folders, strict=True):
        d = tmp / "methods" / folder
        d.mkdir(parents=True, exist_ok=streamed is not None)
        covs: dict[str, Any] = {}  # Any: savez_compressed(**covs) also has allow_pickle: bool
        for name, result in est.robots.items():
            # The primary's files at the top are the same texts.
            _put_tum([d / f"{name}.tum", *([tmp / f"{name}.tum"] if est is primary else [])],
                     result.trajectory, streamed)
            if result.trajectory.covariances is not None:
                covs[name] = result.trajectory.covariances
            if truth and name in truth:  # a block at a time: a long run's text is large
                write_tum(d / f"{name}.truth.tum",
                          truth_at_estimates(result.trajectory, truth[name]))
                if est is primary:
                    shutil.copyfile(d / f"{name}.truth.tum", tmp / "ground_truth" / f"{name}.tum")
        if covs:
            np.savez_compressed(d / "covariances.npz", **covs)
    # metadata
    meta = {
        "version": OUTPUT_VERSION,
        "primary": folders[0],
        "online": folders[-1] if online is not None else None,
        "methods": [_method_json(est, folder) for est, folder in
                    zip(everything, folders, strict=True)],
    }
    _write_json(tmp / ESTIMATES_JSON, meta)
    if scenario is not None and scenario.text:
        (tmp / "scenario.toml").write_text(scenario.text, encoding="utf-8")
    _write_json(tmp / "settings.json", _settings_json(scenario, settings))
    write_estimates_mcap(tmp / ESTIMATES_MCAP, methods, online=online, truth=truth,
                         scenario=scenario, method_topics=folders)
    report_data = report_to_json(report)
    if figures:
        drawn = figure_worker.result() if figure_worker is not None else \
            write_figures(report, tmp)
        report_data["figures"] = [p.name for p in drawn]
    _write_json(tmp / REPORT_JSON, report_data)


def _put_tum(paths: list[Path], trajectory: Trajectory, streamed: OnlinePoseFiles | None
             ) -> None:
    """Each of ``paths`` gets the TUM text of ``trajectory``: the streamed file where it holds
    it, else the text, formatted once."""
    left = [p for p in paths if streamed is None or not streamed.claim(p, trajectory)]
    if left:
        text = format_tum(trajectory)
        for path in left:
            write_text_atomic(path, text)


def truth_at_estimates(estimate: Trajectory, truth: Trajectory) -> Trajectory:
    """The truth interpolated at the estimate's scored stamps (those :func:`pose_errors` keeps),
    with the estimate's z: evo associates it one to one with the estimate."""
    err = pose_errors(estimate, truth)
    poses = (interpolate_se2(truth.stamps_ns, truth.poses, err.stamps_ns) if len(err.stamps_ns)
             else np.zeros((0, 3)))
    return Trajectory(truth.robot, err.stamps_ns, poses, z_m=estimate.z_m)


def _method_json(est: Estimates, folder: str) -> dict[str, Any]:
    return {
        "method": est.method, "folder": folder, "info": _jsonable(est.info),
        "robots": {name: {
            "status": r.status, "reason": r.reason, "observation_times": r.observation_times,
            "unsolved_times": r.unsolved_times, "rejected_observations": r.rejected_observations,
            "no_led_intervals_ns": np.asarray(r.no_led_intervals_ns).reshape(-1, 2).tolist(),
            "degraded_intervals_ns":
                np.asarray(r.degraded_intervals_ns).reshape(-1, 2).tolist(),
            "z_m": r.trajectory.z_m, "poses": len(r.trajectory),
        } for name, r in est.robots.items()},
    }


def _settings_json(scenario: Scenario | None, settings: Mapping[str, Any] | None) -> Any:
    data: dict[str, Any] = {"settings": _jsonable(dict(settings or {}))}
    if scenario is not None:
        data["scenario_source"] = scenario.source
        for table in SECTIONS:
            data[table] = _jsonable(dataclasses.asdict(getattr(scenario, table)))
    return data


def _jsonable(value: Any) -> Any:
    """Plain JSON data of settings/info values (numpy, paths, dataclasses); NaN -> None."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    return str(value)


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")


# --- the online run's TUM files, as its poses come -------------------------------------------


def _partial_file(path: Path) -> Path:
    return path.with_name(f"{path.name}.partial")


class _TumAppender:
    """One TUM text appended to each of ``paths`` (as ``<name>.partial``) as its poses come, a
    block at a time. Poses out of stamp order make it ``broken``: it stops, and the output
    folder's writer formats that file from the estimate instead."""

    def __init__(self, robot: str, paths: Sequence[Path], block: int) -> None:
        self.robot, self.block = robot, block
        self.stamps_ns, self.poses = array("q"), array("d")  # added, not yet written
        self.rows = 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.broken = False
        self.files: dict[Path, IO[str]] = {}
        for path in paths:  # open for the whole run, appended to as the poses come
            self.files[path] = open(_partial_file(path), "w", encoding="utf-8")  # noqa: SIM115

    def add(self, stamp_ns: int, pose: tuple[float, float, float]) -> None:
        if self.last_ns is not None and stamp_ns <= self.last_ns:
            self.broken = True
        if self.broken:
            return
        self.stamps_ns.append(stamp_ns)
        self.poses.extend(pose)
        if self.first_ns is None:
            self.first_ns = stamp_ns
        self.last_ns = stamp_ns
        self.rows += 1
        if len(self.stamps_ns) >= self.block:
            self.flush()

    def flush(self) -> None:
        """Append the poses added since the last flush (yaw wrapped, as the estimate's)."""
        if not self.stamps_ns or self.broken:
            return
        poses = np.frombuffer(self.poses, np.float64).reshape(-1, 3).copy()
        poses[:, 2] = wrap_angle(poses[:, 2])
        text = format_tum(Trajectory(self.robot, np.frombuffer(self.stamps_ns, np.int64).copy(),
                                     poses))
        del self.stamps_ns[:], self.poses[:]
        for f in self.files.values():
            f.write(text)
            f.flush()  # the file grows as the run goes, for whoever reads it meanwhile

    def holds(self, trajectory: Trajectory) -> bool:
        """Whether the text streamed is ``trajectory``'s (the same poses, by construction:
        checked by their count and end stamps)."""
        if self.broken or self.rows != len(trajectory) or trajectory.z_m != 0.0:
            return False
        return not self.rows or (self.first_ns == int(trajectory.stamps_ns[0])
                                 and self.last_ns == int(trajectory.stamps_ns[-1]))

    def commit(self, path: Path) -> None:
        self.flush()
        self.files.pop(path).close()
        os.replace(_partial_file(path), path)

    def drop(self, path: Path) -> None:
        self.files.pop(path).close()
        _partial_file(path).unlink(missing_ok=True)


class OnlinePoseFiles:
    """The per-pose TUM files of an online run, appended in the partial output folder
    (:func:`partial_dir`) as its nodes leave the estimator's window (:meth:`take`, the
    :class:`~vo_mrcl.streaming.NodePoses` of :meth:`~vo_mrcl.streaming.OnlineRecorder.take`):
    each robot's smoothed poses (``<robot>.tum`` and ``methods/<smoothed>/<robot>.tum``) and
    its filtered ones (``methods/<filtered>/<robot>.tum``). Each file grows as
    ``<name>.partial`` until :func:`write_output_dir` (``streamed=``) renames it into place;
    :meth:`discard` removes the folder. ``block``: poses buffered per file before they are
    appended (default :data:`POSE_FILE_BLOCK`)."""

    def __init__(self, out_dir: str | Path, robots: Sequence[str], *, smoothed: str = "online",
                 filtered: str = "online-filtered", block: int | None = None) -> None:
        self.out = Path(out_dir).resolve()
        self.folder = partial_dir(self.out)
        self._smoothed: dict[str, _TumAppender] = {}
        self._filtered: dict[str, _TumAppender] = {}
        block = POSE_FILE_BLOCK if block is None else block
        try:
            if self.folder.exists():
                shutil.rmtree(self.folder)
            top, by_filter = self.folder / "methods" / safe_name(smoothed), \
                self.folder / "methods" / safe_name(filtered)
            top.mkdir(parents=True)
            by_filter.mkdir()
            for r in robots:
                self._smoothed[r] = _TumAppender(r, [top / f"{r}.tum", self.folder / f"{r}.tum"],
                                                 block)
                self._filtered[r] = _TumAppender(r, [by_filter / f"{r}.tum"], block)
        except OSError as err:
            self.discard()
            raise self._error(err) from err
        self._by_path = {path: a for a in (*self._smoothed.values(), *self._filtered.values())
                         for path in a.files}

    def take(self, nodes: Iterable[NodePoses]) -> None:
        """Append the poses of ``nodes`` (in the order they left the window)."""
        try:
            for node in nodes:
                self._smoothed[node.robot].add(node.stamp_ns, node.smoothed)
                self._filtered[node.robot].add(node.stamp_ns, node.filtered)
        except OSError as err:
            raise self._error(err) from err

    def claim(self, path: Path, trajectory: Trajectory) -> bool:
        """Rename the streamed ``path`` into place if it holds ``trajectory`` (True); else
        remove it (False: the caller writes it)."""
        appender = self._by_path.pop(path, None)
        if appender is None:
            return False
        if appender.holds(trajectory):
            appender.commit(path)
            return True
        appender.drop(path)
        return False

    def close(self) -> None:
        """Remove the streamed files nobody claimed (the folder stays)."""
        for path, appender in list(self._by_path.items()):
            appender.drop(path)
        self._by_path.clear()

    def discard(self) -> None:
        """Close every file and remove the partial folder (a failed run leaves nothing)."""
        for appender in (*self._smoothed.values(), *self._filtered.values()):
            for f in appender.files.values():
                f.close()
            appender.files.clear()
        self._by_path = {}
        shutil.rmtree(self.folder, ignore_errors=True)

    def _error(self, err: OSError) -> LogWriteError:
        return folder_write_error(self.out, err.strerror or str(err))


# --- estimates.mcap --------------------------------------------------------------------------


def _stamp(stamp_ns: int) -> dict[str, int]:
    return {"sec": int(stamp_ns) // 1_000_000_000, "nanosec": int(stamp_ns) % 1_000_000_000}


def _pose_dict(x: float, y: float, z: float, q: np.ndarray) -> dict[str, Any]:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]),
                            "w": float(q[3])}}


def covariances_6x6(cov_xyyaw: np.ndarray | None, n: int) -> np.ndarray:
    """Row-major 6x6 covariances (n, 36) of (x, y, z, roll, pitch, yaw) from the (n, 3, 3) of
    (x, y, yaw); z, roll and pitch get :data:`UNESTIMATED_VARIANCE`. All zero when
    ``cov_xyyaw`` is None (ROS: unknown)."""
    full = np.zeros((n, 6, 6))
    if cov_xyyaw is not None:
        idx = np.array([0, 1, 5])
        full[:, idx[:, None], idx] = cov_xyyaw
        full[:, [2, 3, 4], [2, 3, 4]] = UNESTIMATED_VARIANCE
    return full.reshape(n, 36)


def pose_payloads(trajectory: Trajectory, frame_id: str = "world") -> Iterator[bytes]:
    """CDR ``PoseWithCovarianceStamped``, one per pose, encoded ``PAYLOAD_BLOCK`` poses at a
    time as they are consumed."""
    covs = trajectory.covariances
    for start in range(0, len(trajectory), PAYLOAD_BLOCK):
        part = slice(start, start + PAYLOAD_BLOCK)
        poses = trajectory.poses[part]
        yield from encode_poses_with_covariance(
            trajectory.stamps_ns[part], frame_id,
            np.c_[poses[:, :2], np.full(len(poses), trajectory.z_m)], yaw_to_quat(poses[:, 2]),
            covariances_6x6(None if covs is None else covs[part], len(poses)))


def path_payload(trajectory: Trajectory, frame_id: str = "world",
                 max_poses: int | None = None) -> bytes:
    """CDR ``nav_msgs/Path`` of the trajectory (at most ``max_poses``, evenly spread), stamped
    at its last pose."""
    n = len(trajectory)
    index = spread_sample(n, max_poses)
    poses = trajectory.poses[index]
    xyz = np.c_[poses[:, :2], np.full(len(index), trajectory.z_m)]
    end = int(trajectory.stamps_ns[-1]) if n else 0
    return encode_path(end, frame_id, trajectory.stamps_ns[index], xyz,
                       yaw_to_quat(poses[:, 2]).reshape(-1, 4))


def led_map_message(scenario: Scenario, stamp_ns: int) -> dict[str, Any]:
    """The LED map as a ``MarkerArray``: a yellow disk (thin cylinder) per LED, with its id."""
    markers = []
    for led in scenario.leds.values():
        x, y, z = led.position_world_m
        base = {"header": {"stamp": _stamp(stamp_ns), "frame_id": "world"},
                "action": 0, "pose": _pose_dict(x, y, z, np.array([0.0, 0.0, 0.0, 1.0])),
                "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "points": [],
                "colors": [], "texture_resource": "",
                "texture": {"header": {"stamp": _stamp(0), "frame_id": ""}, "format": "",
                            "data": b""},
                "uv_coordinates": [], "mesh_resource": "",
                "mesh_file": {"filename": "", "data": b""}, "mesh_use_embedded_materials": False}
        markers.append({**base, "ns": "leds", "id": led.id, "type": 3,  # CYLINDER
                        "scale": {"x": 2 * led.radius_m, "y": 2 * led.radius_m, "z": 0.02},
                        "color": {"r": 1.0, "g": 0.85, "b": 0.2, "a": 1.0}, "text": ""})
        label = dict(base)
        label["pose"] = _pose_dict(x, y, z + 0.15, np.array([0.0, 0.0, 0.0, 1.0]))
        markers.append({**label, "ns": "led_ids", "id": led.id, "type": 9,  # TEXT_VIEW_FACING
                        "scale": {"x": 0.0, "y": 0.0, "z": 0.15},
                        "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                        "text": f"LED {led.id}"})
    return {"markers": markers}


# A message (a dict, or CDR bytes), or a function making it (called when it is written).
Payload = dict[str, Any] | bytes
MessageOrMaker = Payload | Callable[[], Payload]


def write_estimates_mcap(
    path: str | Path,
    estimates: Estimates | Sequence[Estimates],
    *,
    online: Estimates | None = None,
    truth: Mapping[str, Trajectory] | None = None,
    scenario: Scenario | None = None,
    method_topics: Sequence[str] | None = None,
    overwrite: bool = False,
) -> None:
    """Write ``estimates.mcap`` (topics in the module docstring), in time order, atomically."""
    methods = [estimates] if isinstance(estimates, Estimates) else list(estimates)
    names = list(method_topics) if method_topics is not None else [e.method for e in methods]
    # One time-sorted stream per topic, merged lazily: an hour-long run has hundreds of
    # thousands of pose messages, which must not all sit in memory as dicts at once.
    streams: list[Iterator[tuple[int, str, str, MessageOrMaker]]] = []

    def poses(traj: Trajectory, topic: str) -> Iterator[tuple[int, str, str, bytes]]:
        for stamp, msg in zip(traj.stamps_ns, pose_payloads(traj), strict=True):
            yield int(stamp), topic, "geometry_msgs/PoseWithCovarianceStamped", msg

    def one(stamp_ns: int, topic: str, short: str, make: Callable[[], Payload]
            ) -> Iterator[tuple[int, str, str, Callable[[], Payload]]]:
        # The message is made when written, not here: heapq.merge takes the first item of
        # every stream up front, and a Path as dicts is ~1.5 KB a pose (issue 7).
        yield int(stamp_ns), topic, short, make

    def add_method(est: Estimates, prefix: str, suffix: str) -> None:
        for robot, result in est.robots.items():
            traj = result.trajectory
            streams.append(poses(traj, f"{prefix}/{robot}/estimate{suffix}"))
            if len(traj):
                streams.append(one(traj.stamps_ns[-1], f"{prefix}/{robot}/path{suffix}",
                                   "nav_msgs/Path",
                                   functools.partial(path_payload, traj)))

    add_method(methods[0], "", "")
    for est, name in zip(methods[1:], names[1:], strict=False):
        add_method(est, f"/{_topic_name(name)}", "")
    if online is not None:
        add_method(online, "", "_online")
    firsts = [int(r.trajectory.stamps_ns[0]) for e in [*methods, *([online] if online else [])]
              for r in e.robots.values() if len(r.trajectory)]
    for robot, tr in (truth or {}).items():
        if len(tr):
            firsts.append(int(tr.stamps_ns[-1]))
            streams.append(one(tr.stamps_ns[-1], f"/{robot}/truth_path", "nav_msgs/Path",
                               functools.partial(path_payload, tr,
                                                 max_poses=MAX_TRUTH_PATH_POSES)))
    if scenario is not None:
        start = min(firsts, default=0)
        streams.insert(0, one(start, "/led_map", "visualization_msgs/MarkerArray",
                              lambda: led_map_message(scenario, start)))
    with LogWriter(path, scenario_text=scenario.text if scenario is not None and scenario.text
                   else None, overwrite=overwrite) as writer:
        for stamp, topic, short, message in heapq.merge(*streams, key=lambda item: item[0]):
            payload = message() if callable(message) else message
            if isinstance(payload, bytes):
                writer.write_encoded(topic, short, payload, stamp)
            else:
                writer.write_message(topic, short, payload, stamp)


# --- reading back ----------------------------------------------------------------------------


def load_output_dir(path: str | Path) -> OutputDir:
    """Read an output folder written by :func:`write_output_dir` (for ``report DIR...``).

    Raises :class:`LogError` naming the missing or broken file.
    """
    d = Path(path)
    meta_path = d / ESTIMATES_JSON
    if not d.is_dir():
        raise LogError(f"{d}: not an output folder; give a folder written by smooth/online")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise LogError(f"{meta_path}: missing; {d} is not a complete vo-mrcl output "
                       "folder (run smooth/online again)") from err
    except (OSError, ValueError) as err:
        raise LogError(f"{meta_path}: cannot read ({err}); run smooth/online again") from err
    if not isinstance(meta, dict) or meta.get("version") != OUTPUT_VERSION:
        raise LogError(f"{meta_path}: unknown version {meta.get('version')!r} "
                       f"(expected {OUTPUT_VERSION}); rerun with this vo-mrcl")
    estimates = [_load_method(d, entry) for entry in meta.get("methods", [])]
    primary: str = meta.get("primary", "")
    online = meta.get("online")
    by_folder = {e["folder"]: e["method"] for e in meta.get("methods", [])}

    truth: dict[str, Trajectory] | None = None
    full = d / "ground_truth" / "full"
    if full.is_dir():
        truth = {p.stem: read_tum(p, p.stem) for p in sorted(full.glob("*.tum"))}
    scenario = None
    scenario_path = d / "scenario.toml"
    if scenario_path.is_file():
        scenario = parse_scenario(scenario_path.read_text(encoding="utf-8"),
                                  str(scenario_path))
    settings: dict[str, Any] = {}
    if (d / "settings.json").is_file():
        settings = _read_json(d / "settings.json")
    report_json = _read_json(d / REPORT_JSON) if (d / REPORT_JSON).is_file() else None
    return OutputDir(d, estimates, by_folder.get(primary, primary),
                     by_folder.get(online, online) if online else None, truth, scenario,
                     settings, report_json)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise LogError(f"{path}: cannot read ({err}); run smooth/online again") from err


def _load_method(d: Path, entry: dict[str, Any]) -> Estimates:
    folder = d / "methods" / str(entry.get("folder", ""))
    covs: dict[str, np.ndarray] = {}
    cov_path = folder / "covariances.npz"
    if cov_path.is_file():
        with np.load(cov_path, allow_pickle=False) as data:
            covs = {k: data[k] for k in data.files}
    robots: dict[str, RobotResult] = {}
    for name, info in entry.get("robots", {}).items():
        tum = folder / f"{name}.tum"
        if not tum.is_file():
            raise LogError(f"{tum}: missing; the output folder is incomplete (run again)")
        t = read_tum(tum, name)
        cov = covs.get(name)
        if cov is not None and cov.shape != (len(t), 3, 3):
            raise LogError(f"{cov_path}: {name} has covariances of shape {cov.shape} for "
                           f"{len(t)} poses; the folder is inconsistent (run again)")
        traj = Trajectory(name, t.stamps_ns, t.poses, cov, z_m=float(info.get("z_m", 0.0)))
        robots[name] = RobotResult(
            traj, status=info.get("status", "ok"), reason=info.get("reason", ""),
            observation_times=int(info.get("observation_times", 0)),
            unsolved_times=int(info.get("unsolved_times", 0)),
            rejected_observations=int(info.get("rejected_observations", 0)),
            no_led_intervals_ns=np.asarray(info.get("no_led_intervals_ns", []),
                                           np.int64).reshape(-1, 2),
            degraded_intervals_ns=np.asarray(info.get("degraded_intervals_ns", []),
                                             np.int64).reshape(-1, 2))
    return Estimates(str(entry.get("method", folder.name)), robots, dict(entry.get("info", {})))


def report_from_output_dirs(paths: Sequence[str | Path], static: bool | None = None) -> Report:
    """One report of every method in the given output folders (``vo-mrcl report DIR1 DIR2``).

    Each method is scored against its own folder's truth; methods are labelled
    ``<folder>/<method>`` when several folders are given.
    """
    loaded = [load_output_dir(p) for p in paths]
    estimates: list[Estimates] = []
    truths: list[Mapping[str, Trajectory] | None] = []
    labels: list[str] = []
    for out in loaded:
        for est in out.estimates:
            estimates.append(est)
            truths.append(out.truth)
            labels.append(est.method if len(loaded) == 1 else f"{out.path.name}/{est.method}")
    if not estimates:
        raise LogError(f"{paths[0]}: no methods in {ESTIMATES_JSON}; run smooth/online again")
    seen: set[str] = set()
    for i, label in enumerate(labels):
        base, k = label, 2
        while labels[i] in seen:
            labels[i], k = f"{base}#{k}", k + 1
        seen.add(labels[i])
    scenario = next((o.scenario for o in loaded if o.scenario is not None), None)
    return build_report(estimates, truths, scenario, labels=labels, static=static)
