"""LED front end: each stage on small synthetic images with known answers, the whole image,
the log-to-log command, and the real Luxapose photo (skipped when ../shared/data is absent)."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from shared import GRAPHS, SHARED_DATA, write_log
from tool_modules import load_tool

from vo_mrcl.errors import FrontEndError
from vo_mrcl.frontend import (
    FrontEndSettings,
    PeriodFit,
    RowTimedDetector,
    RowTimeEstimate,
    StripeDecode,
    apparent_period_rows,
    clean_saturated_rows,
    combine_decodes,
    corrected_camera,
    decode_period_fit,
    decode_stripes,
    detect_leds,
    detect_leds_timed,
    detect_log,
    ellipse_centre_offset_px,
    find_candidates,
    fit_stripe_period,
    lit_extent,
    match_period,
    measure_disk,
    normalized_profile,
    position_camera,
    row_cumsum,
    row_profile,
    saturated_radius,
    stripe_periods_rows,
    stripe_transitions,
)
from vo_mrcl.geometry import quat_to_rotation, rotation_to_quat
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.records import Image, LedObservation, Odometry
from vo_mrcl.render import ImageFormation, project_led, render_image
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
    fit = measure_disk(A, row_cumsum(A), 5.0, 205.0, [25.0, 14.3], FrontEndSettings())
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
    prof = row_profile(row_cumsum(A), u, v, r)
    extent = lit_extent(prof, 5.0, 0.5, v, r, [25.0, 14.2857], FrontEndSettings())
    edges = stripe_transitions(prof, extent)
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


def test_the_scenario_frontend_table_tunes_the_detector(small):
    cam = small.robots[0].camera
    img = synth(cam, [(80.2, 90.6, 30.0, 400.0, 0.0)])
    assert [d.led_id for d in RowTimedDetector(small).detect("r1", img)] == [1]
    # A minimum radius above the disk's 30 px, given in [frontend], rejects it.
    tuned = parse_scenario(SMALL_TOML + "\n[frontend]\nmin_radius_px = 40.0\n", "small.toml")
    assert RowTimedDetector(tuned).detect("r1", img) == []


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


# --- few stripes, saturation, geometry of real cameras, row time ---------------------------------


def square_profile(period: float, rows: int, phase: float, noise: float, seed: int = 0,
                   lit: float = 150.0, dark: float = 10.0) -> np.ndarray:
    """A row profile of a 50 % square wave (exposure of one row) with Gaussian noise."""
    fine = (np.arange(rows * 16) + 0.5) / 16.0
    on = ((fine + phase) % period) < 0.5 * period
    duty = on.reshape(rows, 16).mean(axis=1)
    rng = np.random.default_rng(seed)
    return dark + (lit - dark) * duty + noise * rng.standard_normal(rows)


def test_period_fit_on_three_stripes_and_its_sigma_follows_the_rows():
    settings = FrontEndSettings()
    periods = {1: 3.0, 2: 3.6, 3: 4.32, 4: 5.18}  # neighbours 20 % apart
    errors, sigmas = [], []
    for seed in range(20):
        prof = square_profile(3.6, 12, 0.37 * seed, noise=4.0, seed=seed)  # 3.3 periods
        fit = fit_stripe_period(normalized_profile(prof, 10.0, list(periods.values())),
                                (0, 12), periods, settings)
        assert fit is not None
        errors.append(fit.period_rows - 3.6)
        sigmas.append(fit.sigma_rows)
        assert decode_period_fit(fit, periods, settings).led_id in (0, 2)  # never wrong
        assert decode_period_fit(fit, periods, settings).led_id == 2 or seed > 17
    z = np.array(errors) / np.array(sigmas)
    assert np.sqrt(np.mean(z**2)) < 2.0  # the sigma is honest
    assert np.median(sigmas) / 3.6 < 0.02  # 2 % from 12 rows: enough for 20 % spacing
    long = [fit_stripe_period(normalized_profile(square_profile(3.6, 48, 0.1 * s, 4.0, s),
                                                 10.0, list(periods.values())),
                              (0, 48), periods, settings).sigma_rows for s in range(10)]
    assert 3.0 < np.median(sigmas) / np.median(long) < 16.0  # N^-1.5: 8 for 4x the rows


def test_period_fit_leaves_two_plausible_leds_undecoded():
    settings = FrontEndSettings()
    periods = {1: 3.6, 2: 3.75}  # 4 % apart: 12 rows cannot tell them apart
    for seed in range(10):
        prof = square_profile(3.6, 12, 0.3 * seed, noise=4.0, seed=seed)
        fit = fit_stripe_period(normalized_profile(prof, 10.0, [3.6, 3.75]), (0, 12), periods,
                                settings)
        dec = decode_period_fit(fit, periods, settings)
        assert dec.led_id == 0 and dec.best_id in (1, 2)


def test_combine_decodes_never_picks_a_side():
    a = StripeDecode(25.0, 1, 0.99, 1, 6, 0.1)
    b = StripeDecode(14.0, 2, 0.99, 2, 0, 0.1)
    none = StripeDecode(math.nan, 0, 0.0, 0, 1)
    assert combine_decodes(a, b).led_id == 0
    assert combine_decodes(a, none).led_id == 1
    assert combine_decodes(none, b).led_id == 2
    assert combine_decodes(a, replace(a, transitions=0)).led_id == 1
    # The fit's evidence: the edges' LED ruled out (a missed stripe doubles the period).
    fit = PeriodFit(14.0, 0.1, {1: 20.0, 2: 0.0})
    assert combine_decodes(a, none, fit).led_id == 0
    assert combine_decodes(a, b, fit).led_id == 0  # ruled out, but not four times over
    assert combine_decodes(a, b, replace(fit, chi2_by_id={1: 80.0, 2: 0.0})).led_id == 2


SMALL_LED_TOML = SMALL_TOML.replace("radius = 0.25", "radius = 0.06").replace(
    "frequency = 400.0", "frequency = 2500.0").replace("frequency = 700.0", "frequency = 2000.0"
    ).replace("exposure = 2.0e-4", "exposure = 1.0e-4")


def test_small_led_with_four_stripes_decodes():
    """r = 7.2 px, stripe periods 4 and 5 rows: under 4 periods across the disk."""
    scen = parse_scenario(SMALL_LED_TOML, source="small_led.toml")
    cam = scen.robots[0].camera
    decoded = 0
    for k, phase in enumerate(np.linspace(0.0, 4e-4, 8, endpoint=False)):
        freq = 2500.0 if k % 2 else 2000.0
        img = synth(cam, [(100.3 + 7 * k, 120.6, 7.2, freq, phase)], noise=2.0, blur=0.5,
                    seed=k)
        dets = detect_leds(img, cam, scen.leds)
        assert len(dets) == 1
        assert dets[0].led_id in (0, 1 if freq == 2500.0 else 2)  # never wrong
        decoded += dets[0].led_id != 0
    assert decoded >= 7


def fine_disk(shape: tuple[int, int], u: float, v: float, r: float, gain: float, blur: float,
              ambient: float = 5.0, noise: float = 1.0, seed: int = 0) -> np.ndarray:
    """An unstriped disk, blurred on a 4x finer grid and averaged over each pixel, clipped."""
    n = 4
    off = (np.arange(n) + 0.5) / n - 0.5
    ys = (np.arange(shape[0])[:, None] + off).ravel()
    xs = (np.arange(shape[1])[:, None] + off).ravel()
    inside = ((xs[None, :] - u) ** 2 + (ys[:, None] - v) ** 2 <= r * r).astype(np.float32)
    fine = cv2.GaussianBlur(inside * gain, (0, 0), blur * n) if blur > 0 else inside * gain
    light = fine.reshape(shape[0], n, shape[1], n).mean(axis=(1, 3))
    rng = np.random.default_rng(seed)
    return np.clip(np.rint(ambient + light + noise * rng.standard_normal(shape)), 0, 255)


@pytest.mark.parametrize(("gain", "blur"), [(600.0, 0.7), (1500.0, 1.5), (900.0, 0.0)])
def test_saturated_radius_is_unbiased_where_the_half_level_chord_is_not(gain, blur):
    r = 40.0
    fitted, chords = [], []
    for k in range(4):  # four sub-pixel positions: the mean is the bias
        u, v = 60.3 + 0.27 * k, 58.7 - 0.19 * k
        A = fine_disk((120, 120), u, v, r, gain, blur, seed=k).astype(np.float32)
        rows = np.arange(round(v - 0.9 * r), round(v + 0.9 * r) + 1)
        chord = measure_disk(A, row_cumsum(A), 5.0, 255.0, [1000.0], FrontEndSettings())
        assert chord is not None
        radius = saturated_radius(A, chord.u, chord.v, chord.radius_px, rows, 5.0)
        assert radius is not None and abs(radius - r) < 0.25
        fitted.append(radius - r)
        chords.append(chord.radius_px - r)
    assert abs(np.mean(fitted)) < 0.1
    if blur > 0:
        assert np.mean(chords) > 0.3  # why the fit: the clipped edge's half level is outside


def test_clean_saturated_rows_keep_away_from_stripe_edges():
    profile = np.full(100, 255.0)
    profile[40:50] = 30.0  # a dark stripe
    rows = clean_saturated_rows(profile, 50.0, 50.0, 2.0, 250.0)
    assert rows.size and not np.any((rows >= 34) & (rows < 56))  # exposure 2 + 4 rows each side


def test_centre_under_distortion_tilt_and_readout_motion():
    """Rendered by vo_mrcl.render (its own geometry): the centre is the LED's projection at the
    time of its own row, within 0.05 px, where the plain row fit is off by more."""
    scen = load_scenario(GRAPHS / "paper_two_robot.toml")
    base = scen.robots[0].camera
    a = math.radians(2.0)
    R_tilt = quat_to_rotation((math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)))
    R_bc = quat_to_rotation(base.quat_base_camera_xyzw) @ R_tilt
    cam = replace(base, distortion=(-0.12, 0.03, 0.0, 0.0),
                  quat_base_camera_xyzw=tuple(float(q) for q in rotation_to_quat(R_bc)))
    led = scen.leds[3]
    formation = ImageFormation(read_noise_dn=0.0, electrons_per_dn=0.0, blur_sigma_px=0.7)

    start = load_tool("bench_frontend").pose_for_pixel(cam, led, 420.0, 1150.0, 0.3)

    def pose_at(t: float) -> np.ndarray:  # 0.5 m/s along x, turning at 2 rad/s
        return start + np.array([0.5 * t, 0.0, 2.0 * t])

    img = render_image(cam, [led], pose_at, {3: 1e-4}, formation, np.random.default_rng(0))
    t = 0.0
    for _ in range(8):
        p = project_led(cam, led, pose_at(t))
        t = p.v * cam.row_time_s + 0.5 * cam.exposure_s
    assert p.fully_visible and math.hypot(p.u - cam.cx, p.v - cam.cy) > 600  # off-centre
    dets = detect_leds(img, cam, scen.leds)
    assert len(dets) == 1 and dets[0].led_id == 3
    assert math.hypot(dets[0].u - p.u, dets[0].v - p.v) < 0.05
    x0, y0 = round(p.u) - 130, round(p.v) - 130
    roi = img[y0:y0 + 260, x0:x0 + 260].astype(np.float32)
    rough = measure_disk(roi, row_cumsum(roi), 2.0, 232.0,
                         list(stripe_periods_rows(cam, scen.leds).values()), FrontEndSettings())
    assert rough is not None
    assert math.hypot(rough.u + x0 - p.u, rough.v + y0 - p.v) > 0.15


def test_ellipse_centre_offset_of_a_tilted_camera(small):
    cam = small.robots[0].camera
    assert np.allclose(ellipse_centre_offset_px(cam, np.array([200.0, 50.0]), 30.0), 0.0,
                       atol=1e-9)  # upright: the disk's image is a circle
    a = math.radians(10.0)
    tilted = replace(cam, quat_base_camera_xyzw=(math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)))
    off = ellipse_centre_offset_px(tilted, np.array([cam.cx, cam.cy]), 30.0)
    # Tilt about x: the offset is along y, about r^2 / f * tan(tilt) = 0.53 px.
    assert abs(off[0]) < 1e-6 and 0.3 < abs(off[1]) < 0.8


def test_row_time_measured_from_the_stripes_and_used(small, tmp_path):
    true_cam = replace(small.robots[0].camera, row_time_s=1.03e-4)  # the scenario's is 3 % short
    src = tmp_path / "in.mcap"
    with LogWriter(src, scenario_text=SMALL_TOML) as w:
        for i in range(4):
            disks = [(80.0 + 7 * i, 90.0, 30.0, 400.0, 1e-4 * i),
                     (240.0, 150.0 - 5 * i, 30.0, 700.0, 3e-4 * i)]
            w.write(Image.from_grey("r1", 1_000_000_000 + i, synth(true_cam, disks, seed=i)))
    summary = detect_log(src, tmp_path / "out.mcap", small)
    estimate = summary.row_time["r1"]
    assert estimate.leds_used == 8
    assert estimate.row_time_s == pytest.approx(1.03e-4, rel=0.005)
    assert abs(estimate.row_time_s - 1.03e-4) < 3.0 * estimate.sigma_s + 1e-7
    assert estimate.relative_error == pytest.approx(1e-4 / 1.03e-4 - 1.0, abs=0.005)
    assert summary.decoded == 8
    dets, single = detect_leds_timed(synth(true_cam, [(160.0, 120.0, 30.0, 400.0, 0.0)]),
                                     small.robots[0].camera, small.leds)
    assert single is not None and single.leds_used == 1 and dets[0].led_id == 1


def luxapose_downscaled(k: int = 4) -> tuple[np.ndarray, Camera, list, Camera]:
    """The real photo cropped around its LEDs and area-averaged by k (LEDs at 1/k size), its
    camera (focal length, principal point and row time scaled), and the full photo's LEDs."""
    photo = SHARED_DATA / "luxapose" / "test_rig.jpg"
    if not photo.exists():
        pytest.skip(f"real data not present: {photo} (../shared/data is not shipped)")
    scenario = load_scenario(GRAPHS / "luxapose.toml")
    cam = scenario.robots[0].camera
    grey = cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE)
    x0, y0, x1, y1 = 2600, 900, 5200, 3400
    small_img = cv2.resize(grey[y0:y1, x0:x1], ((x1 - x0) // k, (y1 - y0) // k),
                           interpolation=cv2.INTER_AREA)
    small_cam = replace(cam, width=small_img.shape[1], height=small_img.shape[0],
                        fx=cam.fx / k, fy=cam.fy / k, cx=(cam.cx - x0 + 0.5) / k - 0.5,
                        cy=(cam.cy - y0 + 0.5) / k - 0.5, row_time_s=cam.row_time_s * k)
    full = [(d, (d.u + 0.5 - x0) / k - 0.5, (d.v + 0.5 - y0) / k - 0.5)
            for d in detect_leds(grey, cam, scenario.leds)]
    return small_img, small_cam, full, cam


def test_luxapose_photo_at_quarter_size_decodes_or_abstains():
    small_img, small_cam, full, _ = luxapose_downscaled(4)
    scenario = load_scenario(GRAPHS / "luxapose.toml")
    assert sorted(d.led_id for d, _, _ in full) == [1, 2, 3, 4, 5]
    dets, _ = detect_leds_timed(small_img, small_cam, scenario.leds)
    assert len(dets) == 5
    for d in dets:
        truth, u, v = min(full, key=lambda f: math.hypot(f[1] - d.u, f[2] - d.v))
        assert math.hypot(u - d.u, v - d.v) < 1.0 and 3.5 < d.radius_px < 7.0
        assert d.led_id in (0, truth.led_id)  # never a wrong ID
    assert sum(1 for d in dets if d.led_id) >= 3


def test_luxapose_row_time_from_its_five_leds():
    photo = SHARED_DATA / "luxapose" / "test_rig.jpg"
    if not photo.exists():
        pytest.skip(f"real data not present: {photo} (../shared/data is not shipped)")
    scenario = load_scenario(GRAPHS / "luxapose.toml")
    grey = cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE)
    dets, estimate = detect_leds_timed(grey, scenario.robots[0].camera, scenario.leds)
    assert sorted(d.led_id for d in dets) == [1, 2, 3, 4, 5]
    assert estimate is not None and estimate.leds_used == 5
    # Measured: about 1 % longer than the README's 1 / 47540 s, to a few tenths of a percent.
    assert 0.003 < -estimate.relative_error < 0.02
    assert estimate.sigma_s / estimate.row_time_s < 0.005


