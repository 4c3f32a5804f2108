"""Benchmark of the factor-graph estimator (issue 5): accuracy scenarios, speed scaling, online
latency and the ratio to an all-C++ graph, all in one run, with machine info.

    python tools/bench_graph.py --out bench_out [--cache /tmp/vo_mrcl_bench] [--quick]

Every log comes from vo_mrcl.simulate (detection-only, cached in --cache): the paper's static
protocol, and moving logs in which the robots roam the whole room with random wheel noise
(ROAMING), the [noise] section matched to it (matched_noise). Writes OUT/bench_graph.json and
OUT/bench_graph.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

sys.path.insert(0, str(ROOT / "tools"))
from machine import machine, write_results  # noqa: E402

from vo_mrcl.batch import smooth_graph  # noqa: E402
from vo_mrcl.closed_form import solve_closed_form  # noqa: E402
from vo_mrcl.estimates import Trajectory  # noqa: E402
from vo_mrcl.geometry import interpolate_se2, se2_between  # noqa: E402
from vo_mrcl.graph import build_problem  # noqa: E402
from vo_mrcl.logio import LogReader  # noqa: E402
from vo_mrcl.metrics import pose_errors  # noqa: E402
from vo_mrcl.observations import Observations, OdometryTrack, collect  # noqa: E402
from vo_mrcl.scenario import parse_scenario, with_settings  # noqa: E402
from vo_mrcl.simulate import simulate  # noqa: E402
from vo_mrcl.streaming import run_online  # noqa: E402

PAPER = ROOT / "graphs" / "paper_two_robot.toml"
ROOM = ROOT / "graphs" / "large_room.toml"
# Moving logs: every robot roams the whole room (so it passes under different LEDs over time,
# which makes its heading observable) with calibrated-but-imperfect wheels: random error of
# WHEEL_NOISE per sqrt(m) of each wheel's travel, on top of the scenario's systematic errors.
WHEEL_NOISE = 0.001
ROAMING = dict(moving_region="arena", wheel_noise_per_sqrt_m=WHEEL_NOISE)
TURTLEBOT_SEPARATION_M = 0.160


def matched_noise(wheel_noise: float) -> dict[str, float]:
    """The scenario's [noise] odometry terms that a per-wheel random error of ``wheel_noise``
    per sqrt(m) implies for a differential drive (what a user sets for their robot).

    Each wheel's travel s gets variance wheel_noise^2 |s|: driving d straight, ds = (s_l+s_r)/2
    has sigma wheel_noise sqrt(d / 2) and dyaw = (s_r-s_l)/b sigma wheel_noise sqrt(2 d) / b;
    turning a in place, each wheel travels b a / 2, so dyaw has sigma wheel_noise sqrt(a / b).
    """
    b = TURTLEBOT_SEPARATION_M
    return dict(odom_sigma_xy_floor=1e-5, odom_sigma_yaw_floor=1e-5,
                odom_sigma_xy_per_sqrt_m=max(1e-4, wheel_noise * np.sqrt(0.5)),
                odom_sigma_yaw_per_sqrt_m=max(1e-4, wheel_noise * np.sqrt(2.0) / b),
                odom_sigma_yaw_per_sqrt_rad=max(1e-4, wheel_noise / np.sqrt(b)),
                odom_sigma_lateral_per_sqrt_m=0.0005)


# Logs without random wheel error (the static one: only the 0.5 % radius errors, which the graph
# estimates): a small odometry noise model.
SMALL_NOISE = dict(odom_sigma_xy_floor=1e-5, odom_sigma_yaw_floor=1e-5,
                    odom_sigma_xy_per_sqrt_m=0.002, odom_sigma_yaw_per_sqrt_m=0.002,
                    odom_sigma_yaw_per_sqrt_rad=0.002, odom_sigma_lateral_per_sqrt_m=0.0005)


def with_noise(obs: Observations, noise: dict[str, float] | None = None) -> Observations:
    """``obs`` with the [noise] odometry terms (default: matched to the roaming logs' wheels)."""
    noise = matched_noise(WHEEL_NOISE) if noise is None else noise
    return dataclasses.replace(obs, scenario=with_settings(obs.scenario, noise=noise))


def single_robot_toml() -> str:
    """graphs/paper_two_robot.toml with robot1 only (no partner, no relative pose)."""
    text = PAPER.read_text()
    head, rest = text.split("[[robots]]", 1)
    sim = rest[rest.index("[simulation]"):] if "[simulation]" in rest else ""
    return head + '[[robots]]\nname = "robot1"\n\n' + sim


def room_toml(n: int) -> str:
    """graphs/large_room.toml's room with ``n`` robots, robot k starting near LED k (mod 8),
    every robot's initial relative pose given to robot1 (sigma 1 cm, 1 degree)."""
    text = ROOM.read_text()
    head, rest = text.split("[[robots]]", 1)
    sim = rest[rest.index("\n[simulation]") + 1:]
    sc = parse_scenario(text, str(ROOM))
    leds = [sc.leds[i].position_world_m for i in sorted(sc.leds)]
    start0 = np.asarray(sc.simulation.start_pose_world, float)
    lines = [head.rstrip(), ""]
    for k in range(n):
        lines += ["[[robots]]", f'name = "robot{k + 1}"']
        if k:
            x, y = leds[k % len(leds)][:2]
            start = np.array([x + 0.15 * np.cos(k), y + 0.15 * np.sin(k), 0.7 * k])
            rel = se2_between(start0, start)
            half = 0.5 * float(rel[2])
            lines += ["[robots.initial_relative_pose]", 'reference = "robot1"',
                      f"translation = [{rel[0]:.6f}, {rel[1]:.6f}, 0.0]",
                      f"quaternion = [0.0, 0.0, {np.sin(half):.9f}, {np.cos(half):.9f}]",
                      "sigma = [0.01, 0.01, 0.0175]"]
        lines.append("")
    return "\n".join(lines) + "\n" + sim


def with_wrong_ids(obs: Observations, fraction: float, seed: int) -> Observations:
    """``obs`` with ``fraction`` of the LED observations given another map LED's id (and
    position_world): what a front end that misreads the stripe code emits."""
    rng = np.random.default_rng(seed)
    ids = sorted(obs.scenario.leds)
    robots = {}
    for name, ro in obs.robots.items():
        leds = []
        for o in ro.leds:
            if rng.random() < fraction:
                wrong = int(rng.choice([i for i in ids if i != o.led_id]))
                o = dataclasses.replace(o, led_id=wrong, position_world_m=tuple(
                    obs.scenario.leds[wrong].position_world_m))
            leds.append(o)
        robots[name] = dataclasses.replace(ro, leds=leds)
    return dataclasses.replace(obs, robots=robots)


def make_log(cache: Path, name: str, toml: str, protocol: str, duration: float | None,
             **sim: object) -> Path:
    """A detection-only ``vo_mrcl.simulate`` log of ``toml`` with [simulation] overrides,
    cached in ``cache`` under ``name``."""
    path = cache / f"{name}.mcap"
    if path.exists():
        return path
    sc = parse_scenario(toml, name)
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
        if res.status == "unlocalized" or name not in obs.ground_truth:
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


def minute_means(est, obs: Observations) -> dict[str, list[float]]:
    """Mean horizontal error (mm) of each whole minute of the log, per robot and pooled."""
    out: dict[str, list[float]] = {}
    pooled: dict[int, list[np.ndarray]] = {}
    for name, res in est.robots.items():
        e = pose_errors(res.trajectory, obs.ground_truth[name])
        minute = ((e.stamps_ns - obs.start_ns) // 60_000_000_000).astype(int)
        out[name] = [1e3 * float(e.horizontal_m[minute == m].mean())
                     for m in range(int(minute.max()) + 1)]
        for m in range(int(minute.max()) + 1):
            pooled.setdefault(m, []).append(e.horizontal_m[minute == m])
    out["all"] = [1e3 * float(np.concatenate(v).mean()) for _, v in sorted(pooled.items())]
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


def isam2_chain_reference(poses: int = 20000) -> dict:
    """GTSAM's iSAM2 alone on one Pose2 chain (a between factor per pose, a prior every 10th),
    our engine's parameters: how its update time grows with the history by itself."""
    from vo_mrcl.online import _isam2

    isam = _isam2()
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.01]))
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), noise))
    v.insert(0, gtsam.Pose2())
    isam.update(g, v)
    lat = []
    for i in range(1, poses):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        g.add(gtsam.BetweenFactorPose2(i - 1, i, gtsam.Pose2(0.02, 0.0, 0.01), noise))
        if i % 10 == 0:
            g.add(gtsam.PriorFactorPose2(i, gtsam.Pose2(0.02 * i, 0.001, 0.0), noise))
        v.insert(i, gtsam.Pose2(0.02 * i, 0.0, 0.0))
        t = time.perf_counter()
        isam.update(g, v)
        isam.calculateEstimatePose2(i)
        lat.append(time.perf_counter() - t)
    a = np.asarray(lat)
    return {"poses": poses, "first_1000_p50_ms": 1e3 * float(np.median(a[:1000])),
            "last_1000_p50_ms": 1e3 * float(np.median(a[-1000:]))}


