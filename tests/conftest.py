"""Fixtures several test files share: the paper's scenario and a short simulated log of it
(each made once per session; tests read them, never change them). Paths and the tiny-log
writer that module-level code needs too are in shared.py."""

from __future__ import annotations

from pathlib import Path

import pytest
from shared import PAPER_SCENARIO

from vo_mrcl.scenario import Scenario, load_scenario


@pytest.fixture(scope="session")
def paper() -> Scenario:
    """graphs/paper_two_robot.toml parsed (frozen, so sharing it is safe)."""
    return load_scenario(PAPER_SCENARIO)


@pytest.fixture(scope="session")
def paper_log(tmp_path_factory: pytest.TempPathFactory, paper: Scenario) -> Path:
    """A 10 s, 2-robot detection-only log of the paper's scenario, seed 3 (robot1 sees LED 3,
    robot2 LED 2, linked by T21)."""
    from vo_mrcl.simulate import simulate

    path = tmp_path_factory.mktemp("paper_log") / "paper_moving_10s.mcap"
    simulate(paper, path, protocol="moving", seed=3, detections_only=True, duration_s=10.0)
    return path
