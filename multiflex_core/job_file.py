r"""Job files: the TOML / msgpack job format, parsed and validated into the job model.

A *job* is what a cell integrator writes once (a TOML file, or the same structure as a
msgpack map on the wire) and the Task Planner (:mod:`multiflex_core.task_planner`) runs;
:func:`parse_job` / :func:`load_job` turn it into the immutable model of
:mod:`multiflex_core.tasks` (:class:`~multiflex_core.tasks.JobSpec`), and
:func:`job_to_mapping` writes a model back as the canonical mapping.
It is a DAG of **tasks**; each task is an ordered list of **sub-tasks** of the paper's four
types (Sec. III-B):

============  =====================================================================
type          fields (units)
============  =====================================================================
``Idle``      ``duration_s`` — hold the current pose (reactive) for that long
``RM``        ``goal`` — reactive motion to a goal (see *Goals*); ``speed``
``NRM``       exactly one of ``to`` (a goal: straight Cartesian line from the current
              tool pose to it), ``waypoints`` [rad] / ``waypoints_deg`` (joint
              waypoints, the current configuration is prepended), ``poses`` (a list of
              goals: Cartesian polyline from the current tool pose through them);
              ``speed``, optional ``speed_mps``, optional ``dwell_s``
``NMA``       ``action`` (``"grasp"``, ``"release"``, ``"inspect"``, any string),
              ``duration_s``, optional ``swept`` (shapes in the tool frame), optional
              ``outcomes`` (the action branches) and ``simulated_outcome``
============  =====================================================================

Every sub-task may carry ``label`` (a name for timelines) and ``bundle`` (a bundle id).

Speeds: ``speed`` is a fraction in (0, 1] of the robot's joint velocity limits (the
trajectory generator's speed scale; default 1). ``speed_mps`` (NRM only) additionally caps
the tool's linear speed [m/s] along Cartesian paths. ``dwell_s`` (NRM only) is the time
the robot stays at the end of the path, still non-reactive and still holding its
reservation (the contact time of a deburring pass, a heat-staking dwell).

Goals (a table):
  * ``{joints = [6 values, rad]}`` or ``{joints_deg = [...]}``;
  * ``{xyz = [x, y, z], rpy_deg = [r, p, y]}`` (or ``rpy`` [rad]) or
    ``{tool_in_world = [[4x4]]}`` — a tool pose in the world frame [m];
    rpy is fixed-axis roll-pitch-yaw: :math:`R = R_z(y)\,R_y(p)\,R_x(r)`;
  * ``{station = "feeder"}`` — the cell's named station pose, with optional
    ``offset_z`` (world z, [m]) and ``offset_xyz`` (tool frame, [m]):
    :math:`{}^{W}T_{goal} = \mathrm{Trans}_z(\text{offset\_z})\;{}^{W}T_{station}\;
    \mathrm{Trans}(\text{offset\_xyz})`. ``{station="feeder", offset_z=0.08}`` is 8 cm
    above the feeder pose. A station name may contain ``{robot}``
    (``"camera_{robot}"``); it is resolved per robot when the task is allocated, and
    validated for every robot the task allows.

NMA ``swept``: a list of ``{type="sphere", center=[..], radius=r}`` /
``{type="capsule", p0=[..], p1=[..], radius=r}`` in the tool frame [m]; when it exceeds
the end-effector shape, the Motion Coordinator treats the action as an NRM (reserves it).

Bundles: consecutive sub-tasks with the same ``bundle`` id form a bundle; the Motion
Coordinator runs a bundle on one robot without pre-emption (Sec. III-C). A bundle id may not
be split (``a, a, b, a`` is an error).

Task fields: ``id`` (unique), ``subtasks`` (>= 1), ``depends_on`` (task ids),
``robots`` (allowed robots; omitted = every robot of the cell), ``same_robot_as`` (pinned:
runs on the robot that did that earlier task — it holds the part; the task must be a
transitive dependency), ``wait_event`` (an event that must have arrived before the task
starts, e.g. ``"part_3_arrived"``; it must be declared in ``[[events]]``),
``run_if = {task = "inspect_3", outcome = "pass"}`` (branching: the task runs only when
that task ended with that outcome, otherwise it is SKIPPED; ``run_if.task`` is added to
``depends_on``), ``priority`` (int hint, higher first among tasks of the same BFS level),
``part`` (an int for reports; set automatically by chains), ``description``.

Events: ``[[events]] name = "part_1_arrived", at_s = 0.0`` — ``at_s`` [s after the job
starts] is when the simulator fires it; without ``at_s`` the event comes from outside (a
sensor, ``multiflex`` gateway).

Job parameters: ``[parameters]`` — scalars (number, string, bool) usable as placeholders
``{name}`` anywhere in task or chain text.

Chains — repeated task chains without copied blocks::

    [[chain]]
    name = "gear"
    defaults = { reject = false }            # per-part defaults
    parts = [ { wheel_s = 8.0, brush_s = 12.0, arrival_s = 0.0 }, ... ]   # or count = N
    [[chain.events]]                          # per-part events
    name = "part_{i}_arrived"
    at_s = "{arrival_s}"
    [[chain.tasks]]                           # per-part tasks
    id = "pick_{i}"
    depends_on = ["pick_{prev}"]
    ...

Each part expands every ``chain.tasks`` / ``chain.events`` entry in order (part-major).
Placeholders: ``{i}`` (1-based part number), ``{prev}`` (i - 1; a ``depends_on`` entry
that contains ``{prev}`` is dropped for the first part, elsewhere ``{prev}`` is an error
there), ``{name}`` (part value > chain default > job parameter), and for a bool
``{name?A:B}`` (A if true, else B). A string that is exactly one placeholder takes the
value's type (``dwell_s = "{wheel_s}"`` is a number); inside longer text the value is
formatted. ``{robot}`` is never substituted at parse time. Unknown placeholders are errors.

Validation (:class:`~multiflex_core.errors.JobSpecError`, naming task and field): unknown
or misspelled fields, wrong types, NaN / infinite numbers, out-of-range values, empty
tasks, duplicate ids, unknown dependency / robot / station / event, dependency cycles
(:class:`~multiflex_core.errors.DependencyCycleError`, printed ``a -> b -> c -> a`` where
``a -> b`` reads "a depends on b"), bad pinning, ``run_if`` on an undeclared outcome, joint
goals or waypoints outside a robot's limits, poses a robot cannot reach
(``cell.is_reachable``), and size limits (:data:`MAX_TASKS`, :data:`MAX_STRING`, ...) so a
hostile map cannot exhaust memory or time.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from multiflex_core.errors import JobSpecError, JointLimitError
from multiflex_core.subtasks import SubtaskType
from multiflex_core.tasks import (
    MAX_DEPENDENCIES,
    MAX_DURATION_S,
    MAX_EVENTS,
    MAX_FILE_BYTES,
    MAX_PARAMETERS,
    MAX_PARTS,
    MAX_STRING,
    MAX_SUBTASKS,
    MAX_SWEPT,
    MAX_TASKS,
    MAX_TOTAL_SUBTASKS,
    MAX_TOTAL_WAYPOINTS,
    MAX_WAYPOINTS,
    CellInfo,
    EventSpec,
    FrozenMap,
    Goal,
    GoalKind,
    JobSpec,
    NRMPath,
    PartSpec,
    PathKind,
    RunIf,
    Scalar,
    Subtask,
    SweptShape,
    Task,
    rpy_to_matrix,
    validate_graph,
)

__all__ = ["job_to_mapping", "load_job", "parse_job"]

_MAX_DEPTH = 12  #: nesting depth of the raw mapping walked by the placeholder substitution
_RESERVED = frozenset({"i", "prev", "robot"})


# ----------------------------------------------------------------------------- parse helpers
def _short(v: Any) -> str:
    try:
        s = repr(v)
    except ValueError:  # e.g. an integer with more digits than Python will print
        return f"<{type(v).__name__}>"
    return s if len(s) <= 40 else s[:37] + "..."


def _tname(v: Any) -> str:
    return {
        bool: "a bool",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        tuple: "a list",
        dict: "a table",
        bytes: "bytes",
    }.get(type(v), type(v).__name__)


def _join(field_: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{field_}[{key}]"
    return f"{field_}.{key}" if field_ else key


def _mapping(v: Any, task: str, field_: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise JobSpecError(task, field_, f"expected a table, got {_tname(v)} {_short(v)}")
    if len(v) > 4 * MAX_PARAMETERS:
        raise JobSpecError(task, field_, f"too many entries ({len(v)})")
    for k in v:
        if not isinstance(k, str):
            raise JobSpecError(task, field_, f"keys must be strings, got {_tname(k)} {_short(k)}")
        if len(k) > MAX_STRING:
            raise JobSpecError(task, field_, f"key longer than {MAX_STRING} characters")
    return v


def _check_keys(
    m: Mapping[str, Any], allowed: Sequence[str], task: str, field_: str, what: str
) -> None:
    for k in m:
        if k not in allowed:
            close = difflib.get_close_matches(k, list(allowed), n=1)
            hint = (
                f" (did you mean '{close[0]}'?)"
                if close
                else f" ({what} takes: {', '.join(sorted(allowed))})"
            )
            raise JobSpecError(task, _join(field_, k), f"unknown field '{k}'{hint}")


def _list(v: Any, task: str, field_: str, max_len: int) -> list[Any] | tuple[Any, ...]:
    if not isinstance(v, list | tuple):
        raise JobSpecError(task, field_, f"expected a list, got {_tname(v)} {_short(v)}")
    if len(v) > max_len:
        raise JobSpecError(task, field_, f"too many entries ({len(v)} > {max_len})")
    return v


def _str(v: Any, task: str, field_: str, *, allow_empty: bool = False) -> str:
    if not isinstance(v, str):
        raise JobSpecError(task, field_, f"expected a string, got {_tname(v)} {_short(v)}")
    if len(v) > MAX_STRING:
        raise JobSpecError(task, field_, f"longer than {MAX_STRING} characters")
    if not v and not allow_empty:
        raise JobSpecError(task, field_, "must not be empty")
    return v


_ID_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.:/\-]*")


def _ident(v: Any, task: str, field_: str, what: str = "an id") -> str:
    s = _str(v, task, field_)
    if not _ID_RE.fullmatch(s):
        raise JobSpecError(
            task,
            field_,
            f"'{s}' is not a valid {what} (letters, digits, _ . : / -; no spaces or braces)",
        )
    return s


def _float(
    v: Any,
    task: str,
    field_: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise JobSpecError(task, field_, f"expected a number, got {_tname(v)} {_short(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise JobSpecError(task, field_, "is too large") from None
    if math.isnan(x):
        raise JobSpecError(task, field_, "is NaN")
    if math.isinf(x):
        raise JobSpecError(task, field_, "is infinite")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise JobSpecError(task, field_, f"{x:g} must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and x > hi:
        raise JobSpecError(task, field_, f"{x:g} must be <= {hi:g}")
    return x


def _int(v: Any, task: str, field_: str, *, lo: int = -(2**31), hi: int = 2**31 - 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise JobSpecError(task, field_, f"expected an integer, got {_tname(v)} {_short(v)}")
    if not lo <= v <= hi:
        raise JobSpecError(task, field_, f"{_short(v)} must be in [{lo}, {hi}]")
    return int(v)


def _vec(
    v: Any, task: str, field_: str, n: int | None = None, max_len: int = 64
) -> tuple[float, ...]:
    seq = _list(v, task, field_, max_len)
    if n is not None and len(seq) != n:
        raise JobSpecError(task, field_, f"expected {n} numbers, got {len(seq)}")
    if all(type(x) is float or type(x) is int for x in seq):  # fast path (bool is not int here)
        try:
            out = tuple(map(float, seq))
        except OverflowError:
            out = ()
        if len(out) == len(seq) and all(map(math.isfinite, out)):
            return out
    return tuple(_float(x, task, _join(field_, k)) for k, x in enumerate(seq))


def _vec3(v: Any, task: str, field_: str) -> tuple[float, float, float]:
    a, b, c = _vec(v, task, field_, 3)
    return (a, b, c)


def _scalar(v: Any, task: str, field_: str) -> Scalar:
    if isinstance(v, str):
        return _str(v, task, field_, allow_empty=True)
    if isinstance(v, bool):
        return v
    if isinstance(v, int):
        return _int(v, task, field_, lo=-(2**53), hi=2**53)
    if isinstance(v, float):
        return _float(v, task, field_)
    raise JobSpecError(
        task, field_, f"expected a number, string or bool, got {_tname(v)} {_short(v)}"
    )


def _params(v: Any, task: str, field_: str) -> dict[str, Scalar]:
    m = _mapping(v, task, field_)
    if len(m) > MAX_PARAMETERS:
        raise JobSpecError(task, field_, f"too many parameters ({len(m)} > {MAX_PARAMETERS})")
    out: dict[str, Scalar] = {}
    for k, x in m.items():
        f = _join(field_, k)
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
            raise JobSpecError(task, f, f"parameter name '{k}' must be an identifier")
        if k in _RESERVED:
            raise JobSpecError(task, f, f"'{k}' is reserved ({', '.join(sorted(_RESERVED))})")
        out[k] = _scalar(x, task, f)
    return out


# ----------------------------------------------------------------------------- placeholders
_PH_RE = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)(?:\?([^{}:]*):([^{}]*))?\}")


def _fmt(v: Scalar) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v) if not isinstance(v, float) else repr(v)


class _Subst:
    """Placeholder substitution over a raw (TOML / msgpack) structure."""

    def __init__(self, values: Mapping[str, Scalar], task: str, first_part: bool = False) -> None:
        self.values = values
        self.task = task
        self.first_part = first_part

    def _value(self, name: str, a: str | None, b: str | None, field_: str) -> Scalar:
        if name == "prev" and self.first_part:
            raise JobSpecError(self.task, field_, "'{prev}' is undefined for the first part")
        if name not in self.values:
            known = ", ".join(sorted(self.values)) or "none"
            raise JobSpecError(
                self.task, field_, f"unknown placeholder '{{{name}}}' (known: {known})"
            )
        v = self.values[name]
        if a is not None:
            if not isinstance(v, bool):
                raise JobSpecError(
                    self.task,
                    field_,
                    f"'{{{name}?{a}:{b}}}' needs a bool parameter, '{name}' is {_short(v)}",
                )
            return a if v else (b or "")
        return v

    def string(self, s: str, field_: str) -> Scalar:
        m = _PH_RE.fullmatch(s)
        if m is not None and m.group(1) != "robot":
            return self._value(m.group(1), m.group(2), m.group(3), field_)

        def rep(mm: re.Match[str]) -> str:
            if mm.group(1) == "robot" and mm.group(2) is None:
                return mm.group(0)
            return _fmt(self._value(mm.group(1), mm.group(2), mm.group(3), field_))

        out = _PH_RE.sub(rep, s)
        if len(out) > MAX_STRING:
            raise JobSpecError(
                self.task, field_, f"longer than {MAX_STRING} characters after substitution"
            )
        return out

    def walk(self, v: Any, field_: str, depth: int = 0) -> Any:
        if depth > _MAX_DEPTH:
            raise JobSpecError(self.task, field_, "nested too deeply")
        if isinstance(v, str):
            if len(v) > MAX_STRING:
                raise JobSpecError(self.task, field_, f"longer than {MAX_STRING} characters")
            return self.string(v, field_) if "{" in v else v
        if isinstance(v, Mapping):
            m = _mapping(v, self.task, field_)
            out: dict[str, Any] = {}
            for k, x in m.items():
                f = _join(field_, k)
                if k == "depends_on" and self.first_part and isinstance(x, list | tuple):
                    x = [d for d in x if not (isinstance(d, str) and "{prev}" in d)]
                out[k] = self.walk(x, f, depth + 1)
            return out
        if isinstance(v, list | tuple):
            if len(v) > MAX_TASKS:
                raise JobSpecError(self.task, field_, f"too many entries ({len(v)})")
            if all(type(x) is float or type(x) is int for x in v):  # a row of numbers
                return list(v)
            return [self.walk(x, _join(field_, k), depth + 1) for k, x in enumerate(v)]
        return v


# ----------------------------------------------------------------------------- goal / subtask
_GOAL_KEYS = (
    "joints",
    "joints_deg",
    "xyz",
    "rpy",
    "rpy_deg",
    "tool_in_world",
    "station",
    "offset_xyz",
    "offset_z",
)


def _parse_goal(v: Any, task: str, field_: str) -> Goal:
    m = _mapping(v, task, field_)
    _check_keys(m, _GOAL_KEYS, task, field_, "a goal")
    groups = [
        g
        for g, keys in (
            ("joints", ("joints", "joints_deg")),
            ("pose", ("xyz", "tool_in_world")),
            ("station", ("station",)),
        )
        if any(k in m for k in keys)
    ]
    if len(groups) != 1:
        what = "none" if not groups else " and ".join(groups)
        raise JobSpecError(
            task,
            field_,
            f"a goal needs exactly one of joints / joints_deg, xyz + rpy(_deg) / tool_in_world, "
            f"station (got {what})",
        )
    kind = groups[0]
    extra = [k for k in m if k in ("offset_xyz", "offset_z")]
    if extra and kind != "station":
        raise JobSpecError(task, _join(field_, extra[0]), "offsets apply to station goals only")
    if kind == "joints":
        if "joints" in m and "joints_deg" in m:
            raise JobSpecError(task, field_, "give joints [rad] or joints_deg, not both")
        if "joints" in m:
            return Goal(
                GoalKind.JOINTS, joints=_vec(m["joints"], task, _join(field_, "joints"), max_len=16)
            )
        deg = _vec(m["joints_deg"], task, _join(field_, "joints_deg"), max_len=16)
        return Goal(GoalKind.JOINTS, joints=tuple(math.radians(x) for x in deg))
    if kind == "pose":
        if "tool_in_world" in m:
            for k in ("xyz", "rpy", "rpy_deg"):
                if k in m:
                    raise JobSpecError(
                        task, _join(field_, k), "give tool_in_world or xyz + rpy, not both"
                    )
            f = _join(field_, "tool_in_world")
            rows = _list(m["tool_in_world"], task, f, 4)
            if len(rows) != 4:
                raise JobSpecError(task, f, "expected a 4x4 matrix")
            mat = np.array([_vec(r, task, _join(f, k), 4) for k, r in enumerate(rows)])
        else:
            f = _join(field_, "xyz")
            xyz = _vec3(m["xyz"], task, f)
            if ("rpy" in m) == ("rpy_deg" in m):
                raise JobSpecError(
                    task, field_, "a pose goal with xyz needs exactly one of rpy [rad] or rpy_deg"
                )
            rpy: tuple[float, ...]
            if "rpy" in m:
                rpy = _vec3(m["rpy"], task, _join(field_, "rpy"))
            else:
                rpy = tuple(
                    math.radians(x) for x in _vec3(m["rpy_deg"], task, _join(field_, "rpy_deg"))
                )
            mat = np.eye(4)
            mat[:3, :3] = rpy_to_matrix(rpy)
            mat[:3, 3] = xyz
        _check_rigid(mat, task, field_)
        return Goal(GoalKind.POSE, pose=tuple(float(x) for x in mat.reshape(16)))
    station = _str(m["station"], task, _join(field_, "station"))
    offset_xyz = (
        _vec3(m["offset_xyz"], task, _join(field_, "offset_xyz"))
        if "offset_xyz" in m
        else (0.0, 0.0, 0.0)
    )
    offset_z = (
        _float(m["offset_z"], task, _join(field_, "offset_z"), lo=-10.0, hi=10.0)
        if "offset_z" in m
        else 0.0
    )
    for axis, x in enumerate(offset_xyz):
        if abs(x) > 10.0:
            raise JobSpecError(
                task, _join(_join(field_, "offset_xyz"), axis), f"{x:g} m is not a plausible offset"
            )
    return Goal(GoalKind.STATION, station=station, offset_xyz=offset_xyz, offset_z=offset_z)


def _check_rigid(mat: NDArray[np.float64], task: str, field_: str) -> None:
    R = mat[:3, :3]
    if not np.allclose(mat[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise JobSpecError(
            task, field_, "pose: the last row of a 4x4 transform must be [0, 0, 0, 1]"
        )
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise JobSpecError(task, field_, "pose: the rotation part is not a rotation matrix")
    if np.any(np.abs(mat[:3, 3]) > 100.0):
        raise JobSpecError(task, field_, "pose: position is not plausible (> 100 m)")


_COMMON = ("type", "label", "bundle")
_TYPE_KEYS: dict[SubtaskType, tuple[str, ...]] = {
    SubtaskType.IDLE: (*_COMMON, "duration_s"),
    SubtaskType.RM: (*_COMMON, "goal", "speed"),
    SubtaskType.NRM: (
        *_COMMON,
        "to",
        "waypoints",
        "waypoints_deg",
        "poses",
        "speed",
        "speed_mps",
        "dwell_s",
    ),
    SubtaskType.NMA: (*_COMMON, "action", "duration_s", "swept", "outcomes", "simulated_outcome"),
}
_ALL_SUB_KEYS = tuple(dict.fromkeys(k for keys in _TYPE_KEYS.values() for k in keys))
_TYPE_NAMES = {
    "idle": SubtaskType.IDLE,
    "rm": SubtaskType.RM,
    "nrm": SubtaskType.NRM,
    "nma": SubtaskType.NMA,
}


def _parse_swept(v: Any, task: str, field_: str) -> SweptShape:
    m = _mapping(v, task, field_)
    kind = _str(m.get("type", ""), task, _join(field_, "type"), allow_empty=True)
    if kind == "sphere":
        _check_keys(m, ("type", "center", "radius"), task, field_, "a sphere")
        if "center" not in m:
            raise JobSpecError(
                task, _join(field_, "center"), "a sphere needs center = [x, y, z] [m]"
            )
        c = _vec3(m["center"], task, _join(field_, "center"))
        p0 = p1 = c
    elif kind == "capsule":
        _check_keys(m, ("type", "p0", "p1", "radius"), task, field_, "a capsule")
        for k in ("p0", "p1"):
            if k not in m:
                raise JobSpecError(
                    task, _join(field_, k), "a capsule needs p0 and p1 = [x, y, z] [m]"
                )
        p0 = _vec3(m["p0"], task, _join(field_, "p0"))
        p1 = _vec3(m["p1"], task, _join(field_, "p1"))
    else:
        raise JobSpecError(
            task,
            _join(field_, "type"),
            f"swept shape type must be 'sphere' or 'capsule', got {_short(kind)}",
        )
    if "radius" not in m:
        raise JobSpecError(task, _join(field_, "radius"), "missing radius [m]")
    r = _float(m["radius"], task, _join(field_, "radius"), lo=0.0, hi=5.0, lo_open=True)
    for p in (p0, p1):
        if any(abs(x) > 5.0 for x in p):
            raise JobSpecError(
                task, field_, "swept shape point is not plausible (> 5 m from the tool)"
            )
    return SweptShape(p0, p1, r)


def _parse_subtask(v: Any, task: str, field_: str) -> Subtask:
    m = _mapping(v, task, field_)
    if "type" not in m:
        raise JobSpecError(
            task, _join(field_, "type"), "missing sub-task type (Idle, RM, NRM or NMA)"
        )
    tname = _str(m["type"], task, _join(field_, "type"))
    st = _TYPE_NAMES.get(tname.lower())
    if st is None:
        raise JobSpecError(
            task, _join(field_, "type"), f"unknown sub-task type '{tname}' (Idle, RM, NRM, NMA)"
        )
    allowed = _TYPE_KEYS[st]
    for k in m:
        if k not in allowed and k in _ALL_SUB_KEYS:
            raise JobSpecError(
                task,
                _join(field_, k),
                f"field '{k}' is not used by an {st.label} sub-task "
                f"({st.label} takes: {', '.join(allowed[1:])})",
            )
    _check_keys(m, allowed, task, field_, f"an {st.label} sub-task")
    kw: dict[str, Any] = {}
    if "label" in m:
        kw["label"] = _str(m["label"], task, _join(field_, "label"), allow_empty=True)
    if "bundle" in m:
        kw["bundle"] = _ident(m["bundle"], task, _join(field_, "bundle"), "bundle id")

    def need(key: str, what: str) -> Any:
        if key not in m:
            raise JobSpecError(
                task, _join(field_, key), f"an {st.label} sub-task needs {key} ({what})"
            )
        return m[key]

    if "duration_s" in allowed and (st is SubtaskType.IDLE or "duration_s" in m):
        kw["duration_s"] = _float(
            need("duration_s", "[s]"), task, _join(field_, "duration_s"), lo=0.0, hi=MAX_DURATION_S
        )
    if "speed" in m:
        kw["speed"] = _float(m["speed"], task, _join(field_, "speed"), lo=0.0, hi=1.0, lo_open=True)
    if st is SubtaskType.RM:
        kw["goal"] = _parse_goal(need("goal", "a goal table"), task, _join(field_, "goal"))
    elif st is SubtaskType.NRM:
        given = [k for k in ("to", "waypoints", "waypoints_deg", "poses") if k in m]
        if len(given) != 1:
            raise JobSpecError(
                task,
                field_,
                "an NRM sub-task needs exactly one of to, waypoints, waypoints_deg, poses"
                + (f" (got {', '.join(given)})" if given else ""),
            )
        key = given[0]
        f = _join(field_, key)
        if key == "to":
            g = _parse_goal(m["to"], task, f)
            if g.kind is GoalKind.JOINTS:
                raise JobSpecError(
                    task,
                    f,
                    "a straight-line NRM goes to a pose or station; use waypoints for joints",
                )
            kw["path"] = NRMPath(PathKind.LINE, to=g)
        elif key == "poses":
            seq = _list(m["poses"], task, f, MAX_WAYPOINTS)
            if not seq:
                raise JobSpecError(task, f, "needs at least one pose")
            goals = tuple(_parse_goal(x, task, _join(f, k)) for k, x in enumerate(seq))
            for w, g in enumerate(goals):
                if g.kind is GoalKind.JOINTS:
                    raise JobSpecError(
                        task, _join(f, w), "poses are pose or station goals, not joints"
                    )
            kw["path"] = NRMPath(PathKind.POSES, poses=goals)
        else:
            seq = _list(m[key], task, f, MAX_WAYPOINTS)
            if not seq:
                raise JobSpecError(task, f, "needs at least one waypoint")
            wps = [_vec(x, task, _join(f, k), max_len=16) for k, x in enumerate(seq)]
            if key == "waypoints_deg":
                wps = [tuple(math.radians(x) for x in w) for w in wps]
            kw["path"] = NRMPath(PathKind.JOINTS, waypoints=tuple(wps))
        if "speed_mps" in m:
            kw["speed_mps"] = _float(
                m["speed_mps"], task, _join(field_, "speed_mps"), lo=0.0, hi=10.0, lo_open=True
            )
        if "dwell_s" in m:
            kw["dwell_s"] = _float(
                m["dwell_s"], task, _join(field_, "dwell_s"), lo=0.0, hi=MAX_DURATION_S
            )
    elif st is SubtaskType.NMA:
        kw["action"] = _str(need("action", "e.g. 'grasp'"), task, _join(field_, "action"))
        if "duration_s" not in m:
            need("duration_s", "[s]")
        if "swept" in m:
            seq = _list(m["swept"], task, _join(field_, "swept"), MAX_SWEPT)
            kw["swept"] = tuple(
                _parse_swept(x, task, _join(_join(field_, "swept"), k)) for k, x in enumerate(seq)
            )
        if "outcomes" in m:
            f = _join(field_, "outcomes")
            seq = _list(m["outcomes"], task, f, 64)
            outs = tuple(_ident(x, task, _join(f, k), "outcome") for k, x in enumerate(seq))
            if len(outs) < 2:
                raise JobSpecError(task, f, "a branching action needs at least two outcomes")
            if len(set(outs)) != len(outs):
                raise JobSpecError(task, f, "outcomes listed twice")
            kw["outcomes"] = outs
        if "simulated_outcome" in m:
            f = _join(field_, "simulated_outcome")
            so = _str(m["simulated_outcome"], task, f)
            if so not in kw.get("outcomes", ()):
                raise JobSpecError(
                    task,
                    f,
                    f"'{so}' is not one of the declared outcomes {list(kw.get('outcomes', ()))}",
                )
            kw["simulated_outcome"] = so
    return Subtask(type=st, **kw)


# ----------------------------------------------------------------------------- task
_TASK_KEYS = (
    "id",
    "subtasks",
    "depends_on",
    "robots",
    "same_robot_as",
    "wait_event",
    "run_if",
    "priority",
    "part",
    "description",
)


def _parse_task(v: Any, label: str, field_: str, cell_robots: Sequence[str]) -> Task:
    m = _mapping(v, label, field_)
    if "id" not in m:
        raise JobSpecError(label, _join(field_, "id"), "missing task id")
    tid = _ident(m["id"], label, _join(field_, "id"), "task id")
    _check_keys(m, _TASK_KEYS, tid, "", "a task")
    if "subtasks" not in m:
        raise JobSpecError(tid, "subtasks", "a task needs at least one sub-task (missing subtasks)")
    seq = _list(m["subtasks"], tid, "subtasks", MAX_SUBTASKS)
    if not seq:
        raise JobSpecError(
            tid, "subtasks", "a task needs at least one sub-task (the list is empty)"
        )
    subs = tuple(_parse_subtask(x, tid, f"subtasks[{k}]") for k, x in enumerate(seq))
    # bundles must be contiguous
    seen_closed: set[str] = set()
    for k, s in enumerate(subs):
        prev = subs[k - 1].bundle if k else None
        if s.bundle is not None and s.bundle != prev:
            if s.bundle in seen_closed:
                raise JobSpecError(
                    tid,
                    f"subtasks[{k}].bundle",
                    f"bundle '{s.bundle}' is split: a bundle must be consecutive sub-tasks",
                )
        if prev is not None and prev != s.bundle:
            seen_closed.add(prev)
    deps: list[str] = []
    if "depends_on" in m:
        dl = _list(m["depends_on"], tid, "depends_on", MAX_TASKS)
        seen: set[str] = set()
        for k, d in enumerate(dl):
            did = _ident(d, tid, f"depends_on[{k}]", "task id")
            if did in seen:
                raise JobSpecError(tid, f"depends_on[{k}]", f"'{did}' is listed twice")
            seen.add(did)
            deps.append(did)
    if "robots" in m:
        rl = _list(m["robots"], tid, "robots", 256)
        if not rl:
            raise JobSpecError(tid, "robots", "no robot is allowed to do this task (empty list)")
        robots_in: list[str] = []
        for k, r in enumerate(rl):
            name = _str(r, tid, f"robots[{k}]")
            if name not in cell_robots:
                raise JobSpecError(
                    tid,
                    f"robots[{k}]",
                    f"unknown robot '{name}' (cell robots: {', '.join(cell_robots)})",
                )
            if name in robots_in:
                raise JobSpecError(tid, f"robots[{k}]", f"robot '{name}' is listed twice")
            robots_in.append(name)
        robots = tuple(r for r in cell_robots if r in robots_in)
    else:
        robots = tuple(cell_robots)
    same = (
        _ident(m["same_robot_as"], tid, "same_robot_as", "task id")
        if "same_robot_as" in m
        else None
    )
    wait = _ident(m["wait_event"], tid, "wait_event", "event name") if "wait_event" in m else None
    run_if = None
    if "run_if" in m:
        rm = _mapping(m["run_if"], tid, "run_if")
        _check_keys(rm, ("task", "outcome"), tid, "run_if", "run_if")
        for key in ("task", "outcome"):
            if key not in rm:
                raise JobSpecError(tid, f"run_if.{key}", "run_if needs task and outcome")
        run_if = RunIf(
            _ident(rm["task"], tid, "run_if.task", "task id"),
            _ident(rm["outcome"], tid, "run_if.outcome", "outcome"),
        )
        if run_if.task not in deps:
            deps.append(run_if.task)
    priority = (
        _int(m["priority"], tid, "priority", lo=-1_000_000, hi=1_000_000) if "priority" in m else 0
    )
    part = _int(m["part"], tid, "part", lo=0, hi=10**9) if "part" in m else None
    desc = (
        _str(m["description"], tid, "description", allow_empty=True) if "description" in m else ""
    )
    return Task(tid, subs, tuple(deps), robots, same, wait, run_if, priority, part, desc)


def _validate_cell(tasks: Sequence[Task], cell: CellInfo) -> None:
    """Stations, joint limits and reachability, for every robot each task allows."""
    stations = set(cell.station_names)
    limits: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    reach_fn: Callable[[str, Goal], bool | None] | None = getattr(cell, "is_reachable", None)
    reach_cache: dict[tuple[str, Goal], bool | None] = {}

    def lim(robot: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if robot not in limits:
            lo, hi = cell.joint_limits(robot)
            limits[robot] = (np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))
        return limits[robot]

    def check_q(q: tuple[float, ...], robot: str, task: str, field_: str) -> None:
        lo, hi = lim(robot)
        if len(q) != lo.shape[0]:
            raise JobSpecError(
                task,
                field_,
                f"expected {lo.shape[0]} joint values for robot '{robot}', got {len(q)}",
            )
        for j, x in enumerate(q):
            if x < lo[j] - 1e-9 or x > hi[j] + 1e-9:
                e = JointLimitError(j, x, float(lo[j]), float(hi[j]), where=f"robot '{robot}'")
                raise JobSpecError(task, field_, str(e))

    def check_goal(g: Goal, robot: str, task: str, field_: str) -> None:
        if g.kind is GoalKind.JOINTS:
            check_q(g.joints, robot, task, _join(field_, "joints"))
            return
        rg = g.resolve(robot)
        if rg.kind is GoalKind.STATION and rg.station not in stations:
            via = f" (from '{g.station}' for robot '{robot}')" if rg.station != g.station else ""
            close = difflib.get_close_matches(rg.station, sorted(stations), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise JobSpecError(
                task, _join(field_, "station"), f"unknown station '{rg.station}'{via}{hint}"
            )
        if reach_fn is None:
            return
        key = (robot, rg)
        if key not in reach_cache:
            reach_cache[key] = reach_fn(robot, rg)
        if reach_cache[key] is False:
            what = f"station '{rg.station}'" if rg.kind is GoalKind.STATION else "pose"
            raise JobSpecError(task, field_, f"{what} is not reachable by robot '{robot}'")

    for t in tasks:
        for robot in t.robots:
            for k, s in enumerate(t.subtasks):
                f = f"subtasks[{k}]"
                if s.goal is not None:
                    check_goal(s.goal, robot, t.id, f + ".goal")
                if s.path is not None:
                    p = s.path
                    if p.kind is PathKind.JOINTS:
                        for w, q in enumerate(p.waypoints):
                            check_q(q, robot, t.id, f"{f}.waypoints[{w}]")
                    elif p.kind is PathKind.LINE and p.to is not None:
                        check_goal(p.to, robot, t.id, f + ".to")
                    else:
                        for w, g in enumerate(p.poses):
                            check_goal(g, robot, t.id, f"{f}.poses[{w}]")


# ----------------------------------------------------------------------------- job
_JOB_KEYS = ("job", "parameters", "events", "tasks", "chain", "part_data")
_CHAIN_KEYS = ("name", "parts", "count", "defaults", "tasks", "events")


def _parse_event(v: Any, label: str, field_: str) -> EventSpec:
    m = _mapping(v, label, field_)
    _check_keys(m, ("name", "at_s"), label, field_, "an event")
    if "name" not in m:
        raise JobSpecError(label, _join(field_, "name"), "an event needs a name")
    name = _ident(m["name"], label, _join(field_, "name"), "event name")
    at = (
        _float(m["at_s"], label, _join(field_, "at_s"), lo=0.0, hi=MAX_DURATION_S)
        if "at_s" in m
        else None
    )
    return EventSpec(name, at)


def _expand_chain(
    c: Any, k: int, job_params: Mapping[str, Scalar], n_so_far: int
) -> tuple[list[tuple[Any, str]], list[tuple[Any, str]], list[PartSpec]]:
    """Expand one ``[[chain]]``: (raw tasks with error labels, raw events, part data)."""
    where = f"chain[{k}]"
    m = _mapping(c, "", where)
    _check_keys(m, _CHAIN_KEYS, "", where, "a chain")
    name = (
        _ident(m["name"], "", _join(where, "name"), "chain name")
        if "name" in m
        else f"chain{k + 1}"
    )
    where = f"chain '{name}'"
    defaults = _params(m["defaults"], "", _join(where, "defaults")) if "defaults" in m else {}
    if "parts" in m and "count" in m:
        raise JobSpecError("", where, "give parts or count, not both")
    if "parts" in m:
        raw_parts = _list(m["parts"], "", _join(where, "parts"), MAX_PARTS)
        parts = [_params(p, "", f"{where}.parts[{j}]") for j, p in enumerate(raw_parts)]
    elif "count" in m:
        parts = [{} for _ in range(_int(m["count"], "", _join(where, "count"), lo=0, hi=MAX_PARTS))]
    else:
        raise JobSpecError("", where, "a chain needs parts = [...] or count = N")
    if "tasks" not in m:
        raise JobSpecError("", _join(where, "tasks"), "a chain needs at least one task")
    tmpl = _list(m["tasks"], "", _join(where, "tasks"), MAX_TASKS)
    if not tmpl:
        raise JobSpecError("", _join(where, "tasks"), "a chain needs at least one task")
    ev_tmpl = _list(m["events"], "", _join(where, "events"), MAX_EVENTS) if "events" in m else []
    if n_so_far + len(parts) * len(tmpl) > MAX_TASKS:
        raise JobSpecError("", where, f"expands to more than {MAX_TASKS} tasks")
    if len(parts) * len(ev_tmpl) > MAX_EVENTS:
        raise JobSpecError("", where, f"expands to more than {MAX_EVENTS} events")
    for t in tmpl:
        if isinstance(t, Mapping) and "part" in t:
            raise JobSpecError(
                str(t.get("id", "")), "part", "chain tasks get their part number automatically"
            )
    out_tasks: list[tuple[Any, str]] = []
    out_events: list[tuple[Any, str]] = []
    out_parts: list[PartSpec] = []
    for i, part in enumerate(parts, start=1):
        values: dict[str, Scalar] = {**job_params, **defaults, **part, "i": i}
        if i > 1:
            values["prev"] = i - 1
        label_suffix = f" ({where}, part {i})"
        for j, t in enumerate(tmpl):
            raw_id = t.get("id") if isinstance(t, Mapping) else None
            label = (raw_id if isinstance(raw_id, str) else f"tasks[{j}]")[:MAX_STRING]
            if isinstance(raw_id, str) and len(raw_id) <= MAX_STRING:
                # name errors by the concrete id when the id itself substitutes cleanly
                try:
                    sid = _Subst(values, label + label_suffix, first_part=(i == 1)).string(
                        raw_id, "id"
                    )
                except JobSpecError:
                    sid = None
                if isinstance(sid, str):
                    label = sid
            label += label_suffix
            sub = _Subst(values, label, first_part=(i == 1))
            rt = sub.walk(t, "")
            if isinstance(rt, dict):
                rt["part"] = i
            out_tasks.append((rt, label))
        for j, e in enumerate(ev_tmpl):
            label = f"{where}, part {i}"
            rt = _Subst(values, "", first_part=(i == 1)).walk(e, f"{label}: events[{j}]")
            out_events.append((rt, f"{label}: events[{j}]"))
        out_parts.append(PartSpec(name, i, FrozenMap({**defaults, **part})))
    return out_tasks, out_events, out_parts


def parse_job(mapping: Mapping[str, Any], cell: CellInfo) -> JobSpec:
    """Parse and validate a job given as a TOML-loaded dict or a decoded msgpack map.

    Args:
        mapping: the job (see the module docstring for the structure).
        cell: the cell (robots, stations, joint limits, reachability).

    Returns:
        The validated :class:`JobSpec`; chains are expanded into concrete tasks.

    Raises:
        JobSpecError: anything invalid, naming the task and field.
        DependencyCycleError: the dependencies form a cycle.
    """
    m = _mapping(mapping, "", "")
    _check_keys(m, _JOB_KEYS, "", "", "a job")
    name, description = "job", ""
    if "job" in m:
        jm = _mapping(m["job"], "", "job")
        _check_keys(jm, ("name", "description"), "", "job", "[job]")
        if "name" in jm:
            name = _ident(jm["name"], "", "job.name", "job name")
        if "description" in jm:
            description = _str(jm["description"], "", "job.description", allow_empty=True)
    params = _params(m["parameters"], "", "parameters") if "parameters" in m else {}
    cell_robots = tuple(cell.robot_names)
    if not cell_robots:
        raise JobSpecError("", "", "the cell has no robots")

    raw_tasks: list[tuple[Any, str]] = []
    if "tasks" in m:
        plain = _list(m["tasks"], "", "tasks", MAX_TASKS)
        for j, t in enumerate(plain):
            raw_id = t.get("id") if isinstance(t, Mapping) else None
            label = raw_id[:MAX_STRING] if isinstance(raw_id, str) else f"tasks[{j}]"
            raw_tasks.append((_Subst(params, label).walk(t, ""), label))
    raw_events: list[tuple[Any, str]] = []
    if "events" in m:
        for j, e in enumerate(_list(m["events"], "", "events", MAX_EVENTS)):
            raw_events.append((_Subst(params, "").walk(e, f"events[{j}]"), f"events[{j}]"))
    parts: list[PartSpec] = []
    if "chain" in m:
        chains = _list(m["chain"], "", "chain", 256)
        for k, c in enumerate(chains):
            ct, ce, cp = _expand_chain(c, k, params, len(raw_tasks))
            raw_tasks.extend(ct)
            raw_events.extend(ce)
            parts.extend(cp)
    if "part_data" in m:
        for j, p in enumerate(_list(m["part_data"], "", "part_data", MAX_PARTS)):
            pm = _mapping(p, "", f"part_data[{j}]")
            _check_keys(pm, ("chain", "index", "params"), "", f"part_data[{j}]", "part_data")
            parts.append(
                PartSpec(
                    _ident(pm.get("chain", ""), "", f"part_data[{j}].chain", "chain name"),
                    _int(pm.get("index"), "", f"part_data[{j}].index", lo=0, hi=MAX_PARTS),
                    FrozenMap(_params(pm.get("params", {}), "", f"part_data[{j}].params")),
                )
            )
    if len(raw_tasks) > MAX_TASKS:
        raise JobSpecError("", "tasks", f"too many tasks ({len(raw_tasks)} > {MAX_TASKS})")
    if not raw_tasks:
        raise JobSpecError("", "tasks", "the job has no tasks")

    tasks: list[Task] = []
    n_edges = n_subtasks = n_points = 0
    for rt, label in raw_tasks:
        t = _parse_task(rt, label, "", cell_robots)
        tasks.append(t)
        n_edges += len(t.depends_on)
        n_subtasks += len(t.subtasks)
        for s in t.subtasks:
            if s.path is not None:
                n_points += len(s.path.waypoints) + len(s.path.poses)
        if n_edges > MAX_DEPENDENCIES:
            raise JobSpecError(
                "", "depends_on", f"too many dependencies in the job (> {MAX_DEPENDENCIES})"
            )
        if n_subtasks > MAX_TOTAL_SUBTASKS:
            raise JobSpecError(
                "", "subtasks", f"too many sub-tasks in the job (> {MAX_TOTAL_SUBTASKS})"
            )
        if n_points > MAX_TOTAL_WAYPOINTS:
            raise JobSpecError(
                "", "subtasks", f"too many path points in the job (> {MAX_TOTAL_WAYPOINTS})"
            )
    events: list[EventSpec] = []
    ev_names: set[str] = set()
    for re_, label in raw_events:
        ev = _parse_event(re_, "", label)
        if ev.name in ev_names:
            raise JobSpecError("", label, f"event '{ev.name}' is declared twice")
        ev_names.add(ev.name)
        events.append(ev)
    for t in tasks:
        if t.wait_event is not None and t.wait_event not in ev_names:
            known = ", ".join(sorted(ev_names)[:8]) or "none declared"
            raise JobSpecError(
                t.id,
                "wait_event",
                f"waits on undeclared event '{t.wait_event}' (declare it in [[events]]; "
                f"known: {known})",
            )
    validate_graph(tasks)
    _validate_cell(tasks, cell)
    return JobSpec(name, tuple(tasks), FrozenMap(params), tuple(events), tuple(parts), description)


def load_job(path: str | Path, cell: CellInfo) -> JobSpec:
    """Read a TOML job file and :func:`parse_job` it.

    Raises:
        JobSpecError: unreadable / malformed file (the message names the file) or invalid job.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise JobSpecError("", "", f"{p}: cannot read job file ({e.strerror})") from e
    if len(data) > MAX_FILE_BYTES:
        raise JobSpecError("", "", f"{p}: job file larger than {MAX_FILE_BYTES} bytes")
    try:
        raw = tomllib.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise JobSpecError("", "", f"{p}: not valid TOML: {e}") from e
    except RecursionError:  # tomllib recurses per nesting level (found by the decoder fuzz tests)
        raise JobSpecError(
            "", "", f"{p}: not valid TOML: arrays or tables nested too deeply"
        ) from None
    return parse_job(raw, cell)


