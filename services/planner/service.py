"""The non-real-time planner service: jobs in over Zenoh, plans out, status and summary back.

One asyncio loop (uvloop in the process) answers queries and moves messages; the
planning itself — :class:`~multiflex_core.planner.CellPlanner` (Task Planner, Motion
Coordinator, one Global Planner per robot), wired exactly like the lockstep simulation
(:mod:`multiflex_core.sim`) — runs in one dedicated worker thread, so a long planning
cycle never delays a query reply. Roadmaps are loaded (or built) in a daemon thread at
start-up; until they are ready, submitted jobs are accepted and queued.

Keys (:mod:`multiflex_core.protocol.keys`)
------------------------------------------
=============================  ==========  ===============================================
``jobs/submit``                queryable   :class:`JobSubmit` in; :class:`JobAccepted` reply,
                                           or an *error* reply carrying :class:`JobRejected`
``jobs/<job_id>/status``       publisher   :class:`JobStatus` at ``status_period_s`` while
                                           running, and a final one with the summary
``jobs/<job_id>/status``       queryable   the job's latest :class:`JobStatus` (one per job,
                                           recent jobs) — ``submit --wait`` cannot miss the end
``robots/<r>/plan``            publisher   :class:`PlanMsg`
``robots/<r>/state``           subscriber  :class:`RobotStateMsg` (measured q, plan seq)
``robots/<r>/event``           subscriber  :class:`RobotEvent` (``subtask_done``, ``fault``, …)
``cell/monitor``               subscriber  :class:`MonitorMsg` → the summary's clearance fields
``telemetry/<service>``        both        own :class:`Telemetry` every ``telemetry_period_s``;
                                           the local planner's QP counters → ``qp_failures``
``alive/<name>``               token       declared as soon as the queryables serve
=============================  ==========  ===============================================

Planning loop (one job at a time; further jobs queue, journaled)
-----------------------------------------------------------------
Every ``cycle_s`` (cell ``[planner] cycle_ms``) and right after a robot event: the
latest measured states are fed to ``observe``, ``cycle(t)`` runs, every
:class:`~multiflex_core.coordinator.PlanCommand` is published as a :class:`PlanMsg`.
``subtask_done`` → ``on_done``, ``fault`` / ``plan_rejected`` → ``on_fault``; each
triggers a cycle (``controller_lost`` / ``recovered`` are left to the state check, see
*Lost events*). ``t`` = seconds since the job started (the service's clock). After a
``subtask_done`` the robot's configuration is taken to be the plan's last waypoint until
its next motion is sent (the local planner reports done within its goal tolerance; a
decimated state message may still show the robot mid-way, and resolving the next
Cartesian sub-task from there could ask for a wrist flip).

Wire sequence numbers: the coordinator numbers commands from 1 in every job; a local
planner ignores a plan whose ``seq`` is not above the last it accepted. The service
therefore numbers the plans of each robot itself, above the highest number used so far
or reported by the robot's ``plan_seq`` (after a planner restart), keeps the map wire
seq → command seq of the running job, and drops events of plans it does not know (an
earlier job's) as stale.

``PlanMsg.holding`` is the held-part state *during* that plan; a command whose
``holding`` is set (grasp / release) changes it once its ``subtask_done`` arrives.
A ``subtask_done`` event may carry the action's outcome as ``detail = "outcome=<name>"``
(else the job's ``simulated_outcome`` / first declared outcome is used).

Lost events: the robots' states are checked against the plans in flight
(:meth:`PlannerService._check_stalls`): a plan the state shows finished is completed even
if its ``subtask_done`` was lost; a plan the local planner dropped (restart, controller
reconnect and resync) is re-sent once from the waypoint nearest to the robot; a robot
that stays faulted / disconnected without a fault event fails its sub-task after
``stall_s`` — a job never hangs on a lost event.

Setpoint latency: ``setpoint_latency_ms`` = the submit query's arrival → the first
sign that the local planner streams the job's first plan (its ``plan_accepted`` event,
a state with that ``plan_seq``, or its ``subtask_done``, whichever comes first); the
local planner sends a setpoint to the controller in the period after it accepts a plan.
``plan_latency_ms`` = submit → first plan published.

Live planner state for ``multiflex status`` travels in the planner's
:class:`Telemetry`: ``stats`` = cycle-time figures and loop lag; ``counters`` = job
counts, ``robot.<r>.waiting`` (0/1), ``robot.<r>.subtask`` (index, -1 none) and
``robot.<r>.task.<task_id>`` (the sub-task index of the task the robot runs).

Journal and restart
-------------------
A job is appended (:class:`services.journal.JobJournal`, SQLite WAL) *before* the
:class:`JobAccepted` reply; every task transition is recorded; the job ends
``succeeded`` / ``failed`` with its summary. On start the journal's unfinished jobs are
reloaded: a job that never started is re-validated and queued again (resumed from its
start — no task of it had run); a job that was running is marked failed with the
reason "planner restarted mid-job; resume not supported …" (the core offers no way to
preload completed tasks, nor to know what a robot holds) and its final status is
published and queryable. A clean stop (SIGTERM) fails the running job the same way,
with its partial summary; queued jobs stay queued in the journal.

Bad input never stops the service: a malformed payload, an invalid job (cycle, NaN,
unknown station, …) becomes a :class:`JobRejected` error reply naming task and field.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import threading
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

from multiflex_core.clock import Clock, MonotonicClock
from multiflex_core.errors import MultiflexError, ProtocolError
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m
from services.common.bridge import Bridge, Received
from services.journal import AsyncJobJournal, JournalError

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import CellConfig
    from multiflex_core.planner import CellPlanner
    from multiflex_core.tasks import JobSpec

log = logging.getLogger(__name__)

__all__ = [
    "PlannerFactory",
    "PlannerService",
    "PlannerServiceConfig",
    "default_planner_factory",
]

R = TypeVar("R")

PlannerFactory = Callable[["CellConfig", Callable[[str, int, int], None] | None], dict[str, Any]]
"""``factory(cell, progress) -> {robot: GlobalPlanner}`` (blocking; runs in a thread)."""

RESTART_REASON = (
    "planner restarted mid-job; resume not supported for a job that had started "
    "(the Task Planner cannot preload completed tasks and the robots' held parts are "
    "unknown) — resubmit the remaining work"
)


@dataclass(frozen=True, slots=True)
class PlannerServiceConfig:
    """Planner-service settings.

    Attributes:
        name: the process / service name (liveliness token, telemetry key).
        cycle_s: planning cycle [s] (None: the cell's ``[planner] cycle_ms``, else 40 ms).
        status_period_s: JobStatus publication period while a job runs [s].
        telemetry_period_s: own Telemetry period [s].
        state_timeout_s: how long a starting job waits for every robot's first state [s].
        max_job_s: a job still running after this long is stopped: ``deadlock`` [s].
        monitor_settle_s: at the end of a job, wait this long for a fresh monitor sample.
        query_timeout_s: a submit that takes longer gets an error reply [s].
        max_queued_jobs: more queued jobs than this are rejected.
        recent_jobs: finished jobs whose status stays queryable.
        moving_dq: a robot with a joint speed above this is "moving" [rad/s].
        planners_timeout_s: how long a job waits for the roadmaps to load [s].
        stall_s: a robot whose state shows its active plan finished or dropped, or
            shows it faulted, for this long without the matching event: the completion
            is taken from the state, the plan is re-sent, or the sub-task fails (see
            :meth:`PlannerService._check_stalls`) [s].
        max_resends: how often a dropped plan is re-sent before its sub-task fails.
    """

    name: str = "planner"
    cycle_s: float | None = None
    status_period_s: float = 0.25
    telemetry_period_s: float = 1.0
    state_timeout_s: float = 15.0
    max_job_s: float = 3600.0
    monitor_settle_s: float = 0.5
    query_timeout_s: float = 30.0
    max_queued_jobs: int = 100
    recent_jobs: int = 64
    moving_dq: float = 1e-3
    planners_timeout_s: float = 1800.0
    stall_s: float = 2.0
    max_resends: int = 1


def default_planner_factory(cache_dir: Path | None) -> PlannerFactory:
    """The real Global Planners: roadmaps loaded from ``cache_dir`` or built (slow)."""

    def factory(
        cell: CellConfig, progress: Callable[[str, int, int], None] | None
    ) -> dict[str, Any]:
        from multiflex_core.sim import build_global_planners

        models = {n: cell.build_robot(n) for n in cell.robot_names}
        return build_global_planners(cell, models, cache_dir, progress)

    return factory


# ----------------------------------------------------------------------------- helpers


def _lower_thread_priority(nice: int, idle: bool = False) -> None:
    """Lower this thread's priority (Linux: per thread) so one-off heavy work (roadmap
    load / build, job validation) yields the shared core to the controller emulators:
    ``SCHED_IDLE`` when ``idle`` (runs only when that core has nothing else to do), else
    the nice value."""
    tid = threading.get_native_id()
    if idle:
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            return
    with contextlib.suppress(AttributeError, OSError):
        os.setpriority(os.PRIO_PROCESS, tid, nice)


def _run_in_daemon_thread(fn: Callable[[], R], name: str, nice: int = 19) -> asyncio.Future[R]:
    """Run ``fn`` in a daemon thread (a roadmap build must not block process exit)."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[R] = loop.create_future()

    def settle(ok: bool, value: Any) -> None:
        if fut.done():
            return
        if ok:
            fut.set_result(value)
        else:
            fut.set_exception(value)

    def target() -> None:
        _lower_thread_priority(nice)
        try:
            result = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the loop
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, False, exc)
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, True, result)

    threading.Thread(target=target, name=name, daemon=True).start()
    return fut


