"""Liveness: every job completes or fails specific tasks with reasons, within a bound.

Each scenario reproduces a failure seen on purpose-written cells / jobs (issue 11 items 1-5,
issue 10 item 3), in lockstep virtual time through :class:`multiflex_core.sim.Simulation`,
plus unit tests of the Motion Coordinator's ladder on point robots.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from multiflex_core.cell import CellInfoView, load_cell
from multiflex_core.coordinator import (
    CoordinatorConfig,
    MotionCoordinator,
    MotionRequest,
    WaitReason,
)
from multiflex_core.sim import SimConfig, Simulation, build_global_planners
from multiflex_core.task_planner import TaskPlanner, TaskState
from multiflex_core.tasks import SubtaskType, parse_job

ROOT = Path(__file__).resolve().parents[2]
CELL = ROOT / "deploy" / "cells" / "deburr.toml"
CACHE = ROOT / ".cache" / "roadmaps"


@pytest.fixture(scope="module")
def cell():
    return load_cell(CELL)


@pytest.fixture(scope="module")
def planners(cell):
    models = {n: cell.build_robot(n) for n in cell.robot_names}
    return build_global_planners(cell, models, CACHE)


def _run(cell, planners, job_toml: str, **kw):
    for p in planners.values():
        p.robot.set_holding(False)
    job = parse_job(tomllib.loads(job_toml), CellInfoView(cell))
    sim = Simulation(cell, job, SimConfig(cache_dir=CACHE, **kw), planners=planners)
    return sim, sim.run().summary


def _accounted(s) -> bool:
    return s["completed_tasks"] + s["skipped_tasks"] + s["failed_tasks"] == s["total_tasks"]


# r1's goal lies on r2's side, inside r2's park body, and the other way round.
CROSSING_JOB = """
[job]
name = "crossing_goals"
[[tasks]]
id = "a"
robots = ["r1"]
subtasks = [
  { type = "RM", label = "over there", goal = { xyz = [0.15, 0.0, 0.40], rpy_deg = [180, 0, 0] } },
  { type = "Idle", duration_s = 0.5 },
]
[[tasks]]
id = "b"
robots = ["r2"]
subtasks = [
  { type = "RM", label = "over there", goal = { xyz = [-0.15, 0.0, 0.40], rpy_deg = [180, 0, 0] } },
  { type = "Idle", duration_s = 0.5 },
]
"""


@pytest.mark.slow
def test_crossing_goals_no_livelock(cell, planners):
    """Seen: the resolver 'parked' r2 at its park pose every 0.16 s for 300 s (livelock)."""
    sim, s = _run(cell, planners, CROSSING_JOB, max_time_s=120.0)
    assert s["completed_tasks"] == 2, (s["failures"], s.get("wait_log"))
    assert not s["deadlock"]
    assert s["cycle_time_s"] < 60.0
    # a parked robot is never 'parked' again as a resolution: few, real resolutions
    assert s["parks"] + s["clearing_moves"] <= 6, s
    assert s["deadlocks_resolved"] >= 1
    assert s["waits"] >= 1 and all(w["ended"] for w in s["wait_log"])
    assert s["clearance_violations"] == 0


# only r1 has work; its goal touches r2's park body (r2 idle at its park pose).
IDLE_BLOCKER_JOB = """
[job]
name = "idle_blocker"
[[tasks]]
id = "a"
robots = ["r1"]
subtasks = [
  { type = "RM", label = "next to r2", goal = { xyz = [0.15, 0.0, 0.40], rpy_deg = [180, 0, 0] } },
  { type = "Idle", duration_s = 0.5 },
  { type = "RM", label = "home", goal = { joints_deg = [0, -138, 208, 0, 110, 0] } },
]
"""


@pytest.mark.slow
def test_idle_robot_at_park_blocking_a_goal_is_moved(cell, planners):
    """Seen: an idle robot at its park pose blocked a goal for the whole run, unreported."""
    sim, s = _run(cell, planners, IDLE_BLOCKER_JOB, max_time_s=120.0)
    assert s["completed_tasks"] == 1, (s["failures"], s.get("wait_log"))
    assert not s["deadlock"]
    assert s["clearing_moves"] >= 1, "r2 is moved to a pose that clears r1's goal"
    assert s["waits"] >= 1
    w = s["wait_log"][0]
    assert w["robot"] == "r1" and w["waiting_for"] == ["r2"] and w["reason"] == "body"
    assert w["end_s"] >= w["start_s"] and w["ended"].startswith("dispatched")
    assert "clearing pose" in w["ended"]
    assert s["clearance_violations"] == 0


# r2 reaches "above feeder" while r1 stands in the way of its bundle; then r1 wants the
# feeder: a wait-for cycle, r2 (lower priority, waiting only briefly, so it is not yet
# ranked above r1 for fairness; not yet in its bundle) is parked. The bundle
# must re-enter through the approach, not run its 8 cm "down" line from the park pose.
RESUME_JOB = """
[job]
name = "resume_bundle"
[[tasks]]
id = "a"
robots = ["r1"]
subtasks = [
  { type = "RM", label = "beside feeder", goal = { xyz = [-0.22, 0.32, 0.10], rpy_deg = [180, 0, 0] } },
  { type = "Idle", duration_s = 2.2 },
  { type = "RM", label = "above feeder", goal = { station = "feeder", offset_z = 0.08 } },
]
[[tasks]]
id = "b"
robots = ["r2"]
subtasks = [
  { type = "Idle", duration_s = 2.0 },
  { type = "RM", label = "above feeder", goal = { station = "feeder", offset_z = 0.08 } },
  { type = "NRM", label = "down", bundle = "g", to = { station = "feeder" }, speed = 0.3, speed_mps = 0.25 },
  { type = "NMA", label = "grasp", bundle = "g", action = "grasp", duration_s = 0.5 },
  { type = "NRM", label = "up", bundle = "g", to = { station = "feeder", offset_z = 0.08 }, speed = 0.3, speed_mps = 0.25 },
]
"""


@pytest.mark.slow
def test_interrupted_bundle_reenters_through_its_approach(cell, planners):
    """Seen: r2, parked after its approach RM, ran the bundle's NRM 'down' from the park pose."""
    nrm_starts: list[float] = []
    state = {"was": False}

    sim = None

    def probe(t, sim_):
        st = sim_.planner._st["r2"]
        req = st.request
        act = sim_.planner.coordinator._slots["r2"].active
        now = (
            act is not None
            and act is req
            and req.kind == SubtaskType.NRM
            and req.subtask_index == 2
        )
        if now and not state["was"]:
            i = sim_.names.index("r2")
            nrm_starts.append(float(np.max(np.abs(sim_.plants[i].q - req.path[0]))))
        state["was"] = now

    for p in planners.values():
        p.robot.set_holding(False)
    job = parse_job(tomllib.loads(RESUME_JOB), CellInfoView(cell))
    sim = Simulation(cell, job, SimConfig(cache_dir=CACHE, max_time_s=120.0), planners=planners)
    s = sim.run(probe).summary
    assert s["completed_tasks"] == 2, (s["failures"], s.get("wait_log"))
    r2 = [e for e in s["timeline"] if e["robot"] == "r2" and e["type"] != "Wait"]
    parks = [k for k, e in enumerate(r2) if e["type"] == "Park"]
    assert parks, "the scenario parks r2 between its approach and its bundle"
    down = next(k for k, e in enumerate(r2) if e["label"] == "down")
    assert down > parks[0]
    # between the park and the bundle's first NRM: a reactive RM back to the bundle's entry
    between = r2[parks[-1] + 1 : down]
    assert any(e["type"] == "RM" for e in between), r2
    assert s["reentries"] >= 1
    # and the NRM starts where it was written from (within the resume tolerance + tracking)
    assert nrm_starts and max(nrm_starts) < 0.03, nrm_starts


