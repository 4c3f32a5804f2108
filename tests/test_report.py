"""Reports: numbers per robot/overall/method, JSON, table model, figures (non-trivial PNGs)."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import synth_estimates as synth

from vo_mrcl import plots
from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
from vo_mrcl.metrics import error_stats, pose_errors, rest_intervals
from vo_mrcl.plots import (
    plot_error_distribution,
    plot_error_over_time,
    plot_trajectories,
    stop_means,
    write_figures,
)
from vo_mrcl.report import (
    REPORT_COLUMNS,
    build_report,
    report_table,
    report_to_json,
    rest_points_table,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def moving() -> tuple[dict[str, Trajectory], Estimates, Estimates]:
    truth = synth.moving_truth(40.0)
    a = synth.noisy_estimates(truth, "graph-batch", 0.03, seed=1, gap_s=(15.0, 20.0))
    b = synth.noisy_estimates(truth, "closed-form", 0.05, seed=2, gap_s=(15.0, 20.0),
                              bias_m=0.02)
    return truth, a, b


def test_numbers_match_metrics(moving: tuple) -> None:
    truth, a, b = moving
    report = build_report([a, b], truth, synth.scenario())
    assert [m.label for m in report.methods] == ["graph-batch", "closed-form"]
    assert report.robots == ["robot1", "robot2"]
    assert report.protocol == "moving"
    for m, est in zip(report.methods, (a, b), strict=True):
        pooled = []
        for name, result in est.robots.items():
            err = pose_errors(result.trajectory, truth[name])
            pooled.append(err.horizontal_m)
            r = m.robots[name]
            assert r.stats.rmse_m == pytest.approx(float(np.sqrt(np.mean(err.horizontal_m**2))))
            assert r.stats.n == len(result.trajectory)
            # 5 s without estimates out of 40 s
            assert r.stats.coverage == pytest.approx(35 / 40, abs=0.01)
            assert r.rejected_observations == 3
            assert r.nees_n == len(result.trajectory)
        ref = error_stats(np.concatenate(pooled))
        assert m.overall.mean_m == pytest.approx(ref.mean_m)
        assert m.overall.ci95_low_m == pytest.approx(ref.ci95_low_m)
        assert m.rejected_observations == 6
    # the biased, noisier method is worse
    assert report.methods[1].overall.mean_m > report.methods[0].overall.mean_m + 0.01


def test_table_model(moving: tuple) -> None:
    truth, a, b = moving
    report = build_report([a, b], truth, synth.scenario())
    table = report_table(report)
    assert table.columns == REPORT_COLUMNS
    assert len(table.numeric) == len(table.columns)
    assert [row[:2] for row in table.rows] == [
        ["graph-batch", "robot1"], ["graph-batch", "robot2"], ["graph-batch", "all"],
        ["closed-form", "robot1"], ["closed-form", "robot2"], ["closed-form", "all"]]
    assert table.section_ends == [2, 5]
    assert all(len(row) == len(table.columns) for row in table.rows)
    s = report.methods[0].robots["robot1"].stats
    row = table.rows[0]
    assert row[REPORT_COLUMNS.index("mean cm")] == f"{100 * s.mean_m:.2f}"
    assert row[REPORT_COLUMNS.index("95% CI of mean cm")] == (
        f"[{100 * s.ci95_low_m:.2f}, {100 * s.ci95_high_m:.2f}]")
    assert row[REPORT_COLUMNS.index("yaw RMSE deg")] == f"{math.degrees(s.yaw_rmse_rad):.2f}"
    assert row[REPORT_COLUMNS.index("coverage %")] == f"{100 * s.coverage:.1f}"
    assert "moving" in table.title
    assert rest_points_table(report) is None


def test_json_is_strict_and_si(moving: tuple) -> None:
    truth, a, _ = moving
    data = report_to_json(build_report(a, truth, synth.scenario()))
    text = json.dumps(data, allow_nan=False)  # NaN would raise
    back = json.loads(text)
    m = back["methods"][0]
    assert m["method"] == "graph-batch"
    assert 0.02 < m["overall"]["mean_m"] < 0.06  # metres, not cm
    assert m["robots"]["robot1"]["rejected_observations"] == 3
    assert m["robots"]["robot1"]["nees"]["mean"] == pytest.approx(2.0, abs=0.4)
    assert back["protocol"] == "moving"


def test_unlocalized_robot_and_no_truth() -> None:
    truth = synth.moving_truth(20.0)
    est = synth.noisy_estimates(truth, "graph-batch", 0.03, seed=3, gap_s=None)
    est.robots["robot2"] = RobotResult(Trajectory.empty("robot2"), status="unlocalized",
                                       reason="no LED seen", observation_times=0)
    report = build_report(est, {"robot1": truth["robot1"]}, synth.scenario())
    rows = {row[1]: row for row in report_table(report).rows}
    assert rows["robot2"][2] == "0" and rows["robot2"][3] == "-"
    assert rows["robot2"][-1] == "unlocalized: no LED seen"
    assert not report.methods[0].robots["robot2"].has_truth
    json.dumps(report_to_json(report), allow_nan=False)

    blind = build_report(est, None, synth.scenario())
    assert blind.protocol == "" and not blind.has_truth
    assert "no ground truth" in report_table(blind).title


def test_static_protocol_gets_rest_points() -> None:
    points = np.array([[0.5, 1.0], [1.5, 1.2], [2.0, 0.5]])
    tr1 = synth.static_truth(points, captures=2, robot="robot1")
    # robot2 stays still the whole run (as in the paper)
    n = len(tr1)
    tr2 = Trajectory("robot2", tr1.stamps_ns, np.tile([3.3, 0.7, 0.0], (n, 1)))
    truth = {"robot1": tr1, "robot2": tr2}
    robots = {}
    rng = np.random.default_rng(5)
    for name, tr in truth.items():
        idx = np.arange(0, n, 50)
        spans = rest_intervals(tr)
        at_rest = [i for i in idx if np.any((tr.stamps_ns[i] >= spans[:, 0])
                                             & (tr.stamps_ns[i] <= spans[:, 1]))]
        poses = tr.poses[at_rest] + np.column_stack([rng.normal(0, 0.02, (len(at_rest), 2)),
                                                     np.zeros(len(at_rest))])
        robots[name] = RobotResult(Trajectory(name, tr.stamps_ns[at_rest], poses),
                                   observation_times=len(at_rest))
    report = build_report(Estimates("closed-form", robots), truth, synth.scenario())
    assert report.protocol == "static"
    rp = report.methods[0].rest_points
    assert len(rp["robot1"]) == 3 and len(rp["robot2"]) == 1
    assert all(len(p.intervals_ns) == 2 for p in rp["robot1"])
    table = rest_points_table(report)
    assert table is not None and len(table.rows) == 4
    assert table.rows[0][:3] == ["closed-form", "robot1", "1"]
    data = report_to_json(report)
    assert len(data["methods"][0]["rest_points"]["robot1"]) == 3
    assert build_report(Estimates("closed-form", robots), truth, static=False).protocol == (
        "moving")


def test_static_figure_joins_each_stop_to_the_mean_of_its_estimates(tmp_path: Path) -> None:
    # Estimates at each of three stops, off by a known offset per stop: the mean drawn against
    # each true point is that point plus its offset; the figure is drawn.
    points = np.array([[0.5, 1.0], [1.5, 1.2], [2.0, 0.5]])
    offsets = np.array([[0.03, 0.0], [0.0, -0.02], [-0.01, 0.01]])
    tr = synth.static_truth(points, captures=2, robot="robot1")
    spans = rest_intervals(tr)
    at_rest = np.flatnonzero(np.any((tr.stamps_ns[:, None] >= spans[:, 0])
                                    & (tr.stamps_ns[:, None] <= spans[:, 1]), axis=1))[::25]
    stop = np.argmin(np.linalg.norm(tr.poses[at_rest, None, :2] - points[None], axis=2), axis=1)
    poses = tr.poses[at_rest].copy()
    poses[:, :2] += offsets[stop]
    est = Estimates("graph", {"robot1": RobotResult(Trajectory("robot1", tr.stamps_ns[at_rest],
                                                               poses))})
    report = build_report(est, {"robot1": tr}, synth.scenario())
    stops = report.methods[0].rest_points["robot1"]
    true_xy, mean_xy = stop_means(stops, est.robots["robot1"].trajectory)
    order = np.argmin(np.linalg.norm(true_xy[:, None] - points[None], axis=2), axis=1)
    np.testing.assert_allclose(true_xy, points[order], atol=5e-4)  # the truth jitters 0.5 mm
    np.testing.assert_allclose(mean_xy - true_xy, offsets[order], atol=5e-4)
    path = plot_trajectories(report, tmp_path / "t.png")
    assert path.read_bytes()[:8] == PNG_MAGIC


def test_bad_arguments(moving: tuple) -> None:
    truth, a, b = moving
    with pytest.raises(ValueError, match="ground truths"):
        build_report([a, b], [truth])
    with pytest.raises(ValueError, match="labels"):
        build_report([a, b], truth, labels=["x"])
    dup = build_report([a, a], truth)
    assert [m.label for m in dup.methods] == ["graph-batch", "graph-batch#2"]


# --- figures ---------------------------------------------------------------------------------


def _read_png(path: Path) -> np.ndarray:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_MAGIC
    return matplotlib.image.imread(path)


def _has_colour(img: np.ndarray, hex_colour: str, tol: float = 0.08, min_pixels: int = 50) -> bool:
    rgb = np.array([int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    close = np.all(np.abs(img[..., :3] - rgb) < tol, axis=-1)
    return int(close.sum()) >= min_pixels


def test_figures_are_nontrivial(moving: tuple, tmp_path: Path) -> None:
    truth, a, b = moving
    report = build_report([a, b], truth, synth.scenario())
    paths = write_figures(report, tmp_path)
    assert [p.name for p in paths] == ["error_cdf.png", "trajectories.png",
                                       "error_over_time.png"]
    for p in paths:
        img = _read_png(p)
        assert img.shape[0] > 300 and img.shape[1] > 600
        assert p.stat().st_size > 20_000
        # mostly white background, but real content
        assert 0.02 < float(np.mean(img[..., :3] < 0.9)) < 0.6
    cdf = _read_png(tmp_path / "error_cdf.png")
    assert _has_colour(cdf, "#1f77b4") and _has_colour(cdf, "#d62728")  # one curve per method
    traj = _read_png(tmp_path / "trajectories.png")
    assert _has_colour(traj, "#ffd84d")  # the LEDs
    assert _has_colour(traj, "#1f4fd8", tol=0.2) and _has_colour(traj, "#8e2fa0", tol=0.2)
    over = _read_png(tmp_path / "error_over_time.png")
    assert _has_colour(over, "#d9d9d9", tol=0.02, min_pixels=2000)  # the no-LED shading


def test_figures_without_truth(moving: tuple, tmp_path: Path) -> None:
    _, a, _ = moving
    report = build_report(a, None, synth.scenario())
    assert [p.name for p in write_figures(report, tmp_path)] == ["trajectories.png"]
    # the individual plots also cope with missing truth
    plot_error_distribution(report, tmp_path / "cdf.png")
    plot_error_over_time(report, tmp_path / "over.png")
    plot_trajectories(report, tmp_path / "t.png", ellipse_interval_s=0.0)
    assert all((tmp_path / n).stat().st_size > 5_000 for n in ("cdf.png", "over.png", "t.png"))


def test_rich_table_renders_every_row(moving: tuple) -> None:
    from rich.console import Console

    from vo_mrcl.report import rich_table

    truth, a, b = moving
    model = report_table(build_report([a, b], truth, synth.scenario()))
    console = Console(width=250, record=True, file=io.StringIO())
    console.print(rich_table(model))
    text = console.export_text()
    assert text.count("closed-form") == 3 and "95% CI of mean cm" in text
    assert model.rows[0][3] in text


def test_ellipses_every_interval_from_the_last_one_drawn() -> None:
    # Stamps every 0.3 s with a 0.05 s hiccup after 2.4 s: every 1 s means the first stamp at
    # least 1 s after the last one taken: 0, 1.2, 2.4 and 3.45 s (not 3.4 s, which is not there).
    t = np.r_[np.arange(0, 9) * 300_000_000, 2_450_000_000 + np.arange(0, 5) * 250_000_000]
    t = t.astype(np.int64) + 1_700_000_000_000_000_000
    assert plots._ellipse_indices(t, 1.0) == [0, 4, 8, 13]
    assert plots._ellipse_indices(t, 0.0) == []
    assert plots._ellipse_indices(t[:1], 1.0) == [0]
