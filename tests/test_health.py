"""The degraded status: an estimate that stops agreeing with its LED observations is not "ok".

By hand on synthetic accept/reject sequences, then on generated logs: where one robot's LEDs
report the wrong LED for a while, the batch reports that robot degraded over that span with a
covariance that covers its error; the filters never report it ok far from the truth; clean logs
are never degraded.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vo_mrcl import health
from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import smooth_graph
from vo_mrcl.ekf import solve_ekf
from vo_mrcl.health import disagreement_spans
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import Observations
from vo_mrcl.streaming import run_online

S = 1_000_000_000


def test_a_rejected_stretch_is_one_span_with_its_windows() -> None:
    t = np.arange(0, 600) * S // 10  # 60 s at 10 Hz
    accepted = ~((t >= 20 * S) & (t < 35 * S))
    spans = disagreement_spans(t, accepted, window_s=10.0)
    assert spans.shape == (1, 2)
    # Observations from just after 20 s to just before 35 s have most of their +-5 s window
    # rejected; the span is their windows.
    assert 14.9 * S <= spans[0, 0] <= 15.2 * S
    assert 39.8 * S <= spans[0, 1] <= 40.1 * S


def test_no_span_when_rejections_are_few_or_observations_sparse() -> None:
    t = np.arange(0, 600) * S // 10
    every_third = np.arange(600) % 3 != 0  # a third rejected everywhere
    assert len(disagreement_spans(t, every_third)) == 0
    sparse = np.arange(0, 60) * S  # 1 Hz: a +-5 s window holds at most 11 observations
    assert len(disagreement_spans(sparse, np.zeros(60, bool), min_observations=12)) == 0
    assert len(disagreement_spans(np.zeros(0, np.int64), np.zeros(0, bool))) == 0


def test_two_stretches_far_apart_are_two_spans() -> None:
    t = np.arange(0, 1200) * S // 10
    accepted = ~(((t >= 10 * S) & (t < 20 * S)) | ((t >= 80 * S) & (t < 95 * S)))
    spans = disagreement_spans(t, accepted)
    assert len(spans) == 2 and spans[0, 1] < spans[1, 0]


def wrong_ids_between(obs: Observations, robot: str, start_s: float, end_s: float
                      ) -> Observations:
    """``robot``'s LED observations between the times claim another LED of the map."""
    ro = obs.robots[robot]
    t0 = ro.odometry.stamps_ns[0]
    ids = sorted(obs.scenario.leds)
    leds = []
    for o in ro.leds:
        if start_s * S <= o.stamp_ns - t0 < end_s * S:
            other = ids[(ids.index(o.led_id) + 1) % len(ids)]
            o = dataclasses.replace(o, led_id=other)
        leds.append(o)
    return dataclasses.replace(obs, robots={**obs.robots,
                                            robot: dataclasses.replace(ro, leds=leds)})


@pytest.fixture(scope="module")
def clean() -> Observations:
    sc = gs.scenario(2)
    return gs.simulate(sc, gs.moving_paths(2, 60.0, seed=2), seed=2)


def _span_check(res, truth, t0: int, start_s: float, end_s: float) -> None:
    assert res.status == "degraded", res.reason
    assert "disagree" in res.reason
    spans = (res.degraded_intervals_ns - t0) / S
    assert any(a <= start_s and b >= end_s for a, b in spans), spans
    # Inside the span the covariance covers the error (the estimate may follow the wrong LED);
    # outside it stays small.
    traj = res.trajectory
    inside = (traj.stamps_ns - t0 > (start_s + 3) * S) & (traj.stamps_ns - t0 < (end_s - 3) * S)
    sd = np.sqrt(traj.covariances[:, 0, 0] + traj.covariances[:, 1, 1])
    e = pose_errors(traj, truth).horizontal_m
    assert np.all(sd[inside] > 0.5 * e[inside]), (sd[inside].min(), e[inside].max())
    outside = np.ones(len(traj), bool)
    for a, b in res.degraded_intervals_ns:
        outside &= (traj.stamps_ns < a) | (traj.stamps_ns > b)
    assert np.median(sd[inside]) > 0.5 > np.median(sd[outside])


