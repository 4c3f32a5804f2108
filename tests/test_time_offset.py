"""Camera clock offsets (vo_mrcl.time_offset): the footprint derivative, recovery of a simulated
offset (and of zero), robots that do not move, inputs left alone, the setting, the graph."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from shared import PAPER_SCENARIO

from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import smooth_graph
from vo_mrcl.logio import LogReader
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import LedTable, Observations, OdometryTrack, collect
from vo_mrcl.scenario import load_scenario, parse_scenario
from vo_mrcl.simulate import simulate
from vo_mrcl.time_offset import (
    UnwrappedOdometry,
    align_clocks,
    estimate_time_offsets,
    footprint_rates,
    footprints_in_odom,
    shift_camera_stamps,
)

TOLERANCE_S = 0.005


def _read(path: Path) -> Observations:
    with LogReader(path) as reader:
        return collect(reader, parse_scenario(reader.scenario_text(), str(path)))


def _log(directory: Path, offset_s: float, protocol: str = "moving") -> Observations:
    sc = load_scenario(PAPER_SCENARIO)
    sim = dataclasses.replace(sc.simulation, camera_time_offset_s=offset_s)
    path = directory / f"{protocol}_{offset_s:g}.mcap"
    simulate(dataclasses.replace(sc, simulation=sim), path, protocol=protocol, seed=3,
             duration_s=60.0, detections_only=True)
    return _read(path)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[float, Observations]:
    """60 s of the paper's two robots moving near their LEDs, camera offset 0 and 100 ms."""
    directory = tmp_path_factory.mktemp("offset")
    return {offset: _log(directory, offset) for offset in (0.0, 0.1)}