def _feeder_tasks(n: int, idle_s: float = 0.3) -> str:
    out = ['[job]\nname = "feeder_fair"\n']
    for k in range(n):
        out.append(
            f"""
[[tasks]]
id = "f{k}"
robots = ["r1", "r2"]
subtasks = [
  {{ type = "RM", label = "above feeder", goal = {{ station = "feeder", offset_z = 0.08 }} }},
  {{ type = "Idle", duration_s = {idle_s} }},
]
"""
        )
    return "".join(out)


@pytest.mark.slow
def test_no_starvation_on_a_shared_station(cell, planners):
    """Seen: 16 independent feeder tasks, r1 (higher priority) did 15, r2 did 1: r1 kept
    taking new tasks at the feeder while r2 waited for it. Now r2 is served within about
    ``fair_wait_s`` (10 s) plus one task."""
    sim, s = _run(cell, planners, _feeder_tasks(16, idle_s=1.5), max_time_s=300.0)
    assert s["completed_tasks"] == 16, s["failures"]
    done = {r: v["tasks_done"] for r, v in s["per_robot"].items()}
    assert min(done.values()) >= 3, done
    fair = sim.planner.coordinator.cfg.fair_wait_s
    longest = max(w["end_s"] - w["start_s"] for w in s["wait_log"])
    assert longest <= fair + 5.0, s["wait_log"]
    for r, v in s["per_robot"].items():
        assert 0.0 < v["utilisation"] <= 1.0, (r, v)


