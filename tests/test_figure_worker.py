"""The figure worker: the same PNGs as drawing in the process, its errors raised in the caller,
the caller drawing when the worker is gone, and no worker left behind."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
import synth_estimates as synth
from shared import process_gone

from vo_mrcl.figure_worker import FigureWorker
from vo_mrcl.plots import FIGURES, write_figures
from vo_mrcl.report import Report, build_report

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the worker needs os.fork")


@pytest.fixture(scope="module")
def report() -> Report:
    truth = synth.moving_truth(20.0)
    est = synth.noisy_estimates(truth, "graph", 0.03, seed=1, gap_s=(8.0, 10.0))
    return build_report(est, truth, synth.scenario())




def test_worker_draws_the_same_files(report: Report, tmp_path: Path) -> None:
    inline, forked = tmp_path / "inline", tmp_path / "forked"
    inline.mkdir()
    forked.mkdir()
    expected = write_figures(report, inline)
    worker = FigureWorker()
    pid = worker._pid
    assert pid is not None and pid != os.getpid()
    worker.submit(report, forked)
    paths = worker.result()
    assert [p.name for p in paths] == [p.name for p in expected] == list(FIGURES)
    for a, b in zip(expected, paths, strict=True):
        assert b.parent == forked
        assert a.read_bytes() == b.read_bytes()
    assert process_gone(pid)


def test_worker_error_is_raised_in_the_caller(report: Report, tmp_path: Path) -> None:
    worker = FigureWorker()
    worker.submit(report, tmp_path / "missing")  # no such folder: savefig fails there
    with pytest.raises(FileNotFoundError, match="missing"):
        worker.result()


def test_caller_draws_when_the_worker_is_gone(report: Report, tmp_path: Path) -> None:
    worker = FigureWorker()
    assert worker._pid is not None
    os.kill(worker._pid, signal.SIGKILL)
    time.sleep(0.1)
    worker.submit(report, tmp_path)
    paths = worker.result()
    assert [p.name for p in paths] == list(FIGURES)
    assert all(p.stat().st_size > 1000 for p in paths)


def test_close_ends_an_unused_worker() -> None:
    worker = FigureWorker()
    pid = worker._pid
    assert pid is not None
    worker.close()
    assert process_gone(pid)
    worker.close()  # twice is harmless
    with pytest.raises(RuntimeError, match="before submit"):
        worker.result()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_close_mid_drawing_ends_the_child_drawing_beside_the_worker(report: Report,
                                                                     tmp_path: Path) -> None:
    worker = FigureWorker()
    time.sleep(2.0)  # warmed up
    worker.submit(report, tmp_path)
    children: list[int] = []
    for _ in range(100):  # the worker forks its helper when the job arrives
        children = _children(worker._pid)
        if children:
            break
        time.sleep(0.02)
    assert children, "the worker drew nothing apart"
    worker.close()  # returns once the worker is reaped: its helper must be gone by then
    assert not [pid for pid in children if Path(f"/proc/{pid}").exists()
                and Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"]


def _children(pid: int | None) -> list[int]:
    """The processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if pid is not None and int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out
