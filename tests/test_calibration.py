"""Installation calibration in the graph: the calibration columns against the linearized C++
graph, the observed-directions step, recovered faults on generated logs, "not observable" on
logs built to make them so, and the corrected scenario written by `smooth --write-map`."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from shared import GRAPHS, PAPER_SCENARIO
from typer.testing import CliRunner

from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import _lm, smooth_graph
from vo_mrcl.cli import app
from vo_mrcl.graph import build_problem
from vo_mrcl.installation import Directions, mount_of, observable_step, without_priors
from vo_mrcl.pipeline import read_observations, resolve_scenario
from vo_mrcl.scenario import load_scenario, with_settings
from vo_mrcl.simulate import InstallationFaults, read_true_scenario, simulate

FAULTS = InstallationFaults(tilt_deg=1.0, offset_error_m=0.02, map_error_m=0.03)


def _with_priors(sc, led_sigma: float, mount_sigma: tuple[float, float, float, float]):
    leds = {i: dataclasses.replace(led, position_sigma_m=led_sigma) for i, led in sc.leds.items()}
    robots = tuple(dataclasses.replace(r, camera=dataclasses.replace(
        r.camera, extrinsic_sigma=mount_sigma)) for r in sc.robots)
    return dataclasses.replace(sc, leds=leds, robots=robots)


# --- the linear algebra ------------------------------------------------------------------------


def test_calibration_columns_are_the_derivative_of_the_linearized_graph() -> None:
    """Without a robust kernel the whitened error b of the C++ graph moves by -B delta when the
    installation moves by delta; with it, the LED rows' whitening equals what GTSAM used."""
    sc = _with_priors(gs.scenario(2, graph={"robust_kernel": "none"}), 0.03,
                      (0.02, 0.02, 0.02, 0.02))
    obs = gs.simulate(sc, gs.moving_paths(2, 20.0, seed=2), seed=2)
    p = build_problem(obs)
    tree = p.active
    values, _ = _lm(p.graph(), p.values(p.seeds), 30)

    def whitened_error() -> np.ndarray:
        S = p.graph().linearize(values).sparseJacobian_()
        rows, cols = S[0].astype(int) - 1, S[1].astype(int) - 1
        b = np.zeros(int(rows.max()) + 1)
        last = cols == values.dim()
        b[rows[last]] = S[2][last]
        return b

    b0 = whitened_error()
    B = p._installation_columns(tree, values, len(b0)).toarray()
    inst = p.installation
    assert B.shape[1] == inst.size == 2 * 3 + 4 * 2
    eps = 1e-6
    for k in range(inst.size):
        step = np.zeros(inst.size)
        step[k] = eps
        p.step_installation(step)
        moved = whitened_error()
        p.step_installation(-step)
        scale = max(1.0, float(np.abs(B[:, k]).max()))
        assert np.allclose(-(moved - b0) / eps, B[:, k], atol=1e-3 * scale)


def test_step_follows_observed_directions_only() -> None:
    """Two parameters with prior sigma 1; the data inform only their sum, 1000 times more
    than the prior: the step moves the sum to the data's value and leaves the difference."""
    h = np.array([1.0, 1.0]) / math.sqrt(2)
    info = 1000.0 * np.outer(h, h)
    schur = info + np.eye(2)
    rhs = info @ np.array([0.3, 0.3])  # the data say x = (0.3, 0.3)
    step = observable_step(schur, rhs, 0, np.ones(2), 9.0)
    assert step == pytest.approx([0.3 * 1000 / 1001] * 2, rel=1e-9)
    d = Directions.of(schur, 0, np.ones(2))
    assert sorted(d.ratio) == pytest.approx([0.0, 1000.0], abs=1e-9)
    # Held direction: the prior's variance (0.5 along each axis); observed: 0.5 / 1001.
    assert np.diag(d.covariance(9.0)) == pytest.approx([0.5 + 0.5 / 1001] * 2)
    assert np.diag(d.covariance(2000.0)) == pytest.approx([1.0, 1.0])


# --- recovered faults --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def faulty_three(tmp_path_factory):
    """90 s of graphs/calibration_three_robot.toml with every camera tilted 1 degree and LED map
    errors of 3 cm (the offsets exact: a tilt and an offset differ only by perspective), and
    the estimates with and without its priors."""
    path = tmp_path_factory.mktemp("calib") / "three.mcap"
    simulate(load_scenario(GRAPHS / "calibration_three_robot.toml"), path, protocol="moving",
             duration_s=90.0, seed=1, detections_only=True,
             faults=InstallationFaults(tilt_deg=1.0, map_error_m=0.03))
    believed = resolve_scenario(path, None)
    obs, _ = read_observations(path, believed)
    plain = dataclasses.replace(obs, scenario=without_priors(believed))
    return obs, read_true_scenario(path), smooth_graph(obs), smooth_graph(plain)


def _aligned(est, obs, true) -> dict:
    """bench_calibration's score: errors after the SE(2) that best aligns the LED maps."""
    import sys
    sys.path.insert(0, str(GRAPHS.parent / "tools"))
    from bench_calibration import score
    return score(est, obs, obs.scenario, true, 0.0)


