"""The streaming estimator: one message at a time from a log, out-of-order and late messages,
robots that join late and fall silent, bounded memory, and the log_time / header.stamp check."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vo_mrcl import observation_sim as gs
from vo_mrcl import streaming
from vo_mrcl.estimates import Estimates, Trajectory
from vo_mrcl.geometry import interpolate_se2, yaw_to_quat
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.metrics import pose_errors
from vo_mrcl.observations import collect
from vo_mrcl.pipeline import stream_log
from vo_mrcl.records import GroundTruth, LedObservation, Odometry
from vo_mrcl.scenario import with_settings
from vo_mrcl.streaming import (
    OnlineRecorder,
    StreamingEstimator,
    replay_records,
    run_online,
    run_streaming,
)

LAG_S = 5.0


@pytest.fixture(scope="module")
def sim():
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=3), seed=3, wheel_noise=0.001)
    return sc, obs


def _truth_records(obs) -> list[GroundTruth]:
    out = []
    for name, traj in obs.ground_truth.items():
        for t, (x, y, yaw) in zip(traj.stamps_ns.tolist(), traj.poses.tolist(), strict=True):
            out.append(GroundTruth(name, t, (x, y, 0.0), tuple(yaw_to_quat(yaw).tolist())))
    return out


def _write(path: Path, obs, log_offset_ns: int = 0) -> Path:
    """The observations as a log; ``log_offset_ns`` is added to every log_time."""
    records = sorted([*replay_records(obs), *_truth_records(obs)],
                     key=lambda r: (r.stamp_ns, not isinstance(r, LedObservation)))
    with LogWriter(path) as log:
        for record in records:
            if log_offset_ns:
                from vo_mrcl.cdr import encode_led, encode_odometry, encode_pose_stamped

                short, data = (
                    ("nav_msgs/Odometry", encode_odometry(record, tuple(
                        yaw_to_quat(record.yaw_rad)))) if isinstance(record, Odometry) else
                    ("vo_mrcl_msgs/LedObservation", encode_led(record))
                    if isinstance(record, LedObservation) else
                    ("geometry_msgs/PoseStamped", encode_pose_stamped(record)))
                topic = {Odometry: "odom", LedObservation: "led",
                         GroundTruth: "ground_truth"}[type(record)]
                _write_at(log, f"/{record.robot}/{topic}", short, data,
                          record.stamp_ns + log_offset_ns)
            else:
                log.write(record)
    return path


def _write_at(log: LogWriter, topic: str, short: str, data: bytes, log_time_ns: int) -> None:
    """A message whose log_time is not its header stamp (a recorder's clock)."""
    inner = log._writer._writer
    channel = log._fast_channels.get(topic)
    if channel is None:
        channel = log._fast_channels[topic] = inner.register_channel(
            topic, "cdr", log._schema(short).id)
    inner.add_message(channel, log_time_ns, data, log_time_ns)


def _run(sc, records, **kw) -> tuple[Estimates, Estimates, StreamingEstimator]:
    est = StreamingEstimator(sc, fixed_lag_s=kw.pop("fixed_lag_s", LAG_S), **kw)
    rec = OnlineRecorder(est)
    for r in records:
        est.add(r)
        rec.take(est.take_outputs())
    est.finish()
    rec.take(est.take_outputs())
    smoothed, filtered = rec.estimates()
    return smoothed, filtered, est


def _traj(est: Estimates, name: str) -> Trajectory:
    return est.robots[name].trajectory


def _mean_cm(est: Estimates, obs, name: str) -> float:
    return float(pose_errors(_traj(est, name), obs.ground_truth[name]).horizontal_m.mean() * 100)


def test_one_message_at_a_time_from_a_log_is_the_replay(sim, tmp_path: Path) -> None:
    sc, obs = sim
    path = _write(tmp_path / "run.mcap", obs)
    with LogReader(path) as log:
        from_log, _, est = _run(sc, log.records(kinds={Odometry, LedObservation}))
    replay, _ = run_streaming(dataclasses.replace(
        obs, scenario=with_settings(sc, online={"fixed_lag_s": LAG_S})))
    for name in ("robot1", "robot2"):
        a, b = _traj(from_log, name), _traj(replay, name)
        np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns)
        # The same up to the log's rounding (yaw goes through a quaternion).
        np.testing.assert_allclose(a.poses, b.poses, rtol=0, atol=1e-6)
        assert _mean_cm(from_log, obs, name) < 1.0
        e = est.estimate(name)
        assert e.status == "ok" and e.stamp_ns == obs.robots[name].odometry.end_ns
        assert np.all(np.linalg.eigvalsh(e.covariance) > 0)
        truth = interpolate_se2(obs.ground_truth[name].stamps_ns, obs.ground_truth[name].poses,
                                np.array([e.stamp_ns]))[0]
        assert np.hypot(e.x_m - truth[0], e.y_m - truth[1]) < 0.05
    assert est.info()["late_dropped"] == {}


