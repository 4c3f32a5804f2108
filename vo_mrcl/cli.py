"""The ``vo-mrcl`` command line: a thin layer over :mod:`vo_mrcl.pipeline`.

Exit codes: 0 success, 2 user error (one line on stderr, no traceback unless ``--debug``),
1 internal error.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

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
from rich.table import Table

from vo_mrcl.errors import VoMrclError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Multi-robot cooperative localization from visible light and odometry.")
console = Console(stderr=True)
out = Console()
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


def print_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """The results table: first column left-aligned, numbers right-aligned."""
    table = Table(title=title, title_justify="left")
    for i, name in enumerate(columns):
        table.add_column(name, justify="left" if i == 0 else "right")
    for row in rows:
        table.add_row(*[_cell(value) for value in row])
    out.print(table)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) < 1000 else f"{value:.0f}"
    return "" if value is None else str(value)


def _run(job: Callable[[], None]) -> None:
    """Run a command body: user errors exit 2 with one line, bugs exit 1."""
    try:
        job()
    except VoMrclError as err:
        if _state["debug"]:
            traceback.print_exc()
        console.print(f"[red]error:[/red] {err}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        console.print("interrupted; no output was written")
        raise typer.Exit(130) from None
    except typer.Exit:
        raise
    except Exception as err:
        if _state["debug"]:
            traceback.print_exc()
        console.print(f"[red]internal error:[/red] {type(err).__name__}: {err} "
                      "(a bug: rerun with --debug and report it)", highlight=False,
                      soft_wrap=True)
        raise typer.Exit(1) from None


def _warn(lines: Sequence[str]) -> None:
    for line in lines:
        console.print(f"[yellow]warning:[/yellow] {line}", highlight=False, soft_wrap=True)


# --- commands ----------------------------------------------------------------------------------

LogArg = Annotated[Path, typer.Argument(help="MCAP log.")]
ScenarioOpt = Annotated[Path | None, typer.Option(
    "--scenario", "-s", help="Scenario TOML; overrides the log's embedded scenario.toml.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output.")]


@app.command()
def simulate(
    scenario: Annotated[Path, typer.Argument(help="Scenario TOML (graphs/*.toml).")],
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Output MCAP log.")],
    protocol: Annotated[str | None, typer.Option(
        help="static (the paper's 35 points x 6 captures) or moving.")] = None,
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same log.")] = 0,
    detections_only: Annotated[bool, typer.Option(
        "--detections-only", help="Write /<robot>/led observations instead of images.")] = False,
    duration: Annotated[float | None, typer.Option(help="Moving protocol length, s.")] = None,
    dropout: Annotated[float | None, typer.Option(
        help="Fraction of time with no LED visible (0-1).")] = None,
    raw: Annotated[bool, typer.Option("--raw", help="Raw mono8 images, not PNG.")] = False,
    force: ForceOpt = False,
) -> None:
    """Simulate the paper's experiment into a log.

    Example: vo-mrcl simulate graphs/paper_two_robot.toml --out run.mcap --protocol moving
    """
    from vo_mrcl import pipeline

    def job() -> None:
        with progress_bar("simulate") as update:
            summary = pipeline.simulate(scenario, out_path, protocol=protocol, seed=seed,
                                        detections_only=detections_only, duration_s=duration,
                                        dropout_fraction=dropout, raw_images=raw,
                                        overwrite=force, progress=update)
        _warn(summary.warnings)
        out.print(summary.line)

    _run(job)


@app.command()
def info(log: LogArg) -> None:
    """Summarize a log: topics, types, counts, time span, embedded scenario.

    Example: vo-mrcl info datasets/sample_paper.mcap
    """
    from vo_mrcl import pipeline

    def job() -> None:
        summary = pipeline.log_summary(log)
        print_table(f"{log}", ["topic", "type", "messages"], summary.rows)
        out.print(summary.line)

    _run(job)


def main() -> None:
    """Console-script entry point (typer exits with the command's code; usage errors exit 2)."""
    app()


if __name__ == "__main__":
    main()
