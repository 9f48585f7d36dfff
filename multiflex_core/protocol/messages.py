"""Message schemas of multiflex: typed, immutable, validated, MessagePack on the wire.

Every message is a frozen slotted dataclass. Construction validates (so an invalid
message cannot be built, sent, or decoded) and normalises the fields: arrays become
read-only C-contiguous ``float64`` copies, free-form maps are deep-copied, enums are
converted from their wire strings. Every failure — at construction or on decode —
raises :class:`~multiflex_core.errors.ProtocolError` naming the message type and the
field; :func:`decode` raises nothing else, whatever the bytes.

Wire format
-----------
One MessagePack *map* per message::

    {"_type": "PlanMsg", "_v": 1, "robot": "r1", "seq": 7, ..., "path": [[m, nq], <bin>]}

* ``_type`` names the schema, ``_v`` is :data:`WIRE_VERSION` (a mismatch is an error).
* Strings are UTF-8 ``str``; ``bytes`` are ``bin``; enums travel as their string value.
* **Arrays** travel as a 2-element array ``[shape, data]``: ``shape`` a list of
  non-negative ints, ``data`` a ``bin`` of ``prod(shape)·8`` bytes, little-endian IEEE
  ``float64``, C order. This is ~20× faster to encode/decode than nested lists for a
  path of a few hundred waypoints and exact (no float→text round trip); decoded
  arrays are zero-copy, read-only views of the received bytes.
* **Unknown fields policy:** a field the schema does not know is rejected
  (``allow_unknown=False``, the default): all processes of a cell come from one
  release, so an unknown field means version skew or a typo, and silent dropping
  would hide it. Pass ``allow_unknown=True`` to :func:`decode` to ignore them (a
  recorder reading old logs). Fields with a default may be absent.

Limits (every decode)
---------------------
* total size ≤ :data:`MAX_MESSAGE_BYTES`; strings, bins, arrays and maps capped in
  the MessagePack unpacker itself (no allocation from a forged length);
* path waypoints ≤ :data:`MAX_PATH_WAYPOINTS`, names per :mod:`.keys`;
* every float finite (NaN / ±inf rejected — use ``None`` where a value is absent);
* free-form maps (job spec, summary): str keys, values of None/bool/int/float/str/
  bytes/list/map only, nesting ≤ :data:`MAX_NESTING`, ≤ :data:`MAX_FREE_NODES` nodes.

Units: joints [rad], joint velocities [rad/s], times [s], distances [m].
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from enum import StrEnum
from typing import Any, ClassVar, Protocol, Self

import msgpack
import numpy as np
from numpy.typing import NDArray

from multiflex_core.errors import JobSpecError, MultiflexError, ProtocolError
from multiflex_core.protocol.keys import is_valid_name
from multiflex_core.robot_description import MAX_NQ as _MAX_NQ
from multiflex_core.subtasks import SubtaskType

__all__ = [
    "MAX_FREE_NODES",
    "MAX_MESSAGE_BYTES",
    "MAX_NESTING",
    "MAX_PATH_WAYPOINTS",
    "MESSAGE_TYPES",
    "MAX_NQ",
    "WIRE_VERSION",
    "plan_msg",
    "EventKind",
    "JobAccepted",
    "JobRejected",
    "JobState",
    "JobStatus",
    "JobSubmit",
    "Message",
    "MonitorMsg",
    "PlanCommandLike",
    "PlanMsg",
    "RobotEvent",
    "RobotStateMsg",
    "RobotStatus",
    "SubtaskType",
    "TaskState",
    "Telemetry",
    "decode",
    "encode",
]

WIRE_VERSION = 1
MAX_NQ = _MAX_NQ
"""Most joints per robot (each robot has its own ``nq``; a message carries its robot's)."""
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
MAX_PATH_WAYPOINTS = 65536
MAX_NESTING = 16
MAX_FREE_NODES = 100_000
MAX_TEXT_LEN = 4096
"""Longest free text field (error messages, details) [characters]."""
MAX_ID_LEN = 256
"""Longest task id / client id / pair label [characters]."""
MAX_STAT_ENTRIES = 256
_MAX_CONTAINER_LEN = 100_000
_UINT64_MAX = 2**64 - 1
_INT64_MIN = -(2**63)


# --------------------------------------------------------------------------- enums
# SubtaskType is the core's (multiflex_core.subtasks): its values are the wire strings.


class JobState(StrEnum):
    """Life cycle of a job."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def finished(self) -> bool:
        """Whether the job can change no more."""
        return self in (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


class TaskState(StrEnum):
    """State of one task of a job."""

    PENDING = "pending"
    """Dependencies not complete."""
    READY = "ready"
    """Dependencies complete, no robot allocated yet."""
    RUNNING = "running"
    WAITING = "waiting"
    """Allocated, but its robot is in ``Wait`` (goal overlap with higher priority)."""
    DONE = "done"
    FAILED = "failed"
    SKIPPED = "skipped"
    """Not needed (a branch not taken)."""
    CANCELLED = "cancelled"


class RobotStatus(StrEnum):
    """What a robot's local planner is doing."""

    IDLE = "idle"
    """No plan or plan finished: holding the last commanded pose."""
    EXECUTING = "executing"
    FAULT = "fault"
    DISCONNECTED = "disconnected"
    """Its controller does not answer."""


class EventKind(StrEnum):
    """Events a local planner reports to the planner."""

    PLAN_ACCEPTED = "plan_accepted"
    PLAN_REJECTED = "plan_rejected"
    GOAL_REACHED = "goal_reached"
    SUBTASK_DONE = "subtask_done"
    FAULT = "fault"
    RECOVERED = "recovered"
    CONTROLLER_LOST = "controller_lost"


# --------------------------------------------------------------------- validators


def _fail(msg_type: str, name: str, problem: str) -> ProtocolError:
    return ProtocolError(msg_type, f"field '{name}': {problem}")


def _v_name(t: str, n: str, v: object, *, empty_ok: bool = False) -> str:
    if empty_ok and v == "":
        return ""
    if not is_valid_name(v):
        raise _fail(t, n, f"{_short(v)} is not a valid name ([A-Za-z0-9_.-], 1-64 characters)")
    return v  # type: ignore[return-value]


def _v_str(t: str, n: str, v: object, max_len: int) -> str:
    if type(v) is not str:
        raise _fail(t, n, f"expected a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise _fail(t, n, f"string of {len(v)} characters exceeds {max_len}")
    return v


def _v_bool(t: str, n: str, v: object) -> bool:
    if type(v) is not bool:
        raise _fail(t, n, f"expected a bool, got {type(v).__name__}")
    return v


def _v_int(t: str, n: str, v: object, lo: int = _INT64_MIN, hi: int = _UINT64_MAX) -> int:
    if isinstance(v, np.integer):
        v = int(v)
    if type(v) is not int:
        raise _fail(t, n, f"expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise _fail(t, n, f"{v} is outside [{lo}, {hi}]")
    return v


def _v_float(
    t: str, n: str, v: object, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False
) -> float:
    if isinstance(v, np.floating | np.integer):
        v = float(v)
    if type(v) is int:
        v = float(v)
    if type(v) is not float:
        raise _fail(t, n, f"expected a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise _fail(t, n, f"{v} is not finite")
    if v < lo or v > hi or (lo_open and v == lo):
        lo_s = f"({lo}" if lo_open else f"[{lo}"
        raise _fail(t, n, f"{v} is outside {lo_s}, {hi}]")
    return v


def _v_opt_float(t: str, n: str, v: object) -> float | None:
    return None if v is None else _v_float(t, n, v)


def _v_enum(t: str, n: str, v: object, cls: type[StrEnum]) -> Any:
    if isinstance(v, cls):
        return v
    if type(v) is str:
        try:
            return cls(v)
        except ValueError:
            pass
    allowed = ", ".join(m.value for m in cls)
    raise _fail(t, n, f"{_short(v)} is not one of {allowed}")


def _v_array(t: str, n: str, v: object, shape: tuple[int | None, ...], max_rows: int) -> NDArray[np.float64]:
    """Validate an array field; returns a read-only C-contiguous float64 array."""
    if (
        isinstance(v, np.ndarray)
        and v.dtype == np.float64
        and v.flags.c_contiguous
        and not v.flags.writeable
        and isinstance(v.base, bytes)
    ):
        a = v  # zero-copy view of received (immutable) bytes
    else:
        if isinstance(v, str | bytes | Mapping):
            raise _fail(t, n, f"expected an array of numbers, got {type(v).__name__}")
        try:
            a = np.array(v, dtype=np.float64, order="C", copy=True)
        except (TypeError, ValueError) as exc:
            raise _fail(t, n, f"not a numeric array ({exc})") from None
        a.setflags(write=False)
    dims = a.shape
    if len(dims) != len(shape) or (
        dims != shape and any(s is not None and s != d for s, d in zip(shape, dims, strict=True))
    ):
        want = "(" + ", ".join("m" if s is None else str(s) for s in shape) + ")"
        raise _fail(t, n, f"shape {dims} is not {want}")
    if shape[0] is None and not 1 <= dims[0] <= max_rows:
        raise _fail(t, n, f"{dims[0]} rows is outside [1, {max_rows}]")
    if not np.isfinite(a).all():
        raise _fail(t, n, "contains NaN or inf")
    return a


def _v_float_map(t: str, n: str, v: object) -> dict[str, float]:
    if not isinstance(v, Mapping):
        raise _fail(t, n, f"expected a map, got {type(v).__name__}")
    if len(v) > MAX_STAT_ENTRIES:
        raise _fail(t, n, f"{len(v)} entries exceeds {MAX_STAT_ENTRIES}")
    return {
        _v_str(t, f"{n} key", k, MAX_ID_LEN): _v_float(t, f"{n}[{k!r}]", x) for k, x in v.items()
    }


def _v_int_map(t: str, n: str, v: object) -> dict[str, int]:
    if not isinstance(v, Mapping):
        raise _fail(t, n, f"expected a map, got {type(v).__name__}")
    if len(v) > MAX_STAT_ENTRIES:
        raise _fail(t, n, f"{len(v)} entries exceeds {MAX_STAT_ENTRIES}")
    return {_v_str(t, f"{n} key", k, MAX_ID_LEN): _v_int(t, f"{n}[{k!r}]", x) for k, x in v.items()}


def _v_task_states(t: str, n: str, v: object) -> dict[str, TaskState]:
    if not isinstance(v, Mapping):
        raise _fail(t, n, f"expected a map, got {type(v).__name__}")
    if len(v) > _MAX_CONTAINER_LEN:
        raise _fail(t, n, f"{len(v)} entries exceeds {_MAX_CONTAINER_LEN}")
    return {
        _v_str(t, f"{n} key", k, MAX_ID_LEN): _v_enum(t, f"{n}[{k!r}]", s, TaskState)
        for k, s in v.items()
    }


def _v_free_map(t: str, n: str, v: object) -> dict[str, Any]:
    """Validate and deep-copy a free-form map (job spec, summary)."""
    if not isinstance(v, Mapping):
        raise _fail(t, n, f"expected a map, got {type(v).__name__}")
    budget = [MAX_FREE_NODES]
    out: dict[str, Any] = _copy_free(t, n, v, 1, budget)
    return out


def _copy_free(t: str, path: str, v: object, depth: int, budget: list[int]) -> Any:
    budget[0] -= 1
    if budget[0] < 0:
        raise _fail(t, path, f"more than {MAX_FREE_NODES} values")
    if v is None or type(v) is bool or type(v) is str or type(v) is bytes:
        return v
    if type(v) is int:
        if not _INT64_MIN <= v <= _UINT64_MAX:
            raise _fail(t, path, "integer out of 64-bit range")
        return v
    if type(v) is float:
        if not math.isfinite(v):
            raise _fail(t, path, f"{v} is not finite")
        return v
    if isinstance(v, np.floating | np.integer | np.bool_):
        return _copy_free(t, path, v.item(), depth - 1, budget)
    if isinstance(v, Mapping | list | tuple):
        if depth > MAX_NESTING:
            raise _fail(t, path, f"nested deeper than {MAX_NESTING} levels")
        if isinstance(v, Mapping):
            out: dict[str, Any] = {}
            for k, x in v.items():
                if type(k) is not str:
                    raise _fail(t, path, f"map key {_short(k)} is not a string")
                out[k] = _copy_free(t, f"{path}.{k}", x, depth + 1, budget)
            return out
        return [_copy_free(t, f"{path}[{i}]", x, depth + 1, budget) for i, x in enumerate(v)]
    raise _fail(t, path, f"unsupported value type {type(v).__name__}")


def _short(v: object) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


# --------------------------------------------------------------------- base class


class Message:
    """Base of all wire messages: encode / decode / value equality.

    Subclasses are ``@dataclass(frozen=True, slots=True, eq=False)`` and define
    ``_ARRAY_FIELDS`` (names of ndarray fields) and ``__post_init__`` validation.
    """

    __slots__ = ()
    _ARRAY_FIELDS: ClassVar[frozenset[str]] = frozenset()

    def _set(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)

    def to_wire(self) -> dict[str, Any]:
        """The MessagePack-ready map (arrays as ``[shape, bytes]``)."""
        out: dict[str, Any] = {"_type": type(self).__name__, "_v": WIRE_VERSION}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if f.name in self._ARRAY_FIELDS:
                a: NDArray[np.float64] = v
                out[f.name] = [list(a.shape), a.astype("<f8", copy=False).tobytes()]
            elif isinstance(v, StrEnum):
                out[f.name] = v.value
            elif isinstance(v, dict) and v and isinstance(next(iter(v.values())), StrEnum):
                out[f.name] = {k: s.value for k, s in v.items()}
            else:
                out[f.name] = v
        return out

    def encode(self) -> bytes:
        """MessagePack bytes of this message."""
        data: bytes = msgpack.packb(self.to_wire(), use_bin_type=True)
        if len(data) > MAX_MESSAGE_BYTES:
            raise ProtocolError(
                type(self).__name__, f"encodes to {len(data)} bytes > {MAX_MESSAGE_BYTES}"
            )
        return data

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview, *, allow_unknown: bool = False) -> Self:
        """Decode bytes that must hold this message type.

        Raises:
            ProtocolError: on any malformed input or a different message type.
        """
        msg = decode(data, allow_unknown=allow_unknown, expect=cls.__name__)
        return msg  # type: ignore[return-value]

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


# ----------------------------------------------------------------------- messages


@dataclass(frozen=True, slots=True, eq=False)
class JobSubmit(Message):
    """Client → planner (query on ``jobs/submit``).

    Attributes:
        spec: the job specification as a map (the job TOML parsed), validated by the
            planner's task module; here only its shape is checked (free-form limits).
        client_id: who submits (free text ≤ 256 characters, for logs and the journal).
    """

    spec: dict[str, Any]
    client_id: str = ""

    def __post_init__(self) -> None:
        t = "JobSubmit"
        self._set("spec", _v_free_map(t, "spec", self.spec))
        _v_str(t, "client_id", self.client_id, MAX_ID_LEN)


@dataclass(frozen=True, slots=True, eq=False)
class JobAccepted(Message):
    """Planner → client: the job is journaled and will run. ``job_id`` is a key-safe name."""

    job_id: str

    def __post_init__(self) -> None:
        _v_name("JobAccepted", "job_id", self.job_id)


@dataclass(frozen=True, slots=True, eq=False)
class JobRejected(Message):
    """Planner → client: the job was not accepted.

    Attributes:
        error: what is wrong, in words a cell integrator understands.
        task: the task id the problem is in ('' when job-level).
        field: the field of that task ('' when the task as a whole).
    """

    error: str
    task: str = ""
    field: str = ""

    def __post_init__(self) -> None:
        t = "JobRejected"
        _v_str(t, "error", self.error, MAX_TEXT_LEN)
        _v_str(t, "task", self.task, MAX_ID_LEN)
        _v_str(t, "field", self.field, MAX_ID_LEN)

    @classmethod
    def from_error(cls, exc: BaseException) -> JobRejected:
        """Build the reply for an exception (``JobSpecError`` keeps task and field)."""
        text = str(exc) if isinstance(exc, MultiflexError) else f"{type(exc).__name__}: {exc}"
        text = text[:MAX_TEXT_LEN]
        if isinstance(exc, JobSpecError):
            return cls(text, str(exc.task)[:MAX_ID_LEN], str(exc.field)[:MAX_ID_LEN])
        return cls(text)


@dataclass(frozen=True, slots=True, eq=False)
class JobStatus(Message):
    """Planner → all, on ``jobs/<job_id>/status``.

    Attributes:
        job_id: the job.
        state: its :class:`JobState`.
        tasks: task id → :class:`TaskState`.
        progress: completed fraction in [0, 1].
        summary: the final summary map (DESIGN.md "simulation summary") once finished,
            else None.
        reason: why it failed / was cancelled ('' otherwise).
    """

    job_id: str
    state: JobState
    tasks: dict[str, TaskState] = field(default_factory=dict)
    progress: float = 0.0
    summary: dict[str, Any] | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        t = "JobStatus"
        _v_name(t, "job_id", self.job_id)
        self._set("state", _v_enum(t, "state", self.state, JobState))
        self._set("tasks", _v_task_states(t, "tasks", self.tasks))
        self._set("progress", _v_float(t, "progress", self.progress, 0.0, 1.0))
        if self.summary is not None:
            self._set("summary", _v_free_map(t, "summary", self.summary))
        _v_str(t, "reason", self.reason, MAX_TEXT_LEN)


@dataclass(frozen=True, slots=True, eq=False)
class PlanMsg(Message):
    """Planner → local planner, on ``robots/<robot>/plan``: one sub-task to execute.

    Attributes:
        robot: the robot.
        seq: plan sequence number, strictly increasing per robot (a local planner
            ignores a plan whose ``seq`` is not greater than the last it accepted).
        job_id: the job ('' for a plan outside a job, e.g. go home).
        task_id: the task ('' outside a job).
        subtask_index: index of the sub-task within its task (-1 for a plan outside a
            task: a retreat to the parking configuration).
        subtask: :class:`SubtaskType`.
        path: waypoints (m, nq) [rad], m ≥ 1, incl. start and goal for RM/NRM; the
            hold pose for Idle / NMA. Joint limits are checked by the receiver.
        speed_scale: fraction of the joint velocity limits, in (0, 1].
        duration_s: Idle / NMA duration [s]; for RM / NRM a minimum duration (0: as
            fast as the limits allow).
        holding: whether the robot holds a part (enables the held-part capsule).
        reactive: collision constraints on (Idle, RM) or off (NRM, NMA); see
            :meth:`default_reactive`.
        part_radius_m: held-part capsule radius [m] (0: the description's default).
        waiting: a hold issued because the robot must Wait (never reports done).
        park: a retreat to the parking configuration (deadlock resolution / idle).
    """

    _ARRAY_FIELDS: ClassVar[frozenset[str]] = frozenset({"path"})

    robot: str
    seq: int
    job_id: str
    task_id: str
    subtask_index: int
    subtask: SubtaskType
    path: NDArray[np.float64]
    speed_scale: float = 1.0
    duration_s: float = 0.0
    holding: bool = False
    reactive: bool = True
    part_radius_m: float = 0.0
    waiting: bool = False
    park: bool = False

    def __post_init__(self) -> None:
        t = "PlanMsg"
        _v_name(t, "robot", self.robot)
        self._set("seq", _v_int(t, "seq", self.seq, 0))
        _v_name(t, "job_id", self.job_id, empty_ok=True)
        _v_str(t, "task_id", self.task_id, MAX_ID_LEN)
        self._set("subtask_index", _v_int(t, "subtask_index", self.subtask_index, -1, 2**31 - 1))
        self._set("subtask", _v_enum(t, "subtask", self.subtask, SubtaskType))
        path = _v_array(t, "path", self.path, (None, None), MAX_PATH_WAYPOINTS)
        if not 1 <= path.shape[1] <= MAX_NQ:
            raise _fail(t, "path", f"{path.shape[1]} joints is outside [1, {MAX_NQ}]")
        self._set("path", path)
        self._set(
            "speed_scale", _v_float(t, "speed_scale", self.speed_scale, 0.0, 1.0, lo_open=True)
        )
        self._set("duration_s", _v_float(t, "duration_s", self.duration_s, 0.0, 1e7))
        _v_bool(t, "holding", self.holding)
        _v_bool(t, "reactive", self.reactive)
        self._set("part_radius_m", _v_float(t, "part_radius_m", self.part_radius_m, 0.0, 10.0))
        _v_bool(t, "waiting", self.waiting)
        _v_bool(t, "park", self.park)

    @staticmethod
    def default_reactive(subtask: SubtaskType) -> bool:
        """Collision constraints on for Idle and RM, off for NRM and NMA (the core's
        sub-task table, :data:`multiflex_core.subtasks.SEMANTICS`)."""
        return SubtaskType(subtask).reactive


class PlanCommandLike(Protocol):
    """What :func:`plan_msg` reads of a command (the Motion Coordinator's
    :class:`~multiflex_core.coordinator.PlanCommand`)."""

    @property
    def robot(self) -> str: ...
    @property
    def kind(self) -> SubtaskType: ...
    @property
    def path(self) -> NDArray[np.float64]: ...
    @property
    def reactive(self) -> bool: ...
    @property
    def speed_scale(self) -> float: ...
    @property
    def duration_s(self) -> float: ...
    @property
    def task_id(self) -> str: ...
    @property
    def subtask_index(self) -> int: ...
    @property
    def waiting(self) -> bool: ...
    @property
    def park(self) -> bool: ...


def plan_msg(
    cmd: PlanCommandLike, *, seq: int, job_id: str, holding: bool, nq: int | None = None
) -> PlanMsg:
    """The :class:`PlanMsg` that carries a Motion Coordinator command to the local planner.

    The one place a ``PlanCommand`` becomes a message (the planner service publishes it,
    the simulation's recorder records it). Every command field is carried:
    ``subtask_index`` -1 for a retreat outside a task (``park``), ``waiting`` for a Wait
    hold (the local planner never reports it done), ``park``; the task id is cut to
    :data:`MAX_ID_LEN`, the speed scale clamped into (0, 1] and the duration to ≥ 0.

    Args:
        cmd: the command.
        seq: the plan sequence number on the wire (the planner service numbers each
            robot's plans itself, see ``services/planner``).
        job_id: the job ('' outside a job).
        holding: whether the robot holds a part *during* this plan (the sender's
            bookkeeping: a grasp / release changes it once the sub-task is done).
        nq: the robot's joint count; the path is shaped (m, nq) (None: a single row
            (nq,) becomes (1, nq), an (m, nq) path is kept).

    Raises:
        ProtocolError: the command does not make a valid message (e.g. a non-finite
            waypoint).
    """
    path = np.ascontiguousarray(cmd.path, dtype=np.float64)
    path = path.reshape(-1, int(nq)) if nq is not None else np.atleast_2d(path)
    return PlanMsg(
        robot=cmd.robot,
        seq=int(seq),
        job_id=job_id,
        task_id=str(cmd.task_id)[:MAX_ID_LEN],
        subtask_index=max(-1, int(cmd.subtask_index)),
        subtask=SubtaskType(cmd.kind),
        path=path,
        speed_scale=min(1.0, max(1e-6, float(cmd.speed_scale))),
        duration_s=max(0.0, float(cmd.duration_s)),
        holding=bool(holding),
        reactive=bool(cmd.reactive),
        waiting=bool(cmd.waiting),
        park=bool(cmd.park),
    )


@dataclass(frozen=True, slots=True, eq=False)
class RobotStateMsg(Message):
    """Local planner → all, on ``robots/<robot>/state`` (decimated).

    Attributes:
        robot: the robot.
        t: sender's monotonic time [s].
        q: measured joints (nq,) [rad].
        dq: measured joint velocities (nq,) [rad/s].
        plan_seq: ``seq`` of the plan being executed (0: none yet).
        progress: sub-task progress in [0, 1].
        status: :class:`RobotStatus`.
        waiting: whether the robot is in ``Wait`` (held by the coordinator).
    """

    _ARRAY_FIELDS: ClassVar[frozenset[str]] = frozenset({"q", "dq"})

    robot: str
    t: float
    q: NDArray[np.float64]
    dq: NDArray[np.float64]
    plan_seq: int = 0
    progress: float = 0.0
    status: RobotStatus = RobotStatus.IDLE
    waiting: bool = False

    def __post_init__(self) -> None:
        m = "RobotStateMsg"
        _v_name(m, "robot", self.robot)
        self._set("t", _v_float(m, "t", self.t))
        q = _v_array(m, "q", self.q, (None,), MAX_NQ)  # 1..MAX_NQ joints
        self._set("q", q)
        self._set("dq", _v_array(m, "dq", self.dq, q.shape, 0))  # as many as q
        self._set("plan_seq", _v_int(m, "plan_seq", self.plan_seq, 0))
        self._set("progress", _v_float(m, "progress", self.progress, 0.0, 1.0))
        self._set("status", _v_enum(m, "status", self.status, RobotStatus))
        _v_bool(m, "waiting", self.waiting)


@dataclass(frozen=True, slots=True, eq=False)
class RobotEvent(Message):
    """Local planner → planner, on ``robots/<robot>/event``.

    Attributes:
        robot: the robot.
        kind: :class:`EventKind`.
        plan_seq: the plan the event is about.
        t: sender's monotonic time [s].
        detail: free text (fault reason, rejected field).
    """

    robot: str
    kind: EventKind
    plan_seq: int
    t: float = 0.0
    detail: str = ""

    def __post_init__(self) -> None:
        m = "RobotEvent"
        _v_name(m, "robot", self.robot)
        self._set("kind", _v_enum(m, "kind", self.kind, EventKind))
        self._set("plan_seq", _v_int(m, "plan_seq", self.plan_seq, 0))
        self._set("t", _v_float(m, "t", self.t))
        _v_str(m, "detail", self.detail, MAX_TEXT_LEN)


@dataclass(frozen=True, slots=True, eq=False)
class Telemetry(Message):
    """Each service, on ``telemetry/<service>``: loop statistics since the last message.

    Attributes:
        service: the service / process name.
        t: sender's monotonic time [s].
        stats: named figures, e.g. ``{"period_ms_p50": 2.0, "late_us_p999": 48.0}``.
        counters: named counts, e.g. ``{"qp_fallbacks": 0, "overruns": 1}``.
    """

    service: str
    t: float
    stats: dict[str, float] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        m = "Telemetry"
        _v_name(m, "service", self.service)
        self._set("t", _v_float(m, "t", self.t))
        self._set("stats", _v_float_map(m, "stats", self.stats))
        self._set("counters", _v_int_map(m, "counters", self.counters))


@dataclass(frozen=True, slots=True, eq=False)
class MonitorMsg(Message):
    """Cell monitor → all, on ``cell/monitor``: clearance measured from controller states.

    Attributes:
        t: sender's monotonic time [s].
        min_separation_m: smallest robot–robot distance in the window [m] (None: one
            robot / no data).
        min_clearance_m: smallest robot–anything distance in the window [m] (None: no data).
        separation_pair: which capsules, e.g. ``"r1:link5|r2:link4"``.
        clearance_pair: which capsule / object.
        violations: count of samples below the clearance threshold so far.
    """

    t: float
    min_separation_m: float | None = None
    min_clearance_m: float | None = None
    separation_pair: str = ""
    clearance_pair: str = ""
    violations: int = 0

    def __post_init__(self) -> None:
        m = "MonitorMsg"
        self._set("t", _v_float(m, "t", self.t))
        self._set("min_separation_m", _v_opt_float(m, "min_separation_m", self.min_separation_m))
        self._set("min_clearance_m", _v_opt_float(m, "min_clearance_m", self.min_clearance_m))
        _v_str(m, "separation_pair", self.separation_pair, MAX_ID_LEN)
        _v_str(m, "clearance_pair", self.clearance_pair, MAX_ID_LEN)
        self._set("violations", _v_int(m, "violations", self.violations, 0))


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.__name__: c
    for c in (
        JobSubmit,
        JobAccepted,
        JobRejected,
        JobStatus,
        PlanMsg,
        RobotStateMsg,
        RobotEvent,
        Telemetry,
        MonitorMsg,
    )
}
_FIELD_NAMES: dict[str, frozenset[str]] = {
    n: frozenset(f.name for f in fields(c))  # type: ignore[arg-type]
    for n, c in MESSAGE_TYPES.items()
}


# ------------------------------------------------------------------- encode/decode


def encode(msg: Message) -> bytes:
    """MessagePack bytes of ``msg`` (same as ``msg.encode()``)."""
    return msg.encode()


def _no_ext(code: int, data: bytes) -> object:
    raise ProtocolError("message", f"MessagePack extension type {code} is not allowed")


def _unpack_array(t: str, n: str, v: object) -> object:
    """``[shape, bytes]`` → read-only ndarray view (shape checked by the field)."""
    if not (isinstance(v, list) and len(v) == 2):
        raise _fail(t, n, "expected [shape, bytes]")
    shape, data = v
    if not (
        isinstance(shape, list)
        and 1 <= len(shape) <= 4
        and all(type(d) is int and 0 <= d <= MAX_MESSAGE_BYTES for d in shape)
    ):
        raise _fail(t, n, f"bad shape {_short(shape)}")
    if type(data) is not bytes:
        raise _fail(t, n, f"expected bytes data, got {type(data).__name__}")
    count = math.prod(shape)
    if len(data) != 8 * count:
        raise _fail(t, n, f"{len(data)} data bytes do not match shape {shape} of float64")
    return np.ndarray(tuple(shape), dtype="<f8", buffer=data)  # read-only, base is the bytes


def decode(
    data: bytes | bytearray | memoryview,
    *,
    allow_unknown: bool = False,
    expect: str | None = None,
) -> Message:
    """Decode and validate one message of any type.

    Args:
        data: the payload.
        allow_unknown: ignore fields the schema does not know instead of rejecting.
        expect: if given, the message type name that must be found.

    Returns:
        The message (one of :data:`MESSAGE_TYPES`).

    Raises:
        ProtocolError: for anything but a valid message (never another exception).
    """
    what = expect or "message"
    try:
        if not isinstance(data, bytes | bytearray | memoryview):
            raise ProtocolError(what, f"expected bytes, got {type(data).__name__}")
        if len(data) > MAX_MESSAGE_BYTES:
            raise ProtocolError(what, f"{len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
        try:
            obj = msgpack.unpackb(
                data,
                raw=False,
                use_list=True,
                strict_map_key=True,
                ext_hook=_no_ext,
                max_str_len=MAX_MESSAGE_BYTES,
                max_bin_len=MAX_MESSAGE_BYTES,
                max_array_len=_MAX_CONTAINER_LEN,
                max_map_len=_MAX_CONTAINER_LEN,
                max_ext_len=0,
            )
        except ProtocolError:
            raise
        except Exception as exc:  # msgpack raises ValueError, FormatError, StackError, ...
            raise ProtocolError(
                what, f"not valid MessagePack ({type(exc).__name__}: {exc})"
            ) from None
        if not isinstance(obj, dict):
            raise ProtocolError(what, f"expected a map at top level, got {type(obj).__name__}")
        name = obj.pop("_type", None)
        if type(name) is not str or name not in MESSAGE_TYPES:
            raise ProtocolError(what, f"unknown message type {_short(name)}")
        if expect is not None and name != expect:
            raise ProtocolError(expect, f"got a {name} instead")
        version = obj.pop("_v", None)
        if version != WIRE_VERSION:
            raise ProtocolError(name, f"wire version {_short(version)} is not {WIRE_VERSION}")
        cls = MESSAGE_TYPES[name]
        known = _FIELD_NAMES[name]
        unknown = [k for k in obj if k not in known]
        if unknown:
            if not allow_unknown:
                raise ProtocolError(
                    name, f"unknown field(s) {', '.join(sorted(map(str, unknown)))[:200]}"
                )
            for k in unknown:
                del obj[k]
        for n in cls._ARRAY_FIELDS:
            if n in obj:
                obj[n] = _unpack_array(name, n, obj[n])
        try:
            return cls(**obj)
        except TypeError as exc:  # missing required field(s)
            raise ProtocolError(name, f"missing field(s): {exc}") from None
    except ProtocolError:
        raise
    except Exception as exc:  # defensive: validation must never leak another type
        raise ProtocolError(what, f"invalid ({type(exc).__name__}: {exc})") from None
