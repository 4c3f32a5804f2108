"""Rolling-shutter images of modulated ceiling LEDs (the contract's physical model).

An LED is a horizontal disk of radius ``Led.radius_m`` centred at ``Led.position_world_m``, driven
by a 50 % duty square wave of frequency ``f``. Row ``k`` of an image integrates the light over
``[k*row_time, k*row_time + exposure]`` after the image stamp (contract, rolling-shutter model), so
the LED shows horizontal stripes with a period of ``1 / (f * row_time)`` rows; the phase of the
wave is given per LED. Every row is rendered with the robot pose at the middle of that row's
exposure, so motion during the readout bends and shifts the disk (contract rule 5).

Image formation per pixel: ``ambient + led_gain * coverage * duty(row)``, where ``coverage`` is the
fraction of the pixel covered by the disk (sub-pixel supersampling of rays intersected with the
LED's plane, so lens distortion and perspective are exact), then a Gaussian optical blur, shot
noise of the LED light (variance ``led_signal / electrons_per_dn``), read noise, rounding and
saturation at 255. The ambient level is a dark room's offset: its own shot noise is taken as part
of the read noise, so a dark background with little read noise compresses well. Only the LEDs'
bounding boxes are rendered; the rest of the frame is ambient plus read noise, drawn by table
lookup from raw random bits (about 10 ms for a 2048 x 1536 frame).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from vo_mrcl.errors import ScenarioError
from vo_mrcl.geometry import FloatArray, planar_to_matrix
from vo_mrcl.scenario import Camera, Led, SimulationSettings

BOUNDARY_POINTS = 64  # samples of the disk's rim used for radius, visibility and bounding boxes


@dataclass(frozen=True)
class LedProjection:
    """Where an LED appears in an image taken from one pose.

    ``u``, ``v``: pixel of the LED centre (distortion applied); ``radius_px``: mean image radius of
    the disk's rim; ``position_camera_m`` (3,): LED centre in the optical frame; ``fully_visible``:
    the whole rim is in front of the camera and inside the image (pixel centres 0..W-1, 0..H-1).
    """

    u: float
    v: float
    radius_px: float
    position_camera_m: FloatArray
    fully_visible: bool


@dataclass(frozen=True)
class ImageFormation:
    """Photometric parameters of the simulated camera (all in digital numbers, DN)."""

    led_gain: float = 230.0  # DN added by the LED to a pixel fully covered and fully exposed
    ambient_dn: float = 2.0  # dark background level
    read_noise_dn: float = 0.6  # std of the read noise
    blur_sigma_px: float = 0.7  # Gaussian optical blur; 0 = none
    electrons_per_dn: float = 4.0  # LED shot noise variance = led_dn / electrons_per_dn; 0 = none
    supersampling: int = 4  # sub-samples per pixel along each axis for the disk coverage
    pose_block_rows: int = 1  # rows sharing one pose evaluation (1 = a pose per row)
    fine_blur: int = 1  # > 1: blur on a grid this much finer, then average (exact PSF tails)

    def __post_init__(self) -> None:
        # Field names match the [simulation] keys, so the message names the key to fix.
        for name in ("supersampling", "pose_block_rows", "fine_blur"):
            if getattr(self, name) < 1:
                raise ScenarioError(f"simulation.{name}: must be >= 1, got "
                                    f"{getattr(self, name)}; give a positive integer")
        for name in ("led_gain", "ambient_dn", "read_noise_dn", "blur_sigma_px",
                     "electrons_per_dn"):
            if not getattr(self, name) >= 0:
                raise ScenarioError(f"simulation.{name}: must be >= 0, got "
                                    f"{getattr(self, name)}; give a non-negative number")

    @classmethod
    def from_settings(cls, settings: SimulationSettings) -> ImageFormation:
        """The image formation of a scenario's ``[simulation]`` section."""
        return cls(
            led_gain=settings.led_gain,
            ambient_dn=settings.ambient_dn,
            read_noise_dn=settings.read_noise_dn,
            blur_sigma_px=settings.blur_sigma_px,
            electrons_per_dn=settings.electrons_per_dn,
            supersampling=settings.supersampling,
            pose_block_rows=settings.pose_block_rows,
        )


# --- geometry ----------------------------------------------------------------------------------


