"""The planner side's job bookkeeping (multiflex_core.protocol.job_run), in virtual time, no Zenoh.

Plans "go out" into a list; robot states and events are built by hand at chosen times.
Checked: wire sequence numbers continue above what a robot reports and across jobs, and
events about other jobs' plans are stale; the held part changes after the grasp's
completion; a lost ``subtask_done`` is taken from the state, a dropped plan is re-sent
from the nearest waypoint and then fails, a faulted robot without a fault event fails its
sub-task, an unsendable plan fails; task states and the summary's fields.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from multiflex_core.coordinator import PlanCommand
from multiflex_core.protocol import messages as m
from multiflex_core.protocol.job_run import JobRun, JobRunConfig, RobotLatest, WireSeqs
from multiflex_core.subtasks import SubtaskType

HOME = np.zeros(6)


def cmd(
    seq: int,
    kind: SubtaskType = SubtaskType.RM,
    path: Any = None,
    robot: str = "r1",
    **kw: Any,
) -> PlanCommand:
    if path is None:
        path = np.array([HOME, HOME + 0.1])
    return PlanCommand(
        robot=robot,
        seq=seq,
        kind=kind,
        path=np.asarray(path, dtype=float),
        reactive=kind.reactive,
        speed_scale=1.0,
        duration_s=kw.pop("duration_s", 0.0),
        task_id=kw.pop("task_id", "t"),
        subtask_index=kw.pop("subtask_index", 0),
        **kw,
    )


class Wire:
    """The fake transport: what was published, optionally failing."""

    def __init__(self) -> None:
        self.sent: list[m.PlanMsg] = []
        self.fail = False

    def __call__(self, robot: str, msg: m.PlanMsg) -> None:
        if self.fail:
            raise ConnectionError("link down")
        assert msg.robot == robot
        m.PlanMsg.decode(msg.encode())  # it is a valid message on the wire
        self.sent.append(msg)


def make_run(
    wire: WireSeqs | None = None, out: Wire | None = None, t0: float = 0.0, **cfg: Any
) -> tuple[JobRun, Wire]:
    out = out or Wire()
    run = JobRun(
        "j000001",
        "test",
        ("r1", "r2"),
        t0,
        t0,
        wire or WireSeqs(("r1", "r2")),
        out,
        JobRunConfig(**cfg),
        nq={"r1": 6, "r2": 6},
    )
    return run, out


def state(
    plan_seq: int, t: float, status: m.RobotStatus, progress: float, q: Any = HOME
) -> RobotLatest:
    return RobotLatest(np.asarray(q, float), np.zeros(6), plan_seq, status, t, progress)


def done(robot: str, wire: int) -> m.RobotEvent:
    return m.RobotEvent(robot, m.EventKind.SUBTASK_DONE, wire)


# ---------------------------------------------------------------------------- wire seqs


def test_wire_seqs_continue_above_the_robot_and_across_jobs() -> None:
    seqs = WireSeqs(("r1", "r2"))
    seqs.raise_to("r1", 41)  # r1's local planner already executed plan 41 (a planner restart)
    run, out = make_run(seqs)
    assert run.send(cmd(1), 0.0) and run.send(cmd(2, robot="r2"), 0.0)
    assert [(p.robot, p.seq) for p in out.sent] == [("r1", 42), ("r2", 1)]
    # the event of wire seq 42 is the coordinator's command 1
    assert run.on_event(done("r1", 42), 0.5)
    ((ev, _),) = run.take_events({})
    assert (ev.robot, ev.seq, ev.wire, ev.kind) == ("r1", 1, 42, m.EventKind.SUBTASK_DONE)
    # an event about a plan this run never sent is stale: dropped and counted
    assert not run.on_event(done("r1", 7), 0.6)
    assert not run.on_event(m.RobotEvent("r1", m.EventKind.PLAN_REJECTED, 7), 0.6)
    assert run.counters["stale_events"] == 2 and not run.has_events
    # a second job numbers from the coordinator's 1 again; the wire continues
    run2, out2 = make_run(seqs, t0=1.0)
    run2.send(cmd(1), 1.0)
    assert out2.sent[0].seq == 43
    assert not run2.on_event(done("r1", 42), 1.1)  # the first job's plan: stale here


def test_plan_message_carries_the_command() -> None:
    run, out = make_run()
    run.send(cmd(1, SubtaskType.IDLE, path=HOME[None], waiting=True, duration_s=0.5), 0.0)
    run.send(cmd(2, path=np.array([HOME, HOME - 0.2]), park=True, subtask_index=-1), 0.0)
    hold, park = out.sent
    assert hold.subtask is SubtaskType.IDLE and hold.waiting and hold.reactive
    assert hold.duration_s == 0.5 and hold.path.shape == (1, 6)
    assert park.park and park.subtask_index == -1 and park.job_id == "j000001"
    assert "r1" in run.active and run.active["r1"].wire == park.seq  # a Wait hold is not


def test_holding_changes_after_the_grasp_and_done_pose_is_the_plan_end() -> None:
    run, out = make_run()
    end = HOME + 0.3
    run.send(cmd(1, path=np.array([HOME, end])), 0.0)
    run.send(cmd(2, SubtaskType.NMA, path=end[None], holding=True, duration_s=0.1), 0.1)
    assert [p.holding for p in out.sent] == [False, False]  # during the grasp: not yet
    # the RM is done while the (decimated) state still shows the robot mid-way
    run.on_event(done("r1", 1), 0.5)
    mid = {"r1": state(1, 0.5, m.RobotStatus.EXECUTING, 0.8, q=HOME + 0.2)}
    ((ev, q),) = run.take_events(mid)
    np.testing.assert_allclose(q, end)
    obs = dict((r, (q, mv)) for r, q, mv in run.observations(mid))
    np.testing.assert_allclose(obs["r1"][0], end)
    assert obs["r1"][1] is False and "r2" not in obs  # r2: no state yet
    run.on_event(done("r1", 2), 0.7)
    run.take_events(mid)
    run.send(cmd(3, path=np.array([end, HOME])), 0.8)
    assert out.sent[-1].holding is True
    # it moves again: the measured state is observed from now on
    np.testing.assert_allclose(run.observations(mid)[0][1], HOME + 0.2)


# ---------------------------------------------------------------------------- lost events


def test_lost_done_event_is_taken_from_the_state() -> None:
    run, out = make_run(stall_s=0.5)
    run.send(cmd(1, path=np.array([HOME, HOME + 0.1])), 0.0)
    wire = out.sent[0].seq
    finished = lambda t: {"r1": state(wire, t, m.RobotStatus.IDLE, 1.0, HOME + 0.1)}  # noqa: E731
    run.check_stalls(finished(0.2), 0.2)  # too soon after sending
    run.check_stalls(finished(0.6), 0.6)  # the contradiction starts
    run.check_stalls(finished(0.9), 0.9)  # not for stall_s yet
    assert not run.has_events and "r1" in run.active
    run.check_stalls(finished(1.2), 1.2)
    ((ev, _),) = run.take_events(finished(1.2))
    assert ev.kind is m.EventKind.SUBTASK_DONE and ev.seq == 1 and ev.wire == wire
    assert "r1" not in run.active
    assert any("subtask_done was lost" in n.text for n in run.drain_notes())
    assert len(out.sent) == 1  # nothing re-sent


def test_dropped_plan_is_resent_from_the_nearest_waypoint_then_fails() -> None:
    path = np.array([HOME, HOME + 0.1, HOME + 0.2, HOME + 0.3])
    run, out = make_run(stall_s=0.5, max_resends=1)
    run.send(cmd(5, path=path, holding=False), 0.0)
    first = out.sent[0].seq
    # the local planner resynced: idle, still reporting the plan, progress 0, near waypoint 1
    dropped = lambda t, seq: {"r1": state(seq, t, m.RobotStatus.IDLE, 0.0, HOME + 0.11)}  # noqa: E731
    run.check_stalls(dropped(0.6, first), 0.6)
    run.check_stalls(dropped(1.1, first), 1.1)
    assert len(out.sent) == 2 and not run.has_events
    again = out.sent[1]
    assert again.seq == first + 1 and again.task_id == "t"
    np.testing.assert_allclose(again.path, path[1:])
    assert run.wire_map["r1"][again.seq] == 5  # still the coordinator's command 5
    assert run.counters["plans_resent"] == 1 and run.plans_sent == 2
    assert run.holding_after["r1"] == {again.seq: False}  # moved to the new seq
    # dropped again (an older plan_seq counts as dropped too): the sub-task fails
    run.check_stalls(dropped(1.7, first), 1.7)
    run.check_stalls(dropped(2.3, first), 2.3)
    assert len(out.sent) == 2
    ((ev, _),) = run.take_events(dropped(2.3, first))
    assert ev.kind is m.EventKind.FAULT and ev.seq == 5 and "dropped" in ev.detail
    assert run.counters["faults"] == 1 and "r1" not in run.active


def test_faulted_robot_without_fault_event_fails_its_subtask() -> None:
    run, out = make_run(stall_s=0.3)
    run.send(cmd(1), 0.0)
    wire = out.sent[0].seq
    bad = lambda t: {"r1": state(wire, t, m.RobotStatus.DISCONNECTED, 0.4)}  # noqa: E731
    run.check_stalls(bad(0.4), 0.4)
    # a healthy executing state in between resets the timer
    run.check_stalls({"r1": state(wire, 0.5, m.RobotStatus.EXECUTING, 0.5)}, 0.5)
    run.check_stalls(bad(0.6), 0.6)
    run.check_stalls(bad(0.8), 0.8)
    assert not run.has_events
    run.check_stalls(bad(0.95), 0.95)
    ((ev, _),) = run.take_events({})
    assert ev.kind is m.EventKind.FAULT and "disconnected" in ev.detail


def test_unsendable_plan_fails_its_subtask() -> None:
    run, out = make_run()
    out.fail = True
    assert not run.send(cmd(3), 0.0)
    ((ev, _),) = run.take_events({})
    assert ev.kind is m.EventKind.FAULT and ev.seq == 3 and "plan not sendable" in ev.detail
    assert run.plans_sent == 0 and "r1" not in run.active
    out.fail = False
    assert run.send(cmd(4), 0.1) and out.sent[0].seq == 2  # the failed one used seq 1


def test_controller_lost_is_left_to_the_state_check() -> None:
    run, _ = make_run()
    run.send(cmd(1), 0.0)
    assert not run.on_event(m.RobotEvent("r1", m.EventKind.CONTROLLER_LOST, 1, 0.0, "x"), 0.1)
    assert not run.has_events
    assert any("controller_lost" in n.text for n in run.drain_notes())


# ---------------------------------------------------------------------------- status, summary


def test_status_maps_task_states_and_reports_transitions() -> None:
    run, _ = make_run()
    status = {
        "tasks": {"a": "RUNNING", "b": "PENDING", "c": "DONE"},
        "robots": {"r1": {"task": "a", "subtask": 1, "waiting": True}},
        "counts": {"waits": 2},
    }
    up = run.apply_status(status, {"a": "r1", "c": "r2"}, 1.5)
    assert up.tasks == {"a": m.TaskState.WAITING, "b": m.TaskState.PENDING, "c": m.TaskState.DONE}
    assert up.progress == pytest.approx(1 / 3)
    assert up.transitions == [("a", "RUNNING", 1.5, "r1"), ("c", "DONE", 1.5, "r2")]
    tel = run.telemetry_counters()
    assert tel["robot.r1.waiting"] == 1 and tel["robot.r1.task.a"] == 1 and tel["job.waits"] == 2
    # only changes are reported the second time
    status["tasks"] = {"a": "DONE", "b": "PENDING", "c": "DONE"}
    up = run.apply_status(status, {"a": "r1", "c": "r2"}, 2.0)
    assert up.transitions == [("a", "DONE", 2.0, "r1")] and up.progress == pytest.approx(2 / 3)


def test_summary_fields() -> None:
    seqs = WireSeqs(("r1", "r2"))
    out = Wire()
    run = JobRun(
        "j000007", "deburr", ("r1", "r2"), 12.0, 10.0, seqs, out,
        JobRunConfig(period_s=0.004, cycle_s=0.04, required_clearance_m=0.035),
        violations_base=2, qp_base={"lp": 4},
    )  # fmt: skip
    run.send(cmd(1), 12.5)  # first plan published 2.5 s after the submit
    run.on_state("r1", 0, 12.6)  # not the job's plan yet
    run.on_state("r1", out.sent[0].seq, 12.7)  # the local planner streams it
    run.on_monitor(m.MonitorMsg(0.0, 0.40, 0.20, "a|b", "c|d", violations=3))
    run.on_monitor(m.MonitorMsg(0.1, 0.31, 0.25, "e|f", "g|h", violations=5))
    core = {"completed_tasks": 2, "skipped_tasks": 0, "total_tasks": 2}
    failures = [{"task": "x", "t": 1.234567}]
    s, ok, reason = run.finish(
        core, failures, complete=True, deadlock=False, reason="", qp_counters={"lp": 6}
    )
    assert ok and reason == ""
    assert s["min_separation_m"] == pytest.approx(0.31) and s["separation_pair"] == "e|f"
    assert s["min_clearance_m"] == pytest.approx(0.20) and s["clearance_pair"] == "c|d"
    assert s["clearance_violations"] == 3 and s["monitor_messages"] == 2
    assert s["qp_failures"] == 2
    assert s["plan_latency_ms"] == pytest.approx(2500.0)
    assert s["setpoint_latency_ms"] == pytest.approx(2700.0)
    assert s["queue_wait_s"] == pytest.approx(2.0) and s["plans_sent"] == 1
    assert s["deadlock"] is False and s["period_ms"] == 4.0 and s["planner_cycle_ms"] == 40.0
    assert s["required_clearance_m"] == 0.035 and s["robots"] == ["r1", "r2"]
    assert s["job_id"] == "j000007" and s["job_name"] == "deburr" and s["mode"] == "multiflex"
    assert s["failures"] == [{"task": "x", "t": 1.2346}]


def test_summary_of_a_failed_or_incomplete_job() -> None:
    run, _ = make_run()
    core = {
        "completed_tasks": 1,
        "skipped_tasks": 0,
        "total_tasks": 2,
        "failed": [{"task": "b", "reason": "unreachable"}],
    }
    s, ok, reason = run.finish(core, [], complete=True, deadlock=False, reason="", qp_counters={})
    assert not ok and reason == "task 'b' failed: unreachable" and s["qp_failures"] is None
    assert s["clearance_violations"] is None and s["min_separation_m"] is None
    run2, _ = make_run()
    s, ok, reason = run2.finish(
        {"completed_tasks": 0, "total_tasks": 1}, [], complete=False, deadlock=False,
        reason="", qp_counters={},
    )  # fmt: skip
    assert not ok and reason == "the job did not complete" and s["deadlock"] is True
    run3, _ = make_run()
    s, ok, reason = run3.finish(
        {"completed_tasks": 1, "total_tasks": 1}, [], complete=True, deadlock=True,
        reason="not complete after 10 s", qp_counters={},
    )  # fmt: skip
    assert not ok and reason == "not complete after 10 s" and s["incomplete"] is True
