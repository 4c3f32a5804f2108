"""tools/bench.py --results: its tables go into the results file's block, the rest unchanged."""

from __future__ import annotations

from pathlib import Path

import pytest
from shared import REPO
from tool_modules import load_tool


def test_the_block_is_replaced_and_nothing_else(tmp_path: Path) -> None:
    bench = load_tool("bench")
    path = tmp_path / "results.md"
    before, after = "# Results\n\nhand-written\n\n", "\n\n## Real data\nmore\n"
    path.write_text(f"{before}{bench.RESULTS_BEGIN}\nold tables\n{bench.RESULTS_END}{after}")
    bench.replace_results(path, "# Benchmark\n\n| a | b |\n|---|---|\n| 1 | 2 |\n## Speed\n")
    text = path.read_text()
    assert text.startswith(before) and text.endswith(f"{bench.RESULTS_END}{after}")
    inside = text[text.index(bench.RESULTS_BEGIN) + len(bench.RESULTS_BEGIN):
                  text.index(bench.RESULTS_END)]
    assert "old tables" not in inside
    assert "\n### Benchmark\n" in inside and "\n#### Speed\n" in inside and "| 1 | 2 |" in inside


def test_a_file_without_the_block_is_one_line_naming_it(tmp_path: Path) -> None:
    bench = load_tool("bench")
    path = tmp_path / "results.md"
    path.write_text("# Results\n")
    with pytest.raises(SystemExit, match=r"results.md: no bench.py block; add the lines"):
        bench.replace_results(path, None)
    assert path.read_text() == "# Results\n"
    with pytest.raises(SystemExit, match=r"missing.md: cannot read it"):
        bench.replace_results(tmp_path / "missing.md", None)


def test_the_shipped_results_file_has_the_block() -> None:
    load_tool("bench").replace_results(REPO / "docs" / "results.md", None)
