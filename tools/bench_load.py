"""Load test: long logs through the real jobs, wall time and peak memory of each process.

Simulates (``vo-mrcl simulate``, moving protocol) a 2-robot detection-only log of
``--detection-minutes`` (default 60) and an image log of ``--image-minutes`` (default 10, the
low-noise image settings of graphs/paper_two_robot_sample.toml), plus short versions of each
(a tenth as long) to show that memory does not grow with log length beyond the outputs. Each
log then goes through ``vo-mrcl smooth`` (graph, closed-form) and ``vo-mrcl online`` (the
streaming estimator, default fixed lag), every job in its own process; the peak resident set
size of each process comes from ``os.wait4`` (per child, unlike RUSAGE_CHILDREN which keeps
the maximum over all children).

``--latency LOG...`` instead runs the default ``vo-mrcl online`` on each given log and prints
its update latency (p50, p99) over the whole run and in its first and last minute (flat:
last / first <= 1.5).

``--stages`` also runs each detection log's jobs stage by stage in one process (read, estimate,
write; Linux: the peak of each stage from VmHWM, reset between stages) and prints the growth
from the short to the long log per pose (KiB/pose) of each stage.

    python tools/bench_load.py [--detection-minutes 60] [--image-minutes 10]
                               [--image-short-minutes M] [--skip-images] [--skip-detections]
                               [--stages] [--workdir DIR --reuse] [--out bench_out/load.json]
    python tools/bench_load.py --latency LOG [LOG ...]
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


STAGE_METHODS = ("closed-form", "graph", "online")


def _vm_mib() -> dict[str, float]:
    """VmRSS and VmHWM (peak since the last reset) of this process, MiB."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) / 1024
    return out


def stage_child(log: Path, method: str) -> None:
    """Child process of --stages: one job stage by stage, a JSON line of MiB per stage."""
    import gc

    from vo_mrcl.outputs import write_output_dir
    from vo_mrcl.pipeline import estimate_timed, read_observations, resolve_scenario

    if method == "online":
        from vo_mrcl.pipeline import stream_log
    elif method == "graph":
        import vo_mrcl.batch  # noqa: F401 - its imports (GTSAM) are not the estimate's memory
    row: dict[str, object] = {"log": log.name, "method": method}

    def mark(stage: str) -> None:
        gc.collect()
        vm = _vm_mib()
        row[f"{stage}_peak_mib"] = round(vm["VmHWM"], 1)
        row[f"{stage}_after_mib"] = round(vm["VmRSS"], 1)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS: the next peak is the next stage's

    scenario = resolve_scenario(log, None)
    mark("start")
    online = None
    if method == "online":  # reading and estimating are one stream: all in "estimate"
        mark("read")
        smoothed, online, truth, _ = stream_log(log, scenario, None, 0.5, None)
        results = [smoothed]
        leds = 0
    else:
        observations, _ = read_observations(log, scenario)
        mark("read")
        results = [estimate_timed(observations, method)]
        truth = observations.ground_truth
        leds = sum(len(r.leds) for r in observations.robots.values())
    mark("estimate")
    with tempfile.TemporaryDirectory() as tmp:
        write_output_dir(Path(tmp) / "out", results, truth=truth,
                         scenario=scenario, settings={"command": "bench_load"}, online=online,
                         inputs=[log], figures=False)
        mark("write")
    row["poses"] = sum(len(r.trajectory) for r in results[0].robots.values())
    if leds:
        row["leds"] = leds
    print(json.dumps(row), flush=True)


def bench_stages(logs: list[Path]) -> list[dict[str, object]]:
    """--stages: every method on every log, each in its own process."""
    rows = []
    for log in logs:
        for method in STAGE_METHODS:
            out = subprocess.run([sys.executable, __file__, "--stage-child", str(log), method],
                                 capture_output=True, text=True)
            if out.returncode != 0:
                rows.append({"log": log.name, "method": method, "exit": out.returncode,
                             "stderr": out.stderr.strip()[-500:]})
            else:
                rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), flush=True)
    return rows


