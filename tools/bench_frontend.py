"""Benchmark of the LED front end (issue 3) on simulated rolling-shutter images.

    python tools/bench_frontend.py [--frames 5100] [--seed 1] [--out bench_out/frontend.json]
    python tools/bench_frontend.py --quick        # 300 frames, a smoke run (~1 min)

Scenario: graphs/paper_two_robot.toml (2048 x 1536, f = 2500 px, LEDs of 0.09 m at 2.7 m: about
90 px in radius; 1000/1500/2200 Hz). Each frame shows one LED, placed uniformly over the part of
the image where its disk is fully visible, at a random yaw and stripe phase, rendered by
vo_mrcl.render with a random (read noise, blur, ambient) from a 3 x 3 x 3 grid. The robot is at
rest during the readout (the front end reports what it measures; motion is the estimator's).

Reported (printed and written as JSON): detections, wrong IDs, correct-ID rate of the fully visible
LEDs, centre error RMS and mean bias per 3 x 3 image region, radius error RMS, calibration of the
reported pixel covariance (mean NEES, 2 is ideal), the 0 / 0 / 2 cases (no LED, an LED cut by the
border, two LEDs), detect_leds time per 2048 x 1536 frame on one thread (median, p90; decode from
the log excluded), and log-to-log throughput (frames per second, decode and write included).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import itertools
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vo_mrcl.frontend import FrontEndSettings, detect_leds, detect_log
from vo_mrcl.geometry import quat_to_rotation
from vo_mrcl.logio import LogWriter
from vo_mrcl.records import Image, Odometry
from vo_mrcl.render import ImageFormation, project_led, render_image
from vo_mrcl.scenario import Camera, Led, load_scenario

REPO = Path(__file__).resolve().parents[1]
READ_NOISE_DN = (0.6, 3.0, 8.0)
BLUR_PX = (0.0, 0.7, 1.5)
AMBIENT_DN = (2.0, 40.0, 100.0)


def pose_for_pixel(camera: Camera, led: Led, u: float, v: float, yaw: float) -> np.ndarray:
    """T_world_base (x, y, yaw) that puts ``led``'s centre at pixel (u, v) (upright camera)."""
    xn, yn = camera.normalized(np.array([u, v]))
    height = led.position_world_m[2] - camera.translation_base_camera_m[2]
    p_cam = np.array([xn, yn, 1.0]) * height
    R_bc = quat_to_rotation(camera.quat_base_camera_xyzw)
    p_base = R_bc @ p_cam + np.asarray(camera.translation_base_camera_m)
    c, s = math.cos(yaw), math.sin(yaw)
    xy = np.array([c * p_base[0] - s * p_base[1], s * p_base[0] + c * p_base[1]])
    world = np.asarray(led.position_world_m[:2]) - xy
    return np.array([world[0], world[1], yaw])


def render(camera: Camera, leds: list[Led], pose: np.ndarray, rng: np.random.Generator,
           noise: float, blur: float, ambient: float) -> np.ndarray:
    formation = ImageFormation(read_noise_dn=noise, blur_sigma_px=blur, ambient_dn=ambient)
    phases = {led.id: float(rng.uniform(0.0, 1.0 / led.frequency_hz)) for led in leds}
    return render_image(camera, leds, lambda t: pose, phases, formation, rng)


