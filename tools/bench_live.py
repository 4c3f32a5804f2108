"""Benchmark of ``vo-mrcl live`` (issue 15): N robots (odometry 30 Hz + LED 10 Hz each) in real
time over Zenoh on loopback, ``live`` in its own process.

    python tools/bench_live.py --out bench_out [--robots 10] [--seconds 60] [--cache DIR]
                               [--no-estimator] [--images]

The fleet is graphs/large_room.toml's room with N robots (tools/bench_graph.py's room_toml),
simulated once (detection-only, cached). This process plays it as the robots would: one Zenoh
session per robot, each message published at its log time (re-paced to the wall clock), the
publication time of every odometry message kept. ``live`` answers each odometry message with
an estimate stamped like it; the end-to-end latency is the estimate's arrival here minus that
odometry message's publication (one clock: same machine). Without an estimator
(``--no-estimator``, or a build without vo_mrcl.streaming) there are no estimates, and the
figure reported is live's own publication-to-handled latency from its status.
"Nothing dropped": every message published was handled by live (its status counts, once its
queue has drained after the play) and the loop dropped nothing. ``--images``: the cameras'
images instead of LED observations, detected by live's front-end workers; the latency from an
image's publication to its LEDs reaching the estimator is reported from live's status.
Writes OUT/bench_live.json and OUT/bench_live.md.
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from bench_graph import ROAMING, make_log, room_toml  # noqa: E402
from machine import machine, write_results  # noqa: E402
from mcap_ros2._dynamic import generate_dynamic  # noqa: E402

from vo_mrcl.logio import LogReader  # noqa: E402
from vo_mrcl.ros2_zenoh import Received, RosNode, open_node  # noqa: E402
from vo_mrcl.schemas import schema_text  # noqa: E402

_STAMP = struct.Struct("<iI")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stamp_of(payload: bytes) -> int:
    sec, nanosec = _STAMP.unpack_from(payload, 4)
    return sec * 1_000_000_000 + nanosec


class Fleet:
    """The robots: one session each, publishing their topics of the log at log-time pace."""

    def __init__(self, log: Path, robots: list[str], endpoint: str, images: bool) -> None:
        self.log, self.robots = log, robots
        self.nodes = {r: open_node(f"{r}_driver", [endpoint], [], None) for r in robots}
        self.publishers = {}
        for r, node in self.nodes.items():
            self.publishers[f"/{r}/odom"] = node.publisher(f"/{r}/odom", "nav_msgs/msg/Odometry")
            if images:
                topic = f"/{r}/camera/image_raw/compressed"
                self.publishers[topic] = node.publisher(topic,
                                                        "sensor_msgs/msg/CompressedImage")
            else:
                self.publishers[f"/{r}/led"] = node.publisher(
                    f"/{r}/led", "vo_mrcl_msgs/msg/LedObservation")
        self.sent_ns: dict[tuple[str, int], int] = {}  # (robot, odometry stamp) -> publication
        self.published: dict[str, int] = {}
        self.lateness_s: list[float] = []

    def wait_for_live(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not all(p.has_subscribers() for p in self.publishers.values()):
            if time.monotonic() > deadline:
                raise SystemExit("live did not subscribe to every robot's topics in time")
            time.sleep(0.05)

    def play(self) -> None:
        topics = list(self.publishers)
        with LogReader(self.log) as reader:
            start, first = time.monotonic(), None
            for _, channel, message in reader.raw_messages(topics):
                first = message.log_time if first is None else first
                due = start + (message.log_time - first) / 1e9
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                self.lateness_s.append(max(0.0, -wait))
                topic = channel.topic
                if topic.endswith("/odom"):
                    self.sent_ns[(topic.split("/")[1], stamp_of(message.data))] = time.time_ns()
                self.publishers[topic].put(message.data)
                self.published[topic] = self.published.get(topic, 0) + 1

    def close(self) -> None:
        for node in self.nodes.values():
            node.close()


def listen(node: RosNode, robots: list[str]) -> tuple[dict[str, list[tuple[int, int]]],
                                                       list[Received]]:
    """Estimates ((stamp, arrival) per robot) and statuses, as they arrive."""
    estimates: dict[str, list[tuple[int, int]]] = {r: [] for r in robots}
    statuses: list[Received] = []
    for r in robots:
        node.subscribe(f"/{r}/estimate", "geometry_msgs/msg/PoseWithCovarianceStamped",
                       lambda s, r=r: estimates[r].append((stamp_of(s.payload), s.arrival_ns)))
    node.subscribe("/vo_mrcl/status", "diagnostic_msgs/msg/DiagnosticArray", statuses.append)
    return estimates, statuses


def drained(statuses: list[Received], published: int, timeout_s: float
            ) -> dict[str, dict[str, str]]:
    """The first status after the play in which live has handled every message published and
    its queue is empty (or the last one within ``timeout_s``)."""
    seen = len(statuses)
    deadline = time.monotonic() + timeout_s
    status: dict[str, dict[str, str]] = {}
    while time.monotonic() < deadline:
        if len(statuses) > seen:
            seen = len(statuses)
            status = decode_status(statuses[-1])
            handled = sum(int(v) for robot, values in status.items() if robot != "vo_mrcl/live"
                          for k, v in values.items()
                          if k.endswith("_received") and not k.startswith("ground_truth"))
            if handled >= published and status["vo_mrcl/live"]["queue"] == "0":
                break
        time.sleep(0.1)
    return status


def decode_status(sample: Received) -> dict[str, dict[str, str]]:
    name = "diagnostic_msgs/msg/DiagnosticArray"
    message = generate_dynamic(name, schema_text("diagnostic_msgs/DiagnosticArray"))[name](
        sample.payload)
    return {s.name: {kv.key: kv.value for kv in s.values} for s in message.status}


def image_log(cache: Path, toml: str, robots: int, seconds: float) -> Path:
    """The room's robots with their cameras' images (PNG, the scenario's 2048 x 1536) at
    10 Hz and odometry at 30 Hz, no LED observations: the front end has to find them."""
    import dataclasses

    from vo_mrcl.scenario import parse_scenario
    from vo_mrcl.simulate import simulate

    path = cache / f"room_{robots}_{seconds:g}s_images.mcap"
    if not path.exists():
        sc = parse_scenario(toml, "bench_live")
        sc = dataclasses.replace(sc, simulation=dataclasses.replace(
            sc.simulation, **ROAMING, odom_rate_hz=30.0, camera_rate_hz=10.0))
        simulate(sc, path, protocol="moving", duration_s=seconds, overwrite=True)
    return path


def run(args: argparse.Namespace) -> dict:
    robots = [f"robot{k + 1}" for k in range(args.robots)]
    args.cache.mkdir(parents=True, exist_ok=True)
    toml = room_toml(args.robots)
    scenario = args.cache / f"room_{args.robots}.toml"
    scenario.write_text(toml)
    if args.images:
        log = image_log(args.cache, toml, args.robots, args.seconds)
    else:
        log = make_log(args.cache, f"room_{args.robots}_{args.seconds:g}s", toml, "moving",
                       args.seconds, **ROAMING, odom_rate_hz=30.0, camera_rate_hz=10.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "vo_mrcl.cli", "--quiet", "live", "--scenario", str(scenario),
           "--listen", endpoint] + (["--no-estimator"] if args.no_estimator else []) + (
           ["--images"] if args.images else [])
    live = subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        observer = open_node("bench_observer", [endpoint], [], None)
        estimates, statuses = listen(observer, robots)
        fleet = Fleet(log, robots, endpoint, args.images)
        fleet.wait_for_live(60)
        cpu0 = os.times()
        player = threading.Thread(target=fleet.play)
        player.start()
        player.join()
        cpu1 = os.times()
        end = time.monotonic()
        status = drained(statuses, sum(fleet.published.values()), args.drain_timeout)
        drain_s = time.monotonic() - end
        latencies = [(arrival - fleet.sent_ns[(r, stamp)]) / 1e6
                     for r, got in estimates.items() for stamp, arrival in got
                     if (r, stamp) in fleet.sent_ns]
        fleet.close()
        observer.close()
    finally:
        live.terminate()
        _, err = live.communicate(timeout=60)
    kinds = ("odom", "camera/image_raw/compressed") if args.images else ("odom", "led")
    received = {f"/{r}/{t}": int(status.get(f"vo_mrcl/{r}", {}).get(f"{t}_received", -1))
                for r in robots for t in kinds}
    own = status.get("vo_mrcl/live", {})
    return {
        "robots": args.robots, "seconds": args.seconds, "estimator": not args.no_estimator,
        "published": fleet.published, "received_by_live": received,
        "dropped": {t: n - received[t] for t, n in fleet.published.items()},
        "loop_dropped": int(own.get("dropped_overload", -1)),
        "estimates": sum(len(v) for v in estimates.values()),
        "backlog_drain_s": drain_s,
        "end_to_end_ms": percentiles(latencies),
        "live_publication_to_handled_ms": {k: float(own[k]) for k in
                                           ("latency_p50_ms", "latency_p99_ms") if k in own},
        "image_publication_to_leds_ms": {k: float(own[k]) for k in
                                         ("frontend_latency_p50_ms", "frontend_latency_p99_ms")
                                         if k in own},
        "images_dropped_by_busy_workers": {
            r: int(status.get(f"vo_mrcl/{r}", {}).get("camera/image_raw/compressed_dropped", 0))
            for r in robots} if args.images else {},
        "publisher_lateness_ms": percentiles([1000 * x for x in fleet.lateness_s]),
        "bench_process_cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
        "live_exit": live.returncode, "live_stderr_tail": err[-2000:],
        "machine": machine(),
    }


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    p = np.percentile(values, [50, 99, 100])
    return {"n": len(values), "p50": float(p[0]), "p99": float(p[1]), "max": float(p[2])}


def markdown(r: dict) -> str:
    e2e, own = r["end_to_end_ms"], r["live_publication_to_handled_ms"]
    inputs = "2048 x 1536 PNG images 10 Hz" if r["image_publication_to_leds_ms"] else "LED 10 Hz"
    lines = [f"# bench_live: {r['robots']} robots, {r['seconds']:g} s, odometry 30 Hz + "
             f"{inputs} each, loopback", "",
             f"- messages published: {sum(r['published'].values())}, not received by live: "
             f"{sum(r['dropped'].values())}, dropped by live's loop: {r['loop_dropped']}",
             f"- estimates received: {r['estimates']}; live caught up "
             f"{r['backlog_drain_s']:.1f} s after the last message"]
    if e2e:
        lines.append(f"- end to end (odometry publication -> estimate received): p50 "
                     f"{e2e['p50']:.2f} ms, p99 {e2e['p99']:.2f} ms, max {e2e['max']:.2f} ms")
    if own:
        lines.append(f"- live's publication -> handled: p50 {own.get('latency_p50_ms')} ms, "
                     f"p99 {own.get('latency_p99_ms')} ms")
    images = r["image_publication_to_leds_ms"]
    if images:
        lines.append(f"- images: publication -> LEDs found and fed: p50 "
                     f"{images['frontend_latency_p50_ms']:.1f} ms, p99 "
                     f"{images['frontend_latency_p99_ms']:.1f} ms; dropped by busy workers: "
                     f"{sum(r['images_dropped_by_busy_workers'].values())}")
    lines.append(f"- publisher behind schedule: p99 {r['publisher_lateness_ms'].get('p99', 0):.2f}"
                 " ms")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/vo_mrcl_bench_live"))
    parser.add_argument("--no-estimator", action="store_true")
    parser.add_argument("--images", action="store_true",
                        help="publish the cameras' images (2048 x 1536 PNG, 10 Hz) instead of "
                        "LED observations: live detects them in its front-end workers")
    parser.add_argument("--drain-timeout", type=float, default=120.0,
                        help="after the play, wait this long for live to catch up")
    args = parser.parse_args()
    if args.robots < 1 or args.seconds <= 0:
        print("error: --robots >= 1 and --seconds > 0", file=sys.stderr)
        raise SystemExit(2)
    results = run(args)
    text = markdown(results)
    write_results(args.out, "bench_live", results, text)
    print(text)


if __name__ == "__main__":
    main()
