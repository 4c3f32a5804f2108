"""What every benchmark's output shares: the machine it ran on (cores, CPU model, load) and
the atomic JSON + Markdown writer."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

from vo_mrcl.estimates import write_text_atomic


def machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "cpu_model": model or platform.processor(),
            "platform": platform.platform(), "python": platform.python_version(),
            "loadavg_start": os.getloadavg()}


def write_results(out_dir: Path, stem: str, results: dict, markdown: str) -> None:
    """``out_dir/stem.json`` and ``out_dir/stem.md``, each written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / f"{stem}.json", json.dumps(results, indent=1, default=float))
    write_text_atomic(out_dir / f"{stem}.md", markdown)