# ---------------------------------------------------------------------- goal check at start
UNREACHABLE_JOB = """
[job]
name = "unreachable"
[[tasks]]
id = "touch_feeder"
robots = ["r1", "r2"]
subtasks = [ { type = "RM", label = "on the feeder", goal = { station = "feeder", offset_z = -0.09 } } ]
[[tasks]]
id = "ok"
robots = ["r2"]
subtasks = [ { type = "RM", label = "above feeder", goal = { station = "feeder", offset_z = 0.08 } } ]
"""


@pytest.mark.slow
def test_unreachable_goals_fail_at_start_with_reasons(cell, planners):
    sim, s = _run(cell, planners, UNREACHABLE_JOB, max_time_s=60.0)
    failed = {f["task"]: f["reason"] for f in s["failed"]}
    assert set(failed) == {"touch_feeder"}, s["failed"]
    why = failed["touch_feeder"]
    assert "'touch_feeder'" in why and "sub-task 1" in why and "'feeder'" in why and "d_eq" in why
    assert "r1" in why and "r2" in why, "both allowed robots were rejected"
    assert len(s["goal_rejections"]) == 2
    assert s["completed_tasks"] == 1
    by_task = {f["task"]: f for f in sim.planner.failures if f["subtask"] == -1}
    assert by_task["touch_feeder"]["t_s"] == 0.0
    # nothing was handed to the local planner for the rejected goal
    assert not [e for e in s["timeline"] if e["task"] == "touch_feeder"]


@pytest.mark.slow
def test_liveness_bound_fails_what_is_left(cell, planners):
    from dataclasses import replace

    for p in planners.values():
        p.robot.set_holding(False)
    job = parse_job(tomllib.loads(_feeder_tasks(4)), CellInfoView(cell))
    sim = Simulation(cell, job, SimConfig(cache_dir=CACHE, max_time_s=60.0), planners=planners)
    sim.planner.cfg = replace(sim.planner.cfg, liveness_bound_s=3.0)
    sim.planner.liveness_bound_s = 3.0
    s = sim.run().summary
    assert sim.planner.complete and not s["deadlock"]
    assert s["liveness_bound_s"] == 3.0 and s["liveness_exceeded"]
    assert s["failed_tasks"] >= 1
    assert all("liveness bound" in f["reason"] for f in s["failed"])
    assert s["cycle_time_s"] < 5.0
    assert all(w["end_s"] is not None and w["ended"] for w in s["wait_log"])