def camera_pose_world(camera: Camera, T_world_base: np.ndarray) -> FloatArray:
    """Homogeneous (4, 4) T_world_camera: the planar base pose at z = 0 times the extrinsic."""
    return planar_to_matrix(np.asarray(T_world_base, dtype=float)) @ camera.T_base_camera


def _rim_world(led: Led, n: int = BOUNDARY_POINTS) -> FloatArray:
    """(n, 3) points on the LED disk's rim (the disk is horizontal)."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    c = np.asarray(led.position_world_m, dtype=float)
    return np.stack([c[0] + led.radius_m * np.cos(a), c[1] + led.radius_m * np.sin(a),
                     np.full(n, c[2])], axis=-1)


def project_led(camera: Camera, led: Led, T_world_base: np.ndarray) -> LedProjection:
    """Project ``led`` into ``camera`` on a robot at planar pose ``T_world_base`` (x, y, yaw)."""
    T_wc = camera_pose_world(camera, T_world_base)
    R_cw = T_wc[:3, :3].T
    t_cw = -R_cw @ T_wc[:3, 3]
    p_cam = R_cw @ np.asarray(led.position_world_m, dtype=float) + t_cw
    rim_cam = _rim_world(led) @ R_cw.T + t_cw
    if p_cam[2] <= 0.0 or np.any(rim_cam[:, 2] <= 0.0):
        return LedProjection(math.nan, math.nan, math.nan, p_cam, False)
    uv = camera.project(p_cam)
    rim_uv = camera.project(rim_cam)
    radius = float(np.mean(np.linalg.norm(rim_uv - uv, axis=1)))
    inside = bool(
        np.all(rim_uv[:, 0] >= 0.0) and np.all(rim_uv[:, 0] <= camera.width - 1)
        and np.all(rim_uv[:, 1] >= 0.0) and np.all(rim_uv[:, 1] <= camera.height - 1)
    )
    return LedProjection(float(uv[0]), float(uv[1]), radius, p_cam, inside)


# --- photometry --------------------------------------------------------------------------------


def square_wave_duty(t_start_s: np.ndarray, exposure_s: float, frequency_hz: float) -> FloatArray:
    """Fraction of ``[t, t + exposure]`` during which a 50 % square wave (on at t = 0) is on."""

    def on_time(t: FloatArray) -> FloatArray:
        cycles = t * frequency_hz
        whole = np.floor(cycles)
        return (0.5 * whole + np.minimum(cycles - whole, 0.5)) / frequency_hz

    t = np.asarray(t_start_s, dtype=float)
    return (on_time(t + exposure_s) - on_time(t)) / exposure_s


def stripe_period_rows(camera: Camera, led: Led) -> float:
    """Rows per stripe period of ``led`` in ``camera``: 1 / (f * row_time)."""
    return 1.0 / (led.frequency_hz * camera.row_time_s)


@lru_cache(maxsize=32)
def _background_lut(mean_dn: float, sigma_dn: float) -> np.ndarray:
    """uint16 random value -> uint8 sample of round(clip(mean + sigma * N(0, 1)))."""
    levels = np.arange(256, dtype=float)
    if sigma_dn <= 0.0:
        return np.full(65536, int(np.clip(round(mean_dn), 0, 255)), dtype=np.uint8)
    # CDF of the rounded, clipped value at the upper edge of each level.
    z = (levels + 0.5 - mean_dn) / (sigma_dn * math.sqrt(2.0))
    cdf = 0.5 * (1.0 + np.array([math.erf(v) for v in z]))
    cdf[-1] = 1.0
    u = (np.arange(65536) + 0.5) / 65536.0
    return np.searchsorted(cdf, u).clip(0, 255).astype(np.uint8)


def _background(height: int, width: int, formation: ImageFormation,
                rng: np.random.Generator) -> np.ndarray:
    sigma = formation.read_noise_dn
    lut = _background_lut(round(formation.ambient_dn, 9), round(sigma, 9))
    if sigma <= 0.0:
        return np.full((height, width), lut[0], dtype=np.uint8)
    n = height * width
    words = rng.bit_generator.random_raw((n + 3) // 4)  # 64 raw bits = four uint16 draws
    draws = np.asarray(words, dtype=np.uint64).view(np.uint16)[:n]
    return lut[draws].reshape(height, width)


# --- rendering ---------------------------------------------------------------------------------


def _normalized_centres(camera: Camera, u: np.ndarray, v: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalized coordinates (len(v), len(u)) of the pixel centres (u, v)."""
    if not any(camera.distortion):
        xn = (u - camera.cx) / camera.fx
        yn = (v - camera.cy) / camera.fy
        return (np.broadcast_to(xn[None, :], (v.size, u.size)),
                np.broadcast_to(yn[:, None], (v.size, u.size)))
    uu, vv = np.meshgrid(u, v)
    xy = camera.normalized(np.stack([uu, vv], axis=-1))
    return xy[..., 0], xy[..., 1]


