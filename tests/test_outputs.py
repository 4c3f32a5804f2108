"""Output folders: layout, atomic writing, reading back, and interop with evo and rosbags."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import synth_estimates as synth

import vo_mrcl.outputs as outputs
from vo_mrcl.errors import LogError, LogWriteError
from vo_mrcl.estimates import read_tum
from vo_mrcl.logio import LogReader, LogWriter
from vo_mrcl.outputs import (
    UNESTIMATED_VARIANCE,
    covariances_6x6,
    load_output_dir,
    report_from_output_dirs,
    write_output_dir,
)
from vo_mrcl.records import LedObservation, Odometry
from vo_mrcl.report import report_table
from vo_mrcl.schemas import schema_text


@pytest.fixture(scope="module")
def run() -> dict:
    truth = synth.moving_truth(20.0)
    batch = synth.noisy_estimates(truth, "graph-batch", 0.03, seed=1, gap_s=(8.0, 11.0))
    closed = synth.noisy_estimates(truth, "closed-form", 0.05, seed=2, gap_s=(8.0, 11.0),
                                   bias_m=0.02)
    online = synth.noisy_estimates(truth, "graph-online", 0.04, seed=3, gap_s=(8.0, 11.0))
    return {"truth": truth, "batch": batch, "closed": closed, "online": online,
            "scenario": synth.scenario()}


@pytest.fixture(scope="module")
def written(run: dict, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "out"
    write_output_dir(out, [run["batch"], run["closed"]], truth=run["truth"],
                     scenario=run["scenario"], settings={"mode": "smooth", "seed": np.int64(3)},
                     online=run["online"], inputs=[out.parent / "log.mcap"])
    return out


def test_layout(written: Path, run: dict) -> None:
    names = {str(p.relative_to(written)) for p in written.rglob("*") if p.is_file()}
    for expected in ("robot1.tum", "robot2.tum", "estimates.mcap", "report.json",
                     "estimates.json", "scenario.toml", "settings.json", "error_cdf.png",
                     "trajectories.png", "error_over_time.png", "ground_truth/robot1.tum",
                     "ground_truth/full/robot2.tum", "methods/graph-batch/robot1.tum",
                     "methods/closed-form/robot2.tum", "methods/graph-online/robot1.tum",
                     "methods/graph-batch/robot1.truth.tum",
                     "methods/graph-batch/covariances.npz"):
        assert expected in names, expected
    assert not list(written.parent.glob("*.partial-*"))
    assert (written / "scenario.toml").read_text() == run["scenario"].text
    settings = json.loads((written / "settings.json").read_text())
    assert settings["settings"] == {"mode": "smooth", "seed": 3}
    assert settings["graph"]["gate_sigma"] == run["scenario"].graph.gate_sigma
    assert settings["frontend"]["lit_level"] == run["scenario"].frontend.lit_level
    report = json.loads((written / "report.json").read_text())
    assert [m["method"] for m in report["methods"]] == ["graph-batch", "closed-form",
                                                        "graph-online"]
    assert report["figures"] == ["error_cdf.png", "trajectories.png", "error_over_time.png"]
    # the primary's TUM equals the estimate (ns stamps exact)
    est = run["batch"].robots["robot1"].trajectory
    tum = read_tum(written / "robot1.tum")
    np.testing.assert_array_equal(tum.stamps_ns, est.stamps_ns)
    np.testing.assert_allclose(tum.poses, est.poses, atol=2e-9)


def test_load_output_dir_round_trip(written: Path, run: dict) -> None:
    out = load_output_dir(written)
    assert out.primary == "graph-batch" and out.online == "graph-online"
    assert [e.method for e in out.estimates] == ["graph-batch", "closed-form", "graph-online"]
    original = run["closed"].robots["robot2"]
    back = out.estimates[1].robots["robot2"]
    assert back.observation_times == original.observation_times
    assert back.unsolved_times == original.unsolved_times
    assert back.rejected_observations == 3
    np.testing.assert_array_equal(back.no_led_intervals_ns, original.no_led_intervals_ns)
    np.testing.assert_array_equal(back.trajectory.covariances, original.trajectory.covariances)
    assert out.truth is not None and set(out.truth) == {"robot1", "robot2"}
    np.testing.assert_array_equal(out.truth["robot1"].stamps_ns,
                                  run["truth"]["robot1"].stamps_ns)
    assert out.scenario is not None and sorted(out.scenario.leds) == [1, 2, 3]
    assert out.estimates[0].info["array"] == [0, 1, 2]

    # the report rebuilt from the folder alone has the same numbers
    rebuilt = report_table(report_from_output_dirs([written]))
    with_run = json.loads((written / "report.json").read_text())
    assert [row[0] for row in rebuilt.rows][::3] == ["graph-batch", "closed-form",
                                                     "graph-online"]
    rmse = with_run["methods"][0]["robots"]["robot1"]["stats"]["rmse_m"]
    assert rebuilt.rows[0][5] == f"{100 * rmse:.2f}"


def test_report_of_two_folders(written: Path, run: dict, tmp_path: Path) -> None:
    other = tmp_path / "other"
    write_output_dir(other, run["closed"], truth=run["truth"], scenario=run["scenario"],
                     figures=False)
    report = report_from_output_dirs([written, other])
    assert [m.label for m in report.methods] == [
        "out/graph-batch", "out/closed-form", "out/graph-online", "other/closed-form"]
    a, b = report.methods[1].overall, report.methods[3].overall
    assert a.rmse_m == pytest.approx(b.rmse_m, abs=1e-8)  # same estimates, two folders
    with pytest.raises(LogError, match=r"estimates\.json"):
        report_from_output_dirs([tmp_path])


# --- atomic writing --------------------------------------------------------------------------


def test_refuses_existing_and_input(run: dict, tmp_path: Path) -> None:
    out = tmp_path / "out"
    write_output_dir(out, run["batch"], figures=False)
    with pytest.raises(LogWriteError, match="already exists"):
        write_output_dir(out, run["batch"], figures=False)
    (out / "stale.txt").write_text("old")
    write_output_dir(out, run["closed"], overwrite=True, figures=False)
    assert not (out / "stale.txt").exists()
    assert (out / "methods" / "closed-form" / "robot1.tum").exists()
    assert not list(tmp_path.glob("out.*"))  # no partial, no old copy left

    log = tmp_path / "log.mcap"
    log.write_bytes(b"x")
    with pytest.raises(LogWriteError, match="input log"):
        write_output_dir(log, run["batch"], inputs=[log], overwrite=True)
    assert log.read_bytes() == b"x"
    with pytest.raises(LogWriteError, match="contains the input"):
        write_output_dir(tmp_path, run["batch"], inputs=[log], overwrite=True)
    assert log.exists()


def test_failing_writer_leaves_nothing(run: dict, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    def disk_full(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs, "write_estimates_mcap", disk_full)
    out = tmp_path / "out"
    with pytest.raises(LogWriteError, match="No space left"):
        write_output_dir(out, run["batch"], truth=run["truth"], figures=False)
    assert list(tmp_path.iterdir()) == []

    # a failure while replacing keeps the old folder intact
    monkeypatch.undo()
    write_output_dir(out, run["batch"], figures=False)
    monkeypatch.setattr(outputs, "write_estimates_mcap", disk_full)
    with pytest.raises(LogWriteError):
        write_output_dir(out, run["closed"], overwrite=True, figures=False)
    assert (out / "methods" / "graph-batch" / "robot1.tum").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_covariances_6x6() -> None:
    c = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 5.0], [3.0, 5.0, 6.0]])
    both = covariances_6x6(np.stack([c, 2 * c]), 2).reshape(2, 6, 6)
    idx = [0, 1, 5]
    for k, full in enumerate(both):
        np.testing.assert_array_equal(full[np.ix_(idx, idx)], (k + 1) * c)
        assert full[2, 2] == full[3, 3] == full[4, 4] == UNESTIMATED_VARIANCE
        assert full[0, 2] == 0.0 and full[5, 3] == 0.0
    assert covariances_6x6(None, 3).tolist() == [[0.0] * 36] * 3


# --- interop ---------------------------------------------------------------------------------


def test_evo_ape_equals_our_rmse(written: Path) -> None:
    pytest.importorskip("evo", reason="evo is not installed (pip install evo, in the test extra)")
    from evo.core import sync
    from evo.core.metrics import PoseRelation
    from evo.main_ape import ape
    from evo.tools import file_interface

    report = json.loads((written / "report.json").read_text())
    checked = 0
    for m in report["methods"]:
        folder = written / "methods" / m["method"]
        for robot, data in m["robots"].items():
            pairs = [(folder / f"{robot}.truth.tum", folder / f"{robot}.tum")]
            if m["method"] == "graph-batch":  # the top-level files of the primary
                pairs.append((written / "ground_truth" / f"{robot}.tum",
                              written / f"{robot}.tum"))
            for gt, est in pairs:
                ref = file_interface.read_tum_trajectory_file(str(gt))
                traj = file_interface.read_tum_trajectory_file(str(est))
                ref, traj = sync.associate_trajectories(ref, traj)
                result = ape(ref, traj, PoseRelation.translation_part, align=False,
                             correct_scale=False)
                assert result.stats["rmse"] == pytest.approx(data["stats"]["rmse_m"], abs=1e-6)
                assert len(result.np_arrays["error_array"]) == data["stats"]["n"]
                checked += 1
    assert checked == 8


def test_rosbags_reads_estimates_mcap(written: Path, run: dict) -> None:
    from rosbags.highlevel import AnyReader

    est = run["batch"].robots["robot1"].trajectory
    with AnyReader([written / "estimates.mcap"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
        assert counts["/robot1/estimate"] == len(est)
        assert counts["/robot2/estimate_online"] == len(run["online"].robots["robot2"].trajectory)
        assert counts["/closed_form/robot1/estimate"] == len(
            run["closed"].robots["robot1"].trajectory)
        assert counts["/robot1/path"] == counts["/led_map"] == counts["/robot1/truth_path"] == 1
        assert types["/robot1/estimate"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
        assert types["/robot1/path"] == "nav_msgs/msg/Path"
        assert types["/led_map"] == "visualization_msgs/msg/MarkerArray"
        conns = [c for c in reader.connections if c.topic == "/robot1/estimate"]
        first = next(reader.messages(connections=conns))
        msg = reader.deserialize(first[2], first[0].msgtype)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert stamp == est.stamps_ns[0] == first[1]
        assert msg.header.frame_id == "world"
        assert msg.pose.pose.position.x == pytest.approx(est.poses[0, 0], abs=1e-12)
        assert msg.pose.covariance[0] == pytest.approx(est.covariances[0, 0, 0])
        assert msg.pose.covariance[35] == pytest.approx(est.covariances[0, 2, 2])
        assert msg.pose.covariance[14] == UNESTIMATED_VARIANCE
        conns = [c for c in reader.connections if c.topic in ("/robot1/path", "/led_map")]
        for conn, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/robot1/path":
                assert len(m.poses) == len(est)
                assert m.poses[-1].pose.position.y == pytest.approx(est.poses[-1, 1])
            else:
                disks = [k for k in m.markers if k.type == 3]
                assert sorted(k.id for k in disks) == [1, 2, 3]
                led3 = next(k for k in disks if k.id == 3)
                assert (led3.pose.position.x, led3.pose.position.y) == (0.0, 1.75)
                assert led3.scale.x == pytest.approx(0.18)
    # and times are in order for players
    with LogReader(written / "estimates.mcap") as log:
        times = [m.log_time for _, _, m in log.raw_messages()]
        assert times == sorted(times)
        assert log.scenario_text() == run["scenario"].text


def _stamp(stamp_ns: int) -> dict:
    return {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}


def _pose(x: float, y: float, z: float, q: np.ndarray) -> dict:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}


@pytest.mark.parametrize("frame_id", ["world", "map1", "ab"])
def test_cdr_encoders_match_the_generic_encoder(run: dict, tmp_path: Path, frame_id: str) -> None:
    # estimates.mcap is written by struct-based encoders; mcap_ros2's schema-walking encoder
    # must produce the same bytes from the message dicts (frame ids of three alignments).
    from vo_mrcl.geometry import yaw_to_quat

    traj = run["batch"].robots["robot1"].trajectory
    quats = yaw_to_quat(traj.poses[:, 2])
    poses = [{"header": {"stamp": _stamp(int(t)), "frame_id": frame_id},
              "pose": _pose(float(p[0]), float(p[1]), traj.z_m, q)}
             for t, p, q in zip(traj.stamps_ns, traj.poses, quats, strict=True)]
    end = int(traj.stamps_ns[-1])
    path = tmp_path / "generic.mcap"
    ours = list(outputs.pose_payloads(traj, frame_id))[:3]
    with LogWriter(path) as log:
        log.write_message("/path", "nav_msgs/Path", {
            "header": {"stamp": _stamp(end), "frame_id": frame_id}, "poses": poses}, 1)
        for k in range(3):
            cov = traj.covariances[k:k + 1] if traj.covariances is not None else None
            full = covariances_6x6(cov, 1)[0].tolist()
            log.write_message(f"/pose{k}", "geometry_msgs/PoseWithCovarianceStamped", {
                "header": poses[k]["header"], "pose": {"pose": poses[k]["pose"],
                                                       "covariance": full}}, 1)
    with LogReader(path) as log:
        data = {channel.topic: message.data for _, channel, message in log.raw_messages()}
    assert data["/path"] == outputs.path_payload(traj, frame_id)
    assert len(data["/path"]) > 56 * len(traj) > 0
    assert [data[f"/pose{k}"] for k in range(3)] == ours


def test_our_reader_reads_a_rosbags_log(tmp_path: Path) -> None:
    """A log written by rosbags' own MCAP writer (rosbag2 folder, storage mcap)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(schema_text("vo_mrcl_msgs/LedObservation"),
                                      "vo_mrcl_msgs/msg/LedObservation"))
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Point, Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    Pose, PoseCov = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/PoseWithCovariance"]
    Vec, Twist = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Twist"]
    TwistCov, Odom = T["geometry_msgs/msg/TwistWithCovariance"], T["nav_msgs/msg/Odometry"]
    Led = T["vo_mrcl_msgs/msg/LedObservation"]

    def header(ns: int, frame: str) -> object:
        return Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                      frame_id=frame)

    bag = tmp_path / "bag"
    t0 = 1_700_000_000_123_456_789
    yaw = 0.3
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        odom_c = writer.add_connection("/robot1/odom", Odom.__msgtype__, typestore=store)
        led_c = writer.add_connection("/robot1/led", Led.__msgtype__, typestore=store)
        for k in range(3):
            ns = t0 + k * 100_000_000
            odom = Odom(
                header=header(ns, "robot1/odom"), child_frame_id="robot1/base_footprint",
                pose=PoseCov(pose=Pose(position=Point(x=0.1 * k, y=0.0, z=0.0),
                                       orientation=Quat(x=0.0, y=0.0, z=np.sin(yaw / 2),
                                                        w=np.cos(yaw / 2))),
                             covariance=np.zeros(36)),
                twist=TwistCov(twist=Twist(linear=Vec(x=1.0, y=0.0, z=0.0),
                                           angular=Vec(x=0.0, y=0.0, z=0.2)),
                               covariance=np.zeros(36)))
            writer.write(odom_c, ns, store.serialize_cdr(odom, Odom.__msgtype__))
        led = Led(header=header(t0 + 50_000_000, "robot1/camera_optical"), led_id=3,
                  position_world=Point(x=0.0, y=1.75, z=2.7),
                  position_camera=Point(x=0.1, y=-0.2, z=2.5), u=1100.5, v=600.25, radius=90.0,
                  pixel_covariance=np.array([0.25, 0.0, 0.0, 0.25]),
                  position_covariance=np.zeros(9))
        writer.write(led_c, t0 + 50_000_000, store.serialize_cdr(led, Led.__msgtype__))
    files = list(bag.glob("*.mcap"))
    assert len(files) == 1
    with LogReader(files[0]) as log:
        records = list(log.records())
    odoms = [r for r in records if isinstance(r, Odometry)]
    leds = [r for r in records if isinstance(r, LedObservation)]
    assert [r.stamp_ns for r in records] == [t0, t0 + 50_000_000, t0 + 100_000_000,
                                             t0 + 200_000_000]
    assert [o.x_m for o in odoms] == pytest.approx([0.0, 0.1, 0.2])
    assert odoms[1].yaw_rad == pytest.approx(yaw)
    assert odoms[2].v_mps == 1.0 and odoms[2].w_radps == pytest.approx(0.2)
    (obs,) = leds
    assert obs.robot == "robot1" and obs.led_id == 3
    assert obs.position_world_m == (0.0, 1.75, 2.7)
    assert (obs.u, obs.v, obs.radius_px) == (1100.5, 600.25, 90.0)
    assert obs.pixel_covariance == (0.25, 0.0, 0.0, 0.25)


