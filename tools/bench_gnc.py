"""GNC against hard gates on the wrong-ID outlier logs (robust-estimation issue).

    python tools/bench_gnc.py --out bench_out/bench_gnc.json [--duration 180] [--seeds 3,4,5]
        [--fractions 0,0.08,0.2,0.4] [--repeat 3] [--wheel-error 0.01] [--losses tls,gm]
        [--inner-tol 1e-5] [--mu-step 1.4]

Logs: tools/bench.py's wrong-ID recipe (the in-memory simulator vo_mrcl.observation_sim, 2 robots
wandering near their LEDs, ``SMALL_NOISE`` odometry model), a share of the LED observations
given another map LED's id; ``--wheel-error``: both wheels' radii off, as in bench.py's other
in-memory rows, so that the odometry calibration matters. The simulator does not mark wrong
IDs: the same log is simulated again without them (they have their own random stream, so
every other number is identical) and an observation is wrong where the two ids differ.

Methods, all from the same seed (:func:`vo_mrcl.batch.seeded_problem`: EKF forward pass, with
closed-form poses where they agree):
- ``graph``: today's method (seed chi-square gate, robust kernel, residual re-gate at
  ``gate_sigma`` and odometry calibration between LM rounds);
- ``gnc-tls`` / ``gnc-gm``: every LED observation as a plain Gaussian factor (no gate, no
  kernel), ``gtsam.GncLMOptimizer`` with truncated least squares / Geman-McClure, inlier cost
  threshold 0.5 chi2(``gate_probability``, 2 dof), odometry and relative-pose factors known
  inliers; an observation is rejected when its weight is < 0.5;
- ``gnc-*+lm``: the GNC solution refined by LM on its inliers (Gaussian), with the graph's
  odometry calibration rounds (GNC alone fits no calibration).

Per log and method: mean / max horizontal error per robot (vo_mrcl.metrics), rejected
observations against the truly wrong ones (precision, recall), and the solve's wall time
(median of ``--repeat`` runs, the methods interleaved in each; the shared seeding is timed
apart). Prints Markdown tables and writes them with the figures to ``--out`` (JSON) and beside
it (.md).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import bench_graph as bg  # noqa: E402
from machine import machine  # noqa: E402

from vo_mrcl import gating  # noqa: E402
from vo_mrcl import observation_sim as gs  # noqa: E402
from vo_mrcl.batch import FINAL_TOL, results_from, seeded_problem, solve_problem  # noqa: E402
from vo_mrcl.estimates import Estimates, write_text_atomic  # noqa: E402
from vo_mrcl.graph import Problem  # noqa: E402
from vo_mrcl.metrics import pose_errors, stats_of_errors  # noqa: E402
from vo_mrcl.observations import Observations  # noqa: E402

LOSSES = {"tls": gtsam.GncLossType.TLS, "gm": gtsam.GncLossType.GM}
METHODS = ("graph", "gnc-tls", "gnc-tls+lm", "gnc-gm", "gnc-gm+lm")
REJECT_WEIGHT = 0.5  # a GNC weight below this: the observation is rejected


@dataclass(frozen=True)
class GncSettings:
    """GNC's knobs: the losses to run, the relative tolerance of its inner LM solves (default:
    the batch's final one) and the step of its control parameter mu (GTSAM's default 1.4)."""

    losses: tuple[str, ...] = ("tls", "gm")
    inner_tol: float = FINAL_TOL
    mu_step: float = 1.4


@dataclass
class Log:
    """One benchmark log and which (robot, u, v) pixel observations carry a wrong id."""

    label: str
    fraction: float
    seed: int
    obs: Observations
    true_id: dict[tuple[str, float, float], int]


def make_log(fraction: float, seed: int, duration_s: float, wheel_error: float = 0.0) -> Log:
    """tools/bench.py's wrong-ID log (2 robots; both wheels' radii off by ``wheel_error``),
    with the true id of every observation."""
    sc = gs.scenario(2)
    paths = gs.moving_paths(2, duration_s, seed=seed)
    wheels = [(wheel_error, wheel_error)] * 2
    obs = bg.with_noise(gs.simulate(sc, paths, seed=seed, wrong_id_fraction=fraction,
                                    wheel_errors=wheels), bg.SMALL_NOISE)
    clean = gs.simulate(sc, paths, seed=seed, wheel_errors=wheels) if fraction else obs
    true_id = {}
    for name, ro in clean.robots.items():
        bad = obs.robots[name].leds
        assert len(bad) == len(ro.leds)
        for o, b in zip(ro.leds, bad, strict=True):
            assert (o.stamp_ns, o.u, o.v) == (b.stamp_ns, b.u, b.v)  # same log but the ids
            true_id[(name, o.u, o.v)] = o.led_id
    return Log(f"{100 * fraction:.0f} % wrong, seed {seed}", fraction, seed, obs, true_id)


def wrong_rows(problem: Problem, log: Log) -> dict[str, np.ndarray]:
    """Per robot (M,): whether each LED measurement row of ``problem`` has a wrong id."""
    out = {}
    for name, r in problem.robots.items():
        m = r.leds
        assert np.all(m.kind == 0), "pixel observations only"
        true = np.array([log.true_id[(name, float(u), float(v))] for u, v in m.value], int)
        out[name] = true != m.led_id
    return out


# --- GNC ----------------------------------------------------------------------------------------


def gnc_graph(problem: Problem) -> tuple[gtsam.NonlinearFactorGraph, list[int],
                                         list[tuple[str, int]]]:
    """Every LED observation of the active robots as a Gaussian factor (no gate, no kernel),
    the odometry and relative-pose factors; (graph, known-inlier indices, (robot, row) of each
    LED factor, in graph order after the known inliers)."""
    g = gtsam.NonlinearFactorGraph()
    known: list[int] = []
    leds: list[tuple[str, int, gtsam.NonlinearFactor]] = []
    for r in problem.active:
        for f in problem.odometry_factors(r):
            known.append(g.size())
            g.add(f)
        rows = np.arange(len(r.leds))
        leds += [(r.name, int(i), f) for i, f in
                 zip(rows, problem.led_factors(r, rows, robust=False), strict=True)]
    for f in problem.link_factors():
        known.append(g.size())
        g.add(f)
    for _, _, f in leds:
        g.add(f)
    return g, known, [(name, i) for name, i, _ in leds]


def lm_params(problem: Problem) -> gtsam.LevenbergMarquardtParams:
    """The batch's final LM settings (tolerances of vo_mrcl.batch)."""
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(problem.settings.lm_max_iterations)
    p.setRelativeErrorTol(FINAL_TOL)
    p.setAbsoluteErrorTol(1e-9)
    return p


