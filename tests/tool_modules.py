"""The scripts under tools/ as importable modules, for their tests."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType

from shared import REPO

TOOLS = REPO / "tools"


def load_tool(name: str) -> ModuleType:
    """``tools/<name>.py`` imported as module ``name`` (the tools import each other so)."""
    if str(TOOLS) not in sys.path:
        sys.path.insert(0, str(TOOLS))
    return importlib.import_module(name)
