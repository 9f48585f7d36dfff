"""The controller datagram layout: RT local planner <-> robot controller (emulator), UDP.

One datagram is one MessagePack array ``[MAGIC, VERSION, type, fields...]``, at most
:data:`MAX_DATAGRAM_BYTES` bytes. ``MAGIC = 0x4D46`` ("MF"), ``VERSION = 2``.

The datagrams that carry joint vectors (WELCOME, SETPOINT, STATE) state their joint count
``n`` (1..:data:`MAX_NQ`) right after the type, and every vector of the datagram has exactly
``n`` elements; a robot of any joint count speaks the same layout. (Version 1 had no ``n`` and
fixed ``q`` at 6 values; a version-1 datagram is refused with "unsupported version".)

======== ========== ====================================================================
type     direction  fields (after ``MAGIC, VERSION, type``)
======== ========== ====================================================================
HELLO    client→ctl ``nonce`` u32, ``robot`` str (may be "" = any)
WELCOME  ctl→client ``n``, ``nonce`` u32 (echo), ``session`` u32 ≥ 1, ``robot`` str,
                    ``period_s`` float > 0, ``q`` [n float] (current measured position)
SETPOINT client→ctl ``n``, ``session`` u32, ``seq`` u63, ``t`` float [s, client clock],
                    ``q`` [n]
RESET    client→ctl ``session`` u32 — clear a protective stop / fault (robot at rest)
BYE      client→ctl ``session`` u32 — end the session (the robot brakes and holds)
STATE    ctl→client ``n``, ``session`` u32, ``seq`` u63 (controller period counter),
                    ``seq_ack`` u63 (newest accepted setpoint, 0 = none), ``rejected_seq``
                    u63 (newest rejected setpoint, 0 = none), ``t`` float [s, controller
                    clock], ``q`` [n], ``dq`` [n], ``status`` (:class:`ControllerStatus`),
                    ``faults`` (:class:`Fault` bit flags, latched until RESET), ``counters``
                    [len(:data:`COUNTER_NAMES`) u63] (see :class:`ControllerCounters`)
======== ========== ====================================================================

Session: the client sends HELLO; the controller answers WELCOME with a session token and
its joint count; every later client datagram carries the token. Setpoint ``seq`` numbers
increase by one per client period. Joint values [rad], velocities [rad/s].

:func:`decode` validates everything (magic, version, type, arity, types, integer
ranges, the joint count, n-vectors of finite floats, string lengths, size cap) and, when
given the receiver's joint count (``decode(data, nq=...)``), that the datagram's ``n``
matches it — a setpoint for a 7-axis arm sent to a 6-axis controller is a clear
"carries 7 joints, this robot has 6", never a crash or a silent truncation. It raises
:class:`~multiflex_core.errors.ProtocolError` — and nothing else — for any bad
input. Encoders trust their arguments (the hot path) and produce exactly what
``decode`` accepts when given valid values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, NamedTuple

import msgpack
import numpy as np

from multiflex_core.errors import ProtocolError
from multiflex_core.robot_description import MAX_NQ as _MAX_NQ

__all__ = [
    "COUNTER_NAMES",
    "MAGIC",
    "MAX_DATAGRAM_BYTES",
    "MAX_NQ",
    "MAX_ROBOT_NAME",
    "U32_MAX",
    "U63_MAX",
    "VERSION",
    "Bye",
    "ControllerCounters",
    "ControllerStatus",
    "Datagram",
    "Fault",
    "Hello",
    "MsgType",
    "Reset",
    "Setpoint",
    "State",
    "Welcome",
    "decode",
    "encode",
    "encode_bye",
    "encode_hello",
    "encode_reset",
    "encode_setpoint",
    "encode_state",
    "encode_welcome",
]

MAGIC = 0x4D46
VERSION = 2
MAX_DATAGRAM_BYTES = 512
"""Size cap of one datagram [bytes] (a STATE is about 230 with 6 joints, 430 with 12)."""
MAX_ROBOT_NAME = 32
U32_MAX = 2**32 - 1
U63_MAX = 2**63 - 1
MAX_NQ = _MAX_NQ
"""Largest joint count a datagram may carry."""


class MsgType(IntEnum):
    """The datagram type tag (third array element)."""

    HELLO = 1
    WELCOME = 2
    SETPOINT = 3
    RESET = 4
    BYE = 5
    STATE = 6


class ControllerStatus(IntEnum):
    """What the controller is doing."""

    NOT_CONNECTED = 0
    """No session: the robot holds its position (brakes to rest if it was moving)."""
    OK = 1
    """Session open; following accepted setpoints (or holding until the first one)."""
    PROTECTIVE_STOP = 2
    """Watchdog tripped: braking to rest within ``ddq_max``, then holding until RESET."""
    FAULT = 3
    """Internal error: braking to rest and holding until RESET."""


class Fault(IntFlag):
    """Fault bits of a STATE; latched until a RESET is accepted."""

    NONE = 0
    JOINT_LIMIT = 1
    """A setpoint lay outside the joint limits (rejected)."""
    VELOCITY_LIMIT = 2
    """A setpoint implied a velocity beyond ``dq_max`` (rejected)."""
    ACCELERATION_LIMIT = 4
    """A setpoint implied an acceleration beyond ``ddq_max`` (rejected)."""
    WATCHDOG = 8
    """No valid setpoint for the watchdog's number of periods (protective stop)."""
    INTERNAL = 16
    """The controller loop caught an unexpected error (FAULT)."""