# ---------------------------------------------------------------------- unit: the ladder
class PointRobot:
    def __init__(self, name: str) -> None:
        self.name = name
        self.capsule_radius = np.array([0.05])
        self.capsule_active = np.array([True])
        self.fixed_capsules = np.array([False])
        self.n_capsules = 1

    def capsules(self, q):
        p = np.asarray(q, dtype=float)[:3]
        return np.stack([p, p])[None]

    def max_point_speed_bound(self):
        return np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])


class _Roadmap:
    def __init__(self, q):
        self.q = np.asarray(q, dtype=float)


class FakePlanner:
    def __init__(self, vertices=()):
        self.calls = 0
        if len(vertices):
            self.roadmap = _Roadmap(vertices)

    def plan(self, q0, q1, occupied):
        from dataclasses import dataclass

        from multiflex_core.roadmap import PlanStatus

        @dataclass
        class R:
            status: PlanStatus
            path: np.ndarray

        self.calls += 1
        return R(PlanStatus.OK, np.vstack([q0, q1]))


def _q(x, y=0.0, z=0.0):
    return np.array([x, y, z, 0.0, 0.0, 0.0])


def _make(vertices_b=(), **cfg):
    from multiflex_core.voxels import VoxelGrid, path_samples, rasterize_capsules

    grid = VoxelGrid(
        origin=np.array([-1.0, -1.0, -1.0]), shape=np.array([50, 50, 50]), resolution=0.04
    )

    def swept(model, path, extra):
        Q = path_samples(np.atleast_2d(path), model.max_point_speed_bound(), grid.resolution)
        caps = np.concatenate([model.capsules(q) for q in Q])
        return rasterize_capsules(
            grid, caps, np.repeat(model.capsule_radius, Q.shape[0]), extra + grid.resolution / 2
        )

    models = {"a": PointRobot("a"), "b": PointRobot("b")}
    planners = {"a": FakePlanner(), "b": FakePlanner(vertices_b)}
    park = {"a": _q(-0.6), "b": _q(0.6)}
    mc = MotionCoordinator(
        models, planners, grid, {"a": 2, "b": 1}, park, swept, CoordinatorConfig(**cfg)
    )
    mc.observe("a", _q(-0.6))
    mc.observe("b", _q(0.6))
    return mc


def _rm(robot, goal, task="t", idx=0):
    return MotionRequest(
        robot=robot, task_id=task, subtask_index=idx, kind=SubtaskType.RM, q_goal=goal
    )


def test_parking_a_parked_robot_is_not_a_resolution():
    """b idles at its park pose, a's goal is there: b must go elsewhere, not 'park' again."""
    mc = _make(vertices_b=[_q(0.6), _q(0.3, 0.5), _q(0.9, -0.6)])
    mc.request(_rm("a", _q(0.62)))
    sent = []
    for k in range(12):
        rep = mc.cycle(t=0.04 * k)
        sent += [c for c in rep.commands if c.robot == "b" and c.park]
        if sent:
            break
    assert sent, "b is moved"
    assert np.allclose(sent[0].path[-1], _q(0.3, 0.5)), "to the nearest clearing pose"
    assert mc.stats["parks"] == 0 and mc.stats["clearing_moves"] == 1


def test_no_clearing_pose_escalates_to_a_handoff():
    mc = _make(max_resolutions=3, wait_timeout_s=2.0)  # b has no roadmap: nowhere to go
    mc.request(_rm("a", _q(0.62)))
    handoffs = []
    for k in range(80):
        rep = mc.cycle(t=0.04 * k)
        handoffs += rep.handoffs
        if handoffs:
            break
    assert handoffs and handoffs[0][0] == "a"
    assert "waited" in handoffs[0][3] and "b" in handoffs[0][3]
    assert mc.waiting("a") is None and not mc.has_pending("a")
    assert mc.stats["escalations"] == 1


