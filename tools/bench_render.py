"""Measure the simulator's image rendering: median time per frame, PNG encode time and size.

Usage: python tools/bench_render.py [--frames N] [--scenario graphs/paper_two_robot.toml]
Renders frames of robot1 turning and driving under LED 3 (rolling shutter with per-row poses),
with the scenario's [simulation] image settings, and prints medians measured in one run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from vo_mrcl.render import ImageFormation, render_image
from vo_mrcl.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--scenario", type=Path, default=ROOT / "graphs" / "paper_two_robot.toml")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    camera = scenario.robots[0].camera
    leds = list(scenario.leds.values())
    formation = ImageFormation.from_settings(scenario.simulation)
    rng = np.random.default_rng(0)
    render_ms, encode_ms, sizes = [], [], []
    for i in range(args.frames):
        start = np.array([0.3 + 0.01 * i, 1.6, 0.1 * i])

        def pose_at(t: float, start: np.ndarray = start) -> np.ndarray:
            return start + np.array([0.2 * t, 0.0, 1.0 * t])

        t0 = time.perf_counter()
        img = render_image(camera, leds, pose_at, {3: 1e-4 * i}, formation, rng)
        t1 = time.perf_counter()
        ok, buf = cv2.imencode(".png", img,
                               [cv2.IMWRITE_PNG_COMPRESSION, scenario.simulation.png_compression])
        t2 = time.perf_counter()
        assert ok
        render_ms.append(1e3 * (t1 - t0))
        encode_ms.append(1e3 * (t2 - t1))
        sizes.append(len(buf))
    print(f"{args.scenario.name}: {camera.width}x{camera.height}, {args.frames} frames")
    print(f"render median {statistics.median(render_ms):.1f} ms "
          f"(min {min(render_ms):.1f}, max {max(render_ms):.1f})")
    print(f"png level {scenario.simulation.png_compression}: median "
          f"{statistics.median(encode_ms):.1f} ms, {statistics.median(sizes) / 1e3:.1f} KB")


if __name__ == "__main__":
    main()
