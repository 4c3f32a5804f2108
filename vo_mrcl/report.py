"""Accuracy reports of one or more methods against ground truth: numbers, JSON and tables.

:func:`build_report` scores :class:`~vo_mrcl.estimates.Estimates` with :mod:`vo_mrcl.metrics`;
:func:`report_to_json` is the machine form, :func:`report_table` (and
:func:`rest_points_table` for static logs) a plain rows/columns model that the CLI renders. The
figures of a report are drawn by :mod:`vo_mrcl.plots`. The library never prints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vo_mrcl.estimates import ESTIMATED_INFO_KEYS, Estimates, Trajectory
from vo_mrcl.metrics import (
    CHI2_2DOF_95,
    Errors,
    ErrorStats,
    RestPoint,
    coverage_fraction,
    fraction_at_rest,
    pose_errors,
    position_nees,
    rest_points,
    stats_of_errors,
)
from vo_mrcl.scenario import Scenario

REPORT_VERSION = 1
STATIC_FRACTION = 0.8  # a log is "static" when this share of the scored estimates is at rest


@dataclass
class RobotReport:
    """One robot's scores under one method."""

    robot: str
    status: str
    reason: str
    stats: ErrorStats
    observation_times: int
    unsolved_times: int
    rejected_observations: int
    estimates: int
    has_truth: bool
    nees_mean: float = float("nan")
    nees_within_95: float = float("nan")
    nees_n: int = 0
    degraded_intervals_ns: list[list[int]] = field(default_factory=list)


@dataclass
class MethodReport:
    """Scores of one method (one :class:`Estimates`); ``label`` names it in tables."""

    label: str
    method: str
    robots: dict[str, RobotReport]
    overall: ErrorStats
    info: dict[str, Any]
    rest_points: dict[str, list[RestPoint]] = field(default_factory=dict)
    # Kept for the figures, not serialized:
    estimates: Estimates | None = None
    errors: dict[str, Errors] = field(default_factory=dict)
    truth: Mapping[str, Trajectory] | None = None

    @property
    def rejected_observations(self) -> int:
        return sum(r.rejected_observations for r in self.robots.values())


@dataclass
class Report:
    """Several methods side by side on the same robots."""

    methods: list[MethodReport]
    robots: list[str]
    protocol: str  # 'static' | 'moving' | '' when there is no ground truth
    scenario: Scenario | None = None
    t0_ns: int = 0  # time origin of the figures

    @property
    def has_truth(self) -> bool:
        return any(r.has_truth for m in self.methods for r in m.robots.values())


# --- building --------------------------------------------------------------------------------


def _mostly_at_rest(method: MethodReport) -> bool:
    truth = method.truth or {}
    weighted = [fraction_at_rest(err, truth[name]) * len(err.stamps_ns)
                for name, err in method.errors.items() if len(err.stamps_ns)]
    total = sum(len(err.stamps_ns) for err in method.errors.values())
    return total > 0 and sum(weighted) / total >= STATIC_FRACTION


def build_report(
    estimates: Estimates | Sequence[Estimates],
    truth: Mapping[str, Trajectory] | Sequence[Mapping[str, Trajectory] | None] | None,
    scenario: Scenario | None = None,
    *,
    labels: Sequence[str] | None = None,
    static: bool | None = None,
) -> Report:
    """Score each method against ground truth ``{robot: Trajectory}`` in ``world``.

    ``truth`` is one mapping for all methods, or one per method (methods from different logs);
    None or a missing robot leaves only counts and coverage. ``static``: compute the per-point
    statistics of the static protocol (None: when most estimates are made at rest).
    """
    items = [estimates] if isinstance(estimates, Estimates) else list(estimates)
    if isinstance(truth, Sequence):
        truths = list(truth)
        if len(truths) != len(items):
            raise ValueError(f"{len(truths)} ground truths for {len(items)} methods")
    else:
        truths = [truth] * len(items)
    names = list(labels) if labels is not None else _unique_labels([e.method for e in items])
    if len(names) != len(items):
        raise ValueError(f"{len(names)} labels for {len(items)} methods")

    robots: list[str] = [r.name for r in scenario.robots] if scenario is not None else []
    for est in items:
        robots += [name for name in est.robots if name not in robots]

    methods = [_score_method(label, est, tr or {}) for label, est, tr in
               zip(names, items, truths, strict=True)]

    protocol = ""
    if any(m.errors for m in methods):
        if static is None:
            # Static protocol: some method (the one estimating at capture times, e.g. the
            # closed form) has nearly all its estimates at rest; a graph that also has nodes
            # while driving between points must not hide that.
            static = any(_mostly_at_rest(m) for m in methods if m.errors)
        protocol = "static" if static else "moving"
        if static:
            for m in methods:
                tr = m.truth or {}
                assert m.estimates is not None
                m.rest_points = {
                    name: rest_points(m.estimates.robots[name].trajectory, tr[name])
                    for name in m.errors}

    t0 = _time_origin(methods)
    return Report(methods, robots, protocol, scenario, t0)