def test_faults_are_recovered_where_the_report_calls_them_observable(faulty_three) -> None:
    obs, true, est, plain = faulty_three
    report = est.info["installation"]
    calibrated, today = _aligned(est, obs, true), _aligned(plain, obs, true)
    assert calibrated["mean_aligned_m"] < 0.5 * today["mean_aligned_m"]
    for row in report["cameras"]:
        nominal = obs.scenario.robot(row["robot"]).camera
        truth = mount_of(nominal, true.robot(row["robot"]).camera)
        assert row["observable"] == [False, False, True, True]  # the offsets are fixed
        assert row["reason"][:2] == ["fixed by the scenario"] * 2
        assert np.degrees(np.abs(np.subtract(row["tilt_rad"], truth[2:]))).max() < 0.1
    seen = calibrated["led_aligned_error_m"]
    for row in report["leds"]:
        if row["observable"]:
            assert seen[row["id"]] < 0.01, row["id"]
        if row["id"] not in seen:  # never in view: the map's value, not observable
            assert not row["observable"]
            assert np.abs(row["shift_m"]).max() < 1e-9


def test_the_installation_is_reported_without_odometry_calibration(faulty_three) -> None:
    # The report comes with the installation's estimate, not with the odometry calibration's
    # share of the covariances.
    obs, _, est, _ = faulty_three
    sc = obs.scenario
    off = dataclasses.replace(obs, scenario=with_settings(sc, graph={"calibration_rounds": 0}))
    report = smooth_graph(off, covariances=False).info["installation"]
    assert [c["robot"] for c in report["cameras"]] == [r.name for r in sc.robots]
    assert [row["id"] for row in report["leds"]] == \
        [row["id"] for row in est.info["installation"]["leds"]]


def test_without_priors_nothing_is_estimated(faulty_three) -> None:
    _, _, _, plain = faulty_three
    assert "installation" not in plain.info


# --- not observable ----------------------------------------------------------------------------


def test_parked_robot_and_a_led_seen_from_one_place_are_not_observable(tmp_path, paper) -> None:
    """The paper's static protocol: robot2 stays parked under LED 2 (so its mounting and LED 2,
    seen from one place only, are not observable); nobody sees LED 1."""
    path = tmp_path / "static.mcap"
    simulate(paper, path, protocol="static", duration_s=60.0, seed=4, detections_only=True,
             faults=FAULTS)
    obs, _ = read_observations(path, resolve_scenario(path, None))
    report = smooth_graph(obs).info["installation"]
    leds = {row["id"]: row for row in report["leds"]}
    cams = {row["robot"]: row for row in report["cameras"]}
    assert not leds[1]["observable"] and not leds[2]["observable"]
    assert leds[2]["reason"] == "not observable from this log"
    assert not any(cams["robot2"]["observable"])
    assert cams["robot2"]["reason"] == ["not observable from this log"] * 4


# --- the corrected scenario --------------------------------------------------------------------


def test_write_map_writes_the_observed_corrections(tmp_path) -> None:
    path = tmp_path / "log.mcap"
    simulate(load_scenario(PAPER_SCENARIO), path, protocol="moving", duration_s=20.0, seed=3,
             detections_only=True, faults=FAULTS)
    out, corrected = tmp_path / "out", tmp_path / "corrected.toml"
    result = CliRunner().invoke(app, ["--quiet", "smooth", str(path), "--out", str(out),
                                      "--no-figures", "--write-map", str(corrected)])
    assert result.exit_code == 0, result.output
    assert "3 LEDs and 2 cameras corrected" in result.output
    sc = load_scenario(corrected)
    believed = resolve_scenario(path, None)
    report = json.loads((out / "estimates.json").read_text())
    report = next(m["info"]["installation"] for m in report["methods"]
                  if "installation" in m["info"])
    # LED 1 is never seen: the map's position and prior; LED 2 moves by its estimated shift
    # and its prior shrinks to its sigma as estimated.
    assert sc.leds[1].position_sigma_m == pytest.approx(0.03)
    assert sc.leds[1].position_world_m == pytest.approx(believed.leds[1].position_world_m)
    led2 = next(row for row in report["leds"] if row["id"] == 2)
    assert sc.leds[2].position_world_m[:2] == pytest.approx(led2["estimate_m"][:2])
    assert sc.leds[2].position_sigma_m < 0.03
    for row in report["cameras"]:
        cam = sc.robot(row["robot"]).camera
        assert mount_of(believed.robot(row["robot"]).camera, cam) == pytest.approx(
            np.r_[row["offset_m"], row["tilt_rad"]], abs=1e-9)
    # The corrected scenario smooths the log it came from, whose /tf_static has the nominal
    # mountings: the calibrated extrinsic is used, with a warning.
    rerun = CliRunner().invoke(app, ["smooth", str(path), "--out", str(tmp_path / "rerun"),
                                     "--no-figures", "--scenario", str(corrected)])
    assert rerun.exit_code == 0, rerun.output
    assert "/tf_static" in rerun.output and "calibrated" in rerun.output
    again = CliRunner().invoke(app, ["--quiet", "smooth", str(path), "--out", str(out),
                                     "--force", "--no-figures", "--write-map",
                                     str(tmp_path / "x.toml"), "--scenario",
                                     str(PAPER_SCENARIO)])
    assert again.exit_code == 2 and "nothing to write" in again.output
