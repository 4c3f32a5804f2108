"""The pipeline: composes the stages into the jobs the CLI offers.

scenario + log reader -> (front end) -> observations -> closed-form seed -> graph
-> batch | online -> estimates -> metrics -> report -> output folder.

Every function here takes paths and settings and returns a result object; none prints.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from vo_mrcl.errors import ScenarioError
from vo_mrcl.logio import LogReader
from vo_mrcl.scenario import Scenario, load_scenario, parse_scenario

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
             raw_images: bool, overwrite: bool, progress: ProgressFn | None) -> JobSummary:
    from vo_mrcl.simulate import simulate as run

    scenario = load_scenario(scenario_path)
    summary = run(scenario, out_path, protocol=protocol, seed=seed,
                  detections_only=detections_only, duration_s=duration_s,
                  compress="" if raw_images else "png", dropout_fraction=dropout_fraction,
                  progress=progress, overwrite=overwrite)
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