def test_an_led_faster_than_two_rows_is_tried_at_its_alias():
    assert apparent_period_rows(1.8) == pytest.approx(2.25)  # 0.556 cycles/row -> 0.444
    assert apparent_period_rows(4.0) == pytest.approx(4.0)
    settings = FrontEndSettings()
    periods = {1: 2.25, 2: 1.8, 3: 3.0}  # LED 2 shows as 2.25 rows, like LED 1
    prof = square_profile(2.25, 24, 0.4, noise=2.0)
    fit = fit_stripe_period(normalized_profile(prof, 10.0, [2.25, 3.0]), (0, 24), periods,
                            settings)
    assert fit is not None and fit.chi2_by_id[2] < 1.0
    assert decode_period_fit(fit, periods, settings).led_id == 0
    del periods[2]
    assert decode_period_fit(fit_stripe_period(normalized_profile(prof, 10.0, [2.25, 3.0]),
                                               (0, 24), periods, settings),
                             periods, settings).led_id == 1


def test_a_measured_row_time_replaces_the_nominal_only_on_enough_leds() -> None:
    # One rule for the camera used and the detect warning: significantly off (2 sigma) and on
    # at least row_time_min_leds decoded LEDs.
    settings = FrontEndSettings()
    cam = load_scenario(GRAPHS / "paper_two_robot.toml").robots[0].camera
    off = cam.row_time_s * 1.02
    few = RowTimeEstimate(off, 1e-3 * off, settings.row_time_min_leds - 1, cam.row_time_s)
    enough = replace(few, leds_used=settings.row_time_min_leds)
    within = replace(enough, sigma_s=0.011 * off)
    assert not few.replaces_nominal(settings) and corrected_camera(cam, few, settings) is cam
    assert not within.replaces_nominal(settings)
    assert enough.replaces_nominal(settings)
    assert corrected_camera(cam, enough, settings).row_time_s == off
