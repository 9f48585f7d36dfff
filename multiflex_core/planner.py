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

Liveness (DESIGN.md "Safety and liveness"). At the first cycle :meth:`CellPlanner.check_goals`
resolves every RM goal of every task for every allowed robot and drops the robot from the
task's allowed set when the goal can never be reached (IK-unreachable, closer than the
static clearance ``d_eq`` to a static object, inside another robot's fixed base, or inside
another robot's park body with no clearing pose for it); a task left with no robot fails at
t = 0 with the reason. It also sets the job's *liveness bound*::

    bound = liveness_factor · (single-robot estimate of the whole job) + last timed event
            + liveness_slack_s

(the estimate: every sub-task's nominal duration — LSPB for RM / NRM, durations and dwells —
resolved for the highest-priority allowed robot, each task from its robot's park pose). A
job still running at ``t > bound`` has every remaining task failed with the reason, so the
planner is always ``complete`` within the bound. Each Wait has a per-wait timeout and the
coordinator's escalation ladder (:mod:`multiflex_core.coordinator`); a request the ladder
takes away is given back to the Task Planner for another allowed robot while its task has
done nothing irreversible (no part held, not pinned, nothing but reactive moves done); else
the request is queued again and keeps waiting (the sub-task's Wait clock keeps running) until
the per-wait timeout (``CoordinatorConfig.wait_timeout_s``) fails the task with the reason. Every Wait is in ``summary()["wait_log"]`` with whom it waited for,
since when and how it ended (``dispatched``, ``dispatched after <resolution>``,
``timed out: …``, ``task failed: …``, ``open at end``).

Standoff monitor. For every robot executing a reactive RM the planner tracks the ∞-norm
joint distance to the RM goal from the measured ``q`` (:meth:`observe`). No progress of
``standoff_progress_rad`` for ``standoff_s`` while another robot's body is within
``standoff_near_m`` is a standoff: the lower-ranked robot of the pair (fixed priority, waiting robots aged) yields —
its RM, if any, goes back to pending and it moves to its park pose or a clearing pose of the
other robot's goal; its RM is then re-planned with the other robot's body and reservation
as obstacles. After ``max_standoff_retries`` the stuck robot's task fails with a clear
reason (never an endless hold).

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
from .subtasks import SubtaskType, is_reactive
from .task_planner import PriorityRule, TaskPlanner, TaskState
from .tasks import JobSpec

if TYPE_CHECKING:  # pragma: no cover
    from .cell import CellConfig
    from .global_planner import GlobalPlanner
    from .robot import RobotModel
    from .voxels import VoxelGrid

__all__ = ["INFLATE_MARGIN_M", "CellPlanner", "PlannerConfig", "TimelineEntry", "interlock_zone_of"]

INFLATE_MARGIN_M = 0.01
"""The Motion Coordinator compares volumes inflated by ``d_eq`` + this [m] unless the cell's
``[planner] inflate_m`` says otherwise (:meth:`CellPlanner.for_cell`)."""


def interlock_zone_of(
    cell: CellConfig,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The shared zone for the interlock baseline: the cell's ``[planner] interlock_zone``
    (``{lo = [...], hi = [...]}``) or, by default, the slab between the robot bases
    (a sixth of their distance on each side of the middle)."""
    z = cell.planner.get("interlock_zone") if hasattr(cell.planner, "get") else None
    if isinstance(z, dict) and "lo" in z and "hi" in z:
        return tuple(float(v) for v in z["lo"]), tuple(float(v) for v in z["hi"])  # type: ignore[return-value]
    bases = np.array([r.base_xyz for r in cell.robots])
    mid = bases.mean(axis=0)
    half = max(0.10, float(np.linalg.norm(bases[0] - bases[-1])) / 6.0) if len(bases) > 1 else 0.2
    axis = int(np.argmax(np.abs(bases[0] - bases[-1]))) if len(bases) > 1 else 0
    lo = [-10.0, -10.0, -10.0]
    hi = [10.0, 10.0, 10.0]
    lo[axis] = float(mid[axis] - half)
    hi[axis] = float(mid[axis] + half)
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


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
        liveness_factor: the liveness bound is this × the single-robot estimate (+ events,
            + slack).
        liveness_slack_s: added to the liveness bound [s].
        liveness_bound_s: an explicit bound [s] (None: derived from the job).
        goal_clearance_m: an RM goal must keep this from static objects [m] (None: the
            coordinator's ``body_inflate_m``, which the simulation sets to d_eq).
        standoff_s: no progress for this long near another robot is a standoff [s].
        standoff_progress_rad: progress = the ∞-norm distance to the goal shrank by this [rad].
        standoff_near_m: "near another robot" = bodies within this [m].
        max_standoff_retries: standoff resolutions per sub-task before it fails.
    """

    cycle_s: float = 0.04
    idle_park_s: float = 0.5
    mode: str = "multiflex"
    priority_rule: str = PriorityRule.FIXED.value
    liveness_factor: float = 3.0
    liveness_slack_s: float = 60.0
    liveness_bound_s: float | None = None
    goal_clearance_m: float | None = None
    standoff_s: float = 3.0
    standoff_progress_rad: float = 0.02
    standoff_near_m: float = 0.30
    max_standoff_retries: int = 2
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
    wait_log: dict[str, Any] | None = None  # the open Wait's log record
    # standoff monitor
    so_key: tuple[str, int, int] | None = None  # (task, sub-task, seq) being watched
    so_best: float = float("inf")
    so_t: float = 0.0
    so_pending: bool = False  # a standoff resolution is in progress for the current sub-task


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
        ev = {e.name: float(e.at_s or 0.0) for e in job.timed_events}
        if event_times:
            ev.update({k: float(v) for k, v in event_times.items()})
        self._timed = sorted(ev.items(), key=lambda kv: (kv[1], kv[0]))
        self._t = 0.0
        self.t_complete: float | None = None
        self.deadlocks: list[tuple[str, ...]] = []
        self._idle_since: dict[str, float] = {}
        self._park_asked: set[str] = set()
        self.planners = dict(planners)
        self.park = {r: np.asarray(park[r], dtype=float).copy() for r in self.robot_names}
        self._station_pose = station_pose
        self.wait_log: list[dict[str, Any]] = []
        self.goal_rejections: list[dict[str, Any]] = []
        self._checked = False
        self.liveness_bound_s: float | None = cfg.liveness_bound_s
        self.single_robot_estimate_s = 0.0
        self.liveness_exceeded = False
        self.standoffs = {"detected": 0, "resolved": 0, "unresolved": 0}
        self._so_retries: dict[tuple[str, str, int], int] = {}
        self.handoffs: list[dict[str, Any]] = []

    @classmethod
    def for_cell(
        cls,
        cell: CellConfig,
        job: JobSpec,
        planners: Mapping[str, GlobalPlanner],
        *,
        models: Mapping[str, RobotModel] | None = None,
        cycle_s: float | None = None,
        mode: str = "multiflex",
        event_times: Mapping[str, float] | None = None,
        d_eq: float | None = None,
    ) -> CellPlanner:
        """The planner of a cell, wired from the cell file — the one wiring that the lockstep
        simulation and the planner service share.

        From the cell: the voxel grid, every robot's priority and parking (home)
        configuration, the station poses, and the coordinator's inflations —
        ``[planner] inflate_m`` (default ``d_eq`` + :data:`INFLATE_MARGIN_M`) and
        ``body_inflate_m`` (default ``d_eq``), ``d_eq`` of ``[local_planner]``; with
        ``mode = "interlock"`` the shared zone (:func:`interlock_zone_of`).

        Args:
            cell: the cell.
            job: the validated job.
            planners: one Global Planner per robot that runs (their order is kept).
            models: the planner side's robot models by name (default: each planner's
                ``robot``, else a model built from the cell); robots = these names.
            cycle_s: planning cycle [s] (default: the cell's ``[planner] cycle_ms``, else
                40 ms).
            mode: ``multiflex`` | ``single`` | ``interlock`` (:class:`PlannerConfig`).
            event_times: event name → firing time [s] (default: the job's ``at_s``).
            d_eq: the local planner's equilibrium distance [m] (default: the cell's
                ``[local_planner]``).
        """
        if d_eq is None:
            from .local_planner import LocalPlannerConfig

            d_eq = LocalPlannerConfig.from_mapping(dict(cell.local_planner)).d_eq
        if models is None:
            models = {}
            for n in planners:
                model = getattr(planners[n], "robot", None)
                models[n] = model if model is not None else cell.build_robot(n)
        if cycle_s is None:
            cycle_s = float(cell.planner.get("cycle_ms", 40.0)) / 1000.0
        coord = CoordinatorConfig(
            inflate_m=float(cell.planner.get("inflate_m", d_eq + INFLATE_MARGIN_M)),
            body_inflate_m=float(cell.planner.get("body_inflate_m", d_eq)),
            interlock_zone=interlock_zone_of(cell) if mode == "interlock" else None,
        )
        return cls(
            job,
            models,
            planners,
            cell.grid(),
            {n: cell.robot(n).priority for n in models},
            {n: cell.robot(n).home_q() for n in models},
            lambda s: cell.station(s).pose(),
            PlannerConfig(cycle_s=cycle_s, mode=mode, coordinator=coord),
            event_times=event_times,
        )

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
        if not self._checked:
            self.check_goals(t)
        if (
            self.liveness_bound_s is not None
            and t > self.liveness_bound_s
            and not self.task_planner.is_complete()
        ):
            self._fail_remaining(t)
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
        if self.cfg.mode == "multiflex":
            self._monitor_standoffs(t)
        rep = self.coordinator.cycle(t)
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
                st.wait_log = {
                    "robot": w.robot,
                    "task": w.task_id,
                    "subtask": w.subtask_index,
                    "reason": w.reason.value,
                    "waiting_for": list(w.waiting_for),
                    "start_s": round(t, 4),
                    "end_s": None,
                    "ended": "",
                    "resolutions": [],
                }
                self._note(f"{w.robot} waits ({w.reason.value} of {', '.join(w.waiting_for)})")
            elif st.wait_log is not None:
                for x in w.waiting_for:
                    if x not in st.wait_log["waiting_for"]:
                        st.wait_log["waiting_for"].append(x)
        for waiter, _mover, what in rep.resolutions:
            wl = self._st[waiter].wait_log
            if wl is not None:
                wl["resolutions"].append(f"{what} at {t:.2f} s")
            self._note(f"{waiter}: conflict resolved: {what}")
        for robot, task, idx, reason in rep.failed:
            self._fail(robot, task, idx, reason, t)
        for robot, task, idx, why in rep.handoffs:
            self._handoff(robot, task, idx, why, t)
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
                act = self.coordinator.active(c.robot)
                reentry = act is not None and act.reentry
                self._close_wait(
                    c.robot, t, "dispatched (re-entry RM first)" if reentry else "dispatched"
                )
                st.seq = c.seq
                req = st.request
                kind = SubtaskType(c.kind)
                st.open_entry = TimelineEntry(
                    c.robot,
                    c.task_id,
                    c.subtask_index,
                    kind.label,
                    t,
                    label=(
                        act.tag
                        if reentry and act is not None
                        else (req.tag if req is not None else "")
                    ),
                    bundle=req.bundle if req is not None and not reentry else "",
                    detail="re-entry (resumption rule)" if reentry else "",
                )
            if self.cfg.mode != "multiflex" and c.reactive:
                c = _replace_reactive(c, False)
            out.append(c)
        return out

    def _close_wait(self, robot: str, t: float, ended: str = "dispatched") -> None:
        st = self._st[robot]
        if st.wait_entry is not None:
            st.wait_entry.end_s = t
            self.timeline.append(st.wait_entry)
            st.wait_entry = None
        wl = st.wait_log
        if wl is not None:
            wl["end_s"] = round(t, 4)
            if ended == "dispatched" and wl["resolutions"]:
                ended = f"dispatched after {wl['resolutions'][-1]}"
            wl["ended"] = ended
            self.wait_log.append(wl)
            st.wait_log = None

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
        if req.kind == SubtaskType.RM and req.q_goal is not None and not req.reentry:
            # an RM approach may not end inside the static clearance band (an NRM may touch)
            d, obst = self._static_distance(robot, np.asarray(req.q_goal, dtype=float))
            if d < self._goal_clearance():
                label = req.tag or "RM"
                self._fail(
                    robot,
                    cur.task_id,
                    cur.index,
                    f"task '{cur.task_id}' sub-task {cur.index + 1} ('{label}') on robot "
                    f"'{robot}': the goal is {d:.3f} m from '{obst}' (an RM goal needs >= "
                    f"{self._goal_clearance():.3f} m, d_eq)",
                    t,
                )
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
        if st.so_pending:
            st.so_pending = False
            self.standoffs["unresolved"] += 1
        st.so_key = None
        if st.open_entry is not None:
            st.open_entry.end_s = t
            st.open_entry.detail = f"failed: {reason}"
            self.timeline.append(st.open_entry)
            st.open_entry = None
        self._close_wait(robot, t, ended=f"task failed: {reason}")
        if self.task_planner.state(task_id) is TaskState.RUNNING:
            self.task_planner.fail_task(task_id, reason, t)
        self._check_complete(t)

    # ------------------------------------------------------------------ liveness
    def check_goals(self, t: float = 0.0) -> list[dict[str, Any]]:
        """Reject, before anything moves, the goals that can never be reached; set the bound.

        For every task and every robot still allowed to do it, each sub-task is resolved in
        order from the robot's park pose (a separate resolver: nothing is cached). An RM goal
        is rejected when it is IK-unreachable, closer than ``goal_clearance_m`` to a static
        object (or another robot's fixed base), or inside another robot's park body when that
        robot has no clearing pose. A rejected robot is dropped from the task's allowed set;
        a task left with none fails now with the reason. Returns the rejections.
        """
        from .global_planner import swept_fn
        from .trajectory import plan_lspb

        self._checked = True
        tp = self.task_planner
        res = Resolver(self.models, self._station_pose, self.cfg.resolver)
        clear_m = self._goal_clearance()
        swept = swept_fn(self.coordinator.grid)
        half = 0.5 * self.cfg.coordinator.inflate_m
        park_body = {
            r: _mask(
                self.coordinator.grid.n_voxels, swept(self.models[r], self.park[r][None, :], half)
            )
            for r in self.robot_names
        }
        clearable: dict[tuple[str, bytes], bool] = {}
        estimate = 0.0
        out: list[dict[str, Any]] = []
        for task in self.job.tasks:
            if tp.state(task.id).terminal:
                continue
            durations: dict[str, float] = {}
            whys: list[str] = []
            for robot in [r for r in self.robot_names if r in tp.allowed(task.id)]:
                q = self.park[robot].copy()
                m = self.models[robot]
                why = ""
                total = 0.0
                subs = task.resolved_subtasks(robot)
                for k, st in enumerate(subs):
                    label = st.label or st.action or SubtaskType(st.type).label
                    where = f"task '{task.id}' sub-task {k + 1} ('{label}') on robot '{robot}'"
                    try:
                        req = res.resolve(robot, task, k, q)
                    except ResolveError as exc:
                        if st.type is SubtaskType.RM:
                            why = f"{where}: {exc.problem}"
                            break
                        continue  # a path resolved from a nominal start; checked when it runs
                    if req.kind == SubtaskType.RM and req.q_goal is not None:
                        qg = np.asarray(req.q_goal, dtype=float)
                        d, obst = self._static_distance(robot, qg)
                        if d < clear_m:
                            why = (
                                f"{where}: the goal is {d:.3f} m from '{obst}' "
                                f"(an RM goal needs >= {clear_m:.3f} m, d_eq)"
                            )
                            break
                        gvol = _mask(self.coordinator.grid.n_voxels, swept(m, qg[None, :], half))
                        for o in self.robot_names:
                            if o == robot or not np.any(gvol & park_body[o]):
                                continue
                            key = (o, np.packbits(gvol).tobytes())
                            if key not in clearable:
                                clearable[key] = self.coordinator.clearing_pose_exists(o, gvol)
                            if not clearable[key]:
                                why = (
                                    f"{where}: the goal lies inside robot '{o}''s park body "
                                    f"and '{o}' has no clearing pose for it"
                                )
                                break
                        if why:
                            break
                        total += plan_lspb(
                            np.vstack([q, qg]), m.dq_max, m.ddq_max, speed_scale=req.speed_scale
                        ).duration
                        q = qg
                    elif req.kind == SubtaskType.NRM and req.path is not None:
                        total += (
                            plan_lspb(
                                req.path, m.dq_max, m.ddq_max, speed_scale=req.speed_scale
                            ).duration
                            + req.duration_s
                        )
                        q = np.asarray(req.path[-1], dtype=float)
                    else:
                        total += req.duration_s
                res.forget(robot)
                if why:
                    rec = {"task": task.id, "robot": robot, "reason": why}
                    out.append(rec)
                    self.goal_rejections.append(rec)
                    self._note(f"goal check: {why}")
                    whys.append(why)
                    full = "no allowed robot can reach its goals: " + "; ".join(whys)
                    tp.disallow(task.id, robot, full, t)
                    if tp.state(task.id).terminal:
                        self.failures.append(
                            {
                                "robot": robot,
                                "task": task.id,
                                "subtask": -1,
                                "reason": full,
                                "t_s": t,
                            }
                        )
                        break
                else:
                    durations[robot] = total
            if durations:
                estimate += durations[next(r for r in self.robot_names if r in durations)]
        self.single_robot_estimate_s = estimate
        if self.liveness_bound_s is None:
            last_event = max((at for _, at in self._timed), default=0.0)
            self.liveness_bound_s = (
                self.cfg.liveness_factor * estimate + last_event + self.cfg.liveness_slack_s
            )
        self._check_complete(t)
        return out

    def _goal_clearance(self) -> float:
        g = self.cfg.goal_clearance_m
        return float(g if g is not None else self.cfg.coordinator.body_inflate_m)

    def _static_distance(self, robot: str, q: NDArray[np.float64]) -> tuple[float, str]:
        """Smallest distance [m] of the robot's moving capsules at ``q`` to a static object of
        its roadmap (statics and the other robots' bases), and that object's name."""
        from .geometry import all_pairs_capsule_static

        gp = self.planners.get(robot)
        obs = getattr(gp, "obstacles", None)
        m = self.models[robot]
        if obs is None or not len(obs.names):
            return float("inf"), ""
        caps = np.ascontiguousarray(m.capsules(q), dtype=float)
        sel = np.asarray(m.capsule_active, dtype=bool) & ~np.asarray(m.fixed_capsules, dtype=bool)
        A = np.ascontiguousarray(caps[sel])
        ra = np.ascontiguousarray(np.asarray(m.capsule_radius, dtype=float)[sel])
        n = len(obs.names)
        d = np.empty((A.shape[0], n))
        pa = np.empty((A.shape[0], n, 3))
        pb = np.empty((A.shape[0], n, 3))
        all_pairs_capsule_static(A, ra, obs, d, pa, pb)
        j = int(np.argmin(d.min(axis=0)))
        return float(d.min()), str(obs.names[j])

    def _fail_remaining(self, t: float) -> None:
        """The liveness bound is exceeded: every task still open fails with the reason."""
        self.liveness_exceeded = True
        why = (
            f"liveness bound {self.liveness_bound_s:.1f} s exceeded (job still running at "
            f"t = {t:.1f} s; bound = {self.cfg.liveness_factor:g} x single-robot estimate "
            f"{self.single_robot_estimate_s:.1f} s + events + {self.cfg.liveness_slack_s:g} s)"
        )
        tp = self.task_planner
        for r in self.robot_names:
            a = tp.running(r)
            if a is not None:
                cur = tp.current_subtask(r)
                self._fail(r, a.task_id, cur.index if cur is not None else -1, why, t)
        for tid in list(tp.states()):
            if not tp.state(tid).terminal:
                tp.fail_task(tid, why, t)
        self._check_complete(t)

    def _handoff(self, robot: str, task_id: str, idx: int, why: str, t: float) -> None:
        """The coordinator's ladder took the request away: another robot, or fail the task."""
        tp = self.task_planner
        a = tp.running(robot)
        if a is None or a.task_id != task_id:
            return
        st = self._st[robot]
        reversible = (
            not tp.is_pinned(task_id)
            and not bool(getattr(self.models[robot], "holding", False))
            and all(is_reactive(x.type) for x in a.subtasks[:idx])  # only reactive sub-tasks
            and len(tp.allowed(task_id)) > 1
        )
        if not reversible:
            if why.startswith("conflict"):
                # repeated resolutions, but the task cannot move to another robot (it holds
                # the part / did non-reactive work): keep waiting; the sub-task's Wait clock
                # keeps running, so the per-wait timeout still ends it
                self._note(f"{robot}: task {task_id} cannot be handed off ({why}); waits on")
                if st.request is not None:
                    st.seq = 0
                    self.coordinator.request(st.request, requeued=True)
                return
            self._fail(robot, task_id, idx, f"{why}; no other robot can take it over", t)
            return
        self.handoffs.append(
            {"robot": robot, "task": task_id, "subtask": idx, "reason": why, "t_s": t}
        )
        self._note(f"{robot}: task {task_id} given back ({why})")
        self.coordinator.abort(robot)
        self.resolver.forget(robot)
        if st.open_entry is not None:
            st.open_entry.end_s = t
            self.timeline.append(st.open_entry)
            st.open_entry = None
        st.request = None
        st.seq = 0
        st.so_key = None
        self._close_wait(
            robot,
            t,
            ended=f"{'timed out' if why.startswith('waited') else 'escalated'}: {why}; "
            "task given back for another robot",
        )
        tp.give_back(robot, task_id, why, t)
        self._check_complete(t)

    def _monitor_standoffs(self, t: float) -> None:
        """No progress towards an RM goal for ``standoff_s`` near another robot: a standoff."""
        cfg = self.cfg
        co = self.coordinator
        for r in self.robot_names:
            st = self._st[r]
            a = co.active(r)
            if a is None or a.kind != SubtaskType.RM or a.q_goal is None or not st.seq:
                st.so_key = None
                continue
            key = (a.task_id, a.subtask_index, st.seq)
            d = float(np.max(np.abs(st.q - a.q_goal)))
            if st.so_key != key:
                st.so_key, st.so_best, st.so_t = key, d, t
                continue
            if d < st.so_best - cfg.standoff_progress_rad:
                st.so_best, st.so_t = d, t
                continue
            if t - st.so_t < cfg.standoff_s or d <= cfg.standoff_progress_rad:
                continue
            near = co.bodies_near(r, cfg.standoff_near_m)
            if not near:
                continue
            other = near[0]
            self.standoffs["detected"] += 1
            st.so_t, st.so_best = t, d
            rk = (r, a.task_id, a.subtask_index)
            n = self._so_retries.get(rk, 0) + 1
            self._so_retries[rk] = n
            label = a.tag or "RM"
            if n > cfg.max_standoff_retries:
                self._fail(
                    r,
                    a.task_id,
                    a.subtask_index,
                    f"standoff with '{other}': no progress towards the goal of sub-task "
                    f"{a.subtask_index + 1} ('{label}') for {cfg.standoff_s:g} s, "
                    f"{n - 1} resolutions did not help",
                    t,
                )
                continue
            mine = co.rank(r)
            theirs = co.rank(other)
            yielder, for_robot = (r, other) if mine < theirs else (other, r)
            if not co.request_yield(yielder, for_robot):
                yielder, for_robot = r, other
                co.request_yield(r, other)
            st.so_pending = True
            self._note(f"standoff {r} / {other}: {yielder} yields")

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
        if req.reentry:
            st.seq = 0  # the sub-task it leads to is pending at the coordinator again
            return
        if st.so_pending and req.kind == SubtaskType.RM:
            st.so_pending = False
            self.standoffs["resolved"] += 1
        st.so_key = None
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
                "type": SubtaskType(st.request.kind).label if st.request else "",
                "waiting": w is not None,
                "wait_reason": w.reason.value if w else "",
                "waiting_for": list(w.waiting_for) if w else [],
                "wait_since_s": st.wait_log["start_s"] if st.wait_log is not None else None,
                "holding": bool(getattr(self.models[r], "holding", False)),
            }
        return {
            "tasks": {tid: s.name for tid, s in tp.states().items()},
            "robots": robots,
            "complete": self.complete,
            "liveness_bound_s": self.liveness_bound_s,
        }

    def summary(self, t_end: float) -> dict[str, Any]:
        """The job summary fields that come from planning (see :mod:`multiflex_core.sim`)."""
        tp = self.task_planner.summary()
        tl = sorted(self.timeline, key=lambda e: (e.start_s, e.robot))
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
        for r in self.robot_names:
            work = sum(
                e.end_s - e.start_s
                for e in tl
                if e.robot == r and e.type in ("RM", "NRM", "NMA", "Idle")
            )
            per_robot[r]["utilisation"] = (
                round(work / t_span, 4)
                if (t_span := float(self.t_complete if self.t_complete is not None else t_end)) > 0
                else 0.0
            )
        # the Wait log, open Waits closed at the end
        log = list(self.wait_log)
        for r in self.robot_names:
            wl = self._st[r].wait_log
            if wl is not None:
                log.append({**wl, "end_s": round(t_end, 4), "ended": "open at end"})
        log.sort(key=lambda w: (w["start_s"], w["robot"]))
        for r in self.robot_names:
            mine_w = [w for w in log if w["robot"] == r]
            per_robot[r]["waits"] = len(mine_w)
            per_robot[r]["wait_s"] = round(sum(w["end_s"] - w["start_s"] for w in mine_w), 3)
        cs = self.coordinator.stats
        open_tl = [
            TimelineEntry(w["robot"], w["task"], w["subtask"], "Wait", w["start_s"], t_end,
                          detail=f"{w['reason']}: {', '.join(w['waiting_for'])} (open at end)")
            for w in log if w["ended"] == "open at end"
        ]  # fmt: skip
        tl = sorted(tl + open_tl, key=lambda e: (e.start_s, e.robot))
        unresolved = self.standoffs["unresolved"] + sum(
            1 for st in self._st.values() if st.so_pending
        )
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
            "waits": len(log),
            "wait_log": log[:_MAX_WAIT_LOG],  # the first ones; counts stay exact
            "wait_log_truncated": len(log) > _MAX_WAIT_LOG,
            "deadlocks_detected": int(cs["deadlocks"]),
            "deadlocks_resolved": int(cs["deadlocks_resolved"]),
            "escalations": int(cs["escalations"]),
            "handoffs": list(self.handoffs),
            "clearing_moves": int(cs["clearing_moves"]),
            "refused_resolutions": int(cs["refused_resolutions"]),
            "reentries": int(cs["reentries"]),
            "standoffs_detected": int(self.standoffs["detected"]),
            "standoffs_resolved": int(self.standoffs["resolved"]),
            "standoffs_unresolved": int(unresolved),
            "liveness_bound_s": round(float(self.liveness_bound_s), 3)
            if self.liveness_bound_s is not None
            else None,
            "liveness_exceeded": bool(self.liveness_exceeded),
            "single_robot_estimate_s": round(float(self.single_robot_estimate_s), 3),
            "goal_rejections": list(self.goal_rejections),
            "parks": int(cs["parks"]),
            "per_robot": per_robot,
            "timeline": [e.to_dict() for e in tl],
        }


_MAX_WAIT_LOG = 2000  # wait-log records in a summary (it travels as one message)


def _mask(n: int, idx: NDArray[np.int64]) -> NDArray[np.bool_]:
    m = np.zeros(n, dtype=bool)
    if idx.size:
        m[idx] = True
    return m


def _replace_reactive(c: PlanCommand, reactive: bool) -> PlanCommand:
    from dataclasses import replace

    return replace(c, reactive=reactive)


def robots_for_mode(mode: str, robots: Sequence[str]) -> tuple[str, ...]:
    """The robots a baseline runs: ``single`` keeps the first one."""
    if mode == "single":
        return (robots[0],)
    return tuple(robots)
