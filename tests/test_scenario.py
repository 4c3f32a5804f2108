"""Scenario loading: the paper's setup, rules of the contract, and one-line errors."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from shared import GRAPHS, PAPER_SCENARIO

from vo_mrcl.errors import ScenarioError
from vo_mrcl.scenario import (
    Scenario,
    load_scenario,
    odom_frames_in_root,
    parse_scenario,
    scenario_toml,
)
from vo_mrcl.settings import BOUNDS, CHOICES, ORDERED, SECTIONS, SOLVER_KEYS, STRICT

MINIMAL = """
[camera]
width = 640
height = 480
fx = 500.0
fy = 500.0
cx = 319.5
cy = 239.5
distortion = [0.0, 0.0, 0.0, 0.0]
row_time = 1.0e-5
exposure = 2.0e-5
[camera.extrinsic]
translation = [0.0, 0.0, 0.2]
quaternion = [0.0, 0.0, 0.0, 1.0]

[[leds]]
id = 1
position = [1.0, 2.0, 2.7]
radius = 0.09
frequency = 1000.0

[[robots]]
name = "a"

[[robots]]
name = "b"
[robots.initial_relative_pose]
reference = "a"
translation = [1.0, 0.0, 0.0]
quaternion = [0.0, 0.0, 0.7071068, 0.7071068]
sigma = [0.01, 0.01, 0.02]
"""


def test_paper_scenario_matches_table_one() -> None:
    s = load_scenario(PAPER_SCENARIO)
    assert s.names == ["robot1", "robot2"]
    assert s.leds[1].position_world_m == (5.0, 0.8, 2.7)
    assert s.leds[2].position_world_m == (3.0, 0.8, 2.7)
    assert s.leds[3].position_world_m == (0.0, 1.75, 2.7)
    assert all(led.radius_m == pytest.approx(0.09) for led in s.leds.values())
    rel = s.robots[1].initial_relative_pose
    assert rel is not None and rel.reference == "robot1"
    np.testing.assert_allclose(rel.T_ref_odom, [3.0, -0.9, 0.0])
    cam = s.robots[0].camera
    assert (cam.width, cam.height, cam.exposure_s) == (2048, 1536, 2.0e-5)
    # The extrinsic makes the optical axis point up and the image's down direction forward.
    R = cam.T_base_camera[:3, :3]
    np.testing.assert_allclose(R[:, 2], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-6)
    assert s.warnings == ()


def test_every_shipped_scenario_loads() -> None:
    files = sorted(GRAPHS.glob("*.toml"))
    assert len(files) >= 2
    for path in files:
        s = load_scenario(path)
        assert s.robots and s.leds


def test_projection_of_a_point_on_the_axis_is_the_principal_point() -> None:
    cam = parse_scenario(MINIMAL).robots[0].camera
    np.testing.assert_allclose(cam.project(np.array([0.0, 0.0, 2.0])), [319.5, 239.5])
    # 0.1 m right and 0.05 m down at 2 m: 500 * 0.05 = 25 px and 12.5 px.
    np.testing.assert_allclose(cam.project(np.array([0.1, 0.05, 2.0])), [344.5, 252.0])
    np.testing.assert_allclose(cam.normalized(np.array([344.5, 252.0])), [0.05, 0.025])


def test_relative_pose_chain_composes() -> None:
    text = MINIMAL + """
