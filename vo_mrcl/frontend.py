"""The LED front end: rolling-shutter images to LED observations (paper Section II-B1).

Stages, each a function of its own so that it can be tested on small synthetic images:

1. **ROI** (:func:`find_candidates`): the grey image is subsampled (area average), binarized
   with a threshold above the background level, and the dark stripes are closed with a
   vertical kernel as long as the longest half period the scenario's LEDs can draw; each
   connected blob whose fill matches a disk template is a candidate, mapped back to a padded
   ROI at full resolution.
2. **Geometry** (:func:`measure_disk`, :func:`disk_centre`): the stripes cut the disk, so the
   intensity centroid is biased. Each fully lit row gives a sub-pixel chord (left and right
   half-level crossings of that row's own plateau); the chord midpoints give ``u`` and the
   chord half-widths ``w(y)^2 = r^2 - (y - v)^2`` give ``v`` and ``r`` by linear least
   squares. The centre is then refined by an ellipse through the undistorted chord ends
   (readout motion shears and stretches the disk, distortion bends it), corrected for a
   tilted camera's ellipse offset and distorted back. A clipped disk (:func:`saturated_refit`)
   is measured on its clean rows, its radius by a model of the clipped, blurred rim (the
   half-level chord of a clipped edge lies outside the rim). Disks that reach the image border
   are rejected (contract rule 8).
3. **ID** (:func:`lit_extent`, :func:`stripe_transitions`, :func:`decode_stripes`,
   :func:`fit_stripe_period`, :func:`combine_decodes`): the row profile over the LED's central
   columns is split into lit and dark runs with a low threshold (a dim stripe of a bloomed real
   LED still counts); each run boundary inside the LED is placed where the profile crosses the
   mean of its two runs; the edges are fitted by a line whose slope is half the stripe period
   ``1 / (f * row_time)`` rows. Independently, a sinusoid scanned over frequency is fitted to the
   envelope-normalized profile, with a Cramer-Rao sigma (so few stripes still decode) and the
   chi-square of every mapped LED's period. Each period is matched to the scenario's LED
   frequencies with a tolerance and a posterior confidence; ``led_id = 0`` when two LEDs stay
   plausible or the two decodes disagree.
4. **Position** (:func:`position_camera`): eqs. (1)-(5) in the contract's optical frame (x right,
   y down, z along the optical axis): the ray through the undistorted centre is scaled so that
   the point lies at the LED's known height above the camera (eq. 4 with the camera height from
   the extrinsic); eq. (3) ``H = f R / r`` is kept as a consistency check.

:func:`detect_leds` runs the stages on one image; :func:`detect_log` runs them on every image of
a log and writes one ``/<robot>/led`` message per detected LED. The camera's row time is
measured from the decoded stripes (:class:`RowTimeTracker`) and used once it is significantly
off the scenario's (:func:`detect_leds_timed` does so within one image).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.special import ndtr

from vo_mrcl.errors import FrontEndError
from vo_mrcl.geometry import FloatArray, float3, quat_to_rotation
from vo_mrcl.logio import LogReader, LogWriter, parse_topic
from vo_mrcl.records import Image, LedObservation
from vo_mrcl.scenario import Camera, Led, Scenario
from vo_mrcl.settings import FrontEndSettings

NAN = float("nan")


# --- settings and results ------------------------------------------------------------------------


@dataclass(frozen=True)
class DiskFit:
    """Sub-pixel LED disk in full-image pixels."""

    u: float
    v: float
    radius_px: float
    covariance: FloatArray  # (2, 2) of (u, v), px^2
    rows_used: int
    edges_px: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))  # (n, 2) chord ends


@dataclass(frozen=True)
class StripeDecode:
    """Stripe period and the LED it identifies."""

    period_rows: float  # NaN if fewer than two stripe transitions are inside the disk
    led_id: int  # 0 = ambiguous or unknown
    confidence: float  # posterior of the best candidate, 0..1
    best_id: int  # the nearest candidate even when ambiguous (0 if none)
    transitions: int
    sigma_rows: float = NAN  # of period_rows


@dataclass(frozen=True)
class Detection:
    """One LED found in one image.

    ``position_camera_m`` (3,) is in the optical frame; ``pixel_covariance`` (2, 2) in px^2.
    ``height_from_radius_m`` is eq. (3) ``f R / r``; ``height_from_map_m`` is the LED height
    above the camera from the map and the extrinsic (eq. 4). ``radius_consistent`` is False when
    they disagree by more than the settings' tolerance: a wrong ID or a reflection.
    """

    u: float
    v: float
    radius_px: float
    led_id: int
    id_confidence: float
    stripe_period_rows: float
    stripe_period_sigma_rows: float
    position_camera_m: FloatArray
    pixel_covariance: FloatArray
    height_from_radius_m: float
    height_from_map_m: float
    radius_consistent: bool
    contrast_dn: float
    transitions: int

    def to_observation(self, robot: str, stamp_ns: int, leds: Mapping[int, Led]) -> LedObservation:
        """The contract message (``position_world`` from the map, NaN when not decoded)."""
        led = leds.get(self.led_id) if self.led_id else None
        world = float3(led.position_world_m) if led else (NAN, NAN, NAN)
        return LedObservation(
            robot=robot,
            stamp_ns=stamp_ns,
            led_id=self.led_id,
            position_world_m=world,
            position_camera_m=float3(self.position_camera_m),
            u=self.u,
            v=self.v,
            radius_px=self.radius_px,
            pixel_covariance=tuple(float(c) for c in self.pixel_covariance.ravel()),
            frame_id=f"{robot}/camera_optical",
        )


# --- stage 1: candidates -------------------------------------------------------------------------


def stripe_periods_rows(camera: Camera, leds: Mapping[int, Led]) -> dict[int, float]:
    """Stripe period in rows of every LED: ``1 / (f * row_time)`` (the contract's model)."""
    return {i: 1.0 / (led.frequency_hz * camera.row_time_s) for i, led in leds.items()}


def expected_radius_px(camera: Camera, led: Led) -> float:
    """Eq. (3) inverted, ``r = f R / H``, H from the map and the camera height (NaN if <= 0)."""
    height = led.position_world_m[2] - camera.translation_base_camera_m[2]
    if height <= 0:
        return NAN
    return math.sqrt(camera.fx * camera.fy) * led.radius_m / height


def subsample_factor(camera: Camera, leds: Mapping[int, Led], settings: FrontEndSettings) -> int:
    """ROI search factor: explicit, or a third of the smallest expected LED radius."""
    if settings.subsample:
        return settings.subsample
    radii = [r for r in (expected_radius_px(camera, led) for led in leds.values())
             if math.isfinite(r)]
    if not radii:
        return 1
    # A disk of half the expected radius (tilt, a poorly known LED size) still spans three
    # subsampled pixels: a blob the threshold cannot miss.
    return int(max(1, min(settings.max_subsample, min(radii) // 3)))


@dataclass(frozen=True)
class _Background:
    level: float
    sigma: float


def _background(small: np.ndarray) -> _Background:
    """Median and robust sigma of the (mostly LED-free) subsampled image, from its histogram.

    The sigma is the larger of the MAD's and the upper half's spread (the 84th percentile less
    the median): a dark background's noise is clipped at 0 from below, never from above.
    """
    hist = cv2.calcHist([small], [0], None, [256], [0, 256]).ravel().astype(np.float64)
    cdf = np.cumsum(hist)
    half = 0.5 * cdf[-1]
    median = float(np.searchsorted(cdf, half))
    upper = float(np.searchsorted(cdf, 0.8413 * cdf[-1])) - median
    dev = np.abs(np.arange(256) - median)
    order = np.argsort(dev, kind="stable")
    mad_idx = np.searchsorted(np.cumsum(hist[order]), half)
    mad = float(dev[order[min(mad_idx, 255)]])
    return _Background(median, _noise_sigma(mad, upper))


def _noise_sigma(mad: float, upper: float) -> float:
    """Robust noise sigma from a level's median absolute deviation and its upper spread (84th
    percentile less median): the larger of the two, since a dark background's noise is clipped
    at 0 from below, never from above; at least half a DN."""
    return max(1.4826 * mad, upper, 0.5)


def find_candidates(
    grey: np.ndarray,
    camera: Camera,
    leds: Mapping[int, Led],
    settings: FrontEndSettings,
) -> tuple[list[tuple[int, int, int, int]], _Background]:
    """Stage 1: padded full-resolution ROIs ``(x0, y0, x1, y1)`` (exclusive ends) of LED blobs."""
    H, W = grey.shape
    k = subsample_factor(camera, leds, settings)
    if k > 1:  # whole k x k blocks: OpenCV's integer-factor area average is the fast one
        small = cv2.resize(grey[:max(k, H // k * k), :max(k, W // k * k)],
                           (max(1, W // k), max(1, H // k)), interpolation=cv2.INTER_AREA)
    else:
        small = grey
    sh = small.shape[0]
    # A subsampled pixel is a whole k x k block of the image.
    bg = _background(small)
    thr = bg.level + max(0.5 * settings.min_contrast_dn, settings.threshold_sigma * bg.sigma)
    mask: np.ndarray = (small > thr).astype(np.uint8)  # uint8; cv2 returns MatLike
    if not mask.any():
        return [], bg
    periods = stripe_periods_rows(camera, leds)
    half_period = 0.5 * max(periods.values()) if periods else 0.0
    kh = math.ceil(half_period / k) + 2
    kh = max(3, min(kh, sh))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((kh, 1), np.uint8))
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    # Labelling costs per pixel: only the box around the (sparse) blobs is labelled.
    bx, by, bw, bh = cv2.boundingRect(mask)
    _, _, stats, _ = cv2.connectedComponentsWithStats(mask[by:by + bh, bx:bx + bw],
                                                      connectivity=8)
    stats[:, 0] += bx
    stats[:, 1] += by
    min_diam_small = 2.0 * settings.min_radius_px / k
    rois = []
    for x, y, w, h, area in stats[1:]:
        # Disk template: a blob no smaller than the smallest LED, round, and filling its ellipse
        # (the dilation adds a ring of one small pixel, so compare with the grown template).
        if max(w, h) < min_diam_small or area < 2:
            continue
        if area < settings.min_fill * math.pi / 4 * w * h:
            continue
        # The blob already holds the dilation's ring; a disk larger than it grows its ROI.
        pad_x = 0.1 * w * k + k + 4
        pad_y = 0.1 * h * k + k + 4
        x0 = max(0, int(x * k - pad_x))
        y0 = max(0, int(y * k - pad_y))
        x1 = min(W, math.ceil((x + w) * k + pad_x))
        y1 = min(H, math.ceil((y + h) * k + pad_y))
        rois.append((x0, y0, x1, y1))
    return rois, bg


# --- stage 2: geometry ---------------------------------------------------------------------------


def _running_max(profile: np.ndarray, window: int) -> np.ndarray:
    """Max over ``window`` rows centred on each row (the lit-stripe envelope)."""
    window = max(1, window | 1)
    col = profile.astype(np.float32).reshape(-1, 1)
    return cv2.dilate(col, np.ones((window, 1), np.uint8),
                      borderType=cv2.BORDER_REPLICATE).ravel().astype(np.float64)


def _edge_crossings(
    A: np.ndarray, rows: np.ndarray, levels: np.ndarray, predicted: np.ndarray, rising: bool,
    half_window: int = 7,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel column where each row crosses its level, nearest to the predicted edge.

    Only a window of ``2 * half_window + 1`` columns around the prediction is read (speed).
    ``rising``: dark to lit going right (a left edge). Returns (column, ok).
    """
    w = A.shape[1]
    offs = np.arange(-half_window, half_window + 1)
    cols = np.round(predicted).astype(int)[:, None] + offs[None, :]
    inside = (cols[:, :-1] >= 0) & (cols[:, 1:] <= w - 1)
    cols = np.clip(cols, 0, w - 1)
    vals = A[rows[:, None], cols]
    a, b = vals[:, :-1], vals[:, 1:]
    lv = levels[:, None]
    cross = ((a < lv) & (b >= lv)) if rising else ((a >= lv) & (b < lv))
    cross &= inside & (a != b)
    with np.errstate(divide="ignore", invalid="ignore"):
        pos = cols[:, :-1] + (lv - a) / (b - a)
    dist = np.where(cross, np.abs(pos - predicted[:, None]), np.inf)
    j = np.argmin(dist, axis=1)
    idx = np.arange(len(rows))
    return pos[idx, j], np.isfinite(dist[idx, j])


def _chords(
    A: np.ndarray, rows: np.ndarray, levels: np.ndarray, u: float, half_width: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel left/right level crossings of ``rows`` near ``u -+ half_width`` (ROI columns).

    Each row has its own level because rows at a stripe edge are only partly exposed.
    Returns (left, right, ok); ``ok`` is False where an edge is not found near its prediction
    (outside the ROI, or the row is not a clean chord).
    """
    left, okl = _edge_crossings(A, rows, levels, u - half_width, rising=True)
    right, okr = _edge_crossings(A, rows, levels, u + half_width, rising=False)
    return left, right, okl & okr & (right > left)


def _fit_circle_rows(
    y: np.ndarray, left: np.ndarray, right: np.ndarray, v0: float, r0: float
) -> tuple[float, float, float, FloatArray] | None:
    """(u, v, r, cov(u, v)) from chords: midpoints give u, ``w^2 + t^2 = c + 2 dv t`` gives v, r."""
    mid = 0.5 * (left + right)
    half = 0.5 * (right - left)
    if len(y) < 3:
        return None
    # Near the top and bottom a chord end is nearly horizontal: its crossing along the row is
    # ill-conditioned, so those rows are left out of the v, r fit (but kept for u).
    t = y - v0
    use = half >= 0.3 * r0
    if use.sum() < 3 or np.ptp(t[use]) < 0.2 * r0:
        return None
    tw, hw = t[use], half[use]
    wgt = 1.0 / hw  # residual in w^2 is 2 w dw: weight to make it a residual in w
    M = np.stack([np.ones_like(tw), 2.0 * tw], axis=1) * wgt[:, None]
    b = (hw * hw + tw * tw) * wgt
    sol, *_ = np.linalg.lstsq(M, b, rcond=None)
    c, dv = float(sol[0]), float(sol[1])
    r2 = c + dv * dv
    if r2 <= 0:
        return None
    r = math.sqrt(r2)
    v = v0 + dv
    # Uncertainties from the scatter of the residuals (in px of chord half-width).
    res_w = (b - M @ sol) / 2.0
    dof = max(1, len(tw) - 2)
    s2_w = float(res_w @ res_w) / dof
    try:
        cov_sol = np.linalg.inv(M.T @ M) * (4.0 * s2_w)
        var_v = float(cov_sol[1, 1])
    except np.linalg.LinAlgError:
        var_v = NAN
    var_u = float(np.var(mid)) / max(1, len(mid) - 1) if len(mid) > 1 else NAN
    u = float(np.mean(mid))
    return u, v, r, np.diag([var_u, var_v])


def measure_disk(
    A: np.ndarray,
    csum: np.ndarray,
    background: float,
    plateau: float,
    periods_rows: list[float],
    settings: FrontEndSettings,
) -> DiskFit | None:
    """Stage 2 on one ROI ``A`` (h, w) float, with its :func:`row_cumsum` ``csum``: the disk in
    ROI pixels, or None.

    ``plateau`` is the lit level, ``periods_rows`` the scenario's stripe periods (they set the
    window of the lit-row envelope, so a row at a stripe edge is not taken for a lit row).
    """
    h, w = A.shape
    contrast = plateau - background
    on = background + 0.5 * contrast < A
    row_any = on.any(axis=1)
    rows = np.flatnonzero(row_any)
    if len(rows) < 3:
        return None
    # Pass 1: integer chords of the binary mask give a rough circle.
    first = np.argmax(on[rows], axis=1)
    last = w - 1 - np.argmax(on[rows, ::-1], axis=1)
    mid0 = 0.5 * (first + last)
    u0 = float(np.median(mid0))
    half0 = 0.5 * (last - first + 1)
    rough = _fit_circle_rows(rows.astype(float), first - 0.5, last + 0.5,
                             float(np.mean(rows)), float(half0.max()))
    if rough is None or not (0.5 * half0.max() <= rough[2] <= 2.0 * half0.max() + 2):
        u, v, r = u0, 0.5 * (rows[0] + rows[-1]), max(float(half0.max()),
                                                       0.5 * (rows[-1] - rows[0] + 1))
    else:
        u, v, r = rough[0], rough[1], rough[2]
    window = math.ceil(max(periods_rows)) + 3 if periods_rows else int(2 * r)
    fit: DiskFit | None = None
    for _ in range(2):  # pass 2 twice: the second uses the refined circle for the masks
        y_lo = max(0, math.ceil(v - r))
        y_hi = min(h - 1, math.floor(v + r))
        if y_hi - y_lo < 2:
            return None
        ys = np.arange(y_lo, y_hi + 1)
        hw = np.sqrt(np.maximum(r * r - (ys - v) ** 2, 0.0))
        prof = _band_mean(csum, ys, u, np.maximum(0.6 * hw, 1.0))
        env = _running_max(prof, window)
        with np.errstate(divide="ignore", invalid="ignore"):
            prof_s = (prof - background) / np.maximum(env - background, 1e-6)
        lit = (prof_s >= settings.lit_level) & (prof - background >= 0.5 * settings.min_contrast_dn)
        lit &= hw >= 2.0
        if lit.sum() < 3:
            return None
        levels = background + 0.5 * (prof[lit] - background)
        left, right, ok = _chords(A, ys[lit], levels, u, hw[lit])
        if ok.sum() < 3:
            return None
        res = _fit_circle_rows(ys[lit][ok].astype(float), left[ok], right[ok], v, r)
        if res is None:
            return None
        u, v, r, cov = res
        yk = ys[lit][ok].astype(float)
        ends = np.concatenate([np.stack([left[ok], yk], 1), np.stack([right[ok], yk], 1)])
        fit = DiskFit(u, v, r, cov, int(ok.sum()), ends)
    return fit


def fit_conic_centre(points: np.ndarray) -> FloatArray | None:
    """Centre (2,) of the conic ``a x^2 + b xy + c y^2 + d x + e y + f = 0`` nearest (in the
    algebraic sense) to ``points`` (n, 2); None unless it is an ellipse."""
    if len(points) < 8:
        return None
    mean = points.mean(axis=0)
    scale = float(points.std()) or 1.0
    x, y = ((points - mean) / scale).T
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    a, b, c, d, e, _ = np.linalg.svd(design, full_matrices=False)[2][-1]
    if b * b - 4 * a * c >= 0:
        return None
    centre = np.linalg.solve(np.array([[2 * a, b], [b, 2 * c]]), -np.array([d, e]))
    return mean + scale * centre


def _ideal_px(camera: Camera, uv: np.ndarray) -> FloatArray:
    """Pixels (..., 2) of a distortion-free camera with the same fx, fy, cx, cy."""
    xy = camera.normalized(uv)
    return np.stack([camera.fx * xy[..., 0] + camera.cx, camera.fy * xy[..., 1] + camera.cy], -1)


def _image_px(camera: Camera, ideal: np.ndarray) -> FloatArray:
    """Inverse of :func:`_ideal_px`: the camera's own (distorted) pixels (..., 2)."""
    ray = np.stack([(ideal[..., 0] - camera.cx) / camera.fx, (ideal[..., 1] - camera.cy)
                    / camera.fy, np.ones(ideal.shape[:-1])], -1)
    return camera.project(ray)


def ellipse_centre_offset_px(camera: Camera, centre_ideal: np.ndarray, radius_px: float
                             ) -> FloatArray:
    """Image of a horizontal disk's centre, less the centre of the disk's image (ideal px).

    A disk parallel to the image plane images to a circle centred on its centre's image; with
    the camera tilted off vertical the image is an ellipse whose centre is off by about
    ``r^2 / f * tilt``. Found by projecting the rim of a disk of ``radius_px`` at that pixel.
    """
    up = quat_to_rotation(camera.quat_base_camera_xyzw).T @ np.array([0.0, 0.0, 1.0])
    f = math.sqrt(camera.fx * camera.fy)
    ray = np.array([(centre_ideal[0] - camera.cx) / camera.fx,
                    (centre_ideal[1] - camera.cy) / camera.fy, 1.0])
    e1 = np.cross(up, [0.0, 1.0, 0.0] if abs(up[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    a = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
    radius = radius_px / f * float(ray @ up) / float(np.linalg.norm(ray))
    rim = ray + radius * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    uv = np.stack([camera.fx * rim[:, 0] / rim[:, 2] + camera.cx,
                   camera.fy * rim[:, 1] / rim[:, 2] + camera.cy], 1)
    centre = fit_conic_centre(uv)
    return np.zeros(2) if centre is None else centre_ideal - centre


def ellipse_centre_covariance(points: np.ndarray, centre: np.ndarray) -> FloatArray | None:
    """Covariance (2, 2) of an ellipse's centre fitted to ``points`` (n, 2) whose errors are
    along the rows (chord ends), to first order about a circle: the distance from the centre
    is ``r + du cos a + dv sin a + e1 cos 2a + e2 sin 2a`` at the polar angle a, and a point's
    row error moves it by ``cos a``. The error variance is that of the residuals."""
    d = points - centre
    a = np.arctan2(d[:, 1], d[:, 0])
    J = np.stack([np.cos(a), np.sin(a), np.ones_like(a), np.cos(2 * a), np.sin(2 * a)], 1)
    w = 1.0 / np.maximum(np.cos(a) ** 2, 0.1)
    if len(points) <= 6:
        return None
    normal = J.T @ (J * w[:, None])
    try:
        inv = np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        return None
    rho = np.hypot(d[:, 0], d[:, 1])
    res = rho - J @ (inv @ (J.T @ (w * rho)))
    s2 = float(w @ res**2) / (len(points) - 5)
    return s2 * inv[:2, :2]


def disk_centre(camera: Camera, fit: DiskFit, offset_px: tuple[float, float]
                ) -> tuple[FloatArray, FloatArray]:
    """The LED centre's pixel (2,) and its covariance (2, 2) from a disk fit whose ROI starts
    at ``offset_px``.

    Large disks: the chord ends are undistorted and fitted by an ellipse (motion during the
    readout shears and stretches the disk; distortion bends it), whose centre is corrected
    for the tilt and distorted back. Small disks keep the row fit (distortion is near affine
    across them), corrected for the tilt alone.
    """
    uv = np.array([fit.u + offset_px[0], fit.v + offset_px[1]])
    centre, cov = None, fit.covariance
    if fit.radius_px >= 15.0 and len(fit.edges_px) >= 12:
        ideal = _ideal_px(camera, fit.edges_px + np.asarray(offset_px))
        centre = fit_conic_centre(ideal)
        if centre is not None:
            ellipse_cov = ellipse_centre_covariance(ideal, centre)
            cov = cov if ellipse_cov is None else ellipse_cov
    if centre is None or np.hypot(*(_image_px(camera, centre) - uv)) > 0.2 * fit.radius_px:
        centre, cov = _ideal_px(camera, uv), fit.covariance
    centre = centre + ellipse_centre_offset_px(camera, centre, fit.radius_px)
    return _image_px(camera, centre), cov


def clean_saturated_rows(
    profile: np.ndarray, v: float, radius_px: float, exposure_rows: float, saturated_dn: float
) -> np.ndarray:
    """ROI rows of the disk whose central band is clipped and that lie at least the exposure
    plus four rows from any unclipped row: every pixel of them saw the LED for the whole
    exposure, whatever the blur (up to about 2 px) spreads in from a stripe edge."""
    clipped = profile >= saturated_dn
    trim = math.ceil(exposure_rows) + 4
    dark = ~clipped.astype(bool)
    near_dark = cv2.dilate(dark.astype(np.uint8).reshape(-1, 1),
                           np.ones((2 * trim + 1, 1), np.uint8)).ravel().astype(bool)
    rows = np.flatnonzero(clipped & ~near_dark)
    return rows[np.abs(rows - v) <= 0.9 * radius_px]


def _edge_response(d: np.ndarray, a: np.ndarray, sigma: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pixel's share of a blurred straight edge ``d`` px inside it: a box of width ``a``
    (the pixel across the edge) convolved with a Gaussian of ``sigma``. Returns the share and
    its derivatives by ``d`` and by ``sigma`` (the box's integral of Phi is ``psi(z) = z Phi(z)
    + phi(z)``, and ``d(sigma psi(x / sigma)) / d sigma = phi(x / sigma)``)."""
    zp, zm = (d + 0.5 * a) / sigma, (d - 0.5 * a) / sigma
    norm = 1.0 / math.sqrt(2.0 * math.pi)
    pp, pm = norm * np.exp(-0.5 * zp * zp), norm * np.exp(-0.5 * zm * zm)
    cp, cm = ndtr(zp), ndtr(zm)
    share = sigma / a * (zp * cp + pp - zm * cm - pm)
    return share, (cp - cm) / a, (pp - pm) / a


def _rim_pixels(A: np.ndarray, u: float, v: float, radius_px: float, rows: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels from 5 columns inside to 6 outside the rim in ``rows`` (a clipped edge shows
    outside): value, distance from (u, v), and the widths (across, along the rim) of a pixel's
    footprint on the rim's normal."""
    hw = np.sqrt(np.maximum(radius_px**2 - (rows - v) ** 2, 1.0))
    outward = np.arange(-5, 7)
    cols = np.concatenate([np.round(u - hw)[:, None] - outward, np.round(u + hw)[:, None]
                           + outward], 1)
    rr = np.repeat(rows[:, None], cols.shape[1], axis=1)
    inside = (cols >= 0) & (cols < A.shape[1])
    cols, rr = cols[inside].astype(int), rr[inside]
    rho = np.hypot(cols - u, rr - v)
    cos_a = np.abs(cols - u) / np.maximum(rho, 1e-9)
    sin_a = np.abs(rr - v) / np.maximum(rho, 1e-9)
    return A[rr, cols].astype(float), rho, np.maximum(cos_a, sin_a), np.minimum(cos_a, sin_a)


def saturated_radius(
    A: np.ndarray, u: float, v: float, radius_px: float, rows: np.ndarray, background: float
) -> float | None:
    """Radius of a clipped disk, by fitting ``min(clip, b + G E(r - rho))`` to the pixels near
    its rim in ``rows``; E is a pixel's share of the blurred edge (:func:`_edge_response`; the
    footprint's width along the rim joins the blur as a variance), G the unclipped level and
    the blur are fitted with r. A half-level crossing of a clipped edge lies outside the rim
    by about ``s Phi^-1(1 - clip / 2G)``; this model has no such bias. None if it fails."""
    if rows.size < 4:
        return None
    rows = rows[np.linspace(0, rows.size - 1, min(rows.size, 32)).round().astype(int)]  # speed
    obs, rho, across, along = _rim_pixels(A, u, v, radius_px, rows)
    clip = float(A.max())

    def residuals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sig_eff = np.sqrt(p[1] ** 2 + along**2 / 12.0)
        share, d_d, d_s = _edge_response(p[0] - rho, across, sig_eff)
        model = background + p[2] * share
        free = model < clip
        J = np.stack([p[2] * d_d, p[2] * d_s * p[1] / sig_eff, share], 1) * free[:, None]
        return np.where(free, model, clip) - obs, J

    p = np.array([radius_px, 1.0, 2.0 * (clip - background)])  # r, blur sigma, unclipped level
    res, J = residuals(p)
    damping = 1e-3
    for _ in range(30):  # Levenberg-Marquardt
        H = J.T @ J
        step = np.linalg.solve(H + damping * np.diag(np.diag(H) + 1e-9), -J.T @ res)
        trial = p + step
        trial[1] = max(trial[1], 0.05)
        trial[2] = max(trial[2], clip - background)
        res_t, J_t = residuals(trial)
        if res_t @ res_t < res @ res:
            p, res, J, damping = trial, res_t, J_t, damping * 0.3
            if abs(step[0]) < 1e-3:
                break
        else:
            damping *= 10.0
            if damping > 1e6:
                break
    r = float(p[0])
    if not (math.isfinite(r) and abs(r - radius_px) < 0.2 * radius_px + 2):
        return None
    return float(r)


def saturated_refit(
    A: np.ndarray, fit: DiskFit, profile: np.ndarray, background: float, exposure_rows: float,
    settings: FrontEndSettings,
) -> DiskFit:
    """A clipped disk's fit redone on its clean rows (:func:`clean_saturated_rows`) alone.

    A clipped row's half-level chord lies outside the rim by an amount that grows with the
    row's unclipped level, which is lower at stripe edges; on clean rows it is the same for
    every row, so their chord ends are concentric with the rim and give the centre, and the
    rim model (:func:`saturated_radius`) gives the radius. The fit is kept where they fail.
    """
    clean = clean_saturated_rows(profile, fit.v, fit.radius_px, exposure_rows,
                                 settings.saturated_dn)
    keep = np.isin(np.round(fit.edges_px[:, 1]).astype(int), clean)
    u, v = fit.u, fit.v
    if keep.sum() >= 12:
        centre = fit_conic_centre(fit.edges_px[keep])
        if centre is not None and math.hypot(centre[0] - u, centre[1] - v) < 0.1 * fit.radius_px:
            u, v = float(centre[0]), float(centre[1])
    r = saturated_radius(A, u, v, fit.radius_px, clean, background)
    if r is None:
        return fit
    edges = fit.edges_px[keep] if keep.sum() >= 12 else fit.edges_px
    return replace(fit, u=u, v=v, radius_px=r, edges_px=edges)


# --- stage 3: ID ---------------------------------------------------------------------------------


def row_cumsum(A: np.ndarray) -> np.ndarray:
    """(h, w + 1) running sums along each row, for O(1) band means."""
    out = np.zeros((A.shape[0], A.shape[1] + 1))
    np.cumsum(A, axis=1, out=out[:, 1:])
    return out


def _band_mean(csum: np.ndarray, rows: np.ndarray, u: float, half: np.ndarray) -> np.ndarray:
    """Mean of each row over the columns within ``half`` of ``u`` (at least the nearest one)."""
    w = csum.shape[1] - 1
    lo = np.clip(np.ceil(u - half).astype(int), 0, w - 1)
    hi = np.clip(np.floor(u + half).astype(int), 0, w - 1)
    hi = np.maximum(hi, lo)
    return (csum[rows, hi + 1] - csum[rows, lo]) / (hi - lo + 1)


def row_profile(csum: np.ndarray, u: float, v: float, radius_px: float, rim_px: float = 0.0
                ) -> np.ndarray:
    """Mean of each ROI row (h,), from the ROI's :func:`row_cumsum`, over a central band of the
    disk (0.6 of the chord, >= 1 px; or the chord less ``rim_px`` at either end where that is
    wider).

    Rows outside the fitted disk use a band of 0.6 r, so an LED whose lit area is larger than
    the disk that was fitted (a bloomed real LED) still shows all its stripes.
    """
    ys = np.arange(csum.shape[0])
    dy2 = (ys - v) ** 2
    chord = np.sqrt(np.maximum(radius_px**2 - dy2, 0.0))  # half the chord
    inner = np.maximum(0.6 * chord, chord - rim_px) if rim_px > 0 else 0.6 * chord
    band = np.where(dy2 < radius_px**2, inner, 0.6 * radius_px)
    return _band_mean(csum, ys, u, np.maximum(band, 1.0))


def _runs(lit: np.ndarray) -> list[tuple[int, int, bool]]:
    """(start, end exclusive, lit) runs of a boolean array."""
    if lit.size == 0:
        return []
    change = np.flatnonzero(np.diff(lit.astype(np.int8))) + 1
    bounds = [0, *change.tolist(), lit.size]
    return [(a, b, bool(lit[a])) for a, b in itertools.pairwise(bounds)]


# Lit and dark runs (start, end, lit) of a row profile and the LED's rows [top, bottom).
LitExtent = tuple[list[tuple[int, int, bool]], int, int] | None


def lit_extent(
    profile: np.ndarray,
    background: float,
    noise_dn: float,
    v: float,
    radius_px: float,
    periods_rows: list[float],
    settings: FrontEndSettings,
) -> LitExtent:
    """Lit and dark runs of the row profile and the LED's rows ``[top, bottom)``: its lit runs
    (joined across dark gaps of at most 1.5 half periods) and the fitted disk less 1.5 rows at
    top and bottom. None if no lit run is near the centre."""
    h = profile.size
    contrast = float(profile.max()) - background
    if contrast <= 0 or not periods_rows:
        return None
    # Lit: above a low floor (a dim stripe of a bloomed LED next to a bright one still counts)
    # and above half the local envelope over the shortest period (blur that fills the dark
    # gaps between fast stripes does not join them).
    floor = max(settings.stripe_floor * contrast, 3.0 * noise_dn)
    env = _running_max(profile, max(3, round(min(periods_rows))))
    lit = (profile - background > floor) & (profile - background > 0.5 * (env - background))
    half_min = 0.5 * min(periods_rows)
    half_max = 0.5 * max(periods_rows)
    min_run = max(1, round(0.3 * half_min))
    # Chatter at a threshold crossing: merge runs shorter than a third of the shortest stripe.
    merged: list[list] = []
    for a, b, state in _runs(lit):
        if merged and (b - a < min_run or merged[-1][2] == state):
            merged[-1][1] = b
            continue
        merged.append([a, b, state])
    runs = [(a, b, s) for a, b, s in merged]
    centre = min(max(round(v), 0), h - 1)
    idx = next((i for i, (a, b, s) in enumerate(runs) if s and a - half_max <= centre < b
                + half_max), None)
    if idx is None:
        return None
    lo = hi = idx
    gap = 1.5 * half_max + 2
    while lo - 2 >= 0 and runs[lo - 1][1] - runs[lo - 1][0] <= gap and runs[lo - 2][2]:
        lo -= 2
    while hi + 2 < len(runs) and runs[hi + 1][1] - runs[hi + 1][0] <= gap and runs[hi + 2][2]:
        hi += 2
    top = min(runs[lo][0], math.ceil(v - radius_px + 1.5))
    bottom = max(runs[hi][1], math.floor(v + radius_px - 1.5) + 1)
    return runs, max(top, 0), min(bottom, h)


def stripe_transitions(profile: np.ndarray, extent: LitExtent) -> np.ndarray:
    """Sub-row positions (ROI rows) of the stripe edges of one LED, in order, given the lit
    and dark runs of its row ``profile`` and its ``extent`` (:func:`lit_extent`).

    Each edge is placed where the profile crosses the mean of the two runs it separates, which
    is unbiased for a symmetric exposure ramp. Only boundaries strictly inside the LED's extent
    count, so the disk's own top and bottom edges are never taken for stripe edges.
    """
    if extent is None:
        return np.zeros(0)
    runs, top, bottom = extent
    inner = [r for r in runs if r[1] > top and r[0] < bottom]
    edges = []
    for (a0, b0, _), (a1, b1, _) in itertools.pairwise(inner):
        if b0 <= top or a1 >= bottom:
            continue
        lvl0 = float(np.median(profile[a0 + (b0 - a0 > 2): b0 - (b0 - a0 > 2)]))
        lvl1 = float(np.median(profile[a1 + (b1 - a1 > 2): b1 - (b1 - a1 > 2)]))
        level = 0.5 * (lvl0 + lvl1)
        # The low threshold puts the run boundary in the tail of a blurred ramp, several rows
        # from the mid-level: search both runs, keep the crossing nearest the boundary.
        p0, p1 = profile[a0:b1 - 1], profile[a0 + 1:b1]
        hit = ((p0 - level) * (p1 - level) <= 0) & (p0 != p1)
        best = None
        if hit.any():
            j = np.flatnonzero(hit)
            x = a0 + j + (level - p0[j]) / (p1[j] - p0[j])
            best = float(x[np.argmin(np.abs(x - (b0 - 0.5)))])
        if best is not None:
            edges.append(best)
    return np.asarray(edges)


def decode_stripes(
    edges: np.ndarray,
    periods_rows: Mapping[int, float],
    settings: FrontEndSettings,
) -> StripeDecode:
    """Stage 3: stripe period from consecutive edges, matched to the scenario's LED periods.

    Edge k sits at ``a + k h (+ d for odd k)``: h is half the period, d (fitted from five edges
    on) absorbs a duty cycle that is not 50 %. Edges off the line by more than a fifth of h are
    dropped (a blemish or a reflection) while three are left.
    """
    e = np.asarray(edges, dtype=float)
    n = len(e)
    if n < 2 or not periods_rows:
        return StripeDecode(NAN, 0, 0.0, 0, n)
    k = np.arange(n, dtype=float)
    keep = np.ones(n, bool)
    period = NAN
    sigma = NAN
    for _ in range(n):
        kk, ee = k[keep], e[keep]
        cols = [np.ones_like(kk), kk]
        if keep.sum() >= 5:
            cols.append((kk % 2).astype(float))
        M = np.stack(cols, axis=1)
        sol, *_ = np.linalg.lstsq(M, ee, rcond=None)
        res = ee - M @ sol
        h = float(sol[1])
        dof = len(ee) - M.shape[1]
        s2 = max(float(res @ res) / dof, 0.05**2) if dof > 0 else 0.3**2
        try:
            sigma = 2.0 * math.sqrt(s2 * float(np.linalg.inv(M.T @ M)[1, 1]))
        except np.linalg.LinAlgError:
            sigma = NAN
        period = 2.0 * h
        worst = int(np.argmax(np.abs(res)))
        if abs(res[worst]) > max(1.0, 0.2 * abs(h)) and keep.sum() > 3:
            keep[np.flatnonzero(keep)[worst]] = False
            continue
        break
    if not (period > 0 and math.isfinite(sigma)):
        return StripeDecode(NAN, 0, 0.0, 0, n)
    return match_period(period, sigma, periods_rows, settings, n)


def match_period(
    period: float,
    sigma: float,
    periods_rows: Mapping[int, float],
    settings: FrontEndSettings,
    transitions: int = 0,
) -> StripeDecode:
    """Posterior over the scenario's LEDs of a measured period (Gaussian in relative error).

    An 'unknown LED' hypothesis at the tolerance keeps a lone candidate from getting full
    confidence when it only just fits.
    """
    rel_sigma = max(sigma / period, settings.period_sigma_floor)
    tol = settings.period_tolerance
    errors = {i: period / p - 1.0 for i, p in periods_rows.items()}
    like = {i: math.exp(-0.5 * (err / rel_sigma) ** 2)
            for i, err in errors.items() if abs(err) <= tol}
    best = min(errors, key=lambda i: abs(errors[i]))
    if not like:
        return StripeDecode(period, 0, 0.0, 0, transitions, sigma)
    outlier = math.exp(-0.5 * (tol / rel_sigma) ** 2)
    total = sum(like.values()) + outlier
    conf = like[best] / total
    led_id = best if conf >= settings.min_id_confidence else 0
    return StripeDecode(period, led_id, conf, best, transitions, sigma)


@dataclass(frozen=True)
class PeriodFit:
    """Stripe period fitted to a row profile, with the evidence for each mapped LED.

    ``chi2_by_id`` is the least-squares cost of the best fit inside each LED's period window,
    less the best overall, in units of the (inflated) residual variance: 0 for the best LED;
    an LED faster than two rows is tried at its alias; one the scan does not reach is absent.
    """

    period_rows: float
    sigma_rows: float
    chi2_by_id: dict[int, float]


def _sinusoid_design(t: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """(K, N, 4) columns offset, slope, cos, sin for each frequency in ``omegas`` (K,)."""
    wt = omegas[:, None] * t[None, :]
    return np.stack([np.ones_like(wt), np.broadcast_to(t, wt.shape), np.cos(wt), np.sin(wt)],
                    axis=-1)


def _sinusoid_rss(t: np.ndarray, x: np.ndarray, omegas: np.ndarray) -> tuple[np.ndarray,
                                                                             np.ndarray]:
    """Residual sum of squares (K,) of ``x ~ c0 + c1 t + a cos(w t) + b sin(w t)`` for each w,
    and the coefficients (K, 4)."""
    cols = _sinusoid_design(t, omegas)
    gram = np.einsum("kni,knj->kij", cols, cols) + np.eye(4) * 1e-9
    rhs = np.einsum("kni,n->ki", cols, x)
    beta = np.linalg.solve(gram, rhs[..., None])[..., 0]
    rss = float(x @ x) - np.einsum("ki,ki->k", beta, rhs)
    return np.maximum(rss, 0.0), beta


def _correlation_inflation(t: np.ndarray, x: np.ndarray, omega: float, beta: np.ndarray
                           ) -> float:
    """Variance inflation ``(1 + rho) / (1 - rho)`` for the lag-1 correlation rho of the fit's
    residuals: a square wave's harmonics and a bloom's shape leave smooth residuals, which
    carry fewer independent samples than rows. A correlation within two sigmas of zero (white
    noise) is taken as zero."""
    res = x - _sinusoid_design(t, np.array([omega]))[0] @ beta
    den = float(res @ res)
    rho = float(res[1:] @ res[:-1]) / den if den > 0 else 0.0
    if rho < 2.0 / math.sqrt(x.size):  # not significant (white noise: sigma 1 / sqrt(n))
        return 1.0
    rho = min(rho, 0.9)
    return (1.0 + rho) / (1.0 - rho)


def fit_stripe_period(
    profile: np.ndarray,
    rows: tuple[int, int],
    periods_rows: Mapping[int, float],
    settings: FrontEndSettings,
) -> PeriodFit | None:
    """Stripe period by a least-squares sinusoid scanned over frequency (few stripes suffice).

    The profile's rows ``rows[0]:rows[1]`` are fitted by an offset, a slope and one sinusoid for
    every frequency of a grid eight times finer than the window's resolution, reaching a third
    beyond the map's shortest and longest periods; the best is refined by a parabola. Its
    variance is the Cramer-Rao one of that fit, ``2 s^2 / RSS''`` with ``s^2`` the residual
    variance (the square wave's harmonics count as noise) inflated for the residuals' lag-1
    correlation, so the sigma shrinks with the number of rows as ``N^-1.5``. None if fewer than
    6 rows or no map period fits.
    """
    lo, hi = rows
    n = hi - lo
    if n < 6 or not periods_rows:
        return None
    x = np.asarray(profile[lo:hi], dtype=float)
    t = np.arange(n, dtype=float) - 0.5 * (n - 1)
    w_lo = 2.0 * math.pi / (1.35 * max(periods_rows.values()))
    w_hi = min(2.0 * math.pi / (0.75 * min(periods_rows.values())), 0.95 * math.pi)
    step = 2.0 * math.pi / n / 8.0
    if w_hi <= w_lo + 2 * step:
        return None
    omegas = np.arange(w_lo, w_hi + step, step)
    rss, beta = _sinusoid_rss(t, x, omegas)
    k = int(np.argmin(rss[1:-1])) + 1 if omegas.size >= 3 else int(np.argmin(rss))
    w_best, curv = _parabola_min(omegas[k - 1:k + 2], rss[k - 1:k + 2])
    if not (curv > 0 and math.isfinite(w_best)):
        return None
    inflation = _correlation_inflation(t, x, float(omegas[k]), beta[k])
    s2 = max(float(rss[k]) / (n - 5), 1e-12) * inflation
    sigma_w = math.sqrt(2.0 * s2 / curv)
    period = 2.0 * math.pi / w_best
    chi2 = {}
    periods_of = 2.0 * math.pi / omegas
    for i, p in periods_rows.items():
        inside = np.abs(periods_of / apparent_period_rows(p) - 1.0) <= settings.period_tolerance
        if inside.any():
            chi2[i] = float(rss[inside].min() - rss[k]) / s2
    return PeriodFit(period, period * sigma_w / w_best, chi2)


def apparent_period_rows(period_rows: float) -> float:
    """The period a row sampling shows: a stripe faster than two rows aliases to the period of
    its frequency folded into half a cycle per row (an LED the map holds there is a plausible
    reading of a slow stripe)."""
    cycles = 1.0 / period_rows
    folded = abs(cycles - round(cycles))
    return 1.0 / folded if folded > 0 else math.inf


def _parabola_min(w: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Vertex abscissa and second derivative of the parabola through three points."""
    if w.size < 3:
        return NAN, NAN
    (w0, w1, w2), (y0, y1, y2) = w, y
    d01, d12, d02 = (y1 - y0) / (w1 - w0), (y2 - y1) / (w2 - w1), w2 - w0
    curv = 2.0 * (d12 - d01) / d02
    if curv <= 0:
        return NAN, curv
    vertex = 0.5 * (w0 + w1) - d01 / curv  # d01 is the slope at the midpoint of w0, w1
    return float(np.clip(vertex, w0, w2)), float(curv)


def decode_period_fit(
    fit: PeriodFit | None,
    periods_rows: Mapping[int, float],
    settings: FrontEndSettings,
) -> StripeDecode:
    """The ID of a fitted period: :func:`match_period` on its sigma, and only if every other
    mapped LED's best fit costs at least ``min_period_chi2`` more (else two are plausible)."""
    if fit is None:
        return StripeDecode(NAN, 0, 0.0, 0, 0)
    dec = match_period(fit.period_rows, fit.sigma_rows, periods_rows, settings)
    others = [c for i, c in fit.chi2_by_id.items() if i != dec.best_id]
    if dec.led_id and others and min(others) < settings.min_period_chi2:
        return replace(dec, led_id=0)
    return dec


def combine_decodes(
    edges: StripeDecode, fitted: StripeDecode, fit: PeriodFit | None = None,
    settings: FrontEndSettings | None = None,
) -> StripeDecode:
    """One ID from the edge-line decode and the sinusoid-fit decode (with the fit's evidence).

    Either decides alone (the edges are best on many sharp stripes, the fit on few), except
    that the edges' LED must not be ruled out by the fit (``min_period_chi2``): on stripes a
    few rows apart the edges can miss every other stripe and find a consistent, wrong period.
    When both decide for different LEDs, the fit wins only if it rules the edges' LED out four
    times over; else neither decides.
    """
    settings = settings or FrontEndSettings()
    chi2_edges = fit.chi2_by_id.get(edges.led_id, 0.0) if fit is not None else 0.0
    if edges.led_id and fitted.led_id and edges.led_id != fitted.led_id:
        return fitted if chi2_edges >= 4.0 * settings.min_period_chi2 else replace(fitted,
                                                                                   led_id=0)
    if fitted.led_id:
        return fitted
    if edges.led_id:
        return replace(edges, led_id=0) if chi2_edges >= settings.min_period_chi2 else edges
    return edges if math.isfinite(edges.period_rows) else fitted


def stripe_rows(rows: int, v: float, radius_px: float,
                extent: LitExtent) -> tuple[int, int]:
    """ROI rows ``[lo, hi)`` (of ``rows``) for the sinusoid fit: the disk less 1.5 rows at top
    and bottom, or the LED's lit ``extent`` (:func:`lit_extent`) less 2 rows at either end
    where that is longer (a bloom shows stripes beyond the fitted disk; the ends of either
    fade, which is not a stripe)."""
    half = max(radius_px - 1.5, 0.0)
    lo, hi = max(0, math.ceil(v - half)), min(rows, math.floor(v + half) + 1)
    if extent is not None:
        lo, hi = min(lo, extent[1] + 2), max(hi, extent[2] - 2)
    return lo, hi


def normalized_profile(profile: np.ndarray, background: float, periods_rows: list[float]
                       ) -> np.ndarray:
    """Row profile over its lit envelope (0 dark, 1 lit): a bloom's dim stripes and a
    saturated core's clipped ones weigh alike in the sinusoid fit."""
    env = _running_max(profile, math.ceil(max(periods_rows)) + 2)
    return (profile - background) / np.maximum(env - background, 1.0)


# --- stage 4: camera-frame position --------------------------------------------------------------


def position_camera(
    camera: Camera, u: float, v: float, height_m: float
) -> FloatArray:
    """Eqs. (1)-(5) in the contract's frame: the LED centre at ``height_m`` above the camera.

    Eqs. (1)-(2) become the undistorted normalized coordinates (x/z, y/z) of the pixel; eq. (5)
    scales the ray so that its vertical component is the height (z = H for an upward camera).
    With a tilted mount, 'vertical' is the floor's normal seen in the optical frame.
    """
    xn, yn = camera.normalized(np.array([u, v], dtype=float))
    ray = np.array([xn, yn, 1.0])
    up = quat_to_rotation(camera.quat_base_camera_xyzw).T @ np.array([0.0, 0.0, 1.0])
    along = float(up @ ray)
    if along <= 1e-9 or not math.isfinite(height_m):
        return np.full(3, NAN)
    return ray * (height_m / along)


# --- the whole front end on one image ------------------------------------------------------------


def detect_leds(
    grey: np.ndarray,
    camera: Camera,
    leds: Mapping[int, Led],
    settings: FrontEndSettings | None = None,
) -> list[Detection]:
    """Every fully visible LED in one (H, W) uint8 image, in order of ``v`` then ``u``."""
    settings = settings or FrontEndSettings()
    if not isinstance(grey, np.ndarray) or grey.ndim != 2 or grey.dtype != np.uint8:
        what = (f"{grey.dtype} array of shape {grey.shape}" if isinstance(grey, np.ndarray)
                else type(grey).__name__)
        raise FrontEndError(f"image: got a {what}; pass a (height, width) uint8 grey image")
    H, W = grey.shape
    if (camera.width, camera.height) != (W, H):
        raise FrontEndError(f"image is {W}x{H} but the scenario camera is "
                            f"{camera.width}x{camera.height}; fix [camera] width/height or "
                            "give this robot's own [robots.camera]")
    periods = stripe_periods_rows(camera, leds)
    rois, bg = find_candidates(grey, camera, leds, settings)
    found: list[Detection] = []
    for roi in rois:
        det = _detect_in_roi(grey, roi, bg, camera, leds, periods, settings)
        if det is None:
            continue
        # Two blobs of one LED (stripes the closing did not bridge) give one detection.
        dup = next((i for i, d in enumerate(found)
                    if math.hypot(d.u - det.u, d.v - det.v) < max(d.radius_px, det.radius_px)),
                   None)
        if dup is None:
            found.append(det)
        elif det.transitions > found[dup].transitions:
            found[dup] = det
    found.sort(key=lambda d: (d.v, d.u))
    return found


def identify(
    profile: np.ndarray,
    background: float,
    noise_dn: float,
    v: float,
    radius_px: float,
    periods: Mapping[int, float],
    settings: FrontEndSettings,
    fit_profile: np.ndarray | None = None,
) -> StripeDecode:
    """Stage 3 on one LED's row profile: the edge decode and the sinusoid-fit decode (on
    ``fit_profile`` if given: a wider band has less noise), combined (:func:`combine_decodes`)."""
    plist = list(periods.values())
    extent = lit_extent(profile, background, noise_dn, v, radius_px, plist, settings)
    edges = stripe_transitions(profile, extent)
    rows = stripe_rows(profile.size, v, radius_px, extent)
    wide = profile if fit_profile is None else fit_profile
    fit = fit_stripe_period(normalized_profile(wide, background, plist), rows, periods,
                            settings)
    return combine_decodes(decode_stripes(edges, periods, settings),
                           decode_period_fit(fit, periods, settings), fit, settings)


def _detect_in_roi(
    grey: np.ndarray,
    roi: tuple[int, int, int, int],
    bg: _Background,
    camera: Camera,
    leds: Mapping[int, Led],
    periods: Mapping[int, float],
    settings: FrontEndSettings,
) -> Detection | None:
    H, W = grey.shape
    x0, y0, x1, y1 = roi
    for _ in range(3):  # grow the ROI while the LED reaches one of its inner sides
        A = grey[y0:y1, x0:x1].astype(np.float32)
        border = np.concatenate([A[0], A[-1], A[:, 0], A[:, -1]])
        background = float(np.median(border))
        peak = float(A.max())
        if peak - background < settings.min_contrast_dn:
            return None
        bright = A[background + 0.5 * (peak - background) < A]
        plateau = float(np.median(bright))
        on = background + 0.5 * (plateau - background) < A
        grow = [on[:, 0].any() and x0 > 0, on[0].any() and y0 > 0,
                on[:, -1].any() and x1 < W, on[-1].any() and y1 < H]
        if not any(grow):
            break
        dx, dy = (x1 - x0) // 2 + 2, (y1 - y0) // 2 + 2
        x0 = max(0, x0 - dx) if grow[0] else x0
        y0 = max(0, y0 - dy) if grow[1] else y0
        x1 = min(W, x1 + dx) if grow[2] else x1
        y1 = min(H, y1 + dy) if grow[3] else y1
    else:
        return None
    csum = row_cumsum(A)
    fit = measure_disk(A, csum, background, plateau, list(periods.values()), settings)
    if fit is None:
        return None
    profile = row_profile(csum, fit.u, fit.v, fit.radius_px)
    if plateau >= settings.saturated_dn:
        fit = saturated_refit(A, fit, profile, background,
                              camera.exposure_s / camera.row_time_s, settings)
    centre, centre_cov = disk_centre(camera, fit, (x0, y0))
    u, v = float(centre[0]), float(centre[1])
    r = fit.radius_px
    m = settings.border_margin_px
    if r < settings.min_radius_px or u - r < m or v - r < m or u + r > W - 1 - m \
            or v + r > H - 1 - m:
        return None
    noise = _noise_sigma(float(np.median(np.abs(border - background))),
                         float(np.percentile(border, 84.13)) - background)
    wide = row_profile(csum, fit.u, fit.v, r, rim_px=1.5)
    ident = identify(profile, background, noise, fit.v, r, periods, settings, wide)
    f = math.sqrt(camera.fx * camera.fy)
    led = leds.get(ident.led_id) if ident.led_id else None
    radii = {led_.radius_m for led_ in leds.values()}
    if led is not None:
        height_map = led.position_world_m[2] - camera.translation_base_camera_m[2]
        height_radius = f * led.radius_m / r  # eq. (3)
        consistent = abs(height_radius / height_map - 1.0) <= settings.radius_height_tolerance
        pos = position_camera(camera, u, v, height_map)
    else:
        height_map = NAN
        # Undecoded: eq. (3) still gives a height if every LED has the same radius.
        height_radius = f * radii.pop() / r if len(radii) == 1 else NAN
        consistent = True
        pos = position_camera(camera, u, v, height_radius)
    floor2 = settings.pixel_sigma_floor_px ** 2
    cov = np.nan_to_num(centre_cov, nan=1.0) + np.eye(2) * floor2
    return Detection(
        u=u, v=v, radius_px=r, led_id=ident.led_id, id_confidence=ident.confidence,
        stripe_period_rows=ident.period_rows, stripe_period_sigma_rows=ident.sigma_rows,
        position_camera_m=pos, pixel_covariance=cov,
        height_from_radius_m=height_radius, height_from_map_m=height_map,
        radius_consistent=consistent, contrast_dn=plateau - background,
        transitions=ident.transitions,
    )


# --- row time from the stripes -------------------------------------------------------------------


@dataclass(frozen=True)
class RowTimeEstimate:
    """A camera's row time measured from the stripe periods of decoded LEDs (``1 / (f P)``)."""

    row_time_s: float
    sigma_s: float
    leds_used: int
    nominal_s: float  # the scenario's value

    @property
    def relative_error(self) -> float:
        """(nominal - measured) / measured: how much the scenario's value is too long."""
        return self.nominal_s / self.row_time_s - 1.0

    def replaces_nominal(self, settings: FrontEndSettings) -> bool:
        """Whether the measured row time is used instead of the scenario's: it rests on enough
        LEDs and differs from the nominal by more than twice its sigma."""
        return (self.leds_used >= settings.row_time_min_leds
                and abs(self.row_time_s - self.nominal_s) > 2.0 * self.sigma_s)


@dataclass
class RowTimeTracker:
    """Running weighted mean of ``log(row_time / nominal)`` over decoded LEDs, with a 4-sigma
    gate once five are in (a blemish or a reflection does not drag it)."""

    nominal_s: float
    min_rel_sigma: float = 0.002  # one LED's relative period sigma never believed below this
    sum_w: float = 0.0
    sum_wx: float = 0.0
    sum_wxx: float = 0.0
    count: int = 0

    def add(self, detections: list[Detection], leds: Mapping[int, Led]) -> None:
        """Fold in every decoded detection with a finite period sigma."""
        for d in detections:
            led = leds.get(d.led_id) if d.led_id else None
            if led is None or not (d.stripe_period_sigma_rows > 0):
                continue
            x = math.log(1.0 / (led.frequency_hz * d.stripe_period_rows) / self.nominal_s)
            rel = max(d.stripe_period_sigma_rows / d.stripe_period_rows, self.min_rel_sigma)
            if self.count >= 5:
                mean = self.sum_wx / self.sum_w
                if abs(x - mean) > 4.0 * math.hypot(rel, 1.0 / math.sqrt(self.sum_w)):
                    continue
            w = 1.0 / rel**2
            self.sum_w, self.sum_wx, self.sum_wxx = (self.sum_w + w, self.sum_wx + w * x,
                                                     self.sum_wxx + w * x * x)
            self.count += 1

    def estimate(self) -> RowTimeEstimate | None:
        """The mean, its sigma scaled up by the scatter when that is larger; None if empty."""
        if self.count == 0:
            return None
        mean = self.sum_wx / self.sum_w
        sigma = 1.0 / math.sqrt(self.sum_w)
        if self.count > 1:
            chi2 = max(self.sum_wxx - self.sum_w * mean**2, 0.0) / (self.count - 1)
            sigma *= max(1.0, math.sqrt(chi2))
        row_time = self.nominal_s * math.exp(mean)
        return RowTimeEstimate(row_time, row_time * sigma, self.count, self.nominal_s)


def corrected_camera(camera: Camera, estimate: RowTimeEstimate | None,
                     settings: FrontEndSettings) -> Camera:
    """The camera with the measured row time where it replaces the nominal
    (:meth:`RowTimeEstimate.replaces_nominal`); else the camera as given."""
    if estimate is None or not estimate.replaces_nominal(settings):
        return camera
    return replace(camera, row_time_s=estimate.row_time_s)


@dataclass
class RowTimedDetector:
    """:func:`detect_leds` on each robot's images in time order, with the robot's row time
    measured from its stripes as they come (:class:`RowTimeTracker`) and used once it
    replaces the scenario's (:meth:`RowTimeEstimate.replaces_nominal`). ``settings`` None
    takes the scenario's ``[frontend]``."""

    scenario: Scenario
    settings: FrontEndSettings | None = None
    trackers: dict[str, RowTimeTracker] = field(default_factory=dict)

    def detect(self, robot: str, grey: np.ndarray) -> list[Detection]:
        nominal = self.scenario.robot(robot).camera
        tracker = self.trackers.setdefault(robot, RowTimeTracker(nominal.row_time_s))
        settings = self.settings or self.scenario.frontend
        camera = corrected_camera(nominal, tracker.estimate(), settings)
        found = detect_leds(grey, camera, self.scenario.leds, settings)
        tracker.add(found, self.scenario.leds)
        return found

    def row_time(self, robot: str) -> RowTimeEstimate | None:
        """The robot's row time measured so far (None before its first decoded LED)."""
        tracker = self.trackers.get(robot)
        return tracker.estimate() if tracker is not None else None


def detect_leds_timed(
    grey: np.ndarray,
    camera: Camera,
    leds: Mapping[int, Led],
    settings: FrontEndSettings | None = None,
) -> tuple[list[Detection], RowTimeEstimate | None]:
    """:func:`detect_leds`, then the row time measured from this image's decoded LEDs; if it
    is significantly off the camera's, the image is decoded again with it."""
    settings = settings or FrontEndSettings()
    found = detect_leds(grey, camera, leds, settings)
    tracker = RowTimeTracker(camera.row_time_s)
    tracker.add(found, leds)
    estimate = tracker.estimate()
    better = corrected_camera(camera, estimate, settings)
    if better is not camera:
        found = detect_leds(grey, better, leds, settings)
    return found, estimate


# --- log to log ----------------------------------------------------------------------------------


@dataclass
class DetectSummary:
    """What :func:`detect_log` did."""

    images: int = 0
    detections: int = 0
    decoded: int = 0  # detections with led_id != 0
    inconsistent: int = 0  # decoded detections whose eq. (3) height disagrees with the map
    copied_messages: int = 0
    replaced_led_messages: int = 0  # input /<robot>/led messages of robots whose images we read
    per_robot: dict[str, int] = field(default_factory=dict)  # detections per robot
    skipped_robots: list[str] = field(default_factory=list)  # images of robots not in scenario
    row_time: dict[str, RowTimeEstimate] = field(default_factory=dict)  # measured, per robot
    detect_s: float = 0.0  # time in detect_leds
    elapsed_s: float = 0.0

    @property
    def frames_per_s(self) -> float:
        return self.images / self.elapsed_s if self.elapsed_s > 0 else NAN


def detect_log(
    in_path: str | Path,
    out_path: str | Path,
    scenario: Scenario,
    *,
    settings: FrontEndSettings | None = None,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
) -> DetectSummary:
    """Copy a log, adding one ``/<robot>/led`` message per LED found in each image.

    Every message is copied through unchanged except the input's ``/<robot>/led`` messages of
    robots whose images are processed (the new ones replace them). The input's embedded
    scenario is carried over (else ``scenario`` is embedded). ``progress(done, total)`` is
    called per message (total is 0 for an unindexed log). Each robot's row time is measured
    from the stripes as the log goes (:class:`RowTimeTracker`), used once it differs
    significantly from the scenario's, and reported in the summary. ``settings`` None takes
    the scenario's ``[frontend]``.
    """
    settings = settings or scenario.frontend
    in_path, out_path = Path(in_path), Path(out_path)
    if in_path.resolve() == out_path.resolve():
        raise FrontEndError(f"{out_path}: is the input log; give another output path")
    summary = DetectSummary()
    detector = RowTimedDetector(scenario, settings)
    start = time.perf_counter()
    with LogReader(in_path) as reader:
        topics = reader.topics()
        total = sum(t.message_count for t in topics)
        imaged = {t.robot for t in topics if t.kind is Image}
        known = set(scenario.names)
        summary.skipped_robots = sorted(imaged - known)
        embedded = reader.scenario_text()
        text = embedded if embedded is not None else (scenario.text or None)
        done = 0
        with LogWriter(out_path, scenario_text=text, overwrite=overwrite) as writer:
            for schema, channel, message in reader.raw_messages():
                robot, kind, _ = parse_topic(channel.topic)
                if kind is LedObservation and robot in imaged and robot in known:
                    summary.replaced_led_messages += 1
                elif kind is Image and robot in known:
                    writer.copy_raw(schema, channel, message)
                    summary.copied_messages += 1
                    for record in reader.decode(schema, channel, message):
                        assert isinstance(record, Image)
                        _detect_image(record, channel.topic, detector, writer, summary, in_path)
                else:
                    writer.copy_raw(schema, channel, message)
                    summary.copied_messages += 1
                done += 1
                if progress is not None:
                    progress(done, total)
    summary.elapsed_s = time.perf_counter() - start
    return summary


def _detect_image(
    image: Image,
    topic: str,
    detector: RowTimedDetector,
    writer: LogWriter,
    summary: DetectSummary,
    path: Path,
) -> None:
    """Detect the LEDs of one image with the row time measured so far, and fold them in."""
    grey = image.grey()
    t0 = time.perf_counter()
    try:
        found = detector.detect(image.robot, grey)
    except FrontEndError as err:
        raise FrontEndError(f"{path}: {topic} at {image.stamp_ns} ns: {err}") from err
    summary.detect_s += time.perf_counter() - t0
    estimate = detector.row_time(image.robot)
    if estimate is not None:
        summary.row_time[image.robot] = estimate
    summary.images += 1
    for det in found:
        writer.write(det.to_observation(image.robot, image.stamp_ns, detector.scenario.leds))
    summary.detections += len(found)
    summary.decoded += sum(1 for d in found if d.led_id)
    summary.inconsistent += sum(1 for d in found if d.led_id and not d.radius_consistent)
    summary.per_robot[image.robot] = summary.per_robot.get(image.robot, 0) + len(found)
