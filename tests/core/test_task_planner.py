"""Task Planner: BFS order, allocation and priority rules, pinning, branching, events, bundles."""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from multiflex_core.errors import JobSpecError
from multiflex_core.task_planner import (
    Assignment,
    PriorityRule,
    TaskPlanner,
    TaskPlannerError,
    TaskState,
)
from multiflex_core.tasks import BundleSpan, Goal, JobSpec, SubtaskType, parse_job

ROOT = Path(__file__).resolve().parents[2]
JOBS = ROOT / "deploy" / "jobs"
DEG = math.pi / 180.0


class FakeCell:
    robot_names = ("r1", "r2", "r3")
    station_names = (
        "feeder",
        "wheel",
        "camera_r1",
        "camera_r2",
        "camera_r3",
        "brush_r1",
        "brush_r2",
        "brush_r3",
        "discard",
    )

    def joint_limits(self, robot: str) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([-170, -190, -29, -190, -120, -360], dtype=float) * DEG
        hi = np.array([170, 45, 256, 190, 120, 360], dtype=float) * DEG
        return lo, hi

    def is_reachable(self, robot: str, goal: Goal) -> bool | None:
        return True


CELL = FakeCell()


def _t(tid: str, n_sub: int = 1, **kw: Any) -> dict[str, Any]:
    d: dict[str, Any] = {
        "id": tid,
        "subtasks": [{"type": "Idle", "duration_s": 1.0} for _ in range(n_sub)],
    }
    d.update(kw)
    return d


def _job(*tasks: dict[str, Any], **top: Any) -> JobSpec:
    return parse_job({"tasks": list(tasks), **top}, CELL)


def _inspect(tid: str, **kw: Any) -> dict[str, Any]:
    return _t(
        tid,
        subtasks=[
            {"type": "NMA", "action": "inspect", "duration_s": 2.0, "outcomes": ["pass", "reject"]}
        ],
        **kw,
    )


def _finish(
    tp: TaskPlanner, a: Assignment, outcome: str | None = None, t: float | None = None
) -> None:
    for k in range(len(a.subtasks)):
        tp.subtask_done(a.robot, a.task_id, k, outcome=outcome, t=t)


def _deburr(reject: tuple[int, ...] = (), name: str = "deburr_6.toml") -> JobSpec:
    raw = tomllib.loads((JOBS / name).read_text())
    for i in reject:
        raw["chain"][0]["parts"][i - 1]["reject"] = True
    return parse_job(raw, CELL)


def _run(
    job: JobSpec, robots: list[str], rule: str = "fixed", rm_s: float = 2.5
) -> tuple[float, TaskPlanner, list[tuple[float, str, str]]]:
    """A crude discrete-time run: tasks take the sum of rough sub-task durations."""

    def dur(a: Assignment) -> float:
        s = 0.0
        for sub in a.subtasks:
            s += rm_s if sub.type is SubtaskType.RM else 0.4 + sub.duration_s + sub.dwell_s
        return s

    tp = TaskPlanner(job, robots, priority_rule=rule)
    events = list(job.timed_events)
    busy: dict[str, tuple[float, Assignment]] = {}
    log: list[tuple[float, str, str]] = []
    t = 0.0
    while not tp.is_complete():
        assert t < 5000.0, "did not finish"
        while events and events[0].at_s is not None and events[0].at_s <= t:
            tp.event(events.pop(0).name, t)
        for r, (te, a) in list(busy.items()):
            if te <= t + 1e-9:
                _finish(tp, a, t=t)
                del busy[r]
        for a in tp.next_tasks([r for r in robots if r not in busy], t):
            busy[a.robot] = (t + dur(a), a)
            log.append((t, a.robot, a.task_id))
        t = round(t + 0.1, 6)
    return t, tp, log