_FAULT_MASK = 31
_FAULTS: tuple[Fault, ...] = tuple(Fault(i) for i in range(_FAULT_MASK + 1))
_STATUS: tuple[ControllerStatus, ...] = tuple(
    ControllerStatus(i) for i in range(len(ControllerStatus))
)


class ControllerCounters(NamedTuple):
    """Receive-side counters of a controller since it started (all monotonic, >= 0).

    An immutable named tuple (cheap to build from the wire's integer array).

    Attributes:
        received: datagrams received (before loss injection).
        accepted: setpoints accepted.
        rejected_limit: setpoints rejected by a joint, velocity or acceleration check.
        seq_gaps: setpoint sequence numbers skipped (sum of gap sizes).
        late: setpoints that arrived after a newer one (dropped).
        duplicates: setpoints whose ``seq`` was already seen (dropped).
        foreign: datagrams from a wrong address or with a wrong session (ignored).
        watchdog_trips: protective stops caused by the watchdog.
        malformed: datagrams that failed to decode (ignored).
        missed_periods: periods of an armed session without a new valid setpoint.
    """

    received: int = 0
    accepted: int = 0
    rejected_limit: int = 0
    seq_gaps: int = 0
    late: int = 0
    duplicates: int = 0
    foreign: int = 0
    watchdog_trips: int = 0
    malformed: int = 0
    missed_periods: int = 0


COUNTER_NAMES: tuple[str, ...] = ControllerCounters._fields
_N_COUNTERS = len(COUNTER_NAMES)


@dataclass(frozen=True, slots=True)
class Hello:
    """Client asks for a session. ``robot`` = "" accepts any controller."""

    nonce: int
    robot: str = ""


@dataclass(frozen=True, slots=True)
class Welcome:
    """Controller grants a session (echoes the HELLO's nonce)."""

    nonce: int
    session: int
    robot: str
    period_s: float
    q: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One joint position setpoint ``q`` [rad] (n,), sequence ``seq``, client time ``t`` [s]."""

    session: int
    seq: int
    t: float
    q: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Reset:
    """Clear a protective stop or fault (accepted once the robot is at rest)."""

    session: int


@dataclass(frozen=True, slots=True)
class Bye:
    """End the session."""

    session: int


@dataclass(frozen=True, slots=True)
class State:
    """The controller's measured state, sent once per controller period."""

    session: int
    seq: int
    seq_ack: int
    rejected_seq: int
    t: float
    q: tuple[float, ...]
    dq: tuple[float, ...]
    status: ControllerStatus
    faults: Fault
    counters: ControllerCounters


Datagram = Hello | Welcome | Setpoint | Reset | Bye | State

# --------------------------------------------------------------------------- encoding


def _floats(v: Any) -> list[float]:
    if isinstance(v, np.ndarray):
        return v.tolist()  # type: ignore[no-any-return]
    return [float(x) for x in v]