def _bilinear(grid: np.ndarray, gi: np.ndarray, gj: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``grid`` at fractional indices (gi, gj) (same shapes)."""
    i0 = np.clip(np.floor(gi).astype(int), 0, grid.shape[0] - 2)
    j0 = np.clip(np.floor(gj).astype(int), 0, grid.shape[1] - 2)
    fi = gi - i0
    fj = gj - j0
    return ((1 - fi) * ((1 - fj) * grid[i0, j0] + fj * grid[i0, j0 + 1])
            + fi * ((1 - fj) * grid[i0 + 1, j0] + fj * grid[i0 + 1, j0 + 1]))


def _plane_offsets(R: np.ndarray, c: np.ndarray, xn: np.ndarray, yn: np.ndarray, led: Led
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the rays (xn, yn, 1) of cameras (R, c) hit the LED's horizontal plane.

    ``R`` (..., 3, 3) and ``c`` (..., 3) broadcast against ``xn``, ``yn``. Returns the (x, y)
    offsets from the LED centre in metres and whether the ray hits the plane in front.
    """
    dx = R[..., 0, 0] * xn + R[..., 0, 1] * yn + R[..., 0, 2]
    dy = R[..., 1, 0] * xn + R[..., 1, 1] * yn + R[..., 1, 2]
    dz = R[..., 2, 0] * xn + R[..., 2, 1] * yn + R[..., 2, 2]
    lx, ly, lz = led.position_world_m
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (lz - c[..., 2]) / dz
        px = c[..., 0] + s * dx - lx
        py = c[..., 1] + s * dy - ly
    ok = np.isfinite(s) & (s > 0.0)
    return np.where(ok, px, np.inf), np.where(ok, py, np.inf), ok


def _row_poses(camera: Camera, pose_at: Callable[[float], np.ndarray], rows: np.ndarray,
               block: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera rotation (n, 3, 3) and centre (n, 3) in world for each image row in ``rows``,
    from the pose at the middle of the row's (or block of rows') exposure."""
    T_bc = camera.T_base_camera
    R = np.empty((rows.size, 3, 3))
    c = np.empty((rows.size, 3))
    for i in range(0, rows.size, block):
        k = min(i + block, rows.size)
        row_mid = 0.5 * (rows[i] + rows[k - 1])
        t = max(row_mid, 0.0) * camera.row_time_s + 0.5 * camera.exposure_s
        T_wc = planar_to_matrix(np.asarray(pose_at(float(t)), dtype=float)) @ T_bc
        R[i:k] = T_wc[:3, :3]
        c[i:k] = T_wc[:3, 3]
    return R, c


def _bounding_box(camera: Camera, led: Led, pose_at: Callable[[float], np.ndarray],
                  margin_px: int) -> tuple[int, int, int, int] | None:
    """(row0, row1, col0, col1) half-open box of the LED over the whole readout, or None."""
    rim = _rim_world(led, 32)
    us: list[np.ndarray] = []
    vs: list[np.ndarray] = []
    for t in np.linspace(0.0, camera.readout_s + camera.exposure_s, 5):
        T_wc = camera_pose_world(camera, pose_at(float(t)))
        R_cw = T_wc[:3, :3].T
        p = (rim - T_wc[:3, 3]) @ R_cw.T
        if np.any(p[:, 2] <= 1e-6):
            return None  # the LED's plane is not in front of the camera
        uv = camera.project(p)
        us.append(uv[:, 0])
        vs.append(uv[:, 1])
    u = np.concatenate(us)
    v = np.concatenate(vs)
    col0 = max(math.floor(u.min()) - margin_px, -margin_px)
    col1 = min(math.ceil(u.max()) + margin_px + 1, camera.width + margin_px)
    row0 = max(math.floor(v.min()) - margin_px, -margin_px)
    row1 = min(math.ceil(v.max()) + margin_px + 1, camera.height + margin_px)
    if col1 <= max(col0, 0) or row1 <= max(row0, 0) or col0 >= camera.width \
            or row0 >= camera.height:
        return None
    return row0, row1, col0, col1


def _led_signal(camera: Camera, led: Led, pose_at: Callable[[float], np.ndarray],
                phase_s: float, formation: ImageFormation,
                box: tuple[int, int, int, int]) -> np.ndarray:
    """LED light (DN, float32) in ``box`` before noise: gain * coverage * duty, blurred.

    Coverage is decided at pixel centres, and supersampled (``supersampling``^2 rays per pixel)
    only for the pixels the disk's rim may cross: those whose centre's ray lands within one
    pixel footprint of the rim on the LED's plane.
    """
    row0, row1, col0, col1 = box
    rows = np.arange(row0, row1)
    # Pixel centres with a one-pixel margin, so that sub-samples can be interpolated.
    xg, yg = _normalized_centres(camera, np.arange(col0 - 1, col1 + 1, dtype=float),
                                 np.arange(row0 - 1, row1 + 1, dtype=float))
    R, c = _row_poses(camera, pose_at, rows, formation.pose_block_rows)
    duty = square_wave_duty(rows * camera.row_time_s + phase_s, camera.exposure_s,
                            led.frequency_hz)
    if formation.fine_blur > 1 and formation.blur_sigma_px > 0.0:
        return _fine_blurred_signal(xg, yg, R, c, led, duty, formation)
    px, py, ok = _plane_offsets(R[:, None], c[:, None], xg[1:-1, 1:-1], yg[1:-1, 1:-1], led)
    radius = led.radius_m
    dist = np.hypot(px, py)
    coverage = (dist <= radius).astype(np.float64)
    ns = formation.supersampling
    if ns > 1 and np.any(ok):
        # Largest distance on the plane between neighbouring pixel centres (rows differ in
        # pose too, so motion during the readout widens it: more supersampling, never less).
        with np.errstate(invalid="ignore"):
            steps = [np.hypot(np.diff(px, axis=ax), np.diff(py, axis=ax)) for ax in (0, 1)]
        finite = [st[np.isfinite(st)] for st in steps]
        footprint = max((float(f.max()) for f in finite if f.size), default=np.inf)
        edge = ok & (np.abs(dist - radius) <= footprint)
        ei, ej = np.nonzero(edge)
        if ei.size:
            offsets = (np.arange(ns) + 0.5) / ns - 0.5
            di, dj = (g.ravel() for g in np.meshgrid(offsets, offsets, indexing="ij"))
            gi = ei[:, None] + 1.0 + di[None, :]
            gj = ej[:, None] + 1.0 + dj[None, :]
            xs = _bilinear(xg, gi, gj)
            ys = _bilinear(yg, gi, gj)
            sx, sy, sok = _plane_offsets(R[ei][:, None], c[ei][:, None], xs, ys, led)
            inside = sok & (sx * sx + sy * sy <= radius * radius)
            coverage[ei, ej] = inside.mean(axis=1)

    signal = (formation.led_gain * coverage * duty[:, None]).astype(np.float32)
    if formation.blur_sigma_px > 0.0:
        signal = cv2.GaussianBlur(signal, (0, 0), formation.blur_sigma_px,
                                  borderType=cv2.BORDER_CONSTANT)
    return signal


def _fine_blurred_signal(xg: np.ndarray, yg: np.ndarray, R: np.ndarray, c: np.ndarray,
                         led: Led, duty: np.ndarray, formation: ImageFormation) -> np.ndarray:
    """LED light on a grid ``fine_blur`` times finer than the pixels, blurred there and
    averaged over each pixel: the pixel's area integral of the blurred light. A Gaussian
    kernel sampled at whole pixels has the wrong tails for a blur below about 1 px, and the
    tails are what a clipped (saturated) edge shows."""
    n = formation.fine_blur
    h, w = xg.shape[0] - 2, xg.shape[1] - 2
    off = (np.arange(n) + 0.5) / n - 0.5
    gi = (np.arange(h)[:, None] + 1.0 + off[None, :]).ravel()
    gj = (np.arange(w)[:, None] + 1.0 + off[None, :]).ravel()
    GI, GJ = np.meshgrid(gi, gj, indexing="ij")
    row = np.repeat(np.arange(h), n)
    px, py, ok = _plane_offsets(R[row][:, None], c[row][:, None], _bilinear(xg, GI, GJ),
                                _bilinear(yg, GI, GJ), led)
    # Coverage of each fine cell from its signed distance to the rim (anti-aliased: a point
    # sample would round the rim to the fine grid).
    dist = np.hypot(px, py)
    with np.errstate(invalid="ignore"):
        steps = np.hypot(np.diff(px, axis=1), np.diff(py, axis=1))
    cell = float(np.median(steps[np.isfinite(steps)])) if np.isfinite(steps).any() else 1.0
    inside = np.where(ok, np.clip(0.5 + (led.radius_m - dist) / cell, 0.0, 1.0), 0.0)
    fine = (formation.led_gain * inside * duty[row][:, None]).astype(np.float32)
    fine = cv2.GaussianBlur(fine, (0, 0), formation.blur_sigma_px * n,
                            borderType=cv2.BORDER_CONSTANT)
    return fine.reshape(h, n, w, n).mean(axis=(1, 3))


def _merge_boxes(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Union of overlapping half-open boxes, repeated until none overlap."""
    merged = list(boxes)
    changed = True
    while changed:
        changed = False
        for i in range(len(merged)):
            for j in range(i + 1, len(merged)):
                a, b = merged[i], merged[j]
                if a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]:
                    merged[i] = (min(a[0], b[0]), max(a[1], b[1]),
                                 min(a[2], b[2]), max(a[3], b[3]))
                    del merged[j]
                    changed = True
                    break
            if changed:
                break
    return merged


