"""Robustness benchmark: odometry that drifts metres between LEDs, excursions, dropouts.

    python tools/bench_robust.py --out DIR [--cache DIR] [--minutes 20] [--seed 1]
        [--scenarios two,four] [--methods graph,online,ekf] [--speed RUNS] [--baseline SRC]

Logs: `vo-mrcl simulate` (detection-only) of graphs/robust_two_robot.toml (2 robots, 4 LEDs,
6 x 4 m) and graphs/robust_four_robot.toml (4 robots, 6 LEDs, 8 x 6 m, relative poses chained
robot4 -> robot3 -> robot1): robots roam the whole room with a 1.5 % wheel radius error, 30 % of
the time without LED and 30-60 s excursions away from every LED. The estimators use the
scenario's default [noise] (what a new user has), not the simulator's noise.

Per method and robot: mean / max horizontal error, status, rejected LED observations; online
also the per-update latency. ``--speed RUNS``: the whole process (``vo-mrcl smooth LOG --out``:
start-up, reading, estimate, report, figures and outputs) against one Levenberg-Marquardt solve
of the same problem in GTSAM's built-in factors, interleaved, RUNS times each; medians and
their ratio (``--baseline SRC``: another checkout's whole process interleaved as well, e.g.
the commit before a change); then the seconds per stage of one more run (:func:`stage_times`).
Writes OUT/bench_robust.json and .md (atomically) and prints the Markdown.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vo_mrcl.metrics import pose_errors, position_nees, stats_of_errors
from vo_mrcl.observations import Observations
from vo_mrcl.pipeline import estimate, read_observations, resolve_scenario
from vo_mrcl.scenario import load_scenario
from vo_mrcl.simulate import simulate
from vo_mrcl.streaming import run_online

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_graph import cpp_graph_time
from machine import machine, write_results

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {"two": ROOT / "graphs" / "robust_two_robot.toml",
             "four": ROOT / "graphs" / "robust_four_robot.toml"}


def make_log(cache: Path, name: str, minutes: float, seed: int) -> Path:
    """The benchmark log of scenario ``name`` (cached by name, length and seed)."""
    path = cache / f"robust_{name}_{minutes:g}min_seed{seed}.mcap"
    if not path.exists():
        sc = load_scenario(SCENARIOS[name])
        simulate(sc, path, protocol="moving", duration_s=60.0 * minutes, seed=seed,
                 detections_only=True, overwrite=True)
    return path


def score(est, obs: Observations) -> dict[str, dict]:
    """Per robot: status, rejected observations and the error statistics (metres)."""
    out = {}
    for name, res in est.robots.items():
        row: dict = {"status": res.status, "rejected": int(res.rejected_observations)}
        truth = obs.ground_truth.get(name)
        if res.status != "unlocalized" and truth is not None:
            row.update(stats_of_errors(pose_errors(res.trajectory, truth)).to_dict())
            nees = position_nees(res.trajectory, truth).values
            # Per degree of freedom (2): 1 when the covariance matches the errors.
            row["nees_per_dof"] = float(np.mean(nees)) / 2.0 if len(nees) else None
        out[name] = row
    return out


def run_methods(obs: Observations, methods: list[str]) -> dict[str, dict]:
    results: dict[str, dict] = {}
    for method in methods:
        t = time.perf_counter()
        extra: dict = {}
        if method == "online":
            res = run_online(obs, covariances=False)  # the default window ([online] fixed_lag_s)
            est = res.smoothed
            extra["filtered"] = score(res.filtered, obs)
            extra.update(latency_p50_ms=float(np.median(res.latencies_s) * 1e3),
                         latency_p99_ms=float(np.percentile(res.latencies_s, 99) * 1e3))
        else:
            est = estimate(obs, method)
        results[method] = {"robots": score(est, obs), "seconds": time.perf_counter() - t,
                           "info_gate": est.info.get("seed_gate"), **extra}
    return results


def _smooth_seconds(path: Path, out: Path, source: Path | None = None) -> float:
    """Wall time of one ``vo-mrcl smooth`` of ``path``: this checkout's, or that of the
    source tree ``source`` (a folder holding ``vo_mrcl/``)."""
    env = None if source is None else {**os.environ, "PYTHONPATH": str(source)}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "vo_mrcl.cli", "smooth", str(path), "--out", str(out),
                    "--force"], check=True, stdout=subprocess.DEVNULL, env=env,
                   cwd=None if source is None else out.parent)
    return time.perf_counter() - t


def whole_process_speed(path: Path, obs: Observations, runs: int,
                        baseline: Path | None = None) -> dict:
    """Medians of ``runs`` interleaved whole-process smooths and C++ LM solves, and the ratio;
    with ``baseline`` (another source tree), its smooths interleaved too."""
    whole, cpp, base = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(runs):
            whole.append(_smooth_seconds(path, Path(tmp) / "out"))
            if baseline is not None:
                base.append(_smooth_seconds(path, Path(tmp) / "baseline", baseline))
            cpp.append(cpp_graph_time(obs))
    w, c = float(np.median(whole)), float(np.median(cpp))
    out = {"whole_s": whole, "cpp_one_lm_s": cpp, "whole_median_s": w,
           "cpp_median_s": c, "ratio": w / c}
    if base:
        b = float(np.median(base))
        out.update(baseline=str(baseline), baseline_s=base, baseline_median_s=b,
                   baseline_ratio=b / c)
    return out


def stage_times(path: Path) -> dict[str, float]:
    """Seconds per stage of one ``vo-mrcl smooth`` of ``path`` (the stages run in this process,
    one after the other): start-up and imports (a fresh interpreter importing the CLI and the
    batch; matplotlib is counted with the figures), reading, the graph's seed (clock offsets,
    EKF forward pass, closed form), its LM solves, noise rounds, covariances and the rest of
    the solve (gating, calibration, graphs), the report, the other outputs and the figures.
    In ``vo-mrcl smooth`` the marginals are computed on the second core while the calibration
    system is made (``covariances`` is what they add after it) and the figures are drawn by a
    worker while the other outputs are written; here the figures are drawn after them."""
    from vo_mrcl.outputs import write_output_dir
    from vo_mrcl.plots import write_figures
    from vo_mrcl.report import build_report

    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import vo_mrcl.cli, vo_mrcl.batch, vo_mrcl.outputs"],
                   check=True)
    out = {"imports_s": time.perf_counter() - t}
    t = time.perf_counter()
    scenario = resolve_scenario(path, None)
    obs, _ = read_observations(path, scenario)
    out["read_s"] = time.perf_counter() - t
    est = estimate(obs, "graph")
    info = est.info
    parts = {"lm_s": info["lm_s"], "noise_s": info.get("noise_s", 0.0),
             "covariances_s": info.get("marginals_s", 0.0)}
    out.update(seed_s=info["build_s"], **parts, solve_other_s=info["solve_s"] - sum(parts.values()))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        report = build_report(est, obs.ground_truth, scenario)
        out["report_s"] = time.perf_counter() - t
        t = time.perf_counter()
        write_output_dir(Path(tmp) / "out", est, truth=obs.ground_truth, scenario=scenario,
                         report=report, figures=False)
        out["outputs_s"] = time.perf_counter() - t
        t = time.perf_counter()
        write_figures(report, tmp)
        out["figures_s"] = time.perf_counter() - t
    out["total_s"] = sum(out.values())
    return out


def markdown(R: dict) -> str:
    lines = ["| scenario | method | robot | status | mean cm | max cm | rejected | NEES/dof |",
             "|---|---|---|---|---|---|---|---|"]
    for scen, by_method in R["scenarios"].items():
        rows_of = [(m, res["robots"]) for m, res in by_method.items()]
        if "filtered" in by_method.get("online", {}):
            rows_of.append(("online-filtered", by_method["online"]["filtered"]))
        for method, robots in rows_of:
            res = by_method.get(method, {})
            for name, row in robots.items():
                mean = f"{100 * row['mean_m']:.2f}" if row.get("mean_m") is not None else "-"
                mx = f"{100 * row['max_m']:.1f}" if row.get("max_m") is not None else "-"
                nees = f"{row['nees_per_dof']:.2f}" if row.get("nees_per_dof") else "-"
                lines.append(f"| {scen} | {method} | {name} | {row['status']} | {mean} | {mx} "
                             f"| {row['rejected']} | {nees} |")
            if "latency_p50_ms" in res:
                lines.append(f"| {scen} | {method} | latency | p50 {res['latency_p50_ms']:.2f} "
                             f"ms | p99 {res['latency_p99_ms']:.2f} ms | | | |")
    for scen, sp in R.get("speed", {}).items():
        lines.append(f"| {scen} | whole process | {sp['whole_median_s']:.2f} s | C++ LM "
                     f"{sp['cpp_median_s']:.2f} s | ratio {sp['ratio']:.2f} | | | |")
        if "baseline_median_s" in sp:
            lines.append(f"| {scen} | baseline whole process | {sp['baseline_median_s']:.2f} s "
                         f"| C++ LM {sp['cpp_median_s']:.2f} s | ratio "
                         f"{sp['baseline_ratio']:.2f} | | | |")
        stages = ", ".join(f"{k[:-2]} {v:.2f}" for k, v in sp["stages_s"].items())
        lines.append(f"| {scen} | stages (s) | {stages} | | | | | |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenarios", default="two,four")
    ap.add_argument("--methods", default="graph,online,ekf")
    ap.add_argument("--speed", type=int, default=0, metavar="RUNS",
                    help="also time the whole process against one C++ LM solve, RUNS times")
    ap.add_argument("--baseline", type=Path, default=None, metavar="SRC",
                    help="with --speed: also time the whole process of the source tree SRC "
                         "(a checkout holding vo_mrcl/), interleaved")
    args = ap.parse_args()
    cache = args.cache or args.out / "logs"
    cache.mkdir(parents=True, exist_ok=True)
    R: dict = {"machine": machine(), "minutes": args.minutes, "seed": args.seed,
               "scenarios": {}}
    for name in args.scenarios.split(","):
        path = make_log(cache, name, args.minutes, args.seed)
        obs, _ = read_observations(path, resolve_scenario(path, None))
        R["scenarios"][name] = run_methods(obs, [m for m in args.methods.split(",") if m])
        if args.speed:
            R.setdefault("speed", {})[name] = whole_process_speed(path, obs, args.speed,
                                                                  args.baseline)
            R["speed"][name]["stages_s"] = stage_times(path)
        print(f"{name}: done", file=sys.stderr)
    text = markdown(R)
    write_results(args.out, "bench_robust", R, text)
    print(text)


if __name__ == "__main__":
    main()
