"""Benchmark of the factor-graph estimator (issue 5): accuracy scenarios, speed scaling, online
latency and the ratio to an all-C++ graph, all in one run, with machine info.

    python tools/bench_graph.py --out bench_out [--cache /tmp/vo_mrcl_bench] [--quick]

Logs come from vo_mrcl.simulate (detection-only, cached in --cache); scenarios the simulator does
not produce (one robot shuttling between LEDs, 3 and 10 robots) use the in-memory simulator of
tests/graph_sim.py. Writes OUT/bench_graph.json and OUT/bench_graph.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import graph_sim as gs  # noqa: E402

sys.path.insert(0, str(ROOT / "tools"))
from machine import machine  # noqa: E402

from vo_mrcl.batch import smooth_graph  # noqa: E402
from vo_mrcl.closed_form import solve_closed_form  # noqa: E402
from vo_mrcl.estimates import Trajectory  # noqa: E402
from vo_mrcl.graph import build_problem  # noqa: E402
from vo_mrcl.logio import LogReader  # noqa: E402
from vo_mrcl.metrics import pose_errors  # noqa: E402
from vo_mrcl.observations import Observations, OdometryTrack, collect  # noqa: E402
from vo_mrcl.online import run_online  # noqa: E402
from vo_mrcl.scenario import load_scenario, parse_scenario  # noqa: E402
from vo_mrcl.simulate import simulate  # noqa: E402

# Odometry noise matched to the simulator's (no random wheel noise by default): the scenario's
# [noise] section, as a user would set it for their robot.
BENCH_NOISE = dict(odom_sigma_xy_floor=1e-5, odom_sigma_yaw_floor=1e-5,
                   odom_sigma_xy_per_sqrt_m=0.002, odom_sigma_yaw_per_sqrt_m=0.002,
                   odom_sigma_yaw_per_sqrt_rad=0.002, odom_sigma_lateral_per_sqrt_m=0.0005)


def with_noise(obs: Observations, **solver: float) -> Observations:
    sc = obs.scenario
    sc = dataclasses.replace(sc, noise=dataclasses.replace(sc.noise, **BENCH_NOISE),
                             solver=dataclasses.replace(sc.solver, **solver))
    return dataclasses.replace(obs, scenario=sc)


def make_log(cache: Path, name: str, protocol: str, duration: float | None, **sim: float
             ) -> Path:
    path = cache / f"{name}.mcap"
    if path.exists():
        return path
    sc = load_scenario(ROOT / "graphs" / "paper_two_robot.toml")
    sc = dataclasses.replace(sc, simulation=dataclasses.replace(sc.simulation, **sim))
    simulate(sc, path, protocol=protocol, duration_s=duration, detections_only=True,
             overwrite=True)
    return path


def read(path: Path) -> tuple[Observations, float]:
    t = time.perf_counter()
    reader = LogReader(path)
    obs = collect(reader, parse_scenario(reader.scenario_text(), str(path)))
    return obs, time.perf_counter() - t


def errors_mm(est, obs: Observations) -> dict[str, dict]:
    out = {}
    for name, res in est.robots.items():
        if res.status != "ok" or name not in obs.ground_truth:
            out[name] = {"status": res.status}
            continue
        e = pose_errors(res.trajectory, obs.ground_truth[name])
        t = (e.stamps_ns - e.stamps_ns[0]) * 1e-9
        first = e.horizontal_m[t < 60.0]
        last = e.horizontal_m[t > t[-1] - 60.0]
        out[name] = {"mean_mm": 1e3 * float(e.horizontal_m.mean()),
                     "first_min_mm": 1e3 * float(first.mean()),
                     "last_min_mm": 1e3 * float(last.mean()),
                     "scored": len(e.horizontal_m), "poses": len(res.trajectory),
                     "max_gap_s": float(np.max(np.diff(res.trajectory.stamps_ns)) * 1e-9)
                     if len(res.trajectory) > 1 else 0.0}
    return out


def mean_of(errs: dict) -> float:
    vals = [v["mean_mm"] for v in errs.values() if "mean_mm" in v]
    return float(np.mean(vals)) if vals else float("nan")


def nees(est, obs: Observations) -> float:
    """Average NEES of the horizontal position (2 DOF) over every scored pose."""
    vals = []
    for name, res in est.robots.items():
        tr = res.trajectory
        if tr.covariances is None or name not in obs.ground_truth:
            continue
        e = pose_errors(tr, obs.ground_truth[name])
        from vo_mrcl.geometry import interpolate_se2
        truth = interpolate_se2(obs.ground_truth[name].stamps_ns,
                                obs.ground_truth[name].poses, e.stamps_ns)
        d = tr.poses[e.index, :2] - truth[:, :2]
        C = tr.covariances[e.index, :2, :2]
        vals.append(np.einsum("ni,ni->n", d, np.linalg.solve(C, d[..., None])[..., 0]))
    return float(np.mean(np.concatenate(vals))) if vals else float("nan")


def truncate(obs: Observations, seconds: float) -> Observations:
    """The first ``seconds`` of every robot's observations (speed scaling)."""
    end = obs.start_ns + int(seconds * 1e9)
    robots = {}
    for name, ro in obs.robots.items():
        keep = ro.odometry.stamps_ns <= end
        odo = OdometryTrack(name, ro.odometry.stamps_ns[keep], ro.odometry.poses[keep])
        robots[name] = dataclasses.replace(
            ro, odometry=odo, leds=[o for o in ro.leds if o.stamp_ns <= end],
            frame_stamps_ns=ro.frame_stamps_ns[ro.frame_stamps_ns <= end])
    truth = {n: Trajectory(n, t.stamps_ns[t.stamps_ns <= end], t.poses[t.stamps_ns <= end])
             for n, t in obs.ground_truth.items()}
    return dataclasses.replace(obs, robots=robots, ground_truth=truth)


