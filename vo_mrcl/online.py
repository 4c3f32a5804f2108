"""Online estimation: iSAM2 fed in time order, one update per observation time (all robots).

As a live system would: at each node time the new pose (predicted by odometry from the robot's
latest estimate), its odometry factor, its LED factors (gated against the prediction: a
footprint farther than ``gate_distance_m`` from its LED is an implausible ID) and, when a
robot's first pose appears, its initial relative pose (T21/Q21) go into one update. Until a
relative-pose tree has seen LEDs at two places its factors are buffered (the system is not yet
observable) and go in with the first update that makes it so.

Outputs the estimate available right after each node's update (``online-filtered``), the final
smoothed one (``online``) and the latency of every update. ``fixed_lag_s`` > 0 uses GTSAM's
IncrementalFixedLagSmoother, which marginalizes poses older than the lag: bounded memory and
time for unbounded runs (the smoothed estimate of a pose is then its last one in the window).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from vo_mrcl.batch import NO_LED_GAP_NS, marginal_covariances, world_covariances
from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
from vo_mrcl.geometry import FloatArray, se2_compose, wrap_angle
from vo_mrcl.graph import Problem, RobotNodes, build_problem, footprint_residuals
from vo_mrcl.observations import Observations

Progress = Callable[[float], None]


@dataclass
class OnlineResult:
    """``filtered``: estimate available at each node's time; ``smoothed``: final estimate;
    ``latencies_s`` (U,): wall time of each update; ``update_stamps_ns`` (U,) their times."""

    filtered: Estimates
    smoothed: Estimates
    latencies_s: FloatArray
    update_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


WILDFIRE = 0.01  # back-substitution stops where the update changes poses less than this


def _isam2_params() -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    # The estimate of a new pose only needs back-substitution near the root of the Bayes tree;
    # the default wildfire threshold (1e-3) walks most of the history after every update.
    params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(WILDFIRE))
    return params


def _isam2() -> gtsam.ISAM2:
    return gtsam.ISAM2(_isam2_params())


class _Engine:
    """Either full iSAM2 or the fixed-lag smoother, behind one small interface."""

    def __init__(self, fixed_lag_s: float | None) -> None:
        self.lag = fixed_lag_s if fixed_lag_s and fixed_lag_s > 0 else None
        if self.lag:
            self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag, _isam2_params())
        else:
            self.isam = _isam2()
        self.tips: dict[int, int] = {}  # robot index -> newest key

    def _tip_params(self, new_keys: list[int]) -> gtsam.ISAM2UpdateParams:
        """Keep every robot's newest pose last in the elimination order and re-eliminate the
        previous tips: with chains joined at their start (the relative-pose prior), iSAM2's
        default ordering otherwise re-eliminates a path through the whole history."""
        for k in new_keys:
            self.tips[k >> 40] = k
        params = gtsam.ISAM2UpdateParams()
        groups = gtsam.KeyGroupMap()
        for k in self.tips.values():
            groups.insert2(k, 1)
        params.constrainedKeys = groups
        extra = gtsam.KeyList()
        for k in self.tips.values():
            if k not in new_keys:
                extra.push_back(k)
        params.extraReelimKeys = extra
        return params

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               stamps: dict[int, float]) -> None:
        if self.lag:
            ts = gtsam.FixedLagSmootherKeyTimestampMap()
            for k, t in stamps.items():
                ts.insert((k, t))
            self.smoother.update(graph, values, ts)
        else:
            self.isam.update(graph, values, self._tip_params(list(values.keys())))

    def pose(self, key: int) -> FloatArray | None:
        if self.lag:
            try:
                p = self.smoother.calculateEstimatePose2(key)
            except RuntimeError:  # already marginalized out
                return None
        else:
            p = self.isam.calculateEstimatePose2(key)
        return np.array([p.x(), p.y(), p.theta()])

    def estimate(self) -> gtsam.Values:
        """Full estimate with complete back-substitution (no wildfire shortcut)."""
        if self.lag:
            return self.smoother.calculateEstimate()
        return self.isam.calculateBestEstimate()


def run_online(observations: Observations, *, fixed_lag_s: float | None = None,
               progress: Progress | None = None, covariances: bool = True) -> OnlineResult:
    """Incremental estimate of every robot (see the module docstring)."""
    if fixed_lag_s is None:
        fixed_lag_s = observations.scenario.solver.fixed_lag_s
    problem = build_problem(observations)
    robots = problem.active
    # Online gating is against the odometry prediction, not the seed: re-activate all.
    for r in robots:
        r.leds.active = np.ones(len(r.leds), bool)
        r.rejected = 0
    events = _events(robots)
    engine = _Engine(fixed_lag_s)
    latest: dict[str, FloatArray] = {r.name: np.full((len(r.stamps_ns), 3), np.nan)
                                     for r in robots}
    filtered = {r.name: np.full((len(r.stamps_ns), 3), np.nan) for r in robots}
    tree_of = {r.name: r.root for r in robots}
    places: dict[str, set] = {}
    buffered: dict[str, tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict, list]] = {}
    live: set[str] = set()
    links = {child: (ref, child) for ref, child, _, _ in problem.links}
    link_factors: dict[str, gtsam.NonlinearFactor] = {}
    started: set[str] = set()
    linked: set[str] = set()
    for f, (_, child, _, _) in zip(problem.link_factors(), [lk for lk in problem.links
                                   if problem.robots[lk[0]].observable
                                   and problem.robots[lk[1]].observable], strict=True):
        link_factors[child] = f
    odo = {r.name: problem.odometry(r) for r in robots}
    led_rows = {r.name: _rows_by_node(r) for r in robots}
    latencies: list[float] = []
    update_ns: list[int] = []
    t_ref = float(min(r.stamps_ns[0] for r in robots)) if robots else 0.0
    for e, (stamp, group) in enumerate(events):
        tree_groups: dict[str, list[tuple[RobotNodes, int]]] = {}
        for r, i in group:
            tree_groups.setdefault(tree_of[r.name], []).append((r, i))
        for tree, items in tree_groups.items():
            g, v, ts, new_nodes = buffered.pop(tree, None) or (
                gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [])
            for r, i in items:
                pred = _predict(problem, r, i, latest[r.name], odo[r.name][1])
                key = r.key(i)
                v.insert(key, gtsam.Pose2(*pred))
                ts[key] = (r.stamps_ns[i] - t_ref) * 1e-9
                new_nodes.append((r, i))
                if i > 0:
                    _, corr, sig = odo[r.name]
                    g.add(gtsam.BetweenFactorPose2(r.key(i - 1), key, gtsam.Pose2(*corr[i - 1]),
                                                   gtsam.noiseModel.Diagonal.Sigmas(sig[i - 1])))
                else:
                    started.add(r.name)
                    for child in [c for c in link_factors if c not in linked]:
                        if {links[child][0], child} <= started:
                            g.add(link_factors[child])
                            linked.add(child)
                rows = led_rows[r.name].get(i, [])
                if rows:
                    ok = _gate(problem, r, rows, i, pred)
                    for f in problem.led_factors(r, np.asarray(ok, np.int64)):
                        g.add(f)
                    places.setdefault(tree, set()).update(
                        tuple(np.round(r.leds.led_world[j, :2], 3)) for j in ok)
                latest[r.name][i] = pred
            if tree not in live and len(places.get(tree, ())) < 2:
                buffered[tree] = (g, v, ts, new_nodes)
                continue
            live.add(tree)
            t0 = time.perf_counter()
            engine.update(g, v, ts)
            for r, i in new_nodes:
                p = engine.pose(r.key(i))
                if p is not None:
                    latest[r.name][i] = p
                    filtered[r.name][i] = p
            latencies.append(time.perf_counter() - t0)
            update_ns.append(int(stamp))
        if progress is not None and e % 500 == 0:
            progress(e / max(1, len(events)))
    # Final smoothed estimate; a few extra iterations let relinearization settle.
    smoothed_values = None
    if live:
        if engine.lag is None:
            for _ in range(3):
                engine.isam.update()
        smoothed_values = engine.estimate()
    smoothed: dict[str, tuple[FloatArray, FloatArray | None]] = {}
    filt: dict[str, tuple[FloatArray, FloatArray | None]] = {}
    graph_all = None
    if smoothed_values is not None and engine.lag is None and covariances:
        graph_all = engine.isam.getFactorsUnsafe()
    for r in robots:
        if tree_of[r.name] not in live:
            r.observable = False
            r.reason = r.reason or "the LED observations never fixed this robot"
            continue
        P = latest[r.name].copy()
        if smoothed_values is not None:
            keys = np.asarray(smoothed_values.keys(), np.int64)
            sel = (keys >> 40) == r.index + 1
            if np.any(sel):
                allp = gtsam.utilities.extractPose2(smoothed_values)
                P[keys[sel] & ((1 << 40) - 1)] = allp[sel]
        C = None
        if graph_all is not None:
            try:
                C = world_covariances(P, marginal_covariances(graph_all, smoothed_values,
                                                              [r])[r.name])
            except RuntimeError:
                C = None
        smoothed[r.name] = (P, C)
        F = filtered[r.name]
        missing = ~np.all(np.isfinite(F), axis=1)
        F[missing] = P[missing]
        filt[r.name] = (F, None)
    info = {"updates": len(latencies), "fixed_lag_s": fixed_lag_s or 0.0,
            "rejected": {r.name: r.rejected for r in robots}}
    lat = np.asarray(latencies)
    if len(lat):
        info.update({"latency_p50_s": float(np.median(lat)),
                     "latency_p99_s": float(np.percentile(lat, 99))})
    return OnlineResult(
        Estimates("online-filtered", _results(problem, filt), dict(info)),
        Estimates("online", _results(problem, smoothed), info),
        lat, np.asarray(update_ns, np.int64))


def _events(robots: list[RobotNodes]) -> list[tuple[int, list[tuple[RobotNodes, int]]]]:
    """Node times of all robots merged in time order, grouped by identical time."""
    if not robots:
        return []
    t = np.concatenate([r.stamps_ns for r in robots])
    who = np.concatenate([np.full(len(r.stamps_ns), k) for k, r in enumerate(robots)])
    idx = np.concatenate([np.arange(len(r.stamps_ns)) for r in robots])
    order = np.lexsort((who, t))
    out: list[tuple[int, list[tuple[RobotNodes, int]]]] = []
    for j in order:
        item = (robots[who[j]], int(idx[j]))
        if out and out[-1][0] == t[j]:
            out[-1][1].append(item)
        else:
            out.append((int(t[j]), [item]))
    return out


def _rows_by_node(r: RobotNodes) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for j, n in enumerate(r.leds.node):
        out.setdefault(int(n), []).append(j)
    return out


def _predict(problem: Problem, r: RobotNodes, i: int, latest: FloatArray, corr: FloatArray
             ) -> FloatArray:
    """Initial value of a new node: the previous estimate moved by odometry, else the seed."""
    if i > 0 and np.all(np.isfinite(latest[i - 1])):
        return se2_compose(latest[i - 1], corr[i - 1])
    return problem.seeds[r.name][i].copy()


def _gate(problem: Problem, r: RobotNodes, rows: list[int], i: int, pred: FloatArray
          ) -> list[int]:
    """LED rows of node ``i`` whose footprint lands near their LED from the predicted pose."""
    poses = np.zeros((len(r.stamps_ns), 3))
    poses[i] = pred
    res = footprint_residuals(r, poses)[rows]
    ok = [j for j, d in zip(rows, res, strict=True) if d <= problem.solver.gate_distance_m]
    r.leds.active[[j for j in rows if j not in ok]] = False
    r.rejected += len(rows) - len(ok)
    return ok


def _results(problem: Problem, solved: dict[str, tuple[FloatArray, FloatArray | None]]
             ) -> dict[str, RobotResult]:
    out = {}
    for name, r in problem.robots.items():
        gaps = r.no_led_intervals(NO_LED_GAP_NS) if len(r.stamps_ns) else np.zeros((0, 2),
                                                                                    np.int64)
        if name not in solved:
            out[name] = RobotResult(Trajectory.empty(name), status="unlocalized",
                                    reason=r.reason or "not solved",
                                    observation_times=len(r.stamps_ns),
                                    unsolved_times=len(r.stamps_ns),
                                    rejected_observations=r.rejected, no_led_intervals_ns=gaps)
            continue
        P, C = solved[name]
        P = P.copy()
        P[:, 2] = wrap_angle(P[:, 2])
        out[name] = RobotResult(Trajectory(name, r.stamps_ns.copy(), P, C),
                                observation_times=len(r.stamps_ns),
                                rejected_observations=r.rejected, no_led_intervals_ns=gaps)
    return out
