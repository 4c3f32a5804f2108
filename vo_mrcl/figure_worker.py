"""The report's figures drawn in a forked worker process, beside the rest of the output folder.

Drawing the PNGs (matplotlib's import included) takes about as long as everything else a batch
job writes after its estimate, and the machine has a second core. A :class:`FigureWorker` forks
when the job starts and imports matplotlib while the job reads and estimates; it is then given
the one report, draws its figures (:func:`vo_mrcl.plots.write_figures`; one of them in a
child of its own) while the job writes the other files, and sends back their paths or its
error, which :meth:`FigureWorker.result` raises again in the job. The files are the ones
the job would have drawn itself, and it draws them itself where ``os.fork`` is missing or the
worker is gone.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from pathlib import Path

from vo_mrcl.forked import Forked, end_child, exit_child, receive, reply_of, send, start_child
from vo_mrcl.plots import FIGURES, write_figures
from vo_mrcl.report import Report

# Drawn by a second child of the worker: each of the three figures takes about as long, and the
# job writes its other files meanwhile on the other core.
APART = ("trajectories.png",)


def _warm_up() -> None:
    """Import matplotlib and draw a small figure: the fonts and the PNG writer load on first
    use. A separate figure on the Agg canvas leaves no state behind. A failure here is left
    to the real drawing to report."""
    with contextlib.suppress(Exception):
        _draw_a_small_figure()


def _draw_a_small_figure() -> None:
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1.0, 1.0), dpi=20, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot([0.0, 1.0], [0.0, 1.0], label="x")
    ax.legend()
    ax.set(xlabel="x", title="x")
    fig.savefig(io.BytesIO(), format="png")


def _draw(report: Report, out_dir: Path) -> list[str]:
    """The figures, :data:`APART` drawn by a child of the worker meanwhile (forked warm: it
    has matplotlib and the fonts loaded)."""
    apart = Forked(write_figures, report, out_dir, APART)
    try:
        own = write_figures(report, out_dir, tuple(n for n in FIGURES if n not in APART))
        paths = own + apart.result()
    finally:
        apart.close()
    return [str(p) for p in sorted(paths, key=lambda p: FIGURES.index(p.name))]


def _stop(signum: int, frame: object) -> None:
    """SIGTERM in the worker: unwind, so that the child drawing beside it is ended too."""
    raise SystemExit(1)


def _serve(jobs: int, replies: int) -> None:
    """The worker: warm up while the job arrives, draw it, reply, exit (never returns)."""
    code = 0
    try:
        start_child()
        signal.signal(signal.SIGTERM, _stop)
        warm = threading.Thread(target=_warm_up, daemon=True)
        warm.start()
        job = receive(jobs)
        warm.join()
        if job is not None:
            send(replies, reply_of(_draw, *job))
    except BaseException:
        code = 1
    finally:
        exit_child(code)


class FigureWorker:
    """One report's figures, drawn in a process forked at construction (see the module
    docstring). :meth:`submit` then :meth:`result`; :meth:`close` ends a worker not needed."""

    def __init__(self) -> None:
        self._pid: int | None = None
        self._jobs = self._replies = -1
        self._job: tuple[Report, Path] | None = None
        if hasattr(os, "fork"):
            self._fork()

    def _fork(self) -> None:
        jobs_r, jobs_w = os.pipe()
        replies_r, replies_w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(jobs_w)
            os.close(replies_r)
            _serve(jobs_r, replies_w)
        os.close(jobs_r)
        os.close(replies_w)
        self._pid, self._jobs, self._replies = pid, jobs_w, replies_r

    def submit(self, report: Report, out_dir: str | Path) -> None:
        """Start drawing ``report``'s figures into ``out_dir`` (an existing folder)."""
        self._job = (report, Path(out_dir))
        if self._pid is None:
            return
        try:
            send(self._jobs, self._job)
        except Exception:  # the worker is gone, or the report cannot travel: result() draws
            self.close()

    def result(self) -> list[Path]:
        """The figures' paths once drawn; raises what drawing them raised."""
        if self._job is None:
            raise RuntimeError("FigureWorker.result() before submit()")
        reply = receive(self._replies) if self._pid is not None else None
        self.close(finished=reply is not None)
        if reply is None:
            return write_figures(*self._job)
        status, value = reply
        if status == "error":
            raise value
        return [Path(p) for p in value]

    def close(self, finished: bool = False) -> None:
        """Reap the worker (ending it first unless it ``finished``); twice is harmless."""
        if self._pid is None:
            return
        pid, self._pid = self._pid, None
        for fd in (self._jobs, self._replies):
            os.close(fd)
        end_child(pid, finished)
