"""The scenario: LED map, robots, cameras, initial relative poses, noise and settings by stage.

A scenario is a TOML file (format in docs/log-format.md, contract in the project's spec). Loading
validates every key and returns frozen, typed objects; any problem raises
:class:`~vo_mrcl.errors.ScenarioError` with the file, the key and the fix in one line. Unknown keys
are not an error outside the settings tables: they are listed in :attr:`Scenario.warnings` for
the caller to show, as is the one deprecation warning of a flat ``[solver]`` table.

The optional settings tables (``[noise]``, ``[graph]``, ``[online]``, ``[ekf]``,
``[closed_form]``, ``[frontend]``, ``[simulation]``) are flat tables whose keys, defaults and
allowed values are in :mod:`vo_mrcl.settings`. An unknown key there is an error naming its close
match (only a warning in ``[simulation]``, which estimators never read). The keys of an older
``[solver]`` table are read into their stage's table (:data:`vo_mrcl.settings.SOLVER_KEYS`).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np

from vo_mrcl.errors import ScenarioError
from vo_mrcl.geometry import (
    Float4,
    FloatArray,
    distort_normalized,
    float3,
    float4,
    quat_to_rotation,
    quat_to_yaw,
    rigid_matrix,
    undistort_normalized,
)
from vo_mrcl.settings import (
    BOUNDS,
    CASE_INSENSITIVE,
    CHOICES,
    ORDERED,
    SECTIONS,
    SOLVER_KEYS,
    STRICT,
    ClosedFormSettings,
    EkfSettings,
    FrontEndSettings,
    GraphSettings,
    NoiseSettings,
    OnlineSettings,
    SimulationSettings,
)

QUAT_NORM_TOLERANCE = 1e-3  # contract rule 11


# --- typed objects -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """Intrinsics, rolling-shutter timing and mounting of one robot's upward camera."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float]  # k1 k2 p1 p2 (OpenCV order)
    row_time_s: float
    exposure_s: float
    translation_base_camera_m: tuple[float, float, float]  # camera_optical in base_footprint
    quat_base_camera_xyzw: tuple[float, float, float, float]
    # 1-sigma of the mounting as measured by hand: horizontal offset x, y (m, base frame) and
    # tilt roll, pitch (rad, about the base x and y axes); 0 = exact (not estimated).
    extrinsic_sigma: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> FloatArray:
        """Camera matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @functools.cached_property
    def T_base_camera(self) -> FloatArray:
        """Homogeneous (4, 4) pose of ``camera_optical`` in ``base_footprint`` (read-only)."""
        T = rigid_matrix(self.translation_base_camera_m, self.quat_base_camera_xyzw)
        T.setflags(write=False)
        return T

    @property
    def readout_s(self) -> float:
        """Time from the start of row 0 to the start of the last row."""
        return (self.height - 1) * self.row_time_s

    def project(self, p_camera: np.ndarray) -> FloatArray:
        """Pixels (..., 2) of points (..., 3) in the optical frame (z > 0 in front)."""
        p = np.asarray(p_camera, dtype=float)
        xy = p[..., :2] / p[..., 2:3]
        xy = distort_normalized(xy, self.distortion)
        return np.stack([self.fx * xy[..., 0] + self.cx, self.fy * xy[..., 1] + self.cy], axis=-1)

    def normalized(self, uv: np.ndarray) -> FloatArray:
        """Undistorted normalized coordinates (..., 2) of pixels (..., 2): x/z, y/z."""
        px = np.asarray(uv, dtype=float)
        xy = np.stack([(px[..., 0] - self.cx) / self.fx, (px[..., 1] - self.cy) / self.fy], -1)
        return undistort_normalized(xy, self.distortion)


@dataclass(frozen=True)
class Led:
    """One ceiling LED: a horizontal disk modulated by a 50 % square wave."""

    id: int
    position_world_m: tuple[float, float, float]
    radius_m: float
    frequency_hz: float
    position_sigma_m: float = 0.0  # 1-sigma of the surveyed x and y (each); 0 = exact, fixed


@dataclass(frozen=True)
class RelativePose:
    """Pose of a robot's odom frame in its reference robot's odom frame (the paper's T21, Q21)."""

    reference: str
    translation_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    sigma: tuple[float, float, float]  # 1-sigma of x (m), y (m), yaw (rad)

    @property
    def T_ref_odom(self) -> FloatArray:
        """Planar pose (x, y, yaw) of this robot's odom frame in the reference's odom frame."""
        return np.array(
            [self.translation_m[0], self.translation_m[1], float(quat_to_yaw(self.quat_xyzw))]
        )


@dataclass(frozen=True)
class Robot:
    name: str
    camera: Camera
    initial_relative_pose: RelativePose | None = None
    # This robot's clock minus the fleet's (s): its odometry, LED and image stamps are moved back
    # by it before estimation (ground truth, from an external system, is not).
    clock_offset_s: float = 0.0

    @property
    def clock_offset_ns(self) -> int:
        return round(self.clock_offset_s * 1e9)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``robots`` keep the file's order; ``leds`` are keyed by id."""

    source: str
    robots: tuple[Robot, ...]
    leds: Mapping[int, Led]
    noise: NoiseSettings = field(default_factory=NoiseSettings)
    graph: GraphSettings = field(default_factory=GraphSettings)
    online: OnlineSettings = field(default_factory=OnlineSettings)
    ekf: EkfSettings = field(default_factory=EkfSettings)
    closed_form: ClosedFormSettings = field(default_factory=ClosedFormSettings)
    frontend: FrontEndSettings = field(default_factory=FrontEndSettings)
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    text: str = ""
    warnings: tuple[str, ...] = ()

    def robot(self, name: str) -> Robot:
        for robot in self.robots:
            if robot.name == name:
                return robot
        raise ScenarioError(f"{self.source}: no robot named {name!r}; robots are {self.names}")

    @property
    def names(self) -> list[str]:
        return [robot.name for robot in self.robots]


def with_settings(scenario: Scenario, **changes: Mapping[str, Any]) -> Scenario:
    """``scenario`` with some settings replaced, by table: ``with_settings(sc, graph={
    "robust_k": 2.0}, online={"fixed_lag_s": 0.0})``."""
    return dataclasses.replace(scenario, **{
        table: dataclasses.replace(getattr(scenario, table), **values)
        for table, values in changes.items()})


# --- loading -----------------------------------------------------------------------------------


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ScenarioError(f"{p}: no such scenario file; check the path") from err
    except IsADirectoryError as err:
        raise ScenarioError(f"{p}: is a directory; give a scenario .toml file") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{p}: cannot read the scenario ({err}); check the file") from err
    return parse_scenario(text, source=str(p))


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    """Validate scenario TOML ``text``; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{source}: not valid TOML ({err}); fix the syntax") from err
    return _Parser(source).scenario(data, text)


class _Parser:
    """Walks the TOML tree, keeping the key path for messages and collecting warnings."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.warnings: list[str] = []

    def fail(self, key: str, problem: str, fix: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {key}: {problem}; {fix}")

    # -- primitive getters --

    def table(self, data: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
        if key not in data:
            full = _join(where, key)
            raise self.fail(full, "missing table", f"add a [{full}] table")
        value = data[key]
        if not isinstance(value, dict):
            raise self.fail(_join(where, key), "must be a table", "write it as [section]")
        return value

    def get(self, data: Mapping[str, Any], key: str, where: str, kind: type) -> Any:
        if key not in data:
            raise self.fail(_join(where, key), "missing required key", f"add `{key} = ...`")
        return self.check(data[key], _join(where, key), kind)

    def check(self, value: Any, key: str, kind: type) -> Any:
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise self.fail(key, f"must be a number, got {_show(value)}", "give a number")
            if not math.isfinite(value):
                raise self.fail(key, f"must be finite, got {value}", "give a finite number")
            return float(value)
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.fail(key, f"must be an integer, got {_show(value)}", "give an integer")
            return value
        if kind is str:
            if not isinstance(value, str):
                raise self.fail(key, f"must be a string, got {_show(value)}", 'quote it: "..."')
            return value
        if kind is bool:
            if not isinstance(value, bool):
                raise self.fail(key, f"must be true or false, got {_show(value)}",
                                "write true or false")
            return value
        raise TypeError(kind)

    def vector(self, data: Mapping[str, Any], key: str, where: str, n: int) -> tuple[float, ...]:
        if key not in data:
            raise self.fail(_join(where, key), "missing required key", f"add `{key} = [...]`")
        value = data[key]
        full = _join(where, key)
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(full, f"must be a list of {n} numbers, got {_show(value)}",
                            f"give {n} numbers")
        return tuple(self.check(v, f"{full}[{i}]", float) for i, v in enumerate(value))

    def positive(self, value: float, key: str) -> float:
        if value <= 0:
            raise self.fail(key, f"must be > 0, got {value}", "give a positive value")
        return value

    def quaternion(self, data: Mapping[str, Any], key: str, where: str) -> Float4:
        q = np.array(self.vector(data, key, where, 4))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            raise self.fail(_join(where, key), f"quaternion norm is {norm:.6f}, not 1",
                            "give a unit quaternion in x y z w order")
        return float4(q / norm)

    def unknown(self, data: Mapping[str, Any], known: set[str], where: str) -> None:
        extra = sorted(set(data) - known)
        if extra:
            label = f"[{where}]" if where else "top level"
            matches = {key: difflib.get_close_matches(key, sorted(known), n=1) for key in extra}
            hints = "".join(f" ({key}: did you mean {m[0]}?)" for key, m in matches.items() if m)
            self.warnings.append(
                f"{self.source}: {label}: unknown key(s) {', '.join(extra)} ignored; "
                f"check their spelling{hints}"
            )

    # -- sections --

    def camera(self, data: Mapping[str, Any], where: str) -> Camera:
        keys = {"width", "height", "fx", "fy", "cx", "cy", "distortion", "row_time", "exposure"}
        self.unknown(data, keys | {"extrinsic"}, where)
        width = self.get(data, "width", where, int)
        height = self.get(data, "height", where, int)
        for name, value in (("width", width), ("height", height)):
            self.positive(value, _join(where, name))
        fx, fy, cx, cy = (self.get(data, k, where, float) for k in ("fx", "fy", "cx", "cy"))
        self.positive(fx, _join(where, "fx"))
        self.positive(fy, _join(where, "fy"))
        distortion = float4(self.vector(data, "distortion", where, 4))
        row_time = self.positive(self.get(data, "row_time", where, float), _join(where, "row_time"))
        exposure = self.positive(self.get(data, "exposure", where, float), _join(where, "exposure"))
        ext_where = _join(where, "extrinsic")
        extrinsic = self.table(data, "extrinsic", where)
        self.unknown(extrinsic, {"translation", "quaternion", "sigma"}, ext_where)
        sigma: Float4 = (0.0, 0.0, 0.0, 0.0)
        if "sigma" in extrinsic:
            sigma = float4(self.vector(extrinsic, "sigma", ext_where, 4))
            for i, value in enumerate(sigma):
                if value < 0:
                    raise self.fail(f"{_join(ext_where, 'sigma')}[{i}]", f"must be >= 0, got "
                                    f"{value}", "give 1-sigma of x, y (m), roll, pitch (rad); "
                                    "0 = exact")
        return Camera(
            width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy,
            distortion=distortion,
            row_time_s=row_time, exposure_s=exposure,
            translation_base_camera_m=float3(self.vector(extrinsic, "translation", ext_where, 3)),
            quat_base_camera_xyzw=self.quaternion(extrinsic, "quaternion", ext_where),
            extrinsic_sigma=sigma,
        )

    def led(self, data: Any, where: str) -> Led:
        if not isinstance(data, dict):
            raise self.fail(where, "must be a table", "write each LED as a [[leds]] table")
        self.unknown(data, {"id", "position", "radius", "frequency", "position_sigma"}, where)
        sigma = 0.0
        if "position_sigma" in data:
            sigma = self.get(data, "position_sigma", where, float)
            if sigma < 0:
                raise self.fail(_join(where, "position_sigma"), f"must be >= 0, got {sigma}",
                                "give the 1-sigma of the surveyed x and y in metres; 0 = exact")
        led_id = self.get(data, "id", where, int)
        if led_id <= 0:
            raise self.fail(_join(where, "id"), f"must be a positive integer, got {led_id}",
                            "number LEDs from 1 (0 means 'not decoded' in logs)")
        return Led(
            id=led_id,
            position_world_m=float3(self.vector(data, "position", where, 3)),
            radius_m=self.positive(self.get(data, "radius", where, float), _join(where, "radius")),
            frequency_hz=self.positive(
                self.get(data, "frequency", where, float), _join(where, "frequency")
            ),
            position_sigma_m=sigma,
        )

    def relative_pose(self, data: Any, where: str) -> RelativePose:
        if not isinstance(data, dict):
            raise self.fail(where, "must be a table", "write it as [robots.initial_relative_pose]")
        self.unknown(data, {"reference", "translation", "quaternion", "sigma"}, where)
        sigma = float3(self.vector(data, "sigma", where, 3))
        for i, s in enumerate(sigma):
            if s <= 0:
                raise self.fail(f"{_join(where, 'sigma')}[{i}]", f"must be > 0, got {s}",
                                "give positive 1-sigma values for x, y (m) and yaw (rad)")
        return RelativePose(
            reference=self.get(data, "reference", where, str),
            translation_m=float3(self.vector(data, "translation", where, 3)),
            quat_xyzw=self.quaternion(data, "quaternion", where),
            sigma=sigma,
        )

    def all_settings(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """Every settings table as its dataclass (:data:`SECTIONS`), keyed by table name, with
        the keys of a flat ``[solver]`` table read into their stage's table."""
        tables = {name: dict(self.table(data, name, "")) if name in data else {}
                  for name in SECTIONS}
        paths: dict[str, dict[str, str]] = {name: {} for name in SECTIONS}
        if "solver" in data:
            solver = self.table(data, "solver", "")
            self.unknown(solver, set(SOLVER_KEYS), "solver")
            moves: dict[str, list[str]] = {}
            for key in (k for k in solver if k in SOLVER_KEYS):
                table, name = SOLVER_KEYS[key]
                if name in tables[table]:
                    raise self.fail(f"solver.{key}", f"is also given as {table}.{name}",
                                    f"keep only the [{table}] one")
                tables[table][name] = solver[key]
                paths[table][name] = f"solver.{key}"
                moves.setdefault(table, []).append(key if key == name else f"{key} as {name}")
            where = "; ".join(f"{', '.join(keys)} under [{table}]"
                              for table, keys in moves.items())
            self.warnings.append(f"{self.source}: [solver] is deprecated: "
                                 + (f"write {where}" if where else "remove it"))
        return {name: self.settings(tables[name], paths[name], name) for name in SECTIONS}

    def settings(self, table: Mapping[str, Any], paths: Mapping[str, str], name: str) -> Any:
        """Settings table ``name`` as its dataclass; ``paths`` gives the key path a message
        names where it differs from ``name.key`` (keys read from ``[solver]``)."""
        cls = SECTIONS[name]
        hints = get_type_hints(cls)
        unknown = sorted(set(table) - set(hints))
        if unknown and name in STRICT:
            raise self.fail(f"{name}.{unknown[0]}", "unknown key",
                            _unknown_key_fix(name, unknown[0]))
        self.unknown(table, set(hints), name)
        values: dict[str, Any] = {}
        for key in hints:
            if key not in table:
                continue
            rule = f"{name}.{key}"
            shown = paths.get(key, rule)
            if hints[key] in (int, float, str, bool):
                values[key] = self.allowed(self.check(table[key], shown, hints[key]), rule, shown)
            else:  # fixed-length tuple of floats
                values[key] = self.vector(table, key, name, len(getattr(cls(), key)))
                test, needs = ORDERED.get(rule, (None, ""))
                if test is not None and not test(values[key]):
                    raise self.fail(rule, f"needs {needs}, got {list(values[key])}",
                                    "fix the order of the values")
        return cls(**values)

    def allowed(self, value: Any, rule: str, shown: str) -> Any:
        """``value`` of setting ``rule`` ("table.key") if :data:`CHOICES` / :data:`BOUNDS`
        allow it; a message names the key as ``shown``."""
        choices = CHOICES.get(rule)
        if choices is not None:
            seen = value.lower() if rule in CASE_INSENSITIVE else value
            if seen not in choices:
                raise self.fail(shown, f"unknown value {value!r}",
                                f"use one of {', '.join(choices)}")
        bound = BOUNDS.get(rule)
        if bound is not None and not bound.holds(value):
            raise self.fail(shown, f"must be {bound.describe()}, got {value}",
                            f"give a value {bound.describe()}")
        return value

    def scenario(self, data: Mapping[str, Any], text: str) -> Scenario:
        self.unknown(data, {"camera", "leds", "robots", "solver", *SECTIONS}, "")
        camera_table = self.table(data, "camera", "")
        default_camera = self.camera(camera_table, "camera")

        led_list = data.get("leds")
        if not isinstance(led_list, list) or not led_list:
            raise self.fail("leds", "missing or empty", "add at least one [[leds]] table")
        leds: dict[int, Led] = {}
        for i, entry in enumerate(led_list):
            led = self.led(entry, f"leds[{i}]")
            if led.id in leds:
                raise self.fail(f"leds[{i}].id", f"duplicate LED id {led.id}",
                                "give every LED a unique id")
            leds[led.id] = led

        robot_list = data.get("robots")
        if not isinstance(robot_list, list) or not robot_list:
            raise self.fail("robots", "missing or empty", "add at least one [[robots]] table")
        robots: list[Robot] = []
        for i, entry in enumerate(robot_list):
            where = f"robots[{i}]"
            if not isinstance(entry, dict):
                raise self.fail(where, "must be a table", "write each robot as [[robots]]")
            self.unknown(entry, {"name", "camera", "initial_relative_pose", "clock_offset_s"},
                         where)
            name = self.get(entry, "name", where, str)
            if not name or "/" in name or name.strip() != name:
                raise self.fail(_join(where, "name"), f"invalid robot name {name!r}",
                                "use a topic-safe name such as robot1")
            if name in (r.name for r in robots):
                raise self.fail(_join(where, "name"), f"duplicate robot name {name!r}",
                                "give every robot a unique name")
            camera = default_camera
            if "camera" in entry:
                camera = self.robot_camera(camera_table, entry["camera"], f"{where}.camera")
            rel = None
            if "initial_relative_pose" in entry:
                rel = self.relative_pose(entry["initial_relative_pose"],
                                         f"{where}.initial_relative_pose")
            offset = (self.get(entry, "clock_offset_s", where, float)
                      if "clock_offset_s" in entry else 0.0)
            robots.append(Robot(name=name, camera=camera, initial_relative_pose=rel,
                                clock_offset_s=offset))
        self.check_links(robots)

        return Scenario(
            source=self.source,
            robots=tuple(robots),
            leds=leds,
            **self.all_settings(data),
            text=text,
            warnings=tuple(self.warnings),
        )

    def robot_camera(self, default: Mapping[str, Any], override: Any, where: str) -> Camera:
        """Contract rule 1: merge key by key; an extrinsic table replaces the default whole."""
        if not isinstance(override, dict):
            raise self.fail(where, "must be a table", "write it as [robots.camera]")
        merged = dict(default)
        merged.update(override)
        return self.camera(merged, where)

    def check_links(self, robots: list[Robot]) -> None:
        """Contract rule 2: references name another robot and form no cycle."""
        names = [r.name for r in robots]
        parent = {
            r.name: r.initial_relative_pose.reference
            for r in robots
            if r.initial_relative_pose is not None
        }
        for i, robot in enumerate(robots):
            ref = parent.get(robot.name)
            key = f"robots[{i}].initial_relative_pose.reference"
            if ref is None:
                continue
            if ref == robot.name:
                raise self.fail(key, f"{robot.name!r} refers to itself", "name another robot")
            if ref not in names:
                raise self.fail(key, f"unknown reference robot {ref!r}",
                                f"use one of {', '.join(names)}")
        for i, robot in enumerate(robots):
            seen = [robot.name]
            node = robot.name
            while node in parent:
                node = parent[node]
                if node in seen:
                    chain = " -> ".join([*seen, node])
                    raise self.fail(f"robots[{i}].initial_relative_pose.reference",
                                    f"relative poses form a cycle ({chain})",
                                    "remove one reference so the links form a tree")
                seen.append(node)


def _unknown_key_fix(table: str, key: str) -> str:
    """What to do about ``key``, unknown in settings table ``table``: its close match there,
    the table it belongs to, or the keys the table takes."""
    keys = [f.name for f in dataclasses.fields(SECTIONS[table])]
    match = difflib.get_close_matches(key, keys, n=1)
    if match:
        return f"did you mean {match[0]}?"
    homes = [other for other, cls in SECTIONS.items()
             if key in {f.name for f in dataclasses.fields(cls)}]
    if homes:
        return f"it is a [{homes[0]}] setting: move it there"
    if key in SOLVER_KEYS:
        home, name = SOLVER_KEYS[key]
        return f"write it as {name} under [{home}]"
    return f"[{table}] takes " + (", ".join(keys) if keys else "no keys")


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


# --- derived quantities used by several stages ---------------------------------------------------


def odom_frames_in_root(scenario: Scenario) -> dict[str, tuple[str, FloatArray, FloatArray]]:
    """For every robot: (root robot, T_root_odom (x, y, yaw), sigma (3,) of the chained link).

    Chains robot3 -> robot2 -> robot1 are composed; a robot with no link is its own root with the
    identity. Sigmas of chained links add in quadrature (a first-order approximation only used
    for seeding and reporting; the graph keeps each link as its own factor).
    """
    from vo_mrcl.geometry import se2_compose  # local: geometry is a leaf module

    by_name = {r.name: r for r in scenario.robots}
    out: dict[str, tuple[str, FloatArray, FloatArray]] = {}
    for robot in scenario.robots:
        T = np.zeros(3)
        var = np.zeros(3)
        node = robot
        while node.initial_relative_pose is not None:
            rel = node.initial_relative_pose
            T = se2_compose(rel.T_ref_odom, T)
            var = var + np.square(rel.sigma)
            node = by_name[rel.reference]
        out[robot.name] = (node.name, T, np.sqrt(var))
    return out


def camera_rotation_is_upward(camera: Camera) -> bool:
    """True if the optical axis points up (within 30 degrees), as the paper's method assumes."""
    R = quat_to_rotation(camera.quat_base_camera_xyzw)
    return bool(R[2, 2] > math.cos(math.radians(30)))


# --- writing -------------------------------------------------------------------------------------


def scenario_toml(scenario: Scenario, header: str = "") -> str:
    """TOML text of ``scenario`` that :func:`parse_scenario` reads back to the same objects.

    Every robot's camera is written out whole (``[robots.camera]``, contract rule 1) when it
    differs from the first robot's, which is the default ``[camera]``; settings sections hold
    only the values that differ from their defaults. ``header`` becomes leading ``#`` lines.
    """
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    default = scenario.robots[0].camera
    lines += ["[camera]", *_camera_lines(default, "camera"), ""]
    for led in sorted(scenario.leds.values(), key=lambda item: item.id):
        lines += ["[[leds]]", f"id = {led.id}", f"position = {_toml_value(led.position_world_m)}",
                  f"radius = {led.radius_m!r}", f"frequency = {led.frequency_hz!r}"]
        if led.position_sigma_m > 0:
            lines.append(f"position_sigma = {led.position_sigma_m!r}")
        lines.append("")
    for robot in scenario.robots:
        lines += ["[[robots]]", f"name = {_toml_value(robot.name)}"]
        if robot.clock_offset_s:
            lines.append(f"clock_offset_s = {robot.clock_offset_s!r}")
        if robot.camera != default:
            lines += ["[robots.camera]", *_camera_lines(robot.camera, "robots.camera")]
        rel = robot.initial_relative_pose
        if rel is not None:
            lines += ["[robots.initial_relative_pose]",
                      f"reference = {_toml_value(rel.reference)}",
                      f"translation = {_toml_value(rel.translation_m)}",
                      f"quaternion = {_toml_value(rel.quat_xyzw)}",
                      f"sigma = {_toml_value(rel.sigma)}"]
        lines.append("")
    for key in SECTIONS:
        settings = getattr(scenario, key)
        changed = [(f.name, getattr(settings, f.name)) for f in dataclasses.fields(settings)
                   if getattr(settings, f.name) != getattr(type(settings)(), f.name)]
        if changed:
            lines += [f"[{key}]", *(f"{name} = {_toml_value(v)}" for name, v in changed), ""]
    return "\n".join(lines)


def _camera_lines(camera: Camera, where: str) -> list[str]:
    out = [f"width = {camera.width}", f"height = {camera.height}", f"fx = {camera.fx!r}",
           f"fy = {camera.fy!r}", f"cx = {camera.cx!r}", f"cy = {camera.cy!r}",
           f"distortion = {_toml_value(camera.distortion)}",
           f"row_time = {camera.row_time_s!r}", f"exposure = {camera.exposure_s!r}",
           f"[{where}.extrinsic]",
           f"translation = {_toml_value(camera.translation_base_camera_m)}",
           f"quaternion = {_toml_value(camera.quat_base_camera_xyzw)}"]
    if any(s > 0 for s in camera.extrinsic_sigma):
        out.append(f"sigma = {_toml_value(camera.extrinsic_sigma)}")
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(float(value)) if isinstance(value, float) else repr(value)
