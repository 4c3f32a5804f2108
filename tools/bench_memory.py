"""Peak memory of ``vo-mrcl online`` (the streaming estimator, default fixed lag): 6 vs 60 minutes.

Simulates two 2-robot detection-only logs of the paper's layout (moving protocol, odometry and
ground truth at 30 Hz, LEDs at 10 Hz; ``vo-mrcl simulate``), then runs ``vo-mrcl online LOG
--no-figures`` on each in its own process and reports its peak resident memory (``os.wait4``,
the child's own) and wall time, and the same for a plain read of the log
(``LogReader.records()``). Flat memory means the 60-minute peak is close to the 6-minute one
(goal: <= 1.2x). The TUM files are written as the poses come; what still grows is what the
report and ``estimates.mcap`` are made of at the end (about 100 bytes a pose and 50 a
ground-truth sample). ``--baseline DIR``: the same online runs with another checkout's
``vo_mrcl`` (e.g. ``git worktree add DIR COMMIT``), each beside this one's on the same logs,
for a before / after in one run.

    python tools/bench_memory.py [--minutes 6 60] [--workdir DIR --reuse] [--baseline DIR]
                                 [--out bench_out/memory.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "graphs" / "paper_two_robot.toml"
CLI = [sys.executable, "-m", "vo_mrcl.cli", "--quiet"]


def run_child(args: list[str], tree: Path | None = None) -> dict[str, object]:
    """Run ``args`` (with ``tree``'s ``vo_mrcl`` first on the path if given); its wall time,
    its own peak RSS (MiB) and the last line it printed."""
    env = None
    if tree is not None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(tree), *filter(None, [os.environ.get("PYTHONPATH")])])}
    start = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, text=True, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - start
        out.seek(0)
        lines = out.read().strip().splitlines()
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"{' '.join(args)} failed ({code}):\n" + "\n".join(lines[-20:]))
    return {"seconds": round(seconds, 2), "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
            "line": (lines or [""])[-1][:300]}


def read_log(path: str) -> None:
    """Child process: stream every record, print the count as JSON."""
    from vo_mrcl.logio import LogReader

    with LogReader(path) as log:
        n = sum(1 for _ in log.records())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"records": n, "peak_rss_mib": peak}))


def bench(work: Path, minutes: float, reuse: bool, baseline: Path | None) -> dict[str, object]:
    log = work / f"paper_moving_{minutes:g}min.mcap"
    if not (reuse and log.is_file()):
        run_child([*CLI, "simulate", str(SCENARIO), "--out", str(log), "--protocol", "moving",
                   "--duration", str(minutes * 60), "--seed", "1", "--detections-only",
                   "--force"])
    read = run_child([sys.executable, __file__, "--read", str(log)])
    online = run_child([*CLI, "online", str(log), "--out", str(work / f"online_{minutes:g}"),
                        "--force", "--no-figures"], ROOT)
    row = {"minutes": minutes, "log_mib": round(log.stat().st_size / 2**20, 1),
           "read_peak_mib": read["peak_rss_mib"], "read_s": read["seconds"],
           "online_peak_mib": online["peak_rss_mib"], "online_s": online["seconds"],
           "online_line": online["line"]}
    line = (f"{minutes:5g} min: log {row['log_mib']} MiB; read peak {row['read_peak_mib']} MiB "
            f"({row['read_s']} s); online peak {row['online_peak_mib']} MiB "
            f"({row['online_s']} s)")
    if baseline is not None:
        base = run_child([*CLI, "online", str(log), "--out",
                          str(work / f"baseline_{minutes:g}"), "--force", "--no-figures"],
                         baseline)
        row.update({"baseline_peak_mib": base["peak_rss_mib"], "baseline_s": base["seconds"]})
        line += f"; baseline online peak {base['peak_rss_mib']} MiB ({base['seconds']} s)"
    print(line, flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench_out/memory.json"))
    parser.add_argument("--minutes", type=float, nargs=2, default=(6.0, 60.0))
    parser.add_argument("--workdir", type=Path, help="Keep the logs and outputs here.")
    parser.add_argument("--reuse", action="store_true", help="Reuse logs in --workdir.")
    parser.add_argument("--baseline", type=Path,
                        help="Another checkout whose online runs beside this one's.")
    args = parser.parse_args()
    if args.baseline is not None and not (args.baseline / "vo_mrcl" / "cli.py").is_file():
        parser.error(f"--baseline {args.baseline}: no vo_mrcl/cli.py there; give a checkout")
    with tempfile.TemporaryDirectory() as tmp:
        work = args.workdir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = [bench(work, m, args.reuse, args.baseline) for m in args.minutes]
    keys = ["read_peak_mib", "online_peak_mib"] + (["baseline_peak_mib"] if args.baseline
                                                   else [])
    ratios = {k: rows[-1][k] / rows[0][k] for k in keys}
    base = (f", baseline online {ratios['baseline_peak_mib']:.3f}" if args.baseline else "")
    print(f"peak RSS ratio {args.minutes[1]:g} / {args.minutes[0]:g} min: online "
          f"{ratios['online_peak_mib']:.3f}{base}, read {ratios['read_peak_mib']:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"runs": rows, "peak_ratio": ratios}, indent=2))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--read":
        read_log(sys.argv[2])
    else:
        main()