def timed_detect(grey: np.ndarray, camera: Camera, leds: dict[int, Led],
                 settings: FrontEndSettings, times: list[tuple[float, float]]) -> list:
    """detect_leds, appending (wall, thread CPU) seconds: on a shared machine the CPU time is
    what one free core would take."""
    t0, c0 = time.perf_counter(), time.thread_time()
    found = detect_leds(grey, camera, leds, settings)
    times.append((time.perf_counter() - t0, time.thread_time() - c0))
    return found


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5100, help="frames with one LED (default 5100)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenario", default=str(REPO / "graphs" / "paper_two_robot.toml"))
    ap.add_argument("--out", type=Path, default=REPO / "bench_out" / "frontend.json",
                    help="JSON results file")
    ap.add_argument("--quick", action="store_true", help="300 frames (not enough for the 5000 "
                    "detections the issue asks for)")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames = 300
    cv2.setNumThreads(1)
    scenario = load_scenario(args.scenario)
    camera = scenario.robots[0].camera
    leds = dict(scenario.leds)
    led_list = list(leds.values())
    settings = FrontEndSettings()
    rng = np.random.default_rng(args.seed)
    W, H = camera.width, camera.height
    grid = list(itertools.product(READ_NOISE_DN, BLUR_PX, AMBIENT_DN))
    times: list[tuple[float, float]] = []
    rows = []  # one per frame: condition, truth, result
    t_start = time.perf_counter()
    for i in range(args.frames):
        led = led_list[i % len(led_list)]
        noise, blur, ambient = grid[int(rng.integers(len(grid)))]
        r = project_led(camera, led, pose_for_pixel(camera, led, W / 2, H / 2, 0.0)).radius_px
        u = float(rng.uniform(r, W - 1 - r))
        v = float(rng.uniform(r, H - 1 - r))
        pose = pose_for_pixel(camera, led, u, v, float(rng.uniform(-math.pi, math.pi)))
        truths = [(L, project_led(camera, L, pose)) for L in led_list]
        grey = render(camera, led_list, pose, rng, noise, blur, ambient)
        found = timed_detect(grey, camera, leds, settings, times)
        for L, p in truths:
            if not p.fully_visible:
                continue
            match = [d for d in found if math.hypot(d.u - p.u, d.v - p.v) < 0.5 * p.radius_px]
            d = match[0] if match else None
            rows.append({
                "frame": i, "noise": noise, "blur": blur, "ambient": ambient, "led": L.id,
                "u_true": p.u, "v_true": p.v, "r_true": p.radius_px,
                "found": d is not None,
                "id": d.led_id if d else -1,
                "du": d.u - p.u if d else math.nan, "dv": d.v - p.v if d else math.nan,
                "dr": d.radius_px - p.radius_px if d else math.nan,
                "cov": d.pixel_covariance.tolist() if d else None,
                "consistent": bool(d.radius_consistent) if d else None,
            })
        # Detections that match no fully visible LED: false positives.
        for d in found:
            if not any(p.fully_visible and math.hypot(d.u - p.u, d.v - p.v) < 0.5 * p.radius_px
                       for _, p in truths):
                rows.append({"noise": noise, "blur": blur, "ambient": ambient, "led": 0,
                             "false_positive": True, "id": d.led_id, "u": d.u, "v": d.v})
        if (i + 1) % 500 == 0:
            print(f"  {i + 1} frames, {time.perf_counter() - t_start:.0f} s", file=sys.stderr)

    results = summarise(rows, times, W, H)
    results["special_cases"] = special_cases(camera, leds, led_list, settings, rng)
    results["log_to_log"] = log_to_log(scenario, camera, led_list, rng)
    results["settings"] = {k: getattr(settings, k) for k in settings.__dataclass_fields__}
    results["command"] = "python tools/bench_frontend.py " + " ".join(argv or sys.argv[1:])
    print(report(results))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"written {args.out}")
    return 0


