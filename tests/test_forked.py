"""Forked: the child's result as if it ran here, its errors raised here, the caller running the
function when the child is gone or a fork is not wanted, and no child left behind."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from shared import process_gone

from vo_mrcl.errors import EstimationError
from vo_mrcl.forked import Forked

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")


def _pid_and_sum(values: np.ndarray) -> tuple[int, np.ndarray]:
    return os.getpid(), values.sum(axis=0)


def _slow_pid(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def _fails(message: str) -> None:
    raise EstimationError(message)




def test_result_comes_from_the_child() -> None:
    values = np.arange(12.0).reshape(4, 3)
    job = Forked(_pid_and_sum, values)
    child = job._pid
    pid, total = job.result()
    assert pid == child != os.getpid()
    np.testing.assert_array_equal(total, [18.0, 22.0, 26.0])
    assert process_gone(child)


def test_error_of_the_child_is_raised_here() -> None:
    job = Forked(_fails, "graph: the optimizer failed (test)")
    with pytest.raises(EstimationError, match=r"^graph: the optimizer failed \(test\)$"):
        job.result()


def test_caller_runs_it_without_a_fork_or_a_child() -> None:
    here = Forked(_pid_and_sum, np.ones((2, 3)), in_child=False)
    assert here._pid is None
    assert here.result()[0] == os.getpid()
    killed = Forked(_slow_pid, 0.5)
    os.kill(killed._pid, signal.SIGKILL)  # before it can reply
    assert killed.result() == os.getpid()


def test_close_ends_a_running_child() -> None:
    job = Forked(time.sleep, 30.0)
    pid = job._pid
    t = time.perf_counter()
    job.close()
    assert process_gone(pid)
    assert time.perf_counter() - t < 5.0
    job.close()


def test_a_child_gone_without_a_reply_raises_when_not_rerun_here() -> None:
    killed = Forked(_slow_pid, 5.0)
    pid = killed._pid
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(ChildProcessError, match="ended without a reply"):
        killed.result(rerun=False)
    assert process_gone(pid)


def test_a_child_that_does_not_answer_in_time_is_ended() -> None:
    job = Forked(_slow_pid, 30.0)
    pid = job._pid
    t = time.perf_counter()
    with pytest.raises(TimeoutError, match=r"within 0\.2 s"):
        job.result(timeout_s=0.2)
    assert time.perf_counter() - t < 5.0
    assert process_gone(pid)
    assert Forked(_slow_pid, 0.0).result(timeout_s=10.0) != os.getpid()
