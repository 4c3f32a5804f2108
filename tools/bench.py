"""Benchmark harness (issue 8): accuracy of every method on every scenario, speed, the ratio to
an all-C++ graph and scaling in the number of robots, in one run, with the machine in the output.

    python tools/bench.py [--out bench_out] [--quick] [--repeat N] [--cache DIR]
        [--results docs/results.md]

Logs are regenerated every run (seeded) with vo_mrcl.simulate from the recipes of
``datasets/regenerate.sh bench`` (paper static, moving 60 s, dropout 30 % 120 s, large room with
4 robots), plus a 20-minute drift log (1.5 % odometry scale error); 3 and 10 robots, wrong-ID
outliers and the robot-count scaling use the in-memory simulator vo_mrcl.observation_sim.
``--cache DIR`` keeps the simulated logs there and reuses them (default: a temporary folder).

Methods: ``closed-form`` (the paper's), ``graph`` (batch LM), ``online`` (fixed-lag iSAM2, the
default 60 s; its causal ``online-filtered`` estimate is scored too) and ``ekf`` (centralized
EKF over all robots' poses), on the same observations with the scenario noise of
tools/bench_graph.py.

Speed: LED front end ms/frame (detect_log on a short image log); batch seconds and seconds per
1000 poses at 1k, 5k, 20k and 50k poses (prefixes of long logs; --quick: 1k and 5k) beside one
LM solve of the same problem built from GTSAM's built-in factors only (tools/bench_graph.py's
``cpp_graph_time``): the ratio is ours / all-C++; online and EKF per-update latency p50/p99 and
first-vs-last-minute trend; real-time factor = log duration / processing time; peak RSS
(``resource.getrusage``, the process's high-water mark after each stage); scaling in robots
(2, 5, 10, 20) at a fixed duration. Timings are medians of ``--repeat`` runs (default 3; 1 with
--quick). Writes OUT/bench.json and OUT/bench.md and prints the Markdown; ``--results FILE``
also puts it into FILE's block between the ``RESULTS_BEGIN`` and ``RESULTS_END`` lines.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import bench_graph as bg  # noqa: E402
from machine import machine, write_results  # noqa: E402

from vo_mrcl import observation_sim as gs  # noqa: E402
from vo_mrcl.batch import smooth_graph  # noqa: E402
from vo_mrcl.closed_form import solve_closed_form  # noqa: E402
from vo_mrcl.ekf import run_ekf  # noqa: E402
from vo_mrcl.estimates import write_text_atomic  # noqa: E402
from vo_mrcl.observations import Observations  # noqa: E402
from vo_mrcl.scenario import load_scenario  # noqa: E402
from vo_mrcl.settings import OnlineSettings  # noqa: E402
from vo_mrcl.simulate import simulate  # noqa: E402
from vo_mrcl.streaming import run_online  # noqa: E402

METHODS = ("closed-form", "graph", "online", "online-filtered", "ekf")
LAG_S = OnlineSettings().fixed_lag_s  # online: the default window


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_log(cache: Path, name: str, scenario: str, protocol: str, seed: int,
             duration: float | None, dropout: float | None = None, **sim: float) -> Path:
    """A detection-only log of a recipe (regenerated unless it is already in the cache)."""
    path = cache / f"{name}.mcap"
    if path.exists():
        return path
    sc = load_scenario(ROOT / "graphs" / scenario)
    if sim:
        sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, **sim))
    simulate(sc, path, protocol=protocol, seed=seed, detections_only=True, duration_s=duration,
             dropout_fraction=dropout, overwrite=True)
    return path


def duration_s(obs: Observations) -> float:
    return (obs.end_ns - obs.start_ns) * 1e-9


def run_methods(obs: Observations, methods: tuple[str, ...] = METHODS) -> dict:
    """Every method on ``obs``: accuracy (mean mm per robot and overall), seconds, real-time
    factor, latencies."""
    out: dict[str, dict] = {}
    log_s = duration_s(obs)

    def put(label: str, est, seconds: float, lat=None, stamps=None) -> None:
        errs = bg.errors_mm(est, obs)
        row = {"mean_mm": bg.mean_of(errs), "robots": errs, "seconds": seconds,
               "realtime_factor": log_s / seconds if seconds > 0 else float("inf"),
               "rejected": {n: r.rejected_observations for n, r in est.robots.items()},
               "unlocalized": [n for n, r in est.robots.items() if r.status == "unlocalized"],
               "degraded": [n for n, r in est.robots.items() if r.status == "degraded"]}
        if lat is not None and len(lat):
            ts = (stamps - stamps[0]) * 1e-9
            first, last = lat[ts < 60.0], lat[ts > ts[-1] - 60.0]
            row.update({"p50_ms": 1e3 * float(np.median(lat)),
                        "p99_ms": 1e3 * float(np.percentile(lat, 99)),
                        "first_min_p50_ms": 1e3 * float(np.median(first)),
                        "last_min_p50_ms": 1e3 * float(np.median(last)),
                        "updates": len(lat)})
        out[label] = row

    if "closed-form" in methods:
        t = time.perf_counter()
        est = solve_closed_form(obs)
        put("closed-form", est, time.perf_counter() - t)
    if "graph" in methods:
        t = time.perf_counter()
        est = smooth_graph(obs, covariances=False)
        put("graph", est, time.perf_counter() - t)
        out["graph"]["poses"] = est.info.get("poses")
    if "online" in methods or "online-filtered" in methods:
        t = time.perf_counter()
        try:
            res = run_online(obs, fixed_lag_s=LAG_S, covariances=False)
        except (IndexError, RuntimeError) as err:  # reported, not hidden: see the table
            # Fall back to full iSAM2 so the row still has numbers (marked in the table).
            error = f"{type(err).__name__}: {err}".strip().splitlines()[0]
            t = time.perf_counter()
            try:
                res = run_online(obs, fixed_lag_s=0.0, covariances=False)
            except (IndexError, RuntimeError) as err2:
                for label in ("online", "online-filtered"):
                    out[label] = {"error": error, "fallback_error": str(err2).strip()[:200],
                                  "mean_mm": None, "unlocalized": [],
                                  "seconds": time.perf_counter() - t, "realtime_factor": None}
            else:
                dt = time.perf_counter() - t
                put("online", res.smoothed, dt, res.latencies_s, res.update_stamps_ns)
                put("online-filtered", res.filtered, dt)
                for label in ("online", "online-filtered"):
                    out[label]["error"] = error
                    out[label]["fallback"] = "full iSAM2"
        else:
            dt = time.perf_counter() - t
            put("online", res.smoothed, dt, res.latencies_s, res.update_stamps_ns)
            put("online-filtered", res.filtered, dt)
    if "ekf" in methods:
        t = time.perf_counter()
        res = run_ekf(obs)
        put("ekf", res.estimates, time.perf_counter() - t, res.latencies_s,
            res.update_stamps_ns)
    return out


def frontend_ms_per_frame(cache: Path, seconds: float) -> dict:
    from vo_mrcl.frontend import detect_log

    sc = load_scenario(ROOT / "graphs" / "paper_two_robot_sample.toml")
    img = cache / f"frontend_{seconds:.0f}s.mcap"
    if not img.exists():
        simulate(sc, img, protocol="moving", seed=0, detections_only=False, duration_s=seconds,
                 overwrite=True)
    det = cache / f"frontend_{seconds:.0f}s_det.mcap"
    s = detect_log(img, det, sc, overwrite=True)
    return {"images": s.images, "detections": s.detections,
            "ms_per_frame": 1e3 * s.detect_s / max(1, s.images),
            "log_to_log_frames_per_s": s.images / s.elapsed_s if s.elapsed_s else None}


def median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bench_out")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep and reuse the simulated logs here (default: regenerate in tmp)")
    ap.add_argument("--quick", action="store_true", help="short logs, fewer sizes (< 3 min)")
    ap.add_argument("--repeat", type=int, default=None, help="timing repeats (median)")
    ap.add_argument("--results", type=Path, default=None,
                    help="also put the tables into this file's bench.py block "
                         "(docs/results.md)")
    args = ap.parse_args(argv)
    if args.results is not None:
        replace_results(args.results, None)  # check the block is there before the long run
    repeat = args.repeat or (1 if args.quick else 3)
    quick = args.quick
    t_all = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_all:7.1f} s] {msg}", flush=True)

    R: dict = {"date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
               "command": "python tools/bench.py " + " ".join(sys.argv[1:] if argv is None
                                                               else argv),
               "machine": machine(), "quick": quick, "repeat": repeat,
               "noise": bg.SMALL_NOISE, "accuracy": {}, "speed": {}}
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or Path(tmp)
        cache.mkdir(parents=True, exist_ok=True)
        acc = R["accuracy"]
        long_s = 300.0 if quick else 1200.0
        sim_s = 60.0 if quick else 120.0

        # --- accuracy: the regenerate.sh bench recipes, then the extra scenarios ---
        recipes = [
            ("static (paper protocol)", "paper_static_det", "paper_two_robot.toml", "static",
             None, None, {}),
            ("moving 60 s", "paper_moving_det", "paper_two_robot.toml", "moving", 60.0, None,
             {}),
            ("dropout 30 %, 120 s", "paper_moving_dropout_det", "paper_two_robot.toml",
             "moving", 120.0, 0.3, {}),
            ("large room, 4 robots, 60 s", "large_room_det", "large_room.toml", "moving", 60.0,
             None, {}),
            (f"drift {long_s / 60:.0f} min, 1.5 % scale error", f"drift_{long_s:.0f}",
             "paper_two_robot.toml", "moving", long_s, None,
             {"wheel_radius_error_left": 0.015, "wheel_radius_error_right": 0.015}),
        ]
        long_obs = None
        for label, name, scen, proto, dur, drop, sim in recipes:
            t = time.perf_counter()
            path = make_log(cache, name, scen, proto, 0, dur, drop, **sim)
            sim_t = time.perf_counter() - t
            obs, read_s = bg.read(path)
            obs = bg.with_noise(obs, bg.SMALL_NOISE)
            log(f"{label}: simulated in {sim_t:.1f} s, read in {read_s:.1f} s "
                f"({duration_s(obs):.0f} s of log)")
            acc[label] = {"log_s": duration_s(obs), "read_s": read_s,
                          "methods": run_methods(obs)}
            acc[label]["peak_rss_mb"] = peak_rss_mb()
            if name.startswith("drift"):
                long_obs = obs
        for n in (3, 10):
            obs = bg.with_noise(gs.simulate(gs.scenario(n), gs.moving_paths(n, sim_s),
                                            wheel_errors=[(0.01, 0.01)] * n), bg.SMALL_NOISE)
            label = f"{n} robots, {sim_s:.0f} s (in-memory)"
            log(label)
            acc[label] = {"log_s": duration_s(obs), "methods": run_methods(obs),
                          "peak_rss_mb": peak_rss_mb()}
        paths = gs.moving_paths(2, sim_s, seed=3)
        obs = bg.with_noise(gs.simulate(gs.scenario(2), paths, seed=3, wrong_id_fraction=0.08),
                            bg.SMALL_NOISE)
        label = f"outliers 8 % wrong IDs, {sim_s:.0f} s (in-memory)"
        log(label)
        acc[label] = {"log_s": duration_s(obs), "methods": run_methods(obs),
                      "peak_rss_mb": peak_rss_mb()}

        # --- speed ---
        sp = R["speed"]
        log("LED front end")
        sp["frontend"] = frontend_ms_per_frame(cache, 2.0 if quick else 10.0)
        log(f"  {sp['frontend']['ms_per_frame']:.1f} ms/frame")
        sizes = (1000, 5000) if quick else (1000, 5000, 20000, 50000)
        big = long_obs
        if not quick:
            log("simulating a 2600 s log for the 50k-pose point")
            p = make_log(cache, "moving_2600", "paper_two_robot.toml", "moving", 0, 2600.0)
            big = bg.with_noise(bg.read(p)[0], bg.SMALL_NOISE)
        scaling = []
        for poses in sizes:
            rate = sum(len(r.frame_stamps_ns) for r in big.robots.values()) / duration_s(big)
            sub = bg.truncate(big, poses / rate)
            info: dict = {}

            def batch(sub=sub, info=info) -> None:
                info["poses"] = smooth_graph(sub, covariances=False).info["poses"]

            t_b = median_time(batch, repeat)
            t_c = float(np.median([bg.cpp_graph_time(sub) for _ in range(repeat)]))
            row = {"poses": info["poses"], "batch_s": t_b,
                   "s_per_1000_poses": 1e3 * t_b / info["poses"], "cpp_one_lm_s": t_c,
                   "ratio_to_cpp": t_b / t_c, "log_s": duration_s(sub),
                   "realtime_factor": duration_s(sub) / t_b, "peak_rss_mb": peak_rss_mb()}
            scaling.append(row)
            log(f"  batch {row['poses']} poses: {t_b:.2f} s, ratio to C++ "
                f"{row['ratio_to_cpp']:.2f}")
        sp["batch_scaling"] = scaling
        drift = next(v for k, v in acc.items() if k.startswith("drift"))
        sp["online_latency"] = {m: {k: drift["methods"][m].get(k) for k in (
            "p50_ms", "p99_ms", "first_min_p50_ms", "last_min_p50_ms", "updates",
            "realtime_factor")} for m in ("online", "ekf")}
        # --- scaling in robots at a fixed duration ---
        fixed = 30.0 if quick else 60.0
        sp["robot_scaling"] = {"duration_s": fixed, "rows": []}
        for n in (2, 5, 10, 20):
            obs = bg.with_noise(gs.simulate(gs.scenario(n), gs.moving_paths(n, fixed, seed=5),
                                            seed=5, wheel_errors=[(0.01, 0.01)] * n),
                                bg.SMALL_NOISE)
            row = {"robots": n}
            for m, fn in (("closed-form", lambda o=obs: solve_closed_form(o)),
                          ("graph", lambda o=obs: smooth_graph(o, covariances=False)),
                          ("online", lambda o=obs: run_online(o, fixed_lag_s=LAG_S,
                                                              covariances=False)),
                          ("ekf", lambda o=obs: run_ekf(o))):
                row[f"{m}_s"] = median_time(fn, repeat)
            row["poses"] = int(sum(len(r.frame_stamps_ns) for r in obs.robots.values()))
            row["cpp_one_lm_s"] = bg.cpp_graph_time(obs)
            row["graph_ratio_to_cpp"] = row["graph_s"] / row["cpp_one_lm_s"]
            sp["robot_scaling"]["rows"].append(row)
            log(f"  {n} robots: graph {row['graph_s']:.2f} s, online {row['online_s']:.2f} s, "
                f"ekf {row['ekf_s']:.2f} s")
    sp["peak_rss_mb"] = peak_rss_mb()
    R["total_s"] = time.perf_counter() - t_all
    R["machine"]["loadavg_end"] = os.getloadavg()
    md = markdown(R)
    write_results(args.out, "bench", R, md)
    print(md)
    log(f"wrote {args.out}/bench.json and .md")
    if args.results is not None:
        replace_results(args.results, md)
        log(f"wrote the tables into {args.results}")
    return 0


RESULTS_BEGIN = "<!-- tools/bench.py --results: begin -->"
RESULTS_END = "<!-- tools/bench.py --results: end -->"


def replace_results(path: Path, markdown: str | None) -> None:
    """Put ``markdown`` (its headings two levels down) between the ``RESULTS_BEGIN`` and
    ``RESULTS_END`` lines of ``path``, atomically, the rest unchanged; None only checks that
    the block is there. Exits with one line naming the file where it is not."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise SystemExit(f"{path}: cannot read it ({err.strerror}); give the results file, "
                         "e.g. docs/results.md") from err
    begin, end = text.find(RESULTS_BEGIN), text.find(RESULTS_END)
    if begin < 0 or end < begin:
        raise SystemExit(f"{path}: no bench.py block; add the lines {RESULTS_BEGIN!r} and "
                         f"{RESULTS_END!r} where the tables go")
    if markdown is None:
        return
    body = "\n".join("##" + line if line.startswith("#") else line
                     for line in markdown.strip().splitlines())
    write_text_atomic(path, text[:begin + len(RESULTS_BEGIN)] + "\n\n" + body + "\n\n"
                      + text[end:])