def estimates_of(problem: Problem, values: gtsam.Values, method: str, info: dict) -> Estimates:
    """Estimates of the active robots at ``values`` (LED activity in ``problem`` as set)."""
    solved = {r.name: (problem.poses_from(values, r), None) for r in problem.active}
    return Estimates(method, results_from(problem, solved), info)


def set_inliers(problem: Problem, slots: list[tuple[str, int]], weights: np.ndarray) -> None:
    """LED activity and rejected counts from GNC weights (rejected: weight < 0.5)."""
    for r in problem.active:
        r.leds.active = np.ones(len(r.leds), bool)
    for (name, row), w in zip(slots, weights, strict=True):
        problem.robots[name].leds.active[row] = w >= REJECT_WEIGHT
    for r in problem.active:
        r.rejected = int(np.sum(~r.leds.active))


def solve_gnc(problem: Problem, loss: gtsam.GncLossType, settings: GncSettings = GncSettings()
              ) -> tuple[Estimates, float, Estimates, float]:
    """GNC from the problem's seeds, then one LM on its inliers: (GNC estimates, seconds,
    refined estimates, seconds of the refinement alone)."""
    t0 = time.perf_counter()
    graph, known, slots = gnc_graph(problem)
    inner = lm_params(problem)
    inner.setRelativeErrorTol(settings.inner_tol)
    params = gtsam.GncLMParams(inner)
    params.setLossType(loss)
    params.setLambdaStep(settings.mu_step)  # the binding's name for GncParams::setMuStep
    params.setKnownInliers(known)
    opt = gtsam.GncLMOptimizer(graph, problem.values(problem.seeds), params)
    # GTSAM's factor error is 0.5 |r|^2 (whitened): half the chi-square quantile of 2 dof.
    opt.setInlierCostThresholds(0.5 * gating.chi2_threshold(problem.settings.gate_probability))
    values = opt.optimize()
    weights = np.asarray(opt.getWeights())[len(known):]
    set_inliers(problem, slots, weights)
    info = {"led_factors": len(slots), "weights_fractional": int(np.sum(
        (weights > 1e-3) & (weights < 1 - 1e-3)))}
    gnc = estimates_of(problem, values, "gnc", info)
    t1 = time.perf_counter()
    out = estimates_of(problem, refine(problem, values), "gnc+lm", info)
    return gnc, t1 - t0, out, time.perf_counter() - t1


