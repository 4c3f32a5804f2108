"""The online estimator's engine, driven by :class:`vo_mrcl.streaming.StreamingEstimator`.

- :class:`Engine`: iSAM2 with every robot's newest pose last in the elimination order;
  ``fixed_lag_s`` > 0 (the default, 60 s) bounds memory and time: the poses older than the lag
  are marginalized, and a pose's smoothed estimate is its estimate when it leaves the window,
  with every observation up to the lag after it (a robot's poses since its last LED sighting
  wait for its next one, up to ``MAX_HOLD_LAGS`` lags). Without a lag it keeps the whole
  history.
- :class:`Gates`: the chi-square test of each LED observation against the odometry prediction,
  and re-localization of a lost robot.
- :func:`fit_calibration`: the odometry calibration (and noise scales) refitted on the last
  ``ONLINE_CALIB_WINDOW_S`` of estimates, every ``[online] calibration_period_s``; new edges
  use it, with sigmas widened by its uncertainty (:func:`calibrated_sigmas`).
- :func:`join_order`: when a robot's initial relative pose (T21/Q21) joins it to its tree.
"""

from __future__ import annotations

from collections.abc import Iterable

import gtsam
import numpy as np
from numpy.typing import NDArray

from vo_mrcl import gating, health, noise_scale
from vo_mrcl.geometry import FloatArray, se2_adjoint, se2_inverse
from vo_mrcl.graph import NC, ROBOT_KEY_SHIFT, Problem, RobotNodes, footprint_misses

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


class Engine:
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


def join_order(started: set[str], joined: set[str], ref_of: dict[str, str]) -> list[str]:
    """Robots that can now join their tree (added to ``joined``), in order: a root once it has
    started, a linked robot once it and its reference have started and the reference has
    joined."""
    out: list[str] = []
    grew = True
    while grew:
        grew = False
        for name in sorted(started - joined):
            ref = ref_of.get(name)
            if ref is None or ref in joined:
                joined.add(name)
                out.append(name)
                grew = True
    return out


def fit_calibration(problem: Problem, wins: list[tuple[RobotNodes, RobotNodes, FloatArray]],
                    info: dict[str, FloatArray], noise: bool = True) -> list[str]:
    """One calibration step on the windows ``wins`` (robot, its recent nodes as a robot of
    their own, their estimates); returns the robots refitted. The window's graph (odometry +
    LED factors, its first poses anchored at their estimates) is solved and one joint
    calibration step taken (as in batch). Each robot's step is fused with what earlier windows
    said (``info``, its information, forgotten by ``CALIB_FORGET`` per refit: the windows
    overlap, and the calibration may drift), so that one window, poorly conditioned or spent
    lost, cannot throw it far. With ``noise``, one step of the odometry noise too
    (:func:`_refit_noise`)."""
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


def calibrated_sigmas(raw: FloatArray, sig: FloatArray, relative: float) -> FloatArray:
    """Odometry sigmas (3,) plus the uncertainty of the calibration applied to them (a
    relative error ``relative`` on distance and turn): edges made before the calibration is
    known must not be trusted as if it were."""
    d = float(np.hypot(raw[0], raw[1]))
    extra = relative * np.array([d, d, abs(raw[2]) + d])
    return np.sqrt(sig ** 2 + extra ** 2)


class Gates:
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


def onto_leds(r: RobotNodes, rows: NDArray[np.int64], pred: FloatArray) -> FloatArray:
    """``pred`` translated so that the footprints of LED ``rows`` land on their LEDs."""
    shift = footprint_misses(r.leds, np.tile(pred, (len(rows), 1)), rows).mean(axis=0)
    return np.array([pred[0] + shift[0], pred[1] + shift[1], pred[2]])
