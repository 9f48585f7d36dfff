"""Job model: tasks, sub-tasks, bundles, branching, events — and the task graph's checks.

A *job* is a DAG of **tasks**; each task is an ordered list of **sub-tasks** of the paper's
four types (:class:`~multiflex_core.subtasks.SubtaskType`, whose semantics —
reactive or not, what the Motion Coordinator reserves — are the table in
:mod:`multiflex_core.subtasks`). This module holds the validated, immutable model the
Task Planner (:mod:`multiflex_core.task_planner`) runs (:class:`JobSpec`, :class:`Task`,
:class:`Subtask`, :class:`Goal`, …), the size limits every job keeps (:data:`MAX_TASKS`,
…), and the graph validation (:func:`validate_graph`: unknown dependencies, cycles,
pinning, branching).

How a job is *written* — the TOML / msgpack job file, its fields, chains and
placeholders — and how it is parsed and validated into this model is
:mod:`multiflex_core.job_file` (:func:`~multiflex_core.job_file.parse_job`,
:func:`~multiflex_core.job_file.load_job`, :func:`~multiflex_core.job_file.job_to_mapping`;
still importable from here).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from multiflex_core.errors import DependencyCycleError, JobSpecError
from multiflex_core.geometry import rpy_to_matrix as _rpy_to_matrix
from multiflex_core.subtasks import SubtaskType

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.job_file import job_to_mapping, load_job, parse_job

__all__ = [
    "MAX_DEPENDENCIES",
    "MAX_EVENTS",
    "MAX_PARTS",
    "MAX_STRING",
    "MAX_SUBTASKS",
    "MAX_TASKS",
    "MAX_TOTAL_SUBTASKS",
    "MAX_TOTAL_WAYPOINTS",
    "MAX_WAYPOINTS",
    "BundleSpan",
    "CellInfo",
    "EventSpec",
    "FrozenMap",
    "Goal",
    "GoalKind",
    "JobSpec",
    "NRMPath",
    "PartSpec",
    "PathKind",
    "RunIf",
    "Subtask",
    "SubtaskType",
    "SweptShape",
    "Task",
    "job_to_mapping",
    "load_job",
    "parse_job",
    "rpy_to_matrix",
    "validate_graph",
]

# ----------------------------------------------------------------------------- limits
MAX_TASKS = 10_000  #: tasks per job (after chain expansion)
MAX_SUBTASKS = 64  #: sub-tasks per task
MAX_STRING = 256  #: characters in any string
MAX_DEPENDENCIES = 100_000  #: dependency edges per job
MAX_WAYPOINTS = 1_000  #: joint waypoints / poses per NRM path
MAX_TOTAL_SUBTASKS = 100_000  #: sub-tasks per job
MAX_TOTAL_WAYPOINTS = 100_000  #: joint waypoints + poses per job
MAX_SWEPT = 64  #: swept shapes per NMA
MAX_PARTS = 10_000  #: parts per chain
MAX_EVENTS = 10_000  #: declared events per job (after expansion)
MAX_PARAMETERS = 1_000  #: job parameters, chain defaults or values per part
MAX_DURATION_S = 86_400.0  #: any duration / time [s]
MAX_FILE_BYTES = 8 * 1024 * 1024  #: job file size

Scalar = str | int | float | bool
_ROBOT = "{robot}"


# ----------------------------------------------------------------------------- model
class GoalKind(Enum):
    """How a goal is given."""

    JOINTS = "joints"  #: a joint vector [rad]
    POSE = "pose"  #: a tool pose in the world frame
    STATION = "station"  #: a named station pose of the cell (+ offsets)


class PathKind(Enum):
    """How an NRM path is given."""

    LINE = "line"  #: straight Cartesian line from the current tool pose to ``to``
    JOINTS = "joints"  #: joint waypoints [rad] (current configuration prepended)
    POSES = "poses"  #: Cartesian polyline from the current tool pose through ``poses``


def rpy_to_matrix(rpy: Sequence[float]) -> NDArray[np.float64]:
    r"""Fixed-axis roll-pitch-yaw [rad] to a rotation matrix, :math:`R_z(y) R_y(p) R_x(r)`.

    Args:
        rpy: (roll, pitch, yaw) [rad].

    Returns:
        (3, 3) rotation matrix (:func:`multiflex_core.geometry.rpy_to_matrix`).
    """
    r, p, y = (float(v) for v in rpy)
    return _rpy_to_matrix(r, p, y)


@dataclass(frozen=True, slots=True)
class Goal:
    """A motion goal: joints, a tool pose, or a named station (with offsets).

    Attributes:
        kind: which of the fields below is used.
        joints: (nq,) joint values [rad] (``JOINTS``).
        pose: 16 values, row-major 4x4 ``tool_in_world`` (``POSE``).
        station: station name, may contain ``{robot}`` (``STATION``).
        offset_xyz: offset in the station's tool frame [m] (``STATION``).
        offset_z: offset along world z [m] (``STATION``).
    """

    kind: GoalKind
    joints: tuple[float, ...] = ()
    pose: tuple[float, ...] = ()
    station: str = ""
    offset_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_z: float = 0.0

    @staticmethod
    def at_joints(q: Sequence[float]) -> Goal:
        """A joint goal from (nq,) values [rad]."""
        return Goal(GoalKind.JOINTS, joints=tuple(float(v) for v in q))

    @staticmethod
    def at_pose(tool_in_world: NDArray[np.float64]) -> Goal:
        """A pose goal from a (4, 4) ``tool_in_world``."""
        return Goal(
            GoalKind.POSE, pose=tuple(float(v) for v in np.asarray(tool_in_world).reshape(16))
        )

    @staticmethod
    def at_station(
        station: str,
        offset_z: float = 0.0,
        offset_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Goal:
        """A station goal (``offset_z`` world z [m], ``offset_xyz`` tool frame [m])."""
        return Goal(
            GoalKind.STATION, station=station, offset_xyz=offset_xyz, offset_z=float(offset_z)
        )

    @property
    def q(self) -> NDArray[np.float64]:
        """(nq,) joint goal [rad] (a new array)."""
        return np.array(self.joints, dtype=np.float64)

    @property
    def tool_in_world(self) -> NDArray[np.float64]:
        """(4, 4) pose goal (a new array; ``POSE`` goals only)."""
        return np.array(self.pose, dtype=np.float64).reshape(4, 4)

    def resolve(self, robot: str) -> Goal:
        """This goal with ``{robot}`` in the station name replaced by ``robot``."""
        if self.kind is GoalKind.STATION and _ROBOT in self.station:
            return replace(self, station=self.station.replace(_ROBOT, robot))
        return self

    def target_in_world(
        self, station_in_world: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """The goal's tool pose in the world frame, (4, 4).

        Args:
            station_in_world: (4, 4) pose of the (resolved) station; required for
                ``STATION`` goals, ignored otherwise.

        Raises:
            ValueError: for a ``JOINTS`` goal, or a station goal without the station pose.
        """
        if self.kind is GoalKind.POSE:
            return self.tool_in_world
        if self.kind is GoalKind.JOINTS or station_in_world is None:
            raise ValueError("target_in_world needs a pose or a station goal with the station pose")
        out = np.array(station_in_world, dtype=np.float64).copy()
        out[:3, 3] += out[:3, :3] @ np.asarray(self.offset_xyz, dtype=np.float64)
        out[2, 3] += self.offset_z
        return out


@dataclass(frozen=True, slots=True)
class SweptShape:
    """A sphere (``p0 == p1``) or capsule swept by an end-effector action, tool frame [m]."""

    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    radius: float

    @property
    def is_sphere(self) -> bool:
        """True for a sphere."""
        return self.p0 == self.p1


@dataclass(frozen=True, slots=True)
class NRMPath:
    """The path of a non-reactive motion.

    Attributes:
        kind: which field is used.
        to: ``LINE``: the straight line's end goal (pose or station).
        waypoints: ``JOINTS``: (m, nq) joint waypoints [rad].
        poses: ``POSES``: the polyline's goals (pose or station), in order.
    """

    kind: PathKind
    to: Goal | None = None
    waypoints: tuple[tuple[float, ...], ...] = ()
    poses: tuple[Goal, ...] = ()

    def goals(self) -> tuple[Goal, ...]:
        """The Cartesian goals of the path (``to`` or ``poses``; empty for joint paths)."""
        if self.kind is PathKind.LINE and self.to is not None:
            return (self.to,)
        return self.poses

    def resolve(self, robot: str) -> NRMPath:
        """This path with ``{robot}`` resolved in station names."""
        if self.kind is PathKind.LINE and self.to is not None:
            return replace(self, to=self.to.resolve(robot))
        if self.kind is PathKind.POSES:
            return replace(self, poses=tuple(g.resolve(robot) for g in self.poses))
        return self


@dataclass(frozen=True, slots=True)
class Subtask:
    """One sub-task (see the module docstring for the fields each type uses).

    Attributes:
        type: Idle / RM / NRM / NMA.
        duration_s: Idle: hold time; NMA: action time [s].
        goal: RM goal.
        path: NRM path.
        speed: RM / NRM: fraction (0, 1] of the joint velocity limits.
        speed_mps: NRM: cap on the tool's linear speed [m/s] (None: no cap).
        dwell_s: NRM: time held at the end of the path, non-reactive [s].
        action: NMA action name.
        swept: NMA: shapes swept by the action, tool frame.
        outcomes: NMA: the outcomes the action can report (it branches); first = nominal.
        simulated_outcome: NMA: what a simulated / emulated device reports.
        bundle: bundle id (consecutive sub-tasks with the same id form a bundle).
        label: a name for timelines ("approach", "grasp", ...).
    """

    type: SubtaskType
    duration_s: float = 0.0
    goal: Goal | None = None
    path: NRMPath | None = None
    speed: float = 1.0
    speed_mps: float | None = None
    dwell_s: float = 0.0
    action: str = ""
    swept: tuple[SweptShape, ...] = ()
    outcomes: tuple[str, ...] = ()
    simulated_outcome: str | None = None
    bundle: str | None = None
    label: str = ""

    def resolve(self, robot: str) -> Subtask:
        """This sub-task with ``{robot}`` resolved in station names."""
        if self.goal is not None and self.goal.kind is GoalKind.STATION:
            return replace(self, goal=self.goal.resolve(robot))
        if self.path is not None and self.path.kind is not PathKind.JOINTS:
            return replace(self, path=self.path.resolve(robot))
        return self

    @property
    def default_outcome(self) -> str | None:
        """The outcome used when none is reported: ``simulated_outcome``, else the first."""
        if self.simulated_outcome is not None:
            return self.simulated_outcome
        return self.outcomes[0] if self.outcomes else None


@dataclass(frozen=True, slots=True)
class BundleSpan:
    """Sub-tasks ``first..last`` (inclusive indices) of a task form bundle ``id``."""

    id: str
    first: int
    last: int

    def __contains__(self, index: object) -> bool:
        return isinstance(index, int) and self.first <= index <= self.last


@dataclass(frozen=True, slots=True)
class RunIf:
    """Branch condition: run only if ``task`` ended with ``outcome``."""

    task: str
    outcome: str


@dataclass(frozen=True, slots=True)
class Task:
    """A task of the job DAG.

    Attributes:
        id: unique id.
        subtasks: ordered sub-tasks (>= 1).
        depends_on: ids of tasks that must be complete first (includes ``run_if.task``).
        robots: allowed robots (in cell order).
        same_robot_as: pinned to the robot that did this (ancestor) task, or None.
        wait_event: an event that must have arrived before the task starts, or None.
        run_if: branch condition, or None.
        priority: hint, higher first among ready tasks of the same BFS level.
        part: part number for reports (chains set it), or None.
        description: free text.
    """

    id: str
    subtasks: tuple[Subtask, ...]
    depends_on: tuple[str, ...] = ()
    robots: tuple[str, ...] = ()
    same_robot_as: str | None = None
    wait_event: str | None = None
    run_if: RunIf | None = None
    priority: int = 0
    part: int | None = None
    description: str = ""

    @property
    def bundles(self) -> tuple[BundleSpan, ...]:
        """The task's bundles, in sub-task order."""
        out: list[BundleSpan] = []
        start = 0
        subs = self.subtasks
        for k in range(1, len(subs) + 1):
            if k == len(subs) or subs[k].bundle != subs[start].bundle:
                bid = subs[start].bundle
                if bid is not None:
                    out.append(BundleSpan(bid, start, k - 1))
                start = k
        return tuple(out)

    @property
    def outcomes(self) -> tuple[str, ...]:
        """Every outcome any of its sub-tasks declares (first occurrence order)."""
        seen: dict[str, None] = {}
        for s in self.subtasks:
            for o in s.outcomes:
                seen.setdefault(o, None)
        return tuple(seen)

    def resolved_subtasks(self, robot: str) -> tuple[Subtask, ...]:
        """The sub-tasks with ``{robot}`` resolved for ``robot``."""
        return tuple(s.resolve(robot) for s in self.subtasks)


