"""Job specification: parser, chain expansion, canonical round trip, validation errors."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from multiflex_core import tasks
from multiflex_core.errors import DependencyCycleError, JobSpecError
from multiflex_core.job_file import job_to_mapping, load_job, parse_job
from multiflex_core.tasks import (
    MAX_STRING,
    MAX_TASKS,
    BundleSpan,
    Goal,
    GoalKind,
    JobSpec,
    PathKind,
    SubtaskType,
    rpy_to_matrix,
)

ROOT = Path(__file__).resolve().parents[2]
JOBS = ROOT / "deploy" / "jobs"
DEG = math.pi / 180.0


class FakeCell:
    """A small CellInfo: the deburring cell's names, Viper 650 limits, a toy reach test."""

    robot_names = ("r1", "r2")
    station_names = (
        "feeder",
        "wheel",
        "camera_r1",
        "camera_r2",
        "brush_r1",
        "brush_r2",
        "discard",
        "far",
    )

    def __init__(self) -> None:
        self.reach_calls = 0

    def joint_limits(self, robot: str) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([-170, -190, -29, -190, -120, -360], dtype=float) * DEG
        hi = np.array([170, 45, 256, 190, 120, 360], dtype=float) * DEG
        return lo, hi

    def is_reachable(self, robot: str, goal: Goal) -> bool | None:
        self.reach_calls += 1
        assert "{" not in goal.station  # always resolved before the check
        if goal.kind is GoalKind.STATION:
            return goal.station != "far"
        if goal.kind is GoalKind.POSE:
            return bool(np.linalg.norm(goal.tool_in_world[:3, 3]) < 1.0)
        return None


class CellNoReach:
    robot_names = ("r1", "r2")
    station_names = ("feeder", "far")
    is_reachable = None

    def joint_limits(self, robot: str) -> tuple[np.ndarray, np.ndarray]:
        return -np.ones(6) * 3.0, np.ones(6) * 3.0


CELL = FakeCell()


def _job(*tasks: dict[str, Any], **top: Any) -> dict[str, Any]:
    return {"job": {"name": "t"}, "tasks": list(tasks), **top}


def _task(tid: str, **kw: Any) -> dict[str, Any]:
    d: dict[str, Any] = {"id": tid, "subtasks": [{"type": "Idle", "duration_s": 1.0}]}
    d.update(kw)
    return d


def _raises(
    mapping: dict[str, Any], task: str, field: str, *words: str, cell: Any = CELL
) -> JobSpecError:
    with pytest.raises(JobSpecError) as ei:
        parse_job(mapping, cell)
    e = ei.value
    assert e.task == task, str(e)
    assert e.field == field, str(e)
    for w in words:
        assert w in str(e), str(e)
    return e