def _finite_or_none(x: float | None, digits: int = 5) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


def _percentile(values: deque[float] | list[float], p: float) -> float:
    if not values:
        return 0.0
    return float(np.percentile(np.fromiter(values, dtype=float), p))


_PLAN_FIELDS = frozenset(f.name for f in dataclasses.fields(m.PlanMsg))
"""PlanMsg fields (``waiting`` — a Wait hold that never reports done — and ``park`` are
sent when the schema has them)."""

_TASK_STATE = {
    "PENDING": m.TaskState.PENDING,
    "READY": m.TaskState.READY,
    "RUNNING": m.TaskState.RUNNING,
    "DONE": m.TaskState.DONE,
    "SKIPPED": m.TaskState.SKIPPED,
    "FAILED": m.TaskState.FAILED,
}


@dataclass(slots=True)
class _RobotLatest:
    """Latest measured state of one robot (from its RobotStateMsg)."""

    q: NDArray[np.float64]
    dq: NDArray[np.float64]
    plan_seq: int
    status: m.RobotStatus
    t_recv: float
    progress: float = 0.0


@dataclass(slots=True)
class _Event:
    robot: str
    kind: m.EventKind
    seq: int  # the coordinator's command seq (0: not a plan of this job)
    wire: int  # the plan seq on the wire
    detail: str
    t_recv: float


@dataclass(slots=True)
class _Active:
    """The plan a robot executes (sent, neither done nor failed yet)."""

    wire: int
    t_sent: float
    msg: m.PlanMsg
    resends: int = 0


@dataclass(slots=True)
class _MonitorAgg:
    """Monitor figures over one job."""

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
class _Job:
    """A job the service knows (queued, running or finished)."""

    job_id: str
    name: str
    submitted_at: float  # service clock [s]
    spec: JobSpec | None
    task_ids: tuple[str, ...]
    state: m.JobState = m.JobState.QUEUED
    tasks: dict[str, m.TaskState] = field(default_factory=dict)
    progress: float = 0.0
    summary: dict[str, Any] | None = None
    reason: str = ""
    queryable: Any = None

    def status_msg(self) -> m.JobStatus:
        return m.JobStatus(
            self.job_id,
            self.state,
            dict(self.tasks),
            min(1.0, max(0.0, self.progress)),
            self.summary,
            self.reason[: m.MAX_TEXT_LEN],
        )


@dataclass(slots=True)
class _Run:
    """The job being executed."""

    job: _Job
    cp: CellPlanner
    t0: float
    robots: tuple[str, ...]
    wire_map: dict[str, dict[int, int]]
    holding: dict[str, bool]
    holding_after: dict[str, dict[int, bool]]
    first_seq: dict[str, int] = field(default_factory=dict)
    events: asyncio.Queue[_Event] = field(default_factory=asyncio.Queue)
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    mon: _MonitorAgg = field(default_factory=_MonitorAgg)
    qp_base: dict[str, int] = field(default_factory=dict)
    t_plan_first: float | None = None
    t_setpoint_first: float | None = None
    task_robot: dict[str, str] = field(default_factory=dict)
    robot_status: dict[str, dict[str, Any]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)  # waits, standoffs, deadlocks (core)
    plans_sent: int = 0
    sent_end: dict[str, dict[int, NDArray[np.float64]]] = field(default_factory=dict)
    hold_q: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    active: dict[str, _Active] = field(default_factory=dict)
    stall_since: dict[str, float] = field(default_factory=dict)


# ----------------------------------------------------------------------------- service


