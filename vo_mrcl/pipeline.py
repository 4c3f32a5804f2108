"""The pipeline: composes the stages into the jobs the CLI offers.

scenario + log reader -> (front end) -> observations -> closed-form seed -> graph
-> batch | online -> estimates -> metrics -> report -> output folder.

Every function here takes paths and settings and returns a result object; none prints.
"""

from __future__ import annotations

import functools
import time
from array import array
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vo_mrcl.errors import EstimationError, FrontEndError, LogError, ScenarioError
from vo_mrcl.estimates import Estimates, Trajectory
from vo_mrcl.logio import TF_STATIC, LogReader
from vo_mrcl.observations import Detector, Observations, check_calibration, collect
from vo_mrcl.records import CameraInfo, GroundTruth, Image, LedObservation, StaticTransform
from vo_mrcl.scenario import Scenario, load_scenario, parse_scenario

if TYPE_CHECKING:
    from vo_mrcl.figure_worker import FigureWorker
    from vo_mrcl.frontend import RowTimedDetector
    from vo_mrcl.outputs import OnlinePoseFiles, OutputSummary
    from vo_mrcl.report import Report
    from vo_mrcl.simulate import InstallationFaults
    from vo_mrcl.streaming import NodePoses

ProgressFn = Callable[..., None]


@dataclass
class JobSummary:
    """What a job did, for the one-line summary and warnings the CLI prints."""

    line: str
    warnings: list[str] = field(default_factory=list)
    rows: list[list[object]] = field(default_factory=list)


def resolve_scenario(log_path: Path, scenario_path: Path | None) -> Scenario:
    """The scenario given on the command line, else the log's embedded ``scenario.toml``."""
    if scenario_path is not None:
        return load_scenario(scenario_path)
    with LogReader(log_path) as log:
        text = log.scenario_text()
    if text is None:
        raise ScenarioError(f"{log_path}: has no embedded scenario.toml attachment; "
                            "pass --scenario FILE")
    return parse_scenario(text, source=f"{log_path}:scenario.toml")


def simulate(scenario_path: Path, out_path: Path, *, protocol: str | None, seed: int,
             detections_only: bool, duration_s: float | None, dropout_fraction: float | None,
             raw_images: bool, overwrite: bool, progress: ProgressFn | None,
             faults: InstallationFaults | None = None) -> JobSummary:
    from vo_mrcl.simulate import simulate as run

    scenario = load_scenario(scenario_path)
    summary = run(scenario, out_path, protocol=protocol, seed=seed,
                  detections_only=detections_only, duration_s=duration_s,
                  compress="" if raw_images else "png", dropout_fraction=dropout_fraction,
                  progress=progress, overwrite=overwrite, faults=faults)
    counts = ", ".join(f"{n} {topic}" for topic, n in sorted(summary.counts.items()))
    return JobSummary(f"wrote {out_path}: {summary.duration_s:.1f} s, {counts}",
                      list(scenario.warnings))


def log_summary(log_path: Path) -> JobSummary:
    with LogReader(log_path) as log:
        topics = log.topics()
        span = log.time_range_ns()
        has_scenario = log.scenario_text() is not None
        robots = log.robots()
    rows: list[list[object]] = [[t.topic, t.schema_name, t.message_count] for t in topics]
    duration = (span[1] - span[0]) / 1e9 if span else 0.0
    total = sum(t.message_count for t in topics)
    line = (f"{log_path}: {total} messages over {duration:.1f} s, robots "
            f"{', '.join(robots) or 'none'}, embedded scenario: "
            f"{'yes' if has_scenario else 'no'}")
    return JobSummary(line, rows=rows)


# --- front end ---------------------------------------------------------------------------------


