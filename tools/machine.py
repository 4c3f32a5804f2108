"""The machine a benchmark ran on (cores, CPU model, load), for every benchmark's output."""

from __future__ import annotations

import os
import platform
from pathlib import Path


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
