"""Accuracy reports of one or more methods against ground truth: numbers, JSON, table, figures.

:func:`build_report` scores :class:`~vo_mrcl.estimates.Estimates` with :mod:`vo_mrcl.metrics`;
:func:`report_to_json` is the machine form, :func:`report_table` (and
:func:`rest_points_table` for static logs) a plain rows/columns model that the CLI renders;
:func:`write_figures` draws the paper's Fig. 10 (error CDF and histogram), Fig. 11 (trajectories
over the floor plan) and the error over time. The library never prints. Figures use
matplotlib's Agg canvas directly (no pyplot state), so they are safe in any process.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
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
    spread_sample,
    stats_of_errors,
)
from vo_mrcl.scenario import Scenario

REPORT_VERSION = 1
STATIC_FRACTION = 0.8  # a log is "static" when this share of the scored estimates is at rest
FIGURES = ("error_cdf.png", "trajectories.png", "error_over_time.png")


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


# --- figures ---------------------------------------------------------------------------------

_METHOD_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
                   "#e377c2", "#17becf"]
_ROBOT_COLOURS = ["#1f4fd8", "#8e2fa0", "#e08a00", "#138a4a", "#c0392b", "#555555"]
_MARKERS = ["o", "s", "^", "D", "v", "P", "X", "*"]


def _figure(width_in: float, height_in: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


MAX_PLOTTED_POINTS = 4000  # per curve: more points than pixels only slow the drawing down


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, format="png")
    return path


def plot_error_distribution(report: Report, path: str | Path) -> Path:
    """The paper's Fig. 10: (a) CDF of the horizontal error, (b) its histogram; one curve per
    method, all robots pooled."""
    fig = _figure(10.0, 4.2)
    ax_cdf, ax_hist = fig.subplots(1, 2)
    pooled = [(m.label, np.concatenate([e.horizontal_m for e in m.errors.values()]) * 100.0
               if m.errors else np.zeros(0)) for m in report.methods]
    top = max((float(np.percentile(e, 99.5)) for _, e in pooled if len(e)), default=1.0)
    bins = np.linspace(0.0, max(top, 1e-3), 31)
    for k, (label, e) in enumerate(pooled):
        if not len(e):
            continue
        colour = _METHOD_COLOURS[k % len(_METHOD_COLOURS)]
        keep = spread_sample(len(e), MAX_PLOTTED_POINTS)
        xs = np.sort(e)[keep]
        ys = (keep + 1) / len(e)
        ax_cdf.step(np.r_[0.0, xs], np.r_[0.0, ys], where="post", color=colour,
                    label=f"{label} (p90 {np.percentile(e, 90):.2f} cm)")
        clipped = np.minimum(e, bins[-1])  # the last bin holds the rare larger errors
        ax_hist.hist(clipped, bins=bins, color=colour, alpha=0.45, label=label,
                     weights=np.full(len(e), 100.0 / len(e)))
        ax_hist.hist(clipped, bins=bins, color=colour, histtype="step", linewidth=1.2,
                     weights=np.full(len(e), 100.0 / len(e)))
    ax_cdf.axhline(0.9, color="0.6", linestyle=":", linewidth=1)
    ax_cdf.set(xlabel="horizontal error (cm)", ylabel="cumulative probability",
               title="(a) CDF of the positioning error", ylim=(0, 1.02), xlim=(0, None))
    ax_hist.set(xlabel="horizontal error (cm)", ylabel="share of estimates (%)",
                title="(b) histogram of the positioning error", xlim=(0, bins[-1]))
    for ax in (ax_cdf, ax_hist):
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="lower right" if ax is ax_cdf else "upper right")
    if not any(len(e) for _, e in pooled):
        ax_cdf.text(0.5, 0.5, "no ground truth", transform=ax_cdf.transAxes, ha="center")
    return _save(fig, Path(path))


def _ellipse_points(cov_xy: np.ndarray, scale: float, n: int = 48) -> np.ndarray:
    vals, vecs = np.linalg.eigh(0.5 * (cov_xy + cov_xy.T))
    vals = np.clip(vals, 0.0, None)
    a = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)])
    return (vecs @ (np.sqrt(vals)[:, None] * circle) * scale).T


def plot_trajectories(report: Report, path: str | Path, ellipse_interval_s: float = 5.0,
                      ellipse_sigma_scale: float = math.sqrt(CHI2_2DOF_95)) -> Path:
    """The paper's Fig. 11: per method, the floor plan with the LEDs, each robot's ground truth
    (line) and estimates (dots), and 95 % covariance ellipses every ``ellipse_interval_s``."""
    n = max(1, len(report.methods))
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    leds = list(report.scenario.leds.values()) if report.scenario is not None else []
    limits = _floor_limits(report, leds)
    static = report.protocol == "static"
    any_cov = False
    aspect = (limits[3] - limits[1]) / max(limits[2] - limits[0], 1e-6)
    panel_w = 6.4
    fig = _figure(panel_w * cols, rows * (panel_w * min(max(aspect, 0.3), 1.5) + 0.9) + 0.4)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, m in zip(axes, report.methods, strict=False):
        for led in leds:
            x, y, _ = led.position_world_m
            ax.add_patch(_circle((x, y), max(led.radius_m, 0.05)))
            ax.annotate(f"LED {led.id}", (x, y), xytext=(0, 9), textcoords="offset points",
                        fontsize=8, color="#8a6d00", ha="center", va="bottom", zorder=5)
        for k, name in enumerate(report.robots):
            colour = _ROBOT_COLOURS[k % len(_ROBOT_COLOURS)]
            tr = (m.truth or {}).get(name)
            if tr is not None and len(tr):
                # static runs: the moves between points are context, the estimates matter
                line = tr.poses[spread_sample(len(tr), MAX_PLOTTED_POINTS)]
                ax.plot(line[:, 0], line[:, 1], color="black",
                        linewidth=0.6 if static else 1.1, alpha=0.5 if static else 1.0,
                        label=f"{name} ground truth", zorder=4,
                        linestyle="-" if k % 2 == 0 else "--")
            result = m.estimates.robots.get(name) if m.estimates is not None else None
            if result is None or not len(result.trajectory):
                continue
            traj = result.trajectory
            dots = traj.poses[spread_sample(len(traj), MAX_PLOTTED_POINTS)]
            ax.plot(dots[:, 0], dots[:, 1], linestyle="none",
                    marker=_MARKERS[k % len(_MARKERS)], markersize=3.5 if static else 2.0,
                    color=colour, alpha=0.8 if static else 0.45, label=f"{name} estimate",
                    zorder=5 if static else 2)
            if traj.covariances is not None:
                any_cov = True
                # One line for all of a robot's ellipses (NaN between them): one artist each
                # made the figure several times slower to draw.
                rings = [np.vstack([traj.poses[i, :2] + _ellipse_points(
                    traj.covariances[i, :2, :2], ellipse_sigma_scale), [np.nan, np.nan]])
                    for i in _ellipse_indices(traj.stamps_ns, ellipse_interval_s)]
                if rings:
                    pts = np.concatenate(rings)
                    ax.plot(pts[:, 0], pts[:, 1], color=colour, linewidth=0.9, zorder=3)
        ax.set_xlim(limits[0], limits[2])
        ax.set_ylim(limits[1], limits[3])
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
        ax.set(xlabel="x (m)", ylabel="y (m)", title=m.label)
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes[len(report.methods):]:
        ax.set_visible(False)
    title = "Trajectories in world"
    if any_cov and ellipse_interval_s > 0:
        title += f"; ellipses: 95 % position covariance every {ellipse_interval_s:g} s"
    fig.suptitle(title, fontsize=10)
    return _save(fig, Path(path))


def _floor_limits(report: Report, leds: list[Any], margin_m: float = 0.5) -> list[float]:
    """(x_min, y_min, x_max, y_max) covering the LEDs, truths and estimates of all methods."""
    xy = [np.array([led.position_world_m[:2] for led in leds]).reshape(-1, 2)]
    for m in report.methods:
        xy += [t.poses[:, :2] for t in (m.truth or {}).values()]
        if m.estimates is not None:
            xy += [r.trajectory.poses[:, :2] for r in m.estimates.robots.values()]
    pts = np.concatenate(xy) if xy else np.zeros((0, 2))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        return [-1.0, -1.0, 1.0, 1.0]
    lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
    return [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]


def _circle(xy: tuple[float, float], radius: float) -> Any:
    from matplotlib.patches import Circle

    return Circle(xy, radius, facecolor="#ffd84d", edgecolor="#8a6d00", zorder=3)


def _ellipse_indices(stamps_ns: np.ndarray, interval_s: float) -> list[int]:
    if interval_s <= 0 or not len(stamps_ns):
        return []
    step = interval_s * 1e9
    out, last = [], None
    for i, t in enumerate(stamps_ns):
        if last is None or t - last >= step:
            out.append(i)
            last = t
    return out


def plot_error_over_time(report: Report, path: str | Path) -> Path:
    """Horizontal error over time, one panel per robot, one line per method; spans where the
    robot saw no LED (``RobotResult.no_led_intervals_ns``) are shaded."""
    names = report.robots or ["-"]
    fig = _figure(10.0, 2.6 * len(names) + 0.6)
    axes = np.atleast_1d(fig.subplots(len(names), 1, sharex=True)).ravel()
    t0 = report.t0_ns
    for ax, name in zip(axes, names, strict=True):
        shaded = False
        for m in report.methods:
            result = m.estimates.robots.get(name) if m.estimates is not None else None
            if result is None or shaded or not len(result.no_led_intervals_ns):
                continue
            spans = (result.no_led_intervals_ns - t0) / 1e9
            # One collection for all the spans, from the bottom to the top of the panel.
            ax.broken_barh(np.c_[spans[:, 0], spans[:, 1] - spans[:, 0]], (0, 1),
                           transform=ax.get_xaxis_transform(), color="0.85", linewidth=0,
                           label="no LED seen")
            shaded = True
        for k, m in enumerate(report.methods):
            err = m.errors.get(name)
            if err is None or not len(err.stamps_ns):
                continue
            t = (err.stamps_ns - t0) / 1e9
            e = err.horizontal_m * 100.0
            # break the line across gaps so missing estimates do not look interpolated
            gap = np.flatnonzero(np.diff(t) > 1.0) + 1
            colour = _METHOD_COLOURS[k % len(_METHOD_COLOURS)]
            for j, (ts, es) in enumerate(zip(np.split(t, gap), np.split(e, gap), strict=True)):
                ax.plot(ts, es, color=colour, linewidth=0.8, marker=".", markersize=3,
                        label=m.label if j == 0 else None)
        ax.set(ylabel="error (cm)", title=name)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("time since start (s)")
    return _save(fig, Path(path))


def write_figures(report: Report, out_dir: str | Path) -> list[Path]:
    """Write :data:`FIGURES` into ``out_dir`` (the CDF is skipped without ground truth)."""
    d = Path(out_dir)
    paths = []
    if report.has_truth:
        paths.append(plot_error_distribution(report, d / FIGURES[0]))
    paths.append(plot_trajectories(report, d / FIGURES[1]))
    if report.has_truth:
        paths.append(plot_error_over_time(report, d / FIGURES[2]))
    return paths