def image_detector(scenario: Scenario, source: str | Path = "") -> Detector:
    """The LED front end as an observations-stage detector: (robot, image) -> observations.

    Errors name ``source`` (the log), the image topic and its stamp. Each robot's row time is
    measured from the stripes as the images come and used once significantly off (as in
    ``detect``). The front end is imported with the first image: logs of LED observations
    never need it."""

    @functools.cache
    def detector() -> RowTimedDetector:
        from vo_mrcl.frontend import RowTimedDetector

        return RowTimedDetector(scenario)

    def detect(robot: str, image: Image) -> list[LedObservation]:
        try:
            found = detector().detect(robot, image.grey())
        except FrontEndError as err:
            topic = f"/{robot}/camera/image_raw" + ("/compressed" if image.compressed else "")
            raise FrontEndError(f"{source}: {topic} at {image.stamp_ns} ns: {err}") from err
        except LogError as err:  # Image.grey() names the topic and time already
            raise LogError(f"{source}: {err}" if source else str(err)) from err
        return [d.to_observation(robot, image.stamp_ns, scenario.leds) for d in found]

    return detect


def detect(log_path: Path, out_path: Path, *, scenario_path: Path | None, overwrite: bool,
           progress: ProgressFn | None) -> JobSummary:
    from vo_mrcl.frontend import detect_log

    scenario = resolve_scenario(log_path, scenario_path)

    def step(done: int, total: int) -> None:
        if progress is not None and total:
            progress(done / total, done)

    s = detect_log(log_path, out_path, scenario, progress=step, overwrite=overwrite)
    per_frame = 1000.0 * s.detect_s / s.images if s.images else float("nan")
    line = (f"wrote {out_path}: {s.images} images, {s.detections} LEDs ({s.decoded} decoded), "
            f"{per_frame:.1f} ms/frame detection, {s.frames_per_s:.1f} frames/s log to log")
    warnings = list(scenario.warnings)
    if s.skipped_robots:
        warnings.append(f"{log_path}: images of robots {', '.join(s.skipped_robots)} are not in "
                        "the scenario; they were copied without detection")
    if s.inconsistent:
        warnings.append(f"{s.inconsistent} decoded LEDs have an image radius (eq. 3) that "
                        "disagrees with the map height: wrong IDs or reflections?")
    for robot, rt in s.row_time.items():
        if rt.replaces_nominal(scenario.frontend):
            warnings.append(f"{robot}: the stripes of {rt.leds_used} LEDs give a row time of "
                            f"{rt.row_time_s:.5e} s (+-{rt.sigma_s:.1e}), the scenario's is "
                            f"{rt.nominal_s:.5e} s ({100 * rt.relative_error:+.2f} %); the "
                            "measured one was used: set [camera] row_time to it")
    return JobSummary(line, warnings)


# --- estimation --------------------------------------------------------------------------------

METHODS = ("graph", "closed-form", "ekf")


def read_observations(log_path: Path, scenario: Scenario,
                      progress: ProgressFn | None = None) -> tuple[Observations, list[str]]:
    """One pass over the log; images are run through the front end where no LED topic exists."""
    with LogReader(log_path) as log:
        observations = collect(log, scenario, detector=image_detector(scenario, log_path),
                               progress=progress)
        warnings = [*scenario.warnings, *log.warnings, *observations.warnings]
    return observations, warnings


def estimate(observations: Observations, method: str,
             progress: ProgressFn | None = None) -> Estimates:
    """Run one batch method on the observations."""
    if method == "graph":
        from vo_mrcl.batch import smooth_graph

        return smooth_graph(observations, progress=progress)
    if method == "closed-form":
        from vo_mrcl.closed_form import solve_closed_form

        return solve_closed_form(observations)
    if method == "ekf":
        from vo_mrcl.ekf import solve_ekf

        return solve_ekf(observations)
    raise EstimationError(f"--method: unknown method {method!r}; use one of "
                          f"{', '.join(METHODS)}")


def estimate_timed(observations: Observations, method: str) -> Estimates:
    """:func:`estimate`, with its wall time in ``info['total_s']`` if the method gave none."""
    t0 = time.perf_counter()
    est = estimate(observations, method)
    est.info.setdefault("total_s", time.perf_counter() - t0)
    return est


@dataclass
class RunResult:
    """What smooth/online/demo produced: the output folder and its report."""

    output: OutputSummary
    estimates: list[Estimates]
    warnings: list[str]
    line: str