def test_footprint_rate_is_the_derivative_of_the_footprint() -> None:
    # A smooth track sampled at 100 Hz; its yaw crosses +-pi (unwrapping matters).
    def track(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pose = np.c_[0.3 * np.sin(0.5 * t), 0.2 * t + 0.1 * np.cos(0.7 * t),
                     0.3 * t + 0.05 * t ** 2 - 3.0]
        rate = np.c_[0.15 * np.cos(0.5 * t), 0.2 - 0.07 * np.sin(0.7 * t), 0.3 + 0.1 * t]
        return pose, rate

    t_s = np.arange(0.0, 10.0, 0.01)
    poses, _ = track(t_s)
    poses[:, 2] = np.angle(np.exp(1j * poses[:, 2]))
    stamps = 10**12 + np.round(t_s * 1e9).astype(np.int64)
    odometry = UnwrappedOdometry.of(OdometryTrack("r", stamps, poses))
    # Camera stamps 50 ms late (offset 0.05 s): odometry queried 5 ms into a sample interval,
    # +-1 ms stays in it (the interpolation is linear there; the rotated offset is not, by
    # (yaw rate * 1 ms)^2).
    query = stamps[100:900:7] + 5_000_000
    camera = query + 50_000_000
    base = np.random.default_rng(0).uniform(-0.8, 0.8, (len(query), 2))
    offset_s, h = 0.05, 1e-3
    analytic = footprint_rates(odometry, camera, base, offset_s)
    numeric = (footprints_in_odom(odometry, camera, base, offset_s + h)
               - footprints_in_odom(odometry, camera, base, offset_s - h)) / (2 * h)
    assert np.allclose(analytic, numeric, rtol=1e-5, atol=1e-6)
    # It is minus the velocity of the body point at the footprint (the sign convention).
    pose, rate = track((query - stamps[0]) * 1e-9)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    vx = rate[:, 0] - rate[:, 2] * (s * base[:, 0] + c * base[:, 1])
    vy = rate[:, 1] + rate[:, 2] * (c * base[:, 0] - s * base[:, 1])
    assert np.allclose(analytic, -np.c_[vx, vy], atol=1e-4)


@pytest.mark.parametrize("offset_s", [0.0, 0.1])
def test_simulated_offset_is_recovered(logs: dict[float, Observations], offset_s: float) -> None:
    estimates = estimate_time_offsets(logs[offset_s])
    for name, e in estimates.items():
        assert e.observable, (name, e)
        assert abs(e.offset_s - offset_s) < TOLERANCE_S, (name, e)
        assert e.sigma_s < TOLERANCE_S / 3, (name, e)
        assert e.applied == (abs(e.offset_s) >= 0.002 and abs(e.offset_s) >= 3 * e.sigma_s)


def test_graph_reports_and_removes_the_offset(logs: dict[float, Observations]) -> None:
    reference = smooth_graph(_setting(logs[0.0], False), covariances=False)
    est = smooth_graph(logs[0.1], covariances=False)
    report = json.loads(json.dumps(est.info["time_offsets"]))
    assert set(report) == {"robot1", "robot2"}
    for name, row in report.items():
        assert row["observable"] and row["applied"]
        assert abs(row["offset_s"] - 0.1) < TOLERANCE_S
        mean = pose_errors(est.robots[name].trajectory, logs[0.1].ground_truth[name])
        ref = pose_errors(reference.robots[name].trajectory, logs[0.0].ground_truth[name])
        assert mean.horizontal_m.mean() <= 1.2 * ref.horizontal_m.mean(), name
    off = smooth_graph(_setting(logs[0.1], False), covariances=False)
    assert off.info["time_offsets"] == {}


def _setting(obs: Observations, on: bool) -> Observations:
    solver = dataclasses.replace(obs.scenario.solver, estimate_time_offset=on)
    return dataclasses.replace(obs, scenario=dataclasses.replace(obs.scenario, solver=solver))


def test_a_robot_that_does_not_move_is_unobservable() -> None:
    # robot1 wanders near its LED, robot2 stays parked under its LED, 100 ms late both.
    sc = gs.scenario(2)
    moving = gs.moving_paths(2, 40.0, seed=5)[0]
    t_s = moving[0]
    parked = (t_s, np.repeat(gs.robot_starts(2)[1:2], len(t_s), axis=0))
    obs = shift_camera_stamps(gs.simulate(sc, [moving, parked], seed=5),
                              {"robot1": -0.1, "robot2": -0.1})
    assert len(obs.robots["robot2"].leds) > 300
    shifted, estimates = align_clocks(obs)
    assert estimates["robot1"].observable and estimates["robot1"].applied
    still = estimates["robot2"]
    assert not still.observable and not still.applied and math.isnan(still.offset_s)
    assert still.as_dict()["offset_s"] is None
    assert np.array_equal(shifted.robots["robot2"].leds.stamps_ns,
                          obs.robots["robot2"].leds.stamps_ns)


def test_the_static_protocol_has_no_offset_information(tmp_path: Path) -> None:
    # Images only while the robots stand still: a clock offset neither shows nor matters.
    estimates = estimate_time_offsets(_log(tmp_path, 0.1, protocol="static"))
    assert all(not e.observable and e.sightings >= 20 for e in estimates.values())


def test_a_robot_without_leds_is_unobservable() -> None:
    obs = gs.simulate(gs.scenario(1), gs.moving_paths(1, 10.0, seed=2), seed=2)
    ro = obs.robots["robot1"]
    empty = dataclasses.replace(obs, robots={"robot1": dataclasses.replace(ro, leds=[])})
    e = estimate_time_offsets(empty)["robot1"]
    assert not e.observable and e.sightings == 0 and e.as_dict()["sigma_s"] is None


def test_inputs_are_not_modified_and_stamps_move_by_the_offset() -> None:
    # In-memory observations (LED lists, not tables), robot2's camera stamps made 100 ms late.
    sc = gs.scenario(2)
    plain = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=4), seed=4)
    late = shift_camera_stamps(plain, {"robot2": -0.1})
    before = {name: ([o.stamp_ns for o in ro.leds], ro.frame_stamps_ns.copy())
              for name, ro in late.robots.items()}
    shifted, estimates = align_clocks(late)
    assert abs(estimates["robot2"].offset_s - 0.1) < TOLERANCE_S
    assert abs(estimates["robot1"].offset_s) < TOLERANCE_S
    for name, ro in late.robots.items():
        leds, frames = before[name]
        assert [o.stamp_ns for o in ro.leds] == leds
        assert np.array_equal(ro.frame_stamps_ns, frames)
    moved_ns = round(estimates["robot2"].offset_s * 1e9)
    out = shifted.robots["robot2"]
    assert isinstance(out.leds, LedTable)
    assert np.array_equal(out.leds.stamps_ns, np.array(before["robot2"][0]) - moved_ns)
    assert np.array_equal(out.frame_stamps_ns, before["robot2"][1] - moved_ns)
    assert out.odometry is late.robots["robot2"].odometry
    assert shifted.ground_truth is late.ground_truth
    # Shifting back restores robot2's original stamps to within the estimate's error.
    error_ns = np.array(before["robot2"][0]) - moved_ns - \
        np.array([o.stamp_ns for o in plain.robots["robot2"].leds])
    assert np.all(np.abs(error_ns) < TOLERANCE_S * 1e9)


def test_the_setting_is_parsed_and_defaults_to_on() -> None:
    text = PAPER_SCENARIO.read_text(encoding="utf-8")
    assert load_scenario(PAPER_SCENARIO).solver.estimate_time_offset is True
    sc = parse_scenario(text + "\n[solver]\nestimate_time_offset = false\n")
    assert sc.solver.estimate_time_offset is False and not sc.warnings