# ----------------------------------------------------------------------------- canonical mapping
def _goal_map(g: Goal) -> dict[str, Any]:
    if g.kind is GoalKind.JOINTS:
        return {"joints": list(g.joints)}
    if g.kind is GoalKind.POSE:
        return {"tool_in_world": [list(g.pose[4 * r : 4 * r + 4]) for r in range(4)]}
    out: dict[str, Any] = {"station": g.station}
    if g.offset_z != 0.0:
        out["offset_z"] = g.offset_z
    if g.offset_xyz != (0.0, 0.0, 0.0):
        out["offset_xyz"] = list(g.offset_xyz)
    return out


def _subtask_map(s: Subtask) -> dict[str, Any]:
    out: dict[str, Any] = {"type": s.type.label}
    if s.label:
        out["label"] = s.label
    if s.bundle is not None:
        out["bundle"] = s.bundle
    if s.type in (SubtaskType.IDLE, SubtaskType.NMA):
        out["duration_s"] = s.duration_s
    if s.type in (SubtaskType.RM, SubtaskType.NRM) and s.speed != 1.0:
        out["speed"] = s.speed
    if s.goal is not None:
        out["goal"] = _goal_map(s.goal)
    if s.path is not None:
        if s.path.kind is PathKind.LINE and s.path.to is not None:
            out["to"] = _goal_map(s.path.to)
        elif s.path.kind is PathKind.POSES:
            out["poses"] = [_goal_map(g) for g in s.path.poses]
        else:
            out["waypoints"] = [list(w) for w in s.path.waypoints]
    if s.speed_mps is not None:
        out["speed_mps"] = s.speed_mps
    if s.dwell_s:
        out["dwell_s"] = s.dwell_s
    if s.type is SubtaskType.NMA:
        out["action"] = s.action
        if s.swept:
            out["swept"] = [
                {"type": "sphere", "center": list(w.p0), "radius": w.radius}
                if w.is_sphere
                else {"type": "capsule", "p0": list(w.p0), "p1": list(w.p1), "radius": w.radius}
                for w in s.swept
            ]
        if s.outcomes:
            out["outcomes"] = list(s.outcomes)
        if s.simulated_outcome is not None:
            out["simulated_outcome"] = s.simulated_outcome
    return out


