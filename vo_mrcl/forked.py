"""Work done in a forked child process while the caller goes on, for the machine's second core.

:class:`Forked` runs a function in a child forked at construction; :meth:`Forked.result` returns
what it returned, or raises what it raised, as if it had run in the caller. Where ``os.fork``
is missing, or the child is gone before it replied, the function runs in the caller then. The
child inherits everything (no arguments are pickled); only the result comes back, pickled
through a pipe (:func:`send`, :func:`receive`). The child writes to fresh stdout/stderr objects:
a lock another thread held at the fork stays held in the child's copies of the old ones.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import signal
import struct
import sys
from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T")
_LENGTH = struct.Struct(">Q")  # byte count before each pickled message


def send(fd: int, message: Any) -> None:
    """Write ``message`` pickled, after its length, to the pipe ``fd``."""
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    with os.fdopen(os.dup(fd), "wb") as f:
        f.write(_LENGTH.pack(len(data)) + data)


def receive(fd: int) -> Any:
    """The next message on the pipe ``fd``; None at its end (the writer is gone)."""
    with os.fdopen(os.dup(fd), "rb") as f:
        head = f.read(_LENGTH.size)
        if len(head) < _LENGTH.size:
            return None
        data = f.read(_LENGTH.unpack(head)[0])
    return pickle.loads(data)


def sendable(err: BaseException) -> BaseException:
    """``err`` if it survives pickling, else a RuntimeError with its type and message."""
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:
        return RuntimeError(f"{type(err).__name__}: {err}")


def reply_of(fn: Callable[..., Any], *args: Any) -> tuple[str, Any]:
    """What a child sends back: ("ok", ``fn(*args)``), or ("error", the exception it raised,
    made :func:`sendable`)."""
    try:
        return ("ok", fn(*args))
    except BaseException as err:
        return ("error", sendable(err))


def start_child() -> None:
    """What a forked child does first: fresh standard streams, Ctrl-C left to the parent
    (which ends the child)."""
    sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115 (lives as long as the child)
    sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def exit_child(code: int) -> None:
    """End a forked child: what it wrote goes out, nothing of the parent's runs (at-exit
    handlers, buffers it inherited)."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed pipe must not keep the child alive
            stream.flush()
    os._exit(code)


def end_child(pid: int, finished: bool) -> None:
    """Reap the child ``pid`` (started here); one that has not ``finished`` is ended first."""
    try:
        if not finished:
            os.kill(pid, signal.SIGTERM)
        os.waitpid(pid, 0)
    except (ChildProcessError, ProcessLookupError):
        pass


class Forked(Generic[T]):
    """``fn(*args)`` in a child process forked here (see the module docstring); with
    ``in_child`` False (work too small to pay for a fork), in the caller when asked for."""

    def __init__(self, fn: Callable[..., T], *args: Any, in_child: bool = True) -> None:
        self._call = (fn, args)
        self._pid: int | None = None
        self._replies = -1
        if in_child and hasattr(os, "fork"):
            read, write = os.pipe()
            pid = os.fork()
            if pid == 0:
                os.close(read)
                _serve(write, fn, args)
            os.close(write)
            self._pid, self._replies = pid, read

    def result(self, timeout_s: float | None = None, rerun: bool = True) -> T:
        """What the function returned; raises what it raised. A child that has not replied
        within ``timeout_s`` is ended and :class:`TimeoutError` raised; one gone without a
        reply has the function run here, or with ``rerun`` False raises
        :class:`ChildProcessError`."""
        reply = None
        forked = self._pid is not None
        if forked:
            if timeout_s is not None and not _readable(self._replies, timeout_s):
                self.close()
                raise TimeoutError(f"no reply from the child within {timeout_s:g} s")
            reply = receive(self._replies)
            self.close(finished=reply is not None)
        if reply is None:
            if forked and not rerun:
                raise ChildProcessError("the child ended without a reply")
            fn, args = self._call
            return fn(*args)
        status, value = reply
        if status == "error":
            raise value
        return value

    def close(self, finished: bool = False) -> None:
        """Reap the child (ending it first unless it ``finished``); twice is harmless."""
        if self._pid is None:
            return
        pid, self._pid = self._pid, None
        os.close(self._replies)
        end_child(pid, finished)


def _readable(fd: int, timeout_s: float) -> bool:
    """Whether ``fd`` has data (or its end) within ``timeout_s`` (poll: no limit on the fd)."""
    poller = select.poll()
    poller.register(fd, select.POLLIN | select.POLLHUP)
    return bool(poller.poll(max(0, round(timeout_s * 1000))))


def _serve(replies: int, fn: Callable[..., Any], args: tuple) -> None:
    """The child of :class:`Forked`: run, reply, exit (never returns)."""
    code = 0
    try:
        start_child()
        send(replies, reply_of(fn, *args))
    except BaseException:
        code = 1
    finally:
        exit_child(code)
