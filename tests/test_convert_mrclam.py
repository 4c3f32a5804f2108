"""vo_mrcl.convert.mrclam and ``vo-mrcl convert mrclam``: a synthetic MRCLAM folder with known
geometry, and the real Dataset 6.

The checks use their own arithmetic (complex-number arcs, np.interp of the raw files, the
scenario's parsed extrinsic) rather than the converter's helpers, so a converter bug shows.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from shared import SHARED_DATA
from typer.testing import CliRunner

from vo_mrcl.cli import app
from vo_mrcl.convert import mrclam as cm
from vo_mrcl.errors import ConversionError
from vo_mrcl.logio import LogReader
from vo_mrcl.records import LedObservation, Odometry, StaticTransform
from vo_mrcl.scenario import parse_scenario

REAL_DATA = SHARED_DATA / "mrclam6"

# --- independent helpers ------------------------------------------------------------------------


def arc_poses(t_s: np.ndarray, v: np.ndarray, w: np.ndarray, query_s: np.ndarray) -> np.ndarray:
    """Zero-order-hold arc integration, one sample at a time with complex numbers."""
    pos = 0j
    yaw = 0.0
    at = [(t_s[0], pos, yaw)]
    for k in range(len(t_s) - 1):
        pos, yaw = _arc(pos, yaw, v[k], w[k], t_s[k + 1] - t_s[k])
        at.append((t_s[k + 1], pos, yaw))
    out = []
    starts = np.asarray(t_s)
    for q in query_s:
        k = int(np.searchsorted(starts, q, side="right") - 1)
        p, a = _arc(at[k][1], at[k][2], v[k], w[k], q - at[k][0])
        out.append((p.real, p.imag, math.remainder(a, 2 * math.pi)))
    return np.array(out)


def _arc(pos: complex, yaw: float, v: float, w: float, dt: float) -> tuple[complex, float]:
    if dt <= 0:
        return pos, yaw
    if abs(w) < 1e-12:
        return pos + v * dt * complex(math.cos(yaw), math.sin(yaw)), yaw
    # Circle of radius v/w: p(t) = c - i (v/w) e^{i yaw(t)}.
    centre = pos + 1j * (v / w) * complex(math.cos(yaw), math.sin(yaw))
    yaw2 = yaw + w * dt
    return centre - 1j * (v / w) * complex(math.cos(yaw2), math.sin(yaw2)), yaw2


def interp_pose(t: np.ndarray, pose: np.ndarray, q: np.ndarray) -> np.ndarray:
    yaw = np.unwrap(pose[:, 2])
    return np.stack([np.interp(q, t, pose[:, 0]), np.interp(q, t, pose[:, 1]),
                     np.interp(q, t, yaw)], axis=-1)


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """inverse(a) * b of planar poses."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy,
                     math.remainder(b[2] - a[2], 2 * math.pi)])


def led_world_from_camera(scenario, robot: str, obs: LedObservation, pose: np.ndarray
                          ) -> np.ndarray:
    """The sighting mapped to world with the scenario's extrinsic and a planar pose."""
    T = scenario.robot(robot).camera.T_base_camera
    p_base = T[:3, :3] @ np.asarray(obs.position_camera_m) + T[:3, 3]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([pose[0] + c * p_base[0] - s * p_base[1],
                     pose[1] + s * p_base[0] + c * p_base[1], p_base[2]])


def read_log(path: Path):
    with LogReader(path) as log:
        text = log.scenario_text()
        records = list(log.records())
        stamps_ok = all(
            m.log_time == m.publish_time for _, _, m in log.raw_messages())
        header_ok = all(
            rec.stamp_ns == m.log_time
            for s, c, m in log.raw_messages() for rec in log.decode(s, c, m)
            if not isinstance(rec, StaticTransform))
    assert stamps_ok and header_ok, "log_time must equal publish_time and header.stamp"
    return text, records


# --- a synthetic dataset in the MRCLAM format ---------------------------------------------

HEADER = "# UTIAS MRCLAM synthetic\n# test\n# format\n# columns\n"
T0 = 1248444175.0
LANDMARKS = {s: (0.5 * (s - 13), 2.0 + (s % 3)) for s in range(6, 21)}
BARCODES = {s: 100 + 3 * s for s in range(1, 21)}
COMMANDS = {1: [(0.20, 0.10), (0.15, -0.25)], 2: [(0.10, -0.20), (0.25, 0.05)]}
STARTS = {1: (0.3, -1.0, 0.4), 2: (-1.5, 0.5, -2.9)}  # world pose at the first odometry sample
ODOM_START = {1: 2.0, 2: 2.5}  # s after T0
SWITCH = 8.0  # s after T0: the second command
SIGMA_R, SIGMA_B = 0.10, 0.01