@pytest.mark.parametrize("lag_s", [LAG_S, 0.0])
def test_run_online_is_the_estimator_fed_by_hand(sim, lag_s: float) -> None:
    # run_online is a replay through StreamingEstimator and nothing else: fed the same records
    # by hand (calibration refits applied where they start, as a replay does), the estimator
    # gives the same poses, filtered and smoothed, and the same updates.
    sc, obs = sim
    sc = with_settings(sc, online={"calibration_period_s": 10.0})
    obs = dataclasses.replace(obs, scenario=sc)
    seen: list[float] = []
    res = run_online(obs, fixed_lag_s=lag_s, covariances=False, progress=seen.append)
    assert len(seen) > 1 and seen == sorted(seen) and 0.0 <= seen[0] <= seen[-1] <= 1.0
    est = StreamingEstimator(sc, fixed_lag_s=lag_s, refit_after_s=0.0)
    rec = OnlineRecorder(est)
    for record in replay_records(obs):
        est.add(record)
        rec.take(est.take_outputs())
    est.finish()
    rec.take(est.take_outputs())
    smoothed, filtered = rec.estimates()
    assert res.smoothed.info["calibration_refits"] >= 3
    for name in ("robot1", "robot2"):
        for a, b in ((res.smoothed, smoothed), (res.filtered, filtered)):
            np.testing.assert_array_equal(_traj(a, name).stamps_ns, _traj(b, name).stamps_ns)
            np.testing.assert_array_equal(_traj(a, name).poses, _traj(b, name).poses)
        assert _mean_cm(res.smoothed, obs, name) < 1.0
    np.testing.assert_array_equal(res.update_stamps_ns, np.asarray(est.update_stamps_ns))
    assert len(res.latencies_s) == len(est.latencies_s) == est.info()["updates"]


def _delayed(records: list, delay_ns: int, every: int = 1) -> tuple[list, int]:
    """The records with every ``every``-th LED observation arriving ``delay_ns`` late (after
    the messages stamped up to that much newer); and how many were moved."""
    moved = []
    out = []
    k = n = 0
    end_ns = records[-1].stamp_ns
    for r in records:
        if isinstance(r, LedObservation) and r.stamp_ns + delay_ns <= end_ns:
            k += 1
            if k % every == 0:
                moved.append((r.stamp_ns + delay_ns, r))
                n += 1
                continue
        while moved and moved[0][0] <= r.stamp_ns:
            out.append(moved.pop(0)[1])
        out.append(r)
    return out, n


def test_out_of_order_within_the_latency_is_in_order(sim) -> None:
    sc, obs = sim
    records = list(replay_records(obs))
    shuffled, n = _delayed(records, 200_000_000)
    assert n > 100 and shuffled != records
    a, fa, _ = _run(sc, records)
    b, fb, est = _run(sc, shuffled, max_latency_s=0.3)
    for name in ("robot1", "robot2"):
        np.testing.assert_array_equal(_traj(a, name).poses, _traj(b, name).poses)
        np.testing.assert_array_equal(_traj(fa, name).poses, _traj(fb, name).poses)
    assert est.info()["late_dropped"] == {}