def run_pair(obs: Observations, minutes: bool = False) -> dict:
    t = time.perf_counter()
    est = smooth_graph(obs)
    t_graph = time.perf_counter() - t
    cf = solve_closed_form(obs)
    g, c = errors_mm(est, obs), errors_mm(cf, obs)
    out = {"graph": g, "closed_form": c, "graph_mean_mm": mean_of(g),
           "closed_form_mean_mm": mean_of(c), "graph_s": t_graph,
           "rejected": {n: r.rejected_observations for n, r in est.robots.items()},
           "calibration": est.info.get("calibration"), "nees": nees(est, obs)}
    if minutes:
        out["minutes"] = minute_means(est, obs)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/vo_mrcl_bench"))
    ap.add_argument("--quick", action="store_true", help="short logs (smoke run)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    args.cache.mkdir(parents=True, exist_ok=True)
    long_s = 240.0 if args.quick else 1200.0
    R: dict = {"machine": machine(), "wheel_noise_per_sqrt_m": WHEEL_NOISE,
                "noise": {"moving": matched_noise(WHEEL_NOISE), "static": SMALL_NOISE}}
    t_all = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_all:7.1f} s] {msg}", flush=True)

    # --- accuracy ---
    log("static protocol, 0.5 % wheel radius errors (left +, right -)")
    p = make_log(args.cache, "static_wheel05", PAPER.read_text(), "static", None,
                 wheel_radius_error_left=0.005, wheel_radius_error_right=-0.005)
    obs, _ = read(p)
    R["static"] = run_pair(with_noise(obs, SMALL_NOISE))

    log(f"moving {long_s:.0f} s, 1.5 % odometry scale error")
    long_path = make_log(args.cache, f"moving_{long_s:.0f}_scale15", PAPER.read_text(),
                         "moving", long_s, **ROAMING, wheel_radius_error_left=0.015,
                         wheel_radius_error_right=0.015)
    t0 = time.perf_counter()
    obs_long, t_read = read(long_path)
    obs_long = with_noise(obs_long)
    moving = run_pair(obs_long, minutes=True)
    moving["read_s"] = t_read
    moving["batch_total_s_incl_read"] = t_read + moving["graph_s"]
    moving["wall_incl_closed_form_s"] = time.perf_counter() - t0
    R["moving_long"] = moving

    log("moving 300 s with LED dropouts over 30 % of the time")
    p = make_log(args.cache, "moving_300_dropout30", PAPER.read_text(), "moving", 300.0,
                 **ROAMING, dropout_fraction=0.3)
    obs, _ = read(p)
    R["dropout30"] = run_pair(with_noise(obs))

    log("relative pose given 0.3 m and 10 deg off, matching sigma")
    p = make_log(args.cache, "moving_300", PAPER.read_text(), "moving", 300.0, **ROAMING)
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

    log("wrong-ID outliers: 8 % of the LED observations of the same log get another LED's id")
    dirty = with_wrong_ids(obs, 0.08, seed=3)
    R["outliers8"] = {"clean": exact, "dirty": run_pair(dirty),
                      "wrong_ids": {n: sum(o.led_id != c.led_id for o, c in zip(
                          r.leds, obs.robots[n].leds, strict=True))
                          for n, r in dirty.robots.items()}}

    log("single robot, no partner, roaming under the paper's three LEDs")
    p = make_log(args.cache, "single_300", single_robot_toml(), "moving", 300.0, **ROAMING,
                 wheel_radius_error_left=0.01, wheel_radius_error_right=0.01)
    obs, _ = read(p)
    R["single_robot"] = run_pair(with_noise(obs))

    for n in (3, 10):
        log(f"{n} robots in graphs/large_room.toml's room")
        p = make_log(args.cache, f"room_{n}_120", room_toml(n), "moving", 120.0, **ROAMING,
                     wheel_radius_error_left=0.01, wheel_radius_error_right=0.01)
        obs, _ = read(p)
        R[f"robots_{n}"] = run_pair(with_noise(obs))

    # --- speed ---
    log("batch scaling 1k / 5k / 20k poses (prefixes of the long log), 3 interleaved rounds")
    sizes = (1000, 5000) if args.quick else (1000, 5000, 20000)
    runs_s: dict[int, list[float]] = {n: [] for n in sizes}
    cpp_s: dict[int, list[float]] = {n: [] for n in sizes}
    counted: dict[int, int] = {}
    for _ in range(3):
        for poses in sizes:
            sub = truncate(obs_long, poses / 20.0)
            t = time.perf_counter()
            est = smooth_graph(sub)
            runs_s[poses].append(time.perf_counter() - t)
            counted[poses] = est.info["poses"]
            cpp_s[poses].append(cpp_graph_time(sub))
    scaling = []
    for poses in sizes:
        dt, t_cpp, n = float(np.median(runs_s[poses])), float(np.median(cpp_s[poses])), \
            counted[poses]
        scaling.append({"poses": n, "batch_s": dt, "batch_s_runs": runs_s[poses],
                        "s_per_1000_poses": 1e3 * dt / n, "cpp_one_lm_s": t_cpp,
                        "ratio_to_cpp": dt / t_cpp})
    R["batch_scaling"] = scaling
    R["batch_per_pose_ratio_largest_vs_1k"] = (scaling[-1]["s_per_1000_poses"]
                                               / scaling[0]["s_per_1000_poses"])
    log("batch on the whole long log, log reading included, 3 runs")
    full = []
    for _ in range(3):
        t = time.perf_counter()
        o, _ = read(long_path)
        smooth_graph(with_noise(o))
        full.append(time.perf_counter() - t)
    R["batch_long_incl_read_s"] = {"runs": full, "median": float(np.median(full)),
                                   "poses": moving["graph"]["robot1"]["poses"]
                                   + moving["graph"]["robot2"]["poses"]}

    log("online: full iSAM2 on a prefix, fixed lag on the long log")
    on = {}
    span = 120.0 if args.quick else 300.0
    prefix = truncate(obs_long, span)
    runs = [(f"isam2_tips_last_{span:.0f}s", None, prefix),
            ("fixed_lag_3s", 3.0, obs_long), ("fixed_lag_10s", 10.0, obs_long)]
    if not args.quick:
        runs.insert(1, ("isam2_tips_last_full", None, obs_long))
    for label, lag, data in runs:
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
    R["online"] = on
    log("iSAM2 by itself on one Pose2 chain (reference)")
    R["isam2_chain_reference"] = isam2_chain_reference(6000 if args.quick else 20000)
    R["total_s"] = time.perf_counter() - t_all
    R["machine"]["loadavg_end"] = os.getloadavg()
    write_results(args.out, "bench_graph", R, markdown(R))
    log(f"wrote {args.out}/bench_graph.json and .md")