def render_image(
    camera: Camera,
    leds: Iterable[Led],
    pose_at: Callable[[float], np.ndarray],
    phases_s: Mapping[int, float],
    formation: ImageFormation,
    rng: np.random.Generator,
) -> np.ndarray:
    """Render one rolling-shutter mono8 image (H, W) uint8.

    ``pose_at(t)`` returns T_world_base (x, y, yaw) at ``t`` seconds after the start of row 0's
    exposure; it is evaluated once per row (or per ``formation.pose_block_rows`` rows) at the
    middle of the row's exposure. ``phases_s[led.id]`` is the square wave's time at the start of
    row 0's exposure (missing ids: 0), so row ``k`` sees the wave over
    ``[phase + k*row_time, phase + k*row_time + exposure]``.
    """
    frame = _background(camera.height, camera.width, formation, rng)
    margin = math.ceil(3.0 * formation.blur_sigma_px) + 2
    pieces: list[tuple[tuple[int, int, int, int], np.ndarray]] = []
    for led in leds:
        box = _bounding_box(camera, led, pose_at, margin)
        if box is None:
            continue
        signal = _led_signal(camera, led, pose_at, float(phases_s.get(led.id, 0.0)),
                             formation, box)
        pieces.append((box, signal))
    if not pieces:
        return frame
    clipped = [(max(b[0], 0), min(b[1], camera.height), max(b[2], 0), min(b[3], camera.width))
               for b, _ in pieces]
    for region in _merge_boxes(clipped):
        r0, r1, c0, c1 = region
        light = np.full((r1 - r0, c1 - c0), formation.ambient_dn, dtype=np.float32)
        for box, signal in pieces:
            # Overlap of this LED's (unclipped) box with the region.
            a0, a1 = max(box[0], r0), min(box[1], r1)
            b0, b1 = max(box[2], c0), min(box[3], c1)
            if a0 >= a1 or b0 >= b1:
                continue
            light[a0 - r0:a1 - r0, b0 - c0:b1 - c0] += signal[a0 - box[0]:a1 - box[0],
                                                             b0 - box[2]:b1 - box[2]]
        variance = np.full_like(light, formation.read_noise_dn ** 2)
        if formation.electrons_per_dn > 0.0:
            variance += np.maximum(light - formation.ambient_dn, 0.0) / formation.electrons_per_dn
        noisy = light + np.sqrt(variance) * rng.standard_normal(light.shape, dtype=np.float32)
        frame[r0:r1, c0:c1] = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return frame
