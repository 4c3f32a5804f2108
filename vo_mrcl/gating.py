"""Statistical gating of LED observations: innovations tested against their predicted covariance.

An LED observation z with prediction h(x) from a pose of covariance P (GTSAM body tangent) is
accepted when d2 = e^T (H P H^T + R)^-1 e, e = z - h(x), is below the chi-square quantile of the
configured probability (2 dof). After an excursion P has grown, so returning observations pass;
a wrong ID lands on another LED, metres away, and fails. Where the predicted footprint's
uncertainty also covers another map LED the position cannot tell the two apart and the decoded
ID decides: such acceptances are counted apart (``by_id``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.geometry import FloatArray

# Re-localization (the EKF and online): a robot whose LEDs agreed before and then fail the gate
# this many times in a row is lost, and its pose uncertainty widens by RELOCALIZE_SIGMA.
LOST_AFTER_REJECTIONS = 5
RELOCALIZE_SIGMA = (1.0, 1.0, 0.5)  # m, m, rad


def chi2_threshold(probability: float, dof: int = 2) -> float:
    """Quantile of the chi-square distribution (2 dof in closed form: -2 ln(1 - p))."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability {probability} must be in (0, 1)")
    if dof == 2:
        return -2.0 * math.log1p(-probability)
    from scipy.special import gammaincinv  # scipy.stats takes a second to import

    return 2.0 * float(gammaincinv(0.5 * dof, probability))


def mahalanobis2(e: FloatArray, H: FloatArray, P: FloatArray, R: FloatArray) -> FloatArray:
    """d2 (M,) of innovations ``e`` (M, m) with Jacobians ``H`` (M, m, 3), pose covariances
    ``P`` (M, 3, 3) and measurement covariances ``R`` (M, m, m)."""
    S = H @ P @ np.transpose(H, (0, 2, 1)) + R
    sol = np.linalg.solve(S, e[..., None])[..., 0]
    return np.maximum(np.sum(e * sol, axis=1), 0.0)


def footprint_ambiguous(pose: FloatArray, P: FloatArray, footprint_base: FloatArray,
                        own_led_xy: FloatArray, map_xy: FloatArray, threshold: float
                        ) -> NDArray[np.bool_]:
    """Per observation (M,): does the predicted footprint's uncertainty also cover another map
    LED than its own? ``pose`` (M, 3), ``P`` (M, 3, 3) body covariances, ``footprint_base``
    (M, 2), ``own_led_xy`` (M, 2), ``map_xy`` (L, 2)."""
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    f = footprint_base
    q = pose[:, :2] + np.stack([c * f[:, 0] - s * f[:, 1], s * f[:, 0] + c * f[:, 1]], -1)
    # q = t + R f; body perturbation: dt = R dv, d(R f) = R [-f_y, f_x] w.
    J = np.zeros((len(pose), 2, 3))
    J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1] = c, -s, s, c
    J[:, 0, 2] = -s * f[:, 0] - c * f[:, 1]
    J[:, 1, 2] = c * f[:, 0] - s * f[:, 1]
    C = J @ P @ np.transpose(J, (0, 2, 1)) + np.eye(2) * 1e-12
    Ci = np.linalg.inv(C)
    d = map_xy[None, :, :] - q[:, None, :]  # (M, L, 2)
    d2 = np.einsum("mli,mij,mlj->ml", d, Ci, d)
    other = np.hypot(*(map_xy[None, :, :] - own_led_xy[:, None, :]).transpose(2, 0, 1)) > 1e-6
    return np.any((d2 <= threshold) & other, axis=1)


@dataclass
class GateCounts:
    """How many LED observations each rule accepted or rejected."""

    accepted: int = 0  # consistent with the prediction and no other LED
    by_id: int = 0  # consistent, but another LED too: the decoded ID decided
    rejected: int = 0  # inconsistent with the prediction

    def add(self, other: GateCounts) -> None:
        self.accepted += other.accepted
        self.by_id += other.by_id
        self.rejected += other.rejected

    def as_dict(self) -> dict[str, int]:
        return {"accepted": self.accepted, "accepted_by_id": self.by_id,
                "rejected": self.rejected}


def median_scale(d: FloatArray) -> float:
    """The scale s of whitened 2-dof residual norms ``d`` (M,), robustly: their median
    against a clean chi-square(2)'s (1 for residuals as large as their model says)."""
    return float(np.median(d)) / math.sqrt(chi2_threshold(0.5, 2))
