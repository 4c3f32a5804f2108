"""Load test: long logs through the real jobs, wall time and peak memory of each process.

Simulates (``vo-mrcl simulate``, moving protocol) a 2-robot detection-only log of
``--detection-minutes`` (default 60) and an image log of ``--image-minutes`` (default 10, the
low-noise image settings of graphs/paper_two_robot_sample.toml), plus short versions of each
(a tenth as long) to show that memory does not grow with log length beyond the outputs. Each
log then goes through ``vo-mrcl smooth`` (graph, closed-form) and ``vo-mrcl online --fixed-lag
3``, every job in its own process; the peak resident set size of each process comes from
``os.wait4`` (per child, unlike RUSAGE_CHILDREN which keeps the maximum over all children).

    python tools/bench_load.py [--detection-minutes 60] [--image-minutes 10]
                               [--image-short-minutes M] [--skip-images] [--skip-detections]
                               [--workdir DIR --reuse] [--out bench_out/load.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DETECTION_SCENARIO = ROOT / "graphs" / "paper_two_robot.toml"
IMAGE_SCENARIO = ROOT / "graphs" / "paper_two_robot_sample.toml"
CLI = [sys.executable, "-m", "vo_mrcl.cli", "--quiet"]


def run_wait4(args: list[str], label: str) -> dict[str, object]:
    """As :func:`run`, reaping the child with ``os.wait4`` to get its own peak RSS."""
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([*CLI, *args], stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        elapsed = time.perf_counter() - start
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    row: dict[str, object] = {"job": label, "seconds": round(elapsed, 2),
                              "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
                              "exit": proc.returncode,
                              "line": (stdout.strip().splitlines() or [""])[-1][:200]}
    if proc.returncode != 0:
        row["stderr"] = stderr.strip()[-500:]
    return row


def bench_log(work: Path, name: str, scenario: Path, minutes: float, detections_only: bool,
              reuse: bool = False) -> list[dict[str, object]]:
    log = work / f"{name}.mcap"
    sim = ["simulate", str(scenario), "--out", str(log), "--protocol", "moving",
           "--duration", str(minutes * 60), "--seed", "1", "--force"]
    if detections_only:
        sim.append("--detections-only")
    rows: list[dict[str, object]] = []
    if not (reuse and log.is_file()):
        rows.append(run_wait4(sim, f"{name}: simulate"))
        rows[-1]["log_mib"] = round(log.stat().st_size / 2**20, 1) if log.exists() else None
        print(json.dumps(rows[-1]), flush=True)
    jobs = {
        "smooth graph": ["smooth", str(log), "--out", str(work / f"{name}_graph"),
                         "--method", "graph", "--force", "--no-figures"],
        "smooth closed-form": ["smooth", str(log), "--out", str(work / f"{name}_cf"),
                               "--method", "closed-form", "--force", "--no-figures"],
        "online --fixed-lag 3": ["online", str(log), "--out", str(work / f"{name}_online"),
                                 "--fixed-lag", "3", "--force", "--no-figures"],
    }
    for label, args in jobs.items():
        row = run_wait4(args, f"{name}: {label}")
        out_dir = Path(args[3])
        if out_dir.is_dir():
            row["output_mib"] = round(sum(p.stat().st_size for p in out_dir.rglob("*")
                                          if p.is_file()) / 2**20, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detection-minutes", type=float, default=60.0)
    parser.add_argument("--image-minutes", type=float, default=10.0)
    parser.add_argument("--image-short-minutes", type=float, default=None,
                        help="The short image log (default: a tenth of --image-minutes).")
    parser.add_argument("--reuse", action="store_true",
                        help="Keep logs already simulated in --workdir.")
    parser.add_argument("--skip-images", action="store_true")
    parser.add_argument("--skip-detections", action="store_true")
    parser.add_argument("--workdir", type=Path, default=None,
                        help="Keep the logs and outputs here (default: a temporary folder).")
    parser.add_argument("--out", type=Path, default=None, help="Also write the rows as JSON.")
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="vo_mrcl_load_"))
    work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, object]] = []
    try:
        if not args.skip_detections:
            for minutes in (args.detection_minutes / 10, args.detection_minutes):
                rows += bench_log(work, f"detections_{minutes:g}min", DETECTION_SCENARIO,
                                  minutes, True, args.reuse)
        if not args.skip_images:
            short = args.image_short_minutes
            for minutes in (args.image_minutes / 10 if short is None else short,
                            args.image_minutes):
                rows += bench_log(work, f"images_{minutes:g}min", IMAGE_SCENARIO, minutes,
                                  False, args.reuse)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"{'job':48s} {'s':>8s} {'peak MiB':>9s} {'out MiB':>8s} exit")
    for r in rows:
        print(f"{r['job']!s:48s} {r['seconds']!s:>8s} {r['peak_rss_mib']!s:>9s} "
              f"{r.get('output_mib', r.get('log_mib', ''))!s:>8s} {r['exit']}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
