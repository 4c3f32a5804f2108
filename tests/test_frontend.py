"""LED front end: each stage on small synthetic images with known answers, the whole image,
the log-to-log command, and the real Luxapose photo (skipped when ../shared/data is absent)."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from shared import GRAPHS, SHARED_DATA, write_log

from vo_mrcl.errors import FrontEndError
from vo_mrcl.frontend import (
    FrontEndSettings,
    decode_stripes,
    detect_leds,
    detect_log,
    find_candidates,
    match_period,
    measure_disk,
    position_camera,
    row_profile,
    stripe_transitions,
)
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.records import Image, LedObservation, Odometry
from vo_mrcl.scenario import Camera, load_scenario, parse_scenario

# A small camera: 320 x 240, f = 300 px, LEDs 0.2 m across at 2.5 m above the lens (r = 12 px
# is too small to be interesting, so the LEDs are 0.25 m in radius: r = 30 px). Row time 1e-4 s:
# 400 Hz -> 25 rows, 700 Hz -> 14.3 rows per stripe period.
SMALL_TOML = """
[camera]
width = 320
height = 240
fx = 300.0
fy = 300.0
cx = 159.5
cy = 119.5
distortion = [0.0, 0.0, 0.0, 0.0]
row_time = 1.0e-4
exposure = 2.0e-4
[camera.extrinsic]
translation = [0.0, 0.0, 0.2]
quaternion = [0.0, 0.0, 0.0, 1.0]
[[leds]]
id = 1
position = [0.0, 0.0, 2.7]
radius = 0.25
frequency = 400.0
[[leds]]
id = 2
position = [1.0, 0.0, 2.7]
radius = 0.25
frequency = 700.0
[[robots]]
name = "r1"
"""


@pytest.fixture(scope="module")
def small():
    return parse_scenario(SMALL_TOML, source="small.toml")


def synth(
    camera: Camera,
    disks: list[tuple[float, float, float, float, float]],
    ambient: float = 5.0,
    gain: float = 200.0,
    noise: float = 1.0,
    blur: float = 0.7,
    seed: int = 0,
) -> np.ndarray:
    """A grey image with striped disks (u, v, radius_px, frequency_hz, phase_s).

    Coverage by 4 x 4 supersampling; each row is lit for the fraction of its exposure window
    ``[phase + k row_time, ... + exposure]`` during which the 50 % square wave is on.
    """
    H, W = camera.height, camera.width
    ns = 4
    off = (np.arange(ns) + 0.5) / ns - 0.5
    ys = (np.arange(H)[:, None] + off).ravel()
    xs = (np.arange(W)[:, None] + off).ravel()
    light = np.zeros((H, W))
    for u, v, r, freq, phase in disks:
        inside = ((xs[None, :] - u) ** 2 + (ys[:, None] - v) ** 2) <= r * r
        cov = inside.reshape(H, ns, W, ns).mean(axis=(1, 3))

        def on_time(t: np.ndarray, f: float = freq) -> np.ndarray:
            c = t * f
            return (0.5 * np.floor(c) + np.minimum(c - np.floor(c), 0.5)) / f

        t0 = phase + np.arange(H) * camera.row_time_s
        duty = (on_time(t0 + camera.exposure_s) - on_time(t0)) / camera.exposure_s
        light += gain * cov * duty[:, None]
    if blur > 0:
        light = cv2.GaussianBlur(light, (0, 0), blur)
    rng = np.random.default_rng(seed)
    img = ambient + light + noise * rng.standard_normal((H, W))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# --- stage 1 -------------------------------------------------------------------------------------


def test_candidates_one_roi_around_the_disk(small):
    cam = small.robots[0].camera
    img = synth(cam, [(100.3, 120.7, 30.0, 400.0, 1e-4)])
    rois, bg = find_candidates(img, cam, small.leds, FrontEndSettings())
    assert len(rois) == 1
    x0, y0, x1, y1 = rois[0]
    assert x0 <= 100.3 - 30 and x1 > 100.3 + 30 and y0 <= 120.7 - 30 and y1 > 120.7 + 30
    assert abs(bg.level - 5.0) <= 1.0


def test_candidates_none_in_a_noisy_empty_image(small):
    cam = small.robots[0].camera
    img = synth(cam, [], ambient=40.0, noise=4.0)
    assert find_candidates(img, cam, small.leds, FrontEndSettings())[0] == []


# --- stage 2 -------------------------------------------------------------------------------------


@pytest.mark.parametrize("phase", [0.0, 3.1e-4, 7.7e-4, 1.9e-3])
def test_disk_centre_and_radius_despite_stripes(small, phase):
    cam = small.robots[0].camera
    u, v, r = 150.37, 110.81, 30.0
    img = synth(cam, [(u, v, r, 400.0, phase)], noise=0.5)
    x0, y0 = 100, 60
    A = img[y0:y0 + 110, x0:x0 + 110].astype(np.float32)
    fit = measure_disk(A, 5.0, 205.0, [25.0, 14.3], FrontEndSettings())
    assert fit is not None
    assert abs(fit.u + x0 - u) < 0.1
    assert abs(fit.v + y0 - v) < 0.15
    assert abs(fit.radius_px - r) < 0.2
    assert fit.covariance.shape == (2, 2)


def test_plain_centroid_is_biased_by_the_stripes(small):
    """Why stage 2 fits chords: the intensity centroid of a striped disk misses the centre."""
    cam = small.robots[0].camera
    u, v = 150.0, 110.0
    worst = 0.0
    for phase in np.linspace(0.0, 2.5e-3, 6, endpoint=False):
        img = synth(cam, [(u, v, 30.0, 400.0, phase)], noise=0.0).astype(float) - 5.0
        ys = np.arange(img.shape[0])[:, None]
        vc = float((img * ys).sum() / img.sum())
        worst = max(worst, abs(vc - v))
    assert worst > 1.0  # pixels: far above the 0.1 px the chord fit achieves


# --- stage 3 -------------------------------------------------------------------------------------


def test_decode_stripes_from_exact_edges():
    periods = {1: 25.0, 2: 14.2857}
    edges = 3.3 + np.arange(6) * 12.5  # half period 12.5 rows -> 25 rows -> LED 1
    dec = decode_stripes(edges, periods, FrontEndSettings())
    assert dec.led_id == 1 and dec.confidence > 0.99
    assert dec.period_rows == pytest.approx(25.0, abs=1e-6)


def test_decode_stripes_drops_an_outlier_edge():
    periods = {1: 25.0, 2: 14.2857}
    edges = 3.3 + np.arange(7) * 7.14285
    edges[3] += 3.0  # a blemish
    dec = decode_stripes(edges, periods, FrontEndSettings())
    assert dec.led_id == 2
    assert dec.period_rows == pytest.approx(14.2857, rel=1e-3)


def test_too_few_edges_or_ambiguous_period_give_id_0():
    settings = FrontEndSettings()
    assert decode_stripes(np.array([10.0]), {1: 25.0}, settings).led_id == 0
    # Two candidates 4 % apart: a measured period between them is ambiguous.
    dec = match_period(20.4, 0.1, {1: 20.0, 2: 20.8}, settings)
    assert dec.led_id == 0 and dec.best_id in (1, 2) and dec.confidence < 0.9
    # A period that fits no LED.
    assert match_period(30.0, 0.1, {1: 20.0}, settings).led_id == 0


def test_stripe_transitions_on_a_rendered_disk(small):
    cam = small.robots[0].camera
    u, v, r, phase = 150.0, 110.0, 30.0, 4.4e-4
    img = synth(cam, [(u, v, r, 700.0, phase)], noise=0.5)
    A = img.astype(np.float32)
    prof = row_profile(A, u, v, r)
    edges = stripe_transitions(prof, 5.0, 0.5, v, r, [25.0, 14.2857], FrontEndSettings())
    # True edges: the square wave switches every half period, in time phase + k * row_time plus
    # half the exposure (the ramp's midpoint).
    half = 0.5 / 700.0
    t_mid = np.arange(0, 0.03, half)
    rows = (t_mid - phase - 0.5 * cam.exposure_s) / cam.row_time_s
    rows = rows[(rows > v - r + 1.5) & (rows < v + r - 1.5)]
    assert len(edges) == len(rows)
    # Sub-row: the sampled, blurred ramp costs ~0.1 row; an edge near the disk's end ~0.4.
    assert np.median(np.abs(edges - rows)) < 0.15
    assert np.max(np.abs(edges - rows)) < 0.5


# --- stage 4 -------------------------------------------------------------------------------------


def test_position_camera_by_hand(small):
    cam = small.robots[0].camera
    # 30 px right and 15 px below the principal point, LED 2.5 m above: x = 0.25, y = 0.125.
    p = position_camera(cam, cam.cx + 30.0, cam.cy + 15.0, 2.5)
    assert p == pytest.approx([0.25, 0.125, 2.5])


def test_position_camera_tilted_mount(small):
    cam = small.robots[0].camera
    # Camera rolled 10 degrees about its x axis: the principal ray is 10 degrees off vertical,
    # so a point 2.5 m above the lens along it is 2.5 / cos(10 deg) away.
    a = math.radians(10.0)
    tilted = replace(cam, quat_base_camera_xyzw=(math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)))
    p = position_camera(tilted, cam.cx, cam.cy, 2.5)
    assert p == pytest.approx([0.0, 0.0, 2.5 / math.cos(a)])


# --- whole image ---------------------------------------------------------------------------------


def test_detect_two_leds_with_ids_and_positions(small):
    cam = small.robots[0].camera
    img = synth(cam, [(80.2, 90.6, 30.0, 400.0, 0.0), (230.8, 150.1, 30.0, 700.0, 5e-4)])
    dets = detect_leds(img, cam, small.leds)
    assert [d.led_id for d in dets] == [1, 2]
    for d, (u, v) in zip(dets, [(80.2, 90.6), (230.8, 150.1)], strict=True):
        assert abs(d.u - u) < 0.15 and abs(d.v - v) < 0.15
        assert d.radius_px == pytest.approx(30.0, abs=0.3)
        assert d.radius_consistent  # eq. (3): 300 * 0.25 / 30 = 2.5 m = 2.7 - 0.2
        assert d.position_camera_m[2] == pytest.approx(2.5)
        assert d.position_camera_m[0] == pytest.approx((d.u - cam.cx) / cam.fx * 2.5)
        assert np.all(np.linalg.eigvalsh(d.pixel_covariance) > 0)


def test_detect_empty_image_and_led_cut_by_border(small):
    cam = small.robots[0].camera
    assert detect_leds(synth(cam, []), cam, small.leds) == []
    for u, v in [(15.0, 120.0), (160.0, 230.0), (300.0, 10.0)]:
        assert detect_leds(synth(cam, [(u, v, 30.0, 400.0, 0.0)]), cam, small.leds) == []


def test_wrong_radius_in_map_is_flagged(small):
    cam = small.robots[0].camera
    leds = {i: replace(led, radius_m=2 * led.radius_m) for i, led in small.leds.items()}
    dets = detect_leds(synth(cam, [(160.0, 120.0, 30.0, 400.0, 0.0)]), cam, leds)
    assert len(dets) == 1 and dets[0].led_id == 1
    assert not dets[0].radius_consistent
    assert dets[0].height_from_radius_m == pytest.approx(5.0, rel=0.02)


def test_unknown_frequency_gives_led_id_0(small):
    cam = small.robots[0].camera
    dets = detect_leds(synth(cam, [(160.0, 120.0, 30.0, 550.0, 0.0)]), cam, small.leds)
    assert len(dets) == 1 and dets[0].led_id == 0
    assert dets[0].stripe_period_rows == pytest.approx(1 / (550.0 * 1e-4), rel=0.02)
    obs = dets[0].to_observation("r1", 5, small.leds)
    assert obs.led_id == 0 and all(math.isnan(c) for c in obs.position_world_m)


def test_bad_images_raise_front_end_error(small):
    cam = small.robots[0].camera
    with pytest.raises(FrontEndError, match=r"320x240.*width/height"):
        detect_leds(np.zeros((100, 100), np.uint8), cam, small.leds)
    with pytest.raises(FrontEndError, match="uint8"):
        detect_leds(np.zeros((240, 320), np.float32), cam, small.leds)
    with pytest.raises(FrontEndError, match="period_tolerance"):
        FrontEndSettings(period_tolerance=0.0)


# --- log to log ----------------------------------------------------------------------------------


def test_detect_log_round_trip(small, tmp_path):
    cam = small.robots[0].camera
    src = tmp_path / "in.mcap"
    with LogWriter(src, scenario_text=SMALL_TOML) as w:
        for i in range(3):
            t = 1_000_000_000 + i * 100_000_000
            w.write(Odometry("r1", t, 0.01 * i, 0.0, 0.0))
            disks = [(80.0 + 10 * i, 90.0, 30.0, 400.0, 0.0)]
            if i == 2:
                disks.append((240.0, 150.0, 30.0, 700.0, 0.0))
            compress = "png" if i == 1 else ""
            w.write(Image.from_grey("r1", t, synth(cam, disks, seed=i), compress=compress))
        w.write(LedObservation("r1", 1_000_000_000, 7))  # an old front end's output: replaced
    out = tmp_path / "out.mcap"
    calls = []
    summary = detect_log(src, out, small, progress=lambda d, n: calls.append((d, n)))
    assert summary.images == 3 and summary.detections == 4 and summary.decoded == 4
    assert summary.replaced_led_messages == 1 and calls[-1][0] == calls[-1][1] == 7
    with LogReader(out) as r:
        assert r.scenario_text() == SMALL_TOML
        leds = list(r.records(kinds={LedObservation}))
        assert [o.led_id for o in leds] == [1, 1, 1, 2]
        assert all(o.frame_id == "r1/camera_optical" for o in leds)
        assert leds[0].u == pytest.approx(80.0, abs=0.2)
        assert leds[0].position_world_m == (0.0, 0.0, 2.7)
        assert sum(1 for _ in r.records(kinds={Odometry})) == 3
        images = list(r.records(kinds={Image}))
    with LogReader(src) as r:
        assert [i.data for i in images] == [i.data for i in r.records(kinds={Image})]
    with pytest.raises(Exception, match="already exists"):
        detect_log(src, out, small)


def test_detect_log_wrong_image_size_names_the_topic(small, tmp_path):
    cam = small.robots[0].camera
    src = tmp_path / "in.mcap"
    write_log(src, [Image.from_grey("r1", 1, np.zeros((10, 10), np.uint8))])
    with pytest.raises(FrontEndError, match=r"/r1/camera/image_raw at 1 ns: image is 10x10"):
        detect_log(src, tmp_path / "out.mcap", small)
    assert not (tmp_path / "out.mcap").exists()
    del cam


# --- the real photo ------------------------------------------------------------------------------


def test_luxapose_photo_five_leds_with_their_ids():
    photo = SHARED_DATA / "luxapose" / "test_rig.jpg"
    if not photo.exists():
        pytest.skip(f"real data not present: {photo} (../shared/data is not shipped)")
    scenario = load_scenario(GRAPHS / "luxapose.toml")
    grey = cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE)
    dets = detect_leds(grey, scenario.robots[0].camera, scenario.leds)
    assert len(dets) == 5
    assert sorted(d.led_id for d in dets) == [1, 2, 3, 4, 5]
    # The map's centre LED (4000 Hz, id 5) is the one in the middle of the photo.
    middle = min(dets, key=lambda d: math.hypot(d.u - 3856, d.v - 2176))
    assert middle.led_id == 5
    # Neighbours on the rig's rectangle share an image row or column (the photo is mirrored,
    # so which side is which is not checked): 2000 & 3500 Hz share x, 2000 & 2500 Hz share y.
    by_id = {d.led_id: d for d in dets}
    for a, b in [(1, 4), (2, 3), (1, 2), (3, 4)]:
        du, dv = abs(by_id[a].u - by_id[b].u), abs(by_id[a].v - by_id[b].v)
        assert min(du, dv) < 0.05 * max(du, dv)


@pytest.mark.parametrize("phase", [0.0, 4.1e-4, 9.3e-4])
def test_heavy_blur_and_noise_near_black_still_decode(small, phase):
    """A low lit/dark threshold puts run boundaries in the blurred ramps' tails (a past bug)."""
    cam = small.robots[0].camera
    img = synth(cam, [(160.0, 120.0, 30.0, 700.0, phase)], ambient=2.0, noise=8.0, blur=1.5,
                seed=3)
    dets = detect_leds(img, cam, small.leds)
    assert len(dets) == 1 and dets[0].led_id == 2
    assert abs(dets[0].u - 160.0) < 0.3 and abs(dets[0].v - 120.0) < 0.3
