"""What several test files share: the checkout's paths and the tiny-log writer.

Module-level code of the tests (constants, helpers called at import) uses these directly; tests
get them as fixtures from conftest.py.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from vo_mrcl.logio import LogWriter
from vo_mrcl.records import Record, StaticTransform

REPO = Path(__file__).resolve().parents[1]
GRAPHS = REPO / "graphs"
PAPER_SCENARIO = GRAPHS / "paper_two_robot.toml"  # the paper's two-robot setup
SHARED_DATA = REPO.parent / "shared" / "data"  # real recordings, when present (else tests skip)


def write_log(path: Path, records: Iterable[Record | None], scenario_text: str | None = None,
              static: Iterable[StaticTransform] = (), **writer: Any) -> Path:
    """Write ``records`` (``None`` entries skipped) after ``static`` transforms into a log at
    ``path`` with ``scenario_text`` embedded; ``writer`` goes to :class:`LogWriter`."""
    with LogWriter(path, scenario_text=scenario_text, **writer) as log:
        transforms = list(static)
        if transforms:
            log.write_static_transforms(transforms)
        for record in records:
            if record is not None:
                log.write(record)
    return path


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(condition: Callable[[], object], timeout_s: float = 10.0) -> bool:
    """Poll ``condition`` until it is true (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def process_gone(pid: int) -> bool:
    """Whether process ``pid`` no longer exists."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False
