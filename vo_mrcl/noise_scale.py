"""Noise scales from the data: are a solution's residuals as large as the noise model says?

A factor with whitened residual r (m dof) and leverage h = tr(A Sigma A^T) (A its whitened
Jacobian, Sigma the marginal covariance of the variables it touches: the share of its error the
estimate absorbed) has E|r|^2 = s^2 (m - h) when the true noise is s times the modelled one
(variance component estimation): s^2 = sum |r|^2 / sum (m - h), robust to the outliers a gate
let through by capping each |r|^2 (:func:`robust_scale`). Factors the estimate absorbs almost
entirely (redundancy (m - h) / m below ``MIN_REDUNDANCY``) say nothing about s and are left
out. Errors shared by neighbouring factors (a bias common to the captures of one stop) are
absorbed with the poses and do not show: the scale is a floor of the true noise there.

Per robot: the LED measurement scale over an even sample of its active LED factors, and the
odometry scale over an even sample of its odometry factors into LED nodes (their joint
marginals are the cost). One shot, at the solution: the two scales are not re-estimated
jointly, so where both are off each is only roughly right (within ~25 % in the tests); they are
reported, not applied.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from vo_mrcl.gating import chi2_threshold
from vo_mrcl.geometry import FloatArray
from vo_mrcl.graph import Problem, RobotNodes
from vo_mrcl.metrics import spread_sample

MIN_REDUNDANCY = 0.2
MIN_FACTORS = 30  # fewer usable factors than this: no estimate
# Factors per robot evaluated, evenly spread: a joint marginal of two poses costs ~10 ms, and a
# few hundred dof already give the scale within ~10 %.
LED_SAMPLE = 400
ODOMETRY_SAMPLE = 80
CAP_PROBABILITY = 0.999  # residuals beyond this quantile count as at it
ROUNDS = 5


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


def odometry_scale(problem: Problem, r: RobotNodes, values: gtsam.Values,
                   marginals: gtsam.Marginals) -> float | None:
    """Scale of robot ``r``'s odometry noise, from an even sample of its odometry factors into
    LED nodes and the joint marginals of their two poses."""
    # Edges into nodes with an LED: the ones the estimate does not absorb entirely (choosing
    # factors by their redundancy does not bias the scale).
    into_led = np.unique(r.leds.node[r.leds.active]) - 1
    into_led = into_led[(into_led >= 0) & (into_led < len(r.stamps_ns) - 1)]
    pick = into_led[spread_sample(len(into_led), ODOMETRY_SAMPLE)]
    stats = []
    for f in problem.odometry_factors(r, pick):
        keys = gtsam.KeyVector(list(f.keys()))
        cov = marginals.jointMarginalCovariance(keys).fullMatrix()
        stats.append(_statistics(f, values, cov))
    if not stats:
        return None
    q, h = np.asarray(stats).T
    return robust_scale(q, h, 3)


def noise_scales(problem: Problem, tree: list[RobotNodes], values: gtsam.Values,
                 marginals: gtsam.Marginals, covs_body: dict[str, FloatArray]
                 ) -> dict[str, dict[str, float | None]]:
    """Per robot of ``tree``: ``{"led": s, "odometry": s}`` (None where not estimable)."""
    return {r.name: {"led": led_scale(problem, r, values, covs_body[r.name]),
                     "odometry": odometry_scale(problem, r, values, marginals)}
            for r in tree}
