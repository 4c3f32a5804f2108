"""The command line: exit codes, one-line errors, and the jobs end to end on small logs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from shared import PAPER_SCENARIO
from typer.testing import CliRunner

from vo_mrcl.cli import app
from vo_mrcl.estimates import read_tum
from vo_mrcl.logio import LogReader

runner = CliRunner()


def _invoke(*args: str):
    return runner.invoke(app, ["--quiet", *args])


@pytest.fixture(scope="module")
def moving_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "moving.mcap"
    result = _invoke("simulate", str(PAPER_SCENARIO), "--out", str(path),
                     "--protocol", "moving", "--duration", "20", "--detections-only",
                     "--seed", "3")
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output
    return path


def test_every_command_has_help_with_an_example() -> None:
    for command in ("simulate", "info", "detect", "smooth", "online", "report", "demo"):
        result = runner.invoke(app, [command, "--help"])
        assert result.exit_code == 0
        assert "Example:" in result.output and "vo-mrcl " + command in result.output
    for command in ("bag", "mrclam"):
        result = runner.invoke(app, ["convert", command, "--help"])
        assert result.exit_code == 0
        assert "Example:" in result.output and "vo-mrcl convert " + command in result.output


def test_user_errors_exit_2_with_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "nope.mcap"
    result = _invoke("info", str(missing))
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and str(missing) in lines[0] and "Traceback" not in result.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nwidth = 'x'\n")
    result = _invoke("simulate", str(bad), "--out", str(tmp_path / "x.mcap"))
    assert result.exit_code == 2 and "camera.width" in result.output
    assert not (tmp_path / "x.mcap").exists()


def test_messages_keep_their_brackets(tmp_path: Path) -> None:
    # Rich would read "[camera]" as markup and drop it from the one line the user gets.
    bad = tmp_path / "bad.toml"
    bad.write_text('[[leds]]\nid = 1\n')
    result = _invoke("simulate", str(bad), "--out", str(tmp_path / "x.mcap"))
    assert result.exit_code == 2 and "add a [camera] table" in result.output


def test_usage_error_exits_2() -> None:
    assert runner.invoke(app, ["smooth"]).exit_code == 2


def test_console_script_runs_as_a_process(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "vo_mrcl.cli", "info", str(tmp_path)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert "is a directory" in proc.stderr and "Traceback" not in proc.stderr


def test_info_lists_topics(moving_log: Path) -> None:
    result = _invoke("info", str(moving_log))
    assert result.exit_code == 0
    assert "/robot1/odom" in result.output and "embedded scenario: yes" in result.output


def test_smooth_closed_form_writes_tum_and_report(moving_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = _invoke("smooth", str(moving_log), "--out", str(out), "--method", "closed-form",
                     "--no-figures")
    assert result.exit_code == 0, result.output
    assert "closed-form" in result.output and "mean cm" in result.output
    traj = read_tum(out / "robot1.tum")
    assert len(traj) > 50
    again = _invoke("smooth", str(moving_log), "--out", str(out), "--method", "closed-form")
    assert again.exit_code == 2 and "already exists" in again.output
    report = _invoke("report", str(out), "--json")
    assert report.exit_code == 0
    data = json.loads(report.output)
    assert [m["method"] for m in data["methods"]] == ["closed-form"]
    robot1 = data["methods"][0]["robots"]["robot1"]
    assert robot1["status"] == "ok" and robot1["stats"]["n"] == robot1["estimates"]
    # The JSON and the TUM file describe the same estimate.
    assert robot1["estimates"] == len(traj)


def test_output_into_the_input_is_refused(moving_log: Path) -> None:
    result = _invoke("smooth", str(moving_log), "--out", str(moving_log))
    assert result.exit_code == 2
    with LogReader(moving_log) as log:  # the input is intact
        assert any(t.topic == "/robot1/odom" for t in log.topics())