def test_wrong_ids_for_a_while_make_the_batch_robot_degraded(clean: Observations) -> None:
    # 20 s of robot2's LEDs claim the next LED of the map (2-3 m away): the graph follows them
    # for part of the time, so the spans must cover the whole stretch and its error.
    bad = wrong_ids_between(clean, "robot2", 20.0, 40.0)
    est = smooth_graph(bad)
    t0 = bad.robots["robot2"].odometry.stamps_ns[0]
    _span_check(est.robots["robot2"], bad.ground_truth["robot2"], t0, 20.0, 40.0)
    assert est.robots["robot1"].status == "ok", est.robots["robot1"].reason
    # Outside its degraded spans every robot's estimate is right.
    for name, res in est.robots.items():
        e = pose_errors(res.trajectory, bad.ground_truth[name])
        outside = np.ones(len(e.stamps_ns), bool)
        for a, b in res.degraded_intervals_ns:
            outside &= (e.stamps_ns < a) | (e.stamps_ns > b)
        assert e.horizontal_m[outside].max() < 0.1, (name, e.horizontal_m[outside].max())


@pytest.mark.parametrize("method", ["ekf", "online"])
def test_filters_report_a_robot_whose_leds_never_agree(clean: Observations, method: str
                                                       ) -> None:
    # From 10 s on, every LED robot2 reports is the wrong one: its LEDs agreed before, so the
    # filters re-localize it at most once per loss; the robot is never "ok" far from the truth.
    bad = wrong_ids_between(clean, "robot2", 10.0, 1e9)
    est = solve_ekf(bad) if method == "ekf" else run_online(bad, fixed_lag_s=3.0).smoothed
    for name, res in est.robots.items():
        e = pose_errors(res.trajectory, bad.ground_truth[name])
        if res.status == "ok":
            assert e.horizontal_m.max() < 0.1, (method, name, e.horizontal_m.max())
        # It only ever sees its own LED (under the wrong id) again: no LED elsewhere confirms
        # the re-localization, so the span lasts to the end and covers every wrong estimate.
        outside = np.ones(len(e.stamps_ns), bool)
        for a, b in res.degraded_intervals_ns:
            outside &= (e.stamps_ns < a) | (e.stamps_ns > b)
        assert e.horizontal_m[outside].max() < 0.1, (method, name)
    assert est.robots["robot1"].status == "ok"
    r2 = est.robots["robot2"]
    assert r2.degraded_intervals_ns[:, 1].max() == r2.trajectory.stamps_ns[-1], r2.reason


@pytest.mark.parametrize("seed", [0, 1, 3, 4])
def test_clean_logs_are_never_degraded(seed: int) -> None:
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=seed), seed=seed, dropout_fraction=0.3)
    for est in (smooth_graph(obs, covariances=False), solve_ekf(obs)):
        assert {r.status for r in est.robots.values()} == {"ok"}, est.method


@pytest.mark.parametrize("seed", [7, 8, 9])
def test_the_smoother_is_never_worse_than_the_filter(seed: int) -> None:
    # The same data, in time order or all at once: the batch graph's mean error is at most the
    # online filter's (what was known at each time), robot by robot.
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=seed), seed=seed, dropout_fraction=0.3,
                      wheel_errors=[(0.01, -0.005), (-0.004, 0.008)])
    batch = smooth_graph(obs, covariances=False)
    filtered = run_online(obs, fixed_lag_s=3.0, covariances=False).filtered
    for name in obs.robots:
        b = pose_errors(batch.robots[name].trajectory, obs.ground_truth[name]).horizontal_m
        f = pose_errors(filtered.robots[name].trajectory, obs.ground_truth[name]).horizontal_m
        assert b.mean() <= f.mean(), (name, b.mean(), f.mean())


def test_degraded_intervals_are_the_union_of_overlapping_spans() -> None:
    s = 1_000_000_000
    spans = np.array([[20 * s, 21 * s], [0, 10 * s], [5 * s, 12 * s], [20 * s, 20 * s]])
    np.testing.assert_array_equal(health.union_of(spans), [[0, 12 * s], [20 * s, 21 * s]])
    assert health.union_of(np.zeros((0, 2), np.int64)).shape == (0, 2)
