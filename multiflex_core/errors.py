"""The error hierarchy of multiflex. One root, :class:`MultiflexError`.

Errors carry data and say what was wrong and where, in words a cell integrator
understands. Planners do not raise for expected outcomes (no path, IK failure):
they return result objects with a status; these exceptions are for bad input
and broken configuration.
"""

from __future__ import annotations

from collections.abc import Sequence


class MultiflexError(Exception):
    """Root of every error multiflex raises on purpose."""


class ConfigError(MultiflexError):
    """A cell, robot or service configuration is malformed.

    Args:
        where: the file / section / field (``"deburr.toml: robots[1].base"``).
        problem: what is wrong with it.
    """

    def __init__(self, where: str, problem: str) -> None:
        self.where = where
        self.problem = problem
        super().__init__(f"{where}: {problem}")


class JobSpecError(MultiflexError):
    """A job specification is invalid.

    Args:
        task: the task id the problem is in ('' when job-level).
        field: the field name ('' when the task as a whole).
        problem: what is wrong.
    """

    def __init__(self, task: str, field: str, problem: str) -> None:
        self.task = task
        self.field = field
        self.problem = problem
        where = f"task '{task}'" if task else "job"
        if field:
            where += f", field '{field}'"
        super().__init__(f"{where}: {problem}")


class DependencyCycleError(JobSpecError):
    """The task graph has a cycle; ``cycle`` lists the task ids around it."""

    def __init__(self, cycle: Sequence[str]) -> None:
        self.cycle = list(cycle)
        super().__init__("", "depends_on", "dependency cycle: " + " -> ".join(self.cycle))


class JointLimitError(MultiflexError):
    """A joint value lies outside its limits [rad]."""

    def __init__(self, joint: int, value: float, lower: float, upper: float, where: str = "") -> None:
        self.joint = joint
        self.value = value
        self.lower = lower
        self.upper = upper
        self.where = where
        prefix = f"{where}: " if where else ""
        super().__init__(
            f"{prefix}joint {joint + 1} = {value:.4f} rad is outside its limits "
            f"[{lower:.4f}, {upper:.4f}] rad"
        )


class ProtocolError(MultiflexError):
    """A message on the wire could not be decoded or failed validation.

    Args:
        message_type: the schema that was expected (``"PlanMsg"``).
        problem: what is wrong with the bytes / fields.
    """

    def __init__(self, message_type: str, problem: str) -> None:
        self.message_type = message_type
        self.problem = problem
        super().__init__(f"bad {message_type}: {problem}")
