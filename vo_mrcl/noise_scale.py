"""Noise from the data: are a solution's residuals as large as the noise model says?

Odometry (applied): each robot's odometry noise is the [noise] random walk in four components
(distance, sideways, yaw per metre, yaw per turn: ``factors.ODOMETRY_COMPONENTS``). Between two
nodes with an LED, at least ``MIN_LEG_TRAVEL_M`` apart, the odometry is one leg; its residual
at the solution, with the share of it the estimate absorbed (the joint marginal of the leg's
two poses), gives each component's variance scale by restricted maximum likelihood
(:func:`odometry_variance_scales`, one Fisher-scoring step per round of the batch solve). A
wrong [noise] misweights odometry against the LEDs (e.g. yaw drift trusted 2x too much while
distance is trusted 7x too little).

LEDs (reported): a factor with whitened residual r (m dof) and leverage h = tr(A Sigma A^T) has
E|r|^2 = s^2 (m - h) when the true noise is s times the modelled one: s^2 = sum |r|^2 /
sum (m - h), robust to outliers by capping each |r|^2 (:func:`robust_scale`). Errors shared by
neighbouring factors (a bias common to the captures of one stop) are absorbed with the poses
and do not show, so the LED scale is a floor of the true noise; it is reported, not applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from vo_mrcl.factors import ODOMETRY_COMPONENTS, odometry_variances
from vo_mrcl.gating import chi2_threshold, median_scale
from vo_mrcl.geometry import FloatArray, compose_increments, se2_adjoint, se2_between
from vo_mrcl.graph import Problem, RobotNodes
from vo_mrcl.metrics import spread_sample
from vo_mrcl.scenario import NoiseSettings

MIN_REDUNDANCY = 0.2
MIN_FACTORS = 30  # fewer usable factors than this: no estimate
# Factors per robot evaluated, evenly spread: a joint marginal of two poses costs ~10 ms, and a
# few hundred dof already give the scale within ~10 %.
LED_SAMPLE = 400
# Odometry legs per robot, evenly spread: with 100 instead of 200 the 20-minute robustness logs
# lost ~25 % of their accuracy.
LEG_SAMPLE = 200
MOVED_M = 1e-3  # a leg with less travel (distance + MOVED_M_PER_RAD * turn) is a stop
MOVED_M_PER_RAD = 0.1
# Legs span at least this much travel where the robot travelled enough for LEG_SAMPLE of them.
# Between two camera frames (1-2 cm) the along-track residual is mostly the odometry floor and
# the poses' LED error: the distance noise estimated from such legs stayed at 3-4x the truth on
# the 20-minute robustness logs (0.005 against 0.0015 m per sqrt(m)); from 0.1 m legs it came
# within 25 %. A shorter log keeps every leg it has (one per camera frame): there the spread of
# the estimate outweighs that bias.
MIN_LEG_TRAVEL_M = 0.1
# A round lowers a variance scale by at most this factor: a scoring step from far above the
# truth overshoots below it (0.066 -> 0.0016 against 0.02 on the 2-robot robustness log). A
# step up is taken whole: an odometry the model underrates must be free to grow at once.
MAX_SCALE_DROP = 10.0
MAX_RELATIVE_ERROR = 1.0  # an odometry component less well determined than this keeps its scale
# Components estimated (of factors.ODOMETRY_COMPONENTS): not the sideways one, which for a
# differential drive is the heading change within an increment (geometry, not a random walk);
# residuals the solution leaves sideways are the LEDs' noise leaking into the odometry.
ESTIMATED_COMPONENTS = (True, False, True, True)
SIGNIFICANCE = 2.0  # standard errors by which the data must contradict a scale to move it
SCALE_RANGE = (1e-3, 1e3)  # variance scales are clipped to these (0.03x-30x the sigma)
CAP_PROBABILITY = 0.999  # residuals beyond this quantile count as at it
ROUNDS = 5
# Robust kernel width from the data: residuals beyond TAIL_SIGMAS robust sigmas count as gross
# errors; the width stays within KERNEL_WIDTH_RANGE (sigmas).
TAIL_SIGMAS = 4.0
KERNEL_WIDTH_RANGE = (1.0, 3.0)


def robust_scale(chi2_values: FloatArray, leverage: FloatArray, dof: int) -> float | None:
    """The noise scale s from squared whitened residuals (K,) and leverages (K,) of factors of
    ``dof`` dimensions (see the module docstring); None with too few informative factors.

    s^2 = sum |r|^2 / sum (m - h) (unbiased whatever the directions the estimate absorbed),
    each |r|^2 capped at the ``CAP_PROBABILITY`` quantile of its distribution at the current
    s (a few rounds from the median), so that the outliers a gate let through do not count."""
    h = np.asarray(leverage, float)
    q = np.asarray(chi2_values, float)
    keep = (dof - h) / dof > MIN_REDUNDANCY
    if int(keep.sum()) < MIN_FACTORS:
        return None
    q, red = q[keep], dof - h[keep]
    s2 = float(np.median(q / red * dof)) / chi2_threshold(0.5, dof)
    cap = chi2_threshold(CAP_PROBABILITY, dof)
    for _ in range(ROUNDS):
        s2 = float(np.sum(np.minimum(q, cap * s2 * red / dof)) / np.sum(red))
    return math.sqrt(s2)


def _statistics(factor: gtsam.NonlinearFactor, values: gtsam.Values, cov: FloatArray
                ) -> tuple[float, float]:
    """Squared whitened residual and leverage of one Gaussian factor at ``values`` with the
    joint marginal ``cov`` of its keys (in the factor's key order)."""
    lin = factor.linearize(values)
    A, b = lin.jacobian()
    return float(b @ b), float(np.trace(A @ cov @ A.T))


def led_scale(problem: Problem, r: RobotNodes, values: gtsam.Values, covs_body: FloatArray
              ) -> float | None:
    """Scale of robot ``r``'s LED measurement noise, from its active LED factors (without the
    robust kernel) and its poses' marginal covariances (N, 3, 3)."""
    active = np.flatnonzero(r.leds.active)
    rows = active[spread_sample(len(active), LED_SAMPLE)]
    if not len(rows):
        return None
    plain = problem.led_factors(r, rows, robust=False)
    robust = problem.led_factors(r, rows)
    q, h = np.zeros(len(rows)), np.zeros(len(rows))
    for k, i in enumerate(rows):
        cov = covs_body[int(r.leds.node[i])]
        q[k] = _statistics(plain[k], values, cov)[0]
        # The leverage of the system the solver solved: the kernel's weight is in it.
        h[k] = _statistics(robust[k], values, cov)[1]
    return robust_scale(q, h, 2)


@dataclass(frozen=True)
class Legs:
    """A robot's odometry between two nodes with an active LED measurement, composed: the
    nodes each leg joins, ``start`` and ``end`` (L,), its motion (L, 3), the covariance of that
    motion per variance term of :func:`factors.odometry_variances` (5, L, 3, 3) at unit scales
    (the floors first), and ``overlap``: the legs' summed travel over the travel they cover
    (1 when they are disjoint; overlapping legs share errors, so count as fewer)."""

    start: NDArray[np.int64]
    end: NDArray[np.int64]
    motion: FloatArray
    terms: FloatArray
    overlap: float = 1.0


def leg_covariances(chain: FloatArray, terms: FloatArray, start: NDArray[np.int64],
                    end: NDArray[np.int64]) -> FloatArray:
    """Covariances (5, L, 3, 3) at their ends of the legs from nodes ``start`` to ``end`` (L,)
    along the composed increments ``chain`` (K+1, 3) with variance ``terms`` (5, K, 3), each
    increment carried to its leg's end by its adjoint."""
    lengths = end - start
    leg = np.repeat(np.arange(len(start)), lengths)
    idx = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths) \
        + np.repeat(start, lengths)
    Ad = se2_adjoint(se2_between(chain[end[leg]], chain[idx + 1]))
    cov = np.zeros((len(terms), len(start), 3, 3))
    for t in range(len(terms)):
        np.add.at(cov[t], leg, np.einsum("kij,kj,klj->kil", Ad, terms[t, idx], Ad))
    return cov