def test_resumption_rule_reenters_before_a_displaced_nrm():
    mc = _make()
    path = np.array([_q(-0.3), _q(-0.3, 0.2)])
    # a is held (waits) on b's reservation first: it is displaced from where it was resolved
    mc.observe("a", _q(-0.3))
    mc.request(_rm("b", _q(-0.3, 0.35), task="tb"))
    mc.cycle(t=0.0)
    mc.request(
        MotionRequest(
            "a",
            "ta",
            1,
            SubtaskType.NRM,
            path=path,
            bundle="x",
            bundle_start=True,
            volume_path=path,
        )
    )
    rep = mc.cycle(t=0.04)
    assert [w.robot for w in rep.waits] == ["a"]
    # b's motion ends far away; a has meanwhile been pushed 5 cm off its start pose
    mc.observe("b", _q(0.6))
    mc.complete("b", mc._slots["b"].active_seq)
    mc.observe("a", _q(-0.35))
    rep = mc.cycle(t=0.08)
    moves = [c for c in rep.commands if c.robot == "a" and not c.waiting]
    assert moves and moves[0].kind == SubtaskType.RM and moves[0].reactive
    assert np.allclose(moves[0].path[-1], path[0])
    assert mc.active("a").reentry
    mc.observe("a", path[0])
    done = mc.complete("a", moves[0].seq)
    assert done is not None and done.reentry
    rep = mc.cycle(t=0.12)
    moves = [c for c in rep.commands if c.robot == "a" and not c.waiting]
    assert moves and moves[0].kind == SubtaskType.NRM and not moves[0].reactive


def test_a_long_waiting_robot_goes_first():
    mc = _make(fair_wait_s=2.0)
    mc.observe("a", _q(-0.4))
    mc.observe("b", _q(0.4))
    mc.request(_rm("a", _q(0.0), task="a1"))
    rep = mc.cycle(t=0.0)
    a_seq = [c for c in rep.commands if c.robot == "a" and not c.waiting][0].seq
    mc.request(_rm("b", _q(0.02), task="b1"))
    for k in range(1, 80):  # b waits 3 s for a's reservation
        rep = mc.cycle(t=0.04 * k)
    assert mc.waiting("b") is not None and mc.waiting("b").reason == WaitReason.RESERVED
    mc.complete("a", a_seq)  # a done; its next request wants the same place
    mc.observe("a", _q(-0.4))
    mc.request(_rm("a", _q(0.0), task="a2"))
    rep = mc.cycle(t=3.3)
    assert [c.robot for c in rep.commands if not c.waiting] == ["b"], "b waited longest"
    assert [w.robot for w in rep.waits] == ["a"]


def test_task_planner_give_back_and_disallow(cell):
    job = parse_job(tomllib.loads(_feeder_tasks(2)), CellInfoView(cell))
    tp = TaskPlanner(job, ["r1", "r2"])
    a = tp.next_tasks(["r1"], 0.0)
    assert a[0].task_id == "f0"
    assert tp.give_back("r1", "f0", "blocked", 1.0)
    assert tp.state("f0") is TaskState.READY and tp.allowed("f0") == frozenset({"r2"})
    got = tp.next_tasks(["r1", "r2"], 1.0)
    assert {(x.robot, x.task_id) for x in got} == {("r1", "f1"), ("r2", "f0")}
    tp2 = TaskPlanner(job, ["r1", "r2"])
    assert not tp2.disallow("f1", "r1", "unreachable")
    assert tp2.disallow("f1", "r2", "unreachable")
    assert tp2.state("f1") is TaskState.FAILED and tp2.reason("f1") == "unreachable"