@dataclass(frozen=True, slots=True)
class EventSpec:
    """A declared event; ``at_s`` [s after job start] when the simulator fires it (or None)."""

    name: str
    at_s: float | None = None


class FrozenMap(Mapping[str, Any]):
    """A read-only, hashable, picklable mapping (job parameters, per-part data)."""

    __slots__ = ("_d",)

    def __init__(self, data: Mapping[str, Any] | None = None) -> None:
        self._d: dict[str, Any] = dict(data or {})

    def __getitem__(self, key: str) -> Any:
        return self._d[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __hash__(self) -> int:
        return hash(tuple(self._d.items()))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Mapping) and dict(self._d) == dict(other.items())

    def __repr__(self) -> str:
        return f"FrozenMap({self._d!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (FrozenMap, (self._d,))


@dataclass(frozen=True, slots=True)
class PartSpec:
    """Per-part data of a chain (informational: reports, per-gear figures)."""

    chain: str
    index: int
    params: Mapping[str, Scalar]


@dataclass(frozen=True, slots=True)
class JobSpec:
    """A validated job.

    Attributes:
        name: job name.
        tasks: tasks in declaration order (plain tasks, then chains part-major).
        parameters: job parameters.
        events: declared events.
        parts: per-part data of the chains.
        description: free text.
    """

    name: str
    tasks: tuple[Task, ...]
    parameters: Mapping[str, Scalar] = field(default_factory=lambda: FrozenMap())
    events: tuple[EventSpec, ...] = ()
    parts: tuple[PartSpec, ...] = ()
    description: str = ""
    _index: Mapping[str, int] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_index", {t.id: k for k, t in enumerate(self.tasks)})

    def task(self, task_id: str) -> Task:
        """The task with that id.

        Raises:
            KeyError: unknown id.
        """
        return self.tasks[self._index[task_id]]

    def index_of(self, task_id: str) -> int:
        """Position of the task in :attr:`tasks` (KeyError if unknown)."""
        return self._index[task_id]

    def __contains__(self, task_id: object) -> bool:
        return task_id in self._index

    @property
    def task_ids(self) -> tuple[str, ...]:
        """Task ids in declaration order."""
        return tuple(t.id for t in self.tasks)

    @property
    def timed_events(self) -> tuple[EventSpec, ...]:
        """Events with a time, sorted by (at_s, declaration order) — what a simulator fires."""
        timed = [(e.at_s, k, e) for k, e in enumerate(self.events) if e.at_s is not None]
        timed.sort(key=lambda x: (x[0], x[1]))
        return tuple(e for _, _, e in timed)