def refine(problem: Problem, values: gtsam.Values) -> gtsam.Values:
    """LM on the active (inlier) LED observations, Gaussian, warm-started at ``values``, with
    the graph's odometry calibration rounds before it (the gates' place in
    :func:`vo_mrcl.batch.solve_tree` taken by GNC's weights)."""
    tree = problem.active
    for _ in range(max(0, problem.settings.calibration_rounds)):
        step = problem.joint_step(problem.graph(robust=False), values, tree)[0]
        for r, d in zip(tree, step, strict=True):
            r.calibration = r.calibration + d
        values = gtsam.LevenbergMarquardtOptimizer(problem.graph(robust=False), values,
                                                   lm_params(problem)).optimize()
    if problem.settings.calibration_rounds <= 0:
        values = gtsam.LevenbergMarquardtOptimizer(problem.graph(robust=False), values,
                                                   lm_params(problem)).optimize()
    return values


# --- one log --------------------------------------------------------------------------------------


def rejection(problem: Problem, wrong: dict[str, np.ndarray]) -> dict:
    """Rejected rows (LED inactive) against the wrong ones: counts, precision, recall."""
    rej = np.concatenate([~problem.robots[n].leds.active for n in wrong])
    bad = np.concatenate(list(wrong.values()))
    tp = int(np.sum(rej & bad))
    return {"rejected": int(rej.sum()), "wrong": int(bad.sum()), "true_rejections": tp,
            "observations": len(bad),
            "precision": tp / int(rej.sum()) if rej.sum() else None,
            "recall": tp / int(bad.sum()) if bad.sum() else None,
            "per_robot": {n: {"rejected": int(np.sum(~problem.robots[n].leds.active)),
                              "wrong": int(w.sum())} for n, w in wrong.items()}}


def accuracy(est: Estimates, obs: Observations) -> dict[str, dict]:
    """Per robot: status and mean / max horizontal error (m) against the ground truth."""
    out = {}
    for name, res in est.robots.items():
        row: dict = {"status": res.status}
        if res.status == "ok":
            s = stats_of_errors(pose_errors(res.trajectory, obs.ground_truth[name]))
            row.update({"mean_m": s.mean_m, "max_m": s.max_m, "n": s.n})
        out[name] = row
    return out