def _write(out_dir: Path, results: list[Estimates], observations: Observations,
           scenario: Scenario, log_path: Path, settings: Mapping[str, object], overwrite: bool,
           figures: bool, online: Estimates | None = None,
           figure_worker: FigureWorker | None = None) -> OutputSummary:
    from vo_mrcl.outputs import write_output_dir

    return write_output_dir(out_dir, results, truth=observations.ground_truth,
                            scenario=scenario, settings=settings, online=online,
                            inputs=[log_path], overwrite=overwrite, figures=figures,
                            figure_worker=figure_worker)


def _status_line(out_dir: Path, results: list[Estimates]) -> str:
    parts = []
    for est in results:
        localized = sum(1 for r in est.robots.values() if r.status != "unlocalized")
        bad = [name for name, r in est.robots.items() if r.status == "degraded"]
        poses = sum(len(r.trajectory) for r in est.robots.values())
        seconds = est.info.get("total_s")
        took = f" in {seconds:.2f} s" if isinstance(seconds, float) else ""
        worse = f" ({', '.join(bad)} degraded: see the report)" if bad else ""
        parts.append(f"{est.method}: {poses} poses, {localized}/{len(est.robots)} robots "
                     f"localized{worse}{took}")
    return f"wrote {out_dir}: " + "; ".join(parts)


def smooth(log_path: Path, out_dir: Path, *, methods: tuple[str, ...] = ("graph",),
           scenario_path: Path | None = None, overwrite: bool = False, figures: bool = True,
           progress: ProgressFn | None = None) -> RunResult:
    """Batch job: read, estimate with each method (the first is the primary), write DIR. The
    figures are drawn on the second core (:mod:`vo_mrcl.figure_worker`)."""
    from vo_mrcl.figure_worker import FigureWorker
    from vo_mrcl.outputs import check_output_dir

    check_output_dir(out_dir, [log_path], overwrite)
    worker = FigureWorker() if figures else None
    try:
        scenario = resolve_scenario(log_path, scenario_path)
        observations, warnings = read_observations(log_path, scenario, progress)
        results = [estimate_timed(observations, method) for method in methods]
        settings = {"command": "smooth", "log": str(log_path), "methods": list(methods),
                    "scenario": scenario.source}
        output = _write(out_dir, results, observations, scenario, log_path, settings,
                        overwrite, figures, figure_worker=worker)
    finally:
        if worker is not None:
            worker.close()
    return RunResult(output, results, warnings, _status_line(out_dir, results))


def report(dirs: list[Path], static: bool | None = None) -> Report:
    from vo_mrcl.outputs import report_from_output_dirs

    return report_from_output_dirs(dirs, static=static)


def online(log_path: Path, out_dir: Path, *, fixed_lag_s: float | None = None,
           max_latency_s: float | None = None, scenario_path: Path | None = None,
           overwrite: bool = False, figures: bool = True,
           progress: ProgressFn | None = None) -> RunResult:
    """Online job: the log's messages fed one at a time, in log order, to the streaming
    estimator (:mod:`vo_mrcl.streaming`); the smoothed estimate is the primary, the filtered
    one (what was known at each time) goes beside it. Their TUM files are written as the
    poses come (:class:`vo_mrcl.outputs.OnlinePoseFiles`); a failed run leaves nothing."""
    from vo_mrcl.outputs import OnlinePoseFiles, check_output_dir

    check_output_dir(out_dir, [log_path], overwrite)
    scenario = resolve_scenario(log_path, scenario_path)
    pose_files = OnlinePoseFiles(out_dir, scenario.names)
    try:
        return _online(log_path, out_dir, scenario, pose_files, fixed_lag_s, max_latency_s,
                       overwrite, figures, progress)
    except BaseException:
        pose_files.discard()
        raise


