"""The non-real-time planning side of a cell: one planning cycle = Task Planner → Resolver →
Motion Coordinator (→ one Global Planner per robot).

:class:`CellPlanner` owns those objects and is the single thing both the lockstep
simulation (:mod:`multiflex_core.sim`) and the planner process (``services/planner``)
drive. It is clock-free: the caller passes the time ``t`` [s since the job started] and
the robots' measured states, and feeds back what the local planner reports.

Cycle (every ``cycle_s``, and right after any reported event):

1. timed job events that are due are fired (``[[events]] at_s``; a caller may shift them);
2. robots without a task get one from the Task Planner (BFS, priority rule); the current
   sub-task of every robot without a motion request is resolved to joint space
   (:mod:`multiflex_core.resolver`) and queued at the coordinator;
3. the coordinator decides dispatch / Wait / park for every robot (priority order);
4. the resulting :class:`~multiflex_core.coordinator.PlanCommand` list is returned for the
   local planner; waits, parks and failures go to the timeline.

``on_done(robot, seq)`` closes the sub-task, reports it (and its outcome) to the Task
Planner, applies grasp / release to the planner-side robot models, and releases the
next sub-task. A sub-task that cannot be resolved (unreachable) fails its task with the
reason; its dependents are skipped by the Task Planner, and the robot moves on.

Baselines (``PlannerConfig.mode``): ``"multiflex"``; ``"single"`` — the caller gives one
robot and every motion runs non-reactively at full speed (an offline-programmed cell);
``"interlock"`` — two robots, non-reactive motions, and the shared zone
(``interlock_zone``) is a mutex.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .coordinator import CoordinatorConfig, MotionCoordinator, MotionRequest, PlanCommand
from .resolver import ResolveError, Resolver, ResolverConfig
from .task_planner import PriorityRule, TaskPlanner, TaskState
from .tasks import JobSpec, SubtaskType

if TYPE_CHECKING:  # pragma: no cover
    from .global_planner import GlobalPlanner
    from .robot import RobotModel
    from .voxels import VoxelGrid

__all__ = ["CellPlanner", "PlannerConfig", "TimelineEntry"]


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    """Planning-side settings.

    Attributes:
        cycle_s: planning cycle [s].
        idle_park_s: a robot with no task for this long retreats to its parking
            configuration (clears the shared workspace); negative disables.
        mode: ``multiflex`` | ``single`` | ``interlock`` (see the module docstring).
        priority_rule: the Task Planner's rule (``fixed``, ``least_busy``, ``longest_idle``).
        coordinator: Motion Coordinator settings.
        resolver: sub-task resolution settings.
    """

    cycle_s: float = 0.04
    idle_park_s: float = 0.5
    mode: str = "multiflex"
    priority_rule: str = PriorityRule.FIXED.value
    coordinator: CoordinatorConfig = field(default_factory=CoordinatorConfig)
    resolver: ResolverConfig = field(default_factory=ResolverConfig)


@dataclass(slots=True)
class TimelineEntry:
    """One interval of a robot's timeline."""

    robot: str
    task: str
    subtask: int
    type: str  # Idle | RM | NRM | NMA | Wait | Park
    start_s: float
    end_s: float = float("nan")
    label: str = ""
    bundle: str = ""
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "robot": self.robot,
            "task": self.task,
            "subtask": self.subtask,
            "type": self.type,
            "start_s": round(self.start_s, 4),
            "end_s": round(self.end_s, 4),
            "label": self.label,
            "bundle": self.bundle,
            "detail": self.detail,
        }


@dataclass(slots=True)
class _RobotState:
    q: NDArray[np.float64]
    moving: bool = False
    request: MotionRequest | None = None  # queued at the coordinator or active
    seq: int = 0  # seq of the dispatched command for `request`
    open_entry: TimelineEntry | None = None
    wait_entry: TimelineEntry | None = None
    park_entry: TimelineEntry | None = None
    park_seq: int = 0