[[robots]]
name = "c"
[robots.initial_relative_pose]
reference = "b"
translation = [2.0, 0.0, 0.0]
quaternion = [0.0, 0.0, 0.0, 1.0]
sigma = [0.01, 0.01, 0.02]
"""
    frames = odom_frames_in_root(parse_scenario(text))
    root, T, sigma = frames["c"]
    assert root == "a"
    # b is at (1, 0) turned +90 deg; c is 2 m along b's x axis: (1, 2), yaw 90 deg.
    np.testing.assert_allclose(T, [1.0, 2.0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(sigma, np.sqrt(2) * np.array([0.01, 0.01, 0.02]))
    assert frames["a"][0] == "a"


def test_per_robot_camera_merges_key_by_key() -> None:
    text = MINIMAL.replace('name = "a"', 'name = "a"\n[robots.camera]\nfx = 600.0\n')
    s = parse_scenario(text)
    assert s.robot("a").camera.fx == 600.0
    assert s.robot("a").camera.fy == 500.0
    assert s.robot("b").camera.fx == 500.0


def test_optional_sections_have_defaults_and_accept_overrides() -> None:
    s = parse_scenario(MINIMAL + "\n[noise]\npixel_sigma = 2\n")
    assert s.noise.pixel_sigma == 2.0
    assert s.graph.robust_kernel == "huber"


def test_unknown_keys_warn_with_their_names() -> None:
    s = parse_scenario(MINIMAL + "\n[simulation]\nduraton_s = 2\n", source="x.toml")
    assert len(s.warnings) == 1
    assert "duraton_s" in s.warnings[0] and "x.toml" in s.warnings[0]
    assert s.warnings[0].endswith("(duraton_s: did you mean duration_s?)")


def _error(text: str) -> str:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, source="bad.toml")
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("bad.toml: ")
    return message


@pytest.mark.parametrize(
    "key",
    ["width", "height", "fx", "fy", "cx", "cy", "distortion", "row_time", "exposure"],
)
def test_missing_camera_key_names_it(key: str) -> None:
    text = re.sub(rf"^{key} = .*$", "", MINIMAL, count=1, flags=re.M)
    assert f"camera.{key}: missing required key" in _error(text)


@pytest.mark.parametrize("key", ["id", "position", "radius", "frequency"])
def test_missing_led_key_names_it(key: str) -> None:
    text = re.sub(rf"^{key} = .*$", "", MINIMAL, count=1, flags=re.M)
    assert f"leds[0].{key}: missing required key" in _error(text)


def test_wrong_type_names_key_and_value() -> None:
    message = _error(MINIMAL.replace("fx = 500.0", 'fx = "fast"'))
    assert "camera.fx: must be a number, got 'fast'" in message


def test_unknown_reference_robot() -> None:
    message = _error(MINIMAL.replace('reference = "a"', 'reference = "zz"'))
    assert "robots[1].initial_relative_pose.reference: unknown reference robot 'zz'" in message


def test_duplicate_led_id() -> None:
    led = MINIMAL[MINIMAL.index("[[leds]]") : MINIMAL.index("[[robots]]")]
    message = _error(MINIMAL.replace(led, led + led))
    assert "leds[1].id: duplicate LED id 1" in message


def test_duplicate_robot_name() -> None:
    assert "duplicate robot name 'a'" in _error(MINIMAL.replace('name = "b"', 'name = "a"'))


def test_cycle_is_an_error() -> None:
    text = MINIMAL.replace('name = "a"', """name = "a"
