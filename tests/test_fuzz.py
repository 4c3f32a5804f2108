"""Fuzzing: mutated logs and scenarios end in a result or one of our errors, never a crash.

The number of cases is set by ``VO_MRCL_FUZZ_CASES`` (default 1,000 per target for the byte-level
log and scenario targets, 2,000 in all); a long run: ``VO_MRCL_FUZZ_CASES=50000 pytest
tests/test_fuzz.py``. The third target mutates the values of LED observations and drops
odometry of a simulated log, then runs every estimator (graph, closed form, online); it is
slower, so it has its own count, ``VO_MRCL_FUZZ_ESTIMATOR_CASES`` (default CASES / 50).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shared import PAPER_SCENARIO, write_log

from vo_mrcl.errors import VoMrclError
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.observations import collect
from vo_mrcl.records import GroundTruth, LedObservation, Odometry
from vo_mrcl.scenario import parse_scenario

CASES = int(os.environ.get("VO_MRCL_FUZZ_CASES", "1000"))
SCENARIO = PAPER_SCENARIO.read_text()
FUZZ = settings(max_examples=CASES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _valid_log() -> bytes:
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"vo_mrcl_fuzz_{os.getpid()}.mcap"
    with LogWriter(path, scenario_text=SCENARIO, overwrite=True, chunk_size=2000) as log:
        for i in range(40):
            t = 10**9 + i * 50_000_000
            for robot in ("robot1", "robot2"):
                log.write(Odometry(robot, t, 0.01 * i, 0.0, 0.001 * i, 0.2, 0.02))
                log.write(GroundTruth(robot, t, (0.3 + 0.01 * i, 1.6, 0.0), (0, 0, 0, 1.0)))
                if i % 2 == 0:
                    led = 3 if robot == "robot1" else 2
                    log.write(LedObservation(robot, t, led, (0.0, 1.75, 2.7), (0.1, 0.2, 2.5),
                                             1000.0 + i, 700.0, 90.0))
    data = path.read_bytes()
    path.unlink()
    return data


VALID_LOG = _valid_log()


def _consume(path: Path) -> None:
    """What every command does first: open, list topics, read the scenario, collect."""
    with LogReader(path) as log:
        log.topics()
        text = log.scenario_text()
        scenario = parse_scenario(text if text is not None else SCENARIO, source="fuzz")
        collect(log, scenario)


mutation = st.lists(
    st.tuples(st.integers(0, len(VALID_LOG) - 1), st.integers(0, 255)), min_size=1, max_size=8)


@FUZZ
@given(edits=mutation, cut=st.one_of(st.none(), st.integers(0, len(VALID_LOG))))
def test_mutated_logs_end_in_a_result_or_our_error(tmp_path_factory, edits, cut) -> None:
    data = bytearray(VALID_LOG)
    for pos, value in edits:
        data[pos] = value
    if cut is not None:
        data = data[:cut]
    path = tmp_path_factory.getbasetemp() / "fuzz.mcap"
    path.write_bytes(bytes(data))
    try:
        _consume(path)
    except VoMrclError as err:
        assert "\n" not in str(err)


LINES = SCENARIO.splitlines()


@FUZZ
@given(
    drop=st.sets(st.integers(0, len(LINES) - 1), max_size=4),
    replace=st.lists(st.tuples(st.integers(0, len(LINES) - 1),
                               st.sampled_from(["", "x = 1", "[camera]", "id = -1", "id = 1",
                                                "radius = -0.1", 'name = "robot1"', "fx = nan",
                                                "translation = [1, 2]", "quaternion = [0, 0, 0, 0]",
                                                "sigma = [0.1, 0.1, -1]", "[[robots]]",
                                                "reference = \"robot2\"", "width = 1.5"])),
                     max_size=4),
    noise=st.text(max_size=20),
)
def test_mutated_scenarios_end_in_a_scenario_or_our_error(drop, replace, noise) -> None:
    lines = list(LINES)
    for i, text in replace:
        lines[i] = text
    text = "\n".join(line for i, line in enumerate(lines) if i not in drop) + "\n" + noise
    try:
        scenario = parse_scenario(text, source="fuzz.toml")
    except VoMrclError as err:
        assert "\n" not in str(err) and str(err).startswith("fuzz.toml: ")
        return
    assert scenario.robots and scenario.leds
    for robot in scenario.robots:
        q = np.asarray(robot.camera.quat_base_camera_xyzw)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-9


# --- estimators on mutated values ---------------------------------------------------------------

ESTIMATOR_CASES = int(os.environ.get("VO_MRCL_FUZZ_ESTIMATOR_CASES", str(max(20, CASES // 50))))
SCENARIO_OBJ = parse_scenario(SCENARIO, source="fuzz")
FUZZ_ESTIMATORS = settings(max_examples=ESTIMATOR_CASES, deadline=None, derandomize=True,
                           suppress_health_check=[HealthCheck.too_slow,
                                                  HealthCheck.data_too_large])


def _base_records() -> list:
    """A 4 s simulated detection-only log of the paper's scenario, as records."""
    from vo_mrcl.simulate import simulate

    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"vo_mrcl_fuzz_base_{os.getpid()}.mcap"
    simulate(SCENARIO_OBJ, path, protocol="moving", seed=5, detections_only=True,
             duration_s=4.0, overwrite=True)
    with LogReader(path) as log:
        records = list(log.records(kinds={Odometry, LedObservation}))
    path.unlink()
    return records