def odometry_legs(problem: Problem, r: RobotNodes, at_most: int = LEG_SAMPLE) -> Legs:
    """An even sample of robot ``r``'s legs in which it moved (see :class:`Legs`), each from
    an LED node to the first one at least ``MIN_LEG_TRAVEL_M`` further on (on a short log:
    the next one it moved to, see there), at the robot's current calibration; the increments
    of a leg are carried to its end by their adjoints. Stops make no legs (a robot standing
    still says nothing about its odometry noise)."""
    m = r.leds
    raw, corr, _ = problem.odometry(r)
    distance = np.hypot(raw[:, 0], raw[:, 1])
    travel = np.concatenate([[0.0], np.cumsum(distance + MOVED_M_PER_RAD * np.abs(raw[:, 2]))])
    nodes = np.unique(m.node[m.active])
    at = travel[nodes]
    length = MIN_LEG_TRAVEL_M if len(at) and at[-1] - at[0] >= at_most * MIN_LEG_TRAVEL_M \
        else MOVED_M
    nxt = np.searchsorted(at, at + length, side="left")
    has_end = nxt < len(nodes)
    starts, ends = nodes[has_end], nodes[nxt[has_end]]
    pick = spread_sample(len(starts), at_most)
    start, end = starts[pick], ends[pick]
    terms = odometry_variances(distance, raw[:, 2], problem.noise)
    chain = compose_increments(corr)
    return Legs(start, end, se2_between(chain[start], chain[end]),
                leg_covariances(chain, terms, start, end),
                travel_overlap(travel[start], travel[end]))