class PlannerService:
    """The planner process's service object (collaborators injected).

    Args:
        cell: the loaded cell.
        bridge: an open :class:`~services.common.bridge.Bridge`.
        journal: an open :class:`~services.journal.AsyncJobJournal`.
        clock: monotonic time source.
        config: settings.
        planner_factory: builds the Global Planners (default: roadmaps from
            ``cache_dir``; tests pass a cheap one).
        cache_dir: roadmap cache for the default factory.
    """

    def __init__(
        self,
        cell: CellConfig,
        bridge: Bridge,
        journal: AsyncJobJournal,
        clock: Clock | None = None,
        config: PlannerServiceConfig | None = None,
        planner_factory: PlannerFactory | None = None,
        cache_dir: Path | None = None,
    ) -> None:
        from multiflex_core.local_planner import LocalPlannerConfig

        self.cell = cell
        self.bridge = bridge
        self.journal = journal
        self.clock: Clock = clock or MonotonicClock()
        self.cfg = cfg = config or PlannerServiceConfig()
        keys.validate_name(cfg.name, "service")
        self.cell_name = cell.name
        self.robots: tuple[str, ...] = tuple(cell.robot_names)
        cyc = (
            cfg.cycle_s
            if cfg.cycle_s is not None
            else float(cell.planner.get("cycle_ms", 40.0)) / 1000.0
        )
        if not (math.isfinite(cyc) and cyc > 0.0):
            raise ValueError(f"planning cycle must be > 0 s, got {cyc}")
        self.cycle_s = cyc
        self.lp_cfg = LocalPlannerConfig.from_mapping(dict(cell.local_planner))
        self._factory = planner_factory or default_planner_factory(cache_dir)
        self._core_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner-core")
        self._validate_pool = ThreadPoolExecutor(
            max_workers=1,
            thread_name_prefix="job-validate",
            initializer=_lower_thread_priority,
            initargs=(10,),
        )
        self._cell_info: Any = None
        self._planners: dict[str, Any] | None = None
        self._planners_ready = asyncio.Event()
        self._load_error = ""
        self._load_progress: dict[str, tuple[int, int]] = {}
        self._queue: deque[_Job] = deque()
        self._queue_event = asyncio.Event()
        self._jobs: dict[str, _Job] = {}
        self._finished_order: deque[str] = deque()
        self._run: _Run | None = None
        self._states: dict[str, _RobotLatest] = {}
        self._monitor_last: m.MonitorMsg | None = None
        self._monitor_t_recv = -math.inf
        self._qp_counters: dict[str, int] = {}
        self._wire_seq: dict[str, int] = {r: 0 for r in self.robots}
        self._journal_q: asyncio.Queue[tuple[str, tuple[Any, ...]]] = asyncio.Queue()
        self._stop: asyncio.Event | None = None
        self._plan_pub: dict[str, Any] = {}
        self._cycle_ms: deque[float] = deque(maxlen=2048)
        self._lag_ms: deque[float] = deque(maxlen=256)
        self.counters: dict[str, int] = {
            "submits": 0,
            "jobs_accepted": 0,
            "jobs_rejected": 0,
            "jobs_succeeded": 0,
            "jobs_failed": 0,
            "cycles": 0,
            "plans_sent": 0,
            "events": 0,
            "stale_events": 0,
            "bad_messages": 0,
            "faults": 0,
            "plans_resent": 0,
        }

    # ------------------------------------------------------------------ lifecycle

    @property
    def ready(self) -> bool:
        """Whether the Global Planners are loaded (jobs can start)."""
        return self._planners is not None

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop`` is set, then shut down (bounded)."""
        self._stop = stop
        br = self.bridge
        for r in self.robots:
            self._plan_pub[r] = br.publisher(keys.robot_plan(self.cell_name, r), must_arrive=True)
        subs = {
            "states": br.subscribe(keys.robot_state_all(self.cell_name), maxsize=4096),
            "events": br.subscribe(keys.robot_event_all(self.cell_name), maxsize=4096),
            "monitor": br.subscribe(keys.monitor(self.cell_name), maxsize=256),
            "telemetry": br.subscribe(keys.telemetry_all(self.cell_name), maxsize=256),
        }
        await self._recover()
        br.queryable(
            keys.job_submit(self.cell_name),
            self._on_submit,
            timeout_s=self.cfg.query_timeout_s,
            on_error=self._reject,
        )
        br.declare_token(keys.alive(self.cell_name, self.cfg.name))
        log.info(
            "planner '%s' serving cell '%s' (%d robots, cycle %.0f ms)",
            self.cfg.name,
            self.cell_name,
            len(self.robots),
            self.cycle_s * 1000.0,
        )
        workers: list[asyncio.Task[Any]] = []
        try:
            async with asyncio.TaskGroup() as tg:
                workers += [
                    tg.create_task(self._load_planners(), name="load_planners"),
                    tg.create_task(self._consume_states(subs["states"]), name="states"),
                    tg.create_task(self._consume_events(subs["events"]), name="events"),
                    tg.create_task(self._consume_monitor(subs["monitor"]), name="monitor"),
                    tg.create_task(self._consume_telemetry(subs["telemetry"]), name="telemetry_in"),
                    tg.create_task(self._journal_writer(), name="journal"),
                    tg.create_task(self._telemetry_loop(), name="telemetry_out"),
                    tg.create_task(self._lag_probe(), name="lag_probe"),
                ]
                runner = tg.create_task(self._job_runner(), name="job_runner")
                await stop.wait()
                log.info("planner stopping; counters %s", dict(self.counters))
                # the runner ends the running job (bounded), then everything else is cancelled
                self._queue_event.set()
                done, _ = await asyncio.wait({runner}, timeout=10.0)
                if not done:
                    log.warning("job runner did not stop in 10 s: cancelling it")
                    runner.cancel()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._drain_journal(), 5.0)
                for w in workers:
                    w.cancel()
        finally:
            self._core_pool.shutdown(wait=False, cancel_futures=True)
            self._validate_pool.shutdown(wait=False, cancel_futures=True)

    async def _drain_journal(self) -> None:
        await self._journal_q.join()

    async def _core(self, fn: Callable[..., R], *args: Any) -> R:
        """Run ``fn`` on the planner-core thread (the only thread touching CellPlanner)."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._core_pool, lambda: fn(*args))

    async def _load_planners(self) -> None:
        t0 = self.clock.now()

        def progress(robot: str, done: int, total: int) -> None:
            self._load_progress[robot] = (done, total)

        try:
            planners = await _run_in_daemon_thread(
                lambda: self._factory(self.cell, progress), "roadmap-load"
            )
        except Exception as exc:
            self._load_error = (
                f"the Global Planners could not be loaded: {type(exc).__name__}: {exc}"
            )
            log.exception("%s", self._load_error)
            self._planners_ready.set()
            return
        missing = [r for r in self.robots if r not in planners]
        if missing:
            self._load_error = f"no Global Planner for robot(s) {', '.join(missing)}"
            log.error("%s", self._load_error)
        else:
            self._planners = planners
            log.info("Global Planners ready in %.1f s", self.clock.now() - t0)
            t1 = self.clock.now()
            try:
                await self._core(self._warm_up)
                log.info("planning warmed up in %.2f s", self.clock.now() - t1)
            except Exception:  # a warm-up is an optimisation: never fatal
                log.exception("planning warm-up failed (the first job may be slower)")
        self._planners_ready.set()

    def _warm_up(self) -> None:
        """Run the planning code paths once on a dry job, before the first real one.

        Numba loads a compiled kernel the first time it is called; each load costs a few MB
        and milliseconds. Without this the planner's first job that needed a wait, an NRM
        swept volume or a goal check loaded them mid-job (measured: +26 MB of RSS in the
        soak's second job, and a late cycle). The dry job gives every robot an RM to its
        home, an NRM back and forth and an Idle; its commands are completed at once, so
        Task Planner, Resolver, Motion Coordinator (goal, swept and body volumes, roadmap
        queries) and the liveness estimate all run. Nothing is published.
        """
        from multiflex_core.cell import CellInfoView
        from multiflex_core.tasks import parse_job

        cell = self.cell
        tasks = []
        for r in self.robots:
            home = [float(v) for v in cell.robot(r).home_deg]
            near = [h + (2.0 if k == 0 else 0.0) for k, h in enumerate(home)]
            tasks.append(
                {
                    "id": f"warm_{r}",
                    "robots": [r],
                    "subtasks": [
                        {"type": "RM", "goal": {"joints_deg": home}},
                        {"type": "NRM", "waypoints_deg": [near, home]},
                        {"type": "Idle", "duration_s": 0.1},
                    ],
                }
            )
        spec = parse_job({"job": {"name": "warm-up"}, "tasks": tasks}, CellInfoView(cell))
        cp = self._make_cell_planner(spec)
        t = 0.0
        for _ in range(40):
            for r in self.robots:
                cp.observe(r, cell.robot(r).home_q(), False)
            for c in cp.cycle(t):
                if not c.waiting:
                    cp.on_done(c.robot, c.seq, t)
            t += self.cycle_s
            if cp.complete:
                break
        cp.summary(t)

    # ------------------------------------------------------------------ journal / restart

    async def _recover(self) -> None:
        """Reload the journal's unfinished jobs: queue never-started ones, fail the others."""
        loop = asyncio.get_running_loop()
        try:
            recent = await loop.run_in_executor(
                None, self.journal.journal.jobs, self.cfg.recent_jobs
            )
            unfinished = await self.journal.unfinished()
        except Exception as exc:  # a broken journal is fatal: the service cannot keep jobs
            raise MultiflexError(f"cannot read the job journal: {exc}") from exc
        for rec in reversed(recent):
            rec_states = {k: v for k, v in rec.task_states.items() if k}
            if rec.finished and rec.job_id not in self._jobs:
                job = _Job(rec.job_id, "", rec.accepted_at, None, tuple(rec_states))
                job.state = (
                    m.JobState(rec.state)
                    if rec.state in {s.value for s in m.JobState}
                    else m.JobState.FAILED
                )
                job.tasks = {k: _wire_task_state(v) for k, v in rec_states.items()}
                job.progress = 1.0
                job.reason = rec.reason
                if rec.summary is not None:
                    with contextlib.suppress(Exception):
                        s = msgpack.unpackb(rec.summary, raw=False)
                        job.summary = s if isinstance(s, dict) else None
                self._remember(job)
                self._finished_order.append(job.job_id)
        for rec in unfinished:
            now = self.clock.now()
            states = {k: v for k, v in rec.task_states.items() if k}
            started = rec.state != "accepted" or bool(rec.task_states)
            if started:
                done = sorted(t for t, s in states.items() if s in ("DONE", "done"))
                reason = RESTART_REASON + (
                    f" (tasks already done: {', '.join(done)})"
                    if done
                    else " (no task had finished)"
                )
                job = _Job(rec.job_id, "", now, None, tuple(states))
                job.tasks = {k: _wire_task_state(v) for k, v in states.items()}
                await self._finish_failed_unrun(job, reason, states)
                log.warning("job %s: %s", rec.job_id, reason)
                continue
            try:
                sub = m.JobSubmit.decode(rec.spec)
                spec = await self._validate(sub.spec)
            except Exception as exc:
                reason = f"planner restarted; the journaled job is no longer valid: {exc}"
                job = _Job(rec.job_id, "", now, None, ())
                await self._finish_failed_unrun(job, reason, {})
                log.warning("job %s: %s", rec.job_id, reason)
                continue
            job = _Job(rec.job_id, spec.name, now, spec, spec.task_ids)
            job.tasks = {t: m.TaskState.PENDING for t in spec.task_ids}
            self._remember(job)
            self._queue.append(job)
            log.info("job %s (%s) resumed from the journal: queued", rec.job_id, spec.name)
        if self._queue:
            self._queue_event.set()

    async def _finish_failed_unrun(
        self, job: _Job, reason: str, task_states: Mapping[str, str]
    ) -> None:
        job.state = m.JobState.FAILED
        job.reason = reason
        job.progress = 1.0 if task_states else 0.0
        job.summary = {
            "job_id": job.job_id,
            "completed_tasks": sum(1 for s in task_states.values() if s in ("DONE", "done")),
            "failed": [{"task": "", "reason": reason}],
        }
        self._remember(job)
        self._finished_order.append(job.job_id)
        try:
            await self.journal.fail(
                job.job_id, self.clock.now(), reason, msgpack.packb(job.summary, use_bin_type=True)
            )
        except JournalError as exc:
            log.warning("journal: %s", exc)
        self.counters["jobs_failed"] += 1
        self._publish_status(job)

    def _journal(self, op: str, *args: Any) -> None:
        """Queue a journal write (the writer task keeps the order)."""
        self._journal_q.put_nowait((op, args))

    async def _journal_writer(self) -> None:
        while True:
            op, args = await self._journal_q.get()
            try:
                await getattr(self.journal, op)(*args)
            except JournalError as exc:
                log.warning("journal %s: %s", op, exc)
            except Exception:
                log.exception("journal %s failed", op)
            finally:
                self._journal_q.task_done()

    def _remember(self, job: _Job) -> None:
        """Keep ``job`` queryable on its status key (bounded to ``recent_jobs`` finished)."""
        self._jobs[job.job_id] = job
        if job.queryable is None:
            job_id = job.job_id

            async def answer(payload: bytes, params: str) -> bytes:
                j = self._jobs.get(job_id)
                if j is None:
                    raise MultiflexError(f"job '{job_id}' is no longer kept")
                return j.status_msg().encode()

            job.queryable = self.bridge.queryable(keys.job_status(self.cell_name, job_id), answer)
        while len(self._finished_order) > self.cfg.recent_jobs:
            old = self._jobs.pop(self._finished_order.popleft(), None)
            if old is not None and old.queryable is not None:
                with contextlib.suppress(Exception):
                    old.queryable.undeclare()

    # ------------------------------------------------------------------ submit

    def _reject(self, exc: BaseException) -> bytes:
        """An error reply: :class:`JobRejected` naming task and field."""
        self.counters["jobs_rejected"] += 1
        log.info("job rejected: %s", exc)
        try:
            return m.JobRejected.from_error(exc).encode()
        except Exception:  # never fail to answer
            return m.JobRejected(f"{type(exc).__name__}").encode()

    async def _validate(self, spec: Mapping[str, Any]) -> JobSpec:
        loop = asyncio.get_running_loop()

        def work() -> JobSpec:
            from multiflex_core.cell import CellInfoView
            from multiflex_core.tasks import parse_job

            if self._cell_info is None:
                self._cell_info = CellInfoView(self.cell)
            return parse_job(spec, self._cell_info)

        return await loop.run_in_executor(self._validate_pool, work)

    async def _on_submit(self, payload: bytes, parameters: str) -> bytes:
        """The ``jobs/submit`` queryable: validate, journal, queue, reply."""
        t_recv = self.clock.now()
        self.counters["submits"] += 1
        sub = m.JobSubmit.decode(payload)  # ProtocolError -> JobRejected
        if self._load_error:
            raise MultiflexError(f"the planner cannot run jobs: {self._load_error}")
        queued = sum(1 for j in self._queue)
        if queued >= self.cfg.max_queued_jobs:
            raise MultiflexError(f"the job queue is full ({queued} jobs waiting)")
        spec = await self._validate(sub.spec)  # JobSpecError / DependencyCycleError
        job_id = await self.journal.accept(payload, t_recv, sub.client_id)
        job = _Job(job_id, spec.name, t_recv, spec, spec.task_ids)
        job.tasks = {t: m.TaskState.PENDING for t in spec.task_ids}
        self._remember(job)
        self._queue.append(job)
        self._queue_event.set()
        self.counters["jobs_accepted"] += 1
        log.info(
            "job %s accepted: '%s', %d tasks%s",
            job_id,
            spec.name,
            len(spec.task_ids),
            "" if self.ready and self._run is None else " (queued)",
        )
        self._publish_status(job)
        return m.JobAccepted(job_id).encode()

    # ------------------------------------------------------------------ subscriptions

    async def _consume_states(self, sub: Any) -> None:
        async for item in sub:
            try:
                msg = m.RobotStateMsg.decode(item.payload)
            except ProtocolError as exc:
                self._bad(item, exc)
                continue
            if msg.robot not in self._wire_seq:
                continue
            now = self.clock.now()
            self._states[msg.robot] = _RobotLatest(
                np.array(msg.q), np.array(msg.dq), msg.plan_seq, msg.status, now, msg.progress
            )
            run = self._run
            if run is not None and run.t_setpoint_first is None:
                first = run.first_seq.get(msg.robot)
                if first is not None and msg.plan_seq >= first:
                    run.t_setpoint_first = now

    async def _consume_events(self, sub: Any) -> None:
        async for item in sub:
            try:
                ev = m.RobotEvent.decode(item.payload)
            except ProtocolError as exc:
                self._bad(item, exc)
                continue
            self.counters["events"] += 1
            run = self._run
            if run is None or ev.robot not in run.wire_map:
                continue
            now = self.clock.now()
            seq = run.wire_map[ev.robot].get(ev.plan_seq, 0)
            if ev.kind in (
                m.EventKind.PLAN_ACCEPTED,
                m.EventKind.SUBTASK_DONE,
                m.EventKind.GOAL_REACHED,
            ):
                first = run.first_seq.get(ev.robot)
                if run.t_setpoint_first is None and first is not None and ev.plan_seq >= first:
                    run.t_setpoint_first = now
            if ev.kind in (m.EventKind.SUBTASK_DONE, m.EventKind.PLAN_REJECTED) and seq <= 0:
                self.counters["stale_events"] += 1
                continue
            if ev.kind in (m.EventKind.CONTROLLER_LOST, m.EventKind.RECOVERED):
                # a reconnect drops the plan and resyncs: _check_stalls re-sends it once the
                # robot is back, or fails the sub-task if it stays disconnected
                log.warning(
                    "robot %s: %s (plan %d): %s", ev.robot, ev.kind.value, ev.plan_seq, ev.detail
                )
                continue
            if ev.kind in (m.EventKind.SUBTASK_DONE, m.EventKind.FAULT, m.EventKind.PLAN_REJECTED):
                run.events.put_nowait(_Event(ev.robot, ev.kind, seq, ev.plan_seq, ev.detail, now))
                run.wake.set()

    async def _consume_monitor(self, sub: Any) -> None:
        async for item in sub:
            try:
                msg = m.MonitorMsg.decode(item.payload)
            except ProtocolError as exc:
                self._bad(item, exc)
                continue
            self._monitor_last = msg
            self._monitor_t_recv = self.clock.now()
            run = self._run
            if run is not None:
                run.mon.add(msg)

    async def _consume_telemetry(self, sub: Any) -> None:
        async for item in sub:
            try:
                msg = m.Telemetry.decode(item.payload)
            except ProtocolError as exc:
                self._bad(item, exc)
                continue
            if msg.service == self.cfg.name:
                continue
            n = sum(v for k, v in msg.counters.items() if k.startswith("qp_fail"))
            if any(k.startswith("qp_fail") for k in msg.counters):
                self._qp_counters[msg.service] = int(n)

    def _bad(self, item: Received, exc: Exception) -> None:
        self.counters["bad_messages"] += 1
        if self.counters["bad_messages"] <= 20 or self.counters["bad_messages"] % 1000 == 0:
            log.warning("dropped a bad message on %s: %s", item.key, exc)

    # ------------------------------------------------------------------ publishing

    def _publish_status(self, job: _Job) -> None:
        try:
            self.bridge.put(
                keys.job_status(self.cell_name, job.job_id),
                job.status_msg().encode(),
                must_arrive=True,  # the final status is what a client waits for
            )
        except Exception as exc:
            log.warning("could not publish the status of %s: %s", job.job_id, exc)

    async def _telemetry_loop(self) -> None:
        key = keys.telemetry(self.cell_name, self.cfg.name)
        while True:
            await asyncio.sleep(self.cfg.telemetry_period_s)
            try:
                self.bridge.put(key, self._telemetry().encode())
            except Exception as exc:
                log.warning("telemetry: %s", exc)

    def _telemetry(self) -> m.Telemetry:
        cyc = self._cycle_ms
        stats = {
            "cycle_period_ms": round(self.cycle_s * 1000.0, 3),
            "cycle_ms_p50": round(_percentile(cyc, 50), 3),
            "cycle_ms_p99": round(_percentile(cyc, 99), 3),
            "cycle_ms_max": round(max(cyc, default=0.0), 3),
            "loop_lag_ms_p50": round(_percentile(self._lag_ms, 50), 3),
            "loop_lag_ms_max": round(max(self._lag_ms, default=0.0), 3),
        }
        for r, (done, total) in sorted(self._load_progress.items()):
            if total > 0:
                stats[f"roadmap.{r}.progress"] = round(done / total, 4)
        counters = dict(self.counters)
        counters["ready"] = int(self.ready)
        counters["queued_jobs"] = len(self._queue)
        counters["running_jobs"] = int(self._run is not None)
        run = self._run
        if run is not None:
            for r, st in run.robot_status.items():
                counters[f"robot.{r}.waiting"] = int(bool(st.get("waiting")))
                counters[f"robot.{r}.subtask"] = int(st.get("subtask", -1))
                task = st.get("task") or ""
                if task and len(task) < 200:
                    counters[f"robot.{r}.task.{task}"] = int(st.get("subtask", -1))
            for k, v in run.counts.items():
                counters[f"job.{k}"] = int(v)
        return m.Telemetry(self.cfg.name, self.clock.now(), stats, counters)

    async def _lag_probe(self) -> None:
        """How late the loop wakes (a stalled loop would show here)."""
        period = 0.05
        while True:
            t = self.clock.now()
            await asyncio.sleep(period)
            self._lag_ms.append(max(0.0, (self.clock.now() - t - period) * 1000.0))

    # ------------------------------------------------------------------ job runner

    async def _job_runner(self) -> None:
        assert self._stop is not None
        while not self._stop.is_set():
            if not self._queue:
                self._queue_event.clear()
                await self._queue_event.wait()
                continue
            job = self._queue[0]
            try:
                await self._execute(job)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.exception("job %s: planner error", job.job_id)
                if not job.state.finished:
                    await self._end_job(
                        job, None, m.JobState.FAILED, f"planner error: {type(exc).__name__}: {exc}"
                    )
            finally:
                self._run = None
            if self._queue and self._queue[0] is job and job.state.finished:
                self._queue.popleft()
            elif self._stop.is_set() and not job.state.finished:
                break  # stopped before it started: it stays queued in the journal

    async def _wait_or_stop(self, event: asyncio.Event, timeout_s: float) -> bool:
        """Wait for ``event`` or the stop event; True if ``event`` is set."""
        assert self._stop is not None
        waits = {asyncio.ensure_future(event.wait()), asyncio.ensure_future(self._stop.wait())}
        try:
            await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
        return event.is_set()

    async def _execute(self, job: _Job) -> None:
        """Run one job to its end."""
        assert self._stop is not None
        if not self._planners_ready.is_set():
            log.info("job %s waits for the Global Planners", job.job_id)
            if not await self._wait_or_stop(self._planners_ready, self.cfg.planners_timeout_s):
                if self._stop.is_set():
                    return
                await self._end_job(
                    job, None, m.JobState.FAILED, "the Global Planners did not load in time"
                )
                return
        if self._planners is None:
            await self._end_job(
                job, None, m.JobState.FAILED, self._load_error or "no Global Planners"
            )
            return
        # every robot's state, fresh and not faulted (its measured configuration is where
        # planning starts)
        deadline = self.clock.now() + self.cfg.state_timeout_s
        bad_status = (m.RobotStatus.FAULT, m.RobotStatus.DISCONNECTED)
        while not self._stop.is_set():
            now = self.clock.now()
            missing = [
                r
                for r in self.robots
                if r not in self._states or now - self._states[r].t_recv > self.cfg.state_timeout_s
            ]
            faulted = [
                r for r in self.robots if r in self._states and self._states[r].status in bad_status
            ]
            if not missing and not faulted:
                break
            if now > deadline:
                why = []
                if missing:
                    why.append(
                        f"no state from robot(s) {', '.join(missing)} (is the local planner running?)"
                    )
                if faulted:
                    why.append(
                        "robot(s) not ready: "
                        + ", ".join(f"{r} {self._states[r].status.value}" for r in faulted)
                    )
                await self._end_job(
                    job,
                    None,
                    m.JobState.FAILED,
                    "; ".join(why) + f" — waited {self.cfg.state_timeout_s:g} s",
                )
                return
            await asyncio.sleep(0.05)
        if self._stop.is_set():
            return
        assert job.spec is not None
        cp = await self._core(self._make_cell_planner, job.spec)
        for r in self.robots:
            self._wire_seq[r] = max(self._wire_seq[r], self._states[r].plan_seq)
        now = self.clock.now()
        run = _Run(
            job=job,
            cp=cp,
            t0=now,
            robots=self.robots,
            wire_map={r: {} for r in self.robots},
            holding={r: False for r in self.robots},
            holding_after={r: {} for r in self.robots},
        )
        mon = self._monitor_last
        if mon is not None:
            run.mon.violations_base = mon.violations
        run.qp_base = dict(self._qp_counters)
        self._run = run
        job.state = m.JobState.RUNNING
        # a journal row without a task id marks the job started (a restart then knows the
        # robots may have moved / hold parts even if no task had finished)
        self._journal("record_task", job.job_id, "", "job_started", 0.0, "", "")
        log.info("job %s started", job.job_id)
        await self._loop(run)

    def _make_cell_planner(self, spec: JobSpec) -> CellPlanner:
        """Build the CellPlanner exactly as :class:`multiflex_core.sim.Simulation` does."""
        from multiflex_core.coordinator import CoordinatorConfig
        from multiflex_core.planner import CellPlanner, PlannerConfig

        cell = self.cell
        assert self._planners is not None
        planners = {n: self._planners[n] for n in self.robots}
        models = {}
        for n in self.robots:
            model = getattr(planners[n], "robot", None)
            if model is None:
                model = cell.build_robot(n)
            model.set_holding(False)  # a new job starts with empty grippers
            models[n] = model
        coord = CoordinatorConfig(
            inflate_m=float(cell.planner.get("inflate_m", self.lp_cfg.d_eq + 0.01)),
            body_inflate_m=float(cell.planner.get("body_inflate_m", self.lp_cfg.d_eq)),
        )
        return CellPlanner(
            spec,
            models,
            planners,
            cell.grid(),
            {n: cell.robot(n).priority for n in self.robots},
            {n: cell.robot(n).home_q() for n in self.robots},
            lambda s: cell.station(s).pose(),
            PlannerConfig(cycle_s=self.cycle_s, coordinator=coord),
        )

    @staticmethod
    def _core_step(
        cp: CellPlanner,
        events: list[tuple[_Event, NDArray[np.float64] | None]],
        observe: list[tuple[str, NDArray[np.float64], bool]],
        t: float,
        do_cycle: bool,
        want_status: bool,
    ) -> tuple[list[Any], dict[str, Any] | None, dict[str, str], bool, float]:
        """On the core thread: feed events, run a cycle, snapshot the status."""
        from multiflex_core.clock import PerfClock

        clk = PerfClock()
        a = clk.now()
        for ev, q in events:
            if ev.kind is m.EventKind.SUBTASK_DONE:
                if q is not None:
                    cp.observe(ev.robot, q, False)
                outcome = ev.detail[8:] if ev.detail.startswith("outcome=") else None
                cp.on_done(ev.robot, ev.seq, t, outcome or None)
            else:
                reason = ev.detail or ev.kind.value
                cp.on_fault(ev.robot, f"{ev.kind.value}: {reason}", t)
        cmds: list[Any] = []
        if do_cycle:
            for robot, q, moving in observe:
                cp.observe(robot, q, moving)
            cmds = cp.cycle(t)
        status = cp.status() if want_status else None
        if status is not None:  # the coordination counts `multiflex status` shows
            cs = cp.coordinator.stats
            status["counts"] = {
                "waits": int(cs.get("waits", 0)),
                "deadlocks_detected": int(cs.get("deadlocks", 0)),
                "escalations": int(cs.get("escalations", 0)),
                **{f"standoffs_{k}": int(v) for k, v in cp.standoffs.items()},
            }
        robot_of: dict[str, str] = {}
        if want_status:
            tp = cp.task_planner
            for tid in status["tasks"] if status else ():
                r = tp.robot_of(tid)
                if r is not None:
                    robot_of[tid] = r
        complete = bool(cp.complete and cp.t_complete is not None)
        return cmds, status, robot_of, complete, (clk.now() - a) * 1000.0

    async def _loop(self, run: _Run) -> None:
        """The planning loop of one job."""
        assert self._stop is not None
        job = run.job
        next_cycle = self.clock.now()
        next_status = next_cycle
        trigger = True
        outcome_reason = ""
        deadlock = False
        prev_tasks: dict[str, str] = {}
        max_iter = int(self.cfg.max_job_s / min(self.cycle_s, 0.001)) + 1000  # a hard bound
        for _ in range(max_iter):
            now = self.clock.now()
            if not trigger and run.events.empty():
                run.wake.clear()
                await self._wait_or_stop(run.wake, max(0.0, next_cycle - now))
            if self._stop.is_set():
                outcome_reason = (
                    "planner stopped while the job was running; " + RESTART_REASON.split("; ", 1)[1]
                )
                break
            self._check_stalls(run)
            events: list[tuple[_Event, NDArray[np.float64] | None]] = []
            while not run.events.empty():
                ev = run.events.get_nowait()
                st = self._states.get(ev.robot)
                q_ev = None if st is None else st.q.copy()
                act = run.active.get(ev.robot)
                if act is not None and (
                    ev.kind is not m.EventKind.SUBTASK_DONE or act.wire == ev.wire
                ):
                    del run.active[ev.robot]
                    run.stall_since.pop(ev.robot, None)
                if ev.kind is m.EventKind.SUBTASK_DONE:
                    wire = ev.wire
                    after = run.holding_after[ev.robot].pop(wire, None)
                    if after is not None:
                        run.holding[ev.robot] = after
                    ends = run.sent_end.setdefault(ev.robot, {})
                    end = ends.pop(wire, None)
                    for old in [k for k in ends if k < wire]:
                        del ends[old]
                    if end is not None:
                        # done = at the plan's end (within the local planner's goal
                        # tolerance); a decimated state may still show the robot mid-way
                        q_ev = end.copy()
                        run.hold_q[ev.robot] = end
                else:
                    self.counters["faults"] += 1
                    run.hold_q.pop(ev.robot, None)
                events.append((ev, q_ev))
            now = self.clock.now()
            t = now - run.t0
            do_cycle = bool(events) or trigger or now >= next_cycle
            want_status = now >= next_status
            observe = []
            if do_cycle:
                for r in run.robots:
                    st = self._states.get(r)
                    held = run.hold_q.get(r)
                    if held is not None:
                        observe.append((r, held.copy(), False))
                    elif st is not None:
                        moving = bool(np.max(np.abs(st.dq)) > self.cfg.moving_dq)
                        observe.append((r, st.q.copy(), moving))
            cmds, status, robot_of, complete, ms = await self._core(
                self._core_step, run.cp, events, observe, t, do_cycle, want_status
            )
            if do_cycle:
                self._cycle_ms.append(ms)
                self.counters["cycles"] += 1
                if not events and not trigger:
                    next_cycle += self.cycle_s
                    if next_cycle < now:
                        next_cycle = now + self.cycle_s
                trigger = False
            for c in cmds:
                self._send_plan(run, c)
            if status is not None:
                next_status = now + self.cfg.status_period_s
                self._update_job_status(run, status, robot_of, prev_tasks, t)
                prev_tasks = {k: v for k, v in status["tasks"].items()}
                self._publish_status(job)
            if complete:
                break
            if t > self.cfg.max_job_s:
                deadlock = True
                outcome_reason = (
                    f"not complete after {self.cfg.max_job_s:g} s (deadlock or stalled robot)"
                )
                break
        else:
            deadlock = True
            outcome_reason = "planning loop bound reached"
        await self._finish_run(run, outcome_reason, deadlock, prev_tasks)

    def _check_stalls(self, run: _Run) -> None:
        """Events the local planner's state contradicts (a lost event, a dropped plan).

        For a robot with an active plan (sent, no ``subtask_done`` / fault yet), when its
        latest state — received at least ``stall_s`` after the plan was sent — shows
        continuously for ``stall_s``:

        * ``idle`` with that ``plan_seq`` and progress 1: the plan finished and its
          ``subtask_done`` was lost (a congested link drops messages) → the completion is
          taken from the state;
        * ``idle`` with progress < 1, or an older ``plan_seq``: the local planner dropped
          the plan (its controller reconnected and it resynced, or it restarted) → the
          plan is re-sent under a new seq from the waypoint nearest to the robot (at most
          ``max_resends`` times), then the sub-task fails;
        * ``fault`` / ``disconnected`` without a fault event → the sub-task fails.
        """
        now = self.clock.now()
        stall = self.cfg.stall_s
        for r, act in list(run.active.items()):
            st = self._states.get(r)
            if st is None or st.t_recv < act.t_sent + stall:
                run.stall_since.pop(r, None)
                continue
            verdict = ""
            if st.status in (m.RobotStatus.FAULT, m.RobotStatus.DISCONNECTED):
                verdict = f"robot {st.status.value} (no fault event received)"
            elif st.status is m.RobotStatus.IDLE and st.plan_seq == act.wire:
                verdict = "done" if st.progress >= 0.999 else "dropped"
            elif st.status is m.RobotStatus.IDLE and st.plan_seq < act.wire:
                verdict = "dropped"
            if not verdict:
                run.stall_since.pop(r, None)
                continue
            since = run.stall_since.setdefault(r, now)
            if now - since < stall:
                continue
            run.stall_since.pop(r, None)
            seq = run.wire_map[r].get(act.wire, 0)
            if verdict == "done":
                log.warning(
                    "robot %s: plan %d finished but its subtask_done was lost: taken from the state",
                    r,
                    act.wire,
                )
                del run.active[r]
                run.events.put_nowait(_Event(r, m.EventKind.SUBTASK_DONE, seq, act.wire, "", now))
                continue
            if verdict == "dropped":
                verdict = (
                    f"plan {act.wire} dropped by the local planner (it reports plan "
                    f"{st.plan_seq}, idle at progress {st.progress:.2f})"
                )
                if act.resends < self.cfg.max_resends and self._resend(run, r, act, st.q):
                    log.warning("robot %s: %s: re-sent as plan %d", r, verdict, run.active[r].wire)
                    continue
            log.warning("robot %s: %s", r, verdict)
            del run.active[r]
            run.events.put_nowait(_Event(r, m.EventKind.FAULT, seq, act.wire, verdict, now))

    def _resend(self, run: _Run, r: str, act: _Active, q: NDArray[np.float64]) -> bool:
        """Send the active plan again under a new seq, from the waypoint nearest to ``q``."""
        path = np.asarray(act.msg.path)
        k = int(np.argmin(np.max(np.abs(path - q[None, :]), axis=1)))
        wire = self._wire_seq[r] + 1
        try:
            msg = dataclasses.replace(act.msg, seq=wire, path=np.ascontiguousarray(path[k:]))
            self._plan_pub[r].put(msg.encode())
        except Exception as exc:
            log.error("robot %s: plan %d could not be re-sent: %s", r, act.wire, exc)
            return False
        self._wire_seq[r] = wire
        run.wire_map[r][wire] = run.wire_map[r].get(act.wire, 0)
        after = run.holding_after[r].pop(act.wire, None)
        if after is not None:
            run.holding_after[r][wire] = after
        ends = run.sent_end.setdefault(r, {})
        end = ends.pop(act.wire, None)
        if end is not None:
            ends[wire] = end
        run.active[r] = _Active(wire, self.clock.now(), msg, act.resends + 1)
        run.plans_sent += 1
        self.counters["plans_sent"] += 1
        self.counters["plans_resent"] += 1
        return True

    def _send_plan(self, run: _Run, c: Any) -> None:
        r = c.robot
        wire = self._wire_seq[r] + 1
        self._wire_seq[r] = wire
        run.wire_map[r][wire] = int(c.seq)
        if c.holding is not None:
            run.holding_after[r][wire] = bool(c.holding)
        from multiflex_core.tasks import SubtaskType as CoreType

        try:
            msg = m.PlanMsg(
                robot=r,
                seq=wire,
                job_id=run.job.job_id,
                task_id=str(c.task_id)[: m.MAX_ID_LEN],
                subtask_index=max(-1, int(c.subtask_index)),
                subtask=m.SubtaskType(CoreType(int(c.kind)).label),
                path=np.ascontiguousarray(c.path, dtype=np.float64).reshape(-1, 6),
                speed_scale=min(1.0, max(1e-6, float(c.speed_scale))),
                duration_s=max(0.0, float(c.duration_s)),
                holding=run.holding[r],
                reactive=bool(c.reactive),
                **{k: bool(getattr(c, k)) for k in ("waiting", "park") if k in _PLAN_FIELDS},
            )
            self._plan_pub[r].put(msg.encode())
        except Exception as exc:
            log.error("robot %s: plan %d not sent: %s", r, wire, exc)
            run.events.put_nowait(
                _Event(
                    r,
                    m.EventKind.FAULT,
                    int(c.seq),
                    wire,
                    f"plan not sendable: {exc}",
                    self.clock.now(),
                )
            )
            run.wake.set()
            return
        run.plans_sent += 1
        self.counters["plans_sent"] += 1
        run.sent_end.setdefault(r, {})[wire] = np.array(msg.path[-1])
        if not c.waiting:
            run.hold_q.pop(r, None)  # it moves again: measured states from now on
            run.active[r] = _Active(wire, self.clock.now(), msg)
            run.stall_since.pop(r, None)
        if r not in run.first_seq:
            run.first_seq[r] = wire
        if run.t_plan_first is None:
            run.t_plan_first = self.clock.now()

    def _update_job_status(
        self,
        run: _Run,
        status: Mapping[str, Any],
        robot_of: Mapping[str, str],
        prev: Mapping[str, str],
        t: float,
    ) -> None:
        job = run.job
        robots = status.get("robots", {})
        run.robot_status = {r: dict(v) for r, v in robots.items()}
        run.counts = dict(status.get("counts", {}))
        waiting_tasks = {v.get("task") for v in robots.values() if v.get("waiting")}
        tasks: dict[str, m.TaskState] = {}
        ended = 0
        for tid, name in status["tasks"].items():
            ws = _TASK_STATE.get(name, m.TaskState.PENDING)
            if ws is m.TaskState.RUNNING and tid in waiting_tasks:
                ws = m.TaskState.WAITING
            tasks[tid] = ws
            if name in ("DONE", "SKIPPED", "FAILED"):
                ended += 1
            if prev.get(tid) != name and not (name == "PENDING" and tid not in prev):
                self._journal(
                    "record_task", job.job_id, tid, name, float(t), robot_of.get(tid, ""), ""
                )
        run.task_robot = dict(robot_of)
        job.tasks = tasks
        job.progress = ended / max(1, len(tasks))

    async def _finish_run(
        self, run: _Run, reason: str, deadlock: bool, prev_tasks: dict[str, str]
    ) -> None:
        job = run.job
        t_end = self.clock.now() - run.t0
        # last status snapshot + summary from the core thread
        _, status, robot_of, _, _ = await self._core(
            self._core_step, run.cp, [], [], t_end, False, True
        )
        if status is not None:
            self._update_job_status(run, status, robot_of, prev_tasks, t_end)
        summary = await self._core(run.cp.summary, t_end)
        failures = list(run.cp.failures)
        # a fresh monitor sample after the end (bounded wait)
        t_done = self.clock.now()
        for _ in range(int(self.cfg.monitor_settle_s / 0.02) + 1):
            if self._monitor_t_recv > t_done or self._monitor_last is None:
                break
            await asyncio.sleep(0.02)
        incomplete = not run.cp.complete
        summary.update(self._summary_extra(run, incomplete or deadlock))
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
        if ok:
            await self._end_job(job, summary, m.JobState.SUCCEEDED, "")
        else:
            if not reason:
                failed = summary.get("failed") or []
                reason = "; ".join(
                    f"task '{f['task']}' failed: {f['reason']}" for f in failed[:5]
                ) or ("the job did not complete")
            await self._end_job(job, summary, m.JobState.FAILED, reason)

    def _summary_extra(self, run: _Run, incomplete: bool) -> dict[str, Any]:
        mon = run.mon
        lp = self.lp_cfg
        viol = None
        if mon.violations_last is not None:
            viol = max(0, mon.violations_last - mon.violations_base)
        qp: int | None = None
        if self._qp_counters:
            qp = sum(max(0, v - run.qp_base.get(k, 0)) for k, v in self._qp_counters.items())
        sub = run.job.submitted_at
        lat = (
            None
            if run.t_setpoint_first is None
            else round((run.t_setpoint_first - sub) * 1000.0, 3)
        )
        plat = None if run.t_plan_first is None else round((run.t_plan_first - sub) * 1000.0, 3)
        return {
            "job_id": run.job.job_id,
            "job_name": run.job.name,
            "mode": "multiflex",
            "robots": list(run.robots),
            "period_ms": round(lp.period_s * 1000.0, 3),
            "planner_cycle_ms": round(self.cycle_s * 1000.0, 3),
            "min_separation_m": _finite_or_none(mon.min_separation),
            "min_clearance_m": _finite_or_none(mon.min_clearance),
            "required_clearance_m": round(lp.d_eq - lp.mu, 4),
            "clearance_violations": viol,
            "separation_pair": mon.separation_pair,
            "clearance_pair": mon.clearance_pair,
            "monitor_messages": mon.messages,
            "deadlock": bool(incomplete),
            "incomplete": bool(incomplete),
            "qp_failures": qp,
            "setpoint_latency_ms": lat,
            "plan_latency_ms": plat,
            "queue_wait_s": round(run.t0 - sub, 4),
            "plans_sent": run.plans_sent,
        }

    async def _end_job(
        self, job: _Job, summary: dict[str, Any] | None, state: m.JobState, reason: str
    ) -> None:
        """Journal the end (summary included), publish the final status."""
        job.state = state
        job.reason = reason
        job.progress = 1.0
        job.summary = (
            _clean(summary)
            if summary is not None
            else {"job_id": job.job_id, "failed": [{"task": "", "reason": reason}]}
        )
        blob = msgpack.packb(job.summary, use_bin_type=True)
        await self._drain_journal()
        try:
            if state is m.JobState.SUCCEEDED:
                await self.journal.complete(job.job_id, self.clock.now(), blob)
            else:
                await self.journal.fail(job.job_id, self.clock.now(), reason, blob)
        except JournalError as exc:
            log.warning("journal: %s", exc)
        self.counters["jobs_succeeded" if state is m.JobState.SUCCEEDED else "jobs_failed"] += 1
        self._finished_order.append(job.job_id)
        self._remember(job)
        self._publish_status(job)
        log.info("job %s %s%s", job.job_id, state.value, f": {reason}" if reason else "")


def _wire_task_state(name: str) -> m.TaskState:
    ws = _TASK_STATE.get(name)
    if ws is not None:
        return ws
    try:
        return m.TaskState(name)
    except ValueError:
        return m.TaskState.PENDING


def _clean(v: Any) -> Any:
    """JSON/msgpack-safe copy: NaN/inf → None, numpy → Python, tuples → lists."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    return v
