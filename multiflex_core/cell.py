"""The workcell: robots, static objects, named stations, voxel grid and tuning.

A cell file is TOML (``deploy/cells/*.toml``)::

    [cell]
    name = "deburr"

    [grid]                      # the voxel grid of the Motion Coordinator / roadmaps
    origin = [-1.0, -0.9, -0.05]   # [m] world corner
    size = [2.0, 1.8, 1.3]         # [m]
    resolution = 0.04              # [m]

    [[robots]]
    name = "r1"
    description = "../robots/viper650.toml"   # relative to this file
    base_xyz = [-0.41, 0.0, 0.0]              # [m]
    base_rpy_deg = [0, 0, 0]
    home_deg = [0, -60, 150, 0, 60, 0]
    udp_port = 47001
    priority = 2                               # higher wins a goal overlap

    [[statics]]                                 # swept-sphere primitives and boxes
    name = "table"
    type = "box"                                # box | sphere | capsule
    center = [0, 0, -0.03]
    half_extents = [1.0, 0.8, 0.03]
    rpy_deg = [0, 0, 0]

    [[stations]]                                # a named tool pose in the world
    name = "feeder"
    xyz = [0.0, 0.30, 0.12]
    rpy_deg = [180, 0, 0]
    robots = ["r1", "r2"]                       # optional: who may go there (default all)

    [local_planner]   # fields of multiflex_core.local_qp.LocalQPConfig and the loop
    [planner]         # planning-cycle settings
    [roadmap]         # roadmap build parameters (n_vertices, k, seed, ...)
    [monitor]         # the cell monitor: port = 47100 (UDP on 127.0.0.1: every controller
                      # sends it a copy of its states), sample_hz, publish_hz, stale_s

Everything is parsed and validated once, into frozen dataclasses; a bad file is a
:class:`~multiflex_core.errors.ConfigError` naming the field.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError
from .geometry import rpy_to_matrix
from .robot_description import read_description

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import StaticObstacles
    from .robot import RobotModel
    from .voxels import VoxelGrid

__all__ = [
    "CellConfig",
    "RobotSpec",
    "StaticSpec",
    "Station",
    "load_cell",
    "parse_cell",
    "pose_from_xyz_rpy",
    "rpy_to_matrix",
]


def pose_from_xyz_rpy(xyz: Any, rpy_rad: Any) -> NDArray[np.float64]:
    """4x4 homogeneous transform from a translation [m] and roll-pitch-yaw [rad]."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(*(float(a) for a in rpy_rad))
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


# --------------------------------------------------------------------------- parsing helpers