# ----------------------------------------------------------------------------- job files
def test_deburr_6_loads_and_expands() -> None:
    job = load_job(JOBS / "deburr_6.toml", CELL)
    assert job.name == "deburr_6"
    assert len(job.tasks) == 36  # 6 gears x (5 tasks + the discard branch)
    kinds = ["pick", "inspect", "wheel", "brush", "place", "discard"]
    assert job.task_ids[:6] == tuple(f"{k}_1" for k in kinds)
    assert [t.part for t in job.tasks[:7]] == [1] * 6 + [2]
    # every task is four sub-tasks, the last three bundled
    for t in job.tasks:
        assert len(t.subtasks) == 4
        assert t.subtasks[0].type is SubtaskType.RM
        assert len(t.bundles) == 1 and t.bundles[0].first == 1 and t.bundles[0].last == 3
    # FIFO at the feeder: {prev} dropped for the first gear
    assert job.task("pick_1").depends_on == ()
    assert job.task("pick_2").depends_on == ("pick_1",)
    assert job.task("pick_3").wait_event == "part_3_arrived"
    # branching
    assert job.task("wheel_4").run_if is not None and job.task("wheel_4").run_if.outcome == "pass"
    assert (
        job.task("discard_4").run_if is not None
        and job.task("discard_4").run_if.outcome == "reject"
    )
    assert job.task("place_4").same_robot_as == "pick_4"
    insp = job.task("inspect_2").subtasks[2]
    assert insp.type is SubtaskType.NMA and insp.outcomes == ("pass", "reject")
    assert insp.simulated_outcome == "pass"
    # per-gear parameters, typed: dwell at wheel / brush differs per gear
    wheel = [job.task(f"wheel_{i}").subtasks[2].dwell_s for i in range(1, 7)]
    brush = [job.task(f"brush_{i}").subtasks[2].dwell_s for i in range(1, 7)]
    assert len(set(wheel)) > 2 and len(set(brush)) > 2
    # a short pass at the shared wheel, the long work at each robot's own brush
    assert all(4.0 <= w <= 6.5 for w in wheel) and all(16.0 <= b <= 19.5 for b in brush)
    assert job.task("pick_1").subtasks[0].goal == Goal.at_station("feeder", offset_z=0.08)
    assert job.task("inspect_1").subtasks[0].goal is not None
    assert job.task("inspect_1").subtasks[0].goal.station == "camera_{robot}"
    # events with times, fired by the simulator in time order
    assert [e.name for e in job.timed_events] == [f"part_{i}_arrived" for i in range(1, 7)]
    times = [e.at_s for e in job.timed_events]
    assert times == sorted(times)
    assert len(job.parts) == 6 and job.parts[0].params["reject"] is False
    # a rough single-robot budget: contact + actions per gear (motion comes on top)
    per_gear = []
    for i in range(1, 7):
        s = 0.0
        for tid in (f"pick_{i}", f"inspect_{i}", f"wheel_{i}", f"brush_{i}", f"place_{i}"):
            for sub in job.task(tid).subtasks:
                s += sub.duration_s + sub.dwell_s
        per_gear.append(s)
    assert 18.0 < sum(per_gear) / 6 < 32.0


def test_deburr_2_loads() -> None:
    job = load_job(JOBS / "deburr_2.toml", CELL)
    assert job.name == "deburr_2"
    assert len(job.tasks) == 12
    assert len(job.events) == 2


def test_stations_resolve_per_robot() -> None:
    job = load_job(JOBS / "deburr_2.toml", CELL)
    subs = job.task("brush_1").resolved_subtasks("r2")
    assert subs[0].goal is not None and subs[0].goal.station == "brush_r2"
    assert subs[1].path is not None and subs[1].path.to is not None
    assert subs[1].path.to.station == "brush_r2"
    assert subs[2].path is not None and subs[2].path.kind is PathKind.POSES
    assert all(g.station == "brush_r2" for g in subs[2].path.poses)
    # the job keeps the template
    assert job.task("brush_1").subtasks[0].goal is not None
    assert job.task("brush_1").subtasks[0].goal.station == "brush_{robot}"


# ----------------------------------------------------------------------------- round trips
def test_round_trip_canonical_mapping_and_msgpack() -> None:
    job = load_job(JOBS / "deburr_6.toml", CELL)
    m = job_to_mapping(job)
    assert parse_job(m, CELL) == job
    wire = msgpack.unpackb(msgpack.packb(m, use_bin_type=True), raw=False)
    assert parse_job(wire, CELL) == job


def test_toml_dict_and_msgpack_map_parse_the_same() -> None:
    raw = tomllib.loads((JOBS / "deburr_6.toml").read_text())
    wire = msgpack.unpackb(msgpack.packb(raw, use_bin_type=True), raw=False)
    assert parse_job(raw, CELL) == parse_job(wire, CELL)


