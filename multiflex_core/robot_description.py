"""The robot description file: one light reader (tomllib only, no URDF, no Pinocchio).

A robot description (``deploy/robots/viper650.toml``, ``deploy/robots/panda.toml``) carries
what a URDF cannot: the joint order, acceleration limits, the collision capsules, the
held-part slot and the tool (TCP) frame name, plus the path of the URDF with the kinematics::

    [robot]
    name = "viper650"
    urdf = "viper650.urdf"            # relative to the TOML file
    joints = ["joint_1", ...]         # q order; its length is the robot's nq
    tool_link = "tcp"

    [limits]                          # degrees here, rad in code; nq values each
    q_min_deg = [...]
    q_max_deg = [...]
    dq_max_deg_s = [...]
    ddq_max_deg_s2 = [...]

    [cartesian_limits]                # optional, informative (vendor figures)
    ...

    [[capsules]]                      # name, link, p0, p1 [m, link frame], radius [m]
    ...
    [held_part]                       # optional: a capsule plus max_radius
    ...

Two readers use it: :meth:`multiflex_core.robot.RobotModel.load` (which then builds the
Pinocchio model and checks the description against the URDF) and the controller emulator
(:func:`read_joint_limits`, the ``[limits]`` table only, so that an emulator starts in a
fraction of a second). Both therefore share one parser and one set of error messages.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from multiflex_core.errors import ConfigError

__all__ = [
    "LIMIT_KEYS",
    "MAX_NQ",
    "CapsuleSpec",
    "JointLimits",
    "RobotDescription",
    "read_description",
    "read_joint_limits",
]

FloatArray = NDArray[np.float64]

LIMIT_KEYS = ("q_min_deg", "q_max_deg", "dq_max_deg_s", "ddq_max_deg_s2")
"""The keys of the ``[limits]`` table (degrees, deg/s, deg/s²)."""

MAX_NQ = 12
"""Largest joint count a description (and the controller datagram) may carry."""


@dataclass(frozen=True, slots=True)
class CapsuleSpec:
    """One collision capsule as described in the robot TOML.

    Attributes:
        link: URDF link the capsule is rigidly attached to.
        p0: first segment end point in the link frame [m].
        p1: second segment end point in the link frame [m].
        radius: sphere radius swept along the segment [m].
        name: capsule name, unique within the robot.
    """

    link: str
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    radius: float
    name: str


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Joint limits of one robot, each (nq,) float64 [rad, rad/s, rad/s²] (new arrays)."""

    q_min: FloatArray
    q_max: FloatArray
    dq_max: FloatArray
    ddq_max: FloatArray

    @property
    def nq(self) -> int:
        """Number of joints."""
        return int(self.q_min.shape[0])


@dataclass(frozen=True, slots=True)
class RobotDescription:
    """A parsed robot description (no URDF read yet).

    Attributes:
        path: the TOML file.
        name: ``[robot].name`` (the model name, not the robot's name in a cell).
        urdf: absolute path of the URDF (not checked for existence here).
        joints: URDF joint names in q order (``nq`` of them).
        tool_link: URDF link of the tool frame (TCP).
        limits: the ``[limits]`` table in rad.
        capsules: the ``[[capsules]]`` in file order.
        held_part: the ``[held_part]`` capsule, or None.
        held_max_radius: ``[held_part].max_radius`` [m] (0 without a held part).
        cartesian_limits: the optional ``[cartesian_limits]`` table (informative).
    """

    path: Path
    name: str
    urdf: Path
    joints: tuple[str, ...]
    tool_link: str
    limits: JointLimits
    capsules: tuple[CapsuleSpec, ...]
    held_part: CapsuleSpec | None
    held_max_radius: float
    cartesian_limits: Mapping[str, float]

    @property
    def nq(self) -> int:
        """Number of joints."""
        return len(self.joints)


# --------------------------------------------------------------------------- helpers


