"""The observations stage: what it keeps, what it counts, and what it refuses."""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np
import pytest
from shared import PAPER_SCENARIO, write_log

from vo_mrcl.errors import LogError
from vo_mrcl.logio import LogReader
from vo_mrcl.observations import LedTable, collect
from vo_mrcl.records import GroundTruth, LedObservation, Odometry
from vo_mrcl.scenario import Scenario, load_scenario


def _led(robot: str, t: int, led_id: int, world=(3.0, 0.8, 2.7), u=1000.0) -> LedObservation:
    return LedObservation(robot, t, led_id, world, (0.1, 0.2, 2.5), u, 700.0, 90.0)


def _collect(path: Path):
    with LogReader(path) as log:
        return collect(log, load_scenario(PAPER_SCENARIO))


def _odometry(robot: str, n: int = 5) -> list[Odometry]:
    return [Odometry(robot, 10**9 + i * 10**8, 0.1 * i, 0.0, 0.01 * i) for i in range(n)]


def test_keeps_valid_observations_and_counts_the_rest(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    records = [*_odometry("robot1"), *_odometry("robot2"),
               _led("robot2", 1_100_000_000, 2),
               _led("robot2", 1_200_000_000, 0, world=(np.nan,) * 3),  # not decoded
               _led("robot2", 1_300_000_000, 9),  # not in the map
               _led("robot2", 1_400_000_000, 2, world=(9.0, 9.0, 2.7)),  # disagrees with map
               _led("robot1", 1_100_000_000, 3, world=(0.0, 1.75, 2.7), u=np.nan),
               GroundTruth("robot1", 10**9, (0.3, 1.6, 0.0), (0.0, 0.0, 0.0, 1.0)),
               GroundTruth("robot1", 2 * 10**9, (0.4, 1.6, 0.0), (0.0, 0.0, 0.0, 1.0))]
    write_log(path, records)
    obs = _collect(path)
    r2 = obs.robots["robot2"]
    assert [o.stamp_ns for o in r2.leds] == [1_100_000_000, 1_400_000_000]
    assert (r2.undecoded, r2.unknown_ids, r2.map_mismatch) == (1, 1, 1)
    assert len(r2.frame_stamps_ns) == 4  # every LED message marks a camera frame
    assert any("not in the scenario's map" in w for w in obs.warnings)
    # Observation without pixels but with position_camera is kept (the graph uses it).
    assert len(obs.robots["robot1"].leds) == 1
    assert len(obs.ground_truth["robot1"]) == 2 and "robot2" not in obs.ground_truth
    # Rolling shutter: the LED centre at row 700 was exposed 700 rows + half the exposure later.
    o = r2.leds[0]
    assert r2.pixel_stamp_ns(o) == o.stamp_ns + round((700 * 1e-5 + 1e-5) * 1e9)


def test_odometry_interpolates_and_handles_duplicates_and_disorder(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    odom = _odometry("robot1", 4)
    write_log(path, [odom[2], odom[0], odom[1], odom[1], odom[3], *_odometry("robot2")])
    track = _collect(path).robots["robot1"].odometry
    assert list(track.stamps_ns) == [o.stamp_ns for o in odom]
    np.testing.assert_allclose(track.pose_at([1_050_000_000])[0], [0.05, 0.0, 0.005])


def test_missing_odometry_topic_names_it_and_lists_what_is_there(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_log(path, [*_odometry("robot1"), _led("robot2", 10**9, 2)])
    with pytest.raises(LogError) as info:
        _collect(path)
    message = str(info.value)
    assert "/robot2/odom is missing" in message and "/robot2/led" in message
    assert "\n" not in message


def test_robot_in_log_but_not_in_scenario_is_a_warning(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_log(path, [*_odometry("robot1"), *_odometry("robot2"), *_odometry("intruder")])
    obs = _collect(path)
    assert set(obs.robots) == {"robot1", "robot2"}
    assert any("intruder" in w for w in obs.warnings)


def test_non_finite_odometry_is_an_error_naming_topic_and_time(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    bad = Odometry("robot1", 1_250_000_000, np.nan, 0.0, 0.0)
    write_log(path, [*_odometry("robot1"), bad, *_odometry("robot2")])
    with pytest.raises(LogError, match=r"/robot1/odom at 1250000000 ns: non-finite"):
        _collect(path)


def test_camera_info_and_tf_static_must_agree_with_the_scenario(tmp_path: Path,
                                                               paper: Scenario) -> None:
    from vo_mrcl.records import CameraInfo, StaticTransform

    cam = paper.robots[0].camera
    good_k = tuple(cam.K.ravel())
    good = [CameraInfo("robot1", 10**9, 2048, 1536, good_k, (0.0,) * 5),
            StaticTransform(10**9, "robot1/base_footprint", "robot1/camera_optical",
                            cam.translation_base_camera_m, cam.quat_base_camera_xyzw)]
    path = tmp_path / "good.mcap"
    write_log(path, [*_odometry("robot1"), *_odometry("robot2"), *good])
    assert set(_collect(path).robots) == {"robot1", "robot2"}

    bad_k = (2600.0, *good_k[1:])
    path = tmp_path / "bad_k.mcap"
    write_log(path, [*_odometry("robot1"), *_odometry("robot2"),
                  CameraInfo("robot1", 10**9, 2048, 1536, bad_k, (0.0,) * 5)])
    with pytest.raises(LogError, match=r"/robot1/camera/camera_info: k = .* disagrees"):
        _collect(path)

    path = tmp_path / "bad_tf.mcap"
    write_log(path, [*_odometry("robot1"), *_odometry("robot2"),
                  StaticTransform(10**9, "robot1/base_footprint", "robot1/camera_optical",
                                  (0.0, 0.05, 0.2), cam.quat_base_camera_xyzw)])
    with pytest.raises(LogError, match=r"/tf_static: .* 50.0 mm"):
        _collect(path)
    # A scenario whose extrinsic has a sigma (calibrated) may differ from the recording's.
    calibrated = dataclasses.replace(paper, robots=(dataclasses.replace(
        paper.robots[0], camera=dataclasses.replace(cam, extrinsic_sigma=(0.01, 0.01, 0.0, 0.0))),
        *paper.robots[1:]))
    with LogReader(path) as log:
        obs = collect(log, calibrated)
    assert [w for w in obs.warnings if "/tf_static" in w and "50.0 mm" in w and "calibrated" in w]


def test_out_of_range_values_are_cleared_or_dropped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    t = 1_100_000_000
    good_cov = (4.0, 0.5, 0.5, 4.0)
    records = [
        *_odometry("robot1"), *_odometry("robot2"),
        # v far outside the image: its rolling-shutter time would be 116 days late.
        LedObservation("robot2", t, 2, (3.0, 0.8, 2.7), (0.1, 0.2, 2.5), 1000.0, 1e12, 90.0,
                       good_cov),
        # pixels outside and the LED behind the camera: nothing usable.
        LedObservation("robot2", t + 1, 2, (3.0, 0.8, 2.7), (0.1, 0.2, -2.5), -1e9, 700.0),
        # covariances that are no covariances, a radius of no disk.
        LedObservation("robot2", t + 2, 2, (3.0, 0.8, 2.7), (0.1, 0.2, 2.5), 1000.0, 700.0,
                       1e-300, (-1.0, 0.0, 0.0, 1.0), (np.nan,) + (0.0,) * 8),
        LedObservation("robot2", t + 3, 2, (3.0, 0.8, 2.7), (0.1, 0.2, 2.5), 1000.0, 700.0,
                       0.0, (1.0, 2.0, 0.0, 1.0), (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)),
    ]
    write_log(path, records)
    obs = _collect(path)
    r2 = obs.robots["robot2"]
    assert [o.stamp_ns for o in r2.leds] == [t, t + 2, t + 3] and r2.non_finite == 1
    far, bad_cov, asym = r2.leds
    assert np.isnan(far.u) and np.isnan(far.v) and not far.has_pixels
    assert far.pixel_covariance == good_cov  # kept: it is a valid covariance
    assert r2.pixel_stamp_ns(far) == t + 10_000  # half the exposure, no row time
    assert bad_cov.pixel_covariance == (0.0,) * 4 and bad_cov.position_covariance == (0.0,) * 9
    assert np.isnan(bad_cov.radius_px) and np.isnan(asym.radius_px)
    assert asym.pixel_covariance == (0.0,) * 4  # not symmetric
    assert asym.position_covariance == (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)
    assert r2.bad_covariance == 3
    assert any("3 covariances are not finite and positive definite" in w for w in obs.warnings)
    assert any("/robot2/led: 1 observations have neither" in w for w in obs.warnings)


def test_odometry_that_jumps_between_two_tracks_is_an_error(tmp_path: Path) -> None:
    # A clock reset in a log whose log time is the header stamp: the reader sorts the two
    # tracks into each other (here the robot had driven 5 m before its clock went back).
    path = tmp_path / "log.mcap"
    before = [Odometry("robot1", 10**9 + i * 10**8, 0.01 * i, 0.0, 0.0) for i in range(10)]
    after = [Odometry("robot1", 10**9 + 5 * 10**7 + i * 10**8, 5.0 + 0.01 * i, 0.0, 0.0)
             for i in range(10)]
    write_log(path, [*before, *after, *_odometry("robot2")])
    with pytest.raises(LogError, match=r"/robot1/odom: the pose jumps 5.00 m in 0.050 s at "
                                       r"1050000000 ns: a clock reset or an odometry reset"):
        _collect(path)
    # A fast but plausible robot (2 m/s) is not a jump.
    path = tmp_path / "fast.mcap"
    write_log(path, [*[Odometry("robot1", 10**9 + i * 10**8, 0.2 * i, 0.0, 0.0)
                    for i in range(20)], *_odometry("robot2")])
    assert len(_collect(path).robots["robot1"].odometry.stamps_ns) == 20


def _bits(value: object) -> object:
    """Floats (also inside tuples) as their 8 bytes: NaN == NaN, -0.0 != 0.0."""
    if isinstance(value, tuple):
        return tuple(_bits(v) for v in value)
    if isinstance(value, float):
        return struct.pack("<d", value)
    return (type(value), value)


def _same(a: LedObservation, b: LedObservation) -> bool:
    return all(_bits(getattr(a, f.name)) == _bits(getattr(b, f.name))
               for f in dataclasses.fields(LedObservation))


def _varied_leds() -> list[LedObservation]:
    """Valid observations (nothing for collect() to clear) with every field different."""
    out = []
    for i in range(40):
        t = 1_400_000_000 - (i % 7) * 37_000_000  # out of order, with repeated stamps
        pixels = i % 5 != 0
        u, v = (900.0 + i / 3, 650.0 - i * 0.1) if pixels else (np.nan, np.nan)
        pix_cov = (2.0 + i, 0.25, 0.25, 3.0 + i) if i % 2 else (0.0,) * 4
        pos_cov = ((1e-4, 0.0, 0.0, 0.0, 2e-4, 0.0, 0.0, 0.0, 3e-4 + i * 1e-6) if i % 3
                   else (0.0,) * 9)
        out.append(LedObservation(
            "robot2", t, 2, (3.0 + i * 1e-4, 0.8, 2.7) if i % 4 else (np.nan,) * 3,
            (-0.0 if i == 1 else 0.1 + i / 7, -0.2 - i / 11, 2.5 + i * 1e-15), u, v,
            90.0 + i / 9 if i % 6 else np.nan, pix_cov, pos_cov,
            "robot2/camera_optical" if i % 8 else "robot2/other_frame"))
    return out


def test_led_table_round_trips_every_field_bit_for_bit(tmp_path: Path) -> None:
    path = tmp_path / "log.mcap"
    write_log(path, [*_odometry("robot1"), *_odometry("robot2"), *_varied_leds(),
                  GroundTruth("robot2", 10**9, (0.3, 1.6, 0.0), (0.0, 0.0, 0.1, 0.995)),
                  GroundTruth("robot2", 2 * 10**9, (0.4, 1.7, 0.0), (0.0, 0.0, 0.2, 0.98))])
    with LogReader(path) as log:  # what the reader yields, sorted stably by stamp
        read = [r for r in log.records() if r.robot == "robot2"]
    expected = sorted((r for r in read if isinstance(r, LedObservation)),
                      key=lambda o: o.stamp_ns)
    obs = _collect(path)
    table = obs.robots["robot2"].leds
    assert isinstance(table, LedTable) and len(table) == len(expected) == 40
    assert all(_same(a, b) for a, b in zip(table, expected, strict=True))
    assert all(_same(table[i], expected[i]) for i in range(len(table)))
    assert {o.frame_id for o in table} == {"robot2/camera_optical", "robot2/other_frame"}
    # The columns are the same numbers, for vectorized callers.
    np.testing.assert_array_equal(table.stamps_ns, [o.stamp_ns for o in expected])
    np.testing.assert_array_equal(table.u, [o.u for o in expected])
    np.testing.assert_array_equal(table.position_covariance,
                                  [o.position_covariance for o in expected])
    # Odometry and ground truth columns hold the reader's values bit for bit.
    odom = sorted((r for r in read if isinstance(r, Odometry)), key=lambda o: o.stamp_ns)
    track = obs.robots["robot2"].odometry
    assert track.poses.tobytes() == np.array([[o.x_m, o.y_m, o.yaw_rad] for o in odom]).tobytes()
    gt = [r for r in read if isinstance(r, GroundTruth)]
    assert obs.ground_truth["robot2"].poses.tobytes() == np.array([g.pose for g in gt]).tobytes()
    # The vectorized rolling-shutter times are the per-observation ones.
    r2 = obs.robots["robot2"]
    want = [r2.pixel_stamp_ns(o) for o in table]
    assert r2.pixel_stamps_ns().tolist() == want
    assert dataclasses.replace(r2, leds=list(table)).pixel_stamps_ns().tolist() == want


def test_led_table_is_a_read_only_sequence() -> None:
    leds = sorted(_varied_leds(), key=lambda o: o.stamp_ns)
    table = LedTable.from_observations("robot2", leds)
    assert len(table) == 40 and len(LedTable.from_observations("robot2", [])) == 0
    assert _same(table[-1], leds[-1]) and _same(table[-40], leds[0])
    with pytest.raises(IndexError):
        table[40]
    with pytest.raises(IndexError):
        table[-41]
    part = table[3:30:4]
    assert isinstance(part, LedTable) and len(part) == len(leds[3:30:4])
    assert all(_same(a, b) for a, b in zip(part, leds[3:30:4], strict=True))
    assert all(_same(a, b) for a, b in zip(reversed(table), leds[::-1], strict=True))
    # Equality and `in` compare records as a list would (NaN != NaN: finite ones here).
    finite = LedTable.from_observations("robot2", [_led("robot2", 10**9 + i, 2) for i in range(3)])
    assert finite[1] in finite and finite == finite[:] == list(finite) and finite != finite[1:]
    assert len(table[100:]) == 0 and list(table[100:]) == []
    with pytest.raises(ValueError):
        table.u[0] = 1.0  # the columns are read-only
    with pytest.raises(ValueError, match="robot1"):
        LedTable.from_observations("robot1", leds)


def test_led_table_memory_per_observation_is_bounded() -> None:
    # Issue 7: ~1 KB per LedObservation object; the table's columns must stay small.
    n = 1000
    table = LedTable.from_observations("robot2", [
        LedObservation("robot2", 10**9 + i, 2, (3.0, 0.8, 2.7), (0.1, 0.2, 2.5), 1000.0, 700.0,
                       90.0, frame_id="robot2/camera_optical") for i in range(n)])
    assert table.nbytes / n <= 256
    assert table.frame_ids == ("robot2/camera_optical",)  # one string per table, not per row


def test_covariance_check_agrees_with_eigenvalues() -> None:
    """The per-message PD check (LDL^T pivots) against numpy's eigenvalues, near-singular and
    indefinite matrices included."""
    from vo_mrcl.observations import _valid_covariance

    def reference(values: tuple[float, ...], n: int) -> bool:
        c = np.asarray(values, float)
        if not np.all(np.isfinite(c)):
            return False
        if not np.any(c):
            return True
        c = c.reshape(n, n)
        if not np.allclose(c, c.T, rtol=1e-6, atol=1e-12 * float(np.max(np.abs(c)))):
            return False
        return bool(np.all(np.linalg.eigvalsh(c) > 0))

    rng = np.random.default_rng(7)
    outcomes = set()
    for k in range(4000):
        n = 2 + k % 2
        A = rng.normal(size=(n, n))
        M = [A @ A.T, A + A.T, A, np.outer(A[0], A[0]) + 1e-9 * np.eye(n)][k % 4]
        values = tuple(float(v) for v in M.ravel())
        expected = reference(values, n)
        assert _valid_covariance(values, n) == expected, M
        outcomes.add(expected)
    assert outcomes == {True, False}
    assert _valid_covariance((0.0,) * 9, 3)  # zeros: use the default
    assert not _valid_covariance((1.0, 0.0, 0.0, float("nan")), 2)
    assert not _valid_covariance((1.0, 0.5, 0.4, 1.0), 2)  # not symmetric


def test_pose_columns_read_the_same_as_record_by_record(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Odometry and ground truth decoded a chunk at a time give the arrays of the reading one
    record at a time: small chunks, disorder, duplicates and equal log times across chunks."""
    from vo_mrcl import observations

    path = tmp_path / "log.mcap"
    rng = np.random.default_rng(3)
    odom = [Odometry(r, 10**9 + (i // 2) * 10**7, *(0.001 * i + 1e-4 * rng.normal(size=3)))
            for r in ("robot1", "robot2") for i in range(600)]  # every stamp twice
    truth = [GroundTruth("robot1", 10**9 + i * 10**7, (*rng.normal(size=2), 0.0),
                         tuple(rng.normal(size=4) / 2.0)) for i in range(300)]
    leds = [_led("robot2", 10**9 + i * 10**8, 2) for i in range(30)]
    write_log(path, [*odom[::-1], *truth, *leds], chunk_size=4096)
    seen: list[int] = []
    read_columns = observations._read_columns

    def spy(*args, **kwargs):
        seen.append(1)
        return read_columns(*args, **kwargs)

    monkeypatch.setattr(observations, "_read_columns", spy)
    fast = _collect(path)
    assert seen  # the columns were read (nothing made it fall back)

    def unfit(*args, **kwargs):
        raise observations.PoseColumnsError("test")

    monkeypatch.setattr(observations, "_read_columns", unfit)
    slow = _collect(path)
    for name in ("robot1", "robot2"):
        a, b = fast.robots[name], slow.robots[name]
        np.testing.assert_array_equal(a.odometry.stamps_ns, b.odometry.stamps_ns)
        np.testing.assert_array_equal(a.odometry.poses, b.odometry.poses)
        assert len(a.odometry.stamps_ns) == 300
        assert list(a.leds) == list(b.leds)
    np.testing.assert_array_equal(fast.ground_truth["robot1"].poses,
                                  slow.ground_truth["robot1"].poses)
    assert fast.warnings == slow.warnings


def test_pose_columns_refuse_messages_of_another_layout() -> None:
    """The columnar decoder gives the per-message decoder's values, and None (read them one
    by one) when a message's frame id differs from the first's."""
    from vo_mrcl.cdr import decode_odometry, decode_pose_columns, encode_odometry

    records = [Odometry("robot1", 10**9 + i, 0.5 * i, -0.25 * i, 0.0) for i in range(4)]
    quats = [(0.0, 0.0, np.sin(0.1 * i), np.cos(0.1 * i)) for i in range(4)]
    data = [encode_odometry(r, q) for r, q in zip(records, quats, strict=True)]
    buf = np.frombuffer(b"".join(data), np.uint8)
    starts = np.arange(4) * len(data[0])
    stamps, poses = decode_pose_columns("nav_msgs/Odometry", buf, starts, len(data[0]))
    one = [decode_odometry("robot1", d) for d in data]
    assert stamps.tolist() == [o.stamp_ns for o in one]
    assert poses.tolist() == [[o.x_m, o.y_m, o.yaw_rad] for o in one]
    other = encode_odometry(dataclasses.replace(records[3], robot="robot9"), quats[3])
    buf = np.frombuffer(b"".join([*data[:3], other]), np.uint8)
    assert decode_pose_columns("nav_msgs/Odometry", buf, starts, len(data[0])) is None