# ----------------------------------------------------------------------------- BFS
def test_bfs_order_levels_then_priority_then_discovery() -> None:
    #   a   b
    #   |\  |
    #   c d e     (d has a higher priority than c)
    #    \ /
    #     f
    job = _job(
        _t("a"),
        _t("b"),
        _t("c", depends_on=["a"]),
        _t("d", depends_on=["a"], priority=5),
        _t("e", depends_on=["b"]),
        _t("f", depends_on=["c", "e"]),
    )
    tp = TaskPlanner(job, ["r1"])
    assert tp.bfs_order == ("a", "b", "d", "c", "e", "f")
    assert tp.ready_tasks() == ("a", "b")
    assert tp.state("c") is TaskState.PENDING


def test_dependencies_gate_and_one_robot_walks_the_graph_in_bfs_order() -> None:
    job = _job(_t("a"), _t("b"), _t("c", depends_on=["a"]), _t("d", depends_on=["a", "b"]))
    tp = TaskPlanner(job, ["r1"])
    order = []
    t = 0.0
    while not tp.is_complete():
        (a,) = tp.next_tasks(["r1"], t)
        assert tp.next_tasks(["r1"], t) == []  # busy robots get nothing
        order.append(a.task_id)
        _finish(tp, a)
        t += 1.0
    assert order == ["a", "b", "c", "d"]
    s = tp.summary()
    assert s.done == 4 and s.complete and s.done_per_robot == {"r1": 4}


# ----------------------------------------------------------------------------- priority rules
def test_fixed_priority_serves_robots_in_order() -> None:
    job = _job(_t("a"), _t("b"), _t("c"))
    tp = TaskPlanner(job, ["r1", "r2"])
    got = tp.next_tasks(["r2", "r1"], 0.0)  # argument order does not matter
    assert [(a.robot, a.task_id) for a in got] == [("r1", "a"), ("r2", "b")]
    assert tp.robot_priority("r1") == 0 and tp.robot_priority("r2") == 1

    tp = TaskPlanner(job, ["r1", "r2"], priorities={"r2": 10, "r1": 1})
    got = tp.next_tasks(["r1", "r2"], 0.0)
    assert [(a.robot, a.task_id) for a in got] == [("r2", "a"), ("r1", "b")]
    assert tp.robot_priority("r2") == 0
    assert tp.service_order() == ["r2", "r1"]


def test_least_busy_and_longest_idle_rules() -> None:
    job = _job(*[_t(f"t{k}") for k in range(6)])
    tp = TaskPlanner(job, ["r1", "r2"], priority_rule=PriorityRule.LEAST_BUSY)
    a1, a2 = tp.next_tasks(["r1", "r2"], 0.0)
    assert (a1.robot, a2.robot) == ("r1", "r2")
    _finish(tp, a1, t=5.0)  # r1 busy 5 s
    _finish(tp, a2, t=1.0)  # r2 busy 1 s
    got = tp.next_tasks(["r1", "r2"], 5.0)
    assert [a.robot for a in got] == ["r2", "r1"]  # r2 is less busy: served first, gets t2
    assert got[0].task_id == "t2"
    assert tp.summary().busy_s_per_robot == {"r1": 5.0, "r2": 1.0}

    tp = TaskPlanner(job, ["r1", "r2"], priority_rule="longest_idle")
    a1, a2 = tp.next_tasks(["r1", "r2"], 0.0)
    _finish(tp, a2, t=2.0)  # r2 free since 2 s
    _finish(tp, a1, t=3.0)  # r1 free since 3 s
    assert [a.robot for a in tp.next_tasks(["r1", "r2"], 3.0)] == ["r2", "r1"]

    with pytest.raises(TaskPlannerError, match="unknown priority rule 'fastest'"):
        TaskPlanner(job, ["r1"], priority_rule="fastest")


def test_allowed_robots_are_respected() -> None:
    job = _job(_t("only_r2", robots=["r2"]), _t("any"))
    tp = TaskPlanner(job, ["r1", "r2"])
    got = tp.next_tasks(["r1"], 0.0)
    assert [(a.robot, a.task_id) for a in got] == [("r1", "any")]
    assert tp.next_tasks(["r2"], 0.0)[0].task_id == "only_r2"
    with pytest.raises(JobSpecError, match="none of its robots"):
        TaskPlanner(job, ["r1"])  # only_r2 could never run