def test_round_trip_all_goal_and_path_kinds() -> None:
    t = _task(
        "a",
        subtasks=[
            {"type": "RM", "goal": {"joints_deg": [0, -90, 180, 0, 0, 0]}, "speed": 0.5},
            {"type": "RM", "goal": {"xyz": [0.4, 0.1, 0.3], "rpy_deg": [180, 0, 90]}},
            {"type": "RM", "goal": {"tool_in_world": np.eye(4).tolist()}},
            {
                "type": "NRM",
                "waypoints_deg": [[0, -90, 180, 0, 0, 0], [10, -90, 180, 0, 0, 0]],
                "bundle": "b",
            },
            {
                "type": "NRM",
                "to": {"station": "feeder", "offset_xyz": [0, 0, -0.01]},
                "speed_mps": 0.1,
                "bundle": "b",
            },
            {
                "type": "NMA",
                "action": "spin",
                "duration_s": 1.5,
                "swept": [
                    {"type": "sphere", "center": [0, 0, 0.1], "radius": 0.05},
                    {"type": "capsule", "p0": [0, 0, 0], "p1": [0, 0, 0.2], "radius": 0.03},
                ],
            },
            {"type": "Idle", "duration_s": 0.25, "label": "settle"},
        ],
        priority=3,
        description="all kinds",
    )
    job = parse_job(_job(t, events=[{"name": "go"}]), CELL)
    assert parse_job(job_to_mapping(job), CELL) == job
    subs = job.task("a").subtasks
    assert subs[0].goal is not None and np.allclose(
        subs[0].goal.q, np.radians([0, -90, 180, 0, 0, 0])
    )
    assert subs[1].goal is not None
    T = subs[1].goal.tool_in_world
    assert np.allclose(T[:3, 3], [0.4, 0.1, 0.3])
    assert np.allclose(T[:3, :3], rpy_to_matrix(np.radians([180, 0, 90])))
    assert subs[3].path is not None and subs[3].path.kind is PathKind.JOINTS
    assert subs[5].swept[0].is_sphere and not subs[5].swept[1].is_sphere
    assert job.task("a").bundles == (BundleSpan("b", 3, 4),)
    assert job.events[0].at_s is None


def test_station_goal_target_pose() -> None:
    station = np.eye(4)
    station[:3, :3] = rpy_to_matrix((math.pi, 0.0, 0.0))  # tool z pointing down
    station[:3, 3] = (0.4, 0.0, 0.1)
    g = Goal.at_station("feeder", offset_z=0.08, offset_xyz=(0.0, 0.0, 0.02))
    T = g.target_in_world(station)
    # 2 cm along the (downward) tool z, then 8 cm up in world z
    assert np.allclose(T[:3, 3], (0.4, 0.0, 0.1 - 0.02 + 0.08))
    assert np.allclose(T[:3, :3], station[:3, :3])
    with pytest.raises(ValueError):
        Goal.at_joints([0.0] * 6).target_in_world(station)


# ----------------------------------------------------------------------------- chains
def _chain(**kw: Any) -> dict[str, Any]:
    c: dict[str, Any] = {
        "name": "g",
        "defaults": {"reject": False, "dwell": 1.0},
        "parts": [{"dwell": 2.0}, {"reject": True}, {}],
        "events": [{"name": "arr_{i}", "at_s": "{t0}"}],
        "tasks": [
            {
                "id": "a_{i}",
                "depends_on": ["a_{prev}"],
                "wait_event": "arr_{i}",
                "subtasks": [
                    {
                        "type": "NMA",
                        "action": "inspect",
                        "duration_s": "{dwell}",
                        "outcomes": ["pass", "reject"],
                        "simulated_outcome": "{reject?reject:pass}",
                        "label": "part {i} of {n_total}",
                    }
                ],
            },
            {
                "id": "b_{i}",
                "depends_on": ["a_{i}"],
                "run_if": {"task": "a_{i}", "outcome": "pass"},
                "same_robot_as": "a_{i}",
                "subtasks": [{"type": "Idle", "duration_s": 1}],
            },
        ],
    }
    c.update(kw)
    return c


