"""What several test files share: the checkout's paths and the tiny-log writer.

Module-level code of the tests (constants, helpers called at import) uses these directly; tests
get them as fixtures from conftest.py.
"""

from __future__ import annotations

from collections.abc import Iterable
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