# ----------------------------------------------------------------------------- pinning
def test_pinned_task_goes_to_the_robot_that_holds_the_part() -> None:
    job = _job(
        _t("pick_a"),
        _t("pick_b"),
        _t("work_a", depends_on=["pick_a"], same_robot_as="pick_a"),
        _t("work_b", depends_on=["pick_b"], same_robot_as="pick_b"),
    )
    tp = TaskPlanner(job, ["r1", "r2"])
    pa, pb = tp.next_tasks(["r1", "r2"], 0.0)
    assert (pa.robot, pa.task_id, pb.robot, pb.task_id) == ("r1", "pick_a", "r2", "pick_b")
    _finish(tp, pa)
    _finish(tp, pb)
    assert tp.holds_part("r1") and tp.holds_part("r2")
    # the higher-priority robot does not steal work_a ... it gets it because it holds part a
    got = tp.next_tasks(["r2"], 1.0)
    assert [(a.robot, a.task_id, a.pinned) for a in got] == [("r2", "work_b", True)]
    got = tp.next_tasks(["r1"], 1.0)
    assert [(a.robot, a.task_id) for a in got] == [("r1", "work_a")]
    _finish(tp, got[0])
    assert not tp.holds_part("r1")


def test_robot_holding_a_part_idles_rather_than_taking_other_work() -> None:
    job = _job(
        _t("pick_1"),
        _t("pick_2"),
        _t("process_1", depends_on=["pick_1"], same_robot_as="pick_1", wait_event="machine_free"),
        events=[{"name": "machine_free"}],
    )
    tp = TaskPlanner(job, ["r1", "r2"])
    (a,) = tp.next_tasks(["r1"], 0.0)
    _finish(tp, a)
    assert tp.holds_part("r1")
    assert tp.next_tasks(["r1"], 1.0) == []  # pick_2 is ready, but r1 holds gear 1
    assert tp.next_tasks(["r2"], 1.0)[0].task_id == "pick_2"
    assert tp.waiting_for_events() == {"machine_free": ("process_1",)}
    assert tp.event("machine_free", 2.0) == ["process_1"]
    assert tp.next_tasks(["r1"], 2.0)[0].task_id == "process_1"


def test_pin_to_a_skipped_task_is_void() -> None:
    job = _job(
        _inspect("i"),
        _t("maybe", depends_on=["i"], run_if={"task": "i", "outcome": "reject"}),
        _t("after", depends_on=["maybe", "i"], same_robot_as="maybe"),
    )
    tp = TaskPlanner(job, ["r1", "r2"])
    (a,) = tp.next_tasks(["r1"], 0.0)
    _finish(tp, a, outcome="pass")
    assert tp.state("maybe") is TaskState.SKIPPED
    assert tp.state("after") is TaskState.READY  # depends on a live branch (i)
    assert tp.next_tasks(["r2"], 1.0)[0].task_id == "after"


# ----------------------------------------------------------------------------- branching
def test_reject_goes_to_discard_and_the_rest_is_skipped() -> None:
    job = _deburr(reject=(2,), name="deburr_2.toml")
    assert job.task("inspect_2").subtasks[2].simulated_outcome == "reject"
    _, tp, log = _run(job, ["r1", "r2"])
    st = tp.states()
    assert st["discard_2"] is TaskState.DONE and st["place_2"] is TaskState.SKIPPED
    assert st["wheel_2"] is TaskState.SKIPPED and st["brush_2"] is TaskState.SKIPPED
    assert st["discard_1"] is TaskState.SKIPPED and st["place_1"] is TaskState.DONE
    s = tp.summary()
    assert s.counts["DONE"] == 5 + 3 and s.counts["SKIPPED"] == 4 and s.complete
    reasons = dict(s.skipped)
    assert "outcome 'reject' is not 'pass'" in reasons["wheel_2"]
    assert reasons["brush_2"] == "all its dependencies were skipped"
    assert "outcome 'pass' is not 'reject'" in reasons["discard_1"]
    assert tp.outcome_of("inspect_2") == "reject"
    assert tp.robot_of("discard_2") == tp.robot_of("pick_2")
    json.dumps(s.to_dict())