[robots.initial_relative_pose]
reference = "b"
translation = [1.0, 0.0, 0.0]
quaternion = [0.0, 0.0, 0.0, 1.0]
sigma = [0.01, 0.01, 0.02]""")
    assert "cycle" in _error(text)


def test_non_unit_quaternion_and_negative_sigma() -> None:
    assert "quaternion norm" in _error(MINIMAL.replace("[0.0, 0.0, 0.0, 1.0]", "[0, 0, 0, 2]"))
    assert "sigma[1]: must be > 0" in _error(MINIMAL.replace(
        "sigma = [0.01, 0.01, 0.02]", "sigma = [0.01, -0.01, 0.02]"))


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    assert "not valid TOML" in _error("[camera\nwidth=1")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match="is a directory"):
        load_scenario(tmp_path)


def test_boolean_settings_are_checked() -> None:
    s = parse_scenario(MINIMAL + "\n[simulation]\nrelative_pose_perturbation = false\n")
    assert s.simulation.relative_pose_perturbation is False
    assert "must be true or false" in _error(
        MINIMAL + "\n[simulation]\nrelative_pose_perturbation = 0\n")


def _drop_line(text: str, line: str, occurrence: int = 0) -> str:
    """``text`` without the ``occurrence``-th line starting with ``line``."""
    lines = text.splitlines()
    hits = [i for i, s in enumerate(lines) if s.startswith(line)]
    del lines[hits[occurrence]]
    return "\n".join(lines) + "\n"


def _drop_section(text: str, header: str) -> str:
    """``text`` without the first table ``header`` and its keys (up to the next header)."""
    lines = text.splitlines()
    start = lines.index(header)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("[")),
               len(lines))
    return "\n".join(lines[:start] + lines[end:]) + "\n"


@pytest.mark.parametrize(("line", "occurrence", "key"), [
    ('name = "a"', 0, "robots[0].name"),
    ('name = "b"', 0, "robots[1].name"),
    ("translation =", 0, "camera.extrinsic.translation"),
    ("quaternion =", 0, "camera.extrinsic.quaternion"),
    ("reference =", 0, "robots[1].initial_relative_pose.reference"),
    ("translation =", 1, "robots[1].initial_relative_pose.translation"),
    ("quaternion =", 1, "robots[1].initial_relative_pose.quaternion"),
    ("sigma =", 0, "robots[1].initial_relative_pose.sigma"),
])
def test_every_required_key_missing_in_turn_is_named(line: str, occurrence: int,
                                                     key: str) -> None:
    message = _error(_drop_line(MINIMAL, line, occurrence))
    assert f"{key}: missing required key" in message
    assert "add `" in message  # says what to do


@pytest.mark.parametrize(("header", "expected"), [
    ("[camera]", "camera: missing table; add a [camera] table"),
    ("[camera.extrinsic]", "camera.extrinsic: missing table"),
    ("[[leds]]", "leds: missing or empty; add at least one [[leds]] table"),
])
def test_missing_section_is_named(header: str, expected: str) -> None:
    text = _drop_section(MINIMAL, header)
    if header == "[camera]":  # the extrinsic sub-table alone would still define [camera]
        text = _drop_section(text, "[camera.extrinsic]")
    assert expected in _error(text)


def test_missing_robots_is_named() -> None:
    text = MINIMAL[: MINIMAL.index("[[robots]]")]
    assert "robots: missing or empty; add at least one [[robots]] table" in _error(text)


@pytest.mark.parametrize(("old", "new", "expected"), [
    ("id = 1", 'id = "one"', "leds[0].id: must be an integer, got 'one'"),
    ("width = 640", "width = 640.5", "camera.width: must be an integer, got 640.5"),
    ('name = "a"', "name = 7", "robots[0].name: must be a string, got 7"),
    ("radius = 0.09", "radius = true", "leds[0].radius: must be a number, got True"),
    ("position = [1.0, 2.0, 2.7]", "position = [1.0, 2.0]",
     "leds[0].position: must be a list of 3 numbers"),
    ("sigma = [0.01, 0.01, 0.02]", 'sigma = [0.01, "x", 0.02]',
     "robots[1].initial_relative_pose.sigma[1]: must be a number"),
    ("[camera.extrinsic]", "extrinsic = 3\n[x]", "camera.extrinsic: must be a table"),
])
def test_wrong_types_name_the_key(old: str, new: str, expected: str) -> None:
    assert old in MINIMAL
    assert expected in _error(MINIMAL.replace(old, new, 1))


@pytest.mark.parametrize(("section", "where"), [
    ("\n[simulation]\nduraton_s = 5\n", "[simulation]"),
    ("\n[solver]\ngate_sigmaa = 3\n", "[solver]"),
])
def test_unknown_keys_in_lenient_sections_warn_by_name(section: str, where: str) -> None:
    s = parse_scenario(MINIMAL + section, source="x.toml")
    key = section.split("\n")[2].split(" = ")[0]
    assert f"x.toml: {where}: unknown key(s) {key} ignored" in s.warnings[0]
    assert len(s.warnings) == (2 if where == "[solver]" else 1)  # [solver]: + deprecation


def test_unknown_keys_elsewhere_warn_by_name() -> None:
    text = MINIMAL.replace('name = "a"', 'name = "a"\ncolour = "red"')
    text = text.replace("quaternion = [0.0, 0.0, 0.0, 1.0]",
                        "quaternion = [0.0, 0.0, 0.0, 1.0]\nframe = 1", 1)
    s = parse_scenario("title = 'x'\n" + text, source="x.toml")
    assert "x.toml: top level: unknown key(s) title ignored; check their spelling" in s.warnings
    assert any("[robots[0]]: unknown key(s) colour" in w for w in s.warnings)
    assert any("[camera.extrinsic]: unknown key(s) frame" in w for w in s.warnings)


# --- allowed values of the settings ----------------------------------------------------------


def _setting(section: str, key: str, value: str) -> str:
    return MINIMAL + f"\n[{section}]\n{key} = {value}\n"


def test_misspelt_kernel_is_an_error_naming_file_key_and_choices() -> None:
    message = _error(_setting("graph", "robust_kernel", '"cauchyy"'))
    assert message == ("bad.toml: graph.robust_kernel: unknown value 'cauchyy'; use one of "
                       "huber, cauchy, none")
    # In a flat [solver] table the message names the key as it is written there.
    message = _error(_setting("solver", "robust_kernel", '"cauchyy"'))
    assert message == ("bad.toml: solver.robust_kernel: unknown value 'cauchyy'; use one of "
                       "huber, cauchy, none")


def test_kernel_is_read_without_case_as_the_graph_does() -> None:
    assert parse_scenario(_setting("graph", "robust_kernel", '"Cauchy"')).graph.robust_kernel \
        == "Cauchy"


@pytest.mark.parametrize(("section", "key", "good", "bad"), [
    ("graph", "robust_kernel", ["huber", "cauchy", "none"], "tukey"),
    ("closed_form", "timing", ["image", "pixel"], "row"),
    ("closed_form", "depth", ["radius", "height"], "stereo"),
    ("simulation", "protocol", ["static", "moving"], "Static"),
    ("simulation", "heading_source", ["wheels", "gyro"], "compass"),
    ("simulation", "moving_region", ["led", "arena"], "room"),
])
def test_every_string_choice_is_checked(section: str, key: str, good: list[str],
                                        bad: str) -> None:
    for value in good:
        settings = getattr(parse_scenario(_setting(section, key, f'"{value}"')), section)
        assert getattr(settings, key) == value
    message = _error(_setting(section, key, f'"{bad}"'))
    assert message.startswith(f"bad.toml: {section}.{key}: unknown value {bad!r}; use one of ")
    assert message.endswith(", ".join(good))


def test_every_string_setting_has_its_choices() -> None:
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            if isinstance(getattr(cls(), f.name), str):
                assert f"{section}.{f.name}" in CHOICES, f.name
    fields = {f"{section}.{f.name}" for section, cls in SECTIONS.items()
              for f in dataclasses.fields(cls)}
    assert set(CHOICES) <= fields and set(BOUNDS) <= fields and set(ORDERED) <= fields


@pytest.mark.parametrize(("section", "key", "value", "needs"), [
    ("noise", "pixel_sigma", "0.0", "> 0"),
    ("noise", "odom_sigma_xy_floor", "-1e-4", "> 0"),
    ("noise", "odom_sigma_yaw_per_sqrt_m", "-0.01", ">= 0"),
    ("graph", "robust_k", "0", "> 0"),
    ("graph", "gate_probability", "1.0", "in (0, 1)"),
    ("graph", "gate_probability", "0", "in (0, 1)"),
    ("graph", "node_rate_hz", "-10.0", "> 0"),
    ("online", "fixed_lag_s", "-3", ">= 0"),
    ("graph", "lm_max_iterations", "0", ">= 1"),
    ("graph", "calibration_rounds", "-1", ">= 0"),
    ("closed_form", "pairing_tolerance_s", "-0.1", ">= 0"),
    ("frontend", "lit_level", "0.5", "in (0.5, 1)"),
    ("frontend", "row_time_min_leds", "0", ">= 1"),
    ("solver", "gate_probability", "1.0", "in (0, 1)"),
    ("simulation", "camera_rate_hz", "0", "> 0"),
    ("simulation", "dropout_fraction", "1.0", "in [0, 1)"),
    ("simulation", "png_compression", "10", "in [0, 9]"),
    ("simulation", "supersampling", "0", ">= 1"),
    ("simulation", "wheel_radius_error_left", "-1.0", "> -1"),
    ("simulation", "read_noise_dn", "-0.1", ">= 0"),
])
def test_out_of_range_numbers_name_key_and_range(section: str, key: str, value: str,
                                                 needs: str) -> None:
    message = _error(_setting(section, key, value))
    got = float(value)
    assert message.startswith(f"bad.toml: {section}.{key}: must be {needs}, got ")
    assert float(message.split(", got ")[1].split(";")[0]) == got
    assert message.endswith(f"give a value {needs}")


@pytest.mark.parametrize(("section", "key", "value"), [
    ("noise", "pixel_sigma_floor", "0.0"),
    ("online", "fixed_lag_s", "0.0"),
    ("graph", "calibration_rounds", "0"),
    ("graph", "gate_probability", "0.5"),
    ("frontend", "min_fill", "1.0"),
    ("simulation", "dropout_fraction", "0.0"),
    ("simulation", "png_compression", "9"),
    ("simulation", "png_compression", "0"),
    ("simulation", "wheel_radius_error_right", "-0.5"),
])
def test_numbers_on_the_edge_of_their_range_load(section: str, key: str, value: str) -> None:
    settings = getattr(parse_scenario(_setting(section, key, value)), section)
    assert getattr(settings, key) == float(value)


def test_every_bounded_setting_refuses_a_value_outside() -> None:
    for full, bound in BOUNDS.items():
        section, key = full.split(".")
        assert bound.low is not None or bound.high is not None, full
        outside = bound.high + 1 if bound.high is not None else bound.low - 1
        is_int = isinstance(getattr(getattr(Scenario("", (), {}), section), key), int)
        value = str(int(outside)) if is_int else repr(float(outside))
        assert f"{full}: must be " in _error(_setting(section, key, value)), full


def test_ordered_lists_are_checked() -> None:
    assert "simulation.excursion_s: needs 0 <= min <= max, got [60.0, 30.0]" in _error(
        _setting("simulation", "excursion_s", "[60.0, 30.0]"))
    assert "simulation.arena_m: needs x_min < x_max and y_min < y_max" in _error(
        _setting("simulation", "arena_m", "[6.0, 0.0, -1.0, 3.0]"))
    s = parse_scenario(_setting("simulation", "excursion_s", "[20.0, 20.0]"))
    assert s.simulation.excursion_s == (20.0, 20.0)


# --- settings by stage -------------------------------------------------------------------------


def _other_value(rule: str, default: Any) -> Any:
    """A value of setting ``rule`` ("table.key") other than ``default`` that the rules allow."""
    if isinstance(default, bool):
        return not default
    if isinstance(default, str):
        return next(c for c in CHOICES[rule] if c != default)
    if isinstance(default, tuple):
        return tuple(v + 0.5 for v in default)
    bound = BOUNDS.get(rule)
    step = 1 if isinstance(default, int) else 0.01
    return next(v for v in (default + step, default - step, default / 2)
                if v != default and (bound is None or bound.holds(v)))


def _changed(table: str) -> dict[str, Any]:
    """Every key of settings table ``table`` with a value other than its default."""
    defaults = SECTIONS[table]()
    return {f.name: _other_value(f"{table}.{f.name}", getattr(defaults, f.name))
            for f in dataclasses.fields(defaults)}


def _toml(values: dict[str, Any]) -> str:
    def show(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, tuple):
            return "[" + ", ".join(map(repr, v)) + "]"
        return f'"{v}"' if isinstance(v, str) else repr(v)

    return "".join(f"{key} = {show(v)}\n" for key, v in values.items())


@pytest.mark.parametrize("table", sorted(SECTIONS))
def test_each_stage_reads_every_key_and_writes_it_back(table: str) -> None:
    values = _changed(table)
    s = parse_scenario(MINIMAL + f"\n[{table}]\n" + _toml(values), source="x.toml")
    assert dataclasses.asdict(getattr(s, table)) == values
    assert s.warnings == ()
    back = parse_scenario(scenario_toml(s), source="back.toml")
    assert getattr(back, table) == getattr(s, table) and back.warnings == ()
    for other in set(SECTIONS) - {table}:  # the other tables keep their defaults
        assert getattr(back, other) == SECTIONS[other]()


def test_the_frontend_table_reaches_the_front_end_settings() -> None:
    from vo_mrcl.frontend import FrontEndSettings

    s = parse_scenario(MINIMAL + "\n[frontend]\nmin_radius_px = 5.0\n")
    assert isinstance(s.frontend, FrontEndSettings) and s.frontend.min_radius_px == 5.0


@pytest.mark.parametrize(("table", "key", "fix"), [
    ("graph", "robust_kk", "did you mean robust_k?"),
    ("noise", "pixel_sigm", "did you mean pixel_sigma?"),
    ("online", "fixed_lag", "did you mean fixed_lag_s?"),
    ("closed_form", "timming", "did you mean timing?"),
    ("frontend", "min_radius", "did you mean min_radius_px?"),
    ("online", "robust_k", "it is a [graph] setting: move it there"),
    ("ekf", "gate_probability", "it is a [graph] setting: move it there"),
    ("closed_form", "closed_form_depth", "write it as depth under [closed_form]"),
    ("ekf", "colour", "[ekf] takes no keys"),
    ("online", "colour",
     "[online] takes fixed_lag_s, calibration_period_s, estimate_odometry_noise"),
])
def test_an_unknown_key_in_a_stage_is_an_error_naming_it(table: str, key: str, fix: str) -> None:
    assert table in STRICT
    assert _error(_setting(table, key, "1.0")) == f"bad.toml: {table}.{key}: unknown key; {fix}"


@pytest.mark.parametrize(("table", "key", "value", "problem"), [
    ("graph", "robust_kernel", '"cauchyy"', "unknown value 'cauchyy'; use one of huber"),
    ("closed_form", "depth", '"stereo"', "unknown value 'stereo'; use one of radius, height"),
    ("online", "calibration_period_s", "-1.0", "must be >= 0, got -1.0; give a value >= 0"),
    ("noise", "pixel_sigma", "-1.0", "must be > 0, got -1.0; give a value > 0"),
    ("frontend", "min_id_confidence", "1.5", "must be in [0, 1], got 1.5; give a value in"),
    ("graph", "estimate_time_offset", "1", "must be true or false, got 1; write true or false"),
])
def test_a_bad_stage_value_is_one_line_naming_file_and_key(table: str, key: str, value: str,
                                                           problem: str) -> None:
    assert _error(_setting(table, key, value)).startswith(f"bad.toml: {table}.{key}: {problem}")


# Every key the flat [solver] table has ever had (the scenario text embedded in older logs).
OLD_SOLVER_KEYS = (
    "robust_kernel", "robust_k", "robust_k_from_data", "gate_sigma", "gate_probability",
    "node_rate_hz", "pairing_tolerance_s", "closed_form_timing", "closed_form_depth",
    "fixed_lag_s", "gate_distance_m", "calibration_rounds", "lm_max_iterations",
    "online_calibration_period_s", "estimate_time_offset", "odometry_noise_rounds",
    "installation_min_information")


def test_a_flat_solver_table_gives_the_staged_settings_and_one_warning() -> None:
    assert set(SOLVER_KEYS) == set(OLD_SOLVER_KEYS)
    staged: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for old in OLD_SOLVER_KEYS:
        table, key = SOLVER_KEYS[old]
        value = _other_value(f"{table}.{key}", getattr(SECTIONS[table](), key))
        staged.setdefault(table, {})[key] = value
        flat[old] = value
    new = parse_scenario(MINIMAL + "".join(f"\n[{table}]\n" + _toml(values)
                                           for table, values in staged.items()), "new.toml")
    old = parse_scenario(MINIMAL + "\n[solver]\n" + _toml(flat), "old.toml")
    assert new.warnings == ()
    for table in SECTIONS:
        assert getattr(old, table) == getattr(new, table), table
    assert len(old.warnings) == 1
    warning = old.warnings[0]
    assert warning.startswith("old.toml: [solver] is deprecated: write ") and "\n" not in warning
    assert "online_calibration_period_s as calibration_period_s under [online]" in warning
    assert "closed_form_timing as timing" in warning and "gate_sigma" in warning


def test_a_setting_given_in_solver_and_in_its_stage_is_an_error() -> None:
    text = MINIMAL + "\n[graph]\ngate_sigma = 4.0\n[solver]\ngate_sigma = 3.0\n"
    assert _error(text) == ("bad.toml: solver.gate_sigma: is also given as graph.gate_sigma; "
                            "keep only the [graph] one")


def test_a_log_with_a_solver_table_embedded_still_reads(tmp_path: Path) -> None:
    from shared import write_log

    from vo_mrcl.pipeline import resolve_scenario

    text = PAPER_SCENARIO.read_text(encoding="utf-8") + "\n[solver]\nfixed_lag_s = 20.0\n"
    path = write_log(tmp_path / "old.mcap", [], scenario_text=text)
    sc = resolve_scenario(path, None)
    assert sc.online.fixed_lag_s == 20.0 and len(sc.warnings) == 1


def test_shipped_scenarios_load_without_warnings() -> None:
    for path in sorted(GRAPHS.glob("*.toml")):
        assert load_scenario(path).warnings == (), path


def test_a_robots_clock_offset_reads_writes_back_and_is_checked() -> None:
    text = MINIMAL.replace('name = "b"', 'name = "b"\nclock_offset_s = -0.25')
    s = parse_scenario(text, source="x.toml")
    assert s.robot("b").clock_offset_s == -0.25 and s.robot("b").clock_offset_ns == -250_000_000
    assert s.robot("a").clock_offset_s == 0.0
    back = parse_scenario(scenario_toml(s), source="back.toml")
    assert back.robot("b").clock_offset_s == -0.25 and back.robot("a").clock_offset_s == 0.0
    with pytest.raises(ScenarioError, match=r"x.toml: robots\[1\].clock_offset_s: must be a "
                                            r"number"):
        parse_scenario(MINIMAL.replace('name = "b"', 'name = "b"\nclock_offset_s = "1s"'),
                       source="x.toml")
