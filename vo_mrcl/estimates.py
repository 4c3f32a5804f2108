"""What every estimator returns: per-robot trajectories in ``world``, with status and counts.

Also the TUM trajectory format (``t x y z qx qy qz qw``, t in seconds with nanosecond
precision) that evo and most SLAM tools read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vo_mrcl.errors import LogError, LogWriteError
from vo_mrcl.geometry import FloatArray, quat_to_yaw, yaw_to_quat

# What an estimator estimated from the data, where it did, in ``Estimates.info``: values a
# user can put in the scenario ([noise], clock offsets, the installation).
ESTIMATED_INFO_KEYS = ("noise_scales", "odometry_noise", "time_offsets", "installation")


@dataclass(frozen=True)
class Trajectory:
    """Planar poses of one robot's base_footprint in ``world``.

    ``stamps_ns`` (N,) int64, strictly increasing; ``poses`` (N, 3) as (x_m, y_m, yaw_rad);
    ``covariances`` (N, 3, 3) of (x, y, yaw) in the world frame, or None.
    """

    robot: str
    stamps_ns: NDArray[np.int64]
    poses: FloatArray
    covariances: FloatArray | None = None
    z_m: float = 0.0

    def __post_init__(self) -> None:
        n = len(self.stamps_ns)
        if self.poses.shape != (n, 3):
            raise ValueError(f"poses must be ({n}, 3), got {self.poses.shape}")
        if self.covariances is not None and self.covariances.shape != (n, 3, 3):
            raise ValueError(f"covariances must be ({n}, 3, 3), got {self.covariances.shape}")
        if n > 1 and np.any(np.diff(self.stamps_ns) <= 0):
            raise ValueError("stamps_ns must be strictly increasing")

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @staticmethod
    def empty(robot: str) -> Trajectory:
        return Trajectory(robot, np.zeros(0, np.int64), np.zeros((0, 3)))


@dataclass
class RobotResult:
    """One robot's estimate. ``status``: ``ok``; ``degraded`` when over some spans
    (``degraded_intervals_ns``) most of its LED observations disagree with the estimate (the
    covariance there covers the disagreement); ``unlocalized`` when nothing tied the robot to
    the LED map (then ``trajectory`` is empty). ``reason`` says why."""

    trajectory: Trajectory
    status: str = "ok"
    reason: str = ""
    observation_times: int = 0  # times the method had to produce an estimate
    unsolved_times: int = 0  # of those, times without an estimate
    rejected_observations: int = 0
    # Times with no LED seen by this robot (for shading in figures): (K, 2) start/end ns.
    no_led_intervals_ns: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros((0, 2), np.int64))
    # Times the estimate disagreed with most LED observations: (K, 2) start/end ns.
    degraded_intervals_ns: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros((0, 2), np.int64))


@dataclass
class Estimates:
    """The result of one method on one log."""

    method: str
    robots: dict[str, RobotResult]
    info: dict[str, Any] = field(default_factory=dict)  # timings, settings, counts


# --- TUM files ---------------------------------------------------------------------------------


def format_tum(trajectory: Trajectory) -> str:
    """TUM text of a trajectory: one ``t x y z qx qy qz qw`` line per pose."""
    if not len(trajectory):
        return ""
    quats = yaw_to_quat(trajectory.poses[:, 2])
    sec, nsec = np.divmod(trajectory.stamps_ns.astype(np.int64), 1_000_000_000)
    z = np.full(len(trajectory), float(trajectory.z_m))
    columns = [trajectory.poses[:, 0], trajectory.poses[:, 1], z, *quats.T]
    # A column of one value (z, qx, qy of a planar pose) goes into the line as its text: the
    # float formatting is most of the time. Plain Python numbers format several times faster
    # than numpy scalars.
    same = [bool(np.all(c.view(np.int64) == c[:1].view(np.int64))) for c in columns]
    line = "%d.%09d " + " ".join(f"{float(c[0]):.9f}" if one else "%.9f"
                                 for c, one in zip(columns, same, strict=True))
    rows = zip(sec.tolist(), nsec.tolist(),
               *(c.tolist() for c, one in zip(columns, same, strict=True) if not one),
               strict=True)
    return "\n".join(line % row for row in rows) + "\n"


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and a rename."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.partial")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, p)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise LogWriteError(f"{p}: cannot write ({err.strerror}); check space and "
                            "permissions") from err


TUM_BLOCK = 4096  # poses formatted at a time: the text of a long run is never held whole


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    """Write a TUM file via a temporary file and a rename, a block of poses at a time."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.partial")
    t = trajectory
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            for start in range(0, len(t), TUM_BLOCK):
                s = slice(start, start + TUM_BLOCK)
                f.write(format_tum(Trajectory(t.robot, t.stamps_ns[s], t.poses[s], None, t.z_m)))
        os.replace(tmp, p)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise LogWriteError(f"{p}: cannot write ({err.strerror}); check space and "
                            "permissions") from err


def read_tum(path: str | Path, robot: str = "") -> Trajectory:
    """Read a TUM file (nanosecond-exact when written by :func:`write_tum`)."""
    p = Path(path)
    stamps: list[int] = []
    poses: list[list[float]] = []
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise LogError(f"{p}: cannot read ({err.strerror})") from err
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        cols = line.split()
        if len(cols) != 8:
            raise LogError(f"{p}:{number}: expected 8 columns (t x y z qx qy qz qw)")
        sec, _, frac = cols[0].partition(".")
        stamps.append(int(sec) * 1_000_000_000 + int((frac + "000000000")[:9]))
        vals = [float(c) for c in cols[1:]]
        poses.append([vals[0], vals[1], float(quat_to_yaw(vals[3:7]))])
    return Trajectory(robot or p.stem, np.asarray(stamps, np.int64),
                      np.asarray(poses, float).reshape(-1, 3))
