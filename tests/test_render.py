"""Rendering of rolling-shutter LED images: geometry by hand, stripes and disks measured back."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vo_mrcl.errors import ScenarioError
from vo_mrcl.render import (
    ImageFormation,
    project_led,
    render_image,
    square_wave_duty,
    stripe_period_rows,
)
from vo_mrcl.scenario import Led, SimulationSettings

CLEAN = ImageFormation(read_noise_dn=0.0, electrons_per_dn=0.0, blur_sigma_px=0.0,
                       ambient_dn=0.0, led_gain=200.0, supersampling=8)


def still(pose):
    return lambda t: np.asarray(pose, dtype=float)


def test_project_led_known_geometry(paper):
    cam = paper.robots[0].camera
    led = paper.leds[3]  # (0, 1.75, 2.7), radius 0.09; camera 0.2 m above the base
    p = project_led(cam, led, np.array([0.3, 1.6, 0.0]))
    # LED at (-0.3, +0.15) m in the base frame; optical x = -y_base, y = x_base, depth 2.5 m.
    np.testing.assert_allclose(p.position_camera_m, [-0.15, -0.3, 2.5], atol=1e-6)
    assert p.u == pytest.approx(2500 * -0.15 / 2.5 + 1023.5, abs=1e-4)
    assert p.v == pytest.approx(2500 * -0.30 / 2.5 + 767.5, abs=1e-4)
    assert p.radius_px == pytest.approx(2500 * 0.09 / 2.5, abs=1e-4)  # eq. (3): r = f R / H
    assert p.fully_visible
    # Turned by +90 degrees: the LED is now at base (0.15, 0.3).
    q = project_led(cam, led, np.array([0.3, 1.6, math.pi / 2]))
    assert (q.u, q.v) == pytest.approx((2500 * -0.3 / 2.5 + 1023.5, 2500 * 0.15 / 2.5 + 767.5),
                                       abs=1e-4)


def test_fully_visible_needs_the_whole_disk(paper):
    cam = paper.robots[0].camera
    led = paper.leds[3]
    # Move the robot so that the LED centre sits 50 px (< radius 90 px) inside the top edge.
    dy_m = (50 - cam.cy) / cam.fy * 2.5  # optical y = base x
    p = project_led(cam, led, np.array([0.0 - dy_m, 1.75, 0.0]))
    assert p.v == pytest.approx(50.0, abs=1e-3)
    assert not p.fully_visible
    behind = Led(9, (0.0, 1.75, 0.1), 0.09, 1000.0)  # below the camera
    assert not project_led(cam, behind, np.array([0.0, 1.75, 0.0])).fully_visible


def test_square_wave_duty():
    f = 1000.0
    t = np.array([0.0, 0.25e-3, 0.5e-3, 0.75e-3])
    np.testing.assert_allclose(square_wave_duty(t, 0.1e-3, f), [1.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(square_wave_duty(t + 0.45e-3, 0.1e-3, f), [0.5, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(square_wave_duty(t, 1e-3, f), 0.5)  # a full period


def rising_edges(profile: np.ndarray, threshold: float) -> np.ndarray:
    """Sub-row positions where the profile crosses ``threshold`` upwards."""
    above = profile >= threshold
    idx = np.nonzero(~above[:-1] & above[1:])[0]
    frac = (threshold - profile[idx]) / (profile[idx + 1] - profile[idx])
    return idx + frac


@pytest.mark.parametrize("frequency", [1000.0, 1500.0, 2200.0, 3700.0])
def test_stripe_period_matches_rolling_shutter_model(paper, frequency):
    cam = paper.robots[0].camera
    # A big LED (0.3 m, ~300 px radius) so that the disk holds many stripe periods.
    led = Led(1, (0.0, 0.0, 2.7), 0.3, frequency)
    img = render_image(cam, [led], still([0.0, 0.0, 0.0]), {1: 1.234e-4},
                       replace(CLEAN, supersampling=2), np.random.default_rng(0))
    p = project_led(cam, led, np.zeros(3))
    col = round(p.u)
    profile = img[:, col - 20:col + 21].astype(float).mean(axis=1)
    edges = rising_edges(profile, 100.0)
    edges = edges[(edges > p.v - 280) & (edges < p.v + 280)]
    assert edges.size >= 4
    measured = np.polyfit(np.arange(edges.size), edges, 1)[0]
    expected = 1.0 / (frequency * cam.row_time_s)
    assert expected == pytest.approx(stripe_period_rows(cam, led))
    assert measured == pytest.approx(expected, rel=0.02)
    # 50 % duty: half of the rows inside the disk are lit.
    inside = profile[int(p.v) - 250:int(p.v) + 250]
    assert np.mean(inside > 100.0) == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize("pose", [(0.3, 1.6, 0.0), (-0.2, 1.9, 2.0), (0.1, 1.2, -1.0)])
def test_disk_centre_and_radius_measured_back(paper, pose):
    base = paper.robots[0].camera
    led = paper.leds[3]
    # Exposure of exactly one period: every row is lit at 50 %, so no stripes.
    cam = replace(base, exposure_s=1.0 / led.frequency_hz)
    img = render_image(cam, [led], still(pose), {}, CLEAN, np.random.default_rng(0))
    p = project_led(cam, led, np.array(pose))
    weight = img.astype(float)
    rows, cols = np.indices(img.shape)
    total = weight.sum()
    u = (weight * cols).sum() / total
    v = (weight * rows).sum() / total
    radius = math.sqrt(total / (0.5 * CLEAN.led_gain) / math.pi)
    assert (u, v) == pytest.approx((p.u, p.v), abs=0.05)
    assert radius == pytest.approx(p.radius_px, abs=0.1)


def test_disk_with_distortion_and_blur(paper):
    base = paper.robots[0].camera
    led = paper.leds[3]
    cam = replace(base, exposure_s=1.0 / led.frequency_hz, distortion=(-0.08, 0.01, 0.0, 0.0))
    pose = (0.05, 1.75, 0.3)  # LED near the image centre
    formation = replace(CLEAN, blur_sigma_px=1.0)
    img = render_image(cam, [led], still(pose), {}, formation, np.random.default_rng(0))
    p = project_led(cam, led, np.array(pose))
    weight = img.astype(float)
    rows, cols = np.indices(img.shape)
    u = (weight * cols).sum() / weight.sum()
    v = (weight * rows).sum() / weight.sum()
    assert (u, v) == pytest.approx((p.u, p.v), abs=0.2)
    assert math.sqrt(weight.sum() / (0.5 * formation.led_gain) / math.pi) == pytest.approx(
        p.radius_px, abs=0.3)


def test_rolling_shutter_renders_motion_during_readout(paper):
    base = paper.robots[0].camera
    led = paper.leds[3]
    cam = replace(base, exposure_s=1.0 / led.frequency_hz)
    speed = 8.0  # m/s along the robot's x (image rows): exaggerated to move ~100 px per readout

    def pose_at(t):
        return np.array([-0.3 + speed * t, 1.75, 0.0])

    img = render_image(cam, [led], pose_at, {}, CLEAN, np.random.default_rng(0))
    weight = img.astype(float)
    rows, _cols = np.indices(img.shape)
    v = (weight * rows).sum() / weight.sum()
    # The centre's row was exposed at v * row_time (+ half the exposure): solve the fixed point.
    t = 0.0
    for _ in range(10):
        p = project_led(cam, led, pose_at(t))
        t = p.v * cam.row_time_s + 0.5 * cam.exposure_s
    p0 = project_led(cam, led, pose_at(0.0))
    assert v == pytest.approx(p.v, abs=1.0)
    assert abs(v - p0.v) > 20.0  # distinguishable from a global-shutter image at t = 0


def test_noise_levels_and_saturation(paper):
    cam = paper.robots[0].camera
    formation = ImageFormation(read_noise_dn=0.6, ambient_dn=2.0, electrons_per_dn=4.0,
                               led_gain=400.0)
    img = render_image(cam, [paper.leds[3]], still([0.3, 1.6, 0.0]), {},
                       formation, np.random.default_rng(3))
    background = img[1000:, :].astype(float)
    assert background.mean() == pytest.approx(2.0, abs=0.02)
    # Rounded Gaussian: variance = sigma^2 + 1/12.
    assert background.std() == pytest.approx(math.sqrt(0.36 + 1 / 12), abs=0.03)
    assert img.max() == 255
    clean = render_image(cam, [], still([0.3, 1.6, 0.0]), {}, CLEAN, np.random.default_rng(0))
    assert clean.shape == (cam.height, cam.width) and clean.dtype == np.uint8
    assert not clean.any()


def test_render_is_deterministic_by_rng(paper):
    cam = paper.robots[0].camera
    args = (cam, list(paper.leds.values()), still([0.3, 1.6, 0.0]), {3: 1e-4}, ImageFormation())
    a = render_image(*args, np.random.default_rng(5))
    b = render_image(*args, np.random.default_rng(5))
    c = render_image(*args, np.random.default_rng(6))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_formation_from_settings():
    settings = SimulationSettings(led_gain=111.0, ambient_dn=3.0, read_noise_dn=0.2,
                                  blur_sigma_px=1.5, supersampling=2)
    f = ImageFormation.from_settings(settings)
    assert (f.led_gain, f.ambient_dn, f.read_noise_dn, f.blur_sigma_px, f.supersampling) == (
        111.0, 3.0, 0.2, 1.5, 2)
    with pytest.raises(ScenarioError, match="supersampling"):
        ImageFormation(supersampling=0)
    with pytest.raises(ScenarioError, match="read_noise_dn"):
        ImageFormation(read_noise_dn=-1.0)


def test_fine_blur_gives_the_blurred_edge_of_a_continuous_gaussian(paper):
    """A big disk's rim across the centre row against the pixel integral of a Gaussian-blurred
    step (by hand: the box of one pixel over Phi is psi(z) = z Phi(z) + phi(z))."""
    base = paper.robots[0].camera
    led = Led(1, (0.0, 0.0, 2.7), 0.3, 1000.0)  # 300 px in radius
    cam = replace(base, exposure_s=1.0 / led.frequency_hz)  # no stripes: 50 % everywhere
    sigma = 0.6
    fine = replace(CLEAN, blur_sigma_px=sigma, fine_blur=4, supersampling=1)
    img = render_image(cam, [led], still([0.0, 0.0, 0.0]), {}, fine, np.random.default_rng(0))
    p = project_led(cam, led, np.zeros(3))
    row = round(p.v)
    rim = p.u + math.sqrt(p.radius_px**2 - (row - p.v) ** 2)

    def psi(z: float) -> float:
        return z * 0.5 * (1 + math.erf(z / math.sqrt(2))) + math.exp(-0.5 * z * z) / math.sqrt(
            2 * math.pi)

    cols = np.arange(math.floor(rim) - 2, math.floor(rim) + 4)
    level = 0.5 * CLEAN.led_gain
    expected = [level * sigma * (psi((rim - c + 0.5) / sigma) - psi((rim - c - 0.5) / sigma))
                for c in cols]
    np.testing.assert_allclose(img[row, cols], expected, atol=0.02 * level + 0.5)
    coarse = replace(fine, fine_blur=1, supersampling=8)
    img1 = render_image(cam, [led], still([0.0, 0.0, 0.0]), {}, coarse, np.random.default_rng(0))
    tail = cols[np.array(expected) < 0.1 * level]
    assert np.max(np.abs(img1[row, tail] - np.array(expected)[np.isin(cols, tail)])) > \
        np.max(np.abs(img[row, tail] - np.array(expected)[np.isin(cols, tail)]))