def travel_overlap(lo: FloatArray, hi: FloatArray) -> float:
    """Summed length of the intervals [lo, hi] (sorted by ``lo``) over the length of their
    union (1 if they are disjoint or there are none)."""
    if not len(lo):
        return 1.0
    union = 0.0
    cur_lo, cur_hi = float(lo[0]), float(hi[0])
    for a, b in zip(lo[1:], hi[1:], strict=True):
        if a > cur_hi:
            union += cur_hi - cur_lo
            cur_lo, cur_hi = float(a), float(b)
        else:
            cur_hi = max(cur_hi, float(b))
    union += cur_hi - cur_lo
    return float(np.sum(hi - lo)) / union if union > 0.0 else 1.0


def joint_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                    pairs: list[tuple[int, int]]) -> FloatArray:
    """Joint marginal covariances (P, 6, 6) of the key ``pairs`` at ``values`` (each in its
    pair's order), what ``gtsam.Marginals.jointMarginalCovariance`` gives. Every variable that
    is in no pair is eliminated once, and the joints come from the small Bayes tree of those
    left: a joint from the whole tree costs ~1-5 ms each, from the small one ~0.1 ms."""
    if not pairs:
        return np.zeros((0, 6, 6))
    keys = np.asarray(values.keys(), dtype=np.int64)
    others = keys[~np.isin(keys, np.asarray(pairs, dtype=np.int64))]
    _, rest = graph.linearize(values).eliminatePartialMultifrontal(others.tolist())
    small = rest.eliminateMultifrontal()
    return np.stack([small.jointMarginalCovariance(list(pair)).fullMatrix() for pair in pairs])


def leg_pairs(legs: Legs, r: RobotNodes) -> list[tuple[int, int]]:
    """The keys (start, end) of each leg of robot ``r``."""
    return [(r.key(int(a)), r.key(int(b))) for a, b in zip(legs.start, legs.end, strict=True)]


