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
*Lost events*). ``t`` = seconds since the job started (the service's clock).

The job's bookkeeping between the core planner and the wire is the clock-free
:class:`multiflex_core.protocol.job_run.JobRun` (tested in virtual time), which this service
drives: wire sequence numbers (each robot's plans are numbered above the highest number
used so far or reported by the robot's ``plan_seq``, so a local planner never ignores a
new job's plan; events about plans of an earlier job are stale), the held-part state
during each plan, the plan's last waypoint as the robot's configuration after its
``subtask_done``, *lost events* (a plan the state shows finished is completed even if
its ``subtask_done`` was lost; a plan the local planner dropped is re-sent from the
waypoint nearest to the robot; a robot that stays faulted / disconnected without a fault
event fails its sub-task after ``stall_s`` — a job never hangs on a lost event), and the
summary's figures. A ``subtask_done`` event may carry the action's outcome as
``detail = "outcome=<name>"`` (else the job's ``simulated_outcome`` / first declared
outcome is used).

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
from multiflex_core.protocol.job_run import (
    JobRun,
    JobRunConfig,
    RobotLatest,
    RunEvent,
    WireSeqs,
    wire_task_state,
)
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
            :meth:`multiflex_core.protocol.job_run.JobRun.check_stalls`) [s].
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

_LOG_LEVEL = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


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


def _percentile(values: deque[float] | list[float], p: float) -> float:
    if not values:
        return 0.0
    return float(np.percentile(np.fromiter(values, dtype=float), p))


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
    """The job being executed: the shell's side (the job record, the core planner that
    only the planner-core thread touches, the wake-up event) and the clock-free
    bookkeeping (:class:`~multiflex_core.protocol.job_run.JobRun`)."""

    job: _Job
    cp: CellPlanner
    state: JobRun
    wake: asyncio.Event = field(default_factory=asyncio.Event)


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
        self._states: dict[str, RobotLatest] = {}
        self._monitor_last: m.MonitorMsg | None = None
        self._monitor_t_recv = -math.inf
        self._qp_counters: dict[str, int] = {}
        self._wire = WireSeqs(self.robots)  # plan seqs on the wire, across jobs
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
        from multiflex_core.job_file import parse_job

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
                job.tasks = {k: wire_task_state(v) for k, v in rec_states.items()}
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
                job.tasks = {k: wire_task_state(v) for k, v in states.items()}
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
            from multiflex_core.job_file import parse_job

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
            if msg.robot not in self._wire:
                continue
            now = self.clock.now()
            self._states[msg.robot] = RobotLatest(
                np.array(msg.q), np.array(msg.dq), msg.plan_seq, msg.status, now, msg.progress
            )
            run = self._run
            if run is not None:
                run.state.on_state(msg.robot, msg.plan_seq, now)

    async def _consume_events(self, sub: Any) -> None:
        async for item in sub:
            try:
                ev = m.RobotEvent.decode(item.payload)
            except ProtocolError as exc:
                self._bad(item, exc)
                continue
            self.counters["events"] += 1
            run = self._run
            if run is None:
                continue
            if run.state.on_event(ev, self.clock.now()):
                run.wake.set()
            self._log_notes(run)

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
                run.state.on_monitor(msg)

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
            counters.update(run.state.telemetry_counters())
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
            self._wire.raise_to(r, self._states[r].plan_seq)
        now = self.clock.now()
        mon = self._monitor_last
        lp = self.lp_cfg
        state = JobRun(
            job.job_id,
            job.name,
            self.robots,
            now,
            job.submitted_at,
            self._wire,
            self._publish_plan,
            JobRunConfig(
                stall_s=self.cfg.stall_s,
                max_resends=self.cfg.max_resends,
                moving_dq=self.cfg.moving_dq,
                period_s=lp.period_s,
                cycle_s=self.cycle_s,
                required_clearance_m=lp.d_eq - lp.mu,
            ),
            nq={r: int(cp.models[r].nq) for r in self.robots},  # each model's joint count
            counters=self.counters,
            violations_base=mon.violations if mon is not None else 0,
            qp_base=self._qp_counters,
        )
        run = _Run(job=job, cp=cp, state=state)
        self._run = run
        job.state = m.JobState.RUNNING
        # a journal row without a task id marks the job started (a restart then knows the
        # robots may have moved / hold parts even if no task had finished)
        self._journal("record_task", job.job_id, "", "job_started", 0.0, "", "")
        log.info("job %s started", job.job_id)
        await self._loop(run)

    def _make_cell_planner(self, spec: JobSpec) -> CellPlanner:
        """Build the CellPlanner as :class:`multiflex_core.sim.Simulation` does
        (:meth:`~multiflex_core.planner.CellPlanner.for_cell`), grippers empty."""
        from multiflex_core.planner import CellPlanner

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
        return CellPlanner.for_cell(
            cell, spec, planners, models=models, cycle_s=self.cycle_s, d_eq=self.lp_cfg.d_eq
        )

    @staticmethod
    def _core_step(
        cp: CellPlanner,
        events: list[tuple[RunEvent, NDArray[np.float64] | None]],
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
        max_iter = int(self.cfg.max_job_s / min(self.cycle_s, 0.001)) + 1000  # a hard bound
        for _ in range(max_iter):
            now = self.clock.now()
            if not trigger and not run.state.has_events:
                run.wake.clear()
                await self._wait_or_stop(run.wake, max(0.0, next_cycle - now))
            if self._stop.is_set():
                outcome_reason = (
                    "planner stopped while the job was running; " + RESTART_REASON.split("; ", 1)[1]
                )
                break
            jr = run.state
            jr.check_stalls(self._states, self.clock.now())
            events = jr.take_events(self._states)
            self._log_notes(run)
            now = self.clock.now()
            t = jr.t(now)
            do_cycle = bool(events) or trigger or now >= next_cycle
            want_status = now >= next_status
            observe = jr.observations(self._states) if do_cycle else []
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
                if not jr.send(c, self.clock.now()):
                    run.wake.set()  # its sub-task fails (a fault is queued)
            self._log_notes(run)
            if status is not None:
                next_status = now + self.cfg.status_period_s
                self._update_job_status(run, status, robot_of, t)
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
        await self._finish_run(run, outcome_reason, deadlock)

    def _publish_plan(self, robot: str, msg: m.PlanMsg) -> None:
        """:class:`JobRun`'s way to the wire (raises when the plan cannot be sent)."""
        self._plan_pub[robot].put(msg.encode())

    def _log_notes(self, run: _Run) -> None:
        for note in run.state.drain_notes():
            log.log(_LOG_LEVEL.get(note.level, logging.WARNING), "%s", note.text)

    def _update_job_status(
        self, run: _Run, status: Mapping[str, Any], robot_of: Mapping[str, str], t: float
    ) -> None:
        job = run.job
        up = run.state.apply_status(status, robot_of, t)
        for tid, name, t_tr, robot in up.transitions:
            self._journal("record_task", job.job_id, tid, name, t_tr, robot, "")
        job.tasks = up.tasks
        job.progress = up.progress

    async def _finish_run(self, run: _Run, reason: str, deadlock: bool) -> None:
        job = run.job
        t_end = run.state.t(self.clock.now())
        # last status snapshot + summary from the core thread
        _, status, robot_of, _, _ = await self._core(
            self._core_step, run.cp, [], [], t_end, False, True
        )
        if status is not None:
            self._update_job_status(run, status, robot_of, t_end)
        summary = await self._core(run.cp.summary, t_end)
        failures = list(run.cp.failures)
        # a fresh monitor sample after the end (bounded wait)
        t_done = self.clock.now()
        for _ in range(int(self.cfg.monitor_settle_s / 0.02) + 1):
            if self._monitor_t_recv > t_done or self._monitor_last is None:
                break
            await asyncio.sleep(0.02)
        summary, ok, reason = run.state.finish(
            summary,
            failures,
            complete=run.cp.complete,
            deadlock=deadlock,
            reason=reason,
            qp_counters=self._qp_counters,
        )
        state = m.JobState.SUCCEEDED if ok else m.JobState.FAILED
        await self._end_job(job, summary, state, "" if ok else reason)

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
