"""Figures of a :class:`~vo_mrcl.report.Report`: the error CDF and histogram (the paper's
Fig. 10), the trajectories over the floor plan (Fig. 11; on static logs each stop's estimates
against its true point) and the error over time. Apart from the scoring in
:mod:`vo_mrcl.report`; matplotlib is imported only here, when a figure is drawn."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from vo_mrcl.estimates import Trajectory
from vo_mrcl.metrics import CHI2_2DOF_95, RestPoint, spread_sample
from vo_mrcl.report import Report

FIGURES = ("error_cdf.png", "trajectories.png", "error_over_time.png")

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
    (line; on static logs its stops, each joined to the mean of its estimates there) and
    estimates (dots), and 95 % covariance ellipses every ``ellipse_interval_s``."""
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
            result = m.estimates.robots.get(name) if m.estimates is not None else None
            traj = result.trajectory if result is not None else None
            stops = m.rest_points.get(name, []) if static else []
            if stops and traj is not None:
                _draw_stops(ax, stops, traj, colour, name)
                traj = at_stops(stops, traj)
            elif tr is not None and len(tr):
                line = tr.poses[spread_sample(len(tr), MAX_PLOTTED_POINTS)]
                ax.plot(line[:, 0], line[:, 1], color="black", linewidth=1.1,
                        label=f"{name} ground truth", zorder=4,
                        linestyle="-" if k % 2 == 0 else "--")
            if traj is None or not len(traj):
                continue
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


def _during(p: RestPoint, traj: Trajectory) -> np.ndarray:
    """Which estimates of ``traj`` (N,) were made during the visits of stop ``p`` (finite
    ones)."""
    inside = np.zeros(len(traj), bool)
    for a, b in p.intervals_ns:
        inside |= (traj.stamps_ns >= a) & (traj.stamps_ns <= b)
    return inside & np.all(np.isfinite(traj.poses[:, :2]), axis=1)


def at_stops(stops: list[RestPoint], traj: Trajectory) -> Trajectory:
    """The estimates of ``traj`` made during the ``stops`` (a static log's moves between them
    would only blur the figure)."""
    keep = np.zeros(len(traj), bool)
    for p in stops:
        keep |= _during(p, traj)
    cov = traj.covariances[keep] if traj.covariances is not None else None
    return Trajectory(traj.robot, traj.stamps_ns[keep], traj.poses[keep], cov, traj.z_m)


def stop_means(stops: list[RestPoint], traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """The true points (K, 2) of the ``stops`` with estimates in ``traj``, and the mean
    (K, 2) of the estimates made during each one's visits."""
    true_xy, mean_xy = [], []
    for p in stops:
        inside = _during(p, traj)
        if inside.any():
            true_xy.append(p.position_m[:2])
            mean_xy.append(traj.poses[inside, :2].mean(axis=0))
    return np.reshape(true_xy, (-1, 2)), np.reshape(mean_xy, (-1, 2))


def _draw_stops(ax: Any, stops: list[RestPoint], traj: Trajectory, colour: str,
                name: str) -> None:
    """Static protocol: each stop's true point (a black cross) joined to the mean of the
    estimates made there, instead of the path between the stops."""
    t, e = stop_means(stops, traj)
    if not len(t):
        return
    ax.plot(t[:, 0], t[:, 1], linestyle="none", marker="+", markersize=7, color="black",
            label=f"{name} true stops", zorder=6)
    links = np.stack([t, e, np.full_like(t, np.nan)], axis=1).reshape(-1, 2)
    ax.plot(links[:, 0], links[:, 1], color=colour, linewidth=1.0, zorder=6)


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
    """The first estimate, then each first one at least ``interval_s`` after the last taken
    (stamps in increasing order): one search per ellipse, not a step per estimate."""
    if interval_s <= 0 or not len(stamps_ns):
        return []
    t = np.asarray(stamps_ns, dtype=np.int64)
    step = math.ceil(interval_s * 1e9)  # the stamps differ by whole nanoseconds
    out = [0]
    while True:
        i = int(np.searchsorted(t, t[out[-1]] + step, side="left"))
        if i >= len(t):
            return out
        out.append(i)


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


def write_figures(report: Report, out_dir: str | Path, names: tuple[str, ...] = FIGURES
                  ) -> list[Path]:
    """Write those of :data:`FIGURES` in ``names`` into ``out_dir``, in that order (the CDF and
    the error over time are skipped without ground truth)."""
    d = Path(out_dir)
    draw = {FIGURES[0]: plot_error_distribution, FIGURES[1]: plot_trajectories,
            FIGURES[2]: plot_error_over_time}
    needs_truth = {FIGURES[0], FIGURES[2]}
    return [draw[name](report, d / name) for name in FIGURES
            if name in names and (report.has_truth or name not in needs_truth)]
