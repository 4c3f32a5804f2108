"""Camera clock offset benchmark: recovery of a simulated offset and the graph's accuracy with it.

    python tools/bench_time_offset.py --out DIR [--cache DIR] [--minutes 10] [--seed 1]
        [--offset 0.1] [--scenario graphs/robust_two_robot.toml]

Two detection-only logs of the scenario (default: 2 robots roaming a 6 x 4 m room with drifting
odometry, dropouts and excursions), the same seed and so the same motion and noise: one with
``[simulation] camera_time_offset_s = 0`` and one with ``--offset``. The graph (``smooth_graph``,
no marginals) runs on each with ``[graph] estimate_time_offset`` off and on. Per robot: the
recovered offset and its sigma (vo_mrcl.time_offset, on both logs), and the mean horizontal
error vs ground truth for the zero-offset log without estimation (the reference), the zero-offset
log with it, the offset log without and with it, and the ratio (offset log with estimation) /
(reference). Writes OUT/bench_time_offset.json and .md (atomically) and prints the Markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from vo_mrcl.batch import smooth_graph
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import Observations
from vo_mrcl.pipeline import read_observations, resolve_scenario
from vo_mrcl.scenario import Scenario, load_scenario, with_settings
from vo_mrcl.simulate import simulate
from vo_mrcl.time_offset import estimate_time_offsets

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine, write_results

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = ROOT / "graphs" / "robust_two_robot.toml"


def make_log(cache: Path, scenario: Scenario, minutes: float, seed: int, offset_s: float
             ) -> Path:
    """The log with camera offset ``offset_s`` (cached by scenario, length, seed and offset)."""
    stem = Path(scenario.source).stem
    path = cache / f"{stem}_{minutes:g}min_seed{seed}_offset{offset_s * 1e3:g}ms.mcap"
    if not path.exists():
        sim = dataclasses.replace(scenario.simulation, camera_time_offset_s=offset_s)
        simulate(dataclasses.replace(scenario, simulation=sim), path, protocol="moving",
                 duration_s=60.0 * minutes, seed=seed, detections_only=True, overwrite=True)
    return path


def with_estimation(obs: Observations, on: bool) -> Observations:
    """``obs`` with ``[graph] estimate_time_offset`` set to ``on``."""
    sc = with_settings(obs.scenario, graph={"estimate_time_offset": on})
    return dataclasses.replace(obs, scenario=sc)


def mean_errors(obs: Observations, on: bool) -> dict[str, float | None]:
    """Mean horizontal error (m) per robot of the graph; None for an unlocalized robot."""
    est = smooth_graph(with_estimation(obs, on), covariances=False)
    out: dict[str, float | None] = {}
    for name, res in est.robots.items():
        e = pose_errors(res.trajectory, obs.ground_truth[name]).horizontal_m
        out[name] = float(e.mean()) if res.status == "ok" and e.size else None
    return out


def markdown(R: dict) -> str:
    lines = [f"Offset {R['offset_s'] * 1e3:g} ms, {R['minutes']:g} min, seed {R['seed']}, "
             f"{Path(R['scenario']).name}", "",
             "| robot | offset est. (ms) | on zero log (ms) | mean cm: zero | zero + est. "
             "| offset | offset + est. | ratio |", "|---|---|---|---|---|---|---|---|"]

    def cm(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.2f}"

    for name, row in R["robots"].items():
        est, zero = row["estimate"], row["estimate_zero_log"]
        show = [f"{e['offset_s'] * 1e3:.2f} +- {e['sigma_s'] * 1e3:.2f}"
                if e["observable"] else "unobservable" for e in (est, zero)]
        ratio = "-" if row["ratio"] is None else f"{row['ratio']:.3f}"
        lines.append(f"| {name} | {show[0]} | {show[1]} | {cm(row['zero'])} "
                     f"| {cm(row['zero_estimated'])} | {cm(row['offset'])} "
                     f"| {cm(row['offset_estimated'])} | {ratio} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--offset", type=float, default=0.1, help="camera offset (s)")
    ap.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO)
    args = ap.parse_args()
    cache = args.cache or args.out / "logs"
    cache.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario(args.scenario)
    logs = {off: make_log(cache, scenario, args.minutes, args.seed, off)
            for off in (0.0, args.offset)}
    obs = {off: read_observations(p, resolve_scenario(p, None))[0] for off, p in logs.items()}
    t = time.perf_counter()
    offsets = {off: estimate_time_offsets(o) for off, o in obs.items()}
    estimate_s = (time.perf_counter() - t) / len(obs)
    errors = {(off, on): mean_errors(o, on) for off, o in obs.items() for on in (False, True)}
    robots: dict[str, dict] = {}
    for name in obs[0.0].robots:
        ref, got = errors[(0.0, False)][name], errors[(args.offset, True)][name]
        robots[name] = {
            "estimate": offsets[args.offset][name].as_dict(),
            "estimate_zero_log": offsets[0.0][name].as_dict(),
            "zero": ref, "zero_estimated": errors[(0.0, True)][name],
            "offset": errors[(args.offset, False)][name], "offset_estimated": got,
            "ratio": got / ref if got is not None and ref else None,
        }
    R = {"machine": machine(), "scenario": str(args.scenario), "minutes": args.minutes,
         "seed": args.seed, "offset_s": args.offset, "estimate_s_per_log": estimate_s,
         "robots": robots,
         "worst_ratio": max((r["ratio"] for r in robots.values() if r["ratio"] is not None),
                            default=float(np.nan))}
    text = markdown(R)
    write_results(args.out, "bench_time_offset", R, text)
    print(text)


if __name__ == "__main__":
    main()