# ---------------------------------------------------------------------- standoff monitor
STANDOFF_JOB = """
[job]
name = "standoff"
[[tasks]]
id = "a"
robots = ["r1"]
subtasks = [ { type = "RM", label = "above camera", goal = { station = "camera_r1", offset_z = 0.08 } } ]
"""


@pytest.mark.slow
def test_standoff_is_detected_resolved_by_yielding_then_fails_bounded(cell, planners):
    """No progress towards the RM goal near another robot: the lower-priority robot yields;
    after ``max_standoff_retries`` the stuck sub-task fails with a reason (no endless hold)."""
    for p in planners.values():
        p.robot.set_holding(False)
    job = parse_job(tomllib.loads(STANDOFF_JOB), CellInfoView(cell))
    sim = Simulation(cell, job, SimConfig(cache_dir=CACHE), planners=planners)
    cp = sim.planner
    m2 = cell.build_robot("r2")
    from multiflex_core.geometry import rpy_to_matrix

    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(np.pi, 0.0, 0.0)
    T[:3, 3] = [-0.15, 0.0, 0.40]  # r2 leans over into r1's side, right next to r1's home
    q2 = np.asarray(m2.ik(T, cell.robot("r2").home_q()).q)
    q1 = cell.robot("r1").home_q()
    t = 0.0
    cmds = []
    r2_moves = []
    home2 = cell.robot("r2").home_q()
    dispatched = False
    while t < 20.0 and not cp.complete:
        cp.observe("r1", q1, False)  # r1 never makes progress (a reactive standoff) ...
        cp.observe("r2", q2 if dispatched else home2, False)  # ... once r2 leaned in
        out = cp.cycle(t)
        cmds += out
        dispatched = dispatched or any(c.robot == "r1" and not c.waiting for c in out)
        for c in out:
            if c.robot == "r2" and c.park:
                r2_moves.append((t, c))
                cp.on_done("r2", c.seq, t + 0.04)  # r2 "arrives" but is still measured at q2
        t += 0.04
    s = cp.summary(t)
    assert any(c.robot == "r1" and not c.waiting and not c.park for c in cmds), (
        "r1's RM was dispatched"
    )
    assert s["standoffs_detected"] == 3, s
    assert len(r2_moves) >= 1, "the lower-priority robot yields"
    assert s["standoffs_unresolved"] == 1 and s["standoffs_resolved"] == 0
    assert cp.complete and s["failed_tasks"] == 1
    why = s["failed"][0]["reason"]
    assert "standoff with 'r2'" in why and "above camera" in why
    assert 9.0 <= cp.failures[0]["t_s"] <= 10.0, "three standoff periods of 3 s"


# ---------------------------------------------------------------------- a three-robot cell
def _tri_cell_toml() -> str:
    """The deburring cell plus a third Viper 650 (r3, lowest priority) behind the wheel,
    facing the feeder; 1500-vertex roadmaps to keep the (cached) build short."""
    s = CELL.read_text()
    desc = (ROOT / "deploy" / "robots" / "viper650.toml").as_posix()
    s = s.replace('name = "deburr"', 'name = "tri_liveness"', 1)
    s = s.replace('description = "../robots/viper650.toml"', f'description = "{desc}"')
    r3 = f"""
[[robots]]
name = "r3"
description = "{desc}"
base_xyz = [0.0, -0.78, 0.0]
base_rpy_deg = [0, 0, 90]
home_deg = [0, -138, 208, 0, 110, 0]
udp_port = 47103
priority = 0
"""
    s = s.replace("# ---- static objects", r3 + "\n# ---- static objects", 1)
    return s.replace("n_vertices = 3000", "n_vertices = 1500")


