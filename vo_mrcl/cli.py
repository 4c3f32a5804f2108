"""The ``vo-mrcl`` command line: a thin layer over :mod:`vo_mrcl.pipeline`.

Exit codes: 0 success, 2 user error (one line on stderr, no traceback unless ``--debug``),
1 internal error.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from vo_mrcl.errors import ScenarioError, VoMrclError
from vo_mrcl.report import TableModel

if TYPE_CHECKING:
    from vo_mrcl.estimates import Estimates
    from vo_mrcl.pipeline import RunResult
    from vo_mrcl.report import Report
    from vo_mrcl.scenario import Scenario

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Multi-robot cooperative localization from visible light and odometry.")
console = Console(stderr=True)
# Piped output gets a wide table rather than rich's 80-column default.
# Nothing printed on stdout is markup: paths and messages print as they are.
out = Console(width=None if sys.stdout.isatty() else 200, markup=False)
_state = {"debug": False, "quiet": False}


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks of errors.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")] = False,
) -> None:
    _state["debug"] = debug
    _state["quiet"] = quiet


# --- the one progress helper and the one results table -----------------------------------------


@contextmanager
def progress_bar(label: str, unit: str = "") -> Iterator[Callable[..., None]]:
    """Yield ``update(fraction, count=None)``; shows position, rate and ETA on stderr."""
    if _state["quiet"] or not console.is_terminal:
        yield lambda fraction, count=None: None
        return
    start = time.perf_counter()
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
               TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"),
               TimeRemainingColumn()]
    with Progress(*columns, console=console, transient=True) as bar:
        task = bar.add_task(label, total=1.0, rate="")

        def update(fraction: float, count: int | None = None) -> None:
            rate = ""
            if count is not None and unit:
                rate = f"{count / max(1e-9, time.perf_counter() - start):.1f} {unit}/s"
            bar.update(task, completed=min(1.0, max(0.0, fraction)), rate=rate)

        yield update


def print_table(model: TableModel) -> None:
    """The results table (every command's tables go through here)."""
    from vo_mrcl.report import rich_table

    out.print(rich_table(model))


def _run(job: Callable[[], None]) -> None:
    """Run a command body: user errors exit 2 with one line, bugs exit 1."""
    try:
        job()
    except VoMrclError as err:
        if _state["debug"]:
            traceback.print_exc()
        _say("error:", "red", str(err))
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        console.print("interrupted; no output was written")
        raise typer.Exit(130) from None
    except typer.Exit:
        raise
    except Exception as err:
        if _state["debug"]:
            traceback.print_exc()
        _say("internal error:", "red",
             f"{type(err).__name__}: {err} (a bug: rerun with --debug and report it)")
        raise typer.Exit(1) from None


def _say(label: str, style: str, text: str) -> None:
    """One line on stderr: a coloured label, then ``text`` as it is (never read as markup)."""
    console.print(Text.assemble((label, style), " ", text), highlight=False, soft_wrap=True)


def _warn(lines: Sequence[str]) -> None:
    for line in lines:
        _say("warning:", "yellow", line)


# --- commands ----------------------------------------------------------------------------------

LogArg = Annotated[Path, typer.Argument(help="MCAP log.")]
ScenarioOpt = Annotated[Path | None, typer.Option(
    "--scenario", "-s", help="Scenario TOML; overrides the log's embedded scenario.toml.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output.")]
OutLogOpt = Annotated[Path, typer.Option("--out", "-o", help="Output MCAP log.")]
OutDirOpt = Annotated[Path, typer.Option("--out", "-o", help="Output folder.")]


@app.command()
def simulate(
    scenario: Annotated[Path, typer.Argument(help="Scenario TOML (graphs/*.toml).")],
    out_path: OutLogOpt,
    protocol: Annotated[str | None, typer.Option(
        help="static (the paper's 35 points x 6 captures) or moving.")] = None,
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same log.")] = 0,
    detections_only: Annotated[bool, typer.Option(
        "--detections-only", help="Write /<robot>/led observations instead of images.")] = False,
    duration: Annotated[float | None, typer.Option(help="Moving protocol length, s.")] = None,
    dropout: Annotated[float | None, typer.Option(
        help="Fraction of time with no LED visible (0-1).")] = None,
    raw: Annotated[bool, typer.Option("--raw", help="Raw mono8 images, not PNG.")] = False,
    tilt_deg: Annotated[float, typer.Option(
        "--tilt-deg", help="Camera tilt from its mounting, degrees (random direction per "
        "robot).")] = 0.0,
    offset_error_m: Annotated[float, typer.Option(
        "--offset-error-m", help="Camera horizontal offset error, m (random direction per "
        "robot).")] = 0.0,
    map_error_m: Annotated[float, typer.Option(
        "--map-error-m", help="LED map error, m (1-sigma of each LED's x and y).")] = 0.0,
    force: ForceOpt = False,
) -> None:
    """Simulate the paper's experiment into a log.

    With --tilt-deg, --offset-error-m or --map-error-m the installation differs from the
    scenario: the log embeds the scenario with matching priors and keeps the true geometry in
    its true_scenario.toml attachment.

    Example: vo-mrcl simulate graphs/paper_two_robot.toml --out run.mcap --protocol moving
    """
    from vo_mrcl import pipeline
    from vo_mrcl.simulate import InstallationFaults

    def job() -> None:
        faults = InstallationFaults(tilt_deg, offset_error_m, map_error_m)
        with progress_bar("simulate") as update:
            summary = pipeline.simulate(scenario, out_path, protocol=protocol, seed=seed,
                                        detections_only=detections_only, duration_s=duration,
                                        dropout_fraction=dropout, raw_images=raw,
                                        overwrite=force, progress=update, faults=faults)
        _warn(summary.warnings)
        out.print(summary.line)

    _run(job)


@app.command()
def info(log: LogArg) -> None:
    """Summarize a log: topics, types, counts, time span, embedded scenario.

    Example: vo-mrcl info vo_mrcl/data/sample_paper_static.mcap
    """
    from vo_mrcl import pipeline

    def job() -> None:
        summary = pipeline.log_summary(log)
        print_table(TableModel(str(log), ["topic", "type", "messages"],
                               [[str(c) for c in row] for row in summary.rows],
                               [False, False, True]))
        out.print(summary.line)

    _run(job)


@app.command()
def detect(
    log: LogArg,
    out_path: OutLogOpt,
    scenario: ScenarioOpt = None,
    force: ForceOpt = False,
) -> None:
    """Find the LEDs in every image and write /<robot>/led observations; copy the rest.

    Example: vo-mrcl detect vo_mrcl/data/sample_paper_static.mcap --out detected.mcap
    """
    from vo_mrcl import pipeline

    def job() -> None:
        with progress_bar("detect", unit="msg") as update:
            summary = pipeline.detect(log, out_path, scenario_path=scenario, overwrite=force,
                                      progress=update)
        _warn(summary.warnings)
        out.print(summary.line)

    _run(job)


MethodOpt = Annotated[list[str] | None, typer.Option(
    "--method", "-m", help="graph (default), closed-form (the paper) or ekf; repeat for "
    "several, the first is the primary.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the report as JSON.")]
NoFigOpt = Annotated[bool, typer.Option("--no-figures", help="Skip the PNG figures.")]


def _show_report(report: Report, as_json: bool) -> None:
    from vo_mrcl.report import report_table, report_to_json, rest_points_table

    if as_json:
        out.print_json(json.dumps(report_to_json(report)))
        return
    print_table(report_table(report))
    rest = rest_points_table(report)
    if rest is not None:
        print_table(rest)


def _run_estimation(call: Callable[..., RunResult], as_json: bool) -> None:
    """smooth and online: run the job with a progress bar, then warnings, report, summary."""

    def job() -> None:
        with progress_bar("read") as update:
            result = call(update)
        _warn(result.warnings)
        _show_report(result.output.report, as_json)
        out.print(result.line)

    _run(job)


@app.command()
def smooth(
    log: LogArg,
    out_dir: OutDirOpt,
    method: MethodOpt = None,
    scenario: ScenarioOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    no_figures: NoFigOpt = False,
    write_map: Annotated[Path | None, typer.Option(
        "--write-map", help="Write the scenario corrected by the estimated LED positions and "
        "camera mountings, with their sigmas as the new priors, to this TOML file.")] = None,
) -> None:
    """Estimate every robot's trajectory over the whole log (batch) and report its accuracy.

    LED positions with [[leds]] position_sigma and camera mountings with [camera.extrinsic]
    sigma are estimated too (method graph) and reported, each marked observable or not.

    Example: vo-mrcl smooth run.mcap --out run_out --method graph --method closed-form
    """
    from vo_mrcl import pipeline

    def call(update: Callable[..., None]) -> RunResult:
        if write_map is not None and write_map.exists() and not force:
            raise ScenarioError(f"{write_map}: already exists; remove it or pass --force")
        result = pipeline.smooth(log, out_dir, methods=tuple(method or ["graph"]),
                                 scenario_path=scenario, overwrite=force,
                                 figures=not no_figures, progress=update)
        if write_map is None:
            return result
        line = _write_map(write_map, pipeline.resolve_scenario(log, scenario),
                          result.estimates)
        return dataclasses.replace(result, line=f"{result.line}; {line}")

    _run_estimation(call, as_json)


def _write_map(path: Path, scenario: Scenario, estimates: list[Estimates]) -> str:
    """Write the corrected scenario of the graph's installation report; the line to show."""
    from vo_mrcl.estimates import write_text_atomic
    from vo_mrcl.installation import scenario_from_report
    from vo_mrcl.scenario import scenario_toml

    report = next((e.info["installation"] for e in estimates if "installation" in e.info), None)
    if report is None:
        raise ScenarioError(f"{path}: nothing to write: no LED position_sigma or camera "
                            "extrinsic sigma in the scenario, or no graph method run; add "
                            "priors to the scenario or run --method graph")
    observed = sum(row["observable"] for row in report["leds"]) + sum(
        sum(row["observable"]) for row in report["cameras"])
    corrected = scenario_from_report(scenario, report)
    write_text_atomic(path, scenario_toml(corrected, f"{scenario.source} corrected by "
                                          "vo-mrcl smooth --write-map: estimates with their "
                                          "sigmas as the new priors"))
    return (f"wrote {path}: {len(report['leds'])} LEDs and {len(report['cameras'])} cameras "
            f"corrected, {observed} terms observable")


@app.command()
def online(
    log: LogArg,
    out_dir: OutDirOpt,
    fixed_lag: Annotated[float | None, typer.Option(
        "--fixed-lag", help="Smoothing window in seconds (default: the scenario's [online] "
        "fixed_lag_s, 60); 0 keeps the whole history.")
    ] = None,
    max_latency: Annotated[float | None, typer.Option(
        "--max-latency", help="Seconds a message may arrive behind newer ones and still be "
        "put in its place (default 0.5); later ones are dropped and counted.")
    ] = None,
    scenario: ScenarioOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    no_figures: NoFigOpt = False,
) -> None:
    """Estimate incrementally, one message at a time in log order, as a live system would
    (iSAM2 on a fixed-lag window; memory stays bounded on long logs).

    Example: vo-mrcl online run.mcap --out run_online --fixed-lag 30
    """
    from vo_mrcl import pipeline

    _run_estimation(lambda update: pipeline.online(
        log, out_dir, fixed_lag_s=fixed_lag, max_latency_s=max_latency, scenario_path=scenario,
        overwrite=force, figures=not no_figures, progress=update), as_json)


@app.command()
def demo(
    out_dir: OutDirOpt = Path("vo_mrcl_demo"),
    force: ForceOpt = False,
    no_figures: NoFigOpt = False,
) -> None:
    """The whole pipeline on the bundled sample log: detect, every method, the comparison.

    Example: vo-mrcl demo --out demo_out --force
    """
    from vo_mrcl import pipeline

    def job() -> None:
        with progress_bar("detect", unit="msg") as update:
            result = pipeline.demo(out_dir, overwrite=force, figures=not no_figures,
                                   progress=update)
        _warn(result.warnings)
        from vo_mrcl.report import report_table

        print_table(report_table(result.output.report))  # per-point table: `vo-mrcl report`
        out.print(result.line)
        out.print(f"figures and outputs in {out_dir}; per-point statistics: "
                  f"vo-mrcl report {out_dir}")

    _run(job)


@app.command()
def report(
    dirs: Annotated[list[Path], typer.Argument(help="Output folders of smooth/online/demo.")],
    as_json: JsonOpt = False,
) -> None:
    """Accuracy of one or more output folders, side by side.

    Example: vo-mrcl report run_out other_out --json
    """
    from vo_mrcl import pipeline

    def job() -> None:
        _show_report(pipeline.report(dirs), as_json)

    _run(job)


convert_app = typer.Typer(no_args_is_help=True,
                          help="Convert recordings made elsewhere into vo_mrcl logs.")
app.add_typer(convert_app, name="convert")


@convert_app.command("bag")
def convert_bag(
    inputs: Annotated[list[Path], typer.Argument(
        help="A rosbag2 folder, or one or more ROS 1 .bag files (merged).")],
    out_path: OutLogOpt,
    maps: Annotated[list[str] | None, typer.Option(
        "--map", metavar="/OLD=/NEW", help="Rename a topic (exact names; repeatable).")] = None,
    scenario: Annotated[Path | None, typer.Option(
        "--scenario", "-s", help="Scenario TOML to embed as scenario.toml.")] = None,
    force: ForceOpt = False,
) -> None:
    """Convert a ROS 1 bag or a rosbag2 folder (sqlite3 or mcap) into a vo_mrcl log.

    Example: vo-mrcl convert bag run.bag --out run.mcap --map /odom=/robot1/odom
    """
    from vo_mrcl.convert import bag

    def job() -> None:
        text = None
        if scenario is not None:
            from vo_mrcl.scenario import load_scenario

            text = load_scenario(scenario).text
        summary = bag.convert_bag(inputs, out_path, bag.parse_mappings(maps or []), text,
                                  overwrite=force)
        out.print(bag.format_summary(summary), highlight=False)
        out.print(f"wrote {out_path}", highlight=False)

    _run(job)


@convert_app.command("mrclam")
def convert_mrclam(
    out_path: OutLogOpt,
    data: Annotated[Path | None, typer.Option(
        help="MRCLAM dataset folder [default: ../shared/data/mrclam6 beside the repository]")
    ] = None,
    one_at_a_time: Annotated[bool, typer.Option(
        "--one-at-a-time", help="Keep at most one sighting per robot per 0.5 s (the closest).")
    ] = False,
    robots: Annotated[str, typer.Option(help="Robot numbers, e.g. 1,2,3.")] = "1,2,3,4,5",
    start: Annotated[float, typer.Option(help="Seconds after the common start.")] = 0.0,
    duration: Annotated[float | None, typer.Option(help="Seconds [default: all].")] = None,
    odom_rate: Annotated[float, typer.Option(
        "--odom-rate", help="Odometry grid rate in Hz; 0 = the raw sample times.")] = 50.0,
    relative_sigma: Annotated[str, typer.Option(
        "--relative-sigma", help="1-sigma x,y (m), yaw (rad) of the initial relative poses.")
    ] = "0.01,0.01,0.01",
    scenario_out: Annotated[Path | None, typer.Option(
        "--scenario-out", help="Also write the scenario TOML here (e.g. graphs/mrclam6.toml).")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs.")] = False,
) -> None:
    """Convert UTIAS MRCLAM Dataset 6 into a vo_mrcl log (and its scenario).

    Example: vo-mrcl convert mrclam --out slice.mcap --robots 1,2,3 --start 100 --duration 60
    """
    from vo_mrcl.convert import mrclam

    def job() -> None:
        options = mrclam.ConversionOptions(
            start_s=start, duration_s=duration, one_at_a_time=one_at_a_time,
            odom_rate_hz=odom_rate, relative_sigma=mrclam.parse_relative_sigma(relative_sigma))
        summary, _ = mrclam.convert_mrclam(data or mrclam.DEFAULT_DATA, out_path, robots,
                                           options, scenario_out, overwrite=force)
        out.print(mrclam.format_summary(summary), highlight=False)
        out.print(f"wrote {out_path}" + (f" and {scenario_out}" if scenario_out else ""),
                  highlight=False)

    _run(job)



# --- live over Zenoh ---------------------------------------------------------------------------

ConnectOpt = Annotated[list[str] | None, typer.Option(
    "--connect", metavar="ENDPOINT", help="Zenoh endpoint to connect to, e.g. "
    "tcp/10.0.0.5:7447 (repeatable).")]
ListenOpt = Annotated[list[str] | None, typer.Option(
    "--listen", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable); a "
    "non-loopback address lets the network in.")]
ZenohConfigOpt = Annotated[Path | None, typer.Option(
    "--zenoh-config", help="Zenoh configuration (JSON5): TLS, authentication, access control. "
    "--connect/--listen replace its endpoints.")]
DomainOpt = Annotated[int, typer.Option(
    "--domain-id", envvar="ROS_DOMAIN_ID", help="ROS 2 domain id of the keys.")]


def _endpoints(given: list[str] | None, default: tuple[str, ...], config: Path | None
               ) -> list[str]:
    """The endpoints given, else the loopback default (none when a config file rules)."""
    if given:
        return list(given)
    return [] if config is not None else list(default)


@contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM, so a long-running command can finish its outputs."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@app.command()
def play(
    log: LogArg,
    rate: Annotated[float, typer.Option(help="Speed, x real time.")] = 1.0,
    robots: Annotated[str | None, typer.Option(
        help="Robots to publish, e.g. robot1,robot2 [default: all].")] = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    wait: Annotated[float, typer.Option(
        help="Wait up to this many seconds for subscribers before starting.")] = 0.0,
    domain_id: DomainOpt = 0,
) -> None:
    """Publish a log's robot topics onto Zenoh in real time, as rmw_zenoh does.

    Connects to tcp/127.0.0.1:7447 (where `vo-mrcl live` listens) unless told otherwise.
    Example: vo-mrcl play run.mcap --rate 2 --robots robot1,robot2
    """
    from vo_mrcl.play import play_log
    from vo_mrcl.ros2_zenoh import DEFAULT_PLAY_CONNECT

    def job() -> None:
        with _stop_on_signals() as stop:
            stats = play_log(
                log, _endpoints(connect, DEFAULT_PLAY_CONNECT, zenoh_config), list(listen or []),
                zenoh_config, rate=rate, robots=robots.split(",") if robots else None,
                wait_s=wait, domain_id=domain_id, stop=stop, warn=_warn_one)
        out.print(f"published {stats.total} messages on {len(stats.published)} topics in "
                  f"{stats.duration_s:.1f} s (at worst {1000 * stats.max_lateness_s:.1f} ms "
                  "behind schedule)", highlight=False)

    _run(job)


def _warn_one(text: str) -> None:
    _say("warning:", "yellow", text)


@app.command()
def live(
    scenario: Annotated[Path, typer.Option("--scenario", "-s", help="Scenario TOML.")],
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    record: Annotated[Path | None, typer.Option(
        help="Write every message received and published to this MCAP.")] = None,
    duration: Annotated[float | None, typer.Option(
        help="Stop after this many seconds [default: at SIGINT/SIGTERM].")] = None,
    no_estimator: Annotated[bool, typer.Option(
        "--no-estimator", help="Check, record and report the inputs only.")] = False,
    images: Annotated[bool, typer.Option(
        "--images", help="Also subscribe to /<robot>/camera/image_raw[/compressed] and detect "
        "their LEDs in one worker process per robot.")] = False,
    foxglove_port: Annotated[int | None, typer.Option(
        "--foxglove-port", help="Serve a Foxglove live view (WebSocket, loopback) on this "
        "port: LEDs, robots, covariance ellipses, paths.")] = None,
    domain_id: DomainOpt = 0,
    force: ForceOpt = False,
) -> None:
    """Estimate live: subscribe to each robot's /<robot>/odom and /<robot>/led over Zenoh and
    publish /<robot>/estimate, /<robot>/path, /tf and /vo_mrcl/status.

    Listens on tcp/127.0.0.1:7447 unless told otherwise; stops at Ctrl-C with the recording
    complete. Example: vo-mrcl live --scenario graphs/paper.toml --record live.mcap
    """
    from vo_mrcl import live as live_mod
    from vo_mrcl.ros2_zenoh import DEFAULT_LIVE_LISTEN, open_node
    from vo_mrcl.scenario import load_scenario

    def job() -> None:
        scen = load_scenario(scenario)
        estimator = None if no_estimator else live_mod.make_estimator(scen)
        node = open_node("vo_mrcl_live", list(connect or []),
                         _endpoints(listen, DEFAULT_LIVE_LISTEN, zenoh_config), zenoh_config,
                         domain_id, _warn_one)
        view = frontend = None
        try:
            if images:
                from vo_mrcl.live_frontend import FrontEnd

                frontend = FrontEnd(scen)
                frontend.warm_up()
            if foxglove_port is not None:
                from vo_mrcl.live_view import open_view

                view = open_view(scen, foxglove_port)
                console.print(f"live: Foxglove view on ws://127.0.0.1:{view.port}",
                              highlight=False)
            with _stop_on_signals() as stop:
                console.print("live: listening; Ctrl-C stops", highlight=False)
                result = live_mod.run_live(scen, node, stop, record=record, overwrite=force,
                                           estimator=estimator, duration_s=duration,
                                           warn=_warn_one, view=view, frontend=frontend)
        finally:
            if frontend is not None:
                frontend.close()
            if view is not None:
                view.close()
            node.close()
        for line in live_mod.summary_lines(result):
            out.print(line, highlight=False)
        if record is not None:
            out.print(f"wrote {record}", highlight=False)

    _run(job)


def main() -> None:
    """Console-script entry point (typer exits with the command's code; usage errors exit 2).

    The process then ends without the interpreter's teardown when nothing else runs in it:
    freeing a batch job's graphs and arrays object by object takes a few tenths of a second,
    and every file it wrote is closed by then."""
    try:
        app()
        code: str | int | None = 0
    except SystemExit as done:
        code = done.code
    if threading.active_count() > 1 or not (code is None or isinstance(code, int)):
        sys.exit(code)  # threads to join, or a message to print: the usual exit
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(code or 0)


if __name__ == "__main__":
    main()