def _online(log_path: Path, out_dir: Path, scenario: Scenario, pose_files: OnlinePoseFiles,
            fixed_lag_s: float | None, max_latency_s: float | None, overwrite: bool,
            figures: bool, progress: ProgressFn | None) -> RunResult:
    """:func:`online` once its folder is started: stream, then write the rest of it."""
    from vo_mrcl.outputs import write_output_dir
    from vo_mrcl.streaming import DEFAULT_MAX_LATENCY_S

    latency = DEFAULT_MAX_LATENCY_S if max_latency_s is None else max_latency_s
    try:
        smoothed, filtered, truth, warnings = stream_log(log_path, scenario, fixed_lag_s,
                                                          latency, progress,
                                                          on_poses=pose_files.take)
    except RuntimeError as err:
        if "ndetermin" not in str(err):
            raise
        # Known open issue: iSAM2 can meet an ill-conditioned update on some multi-robot logs.
        raise EstimationError(
            f"{log_path}: online: the incremental system became indeterminate (GTSAM: "
            f"{str(err).strip().splitlines()[0]}); use `vo-mrcl smooth` for this log, or "
            "another --fixed-lag") from err
    info = smoothed.info
    settings = {"command": "online", "log": str(log_path), "fixed_lag_s": fixed_lag_s,
                "max_latency_s": latency, "scenario": scenario.source}
    output = write_output_dir(out_dir, [smoothed], truth=truth, scenario=scenario,
                              settings=settings, online=filtered, inputs=[log_path],
                              overwrite=overwrite, figures=figures, streamed=pose_files)
    line = _status_line(out_dir, [smoothed])
    if "latency_p50_s" in info:
        line += (f"; {info['updates']} updates, latency median "
                 f"{info['latency_p50_s'] * 1e3:.2f} ms, p99 {info['latency_p99_s'] * 1e3:.2f} ms")
    return RunResult(output, [smoothed, filtered], warnings, line)


def stream_log(log_path: Path, scenario: Scenario, fixed_lag_s: float | None,
               max_latency_s: float, progress: ProgressFn | None,
               on_poses: Callable[[list[NodePoses]], None] | None = None
               ) -> tuple[Estimates, Estimates, dict[str, Trajectory], list[str]]:
    """One pass over the log through the streaming estimator: (smoothed, filtered, ground
    truth, warnings). Only the estimator's window and the output poses are held; the poses
    of the nodes that leave the window also go to ``on_poses`` as they do."""
    from vo_mrcl.streaming import ClockCheck, OnlineRecorder, StreamingEstimator

    def take() -> None:
        done = recorder.take(estimator.take_outputs())
        if on_poses is not None and done:
            on_poses(done)

    with LogReader(log_path) as log:
        topics = _estimator_topics(log, scenario)
        estimator = StreamingEstimator(scenario, fixed_lag_s=fixed_lag_s,
                                       max_latency_s=max_latency_s,
                                       detector=image_detector(scenario, log_path))
        recorder = OnlineRecorder(estimator)
        truth = TruthRecorder()
        clock = ClockCheck("log_time")
        notes: list[str] = []  # calibrated extrinsics that differ from /tf_static
        span = log.time_range_ns()
        for count, (schema, channel, message) in enumerate(log.raw_messages(topics)):
            for record in log.decode(schema, channel, message):
                clock.add(channel.topic, record.stamp_ns, message.log_time)
                if isinstance(record, GroundTruth):
                    truth.add(record)
                elif isinstance(record, CameraInfo | StaticTransform):
                    note = check_calibration(record, scenario, log.path)
                    if note and note not in notes:
                        notes.append(note)
                else:
                    estimator.add(record)
            take()
            if progress is not None and span and count % 2000 == 0:
                progress(min(1.0, (message.log_time - span[0]) / max(1, span[1] - span[0])))
        estimator.finish()
        take()
        late = clock.warning(str(log_path))
        warnings = [*scenario.warnings, *log.warnings, *notes, *([late] if late else []),
                    *estimator.warnings(str(log_path))]
    smoothed, filtered = recorder.estimates()
    return smoothed, filtered, truth.trajectories(), warnings