def encode_hello(nonce: int, robot: str = "") -> bytes:
    """HELLO datagram."""
    return msgpack.packb([MAGIC, VERSION, 1, nonce, robot])  # type: ignore[no-any-return]


def encode_welcome(
    nonce: int, session: int, robot: str, period_s: float, q: Sequence[float] | np.ndarray
) -> bytes:
    """WELCOME datagram; ``q`` (n,) [rad] (n = the controller's joint count)."""
    return msgpack.packb(  # type: ignore[no-any-return]
        [MAGIC, VERSION, 2, len(q), nonce, session, robot, float(period_s), _floats(q)]
    )


def encode_setpoint(session: int, seq: int, t: float, q: Sequence[float] | np.ndarray) -> bytes:
    """SETPOINT datagram; ``q`` (n,) [rad] (a float64 array is cheapest)."""
    return msgpack.packb([MAGIC, VERSION, 3, len(q), session, seq, float(t), _floats(q)])  # type: ignore[no-any-return]


def encode_reset(session: int) -> bytes:
    """RESET datagram."""
    return msgpack.packb([MAGIC, VERSION, 4, session])  # type: ignore[no-any-return]


def encode_bye(session: int) -> bytes:
    """BYE datagram."""
    return msgpack.packb([MAGIC, VERSION, 5, session])  # type: ignore[no-any-return]


def encode_state(
    session: int,
    seq: int,
    seq_ack: int,
    rejected_seq: int,
    t: float,
    q: Sequence[float] | np.ndarray,
    dq: Sequence[float] | np.ndarray,
    status: int,
    faults: int,
    counters: Sequence[int],
) -> bytes:
    """STATE datagram; ``q``, ``dq`` (n,); ``counters`` in :data:`COUNTER_NAMES` order."""
    return msgpack.packb(  # type: ignore[no-any-return]
        [
            MAGIC, VERSION, 6, len(q), session, seq, seq_ack, rejected_seq, float(t),
            _floats(q), _floats(dq), int(status), int(faults), list(counters),
        ]
    )  # fmt: skip


def encode(msg: Datagram) -> bytes:
    """Encode any datagram dataclass."""
    if isinstance(msg, Setpoint):
        return encode_setpoint(msg.session, msg.seq, msg.t, msg.q)
    if isinstance(msg, State):
        c = msg.counters
        return encode_state(
            msg.session, msg.seq, msg.seq_ack, msg.rejected_seq, msg.t, msg.q, msg.dq,
            msg.status, msg.faults, [getattr(c, n) for n in COUNTER_NAMES],
        )  # fmt: skip
    if isinstance(msg, Hello):
        return encode_hello(msg.nonce, msg.robot)
    if isinstance(msg, Welcome):
        return encode_welcome(msg.nonce, msg.session, msg.robot, msg.period_s, msg.q)
    if isinstance(msg, Reset):
        return encode_reset(msg.session)
    if isinstance(msg, Bye):
        return encode_bye(msg.session)
    raise TypeError(f"not a controller datagram: {type(msg).__name__}")


# --------------------------------------------------------------------------- decoding

_ARITY: tuple[int, ...] = (0, 5, 9, 8, 4, 4, 14)  # by MsgType value
_KIND: tuple[str, ...] = ("", "Hello", "Welcome", "Setpoint", "Reset", "Bye", "State")
_GENERIC = "controller datagram"
_UNPACK_LIMITS: dict[str, Any] = {
    "raw": False,
    "use_list": True,
    "strict_map_key": True,
    "max_str_len": MAX_ROBOT_NAME * 4,
    "max_bin_len": 0,
    "max_array_len": 16,  # >= the longest datagram (14) and MAX_NQ
    "max_map_len": 0,
    "max_ext_len": 0,
}