def summarise(rows: list[dict], times: list[tuple[float, float]], W: int, H: int) -> dict:
    vis = [r for r in rows if r["led"] and not r.get("false_positive")]
    found = [r for r in vis if r["found"]]
    decoded = [r for r in found if r["id"] > 0]
    wrong = [r for r in decoded if r["id"] != r["led"]]
    correct = [r for r in decoded if r["id"] == r["led"]]
    fps = [r for r in rows if r.get("false_positive")]
    du = np.array([r["du"] for r in found])
    dv = np.array([r["dv"] for r in found])
    dr = np.array([r["dr"] for r in found])
    err2 = du**2 + dv**2
    # Per-region bias: 3 x 3 grid of the image by the true centre.
    regions = {}
    for gy, gx in itertools.product(range(3), range(3)):
        sel = [i for i, r in enumerate(found)
               if min(int(3 * r["u_true"] / W), 2) == gx and min(int(3 * r["v_true"] / H), 2) == gy]
        if sel:
            regions[f"row{gy}_col{gx}"] = {"n": len(sel), "bias_u": float(du[sel].mean()),
                                           "bias_v": float(dv[sel].mean()),
                                           "rms": float(np.sqrt(err2[sel].mean()))}
    nees = []
    for r in found:
        e = np.array([r["du"], r["dv"]])
        nees.append(float(e @ np.linalg.solve(np.array(r["cov"]), e)))
    nees_arr = np.array(nees)
    rms = float(np.sqrt(err2.mean())) if len(found) else math.nan
    const_cov_nees = float((err2 / (0.5 * rms**2)).mean()) if len(found) else math.nan
    by_condition = {}
    for key, values in (("noise", READ_NOISE_DN), ("blur", BLUR_PX), ("ambient", AMBIENT_DN)):
        for val in values:
            sel = [i for i, r in enumerate(found) if r[key] == val]
            n_vis = sum(1 for r in vis if r[key] == val)
            ok = sum(1 for r in correct if r[key] == val)
            by_condition[f"{key}={val}"] = {
                "visible": n_vis, "correct_id_rate": ok / n_vis if n_vis else math.nan,
                "centre_rms_px": float(np.sqrt(err2[sel].mean())) if sel else math.nan,
                "radius_rms_px": float(np.sqrt((dr[sel] ** 2).mean())) if sel else math.nan,
                # Calibration inside one condition: the reported covariance vs one constant
                # fitted to the whole run (the best any constant can do overall).
                "pixel_cov_mean_nees": float(nees_arr[sel].mean()) if sel else math.nan,
                "const_cov_mean_nees": float((err2[sel] / (0.5 * rms**2)).mean())
                if sel else math.nan}
    t = np.array([w for w, _ in times]) * 1000
    cpu = np.array([c for _, c in times]) * 1000
    return {
        "frames": len(times),
        "fully_visible_leds": len(vis),
        "detections": len(found) + len(fps),
        "detected_visible": len(found),
        "decoded": len(decoded) + sum(1 for r in fps if r["id"] > 0),
        "wrong_ids": len(wrong) + sum(1 for r in fps if r["id"] > 0),
        "false_positives": len(fps),
        "undecoded": len(found) - len(decoded),
        "correct_id_rate": len(correct) / len(vis) if vis else math.nan,
        "eq3_inconsistent": sum(1 for r in decoded if r["consistent"] is False),
        "centre_rms_px": rms,
        "centre_bias_px": {"u": float(du.mean()), "v": float(dv.mean())},
        "max_region_bias_px": max((max(abs(g["bias_u"]), abs(g["bias_v"]))
                                   for g in regions.values()), default=math.nan),
        "regions": regions,
        "radius_rms_px": float(np.sqrt((dr**2).mean())) if len(found) else math.nan,
        "radius_bias_px": float(dr.mean()) if len(found) else math.nan,
        "pixel_cov_mean_nees": float(nees_arr.mean()) if nees else math.nan,
        "pixel_cov_within_chi2_95": float((nees_arr <= 5.991).mean()) if nees else math.nan,
        "const_cov_within_chi2_95": float(((err2 / (0.5 * rms**2)) <= 5.991).mean())
        if len(found) else math.nan,
        "const_cov_mean_nees": const_cov_nees,
        "by_condition": by_condition,
        # Fully visible LEDs not detected or not decoded, and wrong IDs (first 50).
        "failures": [{k: r[k] for k in ("frame", "led", "id", "u_true", "v_true", "r_true", "noise",
                                         "blur", "ambient", "found")}
                     for r in vis if r["id"] != r["led"]][:50],
        "ms_per_frame_median": float(np.median(t)),
        "ms_per_frame_p90": float(np.percentile(t, 90)),
        "ms_per_frame_max": float(t.max()),
        "cpu_ms_per_frame_median": float(np.median(cpu)),
        "cpu_ms_per_frame_p90": float(np.percentile(cpu, 90)),
        "load_average_1min": os.getloadavg()[0],
    }


