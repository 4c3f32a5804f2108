"""Installation calibration benchmark: camera tilt, camera offset and LED map errors.

    python tools/bench_calibration.py --out DIR [--cache DIR] [--seconds 180] [--seed 1]
        [--scenarios two,three] [--tilt-deg 1.0] [--offset-error-m 0.02] [--map-error-m 0.03]
        [--speed RUNS]

Logs: `vo-mrcl simulate --detections-only --protocol moving` of graphs/paper_two_robot.toml
(2 robots, 3 LEDs; each robot near its own LED) and graphs/calibration_three_robot.toml
(3 robots, 6 LEDs; robots roam the room), each twice from the same seed: with the installation
faults (every camera tilted and offset in a random direction, every LED's x and y off by
N(0, map error)) and without. The faulty log embeds the nominal scenario with matching priors;
its true geometry is the log's true_scenario.toml.

Runs of method `graph`, per scenario:
- faulty log: `uncalibrated` (the nominal scenario without priors: today's graph),
  `calibrated` (with the priors: LED positions and camera mountings estimated),
  `calibrated_info9` (the same with `[graph] installation_min_information = 9` instead of 99:
  every direction the log informs nine times the prior), `exact` (the true geometry given);
- exact log: `exact`, `calibration_on` and `calibration_on_info9` (the same priors, nothing
  wrong). ``--speed RUNS``: calibration on against off on the exact log, interleaved,
  medians and their ratio.

Per run: mean horizontal error raw and `aligned` (after the SE(2) that best aligns the
estimated LED map, over the LEDs the robots saw, to the true one: no estimator can place the
world better than the map's datum), batch seconds, and for `calibrated` each parameter's error
against the truth with the observability verdict. Writes OUT/bench_calibration.json and .md
(atomically) and prints the Markdown. On a shared machine run it with OPENBLAS_NUM_THREADS=1:
the calibration system's small dense products thrash with BLAS threads under load.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from vo_mrcl.estimates import Estimates, Trajectory
from vo_mrcl.geometry import se2_compose
from vo_mrcl.installation import mount_of, without_priors
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import Observations
from vo_mrcl.pipeline import estimate, read_observations, resolve_scenario
from vo_mrcl.scenario import Scenario, load_scenario, with_settings
from vo_mrcl.simulate import InstallationFaults, read_true_scenario, simulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine, write_results

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {"two": ROOT / "graphs" / "paper_two_robot.toml",
             "three": ROOT / "graphs" / "calibration_three_robot.toml"}


def make_logs(cache: Path, name: str, seconds: float, seed: int, faults: InstallationFaults
              ) -> tuple[Path, Path]:
    """(faulty, exact) logs of scenario ``name``: the same motion, cached by their settings."""
    sc = load_scenario(SCENARIOS[name])
    tag = f"{name}_{seconds:g}s_seed{seed}"
    faulty = cache / (f"calib_{tag}_tilt{faults.tilt_deg:g}_off{faults.offset_error_m:g}"
                      f"_map{faults.map_error_m:g}.mcap")
    exact = cache / f"calib_{tag}_exact.mcap"
    for path, f in ((faulty, faults), (exact, None)):
        if not path.exists():
            simulate(sc, path, protocol="moving", duration_s=seconds, seed=seed,
                     detections_only=True, overwrite=True, faults=f)
    return faulty, exact


def seen_leds(obs: Observations) -> list[int]:
    return sorted({int(o.led_id) for ro in obs.robots.values() for o in ro.leds
                   if o.led_id in obs.scenario.leds})


def estimated_map(est: Estimates, given: Scenario) -> dict[int, np.ndarray]:
    """LED id -> estimated (x, y): the graph's where it estimated them, else the given map."""
    out = {i: np.array(led.position_world_m[:2]) for i, led in given.leds.items()}
    for row in est.info.get("installation", {}).get("leds", []):
        out[int(row["id"])] = np.array(row["estimate_m"][:2])
    return out


