"""The plan inbox of the RT local planner: plans are decoded and validated where they
arrive, outside the loop, and handed over through one latest-value slot per robot.

The RT service's polled Zenoh subscription (:meth:`services.common.bridge.Bridge.subscribe_latest`)
runs :meth:`PlanInbox.check` on the service's asyncio thread for every plan sample and puts
the accepted plan into the robot's :class:`~services.common.bridge.LatestSlot`; the RT loop
only takes from the slots. A rejected plan never reaches the loop: it becomes a
PLAN_REJECTED :class:`~multiflex_core.protocol.messages.RobotEvent` for the service to
publish. :meth:`PlanInbox.offer` is the same hand-over for in-process producers (tests,
benchmarks).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from multiflex_core.clock import Clock
from multiflex_core.errors import ProtocolError
from multiflex_core.protocol.messages import EventKind, PlanMsg, RobotEvent
from services.common.bridge import LatestSlot

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.robot import RobotModel

__all__ = ["InboxCounters", "PlanInbox", "PlanRejected"]


class PlanRejected(Exception):
    """A received plan failed validation; ``event`` is the PLAN_REJECTED reply."""

    def __init__(self, event: RobotEvent) -> None:
        super().__init__(event.detail)
        self.event = event


@dataclass(slots=True)
class InboxCounters:
    """Counts of the plan inbox (written by Zenoh callback threads)."""

    offered: int = 0
    accepted: int = 0
    rejected: int = 0
    undecodable: int = 0


class PlanInbox:
    """Decode + validate plans where they arrive (a Zenoh thread), hand valid ones to the loop.

    Checks, in order: the bytes decode as a :class:`PlanMsg` (shape (m, nq), finite
    values, field ranges — the schema's own validation); the message names this robot;
    ``seq`` is greater than the last one offered; every waypoint lies within the joint
    limits (``tol`` [rad]). A valid plan replaces the robot's slot content (latest wins);
    an invalid one is counted and returned as a PLAN_REJECTED :class:`RobotEvent` for
    the caller to publish — it never reaches the loop.

    Args:
        names: robot names, in the planner's robot order.
        q_min, q_max: per robot joint limits (nq,) [rad].
        clock: time source for event stamps.
        tol: joint-limit tolerance [rad].
    """

    def __init__(
        self,
        names: Sequence[str],
        q_min: Sequence[NDArray[np.float64]],
        q_max: Sequence[NDArray[np.float64]],
        clock: Clock,
        tol: float = 1e-9,
    ) -> None:
        self.names = tuple(names)
        self.q_min = [np.asarray(q, dtype=float) - tol for q in q_min]
        self.q_max = [np.asarray(q, dtype=float) + tol for q in q_max]
        self.clock = clock
        self.slots: list[LatestSlot[PlanMsg]] = [LatestSlot() for _ in self.names]
        self.last_seq = [0] * len(self.names)
        self.counters = InboxCounters()

    @classmethod
    def for_robots(cls, robots: Sequence[RobotModel], clock: Clock) -> PlanInbox:
        """Inbox for these robot models (their names and joint limits)."""
        return cls(
            [r.name for r in robots], [r.q_min for r in robots], [r.q_max for r in robots], clock
        )

    def reset_sequences(self) -> None:
        """Forget the last seq of every robot (a new planner instance numbers from 1)."""
        for i in range(len(self.last_seq)):
            self.last_seq[i] = 0

    def validate(self, i: int, msg: PlanMsg) -> str | None:
        """Why ``msg`` cannot be executed by robot ``i`` (None: it can)."""
        name = self.names[i]
        if msg.robot != name:
            return f"plan names robot '{msg.robot}' but arrived on robot '{name}''s key"
        if msg.seq <= self.last_seq[i]:
            return f"seq {msg.seq} is not greater than the last accepted seq {self.last_seq[i]}"
        path = msg.path
        if path.shape[1] != self.q_min[i].shape[0]:  # the wire carries any nq: check the robot's
            return (
                f"path has {path.shape[1]} joints per waypoint, robot '{name}' has "
                f"{self.q_min[i].shape[0]}"
            )
        lo = path < self.q_min[i]
        hi = path > self.q_max[i]
        if lo.any() or hi.any():
            row, joint = np.argwhere(lo | hi)[0]
            v = float(path[row, joint])
            return (
                f"waypoint {int(row)} joint {int(joint) + 1} = {math.degrees(v):.3f} deg is outside "
                f"[{math.degrees(self.q_min[i][joint]):.3f}, {math.degrees(self.q_max[i][joint]):.3f}] deg"
            )
        return None

    def check(self, i: int, data: bytes | bytearray | memoryview) -> PlanMsg:
        """Decode and validate one payload for robot ``i``; on success the plan becomes the
        robot's newest accepted seq (the caller puts it into ``slots[i]``).

        Raises:
            PlanRejected: with the PLAN_REJECTED event to publish (nothing else).
        """
        c = self.counters
        c.offered += 1
        try:
            try:
                msg = PlanMsg.decode(data)
            except ProtocolError as exc:
                c.undecodable += 1
                c.rejected += 1
                raise PlanRejected(self._reject(i, 0, str(exc))) from None
            why = self.validate(i, msg)
            if why is not None:
                c.rejected += 1
                raise PlanRejected(self._reject(i, msg.seq, why))
            self.last_seq[i] = msg.seq
            c.accepted += 1
            return msg
        except PlanRejected:
            raise
        except Exception as exc:  # defensive: never another exception type
            c.rejected += 1
            raise PlanRejected(self._reject(i, 0, f"{type(exc).__name__}: {exc}")) from None

    def offer(self, i: int, data: bytes | bytearray | memoryview) -> RobotEvent | None:
        """:meth:`check` and hand the plan to the loop (any thread; never raises).

        Returns:
            None when the plan was handed to the loop, else the PLAN_REJECTED event.
        """
        try:
            msg = self.check(i, data)
        except PlanRejected as rej:
            return rej.event
        self.slots[i].put(msg)
        return None

    def _reject(self, i: int, seq: int, why: str) -> RobotEvent:
        return RobotEvent(
            self.names[i], EventKind.PLAN_REJECTED, seq, float(self.clock.now()), why[:4000]
        )