def special_cases(camera: Camera, leds: dict[int, Led], led_list: list[Led],
                  settings: FrontEndSettings, rng: np.random.Generator) -> dict:
    """Counts of observations in images with no LED, an LED cut by the border, two LEDs."""
    W, H = camera.width, camera.height
    out: dict[str, list[int]] = {"no_led": [], "cut_by_border": [], "two_leds": []}
    times: list[tuple[float, float]] = []
    far = np.array([100.0, 100.0, 0.0])  # no LED above
    for k in range(10):
        noise, blur, ambient = READ_NOISE_DN[k % 3], BLUR_PX[k % 3], AMBIENT_DN[k % 3]
        grey = render(camera, led_list, far, rng, noise, blur, ambient)
        out["no_led"].append(len(timed_detect(grey, camera, leds, settings, times)))
    for k in range(12):
        led = led_list[k % 3]
        r = 90.0
        # Centre within +-0.6 r of a border: between 20 % and 80 % of the disk is outside.
        side = k % 4
        off = float(rng.uniform(-0.6, 0.6)) * r
        u, v = (off, H / 2) if side == 0 else (W - 1 - off, H / 2) if side == 1 else \
            (W / 2, off) if side == 2 else (W / 2, H - 1 - off)
        pose = pose_for_pixel(camera, led, u, v, float(rng.uniform(-math.pi, math.pi)))
        grey = render(camera, led_list, pose, rng, READ_NOISE_DN[k % 3], BLUR_PX[1], 2.0)
        out["cut_by_border"].append(len(timed_detect(grey, camera, leds, settings, times)))
    # Two LEDs: LEDs 1 and 2 are 2.0 m apart (2000 px): along the image diagonal both fit.
    l1, l2 = leds[1], leds[2]
    mid = 0.5 * (np.asarray(l1.position_world_m) + np.asarray(l2.position_world_m))
    two_ok = []
    for k in range(10):
        diag = math.atan2(H - 2 * 100, W - 2 * 100) * (1 if k % 2 else -1)
        # Find the yaw that lays the pair along the diagonal: try yaws, keep the first that works.
        for yaw in np.linspace(-math.pi, math.pi, 721):
            led_mid = Led(0, tuple(mid), l1.radius_m, 1.0)  # type: ignore[arg-type]
            pose = pose_for_pixel(camera, led_mid, W / 2 - 0.5 + float(rng.uniform(-20, 20)),
                                  H / 2 - 0.5 + float(rng.uniform(-20, 20)), float(yaw))
            p1, p2 = project_led(camera, l1, pose), project_led(camera, l2, pose)
            ang = math.atan2(p2.v - p1.v, p2.u - p1.u)
            if p1.fully_visible and p2.fully_visible and abs(math.sin(ang - diag)) < 0.02:
                break
        grey = render(camera, led_list, pose, rng, READ_NOISE_DN[k % 3], BLUR_PX[k % 3],
                      AMBIENT_DN[k % 3])
        found = timed_detect(grey, camera, leds, settings, times)
        out["two_leds"].append(len(found))
        two_ok.append(sorted(d.led_id for d in found) == [1, 2])
    return {**out, "two_leds_ids_right": all(two_ok)}


