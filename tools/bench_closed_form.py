"""The paper's closed form on the paper's two protocols, simulated with realistic noise.

Static protocol (the paper's first series): robot 1 visits 35 random points under LED 3 and takes
6 images at each (210 samples) while robot 2 stays parked under LED 2. The paper reports robot 1's
horizontal error: mean 4.31 cm, 90 % below 8.68 cm, 95 % confidence interval of the mean
[3.93, 4.69] cm. Moving protocol: both robots drive random waypoints near their LED; the error is
reported per time bin to show the odometry drift the paper leaves unhandled.

Noise model (``[simulation]`` sections appended to graphs/paper_two_robot.toml, NOISE_MODELS):
detection-only logs (a perfect detector plus Gaussian pixel noise of 0.5 px per axis; the radius
is exact); the true initial relative pose is the nominal T21/Q21 plus a draw from N(0, sigma) =
(1 cm, 1 cm, 1 deg), the scenario's sigma (the simulator's relative_pose_perturbation); TurtleBot3
wheel odometry at three qualities: ideal; "calibrated" (radius errors +0.1 % / -0.1 %, separation
+0.2 %, random 0.002 m/sqrt(m) per wheel, 4096-tick encoders); "uncalibrated" (+0.4 % / -0.3 %,
+1 %, 0.005 m/sqrt(m)). Each seed is one experiment (a new relative-pose draw, new points, new
noise); the draw is shared by all 210 samples of an experiment, so one experiment's confidence
interval (t-distribution on its 210 errors, as the paper's) is much narrower than the spread
between experiments, which is reported too.

    python tools/bench_closed_form.py [--seeds 10] [--moving-s 180]
                                      [--out bench_out/closed_form.json] [--logs DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "graphs" / "paper_two_robot.toml"
PAPER = {"mean_cm": 4.31, "p90_cm": 8.682, "ci95_cm": [3.9341, 4.6864], "samples": 210}
# [simulation] sections appended to the paper's scenario: three odometry qualities, the same
# pixel noise and relative-pose draw. "calibrated" is the headline set beside the paper.
NOISE_MODELS = {
    "ideal-odometry": """
[simulation]
pixel_noise_px = 0.5
""",
    "calibrated": """
[simulation]
pixel_noise_px = 0.5
wheel_radius_error_left = 0.001
wheel_radius_error_right = -0.001
wheel_separation_error = 0.002
wheel_noise_per_sqrt_m = 0.002
encoder_ticks_per_rev = 4096
""",
    "uncalibrated": """