# r1's goal configuration comes within a few cm of idle r3's shoulder at its park pose;
# r2 has work of its own at the feeder; r3 has no task at all.
TRI_JOB = """
[job]
name = "tri_idle_blocker"
[[tasks]]
id = "reach"
robots = ["r1"]
subtasks = [
  { type = "RM", label = "near r3", goal = { xyz = [-0.22, -0.52, 0.30], rpy_deg = [180, 0, 0] } },
  { type = "Idle", duration_s = 0.5 },
  { type = "RM", label = "home", goal = { joints_deg = [0, -138, 208, 0, 110, 0] } },
]
[[tasks]]
id = "feed_1"
robots = ["r2"]
subtasks = [
  { type = "RM", label = "above feeder", goal = { station = "feeder", offset_z = 0.08 } },
  { type = "Idle", duration_s = 0.5 },
]
[[tasks]]
id = "feed_2"
robots = ["r2"]
depends_on = ["feed_1"]
subtasks = [
  { type = "RM", label = "above discard", goal = { station = "discard", offset_z = 0.08 } },
  { type = "Idle", duration_s = 0.5 },
]
"""


@pytest.mark.slow
def test_three_robots_idle_robot_at_park_is_moved_and_every_wait_reported(tmp_path):
    """Seen: an idle robot's shoulder ~5 cm from another robot's goal: a wait for the whole
    run, 0 deadlocks, 0 waits, an empty timeline."""
    path = tmp_path / "tri.toml"
    path.write_text(_tri_cell_toml())
    tri = load_cell(path)
    models = {n: tri.build_robot(n) for n in tri.robot_names}
    pl = build_global_planners(tri, models, CACHE)
    job = parse_job(tomllib.loads(TRI_JOB), CellInfoView(tri))
    s = Simulation(tri, job, SimConfig(cache_dir=CACHE, max_time_s=90.0), planners=pl).run().summary
    assert s["completed_tasks"] == 3, (s["failures"], s.get("wait_log"))
    assert not s["deadlock"]
    waits = [w for w in s["wait_log"] if w["robot"] == "r1"]
    assert waits and "r3" in waits[0]["waiting_for"], s.get("wait_log")
    assert all(w["end_s"] is not None and w["ended"] for w in s["wait_log"])
    assert s["clearing_moves"] >= 1
    assert s["timeline"] and s["waits"] == len(s["wait_log"])
    assert s["clearance_violations"] == 0


def test_unresolvable_deadlock_escalates_the_lowest_priority_robot():
    """Both goals lie at the other robot's park pose and neither robot has anywhere to go:
    the old resolver 'parked' b (already parked) for ever; now b's request is taken off
    (hand-off / fail) after max_resolutions detections, and a goes."""
    mc = _make(max_resolutions=3)
    mc.request(_rm("a", _q(0.6), task="ta"))
    mc.request(_rm("b", _q(-0.6), task="tb"))
    handoffs, parks = [], []
    for k in range(200):
        rep = mc.cycle(t=0.04 * k)
        handoffs += rep.handoffs
        parks += rep.parked
        if handoffs:
            break
    assert not parks, "parking a parked robot is not a resolution"
    assert handoffs and handoffs[0][:2] == ("b", "tb")
    assert "no robot of the cycle can move" in handoffs[0][3]
    assert mc.stats["deadlocks"] >= 3 and mc.stats["deadlocks_resolved"] == 0
    assert 2.0 <= 0.04 * k <= 4.0, "three real searches, 1 s apart (failed searches back off)"
    mc.observe("b", _q(0.9, 0.5))  # b is taken elsewhere (another task / operator)
    rep = mc.cycle(t=0.04 * k + 0.04)
    assert [c.robot for c in rep.commands if not c.waiting] == ["a"]


HANDOFF_JOB = """
[job]
name = "handoff"
[[tasks]]
id = "busy"
robots = ["r1"]
subtasks = [
  { type = "RM", label = "above feeder", goal = { station = "feeder", offset_z = 0.08 } },
  { type = "Idle", duration_s = 5.0 },
]
[[tasks]]
id = "f0"
robots = ["r2", "r1"]
subtasks = [
  { type = "RM", label = "above feeder", goal = { station = "feeder", offset_z = 0.08 } },
  { type = "Idle", duration_s = 0.3 },
]
"""