def test_later_than_the_latency_is_dropped_and_counted(sim) -> None:
    sc, obs = sim
    records = list(replay_records(obs))
    shuffled, n = _delayed(records, 1_000_000_000, every=5)
    smoothed, _, est = _run(sc, shuffled, max_latency_s=0.3)
    late = est.info()["late_dropped"]
    assert sum(late.values()) == n and set(late) == {"/robot1/led", "/robot2/led"}
    assert any("dropped" in w and "/robot1/led" in w for w in est.warnings("run.mcap"))
    for name in ("robot1", "robot2"):
        assert _mean_cm(smoothed, obs, name) < 1.5


def test_a_robot_joins_late_falls_silent_and_comes_back() -> None:
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 60.0, seed=5), seed=5, wheel_noise=0.001)
    t0 = obs.start_ns
    join, quiet = t0 + 20_000_000_000, (t0 + 35_000_000_000, t0 + 45_000_000_000)

    def kept(r) -> bool:
        return r.robot != "robot2" or (r.stamp_ns >= join and not
                                       quiet[0] <= r.stamp_ns < quiet[1])

    est = StreamingEstimator(sc, fixed_lag_s=3.0)  # robot1's first pose is long gone at 20 s
    rec = OnlineRecorder(est)
    status: dict[str, list[tuple[int, str, int]]] = {"robot2": []}
    for r in replay_records(obs):
        if not kept(r):
            continue
        est.add(r)
        rec.take(est.take_outputs())
        if isinstance(r, Odometry) and r.robot == "robot1":
            e = est.estimate("robot2")
            status["robot2"].append((r.stamp_ns, e.status, e.stamp_ns))
    est.finish()
    rec.take(est.take_outputs())
    smoothed, _ = rec.estimates()
    seen = status["robot2"]
    assert all(s == "unlocalized" for t, s, _ in seen if t < join)
    assert all(s == "ok" for t, s, _ in seen if t > join + 2_000_000_000)
    # Silent: its estimate stays where its last odometry left it; then it moves on again.
    during = {stamp for t, _, stamp in seen if quiet[0] + 1_000_000_000 <= t < quiet[1]}
    assert len(during) == 1 and max(during) < quiet[0]
    assert max(stamp for _, _, stamp in seen) > quiet[1] + 10_000_000_000
    t2 = _traj(smoothed, "robot2")
    assert t2.stamps_ns[0] >= join
    # Nothing was heard from it while silent: no pose is made up there.
    assert not np.any((t2.stamps_ns > quiet[0] + 1_000_000_000) & (t2.stamps_ns < quiet[1]))
    for name in ("robot1", "robot2"):
        assert _mean_cm(smoothed, obs, name) < 2.0, name
    after = t2.stamps_ns > quiet[1] + 2_000_000_000
    err = pose_errors(Trajectory("robot2", t2.stamps_ns[after], t2.poses[after]),
                      obs.ground_truth["robot2"]).horizontal_m
    assert err.max() < 0.05


def test_window_and_memory_stay_bounded_on_a_long_log(monkeypatch) -> None:
    monkeypatch.setattr(streaming, "ONLINE_CALIB_WINDOW_S", 10.0)
    sc = gs.scenario(2, online={"calibration_period_s": 5.0})
    obs = gs.simulate(sc, gs.moving_paths(2, 150.0, seed=4), seed=4, wheel_noise=0.001)
    lag_s = 2.0
    est = StreamingEstimator(sc, fixed_lag_s=lag_s)
    kept_max = held_max = 0
    for k, r in enumerate(replay_records(obs)):
        est.add(r)
        est.take_outputs()
        if k % 50 == 0:
            kept_max = max(kept_max, max(len(s.nodes) for s in est.robots.values()))
            held_max = max(held_max, len(est._heap))
    est.finish()
    nodes = sum(s.next_index for s in est.robots.values())
    rate = nodes / 150.0 / 2  # nodes per second per robot
    assert nodes > 2500
    # The window holds 1-1.5 lags of both robots; the recent nodes the calibration window.
    assert est.engine.window_max <= 2 * rate * (1.5 * lag_s + 0.5)
    assert kept_max <= rate * (10.0 + 1.5 * lag_s + 1.0)
    assert held_max <= 2 * 40 * 0.5 + 10  # half a second of messages of both robots
    assert est.info()["calibration_refits"] > 20