def test_foxglove_layout_names_our_topics(written: Path) -> None:
    layout_path = Path(__file__).resolve().parents[1] / "tools" / "foxglove_layout.json"
    layout = json.loads(layout_path.read_text())
    panels = layout["configById"]
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert layout["layout"]["first"] in panels and layout["layout"]["second"] in panels
    with LogReader(written / "estimates.mcap") as log:
        topics = {t.topic for t in log.topics()}
    for topic in three_d["topics"]:
        assert topic in topics, f"layout shows {topic}, which estimates.mcap does not have"
    assert {"/led_map", "/robot1/path", "/robot1/estimate"} <= set(three_d["topics"])


def test_unlocalized_robot_round_trip(run: dict, tmp_path: Path) -> None:
    from vo_mrcl.estimates import Estimates, RobotResult, Trajectory

    est = Estimates("closed-form", {
        "robot1": run["batch"].robots["robot1"],
        "robot2": RobotResult(Trajectory.empty("robot2"), status="unlocalized",
                              reason="robot2 saw no LED", observation_times=0)})
    out = tmp_path / "out"
    write_output_dir(out, est, truth=run["truth"], scenario=run["scenario"], figures=False)
    assert (out / "robot2.tum").read_text() == ""
    back = load_output_dir(out).estimates[0].robots["robot2"]
    assert back.status == "unlocalized" and back.reason == "robot2 saw no LED"
    assert len(back.trajectory) == 0
    rows = report_table(report_from_output_dirs([out])).rows
    assert rows[1][1] == "robot2" and rows[1][-1] == "unlocalized: robot2 saw no LED"


