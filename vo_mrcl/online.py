"""Online estimation: iSAM2 fed in time order, one update per observation time (all robots).

As a live system would: at each node time the new pose (predicted by odometry from the robot's
latest estimate), its odometry factor, its LED factors (gated against the prediction by the
chi-square test of :class:`_Gates`, which also re-localizes a lost robot) and, once a
robot and its reference have both started, its initial relative pose (T21/Q21) go into one
update. A robot's factors wait until that relative pose joins it to its tree, and a tree's
until its joined robots have seen LEDs at two places (before that the system is not
observable); they go in with the first update that makes it so.

Odometry calibration online: every ``[online] calibration_period_s`` the last
``ONLINE_CALIB_WINDOW_S`` of estimates are re-solved as a small anchored graph and one joint
calibration step is taken (as in batch), with one step of the odometry noise scales
(``[online] estimate_odometry_noise``); new edges use the new calibration and noise, with sigmas
widened by the calibration's uncertainty. This periodic refit is timed separately from the
per-update latency (the streaming estimator runs it on the second core).

Outputs the estimate available right after each node's update (``online-filtered``), the
smoothed one (``online``) and the latency of every update (``update`` plus reading the new
poses). ``fixed_lag_s`` > 0 (the default, 60 s) bounds memory and time for unbounded runs: the
poses older than the lag are marginalized, and a pose's smoothed estimate is its estimate when
it leaves the window, with every observation up to the lag after it (a robot coming back from
an excursion corrects the whole excursion; a robot's poses since its last LED sighting wait for
its next one, up to ``MAX_HOLD_LAGS`` lags). ``fixed_lag_s`` = 0 keeps the whole history in
iSAM2 and re-solves it at the end with the final calibration (with smoothed covariances).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Container, Iterable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from vo_mrcl import gating, health, noise_scale
from vo_mrcl.batch import marginal_covariances, results_from
from vo_mrcl.estimates import Estimates
from vo_mrcl.geometry import FloatArray, se2_adjoint, se2_compose, se2_inverse, world_covariances
from vo_mrcl.graph import (
    NC,
    NODE_MASK,
    ROBOT_KEY_SHIFT,
    LedMeasurements,
    Problem,
    RobotNodes,
    build_problem,
    correct_increments,
    footprint_misses,
    nodes_in,
)
from vo_mrcl.observations import Observations
from vo_mrcl.settings import OnlineSettings

Progress = Callable[[float], None]


@dataclass
class OnlineResult:
    """``filtered``: estimate available at each node's time; ``smoothed``: final estimate;
    ``latencies_s`` (U,): wall time of each update; ``update_stamps_ns`` (U,) their times."""

    filtered: Estimates
    smoothed: Estimates
    latencies_s: FloatArray
    update_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


ONLINE_CALIB_WINDOW_S = 120.0  # online odometry calibration: fit on this much recent history
# Online odometry variance scales stay within this (0.3x-3x the [noise] sigmas): a window's
# fit is too short to move them farther.
ONLINE_NOISE_SCALE_RANGE = (0.1, 10.0)
CALIB_SIGMA_UNFITTED = 0.02  # relative odometry error assumed before the first calibration fit
CALIB_SIGMA_FITTED = 0.002  # ... and after it
CALIB_FORGET = 0.5  # the share of earlier windows' information a calibration refit keeps
ANCHOR_SIGMA = (0.005, 0.005, 0.005)  # calibration window: prior on its first poses
MARGINALIZE_EVERY = 0.5  # fixed lag: marginalize the poses older than the lag every half lag
# Fixed lag: a robot's poses since its last LED sighting stay in the window until it sees one
# again, up to this many lags (a 140 s excursion with a 60 s lag is smoothed when it ends).
MAX_HOLD_LAGS = 5.0
WILDFIRE = 0.01  # back-substitution stops where the update changes poses less than this
RELINEARIZE_SKIP = 10  # iSAM2: check for relinearization every this many updates
NIS_WINDOW = 50  # a robot's last innovations, whose median scales its gate (consistency)
NIS_CLIP = 100.0  # bounds what one blunder adds to that window


def _isam2() -> gtsam.ISAM2:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    # The relinearization check scans every variable's delta: every 10th update (GTSAM's
    # default) keeps that O(poses) pass off most updates; accuracy is unchanged on our logs.
    params.relinearizeSkip = RELINEARIZE_SKIP
    # The estimate of a new pose only needs back-substitution near the root of the Bayes tree;
    # the default wildfire threshold (1e-3) walks most of the history after every update.
    params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(WILDFIRE))
    return gtsam.ISAM2(params)


class _Engine:
    """iSAM2 with every robot's newest pose last in the elimination order; with a lag, the
    poses older than it are marginalized every ``MARGINALIZE_EVERY`` lag (the window holds
    1-1.5 lags).

    Marginalizing rebuilds iSAM2 on the window, with each robot's share of the removed past as
    a Gaussian prior on its oldest kept pose (the robots' correlation through that past is
    dropped, so that their chains stay apart in the Bayes tree). A chunk's poses are read from
    a full back-substitution just before they go (``retired``): their smoothed estimate, with
    every observation up to the lag after them. The poses of a robot after its last LED
    sighting wait for its next one (at most ``MAX_HOLD_LAGS`` lags): only that sighting can
    correct them."""

    def __init__(self, fixed_lag_s: float | None) -> None:
        self.lag = fixed_lag_s if fixed_lag_s and fixed_lag_s > 0 else None
        self.isam = _isam2()
        self.tips: dict[int, int] = {}  # robot index -> newest key
        self.window: dict[int, float] = {}  # keys not yet marginalized -> time (s)
        self.factors: list[tuple[list[int], gtsam.NonlinearFactor]] = []  # the window's
        self.retired: list[tuple[int, FloatArray]] = []  # marginalized keys and final poses
        self.window_max = 0  # most poses the window has held
        self.next_cut_s = -np.inf
        self.sighted_s: dict[int, float] = {}  # robot index -> time of its last LED sighting

    def _tip_params(self, new_keys: list[int]) -> gtsam.ISAM2UpdateParams:
        """Keep every robot's newest pose last in the elimination order, re-eliminating the
        previous tip of each robot that got a new one: with chains joined at their start (the
        relative-pose prior), iSAM2's default ordering otherwise re-eliminates a path through
        the whole history."""
        new = set(new_keys)
        previous = gtsam.KeyList()
        for k in new_keys:
            robot = k >> ROBOT_KEY_SHIFT
            tip = self.tips.get(robot)
            if tip is not None and tip not in new and k > tip:
                previous.push_back(tip)
            self.tips[robot] = max(k, tip if tip is not None else k)
        params = gtsam.ISAM2UpdateParams()
        groups = gtsam.KeyGroupMap()
        for k in self.tips.values():
            groups.insert2(k, 1)
        params.constrainedKeys = groups
        params.extraReelimKeys = previous
        return params

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               stamps: dict[int, float], sighted: Iterable[int] = ()) -> None:
        """Add ``graph`` and the new ``values`` (their times in ``stamps``); ``sighted``: the
        new keys with an LED factor."""
        self.isam.update(graph, values, self._tip_params(list(values.keys())))
        if self.lag is None:
            return
        self.factors.extend((list(graph.at(i).keys()), graph.at(i)) for i in range(graph.size()))
        self.window.update(stamps)
        for k in sighted:
            robot = k >> ROBOT_KEY_SHIFT
            self.sighted_s[robot] = max(self.sighted_s.get(robot, -np.inf), stamps[k])
        self.window_max = max(self.window_max, len(self.window))
        now_s = max(stamps.values())
        if now_s >= self.next_cut_s:
            self._marginalize(now_s - self.lag)
            self.next_cut_s = now_s + MARGINALIZE_EVERY * self.lag

    def _marginalize(self, before_s: float) -> None:
        """Marginalize the poses older than ``before_s`` (never a robot's newest, nor those
        since its last sighting unless older than ``MAX_HOLD_LAGS`` lags)."""
        assert self.lag is not None
        tips = set(self.tips.values())
        floor_s = before_s - (MAX_HOLD_LAGS - 1.0) * self.lag
        cut = {robot: min(before_s, max(floor_s, t)) for robot, t in self.sighted_s.items()}
        old = {k for k, t in self.window.items()
               if t < cut.get(k >> ROBOT_KEY_SHIFT, before_s) and k not in tips}
        if not old:
            return
        estimate = self.isam.calculateBestEstimate()
        gone = gtsam.NonlinearFactorGraph()
        kept = []
        for keys, f in self.factors:
            if any(k in old for k in keys):
                gone.add(f)
            else:
                kept.append((keys, f))
        for k in sorted(old):
            p = estimate.atPose2(k)
            self.retired.append((k, np.array([p.x(), p.y(), p.theta()])))
            del self.window[k]
        kept += [([f.keys()[0]], f) for f in _marginal_priors(gone, estimate, old)]
        graph = gtsam.NonlinearFactorGraph()
        for _, f in kept:
            graph.add(f)
        values = gtsam.Values()
        for k in sorted(self.window):
            values.insert(k, estimate.atPose2(k))
        self.factors = kept
        self.isam = _isam2()
        self.isam.update(graph, values, self._tip_params(list(values.keys())))

    def pose(self, key: int) -> FloatArray:
        p = self.isam.calculateEstimatePose2(key)
        return np.array([p.x(), p.y(), p.theta()])

    def estimate(self) -> gtsam.Values:
        """Full estimate with complete back-substitution (no wildfire shortcut)."""
        return self.isam.calculateBestEstimate()


def _marginal_priors(gone: gtsam.NonlinearFactorGraph, estimate: gtsam.Values,
                     old: set[int]) -> list[gtsam.NonlinearFactor]:
    """What the factors ``gone`` say about the kept poses they touch, once the ``old`` poses
    are eliminated: a Gaussian prior on each kept pose (its marginal; cross terms dropped)."""
    order = gtsam.Ordering()
    for k in sorted(old):
        order.push_back(k)
    _, rest = gone.linearize(estimate).eliminatePartialSequential(order)
    boundary = sorted(int(k) for k in rest.keyVector())
    if not boundary:
        return []
    kept = gtsam.Ordering()
    for k in boundary:
        kept.push_back(k)
    A, b = rest.jacobian(kept)
    # A direction the past leaves free gets a vanishing information, not an infinite one.
    cov = np.linalg.inv(A.T @ A + 1e-9 * np.eye(A.shape[1]))
    delta = cov @ (A.T @ b)
    priors: list[gtsam.NonlinearFactor] = []
    for j, k in enumerate(boundary):
        s = slice(3 * j, 3 * j + 3)
        mean = estimate.atPose2(k).retract(delta[s])
        model = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov[s, s] + cov[s, s].T))
        priors.append(gtsam.PriorFactorPose2(k, mean, model))
    return priors


def run_online(observations: Observations, *, fixed_lag_s: float | None = None,
               progress: Progress | None = None, covariances: bool = True) -> OnlineResult:
    """Incremental estimate of every robot (see the module docstring)."""
    if fixed_lag_s is None:
        fixed_lag_s = observations.scenario.online.fixed_lag_s
    replay = _Replay(observations, fixed_lag_s)
    events = _events(replay.robots)
    for e, (stamp, group) in enumerate(events):
        replay.step(stamp, group)
        replay.calibrate(stamp)
        if progress is not None and e % 500 == 0:
            progress(e / max(1, len(events)))
    return replay.result(covariances)


class _Replay:
    """One online run over a log's nodes in time order: :meth:`step` feeds one node time's
    nodes to the engine (:meth:`_node` for each node, :meth:`_update_tree` for each tree),
    :meth:`calibrate` refits the odometry calibration every period, and :meth:`result`
    packages the filtered and smoothed estimates at the end."""

    def __init__(self, observations: Observations, fixed_lag_s: float | None) -> None:
        self.settings = observations.scenario.online
        self.fixed_lag_s = fixed_lag_s
        self.problem = problem = build_problem(observations)
        self.robots = robots = problem.active
        # Online gating is against the odometry prediction, not the seed: re-activate all.
        for r in robots:
            r.leds.active = np.ones(len(r.leds), bool)
            r.rejected = 0
        self.engine = _Engine(fixed_lag_s)
        self.gates = _Gates(problem)
        self.latest: dict[str, FloatArray] = {r.name: np.full((len(r.stamps_ns), 3), np.nan)
                                              for r in robots}
        self.filtered = {r.name: np.full((len(r.stamps_ns), 3), np.nan) for r in robots}
        self.tree_of = {r.name: r.root for r in robots}
        self.places: dict[str, set] = {}  # LED positions seen by the joined robots of a tree
        self.buffered: dict[str, _Batch] = {}  # per tree, until it is observable
        self.pending: dict[str, _Batch] = {}  # per robot, until its tree joins it
        self.live: set[str] = set()  # trees given to the engine
        self.ref_of = {child: ref for ref, child, _, _ in problem.links}
        observable = [lk for lk in problem.links
                      if problem.robots[lk[0]].observable and problem.robots[lk[1]].observable]
        self.link_factors: dict[str, gtsam.NonlinearFactor] = {
            child: f for f, (_, child, _, _) in zip(problem.link_factors(), observable,
                                                    strict=True)}
        self.started: set[str] = set()
        self.joined: set[str] = set()
        self.odo = {r.name: problem.odometry(r) for r in robots}
        self.led_rows = {r.name: _rows_by_node(r) for r in robots}
        self.latencies: list[float] = []
        self.update_ns: list[int] = []
        self.robot_by_index = {r.index + 1: r.name for r in robots}
        self.fitted: set[str] = set()  # robots whose odometry calibration has been fitted
        self.calib_info: dict[str, FloatArray] = {}  # information of each calibration so far
        self.calib_s: list[float] = []  # wall time of each periodic calibration refit
        self.calib_period_ns = int(self.settings.calibration_period_s * 1e9)
        first_ns = min(int(r.stamps_ns[0]) for r in robots) if robots else 0
        self.next_calib = first_ns + self.calib_period_ns if robots else 0
        self.t_ref = float(min(r.stamps_ns[0] for r in robots)) if robots else 0.0

    def step(self, stamp: int, group: list[tuple[RobotNodes, int]]) -> None:
        """The nodes ``group`` at time ``stamp``: one engine update per tree."""
        tree_groups: dict[str, list[tuple[RobotNodes, int]]] = {}
        for r, i in group:
            tree_groups.setdefault(self.tree_of[r.name], []).append((r, i))
        for tree, items in tree_groups.items():
            batch = self.buffered.pop(tree, None) or _Batch()
            for r, i in items:
                self._node(batch, r, i, stamp)
            self._update_tree(tree, batch, stamp)

    def _node(self, batch: _Batch, r: RobotNodes, i: int, stamp: int) -> None:
        """Node ``i`` of ``r``: its predicted pose, odometry edge and gated LED factors."""
        # A robot's factors wait until its relative pose can join it to its tree (its
        # reference has started and is joined): alone, one LED leaves it undetermined.
        into = batch if r.name in self.joined else self.pending.setdefault(r.name, _Batch())
        pred = _predict(self.problem, r, i, self.latest[r.name], self.odo[r.name][0])
        edge = self._odometry_edge(r, i)
        ok, pred = self._gate(r, i, pred)
        if edge is not None:
            z, s = edge
            into.graph.add(gtsam.BetweenFactorPose2(
                r.key(i - 1), r.key(i), gtsam.Pose2(*z), gtsam.noiseModel.Diagonal.Sigmas(s)))
        for f in self.problem.led_factors(r, np.asarray(ok, np.int64)):
            into.graph.add(f)
        if ok:
            into.sighted.append(r.key(i))
        into.places.update(tuple(np.round(r.leds.led_world[j, :2], 3)) for j in ok)
        into.values.insert(r.key(i), gtsam.Pose2(*pred))
        into.stamps[r.key(i)] = (r.stamps_ns[i] - self.t_ref) * 1e-9
        into.nodes.append((r, i))
        self.latest[r.name][i] = pred
        if i == 0:
            self._start(batch, r, stamp)

    def _odometry_edge(self, r: RobotNodes, i: int) -> tuple[FloatArray, FloatArray] | None:
        """The calibrated odometry increment into node ``i`` and its sigmas (None for the
        first node), carried into ``r``'s gate covariance."""
        if i == 0:
            return None
        raw, _, sig = self.odo[r.name]
        z = correct_increments(raw[i - 1:i], r.calibration)[0]
        s = _calibrated_sigmas(raw[i - 1], sig[i - 1], CALIB_SIGMA_FITTED
                               if r.name in self.fitted else CALIB_SIGMA_UNFITTED)
        self.gates.propagate(r, z, s)
        return z, s

    def _gate(self, r: RobotNodes, i: int, pred: FloatArray) -> tuple[list[int], FloatArray]:
        """The LED rows of node ``i`` that pass the gate at ``pred``, and the node's initial
        value: ``pred``, or moved onto those LEDs where they re-localize ``r``."""
        rows = self.led_rows[r.name].get(i, [])
        ok, back = self.gates.test(r, rows, pred, int(r.stamps_ns[i])) if rows else ([], False)
        if not back:
            return ok, pred
        moved = _onto_leds(r, np.asarray(ok, np.int64), pred)
        jump_m = float(np.hypot(*(moved - pred)[:2]))
        self.gates.logs[r.name].relocalize(int(r.stamps_ns[i]), jump_m,
                                           r.leds.led_world[ok[0], :2])
        return ok, moved

    def _start(self, batch: _Batch, r: RobotNodes, stamp: int) -> None:
        """``r`` has started: the robots that can now join their tree go into ``batch`` with
        their relative-pose factors and their waiting nodes."""
        self.started.add(r.name)
        for name in _join(self.started, self.joined, self.ref_of, self.link_factors):
            if name in self.ref_of:
                batch.graph.add(self.link_factors[name])
            waited = self.pending.pop(name, None)
            if waited is not None:
                # Date the waiting poses to when they join, so that they stay in the window
                # for the lag after that.
                waited.stamps = dict.fromkeys(waited.stamps, (stamp - self.t_ref) * 1e-9)
            batch.merge(waited)

    def _update_tree(self, tree: str, batch: _Batch, stamp: int) -> None:
        """Give ``batch`` to the engine once ``tree`` is observable (LEDs seen at two places),
        else keep it for the next update; read back the new and the retired poses."""
        self.places.setdefault(tree, set()).update(batch.places)
        batch.places.clear()
        if tree not in self.live and len(self.places[tree]) < 2:
            self.buffered[tree] = batch
            return
        if batch.values.size() == 0:
            return
        if tree not in self.live:
            # Same for a tree's first update, which may hold more than the lag's worth.
            batch.stamps = dict.fromkeys(batch.stamps, (stamp - self.t_ref) * 1e-9)
        self.live.add(tree)
        t0 = time.perf_counter()
        self.engine.update(batch.graph, batch.values, batch.stamps, batch.sighted)
        for r, i in batch.nodes:
            self.latest[r.name][i] = self.filtered[r.name][i] = self.engine.pose(r.key(i))
        self.latencies.append(time.perf_counter() - t0)
        self.update_ns.append(int(stamp))
        for key, p in self.engine.retired:
            self.latest[self.robot_by_index[key >> ROBOT_KEY_SHIFT]][key & NODE_MASK] = p
        self.engine.retired.clear()

    def calibrate(self, stamp: int) -> None:
        """Once a calibration period has passed: refit the odometry calibration of every live
        tree's robots, and their odometry edges from now on."""
        if not self.calib_period_ns or stamp < self.next_calib:
            return
        self.next_calib = stamp + self.calib_period_ns
        t0 = time.perf_counter()
        for tree in self.live:
            members = [r for r in self.robots if self.tree_of[r.name] == tree]
            refitted = _refit_calibration(self.problem, members, self.latest, stamp,
                                          self.calib_info, self.settings)
            self.fitted.update(refitted)
            # Their noise may have changed with it.
            self.odo.update({r.name: self.problem.odometry(r)
                             for r in members if r.name in refitted})
        self.calib_s.append(time.perf_counter() - t0)

    def _smoothed(self) -> tuple[gtsam.Values | None, gtsam.NonlinearFactorGraph | None]:
        """The final smoothed estimate (None if no tree went live), and with full iSAM2 the
        graph it re-solved."""
        if not self.live:
            return None, None
        if self.engine.lag is not None:
            return self.engine.estimate(), None
        # End of the run (full iSAM2 only): the smoothed estimate re-solves the whole graph
        # from iSAM2's estimate with every odometry edge corrected by the final calibration
        # (edges made before the calibration converged would otherwise twist the yaw) and the
        # online gating decisions; a few iterations, warm-started, let relinearization settle.
        problem = self.problem
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(problem.settings.lm_max_iterations)
        params.setRelativeErrorTol(1e-7)
        live_tree = Problem({r.name: r for r in self.robots if self.tree_of[r.name] in self.live},
                            problem.noise, problem.settings, problem.cameras, {},
                            [lk for lk in problem.links if self.tree_of.get(lk[1]) in self.live])
        graph = live_tree.graph()
        return gtsam.LevenbergMarquardtOptimizer(graph, self.engine.estimate(),
                                                 params).optimize(), graph

    def result(self, covariances: bool) -> OnlineResult:
        """The filtered and smoothed estimates of every robot (the robots of trees that never
        went live are marked unobservable), with the run's figures in their ``info``."""
        smoothed_values, graph = self._smoothed()
        body_covs: dict[str, FloatArray] = {}
        if smoothed_values is not None and graph is not None and covariances:
            live_robots = [r for r in self.robots if self.tree_of[r.name] in self.live]
            try:
                body_covs = marginal_covariances(graph, smoothed_values, live_robots)
            except RuntimeError:
                body_covs = {}
        smoothed: dict[str, tuple[FloatArray, FloatArray | None]] = {}
        filt: dict[str, tuple[FloatArray, FloatArray | None]] = {}
        smoothed_jumps: dict[str, list[health.Relocalization]] = {}
        for r in self.robots:
            if self.tree_of[r.name] not in self.live:
                r.observable = False
                r.reason = r.reason or "the LED observations never fixed this robot"
                continue
            P = self.latest[r.name].copy()
            if smoothed_values is not None:
                nodes, poses = nodes_in(smoothed_values, r)
                P[nodes] = poses
            C = world_covariances(P, body_covs[r.name]) if r.name in body_covs else None
            smoothed[r.name] = (P, C)
            F = self.filtered[r.name]
            missing = ~np.all(np.isfinite(F), axis=1)
            F[missing] = P[missing]
            filt[r.name] = (F, None)
            smoothed_jumps[r.name] = [health.smoothed_back(j, r.stamps_ns, P[:, :2], F[:, :2])
                                      for j in self.gates.logs[r.name].history]
        info = self._info()
        history = {name: log.history for name, log in self.gates.logs.items()}
        return OnlineResult(
            Estimates("online-filtered", results_from(self.problem, filt, history), dict(info)),
            Estimates("online", results_from(self.problem, smoothed, smoothed_jumps), info),
            np.asarray(self.latencies), np.asarray(self.update_ns, np.int64))

    def _info(self) -> dict:
        """The run's figures: updates and their latency, the window, the calibration refits
        and their results, the gates' decisions."""
        robots = self.robots
        info = {"updates": len(self.latencies), "fixed_lag_s": self.fixed_lag_s or 0.0,
                "window_poses_max": self.engine.window_max,
                "calibration_refits": len(self.calib_s),
                "calibration_refit_s": float(np.sum(self.calib_s)),
                "calibration": {r.name: [float(v) for v in r.calibration] for r in robots},
                "odometry_noise": {r.name: noise_scale.estimated_noise(
                    self.problem.noise, r.odometry_variance_scale) for r in robots},
                "rejected": {r.name: r.rejected for r in robots},
                "gate": self.gates.counts.as_dict(),
                "resets": {name: log.losses for name, log in self.gates.logs.items()
                           if log.losses}}
        lat = np.asarray(self.latencies)
        if len(lat):
            info.update({"latency_p50_s": float(np.median(lat)),
                         "latency_p99_s": float(np.percentile(lat, 99))})
        return info