def _unique_labels(methods: list[str]) -> list[str]:
    out: list[str] = []
    for name in methods:
        label, k = name or "estimate", 2
        while label in out:
            label, k = f"{name}#{k}", k + 1
        out.append(label)
    return out


def _score_method(label: str, est: Estimates, truth: Mapping[str, Trajectory]) -> MethodReport:
    robots: dict[str, RobotReport] = {}
    errors: dict[str, Errors] = {}
    for name, result in est.robots.items():
        cov = coverage_fraction(result.observation_times, result.unsolved_times)
        tr = truth.get(name)
        rep = RobotReport(name, result.status, result.reason, stats_of_errors([], cov),
                          result.observation_times, result.unsolved_times,
                          result.rejected_observations, len(result.trajectory), tr is not None,
                          degraded_intervals_ns=np.asarray(result.degraded_intervals_ns)
                          .reshape(-1, 2).tolist())
        if tr is not None:
            err = pose_errors(result.trajectory, tr)
            errors[name] = err
            rep.stats = stats_of_errors(err, cov)
            nees = position_nees(result.trajectory, tr)
            rep.nees_mean, rep.nees_within_95, rep.nees_n = (
                nees.mean, nees.fraction_within_95, len(nees.values))
        robots[name] = rep
    obs = sum(r.observation_times for r in est.robots.values())
    unsolved = sum(r.unsolved_times for r in est.robots.values())
    overall = stats_of_errors(list(errors.values()), coverage_fraction(obs, unsolved))
    return MethodReport(label, est.method, robots, overall, dict(est.info), estimates=est,
                        errors=errors, truth=truth)


def _time_origin(methods: list[MethodReport]) -> int:
    starts: list[int] = []
    for m in methods:
        if m.estimates is not None:
            starts += [int(r.trajectory.stamps_ns[0]) for r in m.estimates.robots.values()
                       if len(r.trajectory)]
        starts += [int(t.stamps_ns[0]) for t in (m.truth or {}).values() if len(t)]
    return min(starts) if starts else 0


# --- JSON ------------------------------------------------------------------------------------


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def report_to_json(report: Report) -> dict[str, Any]:
    """The report as JSON-ready data: SI units (m, rad), NaN as null."""
    methods = []
    for m in report.methods:
        robots = {}
        for name, r in m.robots.items():
            robots[name] = {
                "status": r.status, "reason": r.reason, "has_truth": r.has_truth,
                "estimates": r.estimates, "observation_times": r.observation_times,
                "unsolved_times": r.unsolved_times,
                "rejected_observations": r.rejected_observations,
                "degraded_intervals_ns": r.degraded_intervals_ns,
                "stats": r.stats.to_dict(),
                "nees": {"mean": _finite(r.nees_mean), "within_95": _finite(r.nees_within_95),
                         "n": r.nees_n},
            }
        entry: dict[str, Any] = {
            "label": m.label, "method": m.method, "overall": m.overall.to_dict(),
            "rejected_observations": m.rejected_observations, "robots": robots,
        }
        for key in ESTIMATED_INFO_KEYS:
            if key in m.info:
                entry[key] = m.info[key]
        if m.rest_points:
            entry["rest_points"] = {
                name: [{"index": p.index, "position_m": [float(v) for v in p.position_m],
                        "visits": len(p.intervals_ns),
                        "intervals_ns": p.intervals_ns.tolist(), "stats": p.stats.to_dict()}
                       for p in points]
                for name, points in m.rest_points.items()}
        methods.append(entry)
    return {
        "version": REPORT_VERSION,
        "protocol": report.protocol,
        "robots": report.robots,
        "units": "metres and radians; ci95 = Student-t 95 % confidence interval of the mean "
                 "horizontal error; coverage = estimated / observation times; NEES = horizontal "
                 f"position NEES (2 dof, 95 % bound {CHI2_2DOF_95:.3f})",
        "methods": methods,
    }