def cpp_graph_time(obs: Observations) -> float:
    """One LM solve of the same built-in factors from the same seed: the all-C++ reference."""
    pr = build_problem(obs)
    g = pr.graph()
    v = pr.values(pr.seeds)
    t = time.perf_counter()
    gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    return time.perf_counter() - t


def run_pair(obs: Observations) -> dict:
    t = time.perf_counter()
    est = smooth_graph(obs)
    t_graph = time.perf_counter() - t
    cf = solve_closed_form(obs)
    g, c = errors_mm(est, obs), errors_mm(cf, obs)
    return {"graph": g, "closed_form": c, "graph_mean_mm": mean_of(g),
            "closed_form_mean_mm": mean_of(c), "graph_s": t_graph,
            "rejected": {n: r.rejected_observations for n, r in est.robots.items()},
            "calibration": est.info.get("calibration"), "nees": nees(est, obs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/vo_mrcl_bench"))
    ap.add_argument("--quick", action="store_true", help="short logs (smoke run)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    args.cache.mkdir(parents=True, exist_ok=True)
    long_s = 240.0 if args.quick else 1200.0
    R: dict = {"machine": machine(), "noise": BENCH_NOISE}
    t_all = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_all:7.1f} s] {msg}", flush=True)

    # --- accuracy ---
    log("static protocol, 0.5 % wheel radius errors (left +, right -)")
    p = make_log(args.cache, "static_wheel05", "static", None,
                 wheel_radius_error_left=0.005, wheel_radius_error_right=-0.005)
    obs, _ = read(p)
    R["static"] = run_pair(with_noise(obs))

    log(f"moving {long_s:.0f} s, 1.5 % odometry scale error")
    p = make_log(args.cache, f"moving_{long_s:.0f}_scale15", "moving", long_s,
                 wheel_radius_error_left=0.015, wheel_radius_error_right=0.015)
    t0 = time.perf_counter()
    obs_long, t_read = read(p)
    obs_long = with_noise(obs_long)
    moving = run_pair(obs_long)
    moving["read_s"] = t_read
    moving["batch_total_s_incl_read"] = t_read + moving["graph_s"]
    moving["wall_incl_closed_form_s"] = time.perf_counter() - t0
    R["moving_long"] = moving

    log("moving 300 s with 30 % of the time without LED")
    p = make_log(args.cache, "moving_300_dropout30", "moving", 300.0, dropout_fraction=0.3)
    obs, _ = read(p)
    R["dropout30"] = run_pair(with_noise(obs))

    log("relative pose given 0.3 m and 10 deg off, matching sigma")
    p = make_log(args.cache, "moving_300", "moving", 300.0)
    obs, _ = read(p)
    obs = with_noise(obs)
    exact = run_pair(obs)
    rob = list(obs.scenario.robots)
    rp = rob[1].initial_relative_pose
    yaw_off = np.radians(10.0)
    rob[1] = dataclasses.replace(rob[1], initial_relative_pose=dataclasses.replace(
        rp, translation_m=(rp.translation_m[0] + 0.3, rp.translation_m[1], 0.0),
        quat_xyzw=(0.0, 0.0, float(np.sin(yaw_off / 2)), float(np.cos(yaw_off / 2))),
        sigma=(0.3, 0.3, yaw_off)))
    off = dataclasses.replace(obs, scenario=dataclasses.replace(obs.scenario, robots=tuple(rob)))
    R["relative_pose_off"] = {"exact": exact, "off": run_pair(off)}

    log("single robot shuttling between two LEDs (in-memory simulator)")
    sc1 = gs.scenario(1)
    obs1 = gs.simulate(sc1, gs.shuttle_paths(300.0), wheel_errors=[(0.01, 0.01)])
    R["single_robot"] = run_pair(with_noise(obs1))

    for n in (3, 10):
        log(f"{n} robots (in-memory simulator)")
        scn = gs.scenario(n)
        obsn = gs.simulate(scn, gs.moving_paths(n, 120.0), wheel_errors=[(0.01, 0.01)] * n)
        R[f"robots_{n}"] = run_pair(with_noise(obsn))

    log("wrong-ID outliers 8 % (in-memory simulator)")
    sc2 = gs.scenario(2)
    paths = gs.moving_paths(2, 120.0, seed=3)
    clean = with_noise(gs.simulate(sc2, paths, seed=3))
    dirty = with_noise(gs.simulate(sc2, paths, seed=3, wrong_id_fraction=0.08))
    oracle = dataclasses.replace(dirty, robots={
        n: dataclasses.replace(r, leds=[o for o, c in zip(r.leds, clean.robots[n].leds,
                                                          strict=True) if o.led_id == c.led_id])
        for n, r in dirty.robots.items()})
    R["outliers8"] = {"clean": run_pair(clean), "dirty": run_pair(dirty),
                      "oracle_removed": run_pair(oracle),
                      "wrong_ids": {n: len(r.leds) - len(oracle.robots[n].leds)
                                    for n, r in dirty.robots.items()}}

    # --- speed ---
    log("batch scaling 1k / 5k / 20k poses (prefixes of the long log)")
    scaling = []
    for poses in ((1000, 5000) if args.quick else (1000, 5000, 20000)):
        sub = truncate(obs_long, poses / 20.0)
        t = time.perf_counter()
        est = smooth_graph(sub)
        dt = time.perf_counter() - t
        n = est.info["poses"]
        t_cpp = cpp_graph_time(sub)
        scaling.append({"poses": n, "batch_s": dt, "s_per_1000_poses": 1e3 * dt / n,
                        "cpp_one_lm_s": t_cpp, "ratio_to_cpp": dt / t_cpp})
    R["batch_scaling"] = scaling
    R["batch_per_pose_ratio_largest_vs_1k"] = (scaling[-1]["s_per_1000_poses"]
                                               / scaling[0]["s_per_1000_poses"])

    log("online: full iSAM2 (default and newest-last ordering) on a prefix, fixed lag on the "
        "long log")
    import vo_mrcl.online as online_mod
    on = {}
    span = 120.0 if args.quick else 300.0
    prefix = truncate(obs_long, span)
    runs = [(f"isam2_default_ordering_{span:.0f}s", None, prefix, False),
            (f"isam2_tips_last_{span:.0f}s", None, prefix, True),
            ("fixed_lag_3s", 3.0, obs_long, True), ("fixed_lag_10s", 10.0, obs_long, True)]
    if not args.quick:
        runs.insert(2, ("isam2_tips_last_full", None, obs_long, True))
    for label, lag, data, tips in runs:
        online_mod.TIP_ORDERING = tips
        t = time.perf_counter()
        res = run_online(data, fixed_lag_s=lag, covariances=False)
        wall = time.perf_counter() - t
        lat = res.latencies_s
        ts = (res.update_stamps_ns - res.update_stamps_ns[0]) * 1e-9
        first, last = lat[ts < 60.0], lat[ts > ts[-1] - 60.0]
        on[label] = {"wall_s": wall, "updates": len(lat), "log_s": float(ts[-1]),
                     "p50_ms": 1e3 * float(np.median(lat)),
                     "p99_ms": 1e3 * float(np.percentile(lat, 99)),
                     "first_min_p50_ms": 1e3 * float(np.median(first)),
                     "last_min_p50_ms": 1e3 * float(np.median(last)),
                     "last_over_first": float(np.median(last) / np.median(first)),
                     "calibration_refit_s": res.smoothed.info.get("calibration_refit_s"),
                     "smoothed_mean_mm": mean_of(errors_mm(res.smoothed, data)),
                     "filtered_mean_mm": mean_of(errors_mm(res.filtered, data)),
                     "smoothed": errors_mm(res.smoothed, data),
                     "filtered": errors_mm(res.filtered, data)}
    online_mod.TIP_ORDERING = True
    R["online"] = on
    R["total_s"] = time.perf_counter() - t_all
    R["machine"]["loadavg_end"] = os.getloadavg()
    (args.out / "bench_graph.json").write_text(json.dumps(R, indent=1, default=float))
    (args.out / "bench_graph.md").write_text(markdown(R))
    log(f"wrote {args.out}/bench_graph.json and .md")


def markdown(R: dict) -> str:
    L = ["# bench_graph", "", f"Machine: {R['machine']}", ""]
    L.append("| scenario | graph mean mm | closed-form mean mm | extra |")
    L.append("|---|---|---|---|")

    def row(name: str, r: dict, extra: str = "") -> None:
        L.append(f"| {name} | {r['graph_mean_mm']:.2f} | {r['closed_form_mean_mm']:.2f} | "
                 f"{extra} |")
    row("static, 0.5 % wheel errors", R["static"])
    m = R["moving_long"]
    fl = "; ".join(f"{n}: first min {v['first_min_mm']:.2f}, last {v['last_min_mm']:.2f}"
                   for n, v in m["graph"].items() if "mean_mm" in v)
    row("moving long, 1.5 % scale", m, f"{fl}; NEES {m['nees']:.2f}; batch incl. read "
        f"{m['batch_total_s_incl_read']:.1f} s")
    d = R["dropout30"]
    gaps = max(v.get("max_gap_s", 0) for v in d["graph"].values())
    row("30 % no LED", d, f"max gap {gaps:.2f} s")
    row("single robot, one LED at a time", R["single_robot"])
    rp = R["relative_pose_off"]
    row("relative pose exact", rp["exact"])
    row("relative pose 0.3 m / 10 deg off", rp["off"],
        f"ratio {rp['off']['graph_mean_mm'] / rp['exact']['graph_mean_mm']:.2f}")
    row("3 robots", R["robots_3"])
    row("10 robots", R["robots_10"])
    o = R["outliers8"]
    row("outliers clean", o["clean"])
    row("outliers 8 % wrong ID", o["dirty"], f"rejected {o['dirty']['rejected']} of wrong "
        f"{o['wrong_ids']}")
    row("outliers removed by an oracle", o["oracle_removed"])
    L += ["", "| poses | batch s | s / 1000 poses | one C++ LM s | ratio |",
          "|---|---|---|---|---|"]
    for s in R["batch_scaling"]:
        L.append(f"| {s['poses']} | {s['batch_s']:.2f} | {s['s_per_1000_poses']:.3f} | "
                 f"{s['cpp_one_lm_s']:.2f} | {s['ratio_to_cpp']:.2f} |")
    L += ["", f"per-pose time, largest vs 1k: {R['batch_per_pose_ratio_largest_vs_1k']:.2f}", "",
          "| online | log s | p50 ms | p99 ms | first min p50 | last min p50 | last/first | "
          "filtered mm | smoothed mm | wall s |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for k, v in R["online"].items():
        L.append(f"| {k} | {v['log_s']:.0f} | {v['p50_ms']:.3f} | {v['p99_ms']:.2f} | "
                 f"{v['first_min_p50_ms']:.3f} | {v['last_min_p50_ms']:.3f} | "
                 f"{v['last_over_first']:.2f} | {v['filtered_mean_mm']:.2f} | "
                 f"{v['smoothed_mean_mm']:.2f} | {v['wall_s']:.1f} |")
    L.append("")
    return "\n".join(L)


if __name__ == "__main__":
    main()