def test_reported_outcome_overrides_the_simulated_one() -> None:
    job = _job(
        _inspect("i"),
        _t("ok", depends_on=["i"], run_if={"task": "i", "outcome": "pass"}),
        _t("bad", depends_on=["i"], run_if={"task": "i", "outcome": "reject"}),
        _t("join", depends_on=["ok", "bad"]),
        _t("ok_next", depends_on=["ok"]),
    )
    tp = TaskPlanner(job, ["r1"])
    (a,) = tp.next_tasks(["r1"], 0.0)
    with pytest.raises(TaskPlannerError, match="outcome 'maybe' is not one of"):
        tp.subtask_done("r1", "i", 0, outcome="maybe")
    assert tp.subtask_done("r1", "i", 0, outcome="reject") is True
    assert tp.state("ok") is TaskState.SKIPPED and tp.state("ok_next") is TaskState.SKIPPED
    assert tp.state("bad") is TaskState.READY
    assert tp.state("join") is TaskState.PENDING
    (b,) = tp.next_tasks(["r1"], 1.0)
    _finish(tp, b)
    assert tp.state("join") is TaskState.READY  # one live branch is enough


def test_default_outcome_is_the_first_declared() -> None:
    job = _job(_inspect("i"), _t("ok", depends_on=["i"], run_if={"task": "i", "outcome": "pass"}))
    tp = TaskPlanner(job, ["r1"])
    (a,) = tp.next_tasks(["r1"], 0.0)
    tp.task_done("r1", "i")
    assert tp.outcome_of("i") == "pass" and tp.state("ok") is TaskState.READY


def test_failed_task_skips_its_dependents_and_frees_the_robot() -> None:
    job = _job(_t("a"), _t("b", depends_on=["a"]), _t("c", depends_on=["b"]), _t("d"))
    tp = TaskPlanner(job, ["r1"])
    (a,) = tp.next_tasks(["r1"], 0.0)
    tp.fail_task("a", "gripper fault", t=1.0)
    assert tp.running("r1") is None
    assert tp.state("b") is TaskState.SKIPPED and tp.reason("b") == "dependency 'a' failed"
    assert tp.state("c") is TaskState.SKIPPED
    assert tp.next_tasks(["r1"], 1.0)[0].task_id == "d"
    s = tp.summary()
    assert s.failed == (("a", "gripper fault"),)
    with pytest.raises(TaskPlannerError, match="already ended"):
        tp.fail_task("a", "again")


# ----------------------------------------------------------------------------- events
def test_task_waits_for_its_event() -> None:
    job = _job(
        _t("pick", wait_event="part_arrived"),
        _t("early", wait_event="go", depends_on=["pick"]),
        events=[{"name": "part_arrived", "at_s": 3.0}, {"name": "go"}],
    )
    tp = TaskPlanner(job, ["r1"])
    assert tp.next_tasks(["r1"], 0.0) == []
    assert tp.state("pick") is TaskState.PENDING
    tp.event("go", 0.5)  # arrives before its task is due: remembered
    assert tp.event("part_arrived", 3.0) == ["pick"]
    assert tp.event("part_arrived", 3.1) == []  # duplicates ignored
    (a,) = tp.next_tasks(["r1"], 3.0)
    _finish(tp, a)
    assert tp.state("early") is TaskState.READY
    assert tp.events_arrived() == {"go": 0.5, "part_arrived": 3.0}