def markdown(R: dict) -> str:
    L = ["# bench_graph", "", f"Machine: {R['machine']}", ""]
    L.append("| scenario | graph mean mm | closed-form mean mm | extra |")
    L.append("|---|---|---|---|")

    def row(name: str, r: dict, extra: str = "") -> None:
        L.append(f"| {name} | {r['graph_mean_mm']:.2f} | {r['closed_form_mean_mm']:.2f} | "
                 f"{extra} |")
    row("static, 0.5 % wheel errors", R["static"], f"NEES {R['static']['nees']:.2f}")
    m = R["moving_long"]
    fl = "; ".join(f"{n}: first min {v['first_min_mm']:.2f}, last {v['last_min_mm']:.2f}"
                   for n, v in m["graph"].items() if "mean_mm" in v)
    mins = m["minutes"]["all"]
    row("moving long, 1.5 % scale", m, f"{fl}; all robots: first min {mins[0]:.2f}, last "
        f"{mins[-1]:.2f}, worst minute {max(mins):.2f}; NEES {m['nees']:.2f}")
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
    row("outliers 8 % wrong ID (clean = relative pose exact)", o["dirty"],
        f"rejected {o['dirty']['rejected']} of wrong {o['wrong_ids']}; ratio to clean "
        f"{o['dirty']['graph_mean_mm'] / o['clean']['graph_mean_mm']:.2f}")
    L += ["", "| poses | batch s | s / 1000 poses | one C++ LM s | ratio |",
          "|---|---|---|---|---|"]
    for s in R["batch_scaling"]:
        L.append(f"| {s['poses']} | {s['batch_s']:.2f} | {s['s_per_1000_poses']:.3f} | "
                 f"{s['cpp_one_lm_s']:.2f} | {s['ratio_to_cpp']:.2f} |")
    b = R["batch_long_incl_read_s"]
    L += ["", f"per-pose time, largest vs 1k: {R['batch_per_pose_ratio_largest_vs_1k']:.2f}; "
          f"whole long log ({b['poses']} poses) with reading: median {b['median']:.2f} s of "
          f"{', '.join(f'{x:.2f}' for x in b['runs'])}", "",
          "| online | log s | p50 ms | p99 ms | first min p50 | last min p50 | last/first | "
          "filtered mm | smoothed mm | wall s |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for k, v in R["online"].items():
        L.append(f"| {k} | {v['log_s']:.0f} | {v['p50_ms']:.3f} | {v['p99_ms']:.2f} | "
                 f"{v['first_min_p50_ms']:.3f} | {v['last_min_p50_ms']:.3f} | "
                 f"{v['last_over_first']:.2f} | {v['filtered_mean_mm']:.2f} | "
                 f"{v['smoothed_mean_mm']:.2f} | {v['wall_s']:.1f} |")
    c = R["isam2_chain_reference"]
    L += ["", f"iSAM2 alone, one Pose2 chain of {c['poses']} poses: update + read median "
          f"{c['first_1000_p50_ms']:.3f} ms over the first 1000 poses, "
          f"{c['last_1000_p50_ms']:.3f} ms over the last 1000", ""]
    return "\n".join(L)


if __name__ == "__main__":
    main()
