"""The batch split into seeding and solving (for tools/bench_gnc.py), and that benchmark's GNC
on a short wrong-ID log."""

from __future__ import annotations

import json

import numpy as np
from tool_modules import load_tool

from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import seeded_problem, smooth_graph, solve_problem


def test_seeded_then_solved_is_smooth_graph_and_keeps_the_final_gating() -> None:
    obs = gs.simulate(gs.scenario(2), gs.moving_paths(2, 20.0, seed=5), seed=5,
                      wrong_id_fraction=0.1)
    whole = smooth_graph(obs, covariances=False)
    problem = seeded_problem(obs)
    assert problem.info["seed"] == whole.info["seed"]
    split = solve_problem(obs, problem, covariances=False)
    for name, res in whole.robots.items():
        assert res.status == split.robots[name].status == "ok"
        np.testing.assert_allclose(split.robots[name].trajectory.poses, res.trajectory.poses,
                                   atol=1e-9)
        rejected = int(np.sum(~problem.robots[name].leds.active))
        assert rejected == res.rejected_observations == split.robots[name].rejected_observations
        assert rejected > 0


def test_bench_gnc_rejects_the_wrong_ids(tmp_path) -> None:
    bench = load_tool("bench_gnc")
    out = tmp_path / "gnc.json"
    assert bench.main(["--out", str(out), "--duration", "20", "--seeds", "4",
                       "--fractions", "0.2", "--repeat", "1", "--losses", "tls"]) == 0
    R = json.loads(out.read_text())
    assert (tmp_path / "gnc.md").read_text().startswith("# GNC against hard gates")
    (log,) = R["logs"]
    tls = log["methods"]["gnc-tls"]
    # The truth comes from re-simulating without wrong ids: about 20 % of the observations.
    assert 0.15 * tls["observations"] < tls["wrong"] < 0.25 * tls["observations"]
    assert tls["precision"] > 0.95 and tls["recall"] > 0.95
    for method in ("graph", "gnc-tls", "gnc-tls+lm"):
        for acc in log["methods"][method]["accuracy"].values():
            assert acc["status"] == "ok" and acc["mean_m"] < 0.005