class CellPlanner:
    """Task Planner + Motion Coordinator + Global Planners of one cell.

    Args:
        job: the validated job.
        models: the planner side's robot models, by name (only the robots that run).
        planners: one Global Planner per robot.
        grid: the cell's voxel grid.
        priorities: robot → priority (higher wins overlaps; also the Task Planner's order).
        park: robot → parking configuration [rad].
        station_pose: station name → ``tool_in_world``.
        config: settings.
        event_times: event name → time [s] at which this planner fires it (default: the
            job's ``at_s``); events not listed come from outside (:meth:`fire_event`).
    """

    def __init__(
        self,
        job: JobSpec,
        models: Mapping[str, RobotModel],
        planners: Mapping[str, GlobalPlanner],
        grid: VoxelGrid,
        priorities: Mapping[str, int],
        park: Mapping[str, NDArray[np.float64]],
        station_pose: Any,
        config: PlannerConfig | None = None,
        event_times: Mapping[str, float] | None = None,
    ) -> None:
        from .global_planner import swept_fn

        self.cfg = cfg = config or PlannerConfig()
        self.job = job
        self.models = dict(models)
        self.robot_names = tuple(sorted(models, key=lambda r: (-priorities.get(r, 0), r)))
        self.task_planner = TaskPlanner(job, self.robot_names, cfg.priority_rule, priorities)
        self.resolver = Resolver(self.models, station_pose, cfg.resolver)
        swept = swept_fn(grid)
        self.coordinator = MotionCoordinator(
            self.models, planners, grid, priorities, park, swept, cfg.coordinator
        )
        self._st = {
            r: _RobotState(q=np.asarray(park[r], dtype=float).copy()) for r in self.robot_names
        }
        self.timeline: list[TimelineEntry] = []
        self.failures: list[dict[str, Any]] = []
        self.log: list[str] = []  # human-readable decisions (bounded)
        ev = {e.name: float(e.at_s) for e in job.timed_events}
        if event_times:
            ev.update({k: float(v) for k, v in event_times.items()})
        self._timed = sorted(ev.items(), key=lambda kv: (kv[1], kv[0]))
        self._t = 0.0
        self.t_complete: float | None = None
        self.deadlocks: list[tuple[str, ...]] = []
        self._idle_since: dict[str, float] = {}
        self._park_asked: set[str] = set()

    # ------------------------------------------------------------------ inputs
    def _note(self, text: str) -> None:
        if len(self.log) < 10_000:
            self.log.append(f"{self._t:9.3f} {text}")

    def fire_event(self, name: str, t: float) -> None:
        """An external event arrived (e.g. a part at the feeder)."""
        woken = self.task_planner.event(name, t)
        self._note(f"event {name}" + (f" -> ready: {', '.join(woken)}" if woken else ""))

    def observe(self, robot: str, q: NDArray[np.float64], moving: bool = False) -> None:
        """Latest measured state of a robot."""
        st = self._st[robot]
        st.q[:] = q
        st.moving = moving
        self.coordinator.observe(robot, q, moving)

    @property
    def complete(self) -> bool:
        """Every task ended (DONE / SKIPPED / FAILED) and no robot has an open sub-task."""
        return self.task_planner.is_complete()

    # ------------------------------------------------------------------ the cycle
    def cycle(self, t: float) -> list[PlanCommand]:
        """One planning cycle at time ``t``; returns the commands for the local planner."""
        self._t = t
        while self._timed and self._timed[0][1] <= t + 1e-9:
            name, _ = self._timed.pop(0)
            self.fire_event(name, t)
        tp = self.task_planner
        free = [
            r for r in self.robot_names if tp.running(r) is None and not self.coordinator.is_busy(r)
        ]
        if free:
            for a in tp.next_tasks(free, t):
                self._note(f"{a.robot} <- task {a.task_id}")
                self._idle_since.pop(a.robot, None)
        for r in free:
            if tp.running(r) is not None:
                continue
            since = self._idle_since.setdefault(r, t)
            if (
                self.cfg.idle_park_s >= 0.0
                and t - since >= self.cfg.idle_park_s
                and not self.coordinator.at_park(r)
                and r not in self._park_asked
            ):
                self.coordinator.request_park(r)
                self._park_asked.add(r)
        for r in self.robot_names:
            st = self._st[r]
            if st.request is None and tp.running(r) is not None:
                self._release(r, t)
        rep = self.coordinator.cycle()
        for w in rep.waits:
            st = self._st[w.robot]
            if st.wait_entry is None:
                st.wait_entry = TimelineEntry(
                    w.robot,
                    w.task_id,
                    w.subtask_index,
                    "Wait",
                    t,
                    detail=f"{w.reason.value}: {', '.join(w.waiting_for)}",
                )
                self._note(f"{w.robot} waits ({w.reason.value} of {', '.join(w.waiting_for)})")
        for robot, task, idx, reason in rep.failed:
            self._fail(robot, task, idx, reason, t)
        if rep.deadlocks:
            self.deadlocks.extend(rep.deadlocks)
            self._note(f"deadlock {rep.deadlocks} -> parked {rep.parked}")
        out: list[PlanCommand] = []
        for r in list(self._park_asked):
            if r not in rep.parked and not self.coordinator.is_busy(r):
                self._park_asked.discard(r)  # no path home right now: retry later
                self._idle_since[r] = t
        reasons = dict(zip(rep.parked, rep.park_reasons, strict=True))
        for c in rep.commands:
            st = self._st[c.robot]
            if c.park:
                st.park_seq = c.seq
                st.park_entry = TimelineEntry(
                    c.robot, "", -1, "Park", t, detail=reasons.get(c.robot, "")
                )
                if st.request is not None and st.seq:
                    # the RM it gave up is pending again
                    st.seq = 0
                    if st.open_entry is not None:
                        st.open_entry.end_s = t
                        st.open_entry.detail = "given up (park)"
                        self.timeline.append(st.open_entry)
                        st.open_entry = None
            elif not c.waiting:
                self._close_wait(c.robot, t)
                st.seq = c.seq
                req = st.request
                kind = SubtaskType(int(c.kind))
                st.open_entry = TimelineEntry(
                    c.robot,
                    c.task_id,
                    c.subtask_index,
                    kind.label,
                    t,
                    label=req.tag if req is not None else "",
                    bundle=req.bundle if req is not None else "",
                )
            if self.cfg.mode != "multiflex" and c.reactive:
                c = _replace_reactive(c, False)
            out.append(c)
        return out

    def _close_wait(self, robot: str, t: float) -> None:
        st = self._st[robot]
        if st.wait_entry is not None:
            st.wait_entry.end_s = t
            self.timeline.append(st.wait_entry)
            st.wait_entry = None

    def _release(self, robot: str, t: float) -> None:
        """Resolve the robot's current sub-task and queue it at the coordinator."""
        tp = self.task_planner
        cur = tp.current_subtask(robot)
        if cur is None:
            return
        task = self.job.task(cur.task_id)
        st = self._st[robot]
        q_start = st.q
        try:
            req = self.resolver.resolve(robot, task, cur.index, q_start)
        except ResolveError as exc:
            self._fail(robot, cur.task_id, cur.index, str(exc), t)
            return
        st.request = req
        st.seq = 0
        self.coordinator.request(req)

    def _fail(self, robot: str, task_id: str, idx: int, reason: str, t: float) -> None:
        st = self._st[robot]
        self.failures.append(
            {"robot": robot, "task": task_id, "subtask": idx, "reason": reason, "t_s": t}
        )
        self._note(f"{robot}: task {task_id} failed: {reason}")
        self.coordinator.abort(robot)
        self.resolver.forget(robot)
        st.request = None
        st.seq = 0
        self._close_wait(robot, t)
        if self.task_planner.state(task_id) is TaskState.RUNNING:
            self.task_planner.fail_task(task_id, reason, t)
        self._check_complete(t)

    # ------------------------------------------------------------------ feedback
    def on_done(self, robot: str, seq: int, t: float, outcome: str | None = None) -> None:
        """The local planner finished command ``seq`` of ``robot`` at time ``t``."""
        self._t = t
        st = self._st[robot]
        if seq == st.park_seq and st.park_entry is not None:
            self._park_asked.discard(robot)
            self._idle_since.pop(robot, None)
            st.park_entry.end_s = t
            self.timeline.append(st.park_entry)
            st.park_entry = None
            st.park_seq = 0
            self.coordinator.complete(robot, seq)
            return
        if seq != st.seq or st.request is None:
            return  # a stale or hold command
        req = self.coordinator.complete(robot, seq)
        if req is None:
            return
        if st.open_entry is not None:
            st.open_entry.end_s = t
            self.timeline.append(st.open_entry)
            st.open_entry = None
        if req.holding is not None:
            self.models[robot].set_holding(req.holding)
        st.request = None
        st.seq = 0
        self.task_planner.subtask_done(robot, req.task_id, req.subtask_index, outcome, t)
        if self.task_planner.running(robot) is not None:
            self._release(robot, t)
        self._check_complete(t)

    def on_fault(self, robot: str, reason: str, t: float) -> None:
        """The robot's controller or local planner faulted: its task fails, it holds."""
        st = self._st[robot]
        if st.request is not None:
            self._fail(robot, st.request.task_id, st.request.subtask_index, f"fault: {reason}", t)

    def _check_complete(self, t: float) -> None:
        if self.t_complete is None and self.task_planner.is_complete():
            self.t_complete = t

    # ------------------------------------------------------------------ reports
    def status(self) -> dict[str, Any]:
        """Progress snapshot (per-task states, per-robot current sub-task / wait)."""
        tp = self.task_planner
        robots = {}
        for r in self.robot_names:
            st = self._st[r]
            w = self.coordinator.waiting(r)
            robots[r] = {
                "task": st.request.task_id if st.request else "",
                "subtask": st.request.subtask_index if st.request else -1,
                "type": SubtaskType(int(st.request.kind)).label if st.request else "",
                "waiting": w is not None,
                "wait_reason": w.reason.value if w else "",
                "holding": bool(getattr(self.models[r], "holding", False)),
            }
        return {
            "tasks": {tid: s.name for tid, s in tp.states().items()},
            "robots": robots,
            "complete": self.complete,
        }

    def summary(self, t_end: float) -> dict[str, Any]:
        """The job summary fields that come from planning (see :mod:`multiflex_core.sim`)."""
        tp = self.task_planner.summary()
        tl = sorted(self.timeline, key=lambda e: (e.start_s, e.robot))
        waits = [e for e in tl if e.type == "Wait"]
        per_robot: dict[str, dict[str, Any]] = {}
        for r in self.robot_names:
            mine = [e for e in tl if e.robot == r]
            per_robot[r] = {
                "tasks_done": int(tp.done_per_robot.get(r, 0)),
                "busy_s": round(float(tp.busy_s_per_robot.get(r, 0.0)), 3),
                "wait_s": round(sum(e.end_s - e.start_s for e in mine if e.type == "Wait"), 3),
                "waits": sum(1 for e in mine if e.type == "Wait"),
                "motion_s": round(
                    sum(e.end_s - e.start_s for e in mine if e.type in ("RM", "NRM", "Park")), 3
                ),
            }
        cs = self.coordinator.stats
        return {
            "completed_tasks": int(tp.done),
            "total_tasks": int(tp.total),
            "skipped_tasks": int(tp.counts.get("SKIPPED", 0)),
            "failed_tasks": int(tp.counts.get("FAILED", 0)),
            "skipped": [{"task": a, "reason": b} for a, b in tp.skipped],
            "failed": [{"task": a, "reason": b} for a, b in tp.failed],
            "cycle_time_s": round(
                float(self.t_complete if self.t_complete is not None else t_end), 4
            ),
            "waits": len(waits),
            "deadlocks_detected": int(cs["deadlocks"]),
            "deadlocks_resolved": int(cs["deadlocks_resolved"]),
            "parks": int(cs["parks"]),
            "per_robot": per_robot,
            "timeline": [e.to_dict() for e in tl],
        }


def _replace_reactive(c: PlanCommand, reactive: bool) -> PlanCommand:
    from dataclasses import replace

    return replace(c, reactive=reactive)


def robots_for_mode(mode: str, robots: Sequence[str]) -> tuple[str, ...]:
    """The robots a baseline runs: ``single`` keeps the first one."""
    if mode == "single":
        return (robots[0],)
    return tuple(robots)
