"""Every method on the real UTIAS MRCLAM Dataset 6 (issue 8): per-robot and overall error vs Vicon.

    python tools/eval_mrclam.py [--data DIR] [--out out/mrclam_eval] [--duration S]
        [--variants all,one] [--methods closed-form,ekf,graph,online,dead-reckoning]

The dataset is converted with vo_mrcl.convert.mrclam (all sightings, and ``--one-at-a-time``)
into a temporary folder (``--keep DIR`` keeps the logs there), read back through the log reader
and every method is run on the same observations:

- ``closed-form``: the paper's method (vo_mrcl.closed_form.solve_closed_form);
- ``ekf``: the centralized EKF baseline (vo_mrcl.ekf.solve_ekf);
- ``graph``: the batch factor graph (vo_mrcl.batch.smooth_graph, without marginals);
- ``online`` / ``online-filtered``: fixed-lag iSAM2 (vo_mrcl.streaming.run_online, the
  scenario's lag), its smoothed and its causal estimate;
- ``dead-reckoning``: each robot's odometry composed with its true (Vicon) pose at its first
  odometry message, i.e. what odometry alone gives from a perfect start.

Errors are horizontal distances to the Vicon pose interpolated at the estimate times
(vo_mrcl.metrics.pose_errors: not scored across Vicon gaps > 0.2 s). Per robot and pooled over
all robots: mean, median, RMSE, and two coverages: ``coverage`` = the method's own fraction of
times it had to estimate at which it did, ``time_coverage`` = fraction of 0.5 s bins of the
Vicon span holding a scored estimate. Writes OUT/mrclam_eval.json and OUT/mrclam_eval.md and
prints the Markdown table. Exit 2 with one line if the dataset is missing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from vo_mrcl.convert import mrclam as convert_mrclam
from vo_mrcl.errors import ConversionError
from vo_mrcl.estimates import ESTIMATED_INFO_KEYS, Estimates, RobotResult, Trajectory
from vo_mrcl.geometry import interpolate_se2, se2_compose, se2_inverse
from vo_mrcl.logio import LogReader
from vo_mrcl.metrics import coverage_fraction, pose_errors, position_nees
from vo_mrcl.observations import Observations, collect
from vo_mrcl.scenario import parse_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine, write_results

ROOT = Path(__file__).resolve().parents[1]
TIME_BIN_NS = 500_000_000
METHODS = ("dead-reckoning", "closed-form", "ekf", "graph", "online")
VARIANTS = {"all": False, "one": True}  # name -> --one-at-a-time


def dead_reckoning(observations: Observations, step: int = 5) -> Estimates:
    """Odometry composed with the true pose at the first odometry stamp with ground truth:
    T_world_base(t) = GT(t0) odom(t0)^-1 odom(t), at every ``step``-th odometry sample."""
    results = {}
    for name, ro in observations.robots.items():
        truth = observations.ground_truth.get(name)
        odo = ro.odometry
        if truth is None or len(truth) < 2:
            results[name] = RobotResult(Trajectory.empty(name), "unlocalized",
                                        "no ground truth for the start pose")
            continue
        first = int(np.searchsorted(odo.stamps_ns, truth.stamps_ns[0]))
        t = odo.stamps_ns[first::step]
        P = odo.poses[first::step]
        start = interpolate_se2(truth.stamps_ns, truth.poses, t[:1])[0]
        T = se2_compose(start, se2_inverse(P[0]))
        results[name] = RobotResult(Trajectory(name, t.copy(), se2_compose(T, P)),
                                    observation_times=len(t))
    return Estimates("dead-reckoning", results)


def score(est: Estimates, observations: Observations) -> dict:
    """Per-robot and overall statistics of the horizontal error (see the module docstring)."""
    rows: dict[str, dict] = {}
    pooled = []
    bins_total = bins_hit = 0
    times_total = times_solved = 0
    for name, truth in observations.ground_truth.items():
        res = est.robots.get(name)
        span = np.arange(truth.stamps_ns[0], truth.stamps_ns[-1], TIME_BIN_NS)
        # Bins where Vicon itself has data.
        gt_bins = np.unique((truth.stamps_ns - truth.stamps_ns[0]) // TIME_BIN_NS)
        n_bins = len(gt_bins) if len(span) else 0
        if res is None or res.status == "unlocalized" or len(res.trajectory) == 0:
            rows[name] = {"status": res.status if res else "missing",
                          "reason": res.reason if res else "", "n": 0, "time_coverage": 0.0}
            bins_total += n_bins
            continue
        e = pose_errors(res.trajectory, truth)
        hit = np.unique((e.stamps_ns - truth.stamps_ns[0]) // TIME_BIN_NS)
        hit = np.intersect1d(hit, gt_bins)
        bins_total += n_bins
        bins_hit += len(hit)
        times_total += res.observation_times
        times_solved += res.observation_times - res.unsolved_times
        h = e.horizontal_m
        pooled.append(h)
        nees = position_nees(res.trajectory, truth).values
        rows[name] = _stats(h) | {
            "status": res.status, "rejected": res.rejected_observations,
            "sightings": len(observations.robots[name].leds),
            # NEES of the horizontal position per degree of freedom (1: consistent)
            "nees_per_dof": float(np.mean(nees)) / 2.0 if len(nees) else None,
            "degraded_s": float(np.sum(np.diff(res.degraded_intervals_ns, axis=1))) * 1e-9,
            "coverage": coverage_fraction(res.observation_times, res.unsolved_times),
            "time_coverage": len(hit) / n_bins if n_bins else float("nan")}
    h = np.concatenate(pooled) if pooled else np.zeros(0)
    overall = _stats(h) | {
        "coverage": times_solved / times_total if times_total else float("nan"),
        "time_coverage": bins_hit / bins_total if bins_total else float("nan")}
    return {"robots": rows, "overall": overall}


def _stats(h: np.ndarray) -> dict:
    if len(h) == 0:
        return {"n": 0, "mean_m": float("nan"), "median_m": float("nan"),
                "rmse_m": float("nan")}
    return {"n": len(h), "mean_m": float(h.mean()), "median_m": float(np.median(h)),
            "rmse_m": float(np.sqrt(np.mean(h * h))), "p95_m": float(np.percentile(h, 95))}


def run_methods(observations: Observations, methods: list[str], log=print) -> dict:
    """Run each method; returns {method: {"score": ..., "seconds": ...}}."""
    out: dict[str, dict] = {}
    for method in methods:
        t0 = time.perf_counter()
        extra: dict = {}
        if method == "dead-reckoning":
            ests = [dead_reckoning(observations)]
        elif method == "closed-form":
            from vo_mrcl.closed_form import solve_closed_form
            ests = [solve_closed_form(observations)]
        elif method == "ekf":
            from vo_mrcl.ekf import run_ekf
            r = run_ekf(observations)
            ests = [r.estimates]
            if r.latencies_s.size:
                extra = {"step_p50_ms": 1e3 * float(np.median(r.latencies_s)),
                         "step_p99_ms": 1e3 * float(np.percentile(r.latencies_s, 99))}
        elif method == "graph":
            from vo_mrcl.batch import smooth_graph
            ests = [smooth_graph(observations)]
        elif method == "online":
            from vo_mrcl.streaming import run_online
            r = run_online(observations, covariances=False)
            ests = [r.smoothed, r.filtered]
            if r.latencies_s.size:
                extra = {"update_p50_ms": 1e3 * float(np.median(r.latencies_s)),
                         "update_p99_ms": 1e3 * float(np.percentile(r.latencies_s, 99))}
        else:
            raise SystemExit(f"error: --methods: unknown method {method!r}; use "
                             f"{', '.join(METHODS)}")
        seconds = time.perf_counter() - t0
        for est in ests:
            lag = f" (fixed lag {est.info['fixed_lag_s']:g} s)" if "fixed_lag_s" in est.info else ""
            label = est.method + lag if est.method.startswith("online") else est.method
            out[label] = {"score": score(est, observations), "seconds": seconds, **extra,
                          **{k: est.info[k] for k in ESTIMATED_INFO_KEYS if k in est.info}}
            ov = out[label]["score"]["overall"]
            log(f"  {label}: mean {ov['mean_m']:.3f} m, rmse {ov['rmse_m']:.3f} m, "
                f"time coverage {ov['time_coverage']:.2f} ({seconds:.1f} s)")
    return out


def markdown(R: dict) -> str:
    robots = sorted({n for v in R["variants"].values() for m in v["methods"].values()
                     for n in m["score"]["robots"]})
    L = ["# MRCLAM Dataset 6: horizontal error vs Vicon", "",
         f"Date {R['date']}; command `{R['command']}`; machine {R['machine']['cpu_model']} "
         f"({R['machine']['cpus']} cores). Duration {R['duration_s']:.0f} s of the log.", "",
         "Per method: mean / median / RMSE in metres (overall = all robots pooled); cov = "
         "fraction of 0.5 s Vicon bins with an estimate.", ""]
    for v in R["variants"].values():
        L += [f"## {v['label']}", "",
              "| method | overall mean | median | RMSE | cov | " +
              " | ".join(f"{n} mean" for n in robots) + " | run s |",
              "|---|---|---|---|---|" + "---|" * len(robots) + "---|"]
        for method, m in v["methods"].items():
            ov = m["score"]["overall"]
            cells = []
            for n in robots:
                r = m["score"]["robots"].get(n, {})
                cells.append(f"{r['mean_m']:.3f}" if r.get("n") else r.get("status", "-"))
            L.append(f"| {method} | {ov['mean_m']:.3f} | {ov['median_m']:.3f} | "
                     f"{ov['rmse_m']:.3f} | {ov['time_coverage']:.2f} | " + " | ".join(cells)
                     + f" | {m['seconds']:.1f} |")
        L += ["", "Per robot: status (degraded: for how long), rejected sightings, horizontal "
              "NEES per degree of freedom (1 = consistent; - = no covariance).", "",
              "| method | " + " | ".join(robots) + " |", "|---|" + "---|" * len(robots)]
        for method, m in v["methods"].items():
            cells = []
            for n in robots:
                r = m["score"]["robots"].get(n, {})
                nees = r.get("nees_per_dof")
                status = r.get("status", "-")
                if status == "degraded":
                    status += f" {r['degraded_s']:.0f} s"
                cells.append(f"{status}, {r.get('rejected', '-')}, "
                             + (f"{nees:.2f}" if nees is not None else "-"))
            L.append(f"| {method} | " + " | ".join(cells) + " |")
        L.append("")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=convert_mrclam.DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "mrclam_eval")
    ap.add_argument("--duration", type=float, default=None,
                    help="seconds from the common start (default: the whole recording)")
    ap.add_argument("--variants", default="all,one",
                    help="all = every sighting, one = --one-at-a-time (default both)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--keep", type=Path, default=None, help="keep the converted logs here")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"error: {args.data}: MRCLAM Dataset 6 folder not found; pass --data DIR",
              file=sys.stderr)
        return 2
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not variants or any(v not in VARIANTS for v in variants):
        print(f"error: --variants {args.variants!r}: use all, one or all,one", file=sys.stderr)
        return 2
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if any(m not in METHODS for m in methods):
        print(f"error: --methods {args.methods!r}: use some of {','.join(METHODS)}",
              file=sys.stderr)
        return 2
    t_all = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_all:7.1f} s] {msg}", flush=True)

    R: dict = {"date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
               "command": "python tools/eval_mrclam.py " + " ".join(argv or sys.argv[1:]),
               "machine": machine(), "variants": {}}
    try:
        dataset = convert_mrclam.load_dataset(args.data)
    except ConversionError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for variant in variants:
            one = VARIANTS[variant]
            path = folder / f"mrclam6_{variant}.mcap"
            options = convert_mrclam.ConversionOptions(duration_s=args.duration, one_at_a_time=one)
            summary, _ = convert_mrclam.convert(dataset, path, options, overwrite=True)
            R["duration_s"] = (summary.end_ns - summary.start_ns) * 1e-9
            log(f"converted {variant} sightings in {summary.seconds:.1f} s -> {path}")
            t0 = time.perf_counter()
            with LogReader(path) as reader:
                sc = parse_scenario(reader.scenario_text(), f"{path}:scenario.toml")
                obs = collect(reader, sc)
            read_s = time.perf_counter() - t0
            leds = sum(len(r.leds) for r in obs.robots.values())
            log(f"read {leds} sightings in {read_s:.1f} s; running {', '.join(methods)}")
            R["variants"][variant] = {
                "label": "all sightings" if not one else
                "one at a time (closest landmark, >= 0.5 s apart)",
                "sightings": leds, "read_s": read_s,
                "methods": run_methods(obs, methods, log)}
    R["total_s"] = time.perf_counter() - t_all
    md = markdown(R)
    write_results(args.out, "mrclam_eval", R, md)
    print(md)
    log(f"wrote {args.out}/mrclam_eval.json and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