def test_chain_expansion() -> None:
    job = parse_job({"parameters": {"t0": 5.0, "n_total": 3}, "chain": [_chain()]}, CELL)
    assert job.task_ids == ("a_1", "b_1", "a_2", "b_2", "a_3", "b_3")
    assert job.task("a_1").depends_on == ()
    assert job.task("a_3").depends_on == ("a_2",)
    a = [job.task(f"a_{i}").subtasks[0] for i in (1, 2, 3)]
    assert [s.duration_s for s in a] == [2.0, 1.0, 1.0]  # part value > default
    assert [s.simulated_outcome for s in a] == ["pass", "reject", "pass"]
    assert a[1].label == "part 2 of 3"  # embedded placeholders are formatted
    assert [t.part for t in job.tasks] == [1, 1, 2, 2, 3, 3]
    assert [(e.name, e.at_s) for e in job.events] == [
        ("arr_1", 5.0),
        ("arr_2", 5.0),
        ("arr_3", 5.0),
    ]
    assert job.parts[1].params == {"reject": True, "dwell": 1.0}
    assert job.task("b_2").depends_on == ("a_2",)


def test_chain_count_and_plain_tasks_together() -> None:
    c = _chain(parts=None, count=2)
    del c["parts"]
    job = parse_job(
        {
            "parameters": {"t0": 0.0, "n_total": 2},
            "tasks": [_task("setup")],
            "chain": [c],
        },
        CELL,
    )
    assert job.task_ids == ("setup", "a_1", "b_1", "a_2", "b_2")


def test_chain_errors() -> None:
    params = {"t0": 0.0, "n_total": 3}
    c = _chain()
    c["tasks"][1]["subtasks"][0]["duration_s"] = "{wheel_s}"
    e = _raises(
        {"parameters": params, "chain": [c]}, "b_1 (chain 'g', part 1)", "subtasks[0].duration_s"
    )
    assert "unknown placeholder '{wheel_s}'" in str(e)
    c = _chain()
    c["tasks"][1]["same_robot_as"] = "a_{prev}"
    _raises(
        {"parameters": params, "chain": [c]},
        "b_1 (chain 'g', part 1)",
        "same_robot_as",
        "first part",
    )
    c = _chain()
    c["tasks"][0]["subtasks"][0]["simulated_outcome"] = "{dwell?reject:pass}"
    _raises(
        {"parameters": params, "chain": [c]},
        "a_1 (chain 'g', part 1)",
        "subtasks[0].simulated_outcome",
        "bool",
    )
    c = _chain(parts=[{"i": 3}])
    _raises({"parameters": params, "chain": [c]}, "", "chain 'g'.parts[0].i", "reserved")
    c = _chain(count=MAX_TASKS)
    del c["parts"]
    _raises({"parameters": params, "chain": [c]}, "", "chain 'g'", "more than")
    # plain tasks know no {i}
    _raises(_job(_task("x_{i}")), "x_{i}", "id", "unknown placeholder '{i}'")


# ----------------------------------------------------------------------------- validation
def test_dependency_cycle_is_printed() -> None:
    m = _job(
        _task("a", depends_on=["b"]),
        _task("b", depends_on=["c"]),
        _task("c", depends_on=["a"]),
        _task("d"),
    )
    with pytest.raises(DependencyCycleError) as ei:
        parse_job(m, CELL)
    assert ei.value.cycle == ["a", "b", "c", "a"]
    assert "a -> b -> c -> a" in str(ei.value)
    assert ei.value.field == "depends_on"
    with pytest.raises(DependencyCycleError, match="x -> x"):
        parse_job(_job(_task("x", depends_on=["x"])), CELL)