def _estimator_topics(log: LogReader, scenario: Scenario) -> list[str]:
    """Each scenario robot's odometry, ground truth and LED topic (its images where it has
    no LED topic), as :func:`vo_mrcl.observations.collect` reads them."""
    present = {t.topic for t in log.topics()}
    topics = [TF_STATIC] if TF_STATIC in present else []
    for name in scenario.names:
        if f"/{name}/odom" not in present:
            raise LogError(f"{log.path}: required topic /{name}/odom is missing (robot "
                           f"{name!r} of {scenario.source}); record it or remove the robot "
                           "from the scenario")
        topics += [t for t in (f"/{name}/odom", f"/{name}/ground_truth",
                               f"/{name}/camera/camera_info") if t in present]
        if f"/{name}/led" in present:
            topics.append(f"/{name}/led")
        else:
            topics += [t for t in (f"/{name}/camera/image_raw",
                                   f"/{name}/camera/image_raw/compressed") if t in present]
    return topics


class TruthRecorder:
    """Ground truth as it streams by, in flat arrays (for the report's accuracy only)."""

    def __init__(self) -> None:
        self.stamps: dict[str, array[int]] = {}
        self.poses: dict[str, array[float]] = {}

    def add(self, gt: GroundTruth) -> None:
        self.stamps.setdefault(gt.robot, array("q")).append(gt.stamp_ns)
        self.poses.setdefault(gt.robot, array("d")).extend(gt.pose.tolist())

    def trajectories(self) -> dict[str, Trajectory]:
        out = {}
        for name, stamps in self.stamps.items():
            t = np.frombuffer(stamps, np.int64)
            P = np.frombuffer(self.poses[name], np.float64).reshape(-1, 3)
            if len(t) > 1 and not np.all(np.diff(t) > 0):  # else no copy: the log's order
                order = np.argsort(t, kind="stable")
                t, P = t[order], P[order]
                keep = np.concatenate([[True], np.diff(t) > 0])
                t, P = t[keep], P[keep]
            out[name] = Trajectory(name, t, P)
        return out


# Package data (pyproject's [tool.setuptools.package-data]), so every install can run the demo.
SAMPLE_LOG = Path(__file__).resolve().parent / "data" / "sample_paper_static.mcap"


def _is_demo_output(out_dir: Path) -> bool:
    import json

    try:
        settings = json.loads((out_dir / "settings.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    inner = settings.get("settings") if isinstance(settings, dict) else None
    return isinstance(inner, dict) and inner.get("command") == "demo"


def demo(out_dir: Path, *, overwrite: bool = False, figures: bool = True,
         progress: ProgressFn | None = None) -> RunResult:
    """The README's main job on the bundled sample: detect, every method, one report."""
    import tempfile

    from vo_mrcl.outputs import check_output_dir
    from vo_mrcl.streaming import run_streaming

    if not SAMPLE_LOG.is_file():
        raise ScenarioError(f"{SAMPLE_LOG}: the bundled sample log is missing; reinstall "
                            "vo-mrcl or, in a checkout, run datasets/regenerate.sh sample")
    overwrite = overwrite or _is_demo_output(out_dir)  # re-running the demo replaces its own
    check_output_dir(out_dir, [SAMPLE_LOG], overwrite)
    scenario = resolve_scenario(SAMPLE_LOG, None)
    with tempfile.TemporaryDirectory() as tmp:
        detected = Path(tmp) / "detected.mcap"
        job = detect(SAMPLE_LOG, detected, scenario_path=None, overwrite=False,
                     progress=progress)
        observations, warnings = read_observations(detected, scenario)
    warnings = [*job.warnings, *warnings]
    results = [estimate_timed(observations, method) for method in METHODS]
    t0 = time.perf_counter()
    smoothed, filtered = run_streaming(observations)
    smoothed.info.setdefault("total_s", time.perf_counter() - t0)
    results.append(smoothed)
    settings = {"command": "demo", "log": str(SAMPLE_LOG), "methods": [*METHODS, "online"],
                "scenario": scenario.source}
    output = _write(out_dir, results, observations, scenario, SAMPLE_LOG, settings,
                    overwrite, figures, online=filtered)
    detected_line = job.line.replace(f"wrote {detected}", f"detected {SAMPLE_LOG.name}")
    return RunResult(output, results, warnings,
                     f"{detected_line}\n{_status_line(out_dir, results)}")