def print_stages(rows: list[dict[str, object]]) -> None:
    """Peak above the previous stage's end, MiB, and its growth short -> long log per pose."""
    stages = ("read", "estimate", "write")
    prev = {"read": "start", "estimate": "read", "write": "estimate"}
    print(f"{'log':24s} {'method':12s} {'poses':>6s} "
          + " ".join(f"{s + ' MiB':>12s}" for s in stages))
    by_method: dict[str, list[dict[str, object]]] = {}
    for r in rows:
        if "poses" not in r:
            continue
        by_method.setdefault(str(r["method"]), []).append(r)
        cost = [float(r[f"{s}_peak_mib"]) - float(r[f"{prev[s]}_after_mib"]) for s in stages]
        print(f"{r['log']!s:24s} {r['method']!s:12s} {r['poses']!s:>6s} "
              + " ".join(f"{c:12.1f}" for c in cost))
    print("growth per pose, short -> long log (KiB/pose of the stage's peak above its start):")
    for method, pair in by_method.items():
        if len(pair) < 2:
            continue
        a, b = pair[0], pair[-1]
        dn = int(str(b["poses"])) - int(str(a["poses"]))
        if dn <= 0:
            continue
        per = []
        for s in stages:
            ca = float(a[f"{s}_peak_mib"]) - float(a[f"{prev[s]}_after_mib"])
            cb = float(b[f"{s}_peak_mib"]) - float(b[f"{prev[s]}_after_mib"])
            per.append(f"{s} {(cb - ca) * 1024 / dn:.2f}")
        total = (max(float(b[f"{s}_peak_mib"]) for s in stages)
                 - max(float(a[f"{s}_peak_mib"]) for s in stages))
        print(f"  {method:12s} {', '.join(per)}; process peak {total * 1024 / dn:.2f}")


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
        "online": ["online", str(log), "--out", str(work / f"{name}_online"), "--force",
                   "--no-figures"],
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


def bench_latency(logs: list[Path], out: Path | None) -> None:
    """--latency: the default ``vo-mrcl online`` on each log, its update latency overall and
    in the first and last minute, from its estimates.json."""
    rows = []
    for log in logs:
        with tempfile.TemporaryDirectory() as tmp:
            run = run_wait4(["online", str(log), "--out", f"{tmp}/out", "--no-figures"],
                            f"{log.name}: online")
            if run["exit"] != 0:
                raise SystemExit(f"{log}: online failed: {run.get('stderr')}")
            info = json.loads(Path(f"{tmp}/out/estimates.json").read_text())["methods"][0]["info"]
            report = json.loads(Path(f"{tmp}/out/report.json").read_text())["methods"]
        mean_cm = {m["method"]: {name: round(r["stats"]["mean_m"] * 100, 2)
                                 for name, r in m["robots"].items() if r.get("stats")}
                   for m in report}
        ms = {k[:-2] + "_ms": round(v * 1e3, 3) for k, v in info.items()
              if k.startswith("latency_") and k.endswith("_s")}
        row = {"log": log.name, "updates": info["updates"], **ms,
               "p50_last_over_first": round(ms["latency_last_minute_p50_ms"]
                                            / ms["latency_first_minute_p50_ms"], 2),
               "p99_last_over_first": round(ms["latency_last_minute_p99_ms"]
                                            / ms["latency_first_minute_p99_ms"], 2),
               "seconds": run["seconds"], "peak_rss_mib": run["peak_rss_mib"],
               "mean_cm": mean_cm}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rows, indent=2) + "\n")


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
    parser.add_argument("--stages", action="store_true",
                        help="Also measure the detection logs stage by stage (Linux).")
    parser.add_argument("--stage-child", nargs=2, metavar=("LOG", "METHOD"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=None, help="Also write the rows as JSON.")
    parser.add_argument("--latency", type=Path, nargs="+", metavar="LOG",
                        help="Only measure the default online's update latency on these logs.")
    args = parser.parse_args()
    if args.latency:
        bench_latency(args.latency, args.out)
        return
    if args.stage_child:
        stage_child(Path(args.stage_child[0]), args.stage_child[1])
        return
    work = args.workdir or Path(tempfile.mkdtemp(prefix="vo_mrcl_load_"))
    work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, object]] = []
    stage_rows: list[dict[str, object]] = []
    try:
        if not args.skip_detections:
            logs = []
            for minutes in (args.detection_minutes / 10, args.detection_minutes):
                rows += bench_log(work, f"detections_{minutes:g}min", DETECTION_SCENARIO,
                                  minutes, True, args.reuse)
                logs.append(work / f"detections_{minutes:g}min.mcap")
            if args.stages:
                stage_rows = bench_stages(logs)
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
    if stage_rows:
        print_stages(stage_rows)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows + stage_rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