def leg_residuals(legs: Legs, r: RobotNodes, values: gtsam.Values, joints: FloatArray,
                  covariance: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Residuals (L, 3) of the legs at ``values`` (tangent at the leg's motion) and their
    covariances (L, 3, 3): the leg's own ``covariance`` (L, 3, 3) less the part the estimate
    absorbed (the joint marginal (L, 6, 6) of its two poses carried through the leg's
    Jacobian)."""
    unit = gtsam.noiseModel.Unit.Create(3)
    v = np.zeros((len(legs.start), 3))
    Sv = np.zeros_like(covariance)
    for k, (a, b) in enumerate(leg_pairs(legs, r)):
        f = gtsam.BetweenFactorPose2(a, b, gtsam.Pose2(*legs.motion[k]), unit)
        H, rhs = f.linearize(values).jacobian()
        v[k], Sv[k] = -rhs, covariance[k] - H @ joints[k] @ H.T
    return v, Sv


def _inlier_legs(v: FloatArray, W: FloatArray, Sv: FloatArray) -> NDArray[np.bool_]:
    """Legs (L,) whose residual fits the others': the residual's squared norm against its
    expectation, scaled by the legs' median, below the ``CAP_PROBABILITY`` quantile. A leg
    across a jump (a stretch of wrong LED ids, a re-localization) would otherwise make the
    noise of a whole robot."""
    chi2 = np.einsum("li,lij,lj->l", v, W, v)
    redundancy = np.maximum(np.einsum("lii->l", W @ Sv), 1e-9)
    ratio = chi2 / redundancy * 3.0  # per leg, ~ s^2 chi-square(3)
    s2 = float(np.median(ratio)) / chi2_threshold(0.5, 3)
    return ratio <= chi2_threshold(CAP_PROBABILITY, 3) * s2


def odometry_variance_scales(problem: Problem, robots: list[RobotNodes],
                             graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
                             ) -> dict[str, FloatArray | None]:
    """New variance scales (4,) of each robot's odometry components from its legs' residuals
    at the solution ``values`` of ``graph`` (None: too few legs); the joint marginals of all
    the robots' legs come from one elimination (:func:`joint_marginals`)."""
    legs = {r.name: odometry_legs(problem, r) for r in robots}
    usable = [r for r in robots if len(legs[r.name].start) >= MIN_FACTORS]
    joints = joint_marginals(graph, values,
                             [pair for r in usable for pair in leg_pairs(legs[r.name], r)])
    out: dict[str, FloatArray | None] = {r.name: None for r in robots}
    first = 0
    for r in usable:
        n = len(legs[r.name].start)
        out[r.name] = _scoring_step(r, legs[r.name], values, joints[first:first + n])
        first += n
    return out


def _scoring_step(r: RobotNodes, legs: Legs, values: gtsam.Values, joints: FloatArray
                  ) -> FloatArray:
    """New variance scales (4,) of robot ``r`` from its ``legs`` and their joint marginals
    (L, 6, 6), by one Fisher-scoring step of restricted maximum likelihood: S theta = q,
    S_kj = sum tr(P Q_k P Q_j), q_k = sum (W v)' Q_k (W v), with W the leg's information and
    P = W Sigma_v W. Components the legs do not determine (relative standard error above
    ``MAX_RELATIVE_ERROR``, e.g. turns of a robot that never turns in place) keep their scale,
    as do those left out of ``ESTIMATED_COMPONENTS``."""
    theta = r.odometry_variance_scale
    Q = legs.terms[1:]  # (4, L, 3, 3) at unit scale
    cov = legs.terms[0] + np.tensordot(theta, Q, axes=1)
    v, Sv = leg_residuals(legs, r, values, joints, cov)
    W = np.linalg.inv(cov)
    keep = _inlier_legs(v, W, Sv)
    W, Sv, v, Q = W[keep], Sv[keep], v[keep], Q[:, keep]
    floor = legs.terms[0][keep]
    P = W @ Sv @ W
    Wv = np.einsum("lij,lj->li", W, v)
    PQ = np.einsum("lij,kljm->klim", P, Q)  # (4, L, 3, 3)
    S = np.einsum("klij,mlji->km", PQ, PQ)
    q = np.einsum("li,klij,lj->k", Wv, Q, Wv)
    f = np.einsum("klij,lji->k", PQ, P @ floor)
    free = (np.diag(S) > 1e-12) & np.asarray(ESTIMATED_COMPONENTS)
    new = theta.copy()
    while free.any():
        idx, fixed = np.flatnonzero(free), np.flatnonzero(~free)
        Si = np.linalg.inv(S[np.ix_(idx, idx)])
        est = Si @ (q[idx] - f[idx] - S[np.ix_(idx, fixed)] @ theta[fixed])
        # Standard error of each scale (Fisher information S/2 over the legs' overlap), relative
        # to the larger of its estimate and its current value: a component the model underrates
        # must be free to grow.
        std = np.sqrt(2.0 * np.maximum(np.diag(Si), 0.0) * legs.overlap)
        rel = std / np.maximum(np.abs(est), theta[idx])
        worst = int(np.argmax(rel))
        if rel[worst] <= MAX_RELATIVE_ERROR:
            # A scale moves only where the data contradict it (beyond SIGNIFICANCE standard
            # errors): residuals of a model that is right up to small systematic errors would
            # otherwise nudge it on every log.
            moved = np.abs(est - theta[idx]) > SIGNIFICANCE * std
            step = np.maximum(est, theta[idx] / MAX_SCALE_DROP)
            new[idx] = np.where(moved, np.clip(step, *SCALE_RANGE), theta[idx])
            break
        free[idx[worst]] = False
    return new


def led_scales(problem: Problem, tree: list[RobotNodes], values: gtsam.Values,
               covs_body: dict[str, FloatArray]) -> dict[str, float | None]:
    """Per robot of ``tree``: its LED noise scale (None where not estimable)."""
    return {r.name: led_scale(problem, r, values, covs_body[r.name]) for r in tree}


def estimated_noise(noise: NoiseSettings, variance_scale: FloatArray) -> dict[str, float]:
    """The ``[noise]`` random-walk settings that a robot's variance scales (4,) amount to: what
    a user puts in the scenario to fix them."""
    return {name: float(getattr(noise, name) * math.sqrt(s))
            for name, s in zip(ODOMETRY_COMPONENTS, variance_scale, strict=True)}


def huber_width(contamination: float) -> float:
    """Huber's minimax kernel width k (sigmas) for a Gaussian with a share ``contamination``
    of gross errors: 2 phi(k) / k - 2 Phi(-k) = eps / (1 - eps) (Huber 1964; eps = 0.05 gives
    the usual 1.4), by bisection (the left side falls with k). Clipped to
    ``KERNEL_WIDTH_RANGE``."""
    lo, hi = KERNEL_WIDTH_RANGE
    eps = min(max(contamination, 0.0), 0.5)

    def excess(k: float) -> float:
        pdf = math.exp(-0.5 * k * k) / math.sqrt(2.0 * math.pi)
        return 2.0 * pdf / k - math.erfc(k / math.sqrt(2.0)) - eps / (1.0 - eps)

    if excess(hi) >= 0.0:
        return hi
    if excess(lo) <= 0.0:
        return lo
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0.0 else (lo, mid)
    return 0.5 * (lo + hi)


def led_contamination(d: FloatArray) -> float | None:
    """Share of gross errors among whitened LED residual norms ``d`` (M,) of 2-dof factors:
    those beyond ``TAIL_SIGMAS`` times their robust scale, less the share a clean
    chi-square(2) has there. None with fewer than ``MIN_FACTORS``."""
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    if len(d) < MIN_FACTORS:
        return None
    s = median_scale(d)
    if s <= 0.0:
        return None
    clean = math.exp(-0.5 * TAIL_SIGMAS**2)  # chi-square(2) beyond TAIL_SIGMAS^2
    return max(0.0, float(np.mean(d > TAIL_SIGMAS * s)) - clean)


def kernel_widths(problem: Problem, tree: list[RobotNodes], poses: dict[str, FloatArray]
                  ) -> dict[str, float | None]:
    """Per robot of ``tree``: the robust kernel width its LED residuals at ``poses`` call for
    (:func:`huber_width` of :func:`led_contamination` over all its measurements, gated or not:
    the kernel guards against the gross errors the gate has not caught)."""
    out: dict[str, float | None] = {}
    for r in tree:
        eps = led_contamination(problem.whitened_residuals(r, poses[r.name]))
        out[r.name] = None if eps is None else huber_width(eps)
    return out