[simulation]
pixel_noise_px = 0.5
wheel_radius_error_left = 0.004
wheel_radius_error_right = -0.003
wheel_separation_error = 0.01
wheel_noise_per_sqrt_m = 0.005
encoder_ticks_per_rev = 4096
""",
}
HEADLINE = "calibrated"
BIN_S = 10.0


def summary_cm(errors_m: np.ndarray) -> dict[str, float | int | list[float]]:
    """Mean, median, p90 and the t-distribution 95 % CI of the mean, in cm."""
    e = np.asarray(errors_m) * 100.0
    n = len(e)
    if n == 0:
        return {"samples": 0}
    mean = float(np.mean(e))
    half = float(stats.t.ppf(0.975, n - 1) * np.std(e, ddof=1) / math.sqrt(n)) if n > 1 else 0.0
    return {"samples": n, "mean_cm": mean, "median_cm": float(np.median(e)),
            "p90_cm": float(np.percentile(e, 90)), "ci95_cm": [mean - half, mean + half],
            "max_cm": float(np.max(e))}


def run(scenario_text: str, protocol: str, seed: int, workdir: Path, duration_s: float | None,
        timing: str = "image") -> dict:
    """Simulate one log, solve it, return per-robot errors."""
    from vo_mrcl.closed_form import solve_closed_form
    from vo_mrcl.logio import LogReader
    from vo_mrcl.metrics import pose_errors
    from vo_mrcl.observations import collect
    from vo_mrcl.scenario import parse_scenario, with_settings
    from vo_mrcl.simulate import simulate

    scenario = parse_scenario(scenario_text, str(SCENARIO) + " + bench noise")
    path = workdir / f"{protocol}_{seed}.mcap"
    if not path.exists():
        simulate(scenario, path, protocol=protocol, seed=seed, detections_only=True,
                 duration_s=duration_s, overwrite=True)
    observations = collect(LogReader(path), scenario)
    if timing != "image":
        observations.scenario = with_settings(scenario, closed_form={"timing": timing})
    t0 = time.perf_counter()
    estimates = solve_closed_form(observations)
    solve_s = time.perf_counter() - t0
    out = {"solve_s": solve_s, "robots": {}}
    start_ns = observations.start_ns
    for name, result in estimates.robots.items():
        err = pose_errors(result.trajectory, observations.ground_truth[name])
        out["robots"][name] = {
            "t_s": (err.stamps_ns - start_ns) * 1e-9, "horizontal_m": err.horizontal_m,
            "yaw_rad": err.yaw_rad, "observation_times": result.observation_times,
            "unsolved_times": result.unsolved_times, "status": result.status}
    return out


def binned(t_s: np.ndarray, err_m: np.ndarray, width_s: float) -> list[dict[str, float]]:
    rows = []
    if len(t_s) == 0:
        return rows
    for k in range(int(t_s.max() // width_s) + 1):
        sel = (t_s >= k * width_s) & (t_s < (k + 1) * width_s)
        if np.any(sel):
            rows.append({"t0_s": k * width_s, "n": int(sel.sum()),
                         "mean_cm": float(err_m[sel].mean() * 100),
                         "p90_cm": float(np.percentile(err_m[sel], 90) * 100)})
    return rows


def static_experiments(text: str, level: str, seeds: int, workdir: Path) -> dict:
    experiments = []
    for seed in range(seeds):
        r = run(text, "static", seed, workdir / level, None)
        row: dict = {"seed": seed, "solve_s": r["solve_s"]}
        for name, e in r["robots"].items():
            row[name] = summary_cm(e["horizontal_m"])
            row[name]["yaw_mean_deg"] = float(np.degrees(np.mean(np.abs(e["yaw_rad"]))))
            row[name]["unsolved_times"] = e["unsolved_times"]
            row[name]["observation_times"] = e["observation_times"]
            # Drift within the run: robot 1's odometry accumulates as it tours the points.
            third = max(1, len(e["horizontal_m"]) // 3)
            row[name]["first_third_mean_cm"] = float(e["horizontal_m"][:third].mean() * 100)
            row[name]["last_third_mean_cm"] = float(e["horizontal_m"][-third:].mean() * 100)
        experiments.append(row)
    means = np.array([x["robot1"]["mean_cm"] for x in experiments])
    return {"experiments": experiments, "robot1_mean_of_means_cm": float(means.mean()),
            "robot1_mean_range_cm": [float(means.min()), float(means.max())]}


def moving_run(text: str, level: str, duration_s: float, workdir: Path, timing: str) -> dict:
    r = run(text, "moving", 0, workdir / level, duration_s, timing)
    out = {}
    for name, e in r["robots"].items():
        t, h = e["t_s"], e["horizontal_m"]
        out[name] = {
            "overall": summary_cm(h),
            "yaw_mean_deg": float(np.degrees(np.mean(np.abs(e["yaw_rad"])))) if len(t) else None,
            "unsolved_times": e["unsolved_times"], "observation_times": e["observation_times"],
            "bins": binned(t, h, BIN_S),
            "slope_cm_per_min": float(np.polyfit(t, h, 1)[0] * 6000) if len(t) > 2 else None,
        }
    return out


def noiseless(workdir: Path, moving_s: float) -> dict:
    """Max errors on noiseless logs (no pixel noise, exact odometry and relative pose)."""
    import dataclasses

    from vo_mrcl.closed_form import solve_closed_form
    from vo_mrcl.logio import LogReader
    from vo_mrcl.metrics import pose_errors
    from vo_mrcl.observations import collect
    from vo_mrcl.scenario import load_scenario, with_settings
    from vo_mrcl.simulate import simulate

    base = load_scenario(SCENARIO)
    sim = dataclasses.replace(base.simulation, pixel_noise_px=0.0,
                              relative_pose_perturbation=False)
    out: dict = {}
    for protocol, duration in (("static", None), ("moving", moving_s)):
        path = workdir / f"noiseless_{protocol}.mcap"
        simulate(dataclasses.replace(base, simulation=sim), path, protocol=protocol, seed=0,
                 detections_only=True, duration_s=duration, overwrite=True)
        for timing in ("image", "pixel"):
            scenario = with_settings(dataclasses.replace(base, simulation=sim),
                                     closed_form={"timing": timing})
            observations = collect(LogReader(path), scenario)
            estimates = solve_closed_form(observations)
            for name, result in estimates.robots.items():
                err = pose_errors(result.trajectory, observations.ground_truth[name])
                out[f"{protocol}/{timing}/{name}"] = {
                    "samples": len(err.stamps_ns), "unsolved_times": result.unsolved_times,
                    "max_horizontal_mm": float(np.max(err.horizontal_m) * 1e3),
                    "max_yaw_deg": float(np.degrees(np.max(np.abs(err.yaw_rad))))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="static experiments (seeds 0..N-1)")
    ap.add_argument("--moving-s", type=float, default=180.0, help="moving protocol length, s")
    ap.add_argument("--out", type=Path, default=ROOT / "bench_out" / "closed_form.json")
    ap.add_argument("--logs", type=Path, default=None, help="keep the simulated logs here")
    args = ap.parse_args(argv)
    result: dict = {"paper": PAPER, "scenario": str(SCENARIO), "headline": HEADLINE,
                    "noise_models": {k: v.strip() for k, v in NOISE_MODELS.items()},
                    "ci_method": "t-distribution on the samples of one experiment",
                    "static": {}, "moving": {"duration_s": args.moving_s, "bin_s": BIN_S}}
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.logs or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        result["noiseless"] = noiseless(workdir, min(args.moving_s, 60.0))
        for level, noise in NOISE_MODELS.items():
            (workdir / level).mkdir(parents=True, exist_ok=True)
            text = SCENARIO.read_text() + noise
            result["static"][level] = static_experiments(text, level, args.seeds, workdir)
            result["moving"][level] = {"image": moving_run(text, level, args.moving_s, workdir,
                                                           "image")}
            if level == HEADLINE:
                result["moving"][level]["pixel"] = moving_run(text, level, args.moving_s,
                                                              workdir, "pixel")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print_report(result)
    print(f"\nwritten {args.out}")
    return 0


def print_report(result: dict) -> None:
    print("noiseless logs: max horizontal error (mm), max yaw error (deg)")
    for key, r in result["noiseless"].items():
        print(f"  {key:24s} n={r['samples']:4d} unsolved {r['unsolved_times']:3d}  "
              f"{r['max_horizontal_mm']:.2e} mm  {r['max_yaw_deg']:.2e} deg")
    p = result["paper"]
    print("static protocol, horizontal error (cm)          mean  median   p90  95% CI of mean")
    print(f"  paper (robot 1, 210 samples)                 {p['mean_cm']:5.2f}         "
          f"{p['p90_cm']:5.2f}  [{p['ci95_cm'][0]:.2f}, {p['ci95_cm'][1]:.2f}]")
    for level, s in result["static"].items():
        print(f"  odometry: {level}")
        for x in s["experiments"]:
            for name in ("robot1", "robot2"):
                r = x[name]
                if r.get("samples", 0) == 0:
                    print(f"    seed {x['seed']:2d} {name}: no estimates")
                    continue
                print(f"    seed {x['seed']:2d} {name} n={r['samples']:3d} unsolved "
                      f"{r['unsolved_times']:2d}    {r['mean_cm']:5.2f}  {r['median_cm']:5.2f} "
                      f"{r['p90_cm']:6.2f}  [{r['ci95_cm'][0]:.2f}, {r['ci95_cm'][1]:.2f}]  "
                      f"yaw {r['yaw_mean_deg']:5.2f} deg, first/last third "
                      f"{r['first_third_mean_cm']:.2f}/{r['last_third_mean_cm']:.2f}")
        lo, hi = s["robot1_mean_range_cm"]
        print(f"    robot1 over {len(s['experiments'])} experiments: mean of means "
              f"{s['robot1_mean_of_means_cm']:.2f} cm, range [{lo:.2f}, {hi:.2f}]")
    m = result["moving"]
    print(f"\nmoving protocol ({m['duration_s']:.0f} s): mean horizontal error per "
          f"{m['bin_s']:.0f} s bin, cm")
    for level in result["static"]:
        for timing, robots in m[level].items():
            for name, r in robots.items():
                bins = " ".join(f"{b['mean_cm']:.1f}" for b in r["bins"])
                o = r["overall"]
                slope = r["slope_cm_per_min"]
                print(f"  {level} {timing} {name}: mean {o.get('mean_cm', float('nan')):.2f}, "
                      f"slope {slope if slope is not None else float('nan'):.2f} cm/min, "
                      f"unsolved {r['unsolved_times']}/{r['observation_times']}: {bins}")


if __name__ == "__main__":
    sys.exit(main())