def job_to_mapping(job: JobSpec) -> dict[str, Any]:
    """The canonical, expanded form of a job (plain lists / dicts / scalars: msgpack- and
    TOML-friendly). ``parse_job(job_to_mapping(job), cell) == job``.
    """
    tasks: list[dict[str, Any]] = []
    for t in job.tasks:
        d: dict[str, Any] = {
            "id": t.id,
            "robots": list(t.robots),
            "subtasks": [_subtask_map(s) for s in t.subtasks],
        }
        if t.depends_on:
            d["depends_on"] = list(t.depends_on)
        if t.same_robot_as is not None:
            d["same_robot_as"] = t.same_robot_as
        if t.wait_event is not None:
            d["wait_event"] = t.wait_event
        if t.run_if is not None:
            d["run_if"] = {"task": t.run_if.task, "outcome": t.run_if.outcome}
        if t.priority:
            d["priority"] = t.priority
        if t.part is not None:
            d["part"] = t.part
        if t.description:
            d["description"] = t.description
        tasks.append(d)
    out: dict[str, Any] = {"job": {"name": job.name}, "tasks": tasks}
    if job.description:
        out["job"]["description"] = job.description
    if job.parameters:
        out["parameters"] = dict(job.parameters)
    if job.events:
        out["events"] = [
            {"name": e.name} if e.at_s is None else {"name": e.name, "at_s": e.at_s}
            for e in job.events
        ]
    if job.parts:
        out["part_data"] = [
            {"chain": p.chain, "index": p.index, "params": dict(p.params)} for p in job.parts
        ]
    return out