# --- table -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TableModel:
    """A plain table: ``columns`` headers, ``rows`` of strings; ``numeric[i]`` says column i is
    right-aligned; ``section_ends`` are row indices after which a rule is drawn."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    numeric: list[bool]
    section_ends: list[int] = field(default_factory=list)


def _cm(value: float) -> str:
    return f"{100 * value:.2f}" if math.isfinite(value) else "-"


def _pct(value: float) -> str:
    return f"{100 * value:.1f}" if math.isfinite(value) else "-"


REPORT_COLUMNS = ["method", "robot", "n", "mean cm", "median cm", "RMSE cm", "p90 cm", "p95 cm",
                  "max cm", "95% CI of mean cm", "yaw RMSE deg", "coverage %", "rejected",
                  "status"]


def _stats_cells(s: ErrorStats) -> list[str]:
    ci = (f"[{_cm(s.ci95_low_m)}, {_cm(s.ci95_high_m)}]"
          if math.isfinite(s.ci95_low_m) else "-")
    yaw = f"{math.degrees(s.yaw_rmse_rad):.2f}" if math.isfinite(s.yaw_rmse_rad) else "-"
    return [str(s.n), _cm(s.mean_m), _cm(s.median_m), _cm(s.rmse_m), _cm(s.p90_m),
            _cm(s.p95_m), _cm(s.max_m), ci, yaw, _pct(s.coverage)]


def report_table(report: Report) -> TableModel:
    """Per robot and overall, one block of rows per method (errors in cm, yaw in degrees)."""
    rows: list[list[str]] = []
    ends: list[int] = []
    for m in report.methods:
        for name in report.robots:
            r = m.robots.get(name)
            if r is None:
                continue
            status = r.status if not r.reason else f"{r.status}: {r.reason}"
            rows.append([m.label, name, *_stats_cells(r.stats), str(r.rejected_observations),
                         status])
        if len(m.robots) > 1:
            rows.append([m.label, "all", *_stats_cells(m.overall),
                         str(m.rejected_observations), ""])
        ends.append(len(rows) - 1)
    numeric = [c not in ("method", "robot", "status", "95% CI of mean cm")
               for c in REPORT_COLUMNS]
    title = "Horizontal error against ground truth" if report.has_truth else (
        "Estimates (no ground truth in the log)")
    if report.protocol:
        title += f" ({report.protocol} protocol)"
    return TableModel(title, list(REPORT_COLUMNS), rows, numeric, ends)


def rest_points_table(report: Report) -> TableModel | None:
    """Static protocol: one row per rest point and method (None for moving logs)."""
    if report.protocol != "static":
        return None
    columns = ["method", "robot", "point", "x m", "y m", "visits", "n", "mean cm", "max cm",
               "std cm"]
    rows: list[list[str]] = []
    ends: list[int] = []
    for m in report.methods:
        for name in report.robots:
            for p in m.rest_points.get(name, []):
                s = p.stats
                rows.append([m.label, name, str(p.index + 1), f"{p.position_m[0]:.3f}",
                             f"{p.position_m[1]:.3f}", str(len(p.intervals_ns)), str(s.n),
                             _cm(s.mean_m), _cm(s.max_m), _cm(s.std_m)])
        if rows and (not ends or ends[-1] != len(rows) - 1):
            ends.append(len(rows) - 1)
    numeric = [c not in ("method", "robot") for c in columns]
    return TableModel("Static protocol: error per rest point", columns, rows, numeric, ends)


def rich_table(model: TableModel) -> Any:
    """A ``rich.table.Table`` of a :class:`TableModel` (built, not printed: the CLI prints it)."""
    from rich.table import Table

    table = Table(title=model.title)
    for name, numeric in zip(model.columns, model.numeric, strict=True):
        table.add_column(name, justify="right" if numeric else "left")
    ends = set(model.section_ends)
    for i, row in enumerate(model.rows):
        table.add_row(*row, end_section=i in ends and i != len(model.rows) - 1)
    return table