def _load_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), "cannot read the robot description: file not found") from None
    except OSError as exc:
        raise ConfigError(
            str(path), f"cannot read the robot description: {exc.strerror or exc}"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None


def _get(table: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in table:
        raise ConfigError(where, f"missing key '{key}'")
    return table[key]


def _as_vec3(value: Any, where: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ConfigError(where, f"expected 3 numbers, got {value!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConfigError(where, f"expected 3 finite numbers, got {value!r}")
    return (v[0], v[1], v[2])


def _as_vec(value: Any, n: int, where: str) -> FloatArray:
    if not isinstance(value, list) or any(
        isinstance(x, bool) or not isinstance(x, int | float) for x in value
    ):
        raise ConfigError(where, f"expected {n} finite numbers, got {value!r}")
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ConfigError(where, f"expected {n} finite numbers, got {value!r}")
    return a


def _parse_capsule(t: Any, where: str, *, radius_key: str = "radius") -> CapsuleSpec:
    if not isinstance(t, dict):
        raise ConfigError(where, "expected a table")
    name = _get(t, "name", where)
    link = _get(t, "link", where)
    if not isinstance(name, str) or not name:
        raise ConfigError(where + ".name", "expected a non-empty string")
    if not isinstance(link, str) or not link:
        raise ConfigError(where + ".link", "expected a non-empty string")
    radius = _get(t, radius_key, where)
    if (
        isinstance(radius, bool)
        or not isinstance(radius, int | float)
        or not math.isfinite(radius)
        or radius <= 0.0
    ):
        raise ConfigError(
            f"{where}.{radius_key}", f"expected a positive radius [m], got {radius!r}"
        )
    return CapsuleSpec(
        link=link,
        p0=_as_vec3(_get(t, "p0", where), where + ".p0"),
        p1=_as_vec3(_get(t, "p1", where), where + ".p1"),
        radius=float(radius),
        name=name,
    )


def _parse_limits(
    limits_t: Any,
    nq: int | None,
    where: str,
    overrides_deg: Mapping[str, Any] | None = None,
) -> JointLimits:
    """The ``[limits]`` table; ``nq`` None: taken from ``q_min_deg``'s length."""
    lw = where + ": [limits]"
    if not isinstance(limits_t, dict):
        raise ConfigError(lw, f"missing or not a table (keys {', '.join(LIMIT_KEYS)})")
    vals: list[FloatArray] = []
    for key in LIMIT_KEYS:
        v = (overrides_deg or {}).get(key)
        if v is None:
            v = _get(limits_t, key, lw)
        if nq is None:
            n = len(v) if isinstance(v, list) else 0
            if not 1 <= n <= MAX_NQ:
                raise ConfigError(
                    f"{lw}.{key}", f"expected a list of 1..{MAX_NQ} numbers, got {v!r}"
                )
            nq = n
        vals.append(_as_vec(v, nq, f"{lw}.{key}"))
    q_min, q_max, dq_max, ddq_max = (np.deg2rad(a) for a in vals)
    if np.any(q_min >= q_max):
        raise ConfigError(lw, "q_min_deg must be below q_max_deg for every joint")
    if np.any(dq_max <= 0.0) or np.any(ddq_max <= 0.0):
        raise ConfigError(lw, "speed and acceleration limits must be positive")
    return JointLimits(q_min, q_max, dq_max, ddq_max)


# --------------------------------------------------------------------------- readers


def read_joint_limits(
    path: str | Path, overrides_deg: Mapping[str, Any] | None = None
) -> JointLimits:
    """The ``[limits]`` table of a robot description (the emulator's fast path).

    ``nq`` is the length of ``[robot].joints`` when present, else of ``q_min_deg``.

    Args:
        path: the robot description TOML.
        overrides_deg: optional replacement values for any of :data:`LIMIT_KEYS` (degrees).

    Raises:
        ConfigError: file missing / not TOML / a limit missing or malformed.
    """
    p = Path(path)
    doc = _load_toml(p)
    robot_t = doc.get("robot")
    nq: int | None = None
    if isinstance(robot_t, dict) and isinstance(robot_t.get("joints"), list):
        nq = len(robot_t["joints"])
    return _parse_limits(doc.get("limits"), nq, p.name, overrides_deg)


def read_description(path: str | Path) -> RobotDescription:
    """Parse a robot description TOML (no URDF read).

    Raises:
        ConfigError: unreadable or malformed description (missing tables or keys, a joint
            list that is not 1..MAX_NQ names, limits of the wrong length, bad capsules,
            duplicate capsule names, a held part whose max_radius is below its radius).
    """
    p = Path(path)
    where = str(p)
    doc = _load_toml(p)
    robot_t = _get(doc, "robot", where)
    if not isinstance(robot_t, dict) or not isinstance(doc.get("limits"), dict):
        raise ConfigError(where, "[robot] and [limits] must be tables")
    rw = where + ": [robot]"
    urdf_rel = _get(robot_t, "urdf", rw)
    if not isinstance(urdf_rel, str):
        raise ConfigError(rw + ".urdf", "expected a path string")
    joints = _get(robot_t, "joints", rw)
    if (
        not isinstance(joints, list)
        or not 1 <= len(joints) <= MAX_NQ
        or not all(isinstance(j, str) and j for j in joints)
    ):
        raise ConfigError(rw + ".joints", f"expected 1..{MAX_NQ} joint names")
    tool_link = _get(robot_t, "tool_link", rw)
    if not isinstance(tool_link, str) or not tool_link:
        raise ConfigError(rw + ".tool_link", f"expected a link name, got {tool_link!r}")
    limits = _parse_limits(doc["limits"], len(joints), where)

    caps_t = _get(doc, "capsules", where)
    if not isinstance(caps_t, list) or not caps_t:
        raise ConfigError(where + ": [[capsules]]", "expected at least one capsule")
    specs = [_parse_capsule(t, f"{where}: capsules[{i}]") for i, t in enumerate(caps_t)]
    held_t = doc.get("held_part")
    held: CapsuleSpec | None = None
    held_max = 0.0
    if held_t is not None:
        hw = where + ": [held_part]"
        held = _parse_capsule(held_t, hw)
        held_max_v = held_t.get("max_radius", held.radius)
        if (
            isinstance(held_max_v, bool)
            or not isinstance(held_max_v, int | float)
            or held_max_v < held.radius
        ):
            raise ConfigError(hw + ".max_radius", "must be a number >= radius")
        held_max = float(held_max_v)
    names = [s.name for s in specs] + ([held.name] if held is not None else [])
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ConfigError(where + ": [[capsules]]", f"duplicate capsule name {dup!r}")

    cart_t = doc.get("cartesian_limits", {})
    if not isinstance(cart_t, dict) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0
        for v in cart_t.values()
    ):
        raise ConfigError(where + ": [cartesian_limits]", "expected positive numbers")
    name = robot_t.get("name", p.stem)
    return RobotDescription(
        path=p,
        name=str(name),
        urdf=(p.parent / urdf_rel).resolve(),
        joints=tuple(joints),
        tool_link=tool_link,
        limits=limits,
        capsules=tuple(specs),
        held_part=held,
        held_max_radius=held_max,
        cartesian_limits={str(k): float(v) for k, v in cart_t.items()},
    )
