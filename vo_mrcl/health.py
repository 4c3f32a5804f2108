"""Is an estimate still consistent with its LED observations? The ``degraded`` status.

A robot whose estimate stops agreeing with its observations (most of them rejected over a
window, or a filter re-localized it by more than its uncertainty allowed) must not be reported
``ok``: the spans are reported, and the covariance there is widened to cover the disagreement,
so that it says the estimate is uncertain.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import overload

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.geometry import FloatArray
from vo_mrcl.graph import LedMeasurements, RobotNodes, footprint_misses

# Within DEGRADED_WINDOW_S around an observation, at least DEGRADED_MIN_OBSERVATIONS LED
# observations of which more than DEGRADED_REJECTED_SHARE disagree with the estimate.
DEGRADED_WINDOW_S = 10.0
DEGRADED_MIN_OBSERVATIONS = 10
DEGRADED_REJECTED_SHARE = 0.5
# The covariance of a degraded span grows by this percentile of its rejected observations'
# footprint misses (per axis): either the estimate or those observations are that far off.
MISS_PERCENTILE = 90.0
SAME_PLACE_M = 0.05  # LEDs closer than this are one place


def disagreement_spans(stamps_ns: NDArray[np.int64], accepted: NDArray[np.bool_],
                       window_s: float = DEGRADED_WINDOW_S,
                       min_observations: int = DEGRADED_MIN_OBSERVATIONS,
                       rejected_share: float = DEGRADED_REJECTED_SHARE) -> NDArray[np.int64]:
    """(K, 2) start/end ns of the spans where a robot's estimate stops agreeing with its LED
    observations: around each observation (+- half the window) there are at least
    ``min_observations`` of which more than ``rejected_share`` were rejected. The windows of
    such observations, merged where less than a window apart, are the spans: an estimate that
    jumped onto the wrong LED agrees with it in between and disagrees at both ends."""
    order = np.argsort(stamps_ns, kind="stable")
    t, ok = np.asarray(stamps_ns, np.int64)[order], np.asarray(accepted, bool)[order]
    if not len(t):
        return np.zeros((0, 2), np.int64)
    half = round(0.5 * window_s * 1e9)
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right")
    rejected = np.r_[0, np.cumsum(~ok)]
    n, bad = hi - lo, rejected[hi] - rejected[lo]
    flagged = t[(n >= min_observations) & (bad > rejected_share * n)]
    if not len(flagged):
        return np.zeros((0, 2), np.int64)
    cut = np.flatnonzero(np.diff(flagged) > 4 * half) + 1
    starts, ends = flagged[np.r_[0, cut]] - half, flagged[np.r_[cut, len(flagged)] - 1] + half
    return np.stack([np.maximum(starts, t[0]), np.minimum(ends, t[-1])], axis=-1)


def disagreeing(r: RobotNodes) -> NDArray[np.bool_]:
    """Which of ``r``'s LED measurements (M,) lie in a :func:`disagreement_spans` span of its
    current gating: where the estimate may have followed wrong LEDs part of the way, so their
    residuals say nothing about the noise or the odometry calibration."""
    t = r.stamps_ns[r.leds.node]
    inside = np.zeros(len(t), bool)
    for a, b in disagreement_spans(t, r.leds.active):
        inside |= (t >= a) & (t <= b)
    return inside


@dataclass
class Relocalization:
    """A filter found a robot lost (its LEDs kept failing the gate after agreeing) at
    ``lost_ns`` and re-localized it at ``back_ns`` onto the LED at ``place_xy``, ``jump_m``
    from its estimate: either its odometry or those LEDs were wrong by about that much. Until
    an LED at another place agrees with it (``end_ns``, or the robot's next loss), the
    estimate rests on them alone: consistently wrong ids would look the same."""

    lost_ns: int
    back_ns: int
    jump_m: float
    place_xy: tuple[float, float]
    tolerance_m: float  # the robot's position uncertainty when it was lost, at the gate
    end_ns: int | None = None  # None: never confirmed (see RelocalizationLog)


def jump_tolerance(var_xy_m2: float, gate_chi2: float) -> float:
    """The distance a re-localization may move a robot within its pre-loss position
    uncertainty (trace ``var_xy``) at the gate's chi-square quantile; farther is a jump,
    nearer only re-tightens the estimate."""
    return float(np.sqrt(gate_chi2 * 0.5 * var_xy_m2))


@dataclass
class RelocalizationLog:
    """One robot's losses and re-localizations in a filter (the EKF, online), and whether an
    LED at another place has confirmed the last one yet.

    ``lose`` when its LEDs keep failing the gate (with its horizontal position variance then);
    ``relocalize`` at the first LED that passes again (a jump beyond the pre-loss uncertainty
    at the gate is recorded: :func:`jump_tolerance`); ``confirm`` with later accepted LEDs
    while ``awaiting_confirmation``: one at another place, agreeing within that uncertainty,
    ends the span (right after a re-localization the covariance is wide enough to let a wrong
    one pass). A robot lost again before any confirmation stays unconfirmed: the smaller jumps
    its widened covariance allows are not recorded and do not end the span."""

    gate_chi2: float
    history: list[Relocalization] = field(default_factory=list)
    losses: int = 0
    _lost: tuple[int, float] | None = field(default=None, init=False)  # (ns, var) while lost

    @property
    def lost(self) -> bool:
        return self._lost is not None

    def lose(self, stamp_ns: int, var_xy_m2: float) -> None:
        self._lost = (stamp_ns, var_xy_m2)
        self.losses += 1

    def relocalize(self, stamp_ns: int, jump_m: float, place_xy: FloatArray) -> None:
        assert self._lost is not None
        lost_ns, var = self._lost
        self._lost = None
        tolerance = jump_tolerance(var, self.gate_chi2)
        if jump_m <= tolerance:
            return
        if self.awaiting_confirmation:
            self.history[-1].end_ns = lost_ns
        self.history.append(Relocalization(lost_ns, stamp_ns, jump_m,
                                           (float(place_xy[0]), float(place_xy[1])), tolerance))

    @property
    def awaiting_confirmation(self) -> bool:
        return bool(self.history) and self.history[-1].end_ns is None

    def confirm(self, stamp_ns: int, places_xy: FloatArray, misses_m: FloatArray) -> None:
        """Accepted LEDs at ``stamp_ns``: their positions (K, 2) and footprint misses (K,)
        before the update."""
        last = self.history[-1]
        far = np.hypot(*(np.asarray(places_xy) - last.place_xy).T) > SAME_PLACE_M
        if np.any(far & (np.asarray(misses_m) <= last.tolerance_m)):
            last.end_ns = stamp_ns


def smoothed_back(jump: Relocalization, stamps_ns: NDArray[np.int64], smoothed_xy: FloatArray,
                  filtered_xy: FloatArray) -> Relocalization:
    """The re-localization as seen by a smoother: it also moved the poses just before the
    loss (as far back as its window reaches), so the span starts at the first of the
    contiguous nodes before ``lost_ns`` whose smoothed position left the filtered one by more
    than the tolerance."""
    before = np.flatnonzero(stamps_ns < jump.lost_ns)
    moved = np.hypot(*(smoothed_xy[before] - filtered_xy[before]).T) > jump.tolerance_m
    k = len(before)
    while k > 0 and moved[k - 1]:
        k -= 1
    if k == len(before):
        return jump
    return dataclasses.replace(jump, lost_ns=int(stamps_ns[before[k]]))


@overload
def degraded(stamps_ns: NDArray[np.int64], leds: LedMeasurements, poses: FloatArray,
             covs: FloatArray, relocalizations: Sequence[Relocalization] = ()
             ) -> tuple[NDArray[np.int64], FloatArray, str]: ...


@overload
def degraded(stamps_ns: NDArray[np.int64], leds: LedMeasurements, poses: FloatArray,
             covs: None, relocalizations: Sequence[Relocalization] = ()
             ) -> tuple[NDArray[np.int64], None, str]: ...


def degraded(stamps_ns: NDArray[np.int64], leds: LedMeasurements, poses: FloatArray,
             covs: FloatArray | None, relocalizations: Sequence[Relocalization] = ()
             ) -> tuple[NDArray[np.int64], FloatArray | None, str]:
    """Spans where a robot's estimate disagrees with its LED observations: where most of them
    (``leds``, ``active`` = accepted) disagree with the estimate ``poses`` (N, 3) at the nodes
    ``stamps_ns`` (N,) (:func:`disagreement_spans`), and the filters' ``relocalizations``, as
    non-overlapping intervals; the world covariances widened there to cover the disagreement
    (``MISS_PERCENTILE`` of a span's rejected footprint misses, or the jump), and the reason to
    report (one part per span or jump)."""
    stamps = stamps_ns[leds.node]
    spans = disagreement_spans(stamps, leds.active)
    widened = None if covs is None or not (len(spans) or relocalizations) else covs.copy()
    parts = []
    for a, b in spans:
        rows = np.flatnonzero((stamps >= a) & (stamps <= b) & ~leds.active)
        miss = np.hypot(*footprint_misses(leds, poses[leds.node[rows]], rows).T)
        _widen(widened, stamps_ns, a, b, float(np.percentile(miss, MISS_PERCENTILE)))
        seen = int(np.sum((stamps >= a) & (stamps <= b)))
        parts.append(f"{(a - stamps_ns[0]) * 1e-9:.1f}-{(b - stamps_ns[0]) * 1e-9:.1f} s "
                     f"({len(rows)} of {seen} rejected, median miss "
                     f"{float(np.median(miss)):.2f} m)")
    ends = [int(j.end_ns if j.end_ns is not None else stamps_ns[-1]) for j in relocalizations]
    for jump, end in zip(relocalizations, ends, strict=True):
        _widen(widened, stamps_ns, jump.lost_ns, end, jump.jump_m)
        confirmed = ("until an LED elsewhere agreed" if jump.end_ns is not None
                     else "never confirmed by an LED elsewhere")
        parts.append(f"{(jump.lost_ns - stamps_ns[0]) * 1e-9:.1f}-"
                     f"{(end - stamps_ns[0]) * 1e-9:.1f} s (lost, re-localized by "
                     f"{jump.jump_m:.2f} m at {(jump.back_ns - stamps_ns[0]) * 1e-9:.1f} s, "
                     f"{confirmed}: its odometry or its LED ids were wrong)")
    found = [*spans.tolist(), *[[j.lost_ns, e] for j, e in zip(relocalizations, ends,
                                                               strict=True)]]
    intervals = union_of(np.asarray(found, np.int64).reshape(-1, 2))
    if not parts:
        return intervals, covs, ""
    more = f" and {len(parts) - 3} more spans" if len(parts) > 3 else ""
    return intervals, widened, ("LED observations disagree with the estimate at "
                                + ", ".join(parts[:3]) + more)


def union_of(intervals_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """The union of (start, end) intervals (K, 2), as sorted non-overlapping intervals."""
    out: list[list[int]] = []
    for a, b in sorted(intervals_ns.tolist()):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return np.asarray(out, np.int64).reshape(-1, 2)


def _widen(covs: FloatArray | None, stamps_ns: NDArray[np.int64], a: int, b: int,
           sigma_m: float) -> None:
    """Add ``sigma_m`` squared to both horizontal variances of the nodes from ``a`` to ``b``."""
    if covs is not None:
        inside = (stamps_ns >= a) & (stamps_ns <= b)
        covs[inside, :2, :2] += np.eye(2) * sigma_m ** 2
