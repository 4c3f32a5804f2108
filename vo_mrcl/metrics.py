"""Accuracy of trajectories against ground truth. Never imports an estimator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.estimates import Trajectory
from vo_mrcl.geometry import FloatArray, interpolate_se2, wrap_angle

MAX_TRUTH_GAP_NS = 200_000_000  # estimates farther than this from a truth sample are not scored


@dataclass(frozen=True)
class Errors:
    """Per-pose errors of an estimate: ``stamps_ns`` (M,), ``horizontal_m`` (M,), ``yaw_rad`` (M,)
    for the estimate poses that fall within the ground truth's coverage."""

    robot: str
    stamps_ns: NDArray[np.int64]
    horizontal_m: FloatArray
    yaw_rad: FloatArray
    index: NDArray[np.int64]  # index of each scored pose in the estimate


def pose_errors(estimate: Trajectory, truth: Trajectory) -> Errors:
    """Horizontal position and yaw errors, with the truth interpolated at the estimate times.

    Estimates outside the truth's time span, or farther than ``MAX_TRUTH_GAP_NS`` from the
    nearest truth sample (e.g. a gap in Vicon), are not scored.
    """
    if len(estimate) == 0 or len(truth) < 2:
        empty = np.zeros(0)
        return Errors(estimate.robot, np.zeros(0, np.int64), empty, empty, np.zeros(0, np.int64))
    t = estimate.stamps_ns
    inside = (t >= truth.stamps_ns[0]) & (t <= truth.stamps_ns[-1])
    pos = np.searchsorted(truth.stamps_ns, t).clip(1, len(truth) - 1)
    gap = np.minimum(np.abs(truth.stamps_ns[pos] - t), np.abs(t - truth.stamps_ns[pos - 1]))
    keep = np.flatnonzero(inside & (gap <= MAX_TRUTH_GAP_NS))
    true = interpolate_se2(truth.stamps_ns, truth.poses, t[keep])
    est = estimate.poses[keep]
    horizontal = np.hypot(est[:, 0] - true[:, 0], est[:, 1] - true[:, 1])
    yaw = wrap_angle(est[:, 2] - true[:, 2])
    return Errors(estimate.robot, t[keep], horizontal, yaw, keep)
