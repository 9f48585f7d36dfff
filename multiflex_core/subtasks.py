"""The paper's four sub-task types and what each one means (DESIGN.md, "Sub-task semantics").

One enum, one frozen table — the single home of the sub-task semantics that the job
model (:mod:`multiflex_core.tasks`), the Motion Coordinator
(:mod:`multiflex_core.coordinator`), the wire schema
(:mod:`multiflex_core.protocol.messages`) and, through ``PlanCommand.reactive`` /
``PlanMsg.reactive``, the local planner read:

========  ================================  ==========  =========================================
type      robot                             reactive    Motion Coordinator reservation
========  ================================  ==========  =========================================
Idle      holds its pose                    on          none
RM        moves along the global path       on          the goal-pose occupancy, from a feasible
                                                        path until reached (:attr:`GOAL`)
NRM       follows the given path exactly    off         the whole swept volume of the path,
                                                        before it starts, until done
                                                        (:attr:`SWEPT`)
NMA       does not move; the end effector   off         the current pose occupancy (or the
          acts                                          action's swept volume) (:attr:`POSE`)
========  ================================  ==========  =========================================

"reactive" = the local planner keeps its collision constraints on. A bundle overrides it
(a bundle runs without interference: its sub-tasks are dispatched non-reactive, see the
coordinator).

The enum's values are the names used in job files, timelines and on the wire
(``PlanMsg.subtask`` travels as ``"Idle"``, ``"RM"``, ``"NRM"``, ``"NMA"``).

This module imports nothing beyond the standard library, so the wire schema can use it
without pulling in the numeric core.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from types import MappingProxyType

__all__ = [
    "SEMANTICS",
    "Reservation",
    "SubtaskSemantics",
    "SubtaskType",
    "is_reactive",
]


class SubtaskType(StrEnum):
    """The paper's four sub-task types (Sec. III-B); the value is the wire / job-file name."""

    IDLE = "Idle"
    """Hold the pose for ``duration_s``; reactive constraints on."""
    RM = "RM"
    """Reactive motion along a global path; reactive constraints on."""
    NRM = "NRM"
    """Non-reactive motion: follow the given path exactly; constraints off."""
    NMA = "NMA"
    """Non-motion action of the end effector for ``duration_s``; constraints off."""

    @property
    def label(self) -> str:
        """The name used in job files, timelines and on the wire (``"Idle"``, ``"RM"``, ...)."""
        return self.value

    @property
    def semantics(self) -> SubtaskSemantics:
        """This type's row of :data:`SEMANTICS`."""
        return SEMANTICS[self]

    @property
    def reactive(self) -> bool:
        """Whether the local planner keeps collision constraints on (Idle, RM)."""
        return SEMANTICS[self].reactive


class Reservation(StrEnum):
    """What the Motion Coordinator reserves for a sub-task (for every *other* robot)."""

    NONE = "none"
    """Nothing."""
    GOAL = "goal"
    """The goal-pose occupancy, registered once a feasible path is found, until reached."""
    SWEPT = "swept"
    """The whole swept volume of the path, before the motion starts, until done."""
    POSE = "pose"
    """The current pose occupancy (or the action's swept volume when it exceeds the end
    effector's shape)."""


@dataclass(frozen=True, slots=True)
class SubtaskSemantics:
    """One row of DESIGN.md's sub-task table.

    Attributes:
        moves: the robot's joints move during the sub-task (RM, NRM).
        global_path: the path comes from the Global Planner (RM); otherwise it is the
            given path (NRM) or the current pose (Idle, NMA).
        reactive: collision constraints of the local planner on.
        reservation: what the Motion Coordinator reserves (:class:`Reservation`).
        robot: what the robot does, in words (DESIGN.md's "robot" column).
    """

    moves: bool
    global_path: bool
    reactive: bool
    reservation: Reservation
    robot: str


SEMANTICS: Mapping[SubtaskType, SubtaskSemantics] = MappingProxyType(
    {
        SubtaskType.IDLE: SubtaskSemantics(
            moves=False,
            global_path=False,
            reactive=True,
            reservation=Reservation.NONE,
            robot="holds its pose",
        ),
        SubtaskType.RM: SubtaskSemantics(
            moves=True,
            global_path=True,
            reactive=True,
            reservation=Reservation.GOAL,
            robot="moves along the global path",
        ),
        SubtaskType.NRM: SubtaskSemantics(
            moves=True,
            global_path=False,
            reactive=False,
            reservation=Reservation.SWEPT,
            robot="follows the given path exactly",
        ),
        SubtaskType.NMA: SubtaskSemantics(
            moves=False,
            global_path=False,
            reactive=False,
            reservation=Reservation.POSE,
            robot="does not move; the end effector acts",
        ),
    }
)
"""Sub-task type → its semantics (DESIGN.md's table as data; read-only)."""


def is_reactive(kind: SubtaskType) -> bool:
    """Whether the local planner keeps collision constraints on for this sub-task type."""
    return SEMANTICS[kind].reactive
