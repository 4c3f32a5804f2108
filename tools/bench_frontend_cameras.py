"""Benchmark of the LED front end under real-camera conditions (issue 13), on rendered images.

    python tools/bench_frontend_cameras.py [--frames 400] [--seed 1] [--out bench_out/x.json]
    python tools/bench_frontend_cameras.py --quick       # 60 frames per class, a smoke run

Five classes of 2048 x 1536 frames with one LED each, every row rendered at its own time:

- ``small``: a map of seven LEDs whose stripe periods are 3.0 ... 9.0 rows (ratio 1.2 between
  neighbours, exposure 1 row), disks 12 to 40 px across (log-uniform), so a disk spans from
  about 1.3 to 13 stripe periods; blur 0 / 0.5 / 0.7 px (a blur of 1.5 px leaves no stripe of
  3 rows to see).
- ``saturated``: the paper's LEDs with a gain of 400 / 800 / 1500 DN (plateau clipped at 255).
- ``motion``: the paper's LEDs seen from a robot driving at 0.5 m/s and turning at 2 rad/s.
- ``lens``: radial distortion (k1 = -0.12, k2 = 0.03) and the camera tilted 2 deg about a
  random horizontal axis.
- ``all``: motion, distortion, tilt and a gain of 230 or 800 together.

Noise, ambient and blur are drawn per frame from small grids; the blur is applied on a grid
four times finer than the pixels (``ImageFormation.fine_blur``), since a Gaussian sampled at
whole pixels has the wrong tails below 1 px and a clipped edge shows only its tail. The truth
of a centre is the LED centre projected (with distortion) from the pose at the time its own
row was exposed (the contract: ``stamp + v * row_time + exposure / 2``). Reported per class
and overall: wrong IDs, decoded fraction of the LEDs whose disk spans >= 3 stripe periods
(and of all), centre RMS, radius bias and RMS, and detect_leds time per frame (median, p90;
one thread).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from bench_frontend import pose_for_pixel

from vo_mrcl.frontend import FrontEndSettings, detect_leds
from vo_mrcl.geometry import quat_to_rotation, rotation_to_quat
from vo_mrcl.render import ImageFormation, project_led, render_image
from vo_mrcl.scenario import Camera, Led, load_scenario

REPO = Path(__file__).resolve().parents[1]
CLASSES = ("small", "saturated", "motion", "lens", "all")
SMALL_PERIODS_ROWS = tuple(3.0 * 1.2**k for k in range(7))
DISTORTION = (-0.12, 0.03, 0.0, 0.0)
TILT_DEG = 2.0
SPEED_M_S = 0.5
YAW_RATE_RAD_S = 2.0
FINE_BLUR = 4  # blur on a 4x finer grid: a clipped edge shows the PSF's tails


@dataclass(frozen=True)
class Frame:
    """One rendered test case: what the front end gets and the truth to score it by."""

    cls: str
    camera: Camera
    leds: dict[int, Led]
    led: Led
    pose_at: Callable[[float], np.ndarray]
    formation: ImageFormation
    conditions: dict


def tilted(camera: Camera, rng: np.random.Generator) -> Camera:
    """The camera rotated by TILT_DEG about a random axis in its image plane."""
    a = rng.uniform(0.0, 2.0 * math.pi)
    axis = np.array([math.cos(a), math.sin(a), 0.0])
    rvec = axis * math.radians(TILT_DEG)
    R_tilt = cv2.Rodrigues(rvec)[0]
    R_bc = quat_to_rotation(camera.quat_base_camera_xyzw) @ R_tilt
    return replace(camera, quat_base_camera_xyzw=tuple(float(q) for q in rotation_to_quat(R_bc)))


def moving(pose0: np.ndarray, rng: np.random.Generator) -> Callable[[float], np.ndarray]:
    """Constant forward speed and yaw rate from ``pose0`` (x, y, yaw) at t = 0."""
    turn = YAW_RATE_RAD_S * (1.0 if rng.random() < 0.5 else -1.0)
    heading = float(pose0[2])

    def pose_at(t: float) -> np.ndarray:
        yaw = heading + turn * t
        # Arc of a unicycle: exact for constant speed and turn rate.
        x = pose0[0] + SPEED_M_S / turn * (math.sin(yaw) - math.sin(heading))
        y = pose0[1] - SPEED_M_S / turn * (math.cos(yaw) - math.cos(heading))
        return np.array([x, y, yaw])

    return pose_at


def small_map(camera: Camera, diameter_px: float) -> dict[int, Led]:
    """Seven LEDs 10 m apart (one in view), with disks ``diameter_px`` across at 2.5 m."""
    height_m = 2.5
    radius_m = 0.5 * diameter_px * height_m / camera.fx
    z = camera.translation_base_camera_m[2] + height_m
    return {k + 1: Led(k + 1, (10.0 * k, 0.0, z), radius_m, 1.0 / (p * camera.row_time_s))
            for k, p in enumerate(SMALL_PERIODS_ROWS)}


def make_frame(cls: str, base: Camera, paper_leds: dict[int, Led], i: int,
               rng: np.random.Generator) -> Frame:
    """Frame ``i`` of class ``cls``: camera, map, pose over the readout and image formation."""
    noise = float(rng.choice([0.6, 3.0, 8.0]))
    ambient = float(rng.choice([2.0, 20.0]))
    blur = float(rng.choice([0.0, 0.7, 1.5]))
    gain = 230.0
    camera, leds = base, paper_leds
    cond: dict = {}
    if cls == "small":
        camera = replace(base, exposure_s=base.row_time_s)
        diameter = float(math.exp(rng.uniform(math.log(12.0), math.log(40.0))))
        leds = small_map(camera, diameter)
        blur = float(rng.choice([0.0, 0.5, 0.7]))
        cond["diameter_px"] = diameter
    if cls == "saturated":
        gain = float(rng.choice([400.0, 800.0, 1500.0]))
    if cls == "all":
        gain = float(rng.choice([230.0, 800.0]))
    if cls in ("lens", "all"):
        camera = tilted(replace(camera, distortion=DISTORTION), rng)
    led_list = list(leds.values())
    led = led_list[i % len(led_list)]
    r = project_led(camera, led, pose_for_pixel(camera, led, camera.cx, camera.cy, 0.0)).radius_px
    margin = r + 30.0
    u = float(rng.uniform(margin, camera.width - 1 - margin))
    v = float(rng.uniform(margin, camera.height - 1 - margin))
    pose0 = pose_for_pixel(camera, led, u, v, float(rng.uniform(-math.pi, math.pi)))
    pose_at = moving(pose0, rng) if cls in ("motion", "all") else (lambda t, p=pose0: p)
    formation = ImageFormation(led_gain=gain, ambient_dn=ambient, read_noise_dn=noise,
                               blur_sigma_px=blur, fine_blur=FINE_BLUR)
    cond.update(noise=noise, ambient=ambient, blur=blur, gain=gain)
    return Frame(cls, camera, leds, led, pose_at, formation, cond)


def truth(frame: Frame, led: Led) -> tuple[float, float, float, bool]:
    """(u, v, radius_px, fully visible) of ``led`` at the time its centre row was exposed."""
    cam = frame.camera
    t = 0.0
    for _ in range(8):
        p = project_led(cam, led, frame.pose_at(t))
        if not math.isfinite(p.v):
            return math.nan, math.nan, math.nan, False
        t = max(p.v, 0.0) * cam.row_time_s + 0.5 * cam.exposure_s
    return p.u, p.v, p.radius_px, p.fully_visible


def run_frame(frame: Frame, rng: np.random.Generator, settings: FrontEndSettings) -> list[dict]:
    """Render, detect, and score one frame: a row per fully visible LED (the frame's own LED
    first, even if not fully visible) and one per detection that matches none."""
    phases = {led.id: float(rng.uniform(0.0, 1.0 / led.frequency_hz))
              for led in frame.leds.values()}
    grey = render_image(frame.camera, list(frame.leds.values()), frame.pose_at, phases,
                        frame.formation, rng)
    t0, c0 = time.perf_counter(), time.thread_time()
    found = detect_leds(grey, frame.camera, frame.leds, settings)
    timing = {"wall_s": time.perf_counter() - t0, "cpu_s": time.thread_time() - c0}
    rows, matched = [], set()
    for led in frame.leds.values():
        u, v, r, visible = truth(frame, led)
        if led is not frame.led and not visible:
            continue
        period = 1.0 / (led.frequency_hz * frame.camera.row_time_s)
        match = [k for k, d in enumerate(found) if math.hypot(d.u - u, d.v - v) < 0.5 * r]
        matched.update(match)
        d = found[match[0]] if match else None
        rows.append({"cls": frame.cls, "led": led.id, "visible": visible, "u_true": u,
                     "v_true": v, "r_true": r, "periods_across": 2.0 * r / period,
                     "found": d is not None, "id": d.led_id if d else -1,
                     "du": d.u - u if d else math.nan, "dv": d.v - v if d else math.nan,
                     "dr": d.radius_px - r if d else math.nan, "false_positive": False,
                     **frame.conditions, **timing})
        timing = {"wall_s": math.nan, "cpu_s": math.nan}  # one time per frame
    for k, d in enumerate(found):
        if k not in matched:
            rows.append({"cls": frame.cls, "led": 0, "visible": False, "false_positive": True,
                         "id": d.led_id, "u": d.u, "v": d.v, **frame.conditions, **timing})
    return rows


def summarise(rows: list[dict]) -> dict:
    """Scores of a set of frames (fully visible LEDs only)."""
    vis = [r for r in rows if r["visible"]]
    fps = [r for r in rows if r["false_positive"]]
    found = [r for r in vis if r["found"]]
    dec = [r for r in found if r["id"] > 0]
    wrong = sum(1 for r in dec if r["id"] != r["led"]) + sum(1 for r in fps if r["id"] > 0)
    three = [r for r in vis if r["periods_across"] >= 3.0]
    three_ok = [r for r in three if r["id"] == r["led"]]
    err2 = np.array([r["du"] ** 2 + r["dv"] ** 2 for r in found])
    dr = np.array([r["dr"] for r in found])
    wall = np.array([r["wall_s"] for r in rows if math.isfinite(r["wall_s"])]) * 1e3
    cpu = np.array([r["cpu_s"] for r in rows if math.isfinite(r["cpu_s"])]) * 1e3

    def stat(x: np.ndarray, f: Callable) -> float:
        return float(f(x)) if x.size else math.nan

    return {
        "frames": len(rows), "visible": len(vis), "detected": len(found), "decoded": len(dec),
        "wrong_ids": wrong, "false_positives": len(fps),
        "decoded_rate": len(dec) / len(vis) if vis else math.nan,
        "spans_3_periods": len(three),
        "decoded_rate_3_periods": len(three_ok) / len(three) if three else math.nan,
        "centre_rms_px": stat(err2, lambda x: math.sqrt(x.mean())),
        "centre_max_px": stat(err2, lambda x: math.sqrt(x.max())),
        "radius_bias_px": stat(dr, np.mean), "radius_rms_px": stat(dr, lambda x:
                                                                   math.sqrt((x**2).mean())),
        "ms_median": stat(wall, np.median), "ms_p90": stat(wall, lambda x: np.percentile(x, 90)),
        "cpu_ms_median": stat(cpu, np.median),
    }


def by_condition(rows: list[dict], key: str) -> dict:
    """summarise() of the rows grouped by one condition."""
    values = sorted({r[key] for r in rows if key in r})
    return {f"{key}={v}": summarise([r for r in rows if r.get(key) == v]) for v in values}


def report(results: dict) -> str:
    """A table of the main scores, one line per class."""
    head = (f"{'class':10s} {'vis':>5s} {'fp':>3s} {'wrong':>5s} {'dec%':>7s} {'n>=3':>5s} "
            f"{'dec%>=3':>8s} "
            f"{'c.rms':>6s} {'c.max':>6s} {'r.bias':>7s} {'r.rms':>6s} {'ms.med':>7s} "
            f"{'ms.p90':>7s} {'cpu.med':>7s}")
    lines = [head]
    for name, s in results["classes"].items():
        lines.append(
            f"{name:10s} {s['visible']:5d} {s['false_positives']:3d} {s['wrong_ids']:5d} "
            f"{100 * s['decoded_rate']:7.2f} "
            f"{s['spans_3_periods']:5d} {100 * s['decoded_rate_3_periods']:8.2f} "
            f"{s['centre_rms_px']:6.3f} {s['centre_max_px']:6.3f} {s['radius_bias_px']:+7.3f} "
            f"{s['radius_rms_px']:6.3f} {s['ms_median']:7.2f} {s['ms_p90']:7.2f} "
            f"{s['cpu_ms_median']:7.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400, help="frames per class (default 400)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=REPO / "bench_out" / "frontend_cameras.json")
    ap.add_argument("--quick", action="store_true", help="60 frames per class")
    ap.add_argument("--classes", default=",".join(CLASSES), help="comma-separated subset")
    args = ap.parse_args(argv)
    frames = 60 if args.quick else args.frames
    cv2.setNumThreads(1)
    scenario = load_scenario(REPO / "graphs" / "paper_two_robot.toml")
    base, paper_leds = scenario.robots[0].camera, dict(scenario.leds)
    rng = np.random.default_rng(args.seed)
    settings = FrontEndSettings()
    rows: list[dict] = []
    for cls in args.classes.split(","):
        for i in range(frames):
            rows.extend(run_frame(make_frame(cls, base, paper_leds, i, rng), rng, settings))
        print(f"  {cls}: {frames} frames", file=sys.stderr)
    results = {
        "classes": {**{c: summarise([r for r in rows if r["cls"] == c])
                       for c in args.classes.split(",")}, "overall": summarise(rows)},
        "by_condition": {c: {k: by_condition([r for r in rows if r["cls"] == c], k)
                             for k in ("blur", "noise", "gain")}
                         for c in args.classes.split(",")},
        "failures": [r for r in rows if r["id"] != r["led"]][:80],
        "command": "python tools/bench_frontend_cameras.py " + " ".join(argv or sys.argv[1:]),
    }
    print(report(results))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
