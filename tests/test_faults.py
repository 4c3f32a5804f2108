"""Faults end to end (issue 7): permissions, full disks, clock resets, bad values and images,
unlocalizable robots. Each ends in a one-line error (exit 2) or a result with a status per
robot; never a traceback, a partial output or a modified input."""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import subprocess
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.writer import Writer as Ros2Writer
from shared import PAPER_SCENARIO, write_log
from typer.testing import CliRunner

from vo_mrcl import logio, pipeline
from vo_mrcl.cli import app
from vo_mrcl.errors import FrontEndError, LogError, LogWriteError, ScenarioError
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.observations import collect
from vo_mrcl.records import Image, LedObservation, Odometry, Record
from vo_mrcl.scenario import Scenario, load_scenario
from vo_mrcl.schemas import ros2_name, schema_text

PAPER_TEXT = PAPER_SCENARIO.read_text()
runner = CliRunner()


def _cli(*args: str):
    return runner.invoke(app, ["--quiet", *args])


def _one_line_error(result, *parts: str) -> str:
    """The CLI's output is exactly one 'error:' line containing ``parts``; no traceback."""
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1, result.output
    assert "Traceback" not in result.output
    for part in parts:
        assert part in errors[0], errors[0]
    return errors[0]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _leftovers(folder: Path, name: str) -> list[str]:
    """Anything named after the output ``name`` in ``folder`` (the output, partials, old)."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(name)
                  or p.name.startswith(f".{name}"))


def _rewrite(src: Path, dst: Path, change: Callable[[Record], Iterable[Record]],
             scenario_text: str = PAPER_TEXT) -> Path:
    with LogReader(src) as reader, LogWriter(dst, scenario_text=scenario_text) as writer:
        for record in reader.records():
            for out in change(record):
                writer.write(out)
    return dst


# --- no permission -----------------------------------------------------------------------------


def test_unreadable_log_is_one_line_error(paper_log: Path, tmp_path: Path, monkeypatch) -> None:
    # We run as root, for whom chmod denies nothing: make open() refuse as it would for a user.
    def denied(path, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    monkeypatch.setattr(logio, "open", denied, raising=False)
    with pytest.raises(LogError, match="permission denied; make the log readable"):
        LogReader(paper_log)
    _one_line_error(_cli("smooth", str(paper_log), "--out", str(tmp_path / "out")),
                    str(paper_log), "permission denied")
    assert not (tmp_path / "out").exists()


def test_unreadable_scenario_is_one_line_error(tmp_path: Path, monkeypatch) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(PAPER_TEXT)
    real = Path.read_text

    def read_text(self, *args, **kwargs):
        if self == scenario:
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "read_text", read_text)
    with pytest.raises(ScenarioError, match=r"s\.toml: cannot read the scenario .*Permission"):
        load_scenario(scenario)


def test_output_in_unwritable_folder_is_refused_before_reading(paper_log: Path, tmp_path: Path,
                                                               monkeypatch) -> None:
    from vo_mrcl import outputs

    locked = tmp_path / "locked"
    locked.mkdir()
    monkeypatch.setattr(outputs.os, "access",
                        lambda path, mode: Path(path).resolve() != locked.resolve())

    def must_not_read(*args, **kwargs):
        raise AssertionError("the log was read before the output folder was checked")

    monkeypatch.setattr(pipeline, "read_observations", must_not_read)
    _one_line_error(_cli("smooth", str(paper_log), "--out", str(locked / "out")),
                    str(locked), "not writable")
    assert list(locked.iterdir()) == []


def test_permission_denied_while_creating_the_folder_leaves_nothing(tmp_path: Path,
                                                                    monkeypatch) -> None:
    from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
    from vo_mrcl.outputs import write_output_dir

    traj = Trajectory("robot1", np.array([1, 2], np.int64), np.zeros((2, 3)))
    est = Estimates("graph", {"robot1": RobotResult(traj)})

    def mkdir(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", mkdir)
    with pytest.raises(LogWriteError, match=r"out: cannot write the output folder "
                                            r"\(Permission denied\)"):
        write_output_dir(tmp_path / "out", est, figures=False)
    assert _leftovers(tmp_path, "out") == []


# --- disk full ---------------------------------------------------------------------------------


class _FullDisk:
    """A binary file that takes ``room`` bytes, then fails like a full disk."""

    def __init__(self, handle, room: int) -> None:
        self._handle = handle
        self._room = room

    def write(self, data) -> int:
        if len(data) > self._room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self._room -= len(data)
        return self._handle.write(data)

    def __getattr__(self, name: str):
        return getattr(self._handle, name)


def _full_disk_open(room: int):
    import builtins

    def fake_open(path, mode="r", *args, **kwargs):
        handle = builtins.open(path, mode, *args, **kwargs)  # noqa: SIM115 - returned
        return _FullDisk(handle, room) if "w" in mode else handle

    return fake_open


def test_log_writer_on_a_full_disk_leaves_no_file(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(logio, "open", _full_disk_open(20_000), raising=False)
    path = tmp_path / "out.mcap"
    with pytest.raises(LogWriteError) as info, LogWriter(path, chunk_size=4000) as log:
        for i in range(20_000):
            log.write(Odometry("robot1", 10**9 + i * 10**7, 0.001 * i, 0.0, 0.0))
    message = str(info.value)
    assert "\n" not in message and str(path) in message and "No space left" in message
    assert _leftovers(tmp_path, "out") == []


def test_detect_on_a_full_disk_keeps_the_input_and_leaves_nothing(tmp_path: Path, monkeypatch,
                                                                  paper: Scenario) -> None:
    scenario = paper
    cam = scenario.robots[0].camera
    log = tmp_path / "images.mcap"
    with LogWriter(log, scenario_text=PAPER_TEXT) as w:
        for i in range(4):
            t = 10**9 + i * 10**8
            for robot in scenario.names:
                w.write(Odometry(robot, t, 0.0, 0.0, 0.0))
                w.write(Image.from_grey(robot, t, np.zeros((cam.height, cam.width), np.uint8)))
    before = _digest(log)
    monkeypatch.setattr(logio, "open", _full_disk_open(1000), raising=False)
    out = tmp_path / "detected.mcap"
    _one_line_error(_cli("detect", str(log), "--out", str(out)), str(out), "No space left")
    assert _leftovers(tmp_path, "detected") == []
    assert _digest(log) == before


@pytest.mark.parametrize("where", ["tum", "estimates.mcap"])
def test_smooth_on_a_full_disk_keeps_the_input_and_leaves_nothing(
        paper_log: Path, tmp_path: Path, monkeypatch, where: str) -> None:
    before = _digest(paper_log)
    if where == "tum":  # the first files written: TUM text through Path.write_text
        real = Path.write_text
        calls = []

        def write_text(self, *args, **kwargs):
            calls.append(self)
            if len(calls) == 3:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(self, *args, **kwargs)

        monkeypatch.setattr(Path, "write_text", write_text)
    else:  # the last file written: the ROS 2 log of the estimates
        monkeypatch.setattr(logio, "open", _full_disk_open(5000), raising=False)
    out = tmp_path / "out"
    line = _one_line_error(_cli("smooth", str(paper_log), "--out", str(out), "--no-figures"),
                           str(out), "No space left")
    assert ".partial" not in line  # the user's folder is named, not our temporary one
    assert _leftovers(tmp_path, "out") == []
    assert _digest(paper_log) == before


def test_full_disk_on_replace_keeps_the_old_output(paper_log: Path, tmp_path: Path,
                                                   monkeypatch) -> None:
    out = tmp_path / "out"
    assert _cli("smooth", str(paper_log), "--out", str(out), "--method", "closed-form",
                "--no-figures").exit_code == 0
    old = {p.name: _digest(p) for p in out.iterdir() if p.is_file()}
    monkeypatch.setattr(logio, "open", _full_disk_open(5000), raising=False)
    _one_line_error(_cli("smooth", str(paper_log), "--out", str(out), "--force",
                         "--no-figures"), "No space left")
    assert {p.name: _digest(p) for p in out.iterdir() if p.is_file()} == old
    assert _leftovers(tmp_path, "out") == ["out"]


# --- clock reset -------------------------------------------------------------------------------


def _recorder_log(path: Path, stamps_s: list[float]) -> None:
    """robot1 odometry as ``ros2 bag record`` writes it: log time from the recorder's steady
    clock (10 Hz here), header stamps from the robot's clock; robot2 is normal."""
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        schema = writer.register_msgdef(ros2_name("nav_msgs/Odometry"),
                                        schema_text("nav_msgs/Odometry"))
        for i, stamp in enumerate(stamps_s):
            log_time = 5 * 10**9 + i * 10**8
            for robot, t_ns in (("robot1", round(stamp * 1e9)), ("robot2", log_time)):
                msg = {"header": {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9},
                                  "frame_id": f"{robot}/odom"},
                       "child_frame_id": f"{robot}/base_footprint",
                       "pose": {"pose": {"position": {"x": 0.01 * i, "y": 0.0, "z": 0.0},
                                         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0,
                                                         "w": 1.0}},
                                "covariance": [0.0] * 36},
                       "twist": {"twist": {"linear": {"x": 0.1, "y": 0.0, "z": 0.0},
                                           "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                                 "covariance": [0.0] * 36}}
                writer.write_message(f"/{robot}/odom", schema, msg, log_time=log_time,
                                     publish_time=log_time)
        writer.finish()


def test_clock_reset_is_an_error_naming_topic_and_times(tmp_path: Path) -> None:
    path = tmp_path / "reset.mcap"
    # The robot's clock runs from 100 s, then resets to 2 s at the 6th message.
    _recorder_log(path, [100.0 + 0.1 * i for i in range(5)] + [2.0 + 0.1 * i for i in range(5)])
    with LogReader(path) as log, pytest.raises(LogError) as info:
        collect(log, load_scenario(PAPER_SCENARIO))
    message = str(info.value)
    assert "\n" not in message
    assert "/robot1/odom: header stamp jumps back 98.400 s" in message
    assert "to 2000000000 ns after 100400000000 ns" in message and "split the log" in message


def test_small_disorder_is_sorted_not_a_clock_reset(tmp_path: Path) -> None:
    path = tmp_path / "jitter.mcap"
    stamps = [10.0, 10.1, 10.2, 9.9, 10.3, 10.3, 10.4]  # 0.3 s late, and a duplicate
    _recorder_log(path, stamps)
    with LogReader(path) as log:
        track = collect(log, load_scenario(PAPER_SCENARIO)).robots["robot1"].odometry
    assert list(track.stamps_ns) == [round(s * 1e9) for s in sorted(set(stamps))]


# --- non-finite values, bad images ---------------------------------------------------------------


def test_non_finite_led_fields_are_dropped_or_survived_by_every_method(paper_log: Path,
                                                                       tmp_path: Path) -> None:
    k = 0

    def poison(record: Record) -> Iterable[Record]:
        nonlocal k
        if isinstance(record, LedObservation):
            k += 1
            if k % 4 == 0:  # nothing usable: counted and dropped
                record = dataclasses.replace(record, u=np.nan, v=np.inf,
                                             position_camera_m=(np.nan, 0.0, 2.5))
            elif k % 4 == 1:  # pixels gone, position_camera left: kept
                record = dataclasses.replace(record, u=np.inf, pixel_covariance=(np.nan,) * 4)
            elif k % 4 == 2:  # garbage covariances and radius on good pixels
                record = dataclasses.replace(record, position_covariance=(np.inf,) * 9,
                                             radius_px=np.nan, position_world_m=(np.nan,) * 3)
        yield record

    log = _rewrite(paper_log, tmp_path / "nan.mcap", poison)
    with LogReader(log) as reader:
        obs = collect(reader, load_scenario(PAPER_SCENARIO))
    dropped = sum(r.non_finite for r in obs.robots.values())
    assert dropped == k // 4 and any("neither finite pixels" in w for w in obs.warnings)
    for args in (["smooth", "--method", "graph", "--method", "closed-form"],
                 ["online", "--fixed-lag", "3"]):
        out = tmp_path / f"out_{args[0]}"
        result = _cli(args[0], str(log), "--out", str(out), *args[1:], "--no-figures")
        assert result.exit_code == 0, result.output
        data = json.loads((out / "estimates.json").read_text())
        for method in data["methods"]:
            for name, robot in method["robots"].items():
                assert robot["status"] == "ok", (method["method"], name, robot["reason"])


def _image_log(path: Path, image: Image) -> Path:
    odometry = [Odometry(robot, 10**9 + i * 10**8, 0.0, 0.0, 0.0)
                for i in range(3) for robot in ("robot1", "robot2")]
    return write_log(path, [*odometry, image], PAPER_TEXT)


def test_image_of_the_wrong_size_names_topic_and_time(tmp_path: Path) -> None:
    log = _image_log(tmp_path / "small.mcap",
                     Image.from_grey("robot1", 1_100_000_000, np.zeros((48, 64), np.uint8)))
    with pytest.raises(FrontEndError, match=r"/robot1/camera/image_raw at 1100000000 ns: "
                                            r"image is 64x48 but the scenario camera is "
                                            r"2048x1536"):
        pipeline.read_observations(log, load_scenario(PAPER_SCENARIO))
    _one_line_error(_cli("smooth", str(log), "--out", str(tmp_path / "out")),
                    str(log), "/robot1/camera/image_raw at 1100000000 ns", "64x48")
    assert _leftovers(tmp_path, "out") == []


def test_unsupported_image_encoding_names_it(tmp_path: Path) -> None:
    w, h = 2048, 1536
    image = Image("robot2", 1_200_000_000, "mono16", bytes(2 * w * h), w, h, 2 * w)
    log = _image_log(tmp_path / "mono16.mcap", image)
    _one_line_error(_cli("online", str(log), "--out", str(tmp_path / "out")),
                    str(log), "/robot2/camera/image_raw", "'mono16' unsupported", "mono8")


def test_corrupt_compressed_image_names_topic_and_time(tmp_path: Path) -> None:
    image = Image("robot1", 1_100_000_000, "png", b"\x89PNG not really", compressed=True)
    log = _image_log(tmp_path / "bad_png.mcap", image)
    _one_line_error(_cli("smooth", str(log), "--out", str(tmp_path / "out")),
                    "/robot1/camera/image_raw/compressed at 1100000000 ns", "cannot decode")


# --- robots ------------------------------------------------------------------------------------


def test_robot_in_the_scenario_but_not_in_the_log_is_named(paper_log: Path,
                                                           tmp_path: Path) -> None:
    scenario = tmp_path / "three.toml"
    scenario.write_text(PAPER_TEXT + '\n[[robots]]\nname = "robot3"\n')
    _one_line_error(_cli("smooth", str(paper_log), "--out", str(tmp_path / "out"),
                         "--scenario", str(scenario)),
                    "/robot3/odom is missing", "robot 'robot3'",
                    "remove the robot from the scenario", "/robot1/odom")


# --- estimation: a status per robot, never a traceback ----------------------------------------


def _statuses(out: Path) -> dict[str, dict[str, tuple[str, str, int]]]:
    data = json.loads((out / "estimates.json").read_text())
    return {m["method"]: {name: (r["status"], r["reason"], r["rejected_observations"])
                          for name, r in m["robots"].items()} for m in data["methods"]}


def _run_all_methods(log: Path, scenario: Path, tmp_path: Path) -> dict:
    statuses = {}
    for job, extra in (("smooth", ["--method", "graph", "--method", "closed-form"]),
                       ("online", [])):
        out = tmp_path / f"out_{job}"
        result = _cli(job, str(log), "--out", str(out), "--scenario", str(scenario),
                      "--no-figures", *extra)
        assert result.exit_code == 0, result.output
        assert "Traceback" not in result.output and "unlocalized" in result.output
        statuses.update(_statuses(out))
        report = json.loads((out / "report.json").read_text())
        assert report  # the report is written for unlocalized robots too
    assert {"graph", "closed-form"} <= set(statuses)
    assert any(m.startswith("online") for m in statuses), set(statuses)
    return statuses


def test_unlinked_robot_without_leds_is_unlocalized_with_a_reason(paper_log: Path,
                                                                  tmp_path: Path) -> None:
    text = PAPER_TEXT + '\n[[robots]]\nname = "robot3"\n'
    scenario = tmp_path / "three.toml"
    scenario.write_text(text)

    def copy_odometry(record: Record) -> Iterable[Record]:
        yield record
        if isinstance(record, Odometry) and record.robot == "robot1":
            yield dataclasses.replace(record, robot="robot3")

    log = _rewrite(paper_log, tmp_path / "three.mcap", copy_odometry, text)
    statuses = _run_all_methods(log, scenario, tmp_path)
    for method, robots in statuses.items():
        assert robots["robot1"][0] == robots["robot2"][0] == "ok", method
        status, reason, _ = robots["robot3"]
        assert status == "unlocalized" and "robot3" in reason, (method, reason)
        assert "LED" in reason


def test_all_observations_rejected_as_outliers_is_a_status(paper_log: Path,
                                                           tmp_path: Path) -> None:
    # Every LED robot2 reports is given LED 1's id, 2 m from the LED it really saw.
    def wrong_id(record: Record) -> Iterable[Record]:
        if isinstance(record, LedObservation) and record.robot == "robot2":
            record = dataclasses.replace(record, led_id=1)
        yield record

    log = _rewrite(paper_log, tmp_path / "wrong.mcap", wrong_id)
    scenario = tmp_path / "paper.toml"
    scenario.write_text(PAPER_TEXT)
    statuses = _run_all_methods(log, scenario, tmp_path)
    for method in ("graph", "online"):
        status, reason, rejected = statuses[method]["robot2"]
        assert status == "unlocalized" and rejected > 0, (method, reason)
        assert f"all {rejected} LED observations were rejected as outliers" in reason
    # The paper's closed form trusts the ids: it answers, and the map mismatch is warned about.
    assert {s for s, _, _ in statuses["closed-form"].values()} <= {"ok", "unlocalized"}


def test_under_constrained_graph_is_a_status_not_a_traceback(paper_log: Path,
                                                             tmp_path: Path) -> None:
    # Without T21 each robot is its own tree and sees a single LED: yaw about it is free.
    text = PAPER_TEXT[: PAPER_TEXT.index("[robots.initial_relative_pose]")]
    scenario = tmp_path / "unlinked.toml"
    scenario.write_text(text)
    statuses = _run_all_methods(paper_log, scenario, tmp_path)
    for method, robots in statuses.items():
        for name, (status, reason, _) in robots.items():
            assert status == "unlocalized" and reason, (method, name)
    assert "only one LED position" in statuses["graph"]["robot1"][1]
    assert "never saw two LEDs" in statuses["closed-form"]["robot1"][1]


# --- --debug -----------------------------------------------------------------------------------


def test_debug_shows_the_traceback_and_default_does_not(tmp_path: Path) -> None:
    missing = str(tmp_path / "nope.mcap")
    cmd = [sys.executable, "-m", "vo_mrcl.cli"]
    plain = subprocess.run([*cmd, "info", missing], capture_output=True, text=True,
                           check=False)
    debug = subprocess.run([*cmd, "--debug", "info", missing], capture_output=True, text=True,
                           check=False)
    assert plain.returncode == debug.returncode == 2
    assert "Traceback" not in plain.stderr
    assert [line for line in plain.stderr.splitlines() if line.strip()] == [
        f"error: {missing}: no such log file; check the path"]
    assert "Traceback (most recent call last)" in debug.stderr
    assert "FileNotFoundError" in debug.stderr and "LogError" in debug.stderr
    assert debug.stderr.rstrip().endswith(f"error: {missing}: no such log file; check the path")