def test_unknown_dependency_names_both_tasks() -> None:
    m = _job(_task("wheel_3"), _task("brush_3", depends_on=["whel_3"]))
    _raises(
        m, "brush_3", "depends_on[0]", "task 'brush_3' depends on unknown task 'whel_3'", "wheel_3"
    )


JOINTS_OK = [0.0, -1.0, 2.0, 0.0, 0.5, 0.0]


@pytest.mark.parametrize(
    ("task", "task_id", "field", "words"),
    [
        (_task("a", robots=["r1", "r3"]), "a", "robots[1]", ["unknown robot 'r3'", "r1, r2"]),
        (_task("a", robots=[]), "a", "robots", ["no robot"]),
        (_task("a", robots="r1"), "a", "robots", ["expected a list"]),
        (_task("a", subtasks=[]), "a", "subtasks", ["at least one sub-task"]),
        ({"id": "a"}, "a", "subtasks", ["at least one sub-task"]),
        ({"subtasks": []}, "tasks[0]", "id", ["missing task id"]),
        (_task("a b"), "a b", "id", ["not a valid task id"]),
        (_task("a", depends_on="b"), "a", "depends_on", ["expected a list"]),
        (_task("a", depnds_on=["b"]), "a", "depnds_on", ["did you mean 'depends_on'"]),
        (
            _task("a", subtasks=[{"type": "Idle", "duration_s": "abc"}]),
            "a",
            "subtasks[0].duration_s",
            ["expected a number"],
        ),
        (
            _task("a", subtasks=[{"type": "Idle", "duration_s": True}]),
            "a",
            "subtasks[0].duration_s",
            ["expected a number"],
        ),
        (
            _task("a", subtasks=[{"type": "Idle", "duration_s": float("nan")}]),
            "a",
            "subtasks[0].duration_s",
            ["NaN"],
        ),
        (
            _task("a", subtasks=[{"type": "Idle", "duration_s": float("inf")}]),
            "a",
            "subtasks[0].duration_s",
            ["infinite"],
        ),
        (
            _task("a", subtasks=[{"type": "Idle", "duration_s": -1.0}]),
            "a",
            "subtasks[0].duration_s",
            [">= 0"],
        ),
        (
            _task("a", subtasks=[{"type": "Idle"}]),
            "a",
            "subtasks[0].duration_s",
            ["needs duration_s"],
        ),
        (
            _task("a", subtasks=[{"type": "Jump"}]),
            "a",
            "subtasks[0].type",
            ["unknown sub-task type 'Jump'"],
        ),
        (
            _task("a", subtasks=[{"duration_s": 1}]),
            "a",
            "subtasks[0].type",
            ["missing sub-task type"],
        ),
        (_task("a", subtasks=[{"type": "RM"}]), "a", "subtasks[0].goal", ["needs goal"]),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"joints": JOINTS_OK}, "speed": 1.5}]),
            "a",
            "subtasks[0].speed",
            ["<= 1"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"joints": JOINTS_OK}, "speed": 0}]),
            "a",
            "subtasks[0].speed",
            ["> 0"],
        ),
        (
            _task(
                "a",
                subtasks=[
                    {
                        "type": "NMA",
                        "action": "grasp",
                        "duration_s": 1,
                        "goal": {"station": "feeder"},
                    }
                ],
            ),
            "a",
            "subtasks[0].goal",
            ["not used by an NMA sub-task"],
        ),
        (
            _task("a", subtasks=[{"type": "NMA", "duration_s": 1}]),
            "a",
            "subtasks[0].action",
            ["needs action"],
        ),
        (
            _task(
                "a",
                subtasks=[
                    {
                        "type": "NMA",
                        "action": "x",
                        "duration_s": 1,
                        "outcomes": ["ok", "bad"],
                        "simulated_outcome": "meh",
                    }
                ],
            ),
            "a",
            "subtasks[0].simulated_outcome",
            ["not one of the declared outcomes"],
        ),
        (
            _task("a", subtasks=[{"type": "NRM", "speed": 0.5}]),
            "a",
            "subtasks[0]",
            ["exactly one of to, waypoints"],
        ),
        (
            _task(
                "a",
                subtasks=[
                    {"type": "NRM", "to": {"station": "feeder"}, "poses": [{"station": "feeder"}]}
                ],
            ),
            "a",
            "subtasks[0]",
            ["exactly one of", "got to, poses"],
        ),
        (
            _task("a", subtasks=[{"type": "NRM", "to": {"joints": JOINTS_OK}}]),
            "a",
            "subtasks[0].to",
            ["use waypoints for joints"],
        ),
        (
            _task(
                "a",
                subtasks=[{"type": "RM", "goal": {"station": "feeder", "offset_z": float("nan")}}],
            ),
            "a",
            "subtasks[0].goal.offset_z",
            ["NaN"],
        ),
        (
            _task(
                "a", subtasks=[{"type": "RM", "goal": {"joints": [0.0, float("inf"), 0, 0, 0, 0]}}]
            ),
            "a",
            "subtasks[0].goal.joints[1]",
            ["infinite"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"joints": [0.0, 0.0]}}]),
            "a",
            "subtasks[0].goal.joints",
            ["expected 6 joint values"],
        ),
        (
            _task(
                "a", subtasks=[{"type": "RM", "goal": {"joints": JOINTS_OK, "station": "feeder"}}]
            ),
            "a",
            "subtasks[0].goal",
            ["exactly one of", "joints and station"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"xyz": [0.3, 0, 0.3]}}]),
            "a",
            "subtasks[0].goal",
            ["rpy"],
        ),
        (
            _task(
                "a",
                subtasks=[
                    {
                        "type": "RM",
                        "goal": {"tool_in_world": np.diag([2.0, 1.0, 1.0, 1.0]).tolist()},
                    }
                ],
            ),
            "a",
            "subtasks[0].goal",
            ["not a rotation"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"joints": JOINTS_OK, "offset_z": 0.1}}]),
            "a",
            "subtasks[0].goal.offset_z",
            ["station goals only"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"station": "fedder"}}]),
            "a",
            "subtasks[0].goal.station",
            ["unknown station 'fedder'", "did you mean 'feeder'"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"station": "grinder_{robot}"}}]),
            "a",
            "subtasks[0].goal.station",
            ["unknown station 'grinder_r1'", "from 'grinder_{robot}' for robot 'r1'"],
        ),
        (
            _task(
                "a",
                subtasks=[
                    {"type": "NRM", "poses": [{"station": "feeder"}, {"station": "nowhere"}]}
                ],
            ),
            "a",
            "subtasks[0].poses[1].station",
            ["unknown station 'nowhere'"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"joints_deg": [0, 60, 0, 0, 0, 0]}}]),
            "a",
            "subtasks[0].goal.joints",
            ["joint 2 = 1.0472 rad is outside its limits", "robot 'r1'"],
        ),
        (
            _task(
                "a",
                robots=["r2"],
                subtasks=[
                    {"type": "NRM", "waypoints_deg": [[0, 0, 0, 0, 0, 0], [0, 0, -40, 0, 0, 0]]}
                ],
            ),
            "a",
            "subtasks[0].waypoints[1]",
            ["joint 3", "outside its limits", "robot 'r2'"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"station": "far"}}]),
            "a",
            "subtasks[0].goal",
            ["station 'far' is not reachable by robot 'r1'"],
        ),
        (
            _task("a", subtasks=[{"type": "RM", "goal": {"xyz": [2.0, 0, 0.3], "rpy": [0, 0, 0]}}]),
            "a",
            "subtasks[0].goal",
            ["pose is not reachable by robot 'r1'"],
        ),
        (
            _task("a", subtasks=[{"type": "NRM", "to": {"station": "far"}}]),
            "a",
            "subtasks[0].to",
            ["not reachable"],
        ),
        (
            _task(
                "a",
                subtasks=[
                    {"type": "Idle", "duration_s": 1, "bundle": "x"},
                    {"type": "Idle", "duration_s": 1},
                    {"type": "Idle", "duration_s": 1, "bundle": "x"},
                ],
            ),
            "a",
            "subtasks[2].bundle",
            ["split"],
        ),
        (
            _task(
                "a",
                subtasks=[
                    {"type": "NMA", "action": "x", "duration_s": 1, "swept": [{"type": "cube"}]}
                ],
            ),
            "a",
            "subtasks[0].swept[0].type",
            ["sphere' or 'capsule"],
        ),
        (
            _task("a", wait_event="part_1_arived"),
            "a",
            "wait_event",
            ["undeclared event 'part_1_arived'"],
        ),
        (_task("a", priority=1.5), "a", "priority", ["expected an integer"]),
        (_task("a", description="x" * (MAX_STRING + 1)), "a", "description", ["longer than"]),
        (
            _task("a", subtasks=[{"type": b"Idle", "duration_s": 1}]),
            "a",
            "subtasks[0].type",
            ["expected a string, got bytes"],
        ),
    ],
)
def test_task_errors_name_task_and_field(
    task: dict[str, Any], task_id: str, field: str, words: list[str]
) -> None:
    _raises(_job(task, events=[{"name": "part_1_arrived"}]), task_id, field, *words)