def _int(kind: str, field: str, v: Any, lo: int, hi: int) -> int:
    if type(v) is not int:
        raise ProtocolError(kind, f"field '{field}' must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise ProtocolError(kind, f"field '{field}' = {v} is outside [{lo}, {hi}]")
    return v


def _float(kind: str, field: str, v: Any) -> float:
    tv = type(v)
    if tv is not float and tv is not int:
        raise ProtocolError(kind, f"field '{field}' must be a number, got {tv.__name__}")
    try:
        f = float(v)
    except OverflowError:
        f = math.inf
    if not math.isfinite(f):
        raise ProtocolError(kind, f"field '{field}' must be finite, got {f}")
    return f


def _vec(kind: str, field: str, v: Any, n: int) -> tuple[float, ...]:
    # fast path: a list of n finite floats (x - x is 0.0 exactly for finite x, NaN otherwise)
    if type(v) is list and len(v) == n:
        if n == 6:
            a, b, c, d, e, f = v
            if (
                type(a) is float and type(b) is float and type(c) is float
                and type(d) is float and type(e) is float and type(f) is float
                and (a - a) + (b - b) + (c - c) + (d - d) + (e - e) + (f - f) == 0.0
            ):  # fmt: skip
                return (a, b, c, d, e, f)
        else:
            s = 0.0
            for x in v:
                if type(x) is not float:
                    break
                s += x - x
            else:
                if s == 0.0:
                    return tuple(v)
    return _vec_checked(kind, field, v, n)


def _vec_checked(kind: str, field: str, v: Any, n: int) -> tuple[float, ...]:
    if type(v) is not list:
        raise ProtocolError(
            kind, f"field '{field}' must be an array of {n} numbers, got {type(v).__name__}"
        )
    if len(v) != n:
        raise ProtocolError(
            kind, f"field '{field}' must have {n} elements (the datagram's n), got {len(v)}"
        )
    out = []
    for i, x in enumerate(v):
        tx = type(x)
        if tx is not float and tx is not int:
            raise ProtocolError(kind, f"field '{field}[{i}]' must be a number, got {tx.__name__}")
        try:
            fx = float(x)
        except OverflowError:  # an int beyond float range is not finite either
            fx = math.inf
        if not math.isfinite(fx):
            raise ProtocolError(kind, f"field '{field}[{i}]' must be finite, got {fx}")
        out.append(fx)
    return tuple(out)


def _nq(kind: str, v: Any, expected: int | None) -> int:
    if type(v) is not int or not 1 <= v <= MAX_NQ:
        raise ProtocolError(kind, f"field 'n' (joint count) = {v!r} is outside [1, {MAX_NQ}]")
    if expected is not None and v != expected:
        raise ProtocolError(kind, f"carries {v} joints, this robot has {expected}")
    return v


def _str(kind: str, field: str, v: Any) -> str:
    if type(v) is not str:
        raise ProtocolError(kind, f"field '{field}' must be a string, got {type(v).__name__}")
    if len(v) > MAX_ROBOT_NAME:
        raise ProtocolError(kind, f"field '{field}' is longer than {MAX_ROBOT_NAME} characters")
    return v


def decode(data: bytes | bytearray | memoryview, nq: int | None = None) -> Datagram:
    """Decode and validate one controller datagram.

    Args:
        data: the datagram.
        nq: the receiver's joint count; a datagram with joint vectors of another count is
            refused. None accepts any count in [1, MAX_NQ] (the vectors must match the
            datagram's own ``n``).

    Raises:
        ProtocolError: for anything that is not a valid datagram of this layout
            (never another exception type).
    """
    if type(data) is not bytes and not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(_GENERIC, f"expected bytes, got {type(data).__name__}")
    n = len(data)
    if n == 0:
        raise ProtocolError(_GENERIC, "empty datagram")
    if n > MAX_DATAGRAM_BYTES:
        raise ProtocolError(_GENERIC, f"{n} bytes exceeds the {MAX_DATAGRAM_BYTES}-byte cap")
    try:
        obj = msgpack.unpackb(data, **_UNPACK_LIMITS)
    except Exception as exc:  # msgpack raises several types (ValueError, StackError, ...)
        raise ProtocolError(
            _GENERIC, f"not a valid MessagePack array: {type(exc).__name__}: {exc}"
        ) from None
    if type(obj) is not list:
        raise ProtocolError(_GENERIC, f"top level must be an array, got {type(obj).__name__}")
    if len(obj) < 3:
        raise ProtocolError(_GENERIC, f"array of {len(obj)} elements is too short for a header")
    if type(obj[0]) is not int or obj[0] != MAGIC:
        raise ProtocolError(_GENERIC, f"bad magic {obj[0]!r} (expected {MAGIC:#06x})")
    if type(obj[1]) is not int or obj[1] != VERSION:
        raise ProtocolError(
            _GENERIC, f"unsupported version {obj[1]!r} (this side speaks {VERSION})"
        )
    tag = obj[2]
    if type(tag) is not int or not 1 <= tag <= 6:
        raise ProtocolError(_GENERIC, f"unknown datagram type {tag!r}")
    kind = _KIND[tag]
    if len(obj) != _ARITY[tag]:
        raise ProtocolError(kind, f"expected {_ARITY[tag]} array elements, got {len(obj)}")

    if tag == 3:  # SETPOINT
        n = obj[3]
        if type(n) is not int or n != nq:
            n = _nq(kind, n, nq)
        session, seq, t = obj[4], obj[5], obj[6]
        if type(session) is not int or not 0 <= session <= U32_MAX:
            _int(kind, "session", session, 0, U32_MAX)
        if type(seq) is not int or not 0 <= seq <= U63_MAX:
            _int(kind, "seq", seq, 0, U63_MAX)
        if type(t) is not float or t - t != 0.0:
            t = _float(kind, "t", t)
        return Setpoint(session, seq, t, _vec(kind, "q", obj[7], n))
    if tag == 6:  # STATE
        n = obj[3]
        if type(n) is not int or n != nq:
            n = _nq(kind, n, nq)
        c = obj[13]
        if type(c) is not list or len(c) != _N_COUNTERS:
            raise ProtocolError(
                kind, f"field 'counters' must be an array of {_N_COUNTERS} integers"
            )
        for i, x in enumerate(c):
            if type(x) is not int or not 0 <= x <= U63_MAX:
                _int(kind, f"counters.{COUNTER_NAMES[i]}", x, 0, U63_MAX)  # raises
        status = obj[11]
        faults = obj[12]
        if type(status) is not int or not 0 <= status < len(_STATUS):
            raise ProtocolError(kind, f"field 'status' = {status!r} is not a ControllerStatus")
        if type(faults) is not int or not 0 <= faults <= _FAULT_MASK:
            raise ProtocolError(kind, f"field 'faults' = {faults!r} has unknown bits or type")
        session, seq, seq_ack, rej, t = obj[4], obj[5], obj[6], obj[7], obj[8]
        if type(session) is not int or not 0 <= session <= U32_MAX:
            _int(kind, "session", session, 0, U32_MAX)
        if type(seq) is not int or not 0 <= seq <= U63_MAX:
            _int(kind, "seq", seq, 0, U63_MAX)
        if type(seq_ack) is not int or not 0 <= seq_ack <= U63_MAX:
            _int(kind, "seq_ack", seq_ack, 0, U63_MAX)
        if type(rej) is not int or not 0 <= rej <= U63_MAX:
            _int(kind, "rejected_seq", rej, 0, U63_MAX)
        if type(t) is not float or t - t != 0.0:
            t = _float(kind, "t", t)
        return State(
            session,
            seq,
            seq_ack,
            rej,
            t,
            _vec(kind, "q", obj[9], n),
            _vec(kind, "dq", obj[10], n),
            _STATUS[status],
            _FAULTS[faults],
            ControllerCounters._make(c),
        )
    if tag == 1:  # HELLO
        return Hello(_int(kind, "nonce", obj[3], 0, U32_MAX), _str(kind, "robot", obj[4]))
    if tag == 2:  # WELCOME
        n = _nq(kind, obj[3], nq)
        period = _float(kind, "period_s", obj[7])
        if period <= 0.0:
            raise ProtocolError(kind, f"field 'period_s' must be > 0, got {period}")
        return Welcome(
            _int(kind, "nonce", obj[4], 0, U32_MAX),
            _int(kind, "session", obj[5], 1, U32_MAX),
            _str(kind, "robot", obj[6]),
            period,
            _vec(kind, "q", obj[8], n),
        )
    if tag == 4:  # RESET
        return Reset(_int(kind, "session", obj[3], 0, U32_MAX))
    return Bye(_int(kind, "session", obj[3], 0, U32_MAX))