BASE_RECORDS = _base_records()
LED_INDEX = [i for i, r in enumerate(BASE_RECORDS) if isinstance(r, LedObservation)]
weird = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                  st.sampled_from([0.0, -1.0, 1e12, -1e12, 1e-300, 5e-324]))
led_edit = st.tuples(
    st.integers(0, len(LED_INDEX) - 1),
    st.sampled_from(["u", "v", "radius_px", "led_id", "position_camera_m", "pixel_covariance",
                     "position_covariance", "stamp_ns", "drop"]),
    weird, st.integers(-3, 5))


def _mutate_led(obs: LedObservation, field_name: str, x: float, k: int) -> LedObservation | None:
    import dataclasses

    if field_name == "drop":
        return None
    if field_name == "led_id":
        return dataclasses.replace(obs, led_id=max(0, k))
    if field_name == "stamp_ns":  # late, early or duplicated frames (by up to 0.5 s)
        return dataclasses.replace(obs, stamp_ns=max(0, obs.stamp_ns + k * 100_000_000))
    if field_name in ("u", "v", "radius_px"):
        return dataclasses.replace(obs, **{field_name: x})
    size = {"position_camera_m": 3, "pixel_covariance": 4, "position_covariance": 9}[field_name]
    values = list(getattr(obs, field_name))
    values[k % size] = x
    return dataclasses.replace(obs, **{field_name: tuple(values)})


@FUZZ_ESTIMATORS
@given(edits=st.lists(led_edit, min_size=1, max_size=12),
       odom_gap=st.one_of(st.none(), st.tuples(st.integers(0, 80), st.integers(1, 80))))
def test_estimators_on_mutated_observations_end_in_a_status_or_our_error(
        tmp_path_factory, edits, odom_gap) -> None:
    from vo_mrcl.batch import smooth_graph
    from vo_mrcl.closed_form import solve_closed_form
    from vo_mrcl.streaming import run_online

    records: list = list(BASE_RECORDS)
    for index, field_name, x, k in edits:
        i = LED_INDEX[index]
        if records[i] is not None:
            records[i] = _mutate_led(records[i], field_name, x, k)
    if odom_gap is not None:  # a hole in one robot's odometry
        start, length = odom_gap
        odometry = [i for i, r in enumerate(records) if isinstance(r, Odometry)
                    and r.robot == "robot2"]
        for i in odometry[start : start + length]:
            records[i] = None
    path = tmp_path_factory.getbasetemp() / "fuzz_estimators.mcap"
    write_log(path, records, overwrite=True)
    try:
        with LogReader(path) as log:
            observations = collect(log, SCENARIO_OBJ)
        results = [smooth_graph(observations, covariances=False),
                   solve_closed_form(observations),
                   run_online(observations, fixed_lag_s=1.0, covariances=False).smoothed]
    except VoMrclError as err:
        assert "\n" not in str(err)
        return
    for est in results:
        for name, result in est.robots.items():
            assert result.status in ("ok", "degraded", "unlocalized"), (est.method, name)
            if result.status != "unlocalized":
                assert np.all(np.isfinite(result.trajectory.poses)), (est.method, name)
                # degraded says where and why
                assert (result.status == "degraded") == bool(result.reason), (est.method, name)
                assert (result.status == "degraded") == bool(len(result.degraded_intervals_ns))
            else:
                assert result.reason and len(result.trajectory) == 0, (est.method, name)