def timed(fn: Callable[[], object]) -> tuple[object, float]:
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def run_log(log: Log, repeat: int, settings: GncSettings = GncSettings()) -> dict:
    """Every method on ``log``, ``repeat`` times interleaved; figures of the first run, solve
    times as medians."""
    times: dict[str, list[float]] = {m: [] for m in (*METHODS, "seed")}
    rows: dict[str, dict] = {}
    for k in range(repeat):
        base, dt = timed(lambda: seeded_problem(log.obs))
        times["seed"].append(dt)
        wrong = wrong_rows(base, log)
        p = copy.deepcopy(base)
        est, dt = timed(lambda p=p: solve_problem(log.obs, p, covariances=False))
        times["graph"].append(dt)
        if k == 0:
            rows["graph"] = {"accuracy": accuracy(est, log.obs), **rejection(p, wrong)}
        for key in settings.losses:
            name = f"gnc-{key}"
            p = copy.deepcopy(base)
            try:
                gnc, dt, refined, dt_lm = solve_gnc(p, LOSSES[key], settings)
            except RuntimeError as err:  # reported in the table, not hidden
                rows.setdefault(name, {"error": str(err).strip().splitlines()[0]})
                rows.setdefault(name + "+lm", rows[name])
                continue
            times[name].append(dt)
            times[name + "+lm"].append(dt + dt_lm)
            if k == 0:
                rej = rejection(p, wrong)
                rows[name] = {"accuracy": accuracy(gnc, log.obs), **rej,
                              "weights_fractional": gnc.info["weights_fractional"]}
                rows[name + "+lm"] = {"accuracy": accuracy(refined, log.obs), **rej}
    for m, row in rows.items():
        row["solve_s"] = float(np.median(times[m])) if times[m] else None
    return {"label": log.label, "fraction": log.fraction, "seed": log.seed,
            "log_s": (log.obs.end_ns - log.obs.start_ns) * 1e-9,
            "seed_s": float(np.median(times["seed"])), "methods": rows}


# --- tables ---------------------------------------------------------------------------------------


def _mm(v: float | None) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{1e3 * v:.1f}"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def robot_cells(row: dict) -> list[str]:
    out = []
    for a in row["accuracy"].values():
        out.append(f"{_mm(a.get('mean_m'))} / {_mm(a.get('max_m'))}" if a["status"] == "ok"
                   else a["status"])
    return out


def per_log_table(logs: list[dict]) -> list[str]:
    L = ["| log | method | robot1 mean / max mm | robot2 mean / max mm | rejected / wrong | "
         "precision % | recall % | solve s |", "|---|---|---|---|---|---|---|---|"]
    for lg in logs:
        for m in METHODS:
            row = lg["methods"].get(m)
            if row is None:
                continue
            if "error" in row:
                L.append(f"| {lg['label']} | {m} | failed: {row['error'][:60]} | | | | | |")
                continue
            L.append(f"| {lg['label']} | {m} | " + " | ".join(robot_cells(row)) +
                     f" | {row['rejected']} / {row['wrong']} | {_pct(row['precision'])} | "
                     f"{_pct(row['recall'])} | {row['solve_s']:.2f} |")
    return L


def summary(logs: list[dict]) -> list[dict]:
    """Per fraction and method over the seeds: mean of the per-robot means, worst max,
    pooled precision / recall, median solve time."""
    out = []
    for frac in sorted({lg["fraction"] for lg in logs}):
        group = [lg for lg in logs if lg["fraction"] == frac]
        for m in METHODS:
            rows = [lg["methods"][m] for lg in group if "error" not in lg["methods"].get(
                m, {"error": ""})]
            if not rows:
                continue
            acc = [a for r in rows for a in r["accuracy"].values() if a["status"] == "ok"]
            unloc = sum(a["status"] != "ok" for r in rows for a in r["accuracy"].values())
            rej = sum(r["rejected"] for r in rows)
            bad = sum(r["wrong"] for r in rows)
            tp = sum(r["true_rejections"] for r in rows)
            out.append({"fraction": frac, "method": m, "logs": len(rows),
                        "failed": len(group) - len(rows), "unlocalized": unloc,
                        "mean_m": float(np.mean([a["mean_m"] for a in acc])) if acc else None,
                        "max_m": float(np.max([a["max_m"] for a in acc])) if acc else None,
                        "rejected": rej, "wrong": bad,
                        "precision": tp / rej if rej else None,
                        "recall": tp / bad if bad else None,
                        "solve_s": float(np.median([r["solve_s"] for r in rows]))})
    return out


