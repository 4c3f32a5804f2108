"""The online run's TUM files written as the poses come (outputs.OnlinePoseFiles): the same
files as written at the end, growing while the run goes, and never a half file under a final
name when a run fails or dies."""

from __future__ import annotations

import csv
import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from vo_mrcl import observation_sim as gs
from vo_mrcl import outputs, pipeline
from vo_mrcl.cli import app
from vo_mrcl.errors import EstimationError
from vo_mrcl.estimates import Estimates, RobotResult, Trajectory, format_tum
from vo_mrcl.geometry import wrap_angle
from vo_mrcl.outputs import OnlinePoseFiles, partial_dir, write_output_dir
from vo_mrcl.pipeline import resolve_scenario, stream_log
from vo_mrcl.streaming import (
    NodeEstimate,
    NodePoses,
    OnlineRecorder,
    StreamingEstimator,
    replay_records,
)

LAG_S = 3.0  # shorter than the 10 s log: most poses leave the window while it runs
ONLINE_TUMS = ("{r}.tum", "methods/online/{r}.tum", "methods/online-filtered/{r}.tum")


def _tum_rows(path: Path) -> list[list[str]]:
    """The rows of a TUM file as text columns (csv, not our reader)."""
    with open(path, newline="", encoding="utf-8") as f:
        return [row for row in csv.reader(f, delimiter=" ") if row]


def _stamps_ns(rows: list[list[str]]) -> list[int]:
    return [int(r[0].replace(".", "")) for r in rows]  # "s.nnnnnnnnn" -> ns


def _assert_rows_are(rows: list[list[str]], traj: Trajectory) -> None:
    assert _stamps_ns(rows) == traj.stamps_ns.tolist()
    values = np.array([[float(v) for v in r[1:]] for r in rows]).reshape(-1, 7)
    np.testing.assert_allclose(values[:, :2], traj.poses[:, :2], atol=1e-9)
    yaw = 2 * np.arctan2(values[:, 5], values[:, 6])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - traj.poses[:, 2]))), 0, atol=1e-8)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_streamed_files_are_the_files_written_at_the_end(paper_log: Path, tmp_path: Path,
                                                         monkeypatch) -> None:
    scenario = resolve_scenario(paper_log, None)
    streamed, at_end = tmp_path / "streamed", tmp_path / "at_end"
    files = OnlinePoseFiles(streamed, scenario.names, block=5)
    claims: list[tuple[str, bool]] = []
    claim = files.claim

    def spy(path: Path, trajectory: Trajectory) -> bool:
        claims.append((str(path.relative_to(files.folder)), claim(path, trajectory)))
        return claims[-1][1]

    monkeypatch.setattr(files, "claim", spy)
    smoothed, filtered, truth, _ = stream_log(paper_log, scenario, LAG_S, 0.5, None,
                                              on_poses=files.take)
    for out, kw in ((streamed, {"streamed": files}), (at_end, {})):
        write_output_dir(out, [smoothed], truth=truth, scenario=scenario, online=filtered,
                         figures=False, **kw)
    # Every online TUM file was the streamed one, and the folder is byte for byte the same.
    assert sorted(claims) == sorted((name.format(r=r), True) for r in scenario.names
                                    for name in ONLINE_TUMS)
    assert _files(streamed) == _files(at_end)
    assert not list(tmp_path.rglob("*partial*"))
    for name in scenario.names:
        poses = smoothed.robots[name].trajectory
        assert len(poses) > 50
        _assert_rows_are(_tum_rows(streamed / f"{name}.tum"), poses)
        _assert_rows_are(_tum_rows(streamed / "methods" / "online-filtered" / f"{name}.tum"),
                         filtered.robots[name].trajectory)
    # The filtered poses are what was known then, not the smoothed ones.
    a, b = (e.robots["robot1"].trajectory.poses for e in (smoothed, filtered))
    assert np.abs(a - b).max() > 1e-6


