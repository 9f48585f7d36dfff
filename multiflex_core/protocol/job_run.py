"""The planner's side of one running job on the wire — clock-free, transport-free.

:class:`JobRun` is what the planner service (``services/planner``) drives between the
:class:`~multiflex_core.planner.CellPlanner` and the wire: the plan / event exchange with
the robots' local planners (sequence numbers, completions, retransmission of lost or
dropped plans) and the job's figures from the wire (cell monitor, latencies). It holds no
clock, no socket and no thread: every call is handed the time ``now`` [s, the caller's
monotonic clock] and the robots' latest measured states, and plans leave through an
injected ``publish(robot, msg)``. Tests drive it in virtual time
(``tests/core/test_job_run.py``). It lives on the protocol floor because it works on the
wire's messages (:mod:`.messages`); the core planner it serves knows nothing of them.

Wire sequence numbers
---------------------
The Motion Coordinator numbers its commands from 1 in every job; a local planner ignores
a plan whose ``seq`` is not above the last it accepted. The plans of each robot are
therefore numbered on the wire by :class:`WireSeqs` — one per service, across jobs —
above the highest number used so far or reported by the robot (``plan_seq`` of its state,
after a planner restart). A run keeps the map wire seq → command seq; an event about a
wire seq the run does not know (an earlier job's plan) is stale and dropped.

Held part
---------
``PlanMsg.holding`` is the held-part state *during* a plan; a command whose ``holding``
is set (grasp / release) changes it once that plan's ``subtask_done`` arrives.

Lost events
-----------
The robots' states are checked against the plans in flight (:meth:`JobRun.check_stalls`):
a plan the state shows finished is completed even if its ``subtask_done`` was lost; a plan
the local planner dropped (restart, controller reconnect and resync) is re-sent from the
waypoint nearest to the robot (at most ``max_resends`` times); a robot that stays
faulted / disconnected without a fault event fails its sub-task after ``stall_s``.

After a ``subtask_done`` the robot's configuration is taken to be the plan's last
waypoint until its next motion is sent (the local planner reports done within its goal
tolerance; a decimated state may still show the robot mid-way).

Summary
-------
:meth:`JobRun.finish` completes the core planner's summary with the run's figures: the
cell monitor's minima and violations over the job, QP failures, setpoint and plan
latencies, queue wait, plans sent — and decides success and the failure reason.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable, Iterable, Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from multiflex_core.protocol import messages as m

__all__ = [
    "TASK_STATE",
    "ActivePlan",
    "JobRun",
    "JobRunConfig",
    "MonitorAggregate",
    "Note",
    "RobotLatest",
    "RunEvent",
    "StatusUpdate",
    "WireSeqs",
    "wire_task_state",
]

TASK_STATE: Mapping[str, m.TaskState] = {
    "PENDING": m.TaskState.PENDING,
    "READY": m.TaskState.READY,
    "RUNNING": m.TaskState.RUNNING,
    "DONE": m.TaskState.DONE,
    "SKIPPED": m.TaskState.SKIPPED,
    "FAILED": m.TaskState.FAILED,
}
"""The Task Planner's state names → the wire's :class:`~multiflex_core.protocol.messages.TaskState`."""


def wire_task_state(name: str) -> m.TaskState:
    """A task state by its Task Planner name or wire value (unknown: PENDING)."""
    ws = TASK_STATE.get(name)
    if ws is not None:
        return ws
    try:
        return m.TaskState(name)
    except ValueError:
        return m.TaskState.PENDING


@dataclass(frozen=True, slots=True)
class JobRunConfig:
    """Settings of a job run.

    Attributes:
        stall_s: a robot whose state contradicts its active plan (finished, dropped,
            faulted) for this long without the matching event: see
            :meth:`JobRun.check_stalls` [s].
        max_resends: how often a dropped plan is re-sent before its sub-task fails.
        moving_dq: a robot with a joint speed above this is "moving" [rad/s].
        period_s: the local planner's period (reported in the summary) [s].
        cycle_s: the planning cycle (reported in the summary) [s].
        required_clearance_m: ``d_eq − μ`` of the local planner (reported) [m].
    """

    stall_s: float = 2.0
    max_resends: int = 1
    moving_dq: float = 1e-3
    period_s: float = 0.004
    cycle_s: float = 0.04
    required_clearance_m: float = 0.035


@dataclass(slots=True)
class RobotLatest:
    """Latest measured state of one robot (from its RobotStateMsg).

    Attributes:
        q: joints (nq,) [rad]; dq: joint velocities (nq,) [rad/s].
        plan_seq: the wire seq of the plan it executes (0: none).
        status: its :class:`~multiflex_core.protocol.messages.RobotStatus`.
        t_recv: when it was received [s, the caller's clock].
        progress: sub-task progress in [0, 1].
    """

    q: NDArray[np.float64]
    dq: NDArray[np.float64]
    plan_seq: int
    status: m.RobotStatus
    t_recv: float
    progress: float = 0.0


@dataclass(slots=True)
class RunEvent:
    """A robot event for the core planner (from the wire, or inferred from the states)."""

    robot: str
    kind: m.EventKind
    seq: int  # the coordinator's command seq (0: not a plan of this job)
    wire: int  # the plan seq on the wire
    detail: str
    t_recv: float


@dataclass(slots=True)
class ActivePlan:
    """The plan a robot executes (sent, neither done nor failed yet)."""

    wire: int
    t_sent: float
    msg: m.PlanMsg
    resends: int = 0


@dataclass(frozen=True, slots=True)
class Note:
    """Something the run's driver should log (the core does not log)."""

    level: str  # "info" | "warning" | "error"
    text: str


@dataclass(slots=True)
class MonitorAggregate:
    """The cell monitor's figures over one job."""

    min_separation: float = math.inf
    min_clearance: float = math.inf
    violations_base: int = 0
    violations_last: int | None = None
    messages: int = 0
    separation_pair: str = ""
    clearance_pair: str = ""

    def add(self, msg: m.MonitorMsg) -> None:
        self.messages += 1
        if msg.min_separation_m is not None and msg.min_separation_m < self.min_separation:
            self.min_separation = msg.min_separation_m
            self.separation_pair = msg.separation_pair
        if msg.min_clearance_m is not None and msg.min_clearance_m < self.min_clearance:
            self.min_clearance = msg.min_clearance_m
            self.clearance_pair = msg.clearance_pair
        self.violations_last = msg.violations


@dataclass(slots=True)
class StatusUpdate:
    """A status snapshot of the core planner, turned into wire task states.

    Attributes:
        tasks: task id → wire state (RUNNING becomes WAITING while its robot waits).
        progress: fraction of the tasks that ended (done, skipped or failed).
        transitions: (task id, Task Planner state, t [s], robot) of every task whose state
            changed since the previous snapshot (for the journal).
    """

    tasks: dict[str, m.TaskState]
    progress: float
    transitions: list[tuple[str, str, float, str]]


class WireSeqs:
    """Per-robot plan sequence numbers on the wire, strictly increasing across jobs.

    Args:
        robots: the cell's robots.
    """

    def __init__(self, robots: Iterable[str]) -> None:
        self.last: dict[str, int] = {r: 0 for r in robots}

    def __contains__(self, robot: object) -> bool:
        return robot in self.last

    def raise_to(self, robot: str, seq: int) -> None:
        """Never number below ``seq`` (the robot reports it executes that plan)."""
        self.last[robot] = max(self.last[robot], int(seq))

    def peek(self, robot: str) -> int:
        """The next number of ``robot`` (not taken)."""
        return self.last[robot] + 1

    def take(self, robot: str) -> int:
        """Take the next number of ``robot``."""
        self.last[robot] += 1
        return self.last[robot]


def _finite_or_none(x: float | None, digits: int = 5) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


Publish = Callable[[str, m.PlanMsg], None]
"""``publish(robot, msg)``: put a plan on the wire (raises when it cannot)."""


class JobRun:
    """The bookkeeping of one job between the core planner and the wire (module docstring).

    Args:
        job_id: the job.
        job_name: its name (for the summary).
        robots: the robots that run it.
        t0: when it started [s, the caller's clock]; planning time is ``now - t0``.
        submitted_at: when it was submitted [s, same clock] (latencies, queue wait).
        wire: the service's :class:`WireSeqs` (shared by all jobs).
        publish: puts a plan on the wire.
        config: settings.
        nq: robot → joint count (plans are shaped (m, nq); None: as the command's path).
        counters: the driver's counters this run adds to (``plans_sent``,
            ``plans_resent``, ``faults``, ``stale_events``); default a private dict.
        violations_base: the cell monitor's violation count at the start.
        qp_base: the local planners' QP-failure counters at the start, by service.
    """

    def __init__(
        self,
        job_id: str,
        job_name: str,
        robots: Sequence[str],
        t0: float,
        submitted_at: float,
        wire: WireSeqs,
        publish: Publish,
        config: JobRunConfig | None = None,
        *,
        nq: Mapping[str, int] | None = None,
        counters: MutableMapping[str, int] | None = None,
        violations_base: int = 0,
        qp_base: Mapping[str, int] | None = None,
    ) -> None:
        self.job_id = job_id
        self.job_name = job_name
        self.robots = tuple(robots)
        self.t0 = float(t0)
        self.submitted_at = float(submitted_at)
        self.wire = wire
        self.publish = publish
        self.cfg = config or JobRunConfig()
        self.nq = dict(nq or {})
        self.counters: MutableMapping[str, int] = counters if counters is not None else {}
        for k in ("plans_sent", "plans_resent", "faults", "stale_events"):
            self.counters.setdefault(k, 0)
        self.wire_map: dict[str, dict[int, int]] = {r: {} for r in self.robots}
        self.holding: dict[str, bool] = {r: False for r in self.robots}
        self.holding_after: dict[str, dict[int, bool]] = {r: {} for r in self.robots}
        self.first_seq: dict[str, int] = {}
        self.events: deque[RunEvent] = deque()
        self.mon = MonitorAggregate(violations_base=int(violations_base))
        self.qp_base: dict[str, int] = dict(qp_base or {})
        self.t_plan_first: float | None = None
        self.t_setpoint_first: float | None = None
        self.task_robot: dict[str, str] = {}
        self.robot_status: dict[str, dict[str, Any]] = {}
        self.counts: dict[str, int] = {}  # waits, standoffs, deadlocks (core)
        self.plans_sent = 0
        self.sent_end: dict[str, dict[int, NDArray[np.float64]]] = {}
        self.hold_q: dict[str, NDArray[np.float64]] = {}
        self.active: dict[str, ActivePlan] = {}
        self.stall_since: dict[str, float] = {}
        self.prev_tasks: dict[str, str] = {}
        self.notes: deque[Note] = deque(maxlen=1000)

    # ------------------------------------------------------------------ inputs

    def _note(self, level: str, text: str) -> None:
        self.notes.append(Note(level, text))

    def drain_notes(self) -> list[Note]:
        """The notes since the last call (oldest first)."""
        out = list(self.notes)
        self.notes.clear()
        return out

    def t(self, now: float) -> float:
        """Planning time [s since the job started]."""
        return now - self.t0

    def on_state(self, robot: str, plan_seq: int, now: float) -> None:
        """A robot state arrived: the first one showing the job's first plan marks the
        setpoint latency."""
        if self.t_setpoint_first is None:
            first = self.first_seq.get(robot)
            if first is not None and plan_seq >= first:
                self.t_setpoint_first = now

    def on_event(self, ev: m.RobotEvent, now: float) -> bool:
        """A robot event arrived. True if it was queued for the core planner
        (``subtask_done``, ``fault``, ``plan_rejected`` of a plan of this run)."""
        if ev.robot not in self.wire_map:
            return False
        seq = self.wire_map[ev.robot].get(ev.plan_seq, 0)
        if ev.kind in (
            m.EventKind.PLAN_ACCEPTED,
            m.EventKind.SUBTASK_DONE,
            m.EventKind.GOAL_REACHED,
        ):
            self.on_state(ev.robot, ev.plan_seq, now)
        if ev.kind in (m.EventKind.SUBTASK_DONE, m.EventKind.PLAN_REJECTED) and seq <= 0:
            self.counters["stale_events"] += 1
            return False
        if ev.kind in (m.EventKind.CONTROLLER_LOST, m.EventKind.RECOVERED):
            # a reconnect drops the plan and resyncs: check_stalls re-sends it once the
            # robot is back, or fails the sub-task if it stays disconnected
            self._note(
                "warning", f"robot {ev.robot}: {ev.kind.value} (plan {ev.plan_seq}): {ev.detail}"
            )
            return False
        if ev.kind in (m.EventKind.SUBTASK_DONE, m.EventKind.FAULT, m.EventKind.PLAN_REJECTED):
            self.events.append(RunEvent(ev.robot, ev.kind, seq, ev.plan_seq, ev.detail, now))
            return True
        return False

    def on_monitor(self, msg: m.MonitorMsg) -> None:
        """A cell-monitor sample arrived."""
        self.mon.add(msg)

    # ------------------------------------------------------------------ the cycle

    @property
    def has_events(self) -> bool:
        """Whether events wait for the core planner."""
        return bool(self.events)

    def take_events(
        self, states: Mapping[str, RobotLatest]
    ) -> list[tuple[RunEvent, NDArray[np.float64] | None]]:
        """The queued events, each with the configuration to report it at (the plan's last
        waypoint for a ``subtask_done``, else the latest measured one, None if unknown);
        closes the active plans they end and applies the held-part changes."""
        out: list[tuple[RunEvent, NDArray[np.float64] | None]] = []
        while self.events:
            ev = self.events.popleft()
            st = states.get(ev.robot)
            q_ev = None if st is None else st.q.copy()
            act = self.active.get(ev.robot)
            if act is not None and (ev.kind is not m.EventKind.SUBTASK_DONE or act.wire == ev.wire):
                del self.active[ev.robot]
                self.stall_since.pop(ev.robot, None)
            if ev.kind is m.EventKind.SUBTASK_DONE:
                wire = ev.wire
                after = self.holding_after[ev.robot].pop(wire, None)
                if after is not None:
                    self.holding[ev.robot] = after
                ends = self.sent_end.setdefault(ev.robot, {})
                end = ends.pop(wire, None)
                for old in [k for k in ends if k < wire]:
                    del ends[old]
                if end is not None:
                    # done = at the plan's end (within the local planner's goal
                    # tolerance); a decimated state may still show the robot mid-way
                    q_ev = end.copy()
                    self.hold_q[ev.robot] = end
            else:
                self.counters["faults"] += 1
                self.hold_q.pop(ev.robot, None)
            out.append((ev, q_ev))
        return out

    def observations(
        self, states: Mapping[str, RobotLatest]
    ) -> list[tuple[str, NDArray[np.float64], bool]]:
        """(robot, q, moving) for the core planner's ``observe``: the held end pose after a
        ``subtask_done``, else the latest measured state (robots without one left out)."""
        out: list[tuple[str, NDArray[np.float64], bool]] = []
        for r in self.robots:
            st = states.get(r)
            held = self.hold_q.get(r)
            if held is not None:
                out.append((r, held.copy(), False))
            elif st is not None:
                moving = bool(np.max(np.abs(st.dq)) > self.cfg.moving_dq)
                out.append((r, st.q.copy(), moving))
        return out

    def send(self, c: Any, now: float) -> bool:
        """Publish a core planner command (a :class:`~multiflex_core.coordinator.PlanCommand`)
        under the robot's next wire seq. False if it could not be built or published: a
        ``fault`` event for its sub-task is then queued."""
        r = c.robot
        wire = self.wire.take(r)
        self.wire_map[r][wire] = int(c.seq)
        if c.holding is not None:
            self.holding_after[r][wire] = bool(c.holding)
        try:
            msg = m.plan_msg(
                c, seq=wire, job_id=self.job_id, holding=self.holding[r], nq=self.nq.get(r)
            )
            self.publish(r, msg)
        except Exception as exc:
            self._note("error", f"robot {r}: plan {wire} not sent: {exc}")
            self.events.append(
                RunEvent(r, m.EventKind.FAULT, int(c.seq), wire, f"plan not sendable: {exc}", now)
            )
            return False
        self.plans_sent += 1
        self.counters["plans_sent"] += 1
        self.sent_end.setdefault(r, {})[wire] = np.array(msg.path[-1])
        if not c.waiting:
            self.hold_q.pop(r, None)  # it moves again: measured states from now on
            self.active[r] = ActivePlan(wire, now, msg)
            self.stall_since.pop(r, None)
        if r not in self.first_seq:
            self.first_seq[r] = wire
        if self.t_plan_first is None:
            self.t_plan_first = now
        return True

    def check_stalls(self, states: Mapping[str, RobotLatest], now: float) -> None:
        """Events the local planner's state contradicts (a lost event, a dropped plan).

        For a robot with an active plan (sent, no ``subtask_done`` / fault yet), when its
        latest state — received at least ``stall_s`` after the plan was sent — shows
        continuously for ``stall_s``:

        * ``idle`` with that ``plan_seq`` and progress 1: the plan finished and its
          ``subtask_done`` was lost (a congested link drops messages) → the completion is
          taken from the state (a ``subtask_done`` is queued);
        * ``idle`` with progress < 1, or an older ``plan_seq``: the local planner dropped
          the plan (its controller reconnected and it resynced, or it restarted) → the
          plan is re-sent under a new seq from the waypoint nearest to the robot (at most
          ``max_resends`` times), then the sub-task fails;
        * ``fault`` / ``disconnected`` without a fault event → the sub-task fails (a
          ``fault`` is queued).
        """
        stall = self.cfg.stall_s
        for r, act in list(self.active.items()):
            st = states.get(r)
            if st is None or st.t_recv < act.t_sent + stall:
                self.stall_since.pop(r, None)
                continue
            verdict = ""
            if st.status in (m.RobotStatus.FAULT, m.RobotStatus.DISCONNECTED):
                verdict = f"robot {st.status.value} (no fault event received)"
            elif st.status is m.RobotStatus.IDLE and st.plan_seq == act.wire:
                verdict = "done" if st.progress >= 0.999 else "dropped"
            elif st.status is m.RobotStatus.IDLE and st.plan_seq < act.wire:
                verdict = "dropped"
            if not verdict:
                self.stall_since.pop(r, None)
                continue
            since = self.stall_since.setdefault(r, now)
            if now - since < stall:
                continue
            self.stall_since.pop(r, None)
            seq = self.wire_map[r].get(act.wire, 0)
            if verdict == "done":
                self._note(
                    "warning",
                    f"robot {r}: plan {act.wire} finished but its subtask_done was lost: "
                    "taken from the state",
                )
                del self.active[r]
                self.events.append(RunEvent(r, m.EventKind.SUBTASK_DONE, seq, act.wire, "", now))
                continue
            if verdict == "dropped":
                verdict = (
                    f"plan {act.wire} dropped by the local planner (it reports plan "
                    f"{st.plan_seq}, idle at progress {st.progress:.2f})"
                )
                if act.resends < self.cfg.max_resends and self._resend(r, act, st.q, now):
                    self._note(
                        "warning", f"robot {r}: {verdict}: re-sent as plan {self.active[r].wire}"
                    )
                    continue
            self._note("warning", f"robot {r}: {verdict}")
            del self.active[r]
            self.events.append(RunEvent(r, m.EventKind.FAULT, seq, act.wire, verdict, now))

    def _resend(self, r: str, act: ActivePlan, q: NDArray[np.float64], now: float) -> bool:
        """Send the active plan again under a new seq, from the waypoint nearest to ``q``."""
        path = np.asarray(act.msg.path)
        k = int(np.argmin(np.max(np.abs(path - q[None, :]), axis=1)))
        wire = self.wire.peek(r)
        try:
            msg = dataclasses.replace(act.msg, seq=wire, path=np.ascontiguousarray(path[k:]))
            self.publish(r, msg)
        except Exception as exc:
            self._note("error", f"robot {r}: plan {act.wire} could not be re-sent: {exc}")
            return False
        self.wire.take(r)
        self.wire_map[r][wire] = self.wire_map[r].get(act.wire, 0)
        after = self.holding_after[r].pop(act.wire, None)
        if after is not None:
            self.holding_after[r][wire] = after
        ends = self.sent_end.setdefault(r, {})
        end = ends.pop(act.wire, None)
        if end is not None:
            ends[wire] = end
        self.active[r] = ActivePlan(wire, now, msg, act.resends + 1)
        self.plans_sent += 1
        self.counters["plans_sent"] += 1
        self.counters["plans_resent"] += 1
        return True

    # ------------------------------------------------------------------ status

    def apply_status(
        self, status: Mapping[str, Any], robot_of: Mapping[str, str], t: float
    ) -> StatusUpdate:
        """A status snapshot of the core planner (``CellPlanner.status()`` plus ``counts``)
        → wire task states, progress and the task transitions since the previous one."""
        robots = status.get("robots", {})
        self.robot_status = {r: dict(v) for r, v in robots.items()}
        self.counts = dict(status.get("counts", {}))
        waiting_tasks = {v.get("task") for v in robots.values() if v.get("waiting")}
        tasks: dict[str, m.TaskState] = {}
        transitions: list[tuple[str, str, float, str]] = []
        prev = self.prev_tasks
        ended = 0
        for tid, name in status["tasks"].items():
            ws = TASK_STATE.get(name, m.TaskState.PENDING)
            if ws is m.TaskState.RUNNING and tid in waiting_tasks:
                ws = m.TaskState.WAITING
            tasks[tid] = ws
            if name in ("DONE", "SKIPPED", "FAILED"):
                ended += 1
            if prev.get(tid) != name and not (name == "PENDING" and tid not in prev):
                transitions.append((tid, name, float(t), robot_of.get(tid, "")))
        self.task_robot = dict(robot_of)
        self.prev_tasks = dict(status["tasks"])
        return StatusUpdate(tasks, ended / max(1, len(tasks)), transitions)

    def telemetry_counters(self) -> dict[str, int]:
        """The run's live counters for the service's telemetry (``multiflex status``):
        ``robot.<r>.waiting`` (0/1), ``robot.<r>.subtask`` (index, -1 none),
        ``robot.<r>.task.<task_id>`` and ``job.<count>``."""
        counters: dict[str, int] = {}
        for r, st in self.robot_status.items():
            counters[f"robot.{r}.waiting"] = int(bool(st.get("waiting")))
            counters[f"robot.{r}.subtask"] = int(st.get("subtask", -1))
            task = st.get("task") or ""
            if task and len(task) < 200:
                counters[f"robot.{r}.task.{task}"] = int(st.get("subtask", -1))
        for k, v in self.counts.items():
            counters[f"job.{k}"] = int(v)
        return counters

    # ------------------------------------------------------------------ the end

    def summary_extra(self, incomplete: bool, qp_counters: Mapping[str, int]) -> dict[str, Any]:
        """The run's figures that complete the core planner's summary.

        Args:
            incomplete: the job did not complete (or was stopped as a deadlock).
            qp_counters: the local planners' latest QP-failure counters, by service
                (empty: unknown → ``qp_failures`` None).
        """
        mon = self.mon
        cfg = self.cfg
        viol = None
        if mon.violations_last is not None:
            viol = max(0, mon.violations_last - mon.violations_base)
        qp: int | None = None
        if qp_counters:
            qp = sum(max(0, v - self.qp_base.get(k, 0)) for k, v in qp_counters.items())
        sub = self.submitted_at
        lat = (
            None
            if self.t_setpoint_first is None
            else round((self.t_setpoint_first - sub) * 1000.0, 3)
        )
        plat = None if self.t_plan_first is None else round((self.t_plan_first - sub) * 1000.0, 3)
        return {
            "job_id": self.job_id,
            "job_name": self.job_name,
            "mode": "multiflex",
            "robots": list(self.robots),
            "period_ms": round(cfg.period_s * 1000.0, 3),
            "planner_cycle_ms": round(cfg.cycle_s * 1000.0, 3),
            "min_separation_m": _finite_or_none(mon.min_separation),
            "min_clearance_m": _finite_or_none(mon.min_clearance),
            "required_clearance_m": round(cfg.required_clearance_m, 4),
            "clearance_violations": viol,
            "separation_pair": mon.separation_pair,
            "clearance_pair": mon.clearance_pair,
            "monitor_messages": mon.messages,
            "deadlock": bool(incomplete),
            "incomplete": bool(incomplete),
            "qp_failures": qp,
            "setpoint_latency_ms": lat,
            "plan_latency_ms": plat,
            "queue_wait_s": round(self.t0 - sub, 4),
            "plans_sent": self.plans_sent,
        }

    def finish(
        self,
        summary: dict[str, Any],
        failures: Sequence[Mapping[str, Any]],
        *,
        complete: bool,
        deadlock: bool,
        reason: str,
        qp_counters: Mapping[str, int],
    ) -> tuple[dict[str, Any], bool, str]:
        """The final summary, whether the job succeeded, and why not.

        Args:
            summary: the core planner's ``summary(t_end)`` (completed in place).
            failures: the core planner's ``failures``.
            complete: the core planner is complete.
            deadlock: the run was stopped as a deadlock (time or loop bound).
            reason: why the run stopped early ('' if it ran to its end).
            qp_counters: as :meth:`summary_extra`.

        Returns:
            (summary, succeeded, reason): ``reason`` is the given one, or the first failed
            tasks' reasons, or "the job did not complete" when it did not succeed.
        """
        incomplete = not complete
        summary.update(self.summary_extra(incomplete or deadlock, qp_counters))
        summary["failures"] = [
            {k: (round(v, 4) if isinstance(v, float) else v) for k, v in f.items()}
            for f in failures
        ]
        ok = (
            not reason
            and not incomplete
            and summary.get("completed_tasks", 0) + summary.get("skipped_tasks", 0)
            == summary.get("total_tasks", -1)
        )
        if not ok and not reason:
            failed = summary.get("failed") or []
            reason = "; ".join(f"task '{f['task']}' failed: {f['reason']}" for f in failed[:5]) or (
                "the job did not complete"
            )
        return summary, ok, reason
