"""tools/eval_mrclam.py: dead reckoning and scoring on known numbers, and a short real-data run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shared import SHARED_DATA
from tool_modules import load_tool

from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
from vo_mrcl.geometry import se2_between, se2_compose
from vo_mrcl.observations import Observations, OdometryTrack, RobotObservations

REAL_DATA = SHARED_DATA / "mrclam6"


def _observations():
    from vo_mrcl import observation_sim as gs

    sc = gs.scenario(1)
    t = 1_000_000_000 + np.arange(0, 2001) * 10_000_000  # 20 s at 100 Hz
    s = np.linspace(0, 1, len(t))
    truth = np.c_[1.0 + 2.0 * s, 0.5 + np.sin(3 * s), 0.3 + 1.5 * s]
    # Odometry: the true motion seen from an odom frame at an arbitrary pose.
    T_odom_world = np.array([-4.0, 2.0, 1.1])
    odom = se2_compose(T_odom_world, truth)
    ro = RobotObservations("robot1", sc.robot("robot1").camera,
                           OdometryTrack("robot1", t, odom), [], t[::10])
    return Observations(sc, {"robot1": ro}, {"robot1": Trajectory("robot1", t, truth)})


def test_dead_reckoning_with_exact_odometry_is_the_truth():
    tool = load_tool("eval_mrclam")
    obs = _observations()
    est = tool.dead_reckoning(obs, step=1)
    tr = est.robots["robot1"].trajectory
    np.testing.assert_allclose(tr.poses, obs.ground_truth["robot1"].poses, atol=1e-9)
    stats = tool.score(est, obs)
    assert stats["overall"]["mean_m"] < 1e-9
    assert stats["overall"]["time_coverage"] == pytest.approx(1.0)


def test_score_of_a_known_offset():
    tool = load_tool("eval_mrclam")
    obs = _observations()
    truth = obs.ground_truth["robot1"]
    # Every other second of the log only, 3 cm off in x and 4 cm in y: 5 cm everywhere.
    keep = ((truth.stamps_ns - truth.stamps_ns[0]) // 1_000_000_000) % 2 == 0
    poses = truth.poses[keep] + np.array([0.03, 0.04, 0.0])
    est = Estimates("x", {"robot1": RobotResult(Trajectory("robot1", truth.stamps_ns[keep],
                                                            poses),
                                                observation_times=10, unsolved_times=4)})
    s = tool.score(est, obs)
    ov = s["overall"]
    assert ov["mean_m"] == pytest.approx(0.05)
    assert ov["median_m"] == pytest.approx(0.05)
    assert ov["rmse_m"] == pytest.approx(0.05)
    assert ov["coverage"] == pytest.approx(0.6)
    assert ov["time_coverage"] == pytest.approx(0.5, abs=0.03)
    # The yaw offset of the odometry frame does not matter: between-poses are frame-free.
    assert np.allclose(se2_between(truth.poses[:-1], truth.poses[1:])[:, 2],
                       np.diff(truth.poses[:, 2]))


@pytest.mark.skipif(not REAL_DATA.is_dir(), reason=f"MRCLAM Dataset 6 not found at {REAL_DATA}")
def test_real_data_short_run(tmp_path):
    tool = load_tool("eval_mrclam")
    rc = tool.main(["--data", str(REAL_DATA), "--out", str(tmp_path), "--duration", "20",
                    "--variants", "all", "--methods", "dead-reckoning,ekf,closed-form"])
    assert rc == 0
    R = json.loads((tmp_path / "mrclam_eval.json").read_text())
    methods = R["variants"]["all"]["methods"]
    assert set(methods) == {"dead-reckoning", "ekf", "closed-form"}
    for m in methods.values():
        assert set(m["score"]["robots"]) == {f"robot{k}" for k in range(1, 6)}
    # Over 20 s the EKF with landmarks stays within a metre of Vicon.
    assert methods["ekf"]["score"]["overall"]["mean_m"] < 1.0
    # One row in the error table and one in the per-robot status table.
    assert (tmp_path / "mrclam_eval.md").read_text().count("| ekf |") == 2
    ekf = methods["ekf"]["score"]["robots"]
    assert all(r["nees_per_dof"] is None or r["nees_per_dof"] > 0 for r in ekf.values())


def test_missing_data_is_a_one_line_error(tmp_path, capsys):
    tool = load_tool("eval_mrclam")
    assert tool.main(["--data", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err