def log_to_log(scenario, camera: Camera, led_list: list[Led], rng: np.random.Generator,
               frames: int = 40) -> dict:
    """Frames per second of detect_log on a small raw mono8 log (decode and write included)."""
    W, H = camera.width, camera.height
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "in.mcap"
        with LogWriter(src, scenario_text=scenario.text) as w:
            for i in range(frames):
                led = led_list[i % 3]
                pose = pose_for_pixel(camera, led, float(rng.uniform(200, W - 200)),
                                      float(rng.uniform(200, H - 200)), 0.0)
                t = 1_000_000_000 + i * 100_000_000
                w.write(Odometry("robot1", t, 0.0, 0.0, 0.0))
                w.write(Image.from_grey("robot1", t, render(camera, led_list, pose, rng,
                                                           0.6, 0.7, 2.0)))
        out = Path(tmp) / "out.mcap"
        summary = detect_log(src, out, scenario)
        return {"frames": summary.images, "detections": summary.detections,
                "fps": summary.frames_per_s, "detect_s": summary.detect_s,
                "elapsed_s": summary.elapsed_s,
                "input_MB": src.stat().st_size / 1e6, "output_MB": out.stat().st_size / 1e6}


def report(r: dict) -> str:
    sc = r["special_cases"]
    ll = r["log_to_log"]
    lines = [
        f"frames {r['frames']}, fully visible LEDs {r['fully_visible_leds']}, "
        f"detections {r['detections']} (false positives {r['false_positives']})",
        f"wrong IDs {r['wrong_ids']} of {r['decoded']} decoded; undecoded {r['undecoded']}; "
        f"correct-ID rate {100 * r['correct_id_rate']:.3f} % of fully visible",
        f"centre error RMS {r['centre_rms_px']:.3f} px; mean bias u {r['centre_bias_px']['u']:+.4f}"
        f" v {r['centre_bias_px']['v']:+.4f} px; worst 3x3-region bias "
        f"{r['max_region_bias_px']:.4f} px",
        f"radius error RMS {r['radius_rms_px']:.3f} px (bias {r['radius_bias_px']:+.3f})",
        f"pixel covariance: mean NEES {r['pixel_cov_mean_nees']:.2f} (2 ideal), within chi2 95 % "
        f"{100 * r['pixel_cov_within_chi2_95']:.1f} % (a constant RMS-based one: "
        f"{100 * r['const_cov_within_chi2_95']:.1f} %)",
        f"eq. (3) inconsistent flags on decoded detections: {r['eq3_inconsistent']}",
        f"no LED -> {sorted(set(sc['no_led']))}, cut by border -> "
        f"{sorted(set(sc['cut_by_border']))}, two LEDs -> {sorted(set(sc['two_leds']))} "
        f"(IDs right: {sc['two_leds_ids_right']})",
        f"detect_leds per 2048x1536 frame, one thread: wall median {r['ms_per_frame_median']:.2f}"
        f" ms, p90 {r['ms_per_frame_p90']:.2f} ms, max {r['ms_per_frame_max']:.2f} ms; CPU median "
        f"{r['cpu_ms_per_frame_median']:.2f} ms, p90 {r['cpu_ms_per_frame_p90']:.2f} ms "
        f"(load average {r['load_average_1min']:.1f} on {os.cpu_count()} cores)",
        f"log to log: {ll['fps']:.1f} frames/s ({ll['frames']} raw mono8 frames, "
        f"{ll['detections']} detections, {ll['detect_s']:.2f} s of {ll['elapsed_s']:.2f} s in "
        "detect_leds)",
        "by condition:",
    ]
    for key, val in r["by_condition"].items():
        lines.append(f"  {key:14s} visible {val['visible']:5d}  correct-ID "
                     f"{100 * val['correct_id_rate']:7.3f} %  centre RMS {val['centre_rms_px']:.3f}"
                     f"  radius RMS {val['radius_rms_px']:.3f}  NEES reported "
                     f"{val['pixel_cov_mean_nees']:.2f} / constant "
                     f"{val['const_cov_mean_nees']:.2f}")
    lines.append("region biases (u, v) px:")
    for key, g in r["regions"].items():
        lines.append(f"  {key}: n {g['n']:4d}  {g['bias_u']:+.4f} {g['bias_v']:+.4f}  "
                     f"rms {g['rms']:.3f}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