def test_online_job_writes_its_estimates(paper_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    run = pipeline.online(paper_log, out, fixed_lag_s=LAG_S, figures=False)
    smoothed, filtered = run.estimates
    meta = json.loads((out / "estimates.json").read_text())
    assert [m["folder"] for m in meta["methods"]] == ["online", "online-filtered"]
    for name in ("robot1", "robot2"):
        traj = smoothed.robots[name].trajectory
        for tum in ONLINE_TUMS[:2]:
            _assert_rows_are(_tum_rows(out / tum.format(r=name)), traj)
        _assert_rows_are(_tum_rows(out / ONLINE_TUMS[2].format(r=name)),
                         filtered.robots[name].trajectory)
        assert meta["methods"][0]["robots"][name]["poses"] == len(traj)
    assert not list(tmp_path.rglob("*partial*"))


def test_a_forced_rerun_replaces_the_folder_with_its_streamed_files(paper_log: Path,
                                                                   tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = pipeline.online(paper_log, out, fixed_lag_s=LAG_S, figures=False)
    (out / "stale.txt").write_text("old")
    second = pipeline.online(paper_log, out, fixed_lag_s=2 * LAG_S, figures=False,
                             overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert not (out / "stale.txt").exists() and not list(out.rglob("*partial*"))
    assert json.loads((out / "settings.json").read_text())["settings"]["fixed_lag_s"] == 6.0
    _assert_rows_are(_tum_rows(out / "robot1.tum"), second.estimates[0].robots["robot1"]
                     .trajectory)
    assert first.estimates[0].info["fixed_lag_s"] == LAG_S


def test_the_pose_files_grow_while_the_run_goes(tmp_path: Path) -> None:
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 30.0, seed=3), seed=3, wheel_noise=0.001)
    est = StreamingEstimator(sc, fixed_lag_s=2.0)
    rec = OnlineRecorder(est)
    files = OnlinePoseFiles(tmp_path / "out", sc.names, block=10)
    growing = files.folder / "methods" / "online" / "robot1.tum.partial"
    seen: list[bytes] = []
    smoothed_so_far = 0
    for k, record in enumerate(replay_records(obs)):
        est.add(record)
        done = rec.take(est.take_outputs())
        files.take(done)
        smoothed_so_far += sum(1 for d in done if d.robot == "robot1")
        if k % 200 == 0:
            seen.append(growing.read_bytes())
            # Written in blocks of 10: all but the last few smoothed poses are in the file.
            assert smoothed_so_far - 10 < len(_tum_rows(growing)) <= smoothed_so_far
    est.finish()
    done = rec.take(est.take_outputs())
    files.take(done)
    smoothed_so_far += sum(1 for d in done if d.robot == "robot1")
    files._smoothed["robot1"].flush()
    final = growing.read_bytes()
    assert len(_tum_rows(growing)) == smoothed_so_far > 200
    sizes = [len(s) for s in seen]
    assert sizes == sorted(sizes) and len(set(sizes)) > 5  # it grew, many times, during the run
    assert all(final.startswith(s) for s in seen)  # only appended to
    files.discard()
    assert not files.folder.exists()


def test_recorder_pairs_each_smoothed_pose_with_the_newest_filtered_one(paper) -> None:
    rec = OnlineRecorder(StreamingEstimator(paper))

    def node(k: int, x: float, smoothed: bool) -> NodeEstimate:
        return NodeEstimate("robot1", k, 10**9 * (k + 1), (x, 0.0, 0.0), smoothed)

    assert rec.take([node(0, 1.0, False), node(1, 2.0, False), node(1, 2.5, False)]) == []
    done = rec.take([node(0, 1.1, True), node(2, 3.0, False), node(1, 2.6, True),
                     node(3, 4.1, True)])  # node 3 was never filtered
    assert [(d.stamp_ns, d.smoothed[0], d.filtered[0]) for d in done] == [
        (10**9, 1.1, 1.0), (2 * 10**9, 2.6, 2.5), (4 * 10**9, 4.1, 4.1)]
    track = rec.tracks["robot1"]
    assert list(track.filtered)[::3] == [1.0, 2.5, 4.1] and list(track.made) == [2]


def test_a_streamed_file_that_is_not_the_estimate_is_written_from_it(tmp_path: Path) -> None:
    files = OnlinePoseFiles(tmp_path / "out", ["robot1"], block=2)
    files.take([NodePoses("robot1", 10**9 * (k + 1), (0.1 * k, 0.0, 7.0), (0.0, 0.0, 0.0))
                for k in range(5)])
    # The run's end decided otherwise (e.g. no LED fit: unlocalized, no poses).
    empty = Estimates("online", {"robot1": RobotResult(Trajectory.empty("robot1"),
                                                       status="unlocalized")})
    write_output_dir(tmp_path / "out", empty, online=Estimates(
        "online-filtered", dict(empty.robots)), figures=False, streamed=files)
    assert (tmp_path / "out" / "robot1.tum").read_text() == ""
    assert (tmp_path / "out" / "methods" / "online" / "robot1.tum").read_text() == ""
    assert not list(tmp_path.rglob("*partial*"))


def test_streamed_yaw_is_wrapped_as_the_estimate(tmp_path: Path) -> None:
    files = OnlinePoseFiles(tmp_path / "out", ["robot1"], block=3)
    yaws = [3.0, 3.3, -3.5, 7.0, 0.2]
    files.take([NodePoses("robot1", 10**9 * (k + 1), (0.0, 0.0, y), (0.0, 0.0, y))
                for k, y in enumerate(yaws)])
    files._smoothed["robot1"].flush()
    text = (files.folder / "robot1.tum.partial").read_text()
    traj = Trajectory("robot1", 10**9 * np.arange(1, 6), np.c_[np.zeros((5, 2)),
                                                            wrap_angle(yaws)])
    assert text == format_tum(traj)
    files.discard()


def _one_line_error(result, *parts: str) -> None:
    assert result.exit_code == 2, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in result.output, result.output
    for part in parts:
        assert part in errors[0], errors[0]


def test_a_run_that_fails_midway_leaves_nothing(paper_log: Path, tmp_path: Path,
                                                monkeypatch) -> None:
    out = tmp_path / "out"
    add, calls = StreamingEstimator.add, []

    def failing(self, record) -> None:
        calls.append(1)
        if len(calls) == 500:
            growing = partial_dir(out) / "methods" / "online" / "robot1.tum.partial"
            assert len(_tum_rows(growing)) > 10  # poses were written by then
            raise EstimationError("robot1: made to fail midway")
        add(self, record)

    monkeypatch.setattr(StreamingEstimator, "add", failing)
    monkeypatch.setattr(outputs, "POSE_FILE_BLOCK", 4)
    result = CliRunner().invoke(app, ["--quiet", "online", str(paper_log), "--out", str(out),
                                      "--fixed-lag", "1", "--no-figures"])
    _one_line_error(result, "made to fail midway")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_full_disk_midway_is_one_line_and_leaves_nothing(paper_log: Path, tmp_path: Path,
                                                           monkeypatch) -> None:
    flush, calls = outputs._TumAppender.flush, []

    def full(self) -> None:
        if self.stamps_ns:
            calls.append(1)
            if len(calls) == 5:
                raise OSError(errno.ENOSPC, "No space left on device")
        flush(self)

    monkeypatch.setattr(outputs._TumAppender, "flush", full)
    monkeypatch.setattr(outputs, "POSE_FILE_BLOCK", 4)  # the 5th block comes midway
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["--quiet", "online", str(paper_log), "--out", str(out),
                                      "--fixed-lag", "1", "--no-figures"])
    _one_line_error(result, str(out), "No space left")
    assert len(calls) == 5 and sorted(p.name for p in tmp_path.iterdir()) == []


