"""Peak memory of streaming a detection-only log: 6 minutes vs 60 minutes, same rates.

Writes two logs (2 robots, odometry and ground truth at 30 Hz, one LED observation at 10 Hz),
then reads each in a fresh process with ``LogReader.records()`` and reports the peak resident
memory and the read rate. Flat memory means the 60-minute peak is close to the 6-minute one.

    python tools/bench_memory.py [--out bench_out/memory.json]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ODOM_HZ = 30
LED_HZ = 10


def write_log(path: Path, minutes: float) -> int:
    from vo_mrcl.logio import LogWriter
    from vo_mrcl.records import GroundTruth, LedObservation, Odometry

    count = 0
    n = int(minutes * 60 * ODOM_HZ)
    with LogWriter(path, overwrite=True) as log:
        for i in range(n):
            t = 1_000_000_000 + i * (1_000_000_000 // ODOM_HZ)
            for k, robot in enumerate(("robot1", "robot2")):
                a = 0.01 * i + k
                log.write(Odometry(robot, t, math.cos(a), math.sin(a), a % 3.0, 0.1, 0.1))
                log.write(GroundTruth(robot, t, (math.cos(a), math.sin(a), 0.0),
                                      (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))))
                count += 2
                if i % (ODOM_HZ // LED_HZ) == 0:
                    log.write(LedObservation(robot, t, 2, (3.0, 0.8, 2.7), (0.1, 0.2, 2.5),
                                             1000.0 + i % 7, 700.0, 90.0))
                    count += 1
    return count


def read_log(path: str) -> None:
    """Child process: stream every record, print peak RSS (MiB) and seconds as JSON."""
    from vo_mrcl.logio import LogReader

    start = time.perf_counter()
    n = 0
    with LogReader(path) as log:
        for _ in log.records():
            n += 1
    elapsed = time.perf_counter() - start
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"records": n, "seconds": elapsed, "peak_rss_mib": peak_mib}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench_out/memory.json"))
    parser.add_argument("--minutes", type=float, nargs=2, default=(6.0, 60.0))
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for minutes in args.minutes:
            path = Path(tmp) / f"log_{minutes:g}min.mcap"
            t0 = time.perf_counter()
            messages = write_log(path, minutes)
            write_s = time.perf_counter() - t0
            out = subprocess.run([sys.executable, __file__, "--read", str(path)],
                                 check=True, capture_output=True, text=True).stdout
            row = {"minutes": minutes, "messages": messages,
                   "file_mib": path.stat().st_size / 2**20, "write_s": write_s,
                   **json.loads(out)}
            row["records_per_s"] = row["records"] / row["seconds"]
            results.append(row)
            print(f"{minutes:5.0f} min: {messages} messages, {row['file_mib']:.1f} MiB, "
                  f"read {row['seconds']:.1f} s ({row['records_per_s']:.0f} rec/s), "
                  f"peak RSS {row['peak_rss_mib']:.1f} MiB")
    ratio = results[-1]["peak_rss_mib"] / results[0]["peak_rss_mib"]
    print(f"peak RSS ratio {args.minutes[1]:g} min / {args.minutes[0]:g} min: {ratio:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"runs": results, "peak_ratio": ratio}, indent=2))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--read":
        read_log(sys.argv[2])
    else:
        main()