class CellInfo(Protocol):
    """What the job validation needs to know about the cell (the cell module implements it).

    ``is_reachable`` may return None ("cannot tell": the check is skipped); a cell object
    may also set the attribute ``is_reachable = None`` to skip reachability checks.
    """

    @property
    def robot_names(self) -> Sequence[str]:
        """Robot names, in cell order."""
        ...

    @property
    def station_names(self) -> Sequence[str]:
        """Names of the stations (tool poses in the world)."""
        ...

    def joint_limits(self, robot: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(q_min, q_max), each (nq,) [rad]."""
        ...

    def is_reachable(self, robot: str, goal: Goal) -> bool | None:
        """Whether ``robot`` can reach the (resolved) pose or station goal (an IK check)."""
        ...


# ----------------------------------------------------------------------------- graph
def _find_cycle(tasks: Sequence[Task], index: Mapping[str, int]) -> list[str] | None:
    """A dependency cycle as ids ``[a, b, ..., a]`` (a depends on b), or None. Iterative DFS."""
    n = len(tasks)
    color = [0] * n  # 0 new, 1 on stack, 2 done
    for root in range(n):
        if color[root]:
            continue
        stack: list[tuple[int, Iterator[str]]] = [(root, iter(tasks[root].depends_on))]
        path = [root]
        color[root] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop()
                path.pop()
                color[node] = 2
                continue
            j = index[nxt]
            if color[j] == 1:
                start = path.index(j)
                return [tasks[k].id for k in path[start:]] + [tasks[j].id]
            if color[j] == 0:
                color[j] = 1
                path.append(j)
                stack.append((j, iter(tasks[j].depends_on)))
    return None


def _topo_order(tasks: Sequence[Task], index: Mapping[str, int]) -> list[int]:
    """Kahn's order (dependencies first, ties by declaration order). Assumes acyclic."""
    n = len(tasks)
    indeg = [len(t.depends_on) for t in tasks]
    children: list[list[int]] = [[] for _ in range(n)]
    for k, t in enumerate(tasks):
        for d in t.depends_on:
            children[index[d]].append(k)
    order = [k for k in range(n) if indeg[k] == 0]
    head = 0
    while head < len(order):
        k = order[head]
        head += 1
        for c in children[k]:
            indeg[c] -= 1
            if indeg[c] == 0:
                order.append(c)
    return order


def validate_graph(tasks: Sequence[Task]) -> None:
    """Check ids, references, cycles, pinning and branching of a task list.

    Args:
        tasks: the tasks (e.g. ``JobSpec.tasks``).

    Raises:
        JobSpecError: duplicate id, unknown dependency / pin / run_if task, bad pinning, run_if
            on an outcome the task does not declare.
        DependencyCycleError: the dependencies form a cycle.
    """
    if len(tasks) > MAX_TASKS:
        raise JobSpecError("", "tasks", f"too many tasks ({len(tasks)} > {MAX_TASKS})")
    index: dict[str, int] = {}
    n_edges = 0
    for k, t in enumerate(tasks):
        if t.id in index:
            raise JobSpecError(t.id, "id", f"duplicate task id '{t.id}'")
        index[t.id] = k
        n_edges += len(t.depends_on)
    if n_edges > MAX_DEPENDENCIES:
        raise JobSpecError(
            "", "depends_on", f"too many dependencies ({n_edges} > {MAX_DEPENDENCIES})"
        )
    for t in tasks:
        for k, d in enumerate(t.depends_on):
            if d not in index:
                close = difflib.get_close_matches(d, list(index), n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise JobSpecError(
                    t.id, f"depends_on[{k}]", f"task '{t.id}' depends on unknown task '{d}'{hint}"
                )
        if t.same_robot_as is not None and t.same_robot_as not in index:
            raise JobSpecError(t.id, "same_robot_as", f"unknown task '{t.same_robot_as}'")
        if t.run_if is not None and t.run_if.task not in index:
            raise JobSpecError(t.id, "run_if.task", f"unknown task '{t.run_if.task}'")
        if not t.subtasks:
            raise JobSpecError(t.id, "subtasks", "a task needs at least one sub-task")
        if not t.robots:
            raise JobSpecError(t.id, "robots", "no robot is allowed to do this task")
    cycle = _find_cycle(tasks, index)
    if cycle is not None:
        raise DependencyCycleError(cycle)
    if any(t.same_robot_as is not None for t in tasks):
        anc = [0] * len(tasks)  # ancestor bitsets (Python ints)
        for k in _topo_order(tasks, index):
            a = 0
            for d in tasks[k].depends_on:
                j = index[d]
                a |= anc[j] | (1 << j)
            anc[k] = a
        for k, t in enumerate(tasks):
            if t.same_robot_as is None:
                continue
            j = index[t.same_robot_as]
            if not (anc[k] >> j) & 1:
                raise JobSpecError(
                    t.id,
                    "same_robot_as",
                    f"'{t.same_robot_as}' must be an earlier task this one depends on (directly or through others)",
                )
            missing = [r for r in tasks[j].robots if r not in t.robots]
            if missing:
                raise JobSpecError(
                    t.id,
                    "robots",
                    f"pinned to the robot of '{t.same_robot_as}', which may be {', '.join(missing)}, "
                    "but this task does not allow it",
                )
    for t in tasks:
        if t.run_if is None:
            continue
        src = tasks[index[t.run_if.task]]
        outs = src.outcomes
        if not outs:
            raise JobSpecError(
                t.id, "run_if.task", f"task '{src.id}' has no sub-task with outcomes to branch on"
            )
        if t.run_if.outcome not in outs:
            raise JobSpecError(
                t.id,
                "run_if.outcome",
                f"task '{src.id}' has no outcome '{t.run_if.outcome}' (declared: {', '.join(outs)})",
            )


# ----------------------------------------------------------------------------- job files
_JOB_FILE_NAMES = frozenset({"job_to_mapping", "load_job", "parse_job"})


def __getattr__(name: str) -> Any:
    """``parse_job``, ``load_job`` and ``job_to_mapping`` live in
    :mod:`multiflex_core.job_file`; they stay importable from here (imported on first use,
    the job-file module imports this one)."""
    if name in _JOB_FILE_NAMES:
        from multiflex_core import job_file

        return getattr(job_file, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