def _truth(subject: int, t: np.ndarray) -> np.ndarray:
    """World pose of a synthetic robot (the commands hold exactly; before its odometry starts
    the robot already drives its first command)."""
    (v1, w1), (v2, w2) = COMMANDS[subject]
    t_rel = np.asarray(t) - ODOM_START[subject]
    t_switch = SWITCH - ODOM_START[subject]
    out = []
    for tr in t_rel:
        pos, yaw = 0j, 0.0
        if tr <= t_switch:
            pos, yaw = _arc(pos, yaw, v1, w1, tr) if tr >= 0 else _arc(
                pos, yaw, -v1, -w1, -tr)
        else:
            pos, yaw = _arc(pos, yaw, v1, w1, t_switch)
            pos, yaw = _arc(pos, yaw, v2, w2, tr - t_switch)
        x0, y0, a0 = STARTS[subject]
        p = complex(x0, y0) + pos * complex(math.cos(a0), math.sin(a0))
        out.append((p.real, p.imag, math.remainder(a0 + yaw, 2 * math.pi)))
    return np.array(out)


def write_synthetic(folder: Path, seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    folder.mkdir()
    (folder / "Barcodes.dat").write_text(
        HEADER + "".join(f"  {s} \t  {b}\n" for s, b in BARCODES.items()))
    (folder / "Landmark_Groundtruth.dat").write_text(HEADER + "".join(
        f"  {s} \t {x:.8f} \t {y:.8f} \t 0.0001 \t 0.0001\n" for s, (x, y) in LANDMARKS.items()))
    truth = {}
    for subject in (1, 2):
        # Odometry at 100 Hz with a 0.6 s gap while moving and one duplicated stamp.
        t = np.round(np.arange(ODOM_START[subject], 20.0, 0.01), 3)
        t = t[(t < 5.0) | (t > 5.6)]
        t = np.sort(np.concatenate([t, [t[100]]]))
        cmd = np.array([COMMANDS[subject][0] if x < SWITCH else COMMANDS[subject][1] for x in t])
        rows = [f"{T0 + x:.3f} \t {v:.3f} \t {w:.3f}\n" for x, (v, w) in zip(t, cmd, strict=True)]
        (folder / f"Robot{subject}_Odometry.dat").write_text(HEADER + "".join(rows))
        tg = np.round(np.arange(0.0, 20.0, 1 / 60), 3)
        pg = _truth(subject, tg)
        (folder / f"Robot{subject}_Groundtruth.dat").write_text(HEADER + "".join(
            f"{T0 + x:.3f} \t {p[0]:.8f} \t {p[1]:.8f} \t {p[2]:.8f}\n"
            for x, p in zip(tg, pg, strict=True)))
        # Sightings at 5 Hz of the three closest landmarks, plus one robot and one unknown code.
        rows = []
        for x in np.round(np.arange(ODOM_START[subject] + 0.1, 19.9, 0.2), 3):
            pose = _truth(subject, np.array([x]))[0]
            dist = {s: math.hypot(lx - pose[0], ly - pose[1]) for s, (lx, ly) in LANDMARKS.items()}
            for s in sorted(dist, key=dist.get)[:3]:
                lx, ly = LANDMARKS[s]
                b = math.remainder(math.atan2(ly - pose[1], lx - pose[0]) - pose[2], 2 * math.pi)
                r = dist[s] + rng.normal(0, SIGMA_R)
                b = b + rng.normal(0, SIGMA_B)
                rows.append(f"{T0 + x:.3f} \t {BARCODES[s]} \t {r:.3f} \t {b:.3f}\n")
            rows.append(f"{T0 + x:.3f} \t {BARCODES[3 - subject]} \t 2.000 \t 0.100\n")
            rows.append(f"{T0 + x:.3f} \t 999 \t 2.000 \t 0.100\n")
        (folder / f"Robot{subject}_Measurement.dat").write_text(HEADER + "".join(rows))
        first = t >= max(ODOM_START.values()) - 1e-9  # the converter's common start
        truth[subject] = (t[first], cmd[first])
    return truth


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mrclam") / "data"
    odom = write_synthetic(folder)
    dataset = cm.load_dataset(folder, [1, 2])
    out = folder.parent / "log.mcap"
    summary, text = cm.convert(dataset, out)
    return folder, odom, summary, text, out


def test_synthetic_counts_and_scenario(synthetic) -> None:
    _, _, summary, text, out = synthetic
    log_text, records = read_log(out)
    assert log_text == text
    scenario = parse_scenario(text)
    assert list(scenario.names) == ["robot1", "robot2"]
    assert sorted(scenario.leds) == list(range(6, 21))
    for s, (x, y) in LANDMARKS.items():
        assert scenario.leds[s].position_world_m == pytest.approx((x, y, cm.LANDMARK_HEIGHT_M))
    assert len({led.frequency_hz for led in scenario.leds.values()}) == 15
    leds = [r for r in records if isinstance(r, LedObservation)]
    images = {(r.robot, r.stamp_ns) for r in leds}
    for name in ("robot1", "robot2"):
        n_images = len({s for rob, s in images if rob == name})
        assert summary.sightings[name]["kept"] == 3 * n_images
        assert summary.sightings[name]["robot_sighting"] == n_images
        assert summary.sightings[name]["unknown_barcode"] == n_images
        assert summary.messages[f"/{name}/led"] == 3 * n_images
    assert {r.led_id for r in leds} <= set(range(6, 21))
    tf = [r for r in records if isinstance(r, StaticTransform)]
    assert {t.child_frame for t in tf} == {"robot1/camera_optical", "robot2/camera_optical"}


def test_synthetic_odometry_is_the_exact_arc_integration(synthetic) -> None:
    _, odom, _, _, out = synthetic
    _, records = read_log(out)
    for subject, (t, cmd) in odom.items():
        name = f"robot{subject}"
        msgs = [r for r in records if isinstance(r, Odometry) and r.robot == name]
        stamps = np.array([r.stamp_ns for r in msgs])
        assert stamps[0] == round((T0 + t[0]) * 1e6) * 1000
        assert np.all(np.diff(stamps) == 20_000_000)  # the 50 Hz grid, across the gap
        got = np.array([r.pose for r in msgs])
        assert got[0] == pytest.approx([0, 0, 0], abs=1e-12)
        q = (stamps - stamps[0]) * 1e-9 + t[0]
        want = arc_poses(t, cmd[:, 0], cmd[:, 1], q)
        assert np.max(np.abs(got - want)) < 1e-6
        # The commands are exact, so the dead reckoning is the true motion too.
        true = _truth(subject, q)
        start = _truth(subject, q[:1])[0]
        rel = np.array([relative(start, p) for p in true])
        assert np.max(np.abs(got - rel)) < 1e-6
        twist = np.array([[r.v_mps, r.w_radps] for r in msgs])
        held = np.array([cmd[np.searchsorted(t, x + 1e-9, side="right") - 1] for x in q])
        assert np.allclose(twist, held)


def test_synthetic_sightings_map_back_to_the_landmarks(synthetic) -> None:
    _, _, summary, text, out = synthetic
    scenario = parse_scenario(text)
    _, records = read_log(out)
    for name, subject in (("robot1", 1), ("robot2", 2)):
        leds = [r for r in records if isinstance(r, LedObservation) and r.robot == name]
        errors = []
        for obs in leds:
            pose = _truth(subject, np.array([obs.stamp_ns * 1e-9 - T0]))[0]
            world = led_world_from_camera(scenario, name, obs, pose)
            assert world[2] == pytest.approx(cm.LANDMARK_HEIGHT_M, abs=1e-9)
            assert obs.position_world_m == pytest.approx((*LANDMARKS[obs.led_id],
                                                          cm.LANDMARK_HEIGHT_M))
            errors.append(math.hypot(*(world[:2] - LANDMARKS[obs.led_id])))
            assert math.isnan(obs.u) and math.isnan(obs.v) and math.isnan(obs.radius_px)
            assert obs.pixel_covariance == (0.0,) * 4
        assert np.median(errors) < 0.3
        noise = summary.noise[name]
        assert noise.sigma_range_m == pytest.approx(SIGMA_R, rel=0.25)
        assert noise.sigma_bearing_rad == pytest.approx(SIGMA_B, rel=0.3)
        # Covariance: sigma_r^2 along the line of sight, (r sigma_b)^2 across it, in the base.
        T = scenario.robot(name).camera.T_base_camera
        for obs in leds[:20]:
            p = T[:3, :3] @ np.asarray(obs.position_camera_m)
            C = T[:3, :3] @ obs.position_cov @ T[:3, :3].T
            r = math.hypot(p[0], p[1])
            along = np.array([p[0], p[1], 0.0]) / r
            across = np.array([-p[1], p[0], 0.0]) / r
            assert along @ C @ along == pytest.approx(noise.sigma_range_m ** 2, rel=1e-9)
            assert across @ C @ across == pytest.approx((r * noise.sigma_bearing_rad) ** 2,
                                                        rel=1e-9)
            assert along @ C @ across == pytest.approx(0.0, abs=1e-12)
            assert C[2, 2] == pytest.approx(cm.Z_VARIANCE_M2)
            assert np.allclose(obs.position_cov, obs.position_cov.T)


def test_synthetic_initial_relative_pose_is_the_ground_truth_one(synthetic) -> None:
    _, odom, _, text, _ = synthetic
    rel = parse_scenario(text).robot("robot2").initial_relative_pose
    assert rel is not None and rel.reference == "robot1"
    assert rel.sigma == pytest.approx(cm.DEFAULT_RELATIVE_SIGMA)
    g1 = _truth(1, np.array([odom[1][0][0]]))[0]
    g2 = _truth(2, np.array([odom[2][0][0]]))[0]
    assert rel.T_ref_odom == pytest.approx(relative(g1, g2), abs=1e-4)


def test_synthetic_one_at_a_time_keeps_the_closest_every_half_second(synthetic, tmp_path) -> None:
    folder = synthetic[0]
    dataset = cm.load_dataset(folder, [1, 2])
    out = tmp_path / "single.mcap"
    summary, _ = cm.convert(dataset, out, cm.ConversionOptions(one_at_a_time=True))
    _, records = read_log(out)
    for name in ("robot1", "robot2"):
        leds = [r for r in records if isinstance(r, LedObservation) and r.robot == name]
        stamps = np.array([r.stamp_ns for r in leds])
        assert np.all(np.diff(stamps) >= 500_000_000)
        assert len(leds) == pytest.approx(summary.sightings[name]["kept"])
        dropped = summary.sightings[name]["one_at_a_time_dropped"]
        full = [r for r in read_log(synthetic[4])[1]
                if isinstance(r, LedObservation) and r.robot == name]
        for obs in leds:
            same = [o for o in full if o.stamp_ns == obs.stamp_ns]
            ranges = [np.hypot(*o.position_camera_m[:2]) for o in same]
            assert np.hypot(*obs.position_camera_m[:2]) == pytest.approx(min(ranges))
        assert dropped == len(full) - len(leds)


def test_bad_inputs_give_one_line_errors(tmp_path) -> None:
    with pytest.raises(ConversionError, match="no such dataset folder"):
        cm.load_dataset(tmp_path / "nope")
    (tmp_path / "d").mkdir()
    with pytest.raises(ConversionError, match=r"Barcodes\.dat: missing"):
        cm.load_dataset(tmp_path / "d")
    with pytest.raises(ConversionError, match="--robots"):
        cm.parse_robots("1,7")
    with pytest.raises(ConversionError, match="--odom-rate"):
        cm.check_options(cm.ConversionOptions(odom_rate_hz=-1.0))
    with pytest.raises(ConversionError, match="--relative-sigma"):
        cm.parse_relative_sigma("0.01,0.01")


def test_cli_error_is_one_line_exit_2(tmp_path) -> None:
    runner = CliRunner()
    nope = tmp_path / "nope"
    result = runner.invoke(app, ["--quiet", "convert", "mrclam", "--data", str(nope), "--out",
                                 str(tmp_path / "x.mcap")])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and str(nope) in lines[0] and "--data" in lines[0]
    assert "Traceback" not in result.output and not (tmp_path / "x.mcap").exists()
    result = runner.invoke(app, ["--quiet", "convert", "mrclam", "--data", str(nope), "--out",
                                 str(tmp_path / "x.mcap"), "--start", "-1"])
    assert result.exit_code == 2 and "--start must be >= 0" in result.output


def test_cli_writes_the_log_and_the_scenario(synthetic, tmp_path) -> None:
    folder, _, _, text, _ = synthetic
    out, scenario_out = tmp_path / "cli.mcap", tmp_path / "cli.toml"
    args = ["--quiet", "convert", "mrclam", "--data", str(folder), "--robots", "1,2", "--out",
            str(out), "--scenario-out", str(scenario_out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert f"wrote {out} and {scenario_out}" in result.output
    assert scenario_out.read_text() == read_log(out)[0] == text
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "already exists; pass --force" in again.output
    assert CliRunner().invoke(app, [*args, "--force"]).exit_code == 0


# --- the real Dataset 6 --------------------------------------------------------------------------

needs_data = pytest.mark.skipif(not (REAL_DATA / "Barcodes.dat").is_file(),
                                reason=f"MRCLAM Dataset 6 not found at {REAL_DATA}")


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    dataset = cm.load_dataset(REAL_DATA)
    out = tmp_path_factory.mktemp("real") / "slice.mcap"
    summary, text = cm.convert(dataset, out, cm.ConversionOptions(start_s=100.0, duration_s=60.0))
    return dataset, summary, text, out


@needs_data
def test_real_slice_sightings_match_the_map(real) -> None:
    dataset, summary, text, out = real
    scenario = parse_scenario(text)
    log_text, records = read_log(out)
    assert log_text == text
    maha = []
    for subject, robot in dataset.robots.items():
        name = robot.name
        leds = [r for r in records if isinstance(r, LedObservation) and r.robot == name]
        assert leds, name
        gt = np.loadtxt(REAL_DATA / f"Robot{subject}_Groundtruth.dat", comments="#")
        t = np.array([o.stamp_ns * 1e-9 for o in leds])
        pose = interp_pose(gt[:, 0], gt[:, 1:4], t)
        err = [math.hypot(*(led_world_from_camera(scenario, name, o, p)[:2]
                            - np.asarray(o.position_world_m[:2])))
               for o, p in zip(leds, pose, strict=True)]
        assert np.median(err) < 0.3, (name, np.median(err))
        # Mahalanobis distances with the message covariance (the noise is the right size)
        T = scenario.robot(name).camera.T_base_camera
        for o, p in zip(leds, pose, strict=True):
            c, s = math.cos(p[2]), math.sin(p[2])
            d = np.asarray(o.position_world_m[:2]) - p[:2]
            want_base = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
            got_base = (T[:3, :3] @ np.asarray(o.position_camera_m))[:2]
            C = (T[:3, :3] @ o.position_cov @ T[:3, :3].T)[:2, :2]
            e = got_base - want_base
            maha.append(float(e @ np.linalg.solve(C, e)))
        noise = summary.noise[name]
        assert 0.03 < noise.sigma_range_m < 0.3 and 0.002 < noise.sigma_bearing_rad < 0.03
    # Pooled over the robots (one robot has only 13 sightings in this slice, mostly while
    # turning): most sightings lie inside the chi2(2) 99.7 % ellipse.
    assert np.mean(np.array(maha) < 11.8) > 0.8


@needs_data
def test_real_slice_odometry_and_relative_poses(real) -> None:
    dataset, summary, text, out = real
    _, records = read_log(out)
    scenario = parse_scenario(text)
    gt0 = {}
    for subject, robot in dataset.robots.items():
        name = robot.name
        raw = np.loadtxt(REAL_DATA / f"Robot{subject}_Odometry.dat", comments="#")
        msgs = [r for r in records if isinstance(r, Odometry) and r.robot == name]
        stamps_s = np.array([r.stamp_ns for r in msgs]) * 1e-9
        first = int(np.searchsorted(raw[:, 0], stamps_s[0] - 5e-4))
        assert abs(raw[first, 0] - stamps_s[0]) < 1e-3
        raw = raw[first:]
        want = arc_poses(raw[:, 0] - raw[0, 0], raw[:, 1], raw[:, 2], stamps_s - raw[0, 0])
        got = np.array([r.pose for r in msgs])
        d = got - want
        d[:, 2] = np.remainder(d[:, 2] + np.pi, 2 * np.pi) - np.pi
        assert np.max(np.abs(d)) < 1e-5, name
        assert 55.0 < stamps_s[-1] - stamps_s[0] <= 60.0
        gt = np.loadtxt(REAL_DATA / f"Robot{subject}_Groundtruth.dat", comments="#")
        gt0[name] = interp_pose(gt[:, 0], gt[:, 1:4], stamps_s[:1])[0]
    for name in ("robot2", "robot3", "robot4", "robot5"):
        rel = scenario.robot(name).initial_relative_pose
        assert rel is not None and rel.reference == "robot1"
        assert rel.T_ref_odom == pytest.approx(relative(gt0["robot1"], gt0[name]), abs=1e-4)
    counts = {k: v for k, v in summary.messages.items()}
    assert counts["/tf_static"] == 1 and all(counts[f"/robot{k}/odom"] > 2900 for k in range(1, 6))


@needs_data
def test_real_slice_one_at_a_time(tmp_path) -> None:
    dataset = cm.load_dataset(REAL_DATA, [3, 5])
    out = tmp_path / "single.mcap"
    summary, _ = cm.convert(dataset, out, cm.ConversionOptions(
        start_s=100.0, duration_s=60.0, one_at_a_time=True))
    _, records = read_log(out)
    for name in ("robot3", "robot5"):
        stamps = np.array([r.stamp_ns for r in records
                           if isinstance(r, LedObservation) and r.robot == name])
        assert len(stamps) > 20
        assert np.all(np.diff(stamps) >= 500_000_000)
        assert summary.sightings[name]["one_at_a_time_dropped"] > 0