def test_log_time_off_the_header_stamps_warns_once(sim, tmp_path: Path) -> None:
    sc, obs = sim
    plain = stream_log(_write(tmp_path / "plain.mcap", obs), sc, LAG_S, 0.5, None)
    shifted = stream_log(_write(tmp_path / "late.mcap", obs, log_offset_ns=500_000_000),
                         sc, LAG_S, 0.5, None)
    assert not [w for w in plain[3] if "header.stamp" in w]
    warned = [w for w in shifted[3] if "header.stamp" in w]
    assert len(warned) == 1 and "+0.500 s" in warned[0] and "late.mcap" in warned[0]
    for name in ("robot1", "robot2"):
        np.testing.assert_array_equal(_traj(plain[0], name).poses, _traj(shifted[0], name).poses)
        assert len(plain[2][name]) == len(obs.ground_truth[name])


def _clock_ahead(sc, obs, robot: str, offset_s: float):
    """The scenario saying ``robot``'s clock runs ``offset_s`` ahead, and the records as that
    robot would stamp them (arriving in the same order)."""
    ahead = dataclasses.replace(sc, robots=tuple(
        dataclasses.replace(r, clock_offset_s=offset_s) if r.name == robot else r
        for r in sc.robots))
    shift = round(offset_s * 1e9)
    records = [dataclasses.replace(r, stamp_ns=r.stamp_ns + shift) if r.robot == robot else r
               for r in replay_records(obs)]
    return ahead, records


def test_a_robots_clock_offset_from_the_scenario_puts_it_on_the_fleet_clock(sim) -> None:
    # robot2's clock runs 0.8 s ahead. With [[robots]] clock_offset_s the estimator moves its
    # stamps back: the estimates of the log without the offset. Without it, robot2's stamps
    # push the reordering watermark ahead and robot1's messages arrive "late" and are lost.
    sc, obs = sim
    ahead, records = _clock_ahead(sc, obs, "robot2", 0.8)
    a, _, _ = _run(sc, list(replay_records(obs)))
    b, _, est = _run(ahead, records)
    for name in ("robot1", "robot2"):
        np.testing.assert_array_equal(_traj(a, name).stamps_ns, _traj(b, name).stamps_ns)
        np.testing.assert_allclose(_traj(a, name).poses, _traj(b, name).poses, atol=1e-9)
    assert est.info()["late_dropped"] == {}
    _, _, blind = _run(sc, records)
    assert sum(blind.info()["late_dropped"].values()) > 100


def test_the_log_reader_puts_a_robots_sensors_on_the_fleet_clock(sim, tmp_path: Path) -> None:
    # The same log read with robot2's clock_offset_s = 0.8: its odometry, LED and frame stamps
    # are 0.8 s earlier, robot1's and the ground truth unchanged.
    sc, obs = sim
    path = _write(tmp_path / "run.mcap", obs)
    ahead, _ = _clock_ahead(sc, obs, "robot2", 0.8)
    with LogReader(path) as log:
        plain = collect(log, sc)
    with LogReader(path) as log:
        moved = collect(log, ahead)
    for name, shift in (("robot1", 0), ("robot2", 800_000_000)):
        p, m = plain.robots[name], moved.robots[name]
        np.testing.assert_array_equal(m.odometry.stamps_ns, p.odometry.stamps_ns - shift)
        np.testing.assert_array_equal(m.leds.stamps_ns, p.leds.stamps_ns - shift)
        np.testing.assert_array_equal(m.frame_stamps_ns, p.frame_stamps_ns - shift)
        np.testing.assert_array_equal(moved.ground_truth[name].stamps_ns,
                                      plain.ground_truth[name].stamps_ns)
    # Replayed, those observations go back on robot2's clock and the estimator takes the
    # offset off once: its nodes are 0.8 s earlier, and nothing arrives late.
    smoothed, _, est = _run(ahead, list(replay_records(moved)))
    assert est.info()["late_dropped"] == {}
    a, _, _ = _run(sc, list(replay_records(plain)))
    np.testing.assert_array_equal(_traj(smoothed, "robot2").stamps_ns,
                                  _traj(a, "robot2").stamps_ns - 800_000_000)
