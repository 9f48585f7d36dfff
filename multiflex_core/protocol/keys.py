"""Zenoh key expressions of multiflex: the one place that spells them.

Every key lives under ``multiflex/<cell>/``:

===========================================  =====================  ==============================
key                                          direction              payload (:mod:`.messages`)
===========================================  =====================  ==============================
``multiflex/<cell>/jobs/submit``             client → planner       :class:`JobSubmit` query →
                                             (queryable)            :class:`JobAccepted` /
                                                                    :class:`JobRejected` reply
``multiflex/<cell>/jobs/<job_id>/status``    planner → all          :class:`JobStatus`
``multiflex/<cell>/robots/<robot>/plan``     planner → local plan.  :class:`PlanMsg`
``multiflex/<cell>/robots/<robot>/state``    local planner → all    :class:`RobotStateMsg`
``multiflex/<cell>/robots/<robot>/event``    local planner → plan.  :class:`RobotEvent`
``multiflex/<cell>/telemetry/<service>``     each service           :class:`Telemetry`
``multiflex/<cell>/alive/<service>``         liveliness tokens      (none: presence is the data)
``multiflex/<cell>/cell/monitor``            cell monitor → all     :class:`MonitorMsg`
===========================================  =====================  ==============================

Names (cell, robot, job id, service) are validated by :func:`validate_name`: 1–64
characters from ``[A-Za-z0-9_.-]``, starting with a letter or digit — so no ``/``
(a chunk separator), no ``*``, ``$``, ``?``, ``#`` (Zenoh wildcards / reserved
characters), no whitespace, and never the Zenoh-reserved ``@`` prefix. Builders raise
:class:`~multiflex_core.errors.ProtocolError` for a bad name, so a typo in a cell
file fails at start-up, not as a silent key mismatch.

The ``*_all`` builders return wildcard expressions for subscribers (one chunk
``*``); :func:`parse_key` goes the other way and tells which robot / job / service
a received sample's key belongs to.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

from multiflex_core.errors import ProtocolError

__all__ = [
    "ROOT",
    "KeyKind",
    "ParsedKey",
    "alive",
    "alive_all",
    "is_valid_name",
    "job_status",
    "job_status_all",
    "job_submit",
    "jobs_all",
    "monitor",
    "parse_key",
    "robot_event",
    "robot_event_all",
    "robot_plan",
    "robot_plan_all",
    "robot_state",
    "robot_state_all",
    "robots_all",
    "telemetry",
    "telemetry_all",
    "cell_all",
    "validate_name",
]

ROOT = "multiflex"
"""First chunk of every multiflex key expression."""

NAME_MAX_LEN = 64
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")


def is_valid_name(name: object) -> bool:
    """Whether ``name`` is usable as one key chunk (cell, robot, job id, service)."""
    return isinstance(name, str) and _NAME_RE.fullmatch(name) is not None


def validate_name(name: object, what: str = "name") -> str:
    """Return ``name`` if it is a valid key chunk, else raise.

    Args:
        name: the candidate chunk.
        what: what the name is, for the message (``"robot"``, ``"cell"``).

    Raises:
        ProtocolError: with the offending value and the allowed alphabet.
    """
    if is_valid_name(name):
        return name  # type: ignore[return-value]
    raise ProtocolError(
        "key",
        f"{what} {name!r} is not a valid name: use 1-{NAME_MAX_LEN} characters from "
        "[A-Za-z0-9_.-], starting with a letter or digit (no '/', '*', '$', '?', '#', '@' "
        "or spaces)",
    )


def _cell(cell: str) -> str:
    return f"{ROOT}/{validate_name(cell, 'cell')}"


def cell_all(cell: str) -> str:
    """``multiflex/<cell>/**`` — everything of one cell (debug taps, recorders)."""
    return f"{_cell(cell)}/**"


def job_submit(cell: str) -> str:
    """``multiflex/<cell>/jobs/submit`` — the planner's job-submission queryable."""
    return f"{_cell(cell)}/jobs/submit"


def job_status(cell: str, job_id: str) -> str:
    """``multiflex/<cell>/jobs/<job_id>/status`` — progress of one job."""
    return f"{_cell(cell)}/jobs/{validate_name(job_id, 'job id')}/status"


def job_status_all(cell: str) -> str:
    """``multiflex/<cell>/jobs/*/status`` — progress of every job."""
    return f"{_cell(cell)}/jobs/*/status"


def jobs_all(cell: str) -> str:
    """``multiflex/<cell>/jobs/**``."""
    return f"{_cell(cell)}/jobs/**"


def robot_plan(cell: str, robot: str) -> str:
    """``multiflex/<cell>/robots/<robot>/plan`` — planner → local planner."""
    return f"{_cell(cell)}/robots/{validate_name(robot, 'robot')}/plan"


def robot_state(cell: str, robot: str) -> str:
    """``multiflex/<cell>/robots/<robot>/state`` — measured state (decimated)."""
    return f"{_cell(cell)}/robots/{validate_name(robot, 'robot')}/state"


def robot_event(cell: str, robot: str) -> str:
    """``multiflex/<cell>/robots/<robot>/event`` — goal reached, sub-task done, fault."""
    return f"{_cell(cell)}/robots/{validate_name(robot, 'robot')}/event"


def robot_plan_all(cell: str) -> str:
    """``multiflex/<cell>/robots/*/plan``."""
    return f"{_cell(cell)}/robots/*/plan"


def robot_state_all(cell: str) -> str:
    """``multiflex/<cell>/robots/*/state``."""
    return f"{_cell(cell)}/robots/*/state"