def _f(v, fmt: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def markdown(R: dict) -> str:
    m = R["machine"]
    L = ["# Benchmark (tools/bench.py)", "",
         f"{R['date']}, `{R['command']}`; {m['cpu_model']}, {m['cpus']} cores "
         f"(load {m['loadavg_start'][0]:.2f} at start, {m['loadavg_end'][0]:.2f} at end); "
         f"timings are medians of {R['repeat']} run(s); total {R['total_s']:.0f} s.", "",
         "## Accuracy: mean horizontal error (mm), all robots", "",
         "| scenario | log s | " + " | ".join(METHODS) + " |",
         "|---|---|" + "---|" * len(METHODS)]
    for label, a in R["accuracy"].items():
        cells = []
        for meth in METHODS:
            r = a["methods"].get(meth)
            if r is None:
                cells.append("-")
                continue
            extra = f" ({len(r['unlocalized'])} unloc.)" if r["unlocalized"] else ""
            if "fallback" in r:
                extra += " (full iSAM2: fixed lag failed)"
            elif "error" in r:
                extra = " (failed: " + r["error"].split(":")[0] + ")"
            cells.append(_f(r["mean_mm"]) + extra)
        L.append(f"| {label} | {a['log_s']:.0f} | " + " | ".join(cells) + " |")
    L += ["", "Real-time factor (log s / processing s):", "",
          "| scenario | closed-form | graph | online | ekf |", "|---|---|---|---|---|"]
    for label, a in R["accuracy"].items():
        L.append(f"| {label} | " + " | ".join(
            _f(a["methods"][k].get("realtime_factor"), ".0f") for k in
            ("closed-form", "graph", "online", "ekf")) + " |")
    sp = R["speed"]
    fe = sp["frontend"]
    L += ["", "## Speed", "",
          f"LED front end: {_f(fe['ms_per_frame'], '.1f')} ms/frame (detect_leds, "
          f"{fe['images']} frames of 2048 x 1536), log to log "
          f"{_f(fe['log_to_log_frames_per_s'], '.1f')} frames/s.", "",
          "| poses | batch s | s / 1000 poses | all-C++ one LM s | ours / C++ | real-time "
          "factor | peak RSS MB |", "|---|---|---|---|---|---|---|"]
    for s in sp["batch_scaling"]:
        L.append(f"| {s['poses']} | {s['batch_s']:.2f} | {s['s_per_1000_poses']:.3f} | "
                 f"{s['cpp_one_lm_s']:.2f} | {s['ratio_to_cpp']:.2f} | "
                 f"{s['realtime_factor']:.0f} | {s['peak_rss_mb']:.0f} |")
    L += ["", f"Per-update latency on the drift log (online = fixed-lag iSAM2 {LAG_S:g} s; "
          "ekf = one filter step):", "",
          "| method | updates | p50 ms | p99 ms | first min p50 | last min p50 | real-time "
          "factor |", "|---|---|---|---|---|---|---|"]
    for meth, v in sp["online_latency"].items():
        L.append(f"| {meth} | {v['updates']} | {_f(v['p50_ms'], '.3f')} | "
                 f"{_f(v['p99_ms'], '.3f')} | {_f(v['first_min_p50_ms'], '.3f')} | "
                 f"{_f(v['last_min_p50_ms'], '.3f')} | {_f(v['realtime_factor'], '.0f')} |")
    rs = sp["robot_scaling"]
    L += ["", f"Scaling in robots ({rs['duration_s']:.0f} s each, seconds):", "",
          "| robots | frames | closed-form | graph | graph / all-C++ | online | ekf |",
          "|---|---|---|---|---|---|---|"]
    for r in rs["rows"]:
        L.append(f"| {r['robots']} | {r['poses']} | {r['closed-form_s']:.2f} | "
                 f"{r['graph_s']:.2f} | {r['graph_ratio_to_cpp']:.2f} | {r['online_s']:.2f} | "
                 f"{r['ekf_s']:.2f} |")
    L += ["", f"Peak RSS of the whole run: {sp['peak_rss_mb']:.0f} MB.", ""]
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())