def test_graph_errors() -> None:
    _raises(_job(_task("a"), _task("a")), "a", "id", "duplicate")
    _raises(_job(_task("a", depends_on=["b", "b"]), _task("b")), "a", "depends_on[1]", "twice")
    _raises(
        _job(_task("a"), _task("b", same_robot_as="a")),
        "b",
        "same_robot_as",
        "must be an earlier task",
    )
    _raises(
        _job(_task("a"), _task("b", same_robot_as="zz", depends_on=["a"])),
        "b",
        "same_robot_as",
        "unknown task 'zz'",
    )
    _raises(
        _job(_task("a"), _task("b", depends_on=["a"], same_robot_as="a", robots=["r1"])),
        "b",
        "robots",
        "may be r2",
    )
    insp = _task(
        "i",
        subtasks=[
            {"type": "NMA", "action": "inspect", "duration_s": 1, "outcomes": ["pass", "reject"]}
        ],
    )
    _raises(
        _job(insp, _task("w", run_if={"task": "i", "outcome": "rejct"})),
        "w",
        "run_if.outcome",
        "declared: pass, reject",
    )
    _raises(
        _job(_task("i"), _task("w", run_if={"task": "i", "outcome": "x"})),
        "w",
        "run_if.task",
        "no sub-task with outcomes",
    )
    _raises(_job(_task("w", run_if={"task": "i"})), "w", "run_if.outcome", "needs task and outcome")
    # run_if.task becomes a dependency
    job = parse_job(_job(insp, _task("w", run_if={"task": "i", "outcome": "pass"})), CELL)
    assert job.task("w").depends_on == ("i",)