# ----------------------------------------------------------------------------- sub-tasks / bundles
def test_subtasks_released_in_order_with_bundles() -> None:
    job = _deburr(name="deburr_2.toml")
    tp = TaskPlanner(job, ["r1", "r2"])
    tp.event("part_1_arrived")
    (a,) = tp.next_tasks(["r1", "r2"], 0.0)
    assert a.task_id == "pick_1" and a.robot == "r1"
    assert a.bundles == (BundleSpan("grasp", 1, 3),)
    assert a.bundle_at(0) is None and a.bundle_at(2) == BundleSpan("grasp", 1, 3)
    rel = tp.current_subtask("r1")
    assert (
        rel is not None
        and rel.index == 0
        and rel.subtask.type is SubtaskType.RM
        and rel.bundle is None
    )
    with pytest.raises(TaskPlannerError, match="current one is 0"):
        tp.subtask_done("r1", "pick_1", 1)
    assert tp.subtask_done("r1", "pick_1", 0) is False
    rel = tp.current_subtask("r1")
    assert rel is not None and rel.starts_bundle and rel.bundle == BundleSpan("grasp", 1, 3)
    tp.subtask_done("r1", "pick_1", 1)
    tp.subtask_done("r1", "pick_1", 2)
    rel = tp.current_subtask("r1")
    assert rel is not None and rel.last and not rel.starts_bundle and rel.subtask.label == "up"
    assert tp.subtask_done("r1", "pick_1", 3) is True
    assert tp.current_subtask("r1") is None
    # station templating is resolved for the robot at allocation time
    (b,) = tp.next_tasks(["r1"], 5.0)
    assert b.task_id == "inspect_1"
    assert b.subtasks[0].goal is not None and b.subtasks[0].goal.station == "camera_r1"


def test_misuse_is_reported() -> None:
    job = _job(_t("a"), _t("b"))
    tp = TaskPlanner(job, ["r1", "r2"])
    with pytest.raises(TaskPlannerError, match="unknown robot 'r9'"):
        tp.next_tasks(["r9"], 0.0)
    (a,) = tp.next_tasks(["r1"], 0.0)
    with pytest.raises(TaskPlannerError, match="robot 'r2' does not run task 'a'"):
        tp.task_done("r2", "a")
    with pytest.raises(TaskPlannerError, match="unknown task 'zz'"):
        tp.state("zz")
    with pytest.raises(TaskPlannerError):
        TaskPlanner(job, [])
    with pytest.raises(TaskPlannerError, match="twice"):
        TaskPlanner(job, ["r1", "r1"])


# ----------------------------------------------------------------------------- whole job
def test_deburr_6_two_robots_alternate_gears_and_never_interleave() -> None:
    t2, tp, log = _run(_deburr(), ["r1", "r2"])
    s = tp.summary()
    assert s.complete and s.done == 30 and s.counts["SKIPPED"] == 6
    assert s.done_per_robot == {"r1": 15, "r2": 15}
    for robot in ("r1", "r2"):
        parts = [tp.job.task(tid).part for _, r, tid in log if r == robot]
        # a robot finishes one gear's five tasks before it picks the next
        blocks = [parts[k : k + 5] for k in range(0, len(parts), 5)]
        assert all(len(set(b)) == 1 for b in blocks), parts
    # every gear stays on the robot that picked it
    for i in range(1, 7):
        assert {
            tp.robot_of(f"{k}_{i}") for k in ("pick", "inspect", "wheel", "brush", "place")
        } == {tp.robot_of(f"pick_{i}")}
    t1, tp1, _ = _run(_deburr(), ["r1"])
    assert tp1.summary().done_per_robot == {"r1": 30}
    # task allocation alone (no motion coordination) leaves room for >= 1.9x
    assert t1 / t2 >= 1.9


def test_deterministic() -> None:
    a = _run(_deburr(reject=(3,)), ["r1", "r2", "r3"], rule="least_busy")
    b = _run(copy.deepcopy(_deburr(reject=(3,))), ["r1", "r2", "r3"], rule="least_busy")
    assert a[0] == b[0] and a[2] == b[2]
    assert a[1].summary() == b[1].summary()