def robot_event_all(cell: str) -> str:
    """``multiflex/<cell>/robots/*/event``."""
    return f"{_cell(cell)}/robots/*/event"


def robots_all(cell: str) -> str:
    """``multiflex/<cell>/robots/**``."""
    return f"{_cell(cell)}/robots/**"


def telemetry(cell: str, service: str) -> str:
    """``multiflex/<cell>/telemetry/<service>`` — loop statistics of one service."""
    return f"{_cell(cell)}/telemetry/{validate_name(service, 'service')}"


def telemetry_all(cell: str) -> str:
    """``multiflex/<cell>/telemetry/*``."""
    return f"{_cell(cell)}/telemetry/*"


def alive(cell: str, service: str) -> str:
    """``multiflex/<cell>/alive/<service>`` — the liveliness token of one process.

    ``service`` is the process name of the supervisor manifest (``planner``,
    ``emu_r1``): the supervisor waits for exactly this token to call a child ready.
    """
    return f"{_cell(cell)}/alive/{validate_name(service, 'service')}"


def alive_all(cell: str) -> str:
    """``multiflex/<cell>/alive/*`` — liveliness of every process of the cell."""
    return f"{_cell(cell)}/alive/*"


def monitor(cell: str) -> str:
    """``multiflex/<cell>/cell/monitor`` — measured separation / clearance."""
    return f"{_cell(cell)}/cell/monitor"


class KeyKind(StrEnum):
    """What a concrete multiflex key refers to (see :func:`parse_key`)."""

    JOB_SUBMIT = "job_submit"
    JOB_STATUS = "job_status"
    ROBOT_PLAN = "robot_plan"
    ROBOT_STATE = "robot_state"
    ROBOT_EVENT = "robot_event"
    TELEMETRY = "telemetry"
    ALIVE = "alive"
    MONITOR = "monitor"


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A concrete key taken apart.

    Attributes:
        kind: which topic.
        cell: the cell name.
        name: the robot, job id or service the key is about ('' for submit/monitor).
    """

    kind: KeyKind
    cell: str
    name: str = ""


_ROBOT_KINDS = {
    "plan": KeyKind.ROBOT_PLAN,
    "state": KeyKind.ROBOT_STATE,
    "event": KeyKind.ROBOT_EVENT,
}


def parse_key(key: str) -> ParsedKey:
    """Tell which topic a concrete (wildcard-free) key expression is.

    Args:
        key: e.g. ``"multiflex/deburr/robots/r1/state"`` (a ``zenoh.KeyExpr`` works
            after ``str()``).

    Returns:
        The :class:`ParsedKey`.

    Raises:
        ProtocolError: if the key is not one multiflex builds.
    """
    parts = str(key).split("/")
    bad = ProtocolError("key", f"{key!r} is not a multiflex key expression")
    if len(parts) < 3 or parts[0] != ROOT or not is_valid_name(parts[1]):
        raise bad
    cell, rest = parts[1], parts[2:]
    if rest == ["jobs", "submit"]:
        return ParsedKey(KeyKind.JOB_SUBMIT, cell)
    if rest == ["cell", "monitor"]:
        return ParsedKey(KeyKind.MONITOR, cell)
    if len(rest) == 3 and rest[0] == "jobs" and rest[2] == "status" and is_valid_name(rest[1]):
        return ParsedKey(KeyKind.JOB_STATUS, cell, rest[1])
    if (
        len(rest) == 3
        and rest[0] == "robots"
        and rest[2] in _ROBOT_KINDS
        and is_valid_name(rest[1])
    ):
        return ParsedKey(_ROBOT_KINDS[rest[2]], cell, rest[1])
    if len(rest) == 2 and rest[0] == "telemetry" and is_valid_name(rest[1]):
        return ParsedKey(KeyKind.TELEMETRY, cell, rest[1])
    if len(rest) == 2 and rest[0] == "alive" and is_valid_name(rest[1]):
        return ParsedKey(KeyKind.ALIVE, cell, rest[1])
    raise bad