def test_job_level_errors() -> None:
    _raises({"job": {"name": "x"}}, "", "tasks", "no tasks")
    _raises({"tasks": [], "jobs": {}}, "", "jobs", "did you mean 'job'")
    _raises({"tasks": [_task(f"t{k}") for k in range(MAX_TASKS + 1)]}, "", "tasks", "too many")
    _raises(
        {"tasks": [_task("a")], "events": [{"name": "e"}, {"name": "e"}]},
        "",
        "events[1]",
        "declared twice",
    )
    _raises(
        {"tasks": [_task("a")], "events": [{"name": "e", "at_s": -1}]}, "", "events[0].at_s", ">= 0"
    )
    _raises(
        {"tasks": [_task("a")], "parameters": {"x": [1, 2]}},
        "",
        "parameters.x",
        "number, string or bool",
    )
    _raises({1: "x", "tasks": [_task("a")]}, "", "", "keys must be strings")  # type: ignore[dict-item]
    with pytest.raises(JobSpecError, match="expected a table"):
        parse_job(["not", "a", "map"], CELL)  # type: ignore[arg-type]


def test_load_job_file_errors(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[job\nname = 1")
    with pytest.raises(JobSpecError, match="bad.toml: not valid TOML"):
        load_job(p, CELL)
    with pytest.raises(JobSpecError, match="cannot read"):
        load_job(tmp_path / "missing.toml", CELL)


def test_reachability_can_be_skipped_and_is_cached() -> None:
    m = _job(_task("a", subtasks=[{"type": "RM", "goal": {"station": "far"}}]))
    parse_job(m, CellNoReach())  # is_reachable = None: not checked
    cell = FakeCell()
    job = load_job(JOBS / "deburr_6.toml", cell)
    n_goals = sum(
        len(t.robots)
        * sum(
            1
            for s in t.subtasks
            for _ in ((s.goal,) if s.goal else s.path.goals() if s.path else ())
        )
        for t in job.tasks
    )
    assert 0 < cell.reach_calls < n_goals  # identical (robot, goal) pairs are checked once


# ----------------------------------------------------------------------------- hostile input
def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _leaves(v, (*path, k))]
    if isinstance(obj, list):
        return [p for k, v in enumerate(obj) for p in _leaves(v, (*path, k))]
    return [path]


_RAW2 = tomllib.loads((JOBS / "deburr_2.toml").read_text())
_LEAVES = _leaves(_RAW2)
_JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([10**400, -(10**5000)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=300),
    st.binary(max_size=8),
    st.lists(st.integers(), max_size=5),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(idx=st.integers(min_value=0, max_value=len(_LEAVES) - 1), junk=_JUNK)
def test_corrupted_jobs_raise_only_jobspec_errors(idx: int, junk: Any) -> None:
    raw = copy.deepcopy(_RAW2)
    *head, last = _LEAVES[idx]
    node = raw
    for k in head:
        node = node[k]
    node[last] = junk
    try:
        job = parse_job(raw, CELL)
    except JobSpecError as e:
        assert str(e)
    else:
        assert isinstance(job, JobSpec)


def test_job_wide_budgets() -> None:
    from multiflex_core.tasks import MAX_TOTAL_WAYPOINTS, MAX_WAYPOINTS

    wps = [[0.0] * 6] * MAX_WAYPOINTS
    n = MAX_TOTAL_WAYPOINTS // MAX_WAYPOINTS + 1
    tasks = [_task(f"t{k}", subtasks=[{"type": "NRM", "waypoints": wps}]) for k in range(n)]
    _raises({"tasks": tasks}, "", "subtasks", "too many path points")
    tasks = [_task(f"t{k}", depends_on=[f"t{j}" for j in range(k)]) for k in range(460)]
    _raises({"tasks": tasks}, "", "depends_on", "too many dependencies")


def test_huge_integers_are_rejected_cleanly() -> None:
    t = _task("a", subtasks=[{"type": "RM", "goal": {"joints": [10**400, 0, 0, 0, 0, 0]}}])
    _raises(_job(t), "a", "subtasks[0].goal.joints[0]", "too large")
    _raises(
        _job(_task("a", subtasks=[{"type": "Idle", "duration_s": 10**400}])),
        "a",
        "subtasks[0].duration_s",
        "too large",
    )


def test_job_file_functions_stay_importable_from_tasks() -> None:
    """The parser moved to multiflex_core.job_file; the old import path is the same object."""
    from multiflex_core import job_file

    for name in ("parse_job", "load_job", "job_to_mapping"):
        assert getattr(tasks, name) is getattr(job_file, name)
    with pytest.raises(AttributeError):
        _ = tasks.no_such_name  # type: ignore[attr-defined]