def summary_table(rows: list[dict]) -> list[str]:
    L = ["| wrong IDs | method | logs | mean mm | worst max mm | rejected / wrong | "
         "precision % | recall % | median solve s |", "|---|---|---|---|---|---|---|---|---|"]
    for s in rows:
        fail = f" ({s['failed']} failed)" if s["failed"] else ""
        unloc = f" ({s['unlocalized']} unloc.)" if s["unlocalized"] else ""
        L.append(f"| {100 * s['fraction']:.0f} % | {s['method']} | {s['logs']}{fail}{unloc} | "
                 f"{_mm(s['mean_m'])} | {_mm(s['max_m'])} | {s['rejected']} / {s['wrong']} | "
                 f"{_pct(s['precision'])} | {_pct(s['recall'])} | {s['solve_s']:.2f} |")
    return L


def markdown(R: dict) -> str:
    m = R["machine"]
    seed_s = np.median([lg["seed_s"] for lg in R["logs"]])
    L = ["# GNC against hard gates (tools/bench_gnc.py)", "",
         f"{R['date']}, `{R['command']}`; {m['cpu_model']}, {m['cpus']} cores (load "
         f"{m['loadavg_start'][0]:.2f} at start, {m['loadavg_end'][0]:.2f} at end); "
         f"{R['duration_s']:.0f} s logs, 2 robots, wheel radius error "
         f"{100 * R['wheel_error']:g} %; solve times are medians of {R['repeat']} "
         f"interleaved run(s), without the shared seeding (EKF + closed form, median "
         f"{seed_s:.2f} s per log); GNC inner LM relative tolerance "
         f"{R['gnc']['inner_tol']:g}, mu step {R['gnc']['mu_step']:g}; "
         f"total {R['total_s']:.0f} s.", "",
         "## Summary over the seeds", "", *summary_table(R["summary"]), "",
         "## Per log", "", *per_log_table(R["logs"]), ""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="JSON file (a .md goes beside it)")
    ap.add_argument("--duration", type=float, default=180.0, help="log length, s")
    ap.add_argument("--seeds", default="3,4,5")
    ap.add_argument("--fractions", default="0,0.08,0.2,0.4")
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats (median)")
    ap.add_argument("--wheel-error", type=float, default=0.0,
                    help="wheel radius error of both wheels (bench.py's wrong-ID row: 0)")
    ap.add_argument("--losses", default="tls,gm", help="GNC losses: tls, gm")
    ap.add_argument("--inner-tol", type=float, default=FINAL_TOL,
                    help="relative tolerance of GNC's inner LM solves")
    ap.add_argument("--mu-step", type=float, default=1.4, help="GNC's mu step (GTSAM: 1.4)")
    args = ap.parse_args(argv)
    settings = GncSettings(tuple(args.losses.split(",")), args.inner_tol, args.mu_step)
    t_all = time.perf_counter()
    R: dict = {"date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
               "command": "python tools/bench_gnc.py " + " ".join(
                   sys.argv[1:] if argv is None else argv),
               "machine": machine(), "duration_s": args.duration, "repeat": args.repeat,
               "wheel_error": args.wheel_error, "gnc": dataclasses.asdict(settings),
               "reject_weight": REJECT_WEIGHT, "logs": []}
    for frac in (float(f) for f in args.fractions.split(",")):
        for seed in (int(s) for s in args.seeds.split(",")):
            log = make_log(frac, seed, args.duration, args.wheel_error)
            t = time.perf_counter()
            R["logs"].append(run_log(log, args.repeat, settings))
            print(f"[{time.perf_counter() - t_all:6.0f} s] {log.label}: "
                  f"{time.perf_counter() - t:.1f} s", flush=True)
    R["summary"] = summary(R["logs"])
    R["total_s"] = time.perf_counter() - t_all
    R["machine"]["loadavg_end"] = list(os.getloadavg())
    md = markdown(R)
    R["markdown"] = md
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out, json.dumps(R, indent=1, default=float))
    write_text_atomic(args.out.with_suffix(".md"), md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