def best_se2(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of the rigid transform T minimizing sum |T src_i - dst_i|^2 (K, 2 each)."""
    a, b = src - src.mean(0), dst - dst.mean(0)
    yaw = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])),
                     float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    c, s = math.cos(yaw), math.sin(yaw)
    t = dst.mean(0) - np.array([[c, -s], [s, c]]) @ src.mean(0)
    return np.array([t[0], t[1], yaw])


def score(est: Estimates, obs: Observations, given: Scenario, true: Scenario, seconds: float
          ) -> dict:
    ids = seen_leds(obs)
    est_map = estimated_map(est, given)
    src = np.array([est_map[i] for i in ids])
    dst = np.array([true.leds[i].position_world_m[:2] for i in ids])
    T = best_se2(src, dst) if len(ids) >= 2 else np.zeros(3)
    raw, aligned = [], []
    for name, res in est.robots.items():
        truth = obs.ground_truth[name]
        if res.status == "unlocalized":
            continue
        traj = res.trajectory
        moved = Trajectory(name, traj.stamps_ns, se2_compose(T[None], traj.poses))
        raw.append(pose_errors(traj, truth).horizontal_m)
        aligned.append(pose_errors(moved, truth).horizontal_m)
    led_err = [float(np.linalg.norm(se2_compose(T, np.r_[est_map[i], 0.0])[:2] - dst[k]))
               for k, i in enumerate(ids)]
    return {"mean_raw_m": float(np.mean(np.concatenate(raw))),
            "mean_aligned_m": float(np.mean(np.concatenate(aligned))),
            "alignment": T.tolist(), "led_aligned_error_m": dict(zip(ids, led_err, strict=True)),
            "statuses": {n: r.status for n, r in est.robots.items()}, "seconds": seconds}


def calibration_errors(est: Estimates, given: Scenario, true: Scenario, T: list[float]) -> dict:
    """Each estimated parameter's error against the truth, with the report's verdict."""
    info = est.info.get("installation", {})
    cams = []
    for row in info.get("cameras", []):
        robot = row["robot"]
        truth = mount_of(given.robot(robot).camera, true.robot(robot).camera)
        e = np.r_[row["offset_m"], row["tilt_rad"]] - truth
        cams.append({"robot": robot, "offset_error_mm": (1e3 * e[:2]).tolist(),
                     "tilt_error_deg": np.degrees(e[2:]).tolist(),
                     "true_tilt_deg": np.degrees(truth[2:]).tolist(),
                     "observable": row["observable"]})
    leds = []
    for row in info.get("leds", []):
        p = se2_compose(np.array(T), np.r_[row["estimate_m"][:2], 0.0])[:2]
        err = float(np.linalg.norm(p - np.array(true.leds[row["id"]].position_world_m[:2])))
        leds.append({"id": row["id"], "aligned_error_m": err, "observable": row["observable"]})
    return {"cameras": cams, "leds": leds}


def with_geometry(obs: Observations, scenario: Scenario) -> Observations:
    """``obs`` as if read with ``scenario``'s LED map and cameras (the log's /tf_static has
    the nominal extrinsic, so the true one cannot be given when reading)."""
    robots = {name: dataclasses.replace(ro, camera=scenario.robot(name).camera)
              for name, ro in obs.robots.items()}
    return dataclasses.replace(obs, scenario=scenario, robots=robots)


def run(obs: Observations, given: Scenario, true: Scenario) -> tuple[Estimates, dict]:
    t = time.perf_counter()
    est = estimate(obs, "graph")
    return est, score(est, obs, given, true, time.perf_counter() - t)


def looser(sc: Scenario) -> Scenario:
    """``sc`` estimating every direction the log informs nine times as much as the prior."""
    return with_settings(sc, graph={"installation_min_information": 9.0})


def speed(obs_on: Observations, obs_off: Observations, runs: int) -> dict:
    """Medians of ``runs`` interleaved graph solves with and without the installation's
    parameters (the machine is shared: side by side, not one after the other)."""
    on, off = [], []
    for _ in range(runs):
        for obs, times in ((obs_off, off), (obs_on, on)):
            t = time.perf_counter()
            estimate(obs, "graph")
            times.append(time.perf_counter() - t)
    return {"on_s": on, "off_s": off, "on_median_s": float(np.median(on)),
            "off_median_s": float(np.median(off)),
            "ratio": float(np.median(on) / np.median(off))}


def bench_scenario(faulty: Path, exact: Path, speed_runs: int) -> dict:
    believed = resolve_scenario(faulty, None)
    true = read_true_scenario(faulty)
    assert true is not None
    out: dict = {"faulty": {}, "exact_log": {}}
    cases = {"uncalibrated": without_priors(believed), "calibrated": believed,
             "calibrated_info9": looser(believed), "exact": true}
    read, _ = read_observations(faulty, believed)
    for label, sc in cases.items():
        obs = with_geometry(read, sc)
        est, row = run(obs, sc, true)
        if label.startswith("calibrated"):
            row["calibration"] = calibration_errors(est, sc, true, row["alignment"])
            row["installation"] = est.info.get("installation")
        out["faulty"][label] = row
        print(f"  faulty/{label}: {100 * row['mean_aligned_m']:.2f} cm", file=sys.stderr)
    nominal = resolve_scenario(exact, None)
    priors = dataclasses.replace(believed, text="")  # nominal geometry = truth of this log
    read, _ = read_observations(exact, priors)
    for label, sc in (("exact", nominal), ("calibration_on", priors),
                      ("calibration_on_info9", looser(priors))):
        obs = with_geometry(read, sc)
        est, row = run(obs, sc, nominal)
        if label.startswith("calibration_on"):
            row["calibration"] = calibration_errors(est, sc, nominal, row["alignment"])
        out["exact_log"][label] = row
        print(f"  exact/{label}: {100 * row['mean_aligned_m']:.2f} cm", file=sys.stderr)
    if speed_runs:
        out["speed"] = speed(with_geometry(read, priors), with_geometry(read, nominal),
                             speed_runs)
    f, e = out["faulty"], out["exact_log"]
    out["ratios"] = {
        "calibrated_vs_exact_aligned": f["calibrated"]["mean_aligned_m"] /
        f["exact"]["mean_aligned_m"],
        "uncalibrated_vs_exact_aligned": f["uncalibrated"]["mean_aligned_m"] /
        f["exact"]["mean_aligned_m"],
        "calibration_on_vs_off_exact_log": e["calibration_on"]["mean_aligned_m"] /
        e["exact"]["mean_aligned_m"],
        "info9_calibrated_vs_exact_aligned":
        f["calibrated_info9"]["mean_aligned_m"] / f["exact"]["mean_aligned_m"],
        "info9_calibration_on_vs_off_exact_log":
        e["calibration_on_info9"]["mean_aligned_m"] / e["exact"]["mean_aligned_m"],
        "time_calibrated_vs_uncalibrated": f["calibrated"]["seconds"] /
        f["uncalibrated"]["seconds"],
        "time_calibration_on_vs_off_exact_log": e["calibration_on"]["seconds"] /
        e["exact"]["seconds"],
    }
    if speed_runs:
        out["ratios"]["time_interleaved_on_vs_off_exact_log"] = out["speed"]["ratio"]
    return out


def markdown(R: dict) -> str:
    lines = ["| scenario | log | run | mean raw cm | mean aligned cm | batch s |",
             "|---|---|---|---|---|---|"]
    for scen, res in R["scenarios"].items():
        for log in ("faulty", "exact_log"):
            for label, row in res[log].items():
                lines.append(f"| {scen} | {log} | {label} | {100 * row['mean_raw_m']:.2f} | "
                             f"{100 * row['mean_aligned_m']:.2f} | {row['seconds']:.2f} |")
    lines += ["", "| scenario | ratio | value |", "|---|---|---|"]
    for scen, res in R["scenarios"].items():
        lines += [f"| {scen} | {k} | {v:.2f} |" for k, v in res["ratios"].items()]
    lines += ["", "| scenario | parameter | error | observable |", "|---|---|---|---|"]
    for scen, res in R["scenarios"].items():
        cal = res["faulty"]["calibrated"].get("calibration", {})
        for c in cal.get("cameras", []):
            obs = "/".join("yes" if o else "no" for o in c["observable"])
            lines.append(f"| {scen} | {c['robot']} offset x, y / tilt roll, pitch | "
                         f"{c['offset_error_mm'][0]:+.1f}, {c['offset_error_mm'][1]:+.1f} mm / "
                         f"{c['tilt_error_deg'][0]:+.3f}, {c['tilt_error_deg'][1]:+.3f} deg | "
                         f"{obs} |")
        for led in cal.get("leds", []):
            lines.append(f"| {scen} | LED {led['id']} (aligned) | "
                         f"{100 * led['aligned_error_m']:.2f} cm | "
                         f"{'yes' if led['observable'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=180.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenarios", default="two,three")
    ap.add_argument("--tilt-deg", type=float, default=1.0)
    ap.add_argument("--offset-error-m", type=float, default=0.02)
    ap.add_argument("--map-error-m", type=float, default=0.03)
    ap.add_argument("--speed", type=int, default=0, metavar="RUNS",
                    help="also time calibration on against off on the exact log, RUNS times "
                    "each, interleaved")
    args = ap.parse_args()
    faults = InstallationFaults(args.tilt_deg, args.offset_error_m, args.map_error_m)
    cache = args.cache or args.out / "logs"
    cache.mkdir(parents=True, exist_ok=True)
    R: dict = {"machine": machine(), "seconds": args.seconds, "seed": args.seed,
               "faults": dataclasses.asdict(faults), "scenarios": {}}
    for name in args.scenarios.split(","):
        print(f"{name}:", file=sys.stderr)
        faulty, exact = make_logs(cache, name, args.seconds, args.seed, faults)
        R["scenarios"][name] = bench_scenario(faulty, exact, args.speed)
    text = markdown(R)
    write_results(args.out, "bench_calibration", R, text)
    print(text)


if __name__ == "__main__":
    main()