def _vec(where: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise ConfigError(where, f"expected a list of {n} numbers, got {value!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(where, f"element {i} is not a number: {v!r}")
        if not math.isfinite(float(v)):
            raise ConfigError(where, f"element {i} is not finite: {v!r}")
        out.append(float(v))
    return tuple(out)


def _num(where: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(float(value)):
        raise ConfigError(where, f"expected a finite number, got {value!r}")
    if positive and float(value) <= 0.0:
        raise ConfigError(where, f"must be > 0, got {value!r}")
    return float(value)


def _str(where: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(where, f"expected a non-empty string, got {value!r}")
    return value


def _name(where: str, value: Any) -> str:
    s = _str(where, value)
    if not all(c.isalnum() or c in "_-" for c in s):
        raise ConfigError(where, f"name {s!r} may only contain letters, digits, '_' and '-'")
    return s


# --------------------------------------------------------------------------- data model


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """One robot of the cell, as written in the cell file."""

    name: str
    description: Path
    base_xyz: tuple[float, float, float]
    base_rpy_deg: tuple[float, float, float]
    home_deg: tuple[float, ...]
    udp_port: int
    priority: int

    def base_in_world(self) -> NDArray[np.float64]:
        """Base pose (4x4) in the world frame."""
        return pose_from_xyz_rpy(self.base_xyz, np.radians(self.base_rpy_deg))

    def home_q(self) -> NDArray[np.float64]:
        """Home configuration [rad], shape (nq,)."""
        q: NDArray[np.float64] = np.radians(np.asarray(self.home_deg, dtype=float))
        return q


@dataclass(frozen=True, slots=True)
class StaticSpec:
    """A static object: ``kind`` is ``box``, ``sphere`` or ``capsule``.

    box: ``center``, ``half_extents``, ``rpy_deg``; sphere: ``center``, ``radius``;
    capsule: ``a``, ``b`` (segment end points) and ``radius``. All in [m], world frame.
    """

    name: str
    kind: str
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_extents: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    a: tuple[float, float, float] = (0.0, 0.0, 0.0)
    b: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0


@dataclass(frozen=True, slots=True)
class Station:
    """A named tool pose in the world (``tool_in_world``), optionally limited to some robots."""

    name: str
    xyz: tuple[float, float, float]
    rpy_deg: tuple[float, float, float]
    robots: tuple[str, ...] | None = None

    def pose(self) -> NDArray[np.float64]:
        """``tool_in_world`` (4x4) of the station."""
        return pose_from_xyz_rpy(self.xyz, np.radians(self.rpy_deg))


@dataclass(frozen=True, slots=True)
class GridSpec:
    origin: tuple[float, float, float]
    size: tuple[float, float, float]
    resolution: float


@dataclass(frozen=True, slots=True)
class CellConfig:
    """A parsed, validated cell file."""

    name: str
    path: Path | None
    grid_spec: GridSpec
    robots: tuple[RobotSpec, ...]
    statics: tuple[StaticSpec, ...]
    stations: Mapping[str, Station]
    local_planner: Mapping[str, Any] = field(default_factory=dict)
    planner: Mapping[str, Any] = field(default_factory=dict)
    roadmap: Mapping[str, Any] = field(default_factory=dict)
    monitor: Mapping[str, Any] = field(default_factory=dict)
    source_sha256: str = ""

    # ---- look-ups
    @property
    def robot_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.robots)

    @property
    def station_names(self) -> tuple[str, ...]:
        return tuple(self.stations)

    def robot(self, name: str) -> RobotSpec:
        for r in self.robots:
            if r.name == name:
                return r
        raise ConfigError(f"cell '{self.name}'", f"unknown robot {name!r} (robots: {', '.join(self.robot_names)})")

    @property
    def monitor_port(self) -> int | None:
        """``[monitor] port``: the UDP port on 127.0.0.1 where every controller sends a copy of
        its state datagrams for the cell monitor (None when the cell sets none)."""
        port = self.monitor.get("port")
        return int(port) if port else None

    def station(self, name: str) -> Station:
        try:
            return self.stations[name]
        except KeyError:
            raise ConfigError(
                f"cell '{self.name}'", f"unknown station {name!r} (stations: {', '.join(self.stations)})"
            ) from None

    # ---- builders (import the heavy modules lazily)
    def build_robot(self, name: str) -> RobotModel:
        """The :class:`~multiflex_core.robot.RobotModel` of one robot, placed at its base."""
        from .robot import RobotModel

        spec = self.robot(name)
        return RobotModel.load(spec.description, name=spec.name, base_in_world=spec.base_in_world())

    def build_robots(self) -> list[RobotModel]:
        """Every robot of the cell, in cell order."""
        return [self.build_robot(r.name) for r in self.robots]

    def build_statics(self) -> StaticObstacles:
        """The static objects as batched primitives for :mod:`multiflex_core.geometry`."""
        from .geometry import StaticObstacles

        caps_a, caps_b, caps_r, cap_names = [], [], [], []
        box_c, box_R, box_h, box_names = [], [], [], []
        for s in self.statics:
            if s.kind == "sphere":
                caps_a.append(s.center)
                caps_b.append(s.center)
                caps_r.append(s.radius)
                cap_names.append(s.name)
            elif s.kind == "capsule":
                caps_a.append(s.a)
                caps_b.append(s.b)
                caps_r.append(s.radius)
                cap_names.append(s.name)
            else:
                box_c.append(s.center)
                box_R.append(rpy_to_matrix(*np.radians(s.rpy_deg)))
                box_h.append(s.half_extents)
                box_names.append(s.name)
        return StaticObstacles(
            capsule_a=np.asarray(caps_a, dtype=float).reshape(-1, 3),
            capsule_b=np.asarray(caps_b, dtype=float).reshape(-1, 3),
            capsule_r=np.asarray(caps_r, dtype=float).reshape(-1),
            box_center=np.asarray(box_c, dtype=float).reshape(-1, 3),
            box_rot=np.asarray(box_R, dtype=float).reshape(-1, 3, 3),
            box_half=np.asarray(box_h, dtype=float).reshape(-1, 3),
            names=tuple(cap_names + box_names),
        )

    def grid(self) -> VoxelGrid:
        """The cell's voxel grid."""
        from .voxels import VoxelGrid

        g = self.grid_spec
        shape = tuple(int(math.ceil(s / g.resolution - 1e-9)) for s in g.size)
        return VoxelGrid(origin=np.asarray(g.origin, dtype=float), shape=np.asarray(shape), resolution=g.resolution)

    def robot_description_sha256(self, name: str) -> str:
        """Hash of a robot's description file and the URDF next to it (for cache keys)."""
        spec = self.robot(name)
        h = hashlib.sha256()
        h.update(spec.description.read_bytes())
        for sibling in sorted(spec.description.parent.glob(spec.description.stem + "*.urdf")):
            h.update(sibling.read_bytes())
        return h.hexdigest()


# --------------------------------------------------------------------------- parse


def parse_cell(data: Mapping[str, Any], base_dir: Path | None = None, source: str = "cell") -> CellConfig:
    """Validate a cell mapping (as loaded from TOML) into a :class:`CellConfig`.

    Args:
        data: the TOML document as a dict.
        base_dir: directory that relative robot description paths are resolved against.
        source: a name for error messages (usually the file name).

    Raises:
        ConfigError: naming the section and field that is wrong.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(source, "a cell file must be a TOML table")
    base_dir = base_dir or Path.cwd()
    cell = data.get("cell", {})
    if not isinstance(cell, Mapping):
        raise ConfigError(f"{source}: [cell]", "must be a table")
    name = _name(f"{source}: [cell].name", cell.get("name", "cell"))

    g = data.get("grid")
    if not isinstance(g, Mapping):
        raise ConfigError(f"{source}: [grid]", "missing (origin, size, resolution)")
    grid_spec = GridSpec(
        origin=_vec(f"{source}: [grid].origin", g.get("origin"), 3),  # type: ignore[arg-type]
        size=_vec(f"{source}: [grid].size", g.get("size"), 3),  # type: ignore[arg-type]
        resolution=_num(f"{source}: [grid].resolution", g.get("resolution"), positive=True),
    )
    if any(s <= 0 for s in grid_spec.size):
        raise ConfigError(f"{source}: [grid].size", "every extent must be > 0")
    n_vox = np.prod([math.ceil(s / grid_spec.resolution) for s in grid_spec.size])
    if n_vox > 20_000_000:
        raise ConfigError(f"{source}: [grid]", f"{n_vox} voxels is too many; raise the resolution")

    robots_raw = data.get("robots")
    if not isinstance(robots_raw, list) or not robots_raw:
        raise ConfigError(f"{source}: [[robots]]", "at least one robot is required")
    robots: list[RobotSpec] = []
    seen: set[str] = set()
    ports: set[int] = set()
    for i, r in enumerate(robots_raw):
        w = f"{source}: robots[{i}]"
        if not isinstance(r, Mapping):
            raise ConfigError(w, "must be a table")
        rname = _name(f"{w}.name", r.get("name"))
        if rname in seen:
            raise ConfigError(f"{w}.name", f"duplicate robot name {rname!r}")
        seen.add(rname)
        desc = Path(_str(f"{w}.description", r.get("description")))
        if not desc.is_absolute():
            desc = (base_dir / desc).resolve()
        if not desc.is_file():
            raise ConfigError(f"{w}.description", f"robot description file {desc} does not exist")
        nq = read_description(desc).nq  # the light reader: the home has one value per joint
        port = r.get("udp_port", 0)
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigError(f"{w}.udp_port", f"expected a port number 0..65535, got {port!r}")
        if port and port in ports:
            raise ConfigError(f"{w}.udp_port", f"port {port} is used by another robot")
        ports.add(port)
        prio = r.get("priority", len(robots_raw) - i)
        if isinstance(prio, bool) or not isinstance(prio, int):
            raise ConfigError(f"{w}.priority", f"expected an integer, got {prio!r}")
        robots.append(
            RobotSpec(
                name=rname,
                description=desc,
                base_xyz=_vec(f"{w}.base_xyz", r.get("base_xyz", [0, 0, 0]), 3),  # type: ignore[arg-type]
                base_rpy_deg=_vec(f"{w}.base_rpy_deg", r.get("base_rpy_deg", [0, 0, 0]), 3),  # type: ignore[arg-type]
                home_deg=_vec(f"{w}.home_deg", r.get("home_deg", [0] * nq), nq),
                udp_port=port,
                priority=prio,
            )
        )

    statics: list[StaticSpec] = []
    for i, s in enumerate(data.get("statics", []) or []):
        w = f"{source}: statics[{i}]"
        if not isinstance(s, Mapping):
            raise ConfigError(w, "must be a table")
        sname = _name(f"{w}.name", s.get("name", f"static_{i}"))
        kind = s.get("type")
        if kind == "box":
            half = _vec(f"{w}.half_extents", s.get("half_extents"), 3)
            if any(h <= 0 for h in half):
                raise ConfigError(f"{w}.half_extents", "every half extent must be > 0")
            statics.append(
                StaticSpec(
                    name=sname,
                    kind="box",
                    center=_vec(f"{w}.center", s.get("center"), 3),  # type: ignore[arg-type]
                    half_extents=half,  # type: ignore[arg-type]
                    rpy_deg=_vec(f"{w}.rpy_deg", s.get("rpy_deg", [0, 0, 0]), 3),  # type: ignore[arg-type]
                )
            )
        elif kind == "sphere":
            statics.append(
                StaticSpec(
                    name=sname,
                    kind="sphere",
                    center=_vec(f"{w}.center", s.get("center"), 3),  # type: ignore[arg-type]
                    radius=_num(f"{w}.radius", s.get("radius"), positive=True),
                )
            )
        elif kind == "capsule":
            statics.append(
                StaticSpec(
                    name=sname,
                    kind="capsule",
                    a=_vec(f"{w}.a", s.get("a"), 3),  # type: ignore[arg-type]
                    b=_vec(f"{w}.b", s.get("b"), 3),  # type: ignore[arg-type]
                    radius=_num(f"{w}.radius", s.get("radius"), positive=True),
                )
            )
        else:
            raise ConfigError(f"{w}.type", f"expected 'box', 'sphere' or 'capsule', got {kind!r}")

    stations: dict[str, Station] = {}
    for i, st in enumerate(data.get("stations", []) or []):
        w = f"{source}: stations[{i}]"
        if not isinstance(st, Mapping):
            raise ConfigError(w, "must be a table")
        sname = _name(f"{w}.name", st.get("name"))
        if sname in stations:
            raise ConfigError(f"{w}.name", f"duplicate station {sname!r}")
        allowed = st.get("robots")
        if allowed is not None:
            if not isinstance(allowed, list) or not all(isinstance(a, str) for a in allowed):
                raise ConfigError(f"{w}.robots", "expected a list of robot names")
            for a in allowed:
                if a not in seen:
                    raise ConfigError(f"{w}.robots", f"unknown robot {a!r}")
            allowed = tuple(allowed)
        stations[sname] = Station(
            name=sname,
            xyz=_vec(f"{w}.xyz", st.get("xyz"), 3),  # type: ignore[arg-type]
            rpy_deg=_vec(f"{w}.rpy_deg", st.get("rpy_deg", [180, 0, 0]), 3),  # type: ignore[arg-type]
            robots=allowed,
        )

    def table(key: str) -> Mapping[str, Any]:
        t = data.get(key, {})
        if not isinstance(t, Mapping):
            raise ConfigError(f"{source}: [{key}]", "must be a table")
        return dict(t)

    monitor = table("monitor")
    mport = monitor.get("port", 0)
    if isinstance(mport, bool) or not isinstance(mport, int) or not 0 <= mport <= 65535:
        raise ConfigError(
            f"{source}: [monitor] port", f"expected a port number 0..65535, got {mport!r}"
        )
    if mport and mport in ports:
        raise ConfigError(f"{source}: [monitor] port", f"port {mport} is a robot's udp_port")

    return CellConfig(
        name=name,
        path=None,
        grid_spec=grid_spec,
        robots=tuple(robots),
        statics=tuple(statics),
        stations=stations,
        local_planner=table("local_planner"),
        planner=table("planner"),
        roadmap=table("roadmap"),
        monitor=monitor,
    )


def load_cell(path: str | Path) -> CellConfig:
    """Read and validate a cell TOML file.

    Raises:
        ConfigError: the file is missing, is not valid TOML, or a field is wrong.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(str(p), f"cannot read the cell file: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(str(p), f"not valid TOML: {exc}") from None
    cfg = parse_cell(data, base_dir=p.resolve().parent, source=p.name)
    return CellConfig(
        name=cfg.name,
        path=p.resolve(),
        grid_spec=cfg.grid_spec,
        robots=cfg.robots,
        statics=cfg.statics,
        stations=cfg.stations,
        local_planner=cfg.local_planner,
        planner=cfg.planner,
        roadmap=cfg.roadmap,
        monitor=cfg.monitor,
        source_sha256=hashlib.sha256(raw).hexdigest(),
    )


class CellInfoView:
    """The cell as the job validation sees it (implements :class:`multiflex_core.tasks.CellInfo`).

    Reachability is an IK check from the robot's home configuration, for pose and station
    goals, on robot models built once and cached here.

    Args:
        cell: the cell.
        check_reach: False skips reachability (fast validation of untrusted input sizes first).
    """

    def __init__(self, cell: CellConfig, check_reach: bool = True) -> None:
        self.cell = cell
        self._models: dict[str, RobotModel] = {}
        self._check = check_reach
        if not check_reach:
            self.is_reachable = None  # type: ignore[assignment]

    @property
    def robot_names(self) -> tuple[str, ...]:
        return self.cell.robot_names

    @property
    def station_names(self) -> tuple[str, ...]:
        return self.cell.station_names

    def model(self, robot: str) -> RobotModel:
        if robot not in self._models:
            self._models[robot] = self.cell.build_robot(robot)
        return self._models[robot]

    def joint_limits(self, robot: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        m = self.model(robot)
        return np.asarray(m.q_min, dtype=float), np.asarray(m.q_max, dtype=float)

    def is_reachable(self, robot: str, goal: Any) -> bool | None:  # noqa: F811 - may be set to None
        from .tasks import GoalKind

        if goal.kind is GoalKind.JOINTS:
            return None
        if goal.kind is GoalKind.STATION:
            st = self.cell.stations.get(goal.station)
            if st is None:
                return None
            if st.robots is not None and robot not in st.robots:
                return False
            target = goal.target_in_world(st.pose())
        else:
            target = goal.target_in_world()
        m = self.model(robot)
        return bool(m.ik(target, self.cell.robot(robot).home_q()).ok)