@dataclass
class _Batch:
    """New factors, values (with their times for the fixed-lag smoother) and nodes not yet
    given to the engine, and the LED positions they saw."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    stamps: dict[int, float] = field(default_factory=dict)
    nodes: list[tuple[RobotNodes, int]] = field(default_factory=list)
    places: set = field(default_factory=set)
    sighted: list[int] = field(default_factory=list)  # keys with an LED factor

    def merge(self, other: _Batch | None) -> None:
        if other is None:
            return
        self.sighted.extend(other.sighted)
        self.graph.push_back(other.graph)
        self.values.insert(other.values)
        self.stamps.update(other.stamps)
        self.nodes.extend(other.nodes)
        self.places.update(other.places)


def _join(started: set[str], joined: set[str], ref_of: dict[str, str],
          link_factors: Container[str]) -> list[str]:
    """Robots that can now join their tree, in order: a root once it has started, a linked
    robot once it and its reference have started and the reference has joined."""
    out: list[str] = []
    grew = True
    while grew:
        grew = False
        for name in sorted(started - joined):
            ref = ref_of.get(name)
            if ref is None or (ref in joined and name in link_factors):
                joined.add(name)
                out.append(name)
                grew = True
    return out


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


def _window(r: RobotNodes, lo: int, hi: int) -> RobotNodes:
    """Nodes lo..hi-1 of a robot as a robot of their own (keys and LED rows re-indexed, the
    rows the gates rejected kept inactive)."""
    m = r.leds
    sel = (m.node >= lo) & (m.node < hi)
    leds = LedMeasurements(m.node[sel] - lo, m.led_world[sel], m.kind[sel], m.value[sel],
                           m.cov[sel], m.footprint_base[sel], m.led_id[sel], m.active[sel])
    return RobotNodes(r.name, r.index, r.stamps_ns[lo:hi], r.odom[lo:hi], leds, r.root,
                      r.T_root_odom, r.calibration.copy(), r.odometry_variance_scale.copy())


def _refit_calibration(problem: Problem, members: list[RobotNodes],
                       latest: dict[str, FloatArray], stamp: int,
                       info: dict[str, FloatArray], settings: OnlineSettings) -> list[str]:
    """Refit the odometry calibration of a tree's robots on the last ``ONLINE_CALIB_WINDOW_S``
    of estimates (causal). The window's graph (odometry + LED factors, its first poses anchored
    at their current estimates) is solved and one joint calibration step taken (as in batch).
    Each robot's step is fused with what earlier windows said (``info``, its information,
    forgotten by ``CALIB_FORGET`` per refit: the windows overlap, and the calibration may
    drift), so that one window, poorly conditioned or spent lost, cannot throw it far. The new
    calibration applies to edges made from now on. Returns the robots refitted."""
    wins = []
    for r in members:
        done = np.flatnonzero((r.stamps_ns <= stamp) & np.all(np.isfinite(latest[r.name]), 1))
        if len(done) < 50:
            continue
        hi = int(done[-1]) + 1
        lo = int(np.searchsorted(r.stamps_ns, stamp - int(ONLINE_CALIB_WINDOW_S * 1e9)))
        wins.append((r, _window(r, lo, hi), latest[r.name][lo:hi]))
    return fit_calibration(problem, wins, info, settings.estimate_odometry_noise)


def fit_calibration(problem: Problem, wins: list[tuple[RobotNodes, RobotNodes, FloatArray]],
                    info: dict[str, FloatArray], noise: bool = True) -> list[str]:
    """One calibration step on the windows ``wins`` (robot, its recent nodes as a robot of
    their own, their estimates) fused into each robot's calibration (see
    :func:`_refit_calibration`), and with ``noise`` one step of its odometry noise
    (:func:`_refit_noise`); returns the robots refitted."""
    if not wins:
        return []
    sub = Problem({w.name: w for _, w, _ in wins}, problem.noise, problem.settings,
                  problem.cameras, {}, [])
    graph = sub.graph()
    values = sub.values({w.name: P for _, w, P in wins})
    anchor = gtsam.noiseModel.Diagonal.Sigmas(np.array(ANCHOR_SIGMA))
    for _, w, P in wins:
        graph.add(gtsam.PriorFactorPose2(w.key(0), gtsam.Pose2(*P[0]), anchor))
    try:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(10)
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        _, schur, rhs = sub.calibration_system(graph, values, [w for _, w, _ in wins])
        step = np.linalg.solve(schur, rhs)
        cov = np.linalg.inv(schur)
    except (RuntimeError, np.linalg.LinAlgError):  # an ill-posed window: keep the calibration
        return []
    if noise:
        _refit_noise(sub, [(r, w) for r, w, _ in wins if r.name in info], graph, values)
    for k, (r, _, _) in enumerate(wins):
        s = slice(NC * k, NC * (k + 1))
        window_info = np.linalg.inv(cov[s, s])
        before = CALIB_FORGET * info.get(r.name, np.zeros((NC, NC)))
        info[r.name] = before + window_info
        r.calibration = r.calibration + np.linalg.solve(info[r.name], window_info @ step[s])
    return [r.name for r, _, _ in wins]


def _refit_noise(sub: Problem, pairs: list[tuple[RobotNodes, RobotNodes]],
                 graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
    """One Fisher-scoring step of each robot's odometry variance scales on its window's
    solution (:func:`noise_scale.odometry_variance_scales`, as a batch noise round), for the
    robots whose calibration an earlier window fitted (before that, the calibration's error
    would pass for noise) and whose window agrees with its LEDs throughout (as in batch: where
    the estimate followed wrong LEDs part of the way, the residuals are not the odometry's
    noise). Edges made from now on use the new scales."""
    pairs = [(r, w) for r, w in pairs if not health.disagreeing(w).any()]
    if not pairs:
        return
    try:
        scales = noise_scale.odometry_variance_scales(sub, [w for _, w in pairs], graph, values)
    except (RuntimeError, np.linalg.LinAlgError):  # an ill-posed window: keep the noise
        return
    for r, w in pairs:
        new = scales[w.name]
        if new is not None:
            r.odometry_variance_scale = np.clip(new, *ONLINE_NOISE_SCALE_RANGE)


def _calibrated_sigmas(raw: FloatArray, sig: FloatArray, relative: float) -> FloatArray:
    """Odometry sigmas (3,) plus the uncertainty of the calibration applied to them (a
    relative error ``relative`` on distance and turn): edges made before the calibration is
    known must not be trusted as if it were."""
    d = float(np.hypot(raw[0], raw[1]))
    extra = relative * np.array([d, d, abs(raw[2]) + d])
    return np.sqrt(sig ** 2 + extra ** 2)


def _rows_by_node(r: RobotNodes) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for j, n in enumerate(r.leds.node):
        out.setdefault(int(n), []).append(j)
    return out


def _predict(problem: Problem, r: RobotNodes, i: int, latest: FloatArray, raw: FloatArray
             ) -> FloatArray:
    """Initial value of a new node: the previous estimate moved by odometry, else the seed."""
    if i > 0 and np.all(np.isfinite(latest[i - 1])):
        return se2_compose(latest[i - 1], correct_increments(raw[i - 1:i], r.calibration)[0])
    return problem.seeds[r.name][i].copy()


class _Gates:
    """Chi-square gating of each robot's LED observations against its prediction
    (:mod:`vo_mrcl.gating`), and re-localization.

    Each robot's pose covariance (body tangent) is carried along its odometry edges with their
    sigmas and reduced by its accepted LED observations (information form): a 3 x 3 filter
    beside the engine, that costs the engine nothing. It starts at a robot's first accepted LED
    (from ``gating.RELOCALIZE_SIGMA``); before it, the footprint-distance gate decides. The gate
    widens by the median of the robot's recent innovation statistics over its expected value, so
    a model more confident than the data (noise or drift larger than configured) does not reject
    good observations. A robot lost as in :mod:`vo_mrcl.ekf` (``gating.LOST_AFTER_REJECTIONS``)
    gets its covariance widened, and the node where its LEDs pass again is re-localized; its
    ``logs`` (:class:`vo_mrcl.health.RelocalizationLog`) keep the jumps for the ``degraded``
    status.
    """

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.cov: dict[str, FloatArray] = {}  # from a robot's first accepted LED on
        self.streak: dict[str, int] = {}
        self.logs = {r.name: health.RelocalizationLog(problem.gate_threshold)
                     for r in problem.robots.values()}
        self.recent: dict[str, list[float]] = {}  # last NIS_WINDOW innovation statistics
        self.counts = gating.GateCounts()

    def propagate(self, r: RobotNodes, z: FloatArray, sigmas: FloatArray) -> None:
        """Carry ``r``'s covariance along the odometry edge (z, sigmas)."""
        P = self.cov.get(r.name)
        if P is not None:
            A = se2_adjoint(se2_inverse(z))  # the previous pose's error, carried to the next
            self.cov[r.name] = A @ P @ A.T + np.diag(sigmas ** 2)

    def _passes(self, r: RobotNodes, idx: NDArray[np.int64], pred: FloatArray
                ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """Which rows pass, and which of those another map LED would explain as well. Before
        its first accepted LED a robot's prediction comes from the odometry alignment, with no
        covariance: its footprints must land within ``gate_distance_m`` of their LEDs."""
        P = self.cov.get(r.name)
        if P is None:
            miss = footprint_misses(r.leds, np.tile(pred, (len(idx), 1)), idx)
            near = np.hypot(*miss.T) <= self.problem.settings.gate_distance_m
            return near, np.zeros(len(idx), bool)
        n = len(idx)
        d2, both = self.problem.innovation_test(r, np.tile(pred, (n, 1)), np.tile(P, (n, 1, 1)),
                                                idx)
        recent = self.recent.setdefault(r.name, [])
        recent.extend(np.minimum(d2, NIS_CLIP).tolist())
        del recent[:-NIS_WINDOW]
        # Consistency from the data: recent innovations larger than their covariance says (the
        # median of chi-square with 2 dof is 2 ln 2) mean the model is too confident; widen.
        scale = max(1.0, float(np.median(recent)) / (2.0 * np.log(2.0)))
        passed = d2 <= self.problem.gate_threshold * scale
        return passed, passed & both

    def test(self, r: RobotNodes, rows: list[int], pred: FloatArray, stamp_ns: int
             ) -> tuple[list[int], bool]:
        """The LED rows of a node at ``stamp_ns`` that pass the gate at its prediction
        ``pred``, and whether they re-localize ``r`` (it was lost)."""
        idx = np.asarray(rows, np.int64)
        n = len(idx)
        passed, by_id = self._passes(r, idx, pred)
        self.counts.by_id += int(np.sum(by_id))
        self.counts.accepted += int(np.sum(passed & ~by_id))
        self.counts.rejected += int(np.sum(~passed))
        r.leds.active[idx[~passed]] = False
        r.rejected += int(np.sum(~passed))
        if not passed.any():
            self.streak[r.name] = self.streak.get(r.name, 0) + n
            log = self.logs[r.name]
            if (self.streak[r.name] >= gating.LOST_AFTER_REJECTIONS and r.name in self.cov
                    and not log.lost):
                log.lose(stamp_ns, float(np.trace(self.cov[r.name][:2, :2])))
                self.cov[r.name] = self.cov[r.name] + np.diag(np.square(gating.RELOCALIZE_SIGMA))
            return [], False
        ok = idx[passed]
        log = self.logs[r.name]
        back = log.lost
        if log.awaiting_confirmation and not back:
            miss = footprint_misses(r.leds, np.tile(pred, (len(ok), 1)), ok)
            log.confirm(stamp_ns, r.leds.led_world[ok, :2], np.hypot(*miss.T))
        self.streak[r.name] = 0
        H = self.problem.led_jacobians(r, np.tile(pred, (len(ok), 1)), np.asarray(ok))
        info = np.einsum("mki,mkl,mlj->ij", H, np.linalg.inv(r.leds.cov[ok]), H)
        P = self.cov.get(r.name, np.diag(np.square(gating.RELOCALIZE_SIGMA)))
        self.cov[r.name] = np.linalg.inv(np.linalg.inv(P) + info)
        return [int(j) for j in ok], back


def _onto_leds(r: RobotNodes, rows: NDArray[np.int64], pred: FloatArray) -> FloatArray:
    """``pred`` translated so that the footprints of LED ``rows`` land on their LEDs."""
    shift = footprint_misses(r.leds, np.tile(pred, (len(rows), 1)), rows).mean(axis=0)
    return np.array([pred[0] + shift[0], pred[1] + shift[1], pred[2]])