KILLED_RUN = """
import os, sys
from pathlib import Path
from vo_mrcl import outputs, pipeline

take, seen = outputs.OnlinePoseFiles.take, []

def take_then_die(self, batch):
    take(self, batch)
    seen.extend(n for n in batch if n.robot == "robot1")
    if len(seen) >= 60:
        for appender in self._smoothed.values():
            appender.flush()
        os._exit(9)  # no cleanup, as a killed process

outputs.OnlinePoseFiles.take = take_then_die
pipeline.online(Path(sys.argv[1]), Path(sys.argv[2]), fixed_lag_s=1.0, figures=False)
"""


def test_a_killed_run_leaves_its_poses_under_partial_names_only(paper_log: Path,
                                                                tmp_path: Path) -> None:
    out = tmp_path / "out"
    child = subprocess.run([sys.executable, "-c", KILLED_RUN, str(paper_log), str(out)],
                           env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
                           capture_output=True, text=True, timeout=300)
    assert child.returncode == 9, child.stderr
    assert not out.exists()
    (left,) = [p for p in tmp_path.iterdir()]
    assert left.name.startswith("out.partial-")
    names = {str(p.relative_to(left)) for p in left.rglob("*") if p.is_file()}
    assert names == {f"{name.format(r=r)}.partial" for r in ("robot1", "robot2")
                     for name in ONLINE_TUMS}
    rows = _tum_rows(left / "methods" / "online" / "robot1.tum.partial")
    assert len(rows) >= 60 and all(len(r) == 8 for r in rows)
    assert _stamps_ns(rows) == sorted(set(_stamps_ns(rows)))
