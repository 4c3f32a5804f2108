"""The README's main job: the whole pipeline on the bundled sample log."""

from __future__ import annotations

from pathlib import Path

from vo_mrcl import pipeline
from vo_mrcl.estimates import read_tum


def test_demo_runs_every_method_and_the_graph_beats_the_paper(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = pipeline.demo(out, figures=False)
    report = result.output.report
    by_method = {m.method: m for m in report.methods}
    assert {"graph", "closed-form", "online"} <= set(by_method)
    for m in by_method.values():
        assert all(r.status == "ok" for r in m.robots.values()), m.method
    # Every image was detected and decoded (420 = 2 robots x 35 points x 6 captures).
    assert "420 images, 420 LEDs (420 decoded)" in result.line
    graph, paper = by_method["graph"].overall, by_method["closed-form"].overall
    assert graph.mean_m < paper.mean_m
    # The smoother, with the whole log, is never worse than the filter on the same data.
    assert graph.mean_m <= by_method["online-filtered"].overall.mean_m
    assert len(read_tum(out / "robot1.tum")) == by_method["graph"].robots["robot1"].stats.n
    # Running it again replaces its own earlier output (the README command is re-runnable),
    # while any other folder is refused as usual.
    assert pipeline._is_demo_output(out)
    assert not pipeline._is_demo_output(tmp_path)