def test_tum_lines_are_the_printf_of_every_column() -> None:
    """Each line is ``t x y z qx qy qz qw`` with nine decimals, constant columns (z, qx, qy)
    and the signs of zeros included; it reads back nanosecond-exact."""
    from vo_mrcl.estimates import Trajectory, format_tum

    stamps = np.array([1_000_000_007, 2_500_000_000, 3_000_000_001])
    poses = np.array([[1.25, -0.5, 0.0], [1.25, 0.125, np.pi / 2], [1.25, -0.0, -0.0]])
    text = format_tum(Trajectory("r", stamps, poses, z_m=-0.0))
    rows = []
    for t, (x, y, yaw) in zip(stamps.tolist(), poses.tolist(), strict=True):
        q = (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2))
        rows.append(f"{t // 10**9}.{t % 10**9:09d} "
                    + " ".join(f"{v:.9f}" for v in (x, y, -0.0, *q)))
    assert text == "\n".join(rows) + "\n"
    assert " -0.000000000 " in text.splitlines()[2]


def test_tum_round_trip_keeps_stamps_exact(tmp_path: Path) -> None:
    from vo_mrcl.estimates import Trajectory, write_tum

    stamps = np.array([1_000_000_007, 2_500_000_000, 3_000_000_001])
    poses = np.array([[1.0, 2.0, 0.1], [1.5, 2.5, -3.0], [2.0, 3.0, 3.1]])
    write_tum(tmp_path / "r.tum", Trajectory("r", stamps, poses))
    back = read_tum(tmp_path / "r.tum")
    np.testing.assert_array_equal(back.stamps_ns, stamps)
    np.testing.assert_allclose(back.poses, poses, atol=1e-9)