@pytest.mark.slow
def test_wait_timeout_hands_the_task_to_another_allowed_robot(cell, planners):
    from dataclasses import replace

    for p in planners.values():
        p.robot.set_holding(False)
    job = parse_job(tomllib.loads(HANDOFF_JOB), CellInfoView(cell))
    sim = Simulation(cell, job, SimConfig(cache_dir=CACHE, max_time_s=60.0), planners=planners)
    co = sim.planner.coordinator
    co.cfg = replace(co.cfg, wait_timeout_s=1.0)
    s = sim.run().summary
    assert s["completed_tasks"] == 2, (s["failures"], s["wait_log"])
    assert s["escalations"] == 1 and len(s["handoffs"]) == 1
    h = s["handoffs"][0]
    assert h["robot"] == "r2" and h["task"] == "f0" and "waited" in h["reason"]
    assert sim.planner.task_planner.robot_of("f0") == "r1"
    w = [w for w in s["wait_log"] if w["robot"] == "r2"][0]
    assert w["ended"].startswith("timed out") and "given back" in w["ended"]
    assert s["per_robot"]["r1"]["tasks_done"] == 2 and s["per_robot"]["r2"]["tasks_done"] == 0


def test_a_re_entering_robot_keeps_its_request_volume_against_lower_priority_robots():
    """Seen (job-tri-16ms-967): a robot parked out of a higher-priority robot's way came back
    during that robot's re-entry RM (only the re-entry goal was protected) and blocked its
    bundle again; the two were parked in turn. Now the volume of the request a re-entry
    leads to counts as the re-entering robot's pending volume (rule 2)."""
    mc = _make()
    nrm = MotionRequest(
        robot="a", task_id="ta", subtask_index=1, kind=SubtaskType.NRM,
        path=np.stack([_q(-0.2), _q(-0.1), _q(0.0)]),
    )  # fmt: skip
    mc.request(nrm, requeued=True)  # displaced since queued: re-entry first
    rep = mc.cycle(t=0.0)
    cmd_a = [c for c in rep.commands if c.robot == "a"]
    assert cmd_a and cmd_a[0].kind == SubtaskType.RM  # the re-entry RM to the NRM's start
    assert mc.active("a") is not None and mc.active("a").reentry
    mc.request(_rm("b", _q(0.02), task="tb"))  # b's goal lies on a's NRM line, not at -0.2
    rep = mc.cycle(t=0.04)
    assert not [c for c in rep.commands if c.robot == "b" and not c.waiting]
    w = mc.waiting("b")
    assert w is not None and w.reason == WaitReason.GOAL_OVERLAP and w.waiting_for == ("a",)


def test_a_blocker_with_only_a_slow_clearing_path_lets_the_waiter_retreat_first():
    """Seen (job-tri-16ms-67): an idle robot's only clearing paths were long roadmap detours
    around the waiting robot (18 vertices, 51 rad, 14 s). A clearing move longer than
    ``quick_clear_s`` is not taken at once: the waiting robot retreats to its park pose
    first, and the blocker clears once it has gone."""
    mc = _make(vertices_b=[_q(-0.5, 0.8)], quick_clear_s=1.0)  # 1.1 (1 rad/s): slow
    mc.observe("a", _q(-0.3))
    mc.request(_rm("a", _q(0.62), task="ta"))  # a's goal lies in b's (idle, parked) body
    order = []
    for k in range(40):
        rep = mc.cycle(t=0.04 * k)
        for c in rep.commands:
            if c.park:
                order.append(c.robot)
                mc.observe(c.robot, c.path[-1])  # arrives at once
                mc.complete(c.robot, c.seq)
        if "b" in order:
            break
    assert order[:2] == ["a", "b"], order  # a retreats, then b clears
    assert mc.stats["clearing_moves"] == 1
