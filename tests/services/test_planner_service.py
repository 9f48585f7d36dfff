"""The planner service in-process, over a real Zenoh session on a free loopback port.

A fake local planner (on the test's hub session) acknowledges every plan after a short
delay and publishes the robots' states; the Global Planners are straight-line fakes so
no roadmap is built. Checked: valid jobs are accepted and run to a summary, malformed /
cyclic / NaN / unknown-station jobs get error replies naming the problem and the
service keeps serving, a query answers while the roadmaps are still loading, and the
journal resumes a never-started job and fails a job that was running at the restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import tomllib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from multiflex_core.cell import load_cell
from multiflex_core.clock import MonotonicClock
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m
from multiflex_core.roadmap import PlanStatus
from services.common import bridge as br
from services.journal import AsyncJobJournal, JobJournal
from services.planner.service import PlannerService, PlannerServiceConfig

REPO = Path(__file__).resolve().parents[2]
CELL_FILE = REPO / "deploy" / "cells" / "deburr.toml"
CELL = load_cell(CELL_FILE)
CN = CELL.name

pytestmark = pytest.mark.timeout(120)

SMALL = {
    "job": {"name": "small"},
    "tasks": [
        {
            "id": "fetch",
            "robots": ["r1"],
            "subtasks": [
                {"type": "RM", "goal": {"station": "feeder", "offset_z": 0.08}},
                {"type": "NMA", "action": "grasp", "duration_s": 0.1},
            ],
        },
        {
            "id": "drop",
            "depends_on": ["fetch"],
            "same_robot_as": "fetch",
            "subtasks": [
                {"type": "RM", "goal": {"station": "discard", "offset_z": 0.08}},
                {"type": "NMA", "action": "release", "duration_s": 0.1},
            ],
        },
        {"id": "pause", "robots": ["r2"], "subtasks": [{"type": "Idle", "duration_s": 0.1}]},
    ],
}


# ---------------------------------------------------------------------------- fakes


@dataclass
class _Plan:
    status: PlanStatus
    path: np.ndarray


class LinePlanner:
    """A Global Planner stand-in: the straight joint-space line, always OK."""

    def __init__(self, robot: Any) -> None:
        self.robot = robot

    def plan(self, q0: np.ndarray, q1: np.ndarray, occupied: Any) -> _Plan:
        return _Plan(PlanStatus.OK, np.vstack([q0, q1]))


def line_factory(cell: Any, progress: Any) -> dict[str, Any]:
    return {n: LinePlanner(cell.build_robot(n)) for n in cell.robot_names}


@dataclass
class FakeLocalPlanner:
    """Acknowledges plans after ``delay_s``; publishes states at 50 Hz.

    Like the real one: a ``waiting`` hold never reports done; the state says
    ``executing`` while a plan runs and ``idle`` with progress 1 after it. Fault
    injection: ``drop_plans`` RM plans are dropped right after acceptance (as after a
    controller reconnect: idle, progress 0, no event), ``lose_done`` NMA completions
    happen without their ``subtask_done`` event.
    """

    bridge: br.Bridge
    delay_s: float = 0.01
    q: dict[str, np.ndarray] = field(default_factory=dict)
    seq: dict[str, int] = field(default_factory=dict)
    plans: list[m.PlanMsg] = field(default_factory=list)
    ack: bool = True
    errors: list[str] = field(default_factory=list)
    drop_plans: int = 0
    lose_done: int = 0
    status: dict[str, m.RobotStatus] = field(default_factory=dict)
    progress: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for r in CELL.robot_names:
            self.q[r] = CELL.robot(r).home_q().copy()
            self.seq[r] = 0
            self.status[r] = m.RobotStatus.IDLE
            self.progress[r] = 0.0

    async def run(self) -> None:
        sub = self.bridge.subscribe(keys.robot_plan_all(CN))
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._states())
            async for item in sub:
                try:
                    plan = m.PlanMsg.decode(item.payload)
                except Exception as exc:
                    self.errors.append(repr(exc))
                    continue
                self.plans.append(plan)
                r = plan.robot
                if plan.seq <= self.seq[r]:
                    continue
                self.seq[r] = plan.seq
                self.status[r] = m.RobotStatus.EXECUTING
                self.progress[r] = 0.0
                self._event(r, m.EventKind.PLAN_ACCEPTED, plan.seq)
                if plan.subtask is m.SubtaskType.RM and self.drop_plans > 0:
                    self.drop_plans -= 1
                    self.status[r] = m.RobotStatus.IDLE  # resynced: the plan is gone
                    continue
                if self.ack and not plan.waiting:
                    tg.create_task(self._finish(plan))

    async def _finish(self, plan: m.PlanMsg) -> None:
        try:
            await asyncio.sleep(self.delay_s)
            r = plan.robot
            if self.seq[r] != plan.seq:
                return  # replaced
            self.q[r] = np.array(plan.path[-1])
            self.status[r] = m.RobotStatus.IDLE
            self.progress[r] = 1.0
            if plan.subtask is m.SubtaskType.NMA and self.lose_done > 0:
                self.lose_done -= 1
                return
            self._event(r, m.EventKind.SUBTASK_DONE, plan.seq)
        except Exception as exc:  # keep acknowledging the others; the test reports it
            self.errors.append(repr(exc))

    def _event(self, robot: str, kind: m.EventKind, seq: int) -> None:
        self.bridge.put(keys.robot_event(CN, robot), m.RobotEvent(robot, kind, seq).encode())

    async def _states(self) -> None:
        while True:
            try:
                for r in CELL.robot_names:
                    msg = m.RobotStateMsg(
                        r, 0.0, self.q[r], np.zeros(6), plan_seq=self.seq[r],
                        progress=self.progress[r], status=self.status[r],
                    )  # fmt: skip
                    self.bridge.put(keys.robot_state(CN, r), msg.encode())
                self.bridge.put(
                    keys.monitor(CN), m.MonitorMsg(0.0, 0.31, 0.12, violations=0).encode()
                )
            except Exception as exc:
                self.errors.append(repr(exc))
            await asyncio.sleep(0.02)


# ---------------------------------------------------------------------------- harness


@dataclass
class Stack:
    hub: br.Bridge
    port: int
    lp: FakeLocalPlanner
    journal_path: Path
    svc: PlannerService | None = None

    async def submit_raw(self, payload: bytes, timeout_s: float = 30.0) -> br.ReplyData:
        replies = await self.hub.get(keys.job_submit(CN), payload, timeout_s=timeout_s)
        assert len(replies) == 1, replies
        return replies[0]

    async def submit(self, spec: dict[str, Any]) -> str:
        rep = await self.submit_raw(m.JobSubmit(spec, "test").encode())
        assert rep.ok, m.decode(rep.payload)
        return m.JobAccepted.decode(rep.payload).job_id

    async def status(self, job_id: str) -> m.JobStatus:
        replies = await self.hub.get(keys.job_status(CN, job_id), timeout_s=5.0)
        ok = [r for r in replies if r.ok]
        assert ok, replies
        return m.JobStatus.decode(ok[0].payload)

    async def wait_final(self, job_id: str, timeout_s: float = 60.0) -> m.JobStatus:
        for _ in range(int(timeout_s / 0.2)):
            st = await self.status(job_id)
            if st.state.finished:
                return st
            await asyncio.sleep(0.2)
        raise AssertionError(f"job {job_id} not finished in {timeout_s} s: {st}\n{self.diagnose()}")

    def diagnose(self) -> str:
        lines = [
            f"plan {p.robot} {p.seq} {p.subtask} {p.task_id}[{p.subtask_index}]"
            for p in self.lp.plans[-10:]
        ]
        lines.append(f"fake local planner seq {self.lp.seq}, errors {self.lp.errors[-5:]}")
        run = self.svc._run if self.svc is not None else None
        if run is not None:
            lines.append(
                f"robots {run.state.robot_status} active {run.state.active} "
                f"events queued {len(run.state.events)}"
            )
            lines += run.cp.log[-20:]
        if self.svc is not None:
            lines.append(f"counters {self.svc.counters}")
        return "\n".join(lines)


def rejected(rep: br.ReplyData) -> m.JobRejected:
    assert not rep.ok, "expected an error reply"
    return m.JobRejected.decode(rep.payload)


@contextlib.asynccontextmanager
async def running_service(
    journal_path: Path,
    hub: br.Bridge,
    port: int,
    factory: Callable[[Any, Any], dict[str, Any]] = line_factory,
    **cfg: Any,
) -> AsyncIterator[PlannerService]:
    conf = PlannerServiceConfig(
        cycle_s=0.02, status_period_s=0.1, state_timeout_s=5.0, monitor_settle_s=0.1, **cfg
    )
    stop = asyncio.Event()
    journal = await AsyncJobJournal.open(journal_path, synchronous="NORMAL")
    async with br.Bridge.open(None, br.peer_overrides(port)) as bridge:
        svc = PlannerService(CELL, bridge, journal, MonotonicClock(), conf, planner_factory=factory)
        task = asyncio.create_task(svc.run(stop))
        try:
            alive = await _wait_alive(hub, "planner")
            assert alive, "planner token never appeared"
            for st in _STACKS:
                st.svc = svc
            yield svc
        finally:
            stop.set()
            await asyncio.wait_for(task, 20.0)
    await journal.close()


async def _wait_alive(hub: br.Bridge, name: str, timeout_s: float = 10.0) -> bool:
    for _ in range(int(timeout_s / 0.1)):
        if keys.alive(CN, name) in await hub.alive_tokens(keys.alive_all(CN), timeout_s=1.0):
            return True
        await asyncio.sleep(0.1)
    return False


_STACKS: list[Stack] = []  # the current test's (for diagnostics)


@pytest.fixture
async def stack(tmp_path: Path) -> AsyncIterator[Stack]:
    session, port = br.open_hub()
    hub = br.Bridge(session)
    lp = FakeLocalPlanner(hub)
    lp_task = asyncio.create_task(lp.run())
    st = Stack(hub, port, lp, tmp_path / "journal.sqlite")
    _STACKS[:] = [st]
    try:
        yield st
    finally:
        _STACKS.clear()
        lp_task.cancel()
        with contextlib.suppress(BaseException):
            await lp_task
        await hub.close()


# ---------------------------------------------------------------------------- tests


async def test_bad_jobs_are_rejected_then_a_valid_job_runs_to_a_summary(stack: Stack) -> None:
    async with running_service(stack.journal_path, stack.hub, stack.port) as svc:
        # not MessagePack at all
        r = rejected(await stack.submit_raw(b"\xc1\xc1 definitely not msgpack"))
        assert "MessagePack" in r.error
        # MessagePack, but not a JobSubmit
        r = rejected(await stack.submit_raw(msgpack.packb({"_type": "JobSubmit", "_v": 1})))
        assert "spec" in r.error
        # a dependency cycle
        cyc = {
            "tasks": [
                {"id": "a", "depends_on": ["b"], "subtasks": [{"type": "Idle", "duration_s": 1}]},
                {"id": "b", "depends_on": ["a"], "subtasks": [{"type": "Idle", "duration_s": 1}]},
            ]
        }
        r = rejected(await stack.submit_raw(m.JobSubmit(cyc).encode()))
        assert "cycle" in r.error and "a -> b -> a" in r.error or "b -> a -> b" in r.error
        assert r.field == "depends_on"
        # NaN cannot even be built as a JobSubmit: send the raw map
        nan = {"tasks": [{"id": "t", "subtasks": [{"type": "Idle", "duration_s": math.nan}]}]}
        raw = msgpack.packb({"_type": "JobSubmit", "_v": 1, "spec": nan})
        r = rejected(await stack.submit_raw(raw))
        assert "not finite" in r.error and "duration_s" in r.error
        # an unknown station: task and field named
        bad = {"tasks": [{"id": "go", "subtasks": [{"type": "RM", "goal": {"station": "wheeel"}}]}]}
        r = rejected(await stack.submit_raw(m.JobSubmit(bad).encode()))
        assert r.task == "go" and "wheeel" in r.error
        assert svc.counters["jobs_rejected"] == 5

        # the service still serves: the two-gear deburring job runs to completion
        with open(REPO / "deploy" / "jobs" / "deburr_2.toml", "rb") as f:
            spec = tomllib.load(f)
        statuses: list[m.JobStatus] = []
        sub = stack.hub.subscribe(keys.job_status_all(CN))

        async def collect() -> None:
            async for item in sub:
                statuses.append(m.JobStatus.decode(item.payload))

        collector = asyncio.create_task(collect())
        job_id = await stack.submit(spec)
        final = await stack.wait_final(job_id, timeout_s=60.0)
        collector.cancel()
        assert final.state is m.JobState.SUCCEEDED, final.reason
        s = final.summary
        assert s is not None
        for k in (
            "completed_tasks",
            "total_tasks",
            "skipped_tasks",
            "cycle_time_s",
            "min_separation_m",
            "min_clearance_m",
            "clearance_violations",
            "deadlock",
            "deadlocks_resolved",
            "waits",
            "qp_failures",
            "per_robot",
            "timeline",
            "setpoint_latency_ms",
        ):
            assert k in s, k
        assert s["completed_tasks"] == 10 and s["skipped_tasks"] == 2 and s["total_tasks"] == 12
        assert s["deadlock"] is False
        arrival_2 = spec["chain"][0]["parts"][1]["arrival_s"]
        assert s["cycle_time_s"] >= arrival_2  # gear 2 arrives then
        assert s["min_separation_m"] == pytest.approx(0.31)
        assert s["clearance_violations"] == 0
        assert 0.0 < s["setpoint_latency_ms"] < 30_000.0  # a figure, not a timing test
        assert {e["type"] for e in s["timeline"]} >= {"RM", "NRM", "NMA"}
        assert final.progress == 1.0 and final.tasks["discard_1"] is m.TaskState.SKIPPED
        # progress was published while it ran, and the running states were seen
        mine = [st for st in statuses if st.job_id == job_id]
        assert any(st.state is m.JobState.RUNNING for st in mine)
        assert any(m.TaskState.RUNNING in st.tasks.values() for st in mine)
        assert mine[-1].state is m.JobState.SUCCEEDED
        # plan sequence numbers strictly increase per robot
        for r in CELL.robot_names:
            seqs = [p.seq for p in stack.lp.plans if p.robot == r]
            assert seqs == sorted(set(seqs))
        # a second job after it: sequence numbers continue above the first job's
        last = {
            r: max([p.seq for p in stack.lp.plans if p.robot == r], default=0)
            for r in CELL.robot_names
        }
        n_before = len(stack.lp.plans)
        job2 = await stack.submit(SMALL)
        final2 = await stack.wait_final(job2)
        assert final2.state is m.JobState.SUCCEEDED, final2.reason
        for p in stack.lp.plans[n_before:]:
            assert p.seq > last[p.robot]
        # grasp -> the next plan of r1 carries holding = True; after release it is False
        r1 = [p for p in stack.lp.plans[n_before:] if p.robot == "r1"]
        kinds = [(p.subtask, p.holding) for p in r1]
        assert (m.SubtaskType.RM, True) in kinds and kinds[0] == (m.SubtaskType.RM, False)

    jr = JobJournal(stack.journal_path)
    try:
        rec = jr.get(job_id)
        assert rec is not None and rec.state == "succeeded" and rec.summary is not None
        assert rec.task_states["place_2"] == "DONE"
        assert msgpack.unpackb(rec.summary)["completed_tasks"] == 10
        assert jr.unfinished() == []
    finally:
        jr.close()


async def test_queries_answer_while_roadmaps_load(stack: Stack) -> None:
    gate = threading.Event()

    def slow_factory(cell: Any, progress: Any) -> dict[str, Any]:
        # heavy, GIL-holding work of the kind a roadmap build does, until released
        for _ in range(400):
            if gate.wait(0.05):
                break
            sum(i * i for i in range(20000))
        return line_factory(cell, progress)

    async with running_service(stack.journal_path, stack.hub, stack.port, slow_factory) as svc:
        assert not svc.ready
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        job_id = await stack.submit(SMALL)
        answer_s = loop.time() - t0
        st = await stack.status(job_id)
        assert st.state is m.JobState.QUEUED
        assert answer_s < 5.0
        # a second job queues behind the first
        job2 = await stack.submit(SMALL)
        gate.set()
        assert (await stack.wait_final(job_id)).state is m.JobState.SUCCEEDED
        assert (await stack.wait_final(job2)).state is m.JobState.SUCCEEDED


async def test_restart_resumes_unstarted_and_fails_running_jobs(stack: Stack) -> None:
    # a journal left behind by a planner that died: one job accepted but never started,
    # one that was running (two tasks done)
    jr = JobJournal(stack.journal_path)
    fresh = jr.accept(m.JobSubmit(SMALL, "t").encode(), 1.0)
    started = jr.accept(m.JobSubmit(SMALL, "t").encode(), 2.0)
    jr.record_task(started, "fetch", "RUNNING", 0.1, "r1")
    jr.record_task(started, "fetch", "DONE", 0.9, "r1")
    jr.record_task(started, "pause", "DONE", 0.5, "r2")
    jr.close()

    async with running_service(stack.journal_path, stack.hub, stack.port):
        st = await stack.status(started)
        assert st.state is m.JobState.FAILED
        assert "restarted mid-job" in st.reason and "fetch" in st.reason
        final = await stack.wait_final(fresh)
        assert final.state is m.JobState.SUCCEEDED, final.reason

    jr = JobJournal(stack.journal_path)
    try:
        assert jr.unfinished() == []
        assert jr.get(started).state == "failed"  # type: ignore[union-attr]
        assert jr.get(fresh).state == "succeeded"  # type: ignore[union-attr]
    finally:
        jr.close()


async def test_stop_mid_job_fails_it_and_queued_jobs_survive(stack: Stack) -> None:
    stack.lp.ack = False  # robots never finish: the job is mid-way when we stop
    async with running_service(stack.journal_path, stack.hub, stack.port):
        running = await stack.submit(SMALL)
        queued = await stack.submit(SMALL)
        for _ in range(50):
            if (await stack.status(running)).state is m.JobState.RUNNING:
                break
            await asyncio.sleep(0.1)
        assert (await stack.status(running)).state is m.JobState.RUNNING
    jr = JobJournal(stack.journal_path)
    try:
        rec = jr.get(running)
        assert rec is not None and rec.state == "failed" and "stopped" in rec.reason
        assert [r.job_id for r in jr.unfinished()] == [queued]
    finally:
        jr.close()
    # the next start runs the queued job
    stack.lp.ack = True
    async with running_service(stack.journal_path, stack.hub, stack.port):
        assert (await stack.wait_final(queued)).state is m.JobState.SUCCEEDED
        assert (await stack.status(running)).state is m.JobState.FAILED


async def test_cell_monitor_measures_from_states_and_plans(stack: Stack) -> None:
    """services.monitor: clearance from the measured states, reactive flag from plans."""
    from services.monitor.service import CellMonitor, MonitorConfig

    hub = stack.hub
    stack.lp.ack = False
    got: list[m.MonitorMsg] = []
    sub = hub.subscribe(keys.monitor(CN))
    stop = asyncio.Event()
    async with br.Bridge.open(None, br.peer_overrides(stack.port)) as bridge:
        mon = CellMonitor(
            CELL, bridge, MonotonicClock(), MonitorConfig(sample_hz=50.0, publish_hz=10.0)
        )
        task = asyncio.create_task(mon.run(stop))
        assert await _wait_alive(hub, "monitor")
        q = np.array([CELL.robot(r).home_q() for r in CELL.robot_names])
        expected_sep, expected_clr = mon.monitor.distances(q, np.ones(2, bool))
        for _ in range(100):  # the fake local planner publishes home states and its own
            item = await asyncio.wait_for(sub.get(), 5.0)  # constant monitor messages:
            msg = m.MonitorMsg.decode(item.payload)  # keep only the real monitor's
            if msg.separation_pair:
                got.append(msg)
            if len(got) >= 3:
                break
        stop.set()
        await asyncio.wait_for(task, 10.0)
    assert len(got) >= 3
    last = got[-1]
    assert last.min_separation_m == pytest.approx(expected_sep, abs=1e-9)
    assert last.min_clearance_m == pytest.approx(expected_clr, abs=1e-9)
    assert last.separation_pair.startswith("r1:") and "|r2:" in last.separation_pair
    assert last.clearance_pair and last.violations == 0
    assert mon.counters["samples"] > 0 and mon.counters["bad_messages"] == 0


async def test_lost_done_event_and_dropped_plan_do_not_hang_a_job(stack: Stack) -> None:
    """A subtask_done lost on the way is taken from the state; a plan the local planner
    dropped (controller reconnect) is re-sent once, from where the robot is."""
    stack.lp.drop_plans = 1
    stack.lp.lose_done = 1
    async with running_service(stack.journal_path, stack.hub, stack.port, stall_s=0.3) as svc:
        job_id = await stack.submit(SMALL)
        final = await stack.wait_final(job_id, timeout_s=30.0)
        assert final.state is m.JobState.SUCCEEDED, final.reason
        assert svc.counters["plans_resent"] == 1
    assert stack.lp.drop_plans == 0 and stack.lp.lose_done == 0 and not stack.lp.errors
    rm = [p for p in stack.lp.plans if p.subtask is m.SubtaskType.RM and p.robot == "r1"]
    assert rm[0].task_id == rm[1].task_id == "fetch" and rm[1].seq > rm[0].seq
