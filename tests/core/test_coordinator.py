"""Motion Coordinator rules on point robots: reservations, Wait, bundles, deadlock."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from multiflex_core.coordinator import (
    CoordinatorConfig,
    MotionCoordinator,
    MotionRequest,
    WaitReason,
    _find_cycles,
)
from multiflex_core.roadmap import PlanStatus
from multiflex_core.tasks import SubtaskType
from multiflex_core.voxels import VoxelGrid, path_samples, rasterize_capsules


class PointRobot:
    """A 'robot' that is one sphere of radius 0.05 at (q0, q1, q2)."""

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


@dataclass
class FakePlan:
    status: PlanStatus
    path: np.ndarray


@dataclass
class FakePlanner:
    grid: VoxelGrid
    fail: bool = False
    calls: list = field(default_factory=list)

    def plan(self, q0, q1, occupied):
        self.calls.append(occupied.copy())
        if self.fail:
            return FakePlan(PlanStatus.NO_PATH, np.zeros((0, 6)))
        return FakePlan(PlanStatus.OK, np.vstack([q0, q1]))


GRID = VoxelGrid(origin=np.array([-1.0, -1.0, -1.0]), shape=np.array([50, 50, 50]), resolution=0.04)


def swept(model, path, extra):
    Q = path_samples(np.atleast_2d(path), model.max_point_speed_bound(), GRID.resolution)
    caps = np.concatenate([model.capsules(q) for q in Q])
    return rasterize_capsules(GRID, caps, np.repeat(model.capsule_radius, Q.shape[0]), extra + GRID.resolution / 2)


def q(x, y=0.0, z=0.0):
    return np.array([x, y, z, 0.0, 0.0, 0.0])


def make(prio_a=2, prio_b=1, **cfg):
    models = {"a": PointRobot("a"), "b": PointRobot("b")}
    planners = {"a": FakePlanner(GRID), "b": FakePlanner(GRID)}
    park = {"a": q(-0.8), "b": q(0.8)}
    mc = MotionCoordinator(
        models, planners, GRID, {"a": prio_a, "b": prio_b}, park, swept, CoordinatorConfig(**cfg)
    )
    mc.observe("a", q(-0.6))
    mc.observe("b", q(0.6))
    return mc, planners


def rm(robot, goal, task="t", idx=0, **kw):
    return MotionRequest(robot=robot, task_id=task, subtask_index=idx, kind=SubtaskType.RM, q_goal=goal, **kw)


def test_overlapping_goals_lower_priority_waits_then_goes():
    mc, _ = make()
    mc.request(rm("a", q(0.0), task="ta"))
    mc.request(rm("b", q(0.02), task="tb"))
    rep = mc.cycle()
    moves = [c for c in rep.commands if not c.waiting]
    assert [c.robot for c in moves] == ["a"]
    assert [w.robot for w in rep.waits] == ["b"]
    assert rep.waits[0].reason == WaitReason.RESERVED
    assert rep.waits[0].waiting_for == ("a",)
    holds = [c for c in rep.commands if c.waiting]
    assert holds and holds[0].robot == "b" and holds[0].path.shape == (1, 6)
    # the reservation stays until a reaches its goal
    rep = mc.cycle()
    assert [w.robot for w in rep.waits] == ["b"]
    a_seq = moves[0].seq
    mc.observe("a", q(0.0))
    assert mc.complete("a", a_seq) is not None
    mc.observe("a", q(-0.6))  # a moved away again
    rep = mc.cycle()
    assert [c.robot for c in rep.commands if not c.waiting] == ["b"]
    assert mc.stats["waits"] == 1


def test_priority_order_decides_simultaneous_requests():
    mc, _ = make(prio_a=1, prio_b=5)
    mc.request(rm("a", q(0.0)))
    mc.request(rm("b", q(0.0)))
    rep = mc.cycle()
    assert [c.robot for c in rep.commands if not c.waiting] == ["b"]
    assert rep.waits[0].robot == "a"


def test_reservations_are_occupied_for_the_other_roadmap():
    mc, planners = make()
    path = np.array([q(0.6), q(0.0), q(-0.2)])
    mc.request(MotionRequest("b", "nrm", 0, SubtaskType.NRM, path=path))
    rep = mc.cycle()
    assert [c.robot for c in rep.commands] == ["b"]
    assert rep.commands[0].reactive is False
    res_b = mc.reservation("b")
    assert res_b is not None and res_b.any()
    # a's goal far from b's swept path: planned with b's reservation marked occupied
    mc.request(rm("a", q(-0.3, 0.5)))
    rep = mc.cycle()
    assert [c.robot for c in rep.commands if not c.waiting] == ["a"]
    occ = planners["a"].calls[-1]
    assert np.all(occ[res_b]), "every voxel b reserved is occupied for a's roadmap"


def test_goal_inside_nrm_swept_volume_waits_even_with_higher_priority():
    mc, _ = make(prio_a=9, prio_b=1)
    path = np.array([q(0.6), q(0.0), q(-0.2)])
    mc.request(MotionRequest("b", "nrm", 0, SubtaskType.NRM, path=path))
    mc.cycle()
    mc.request(rm("a", q(0.1)))
    rep = mc.cycle()
    assert [w.robot for w in rep.waits] == ["a"]
    assert rep.waits[0].reason == WaitReason.RESERVED


def test_bundle_reservation_not_preempted_until_bundle_end():
    mc, _ = make(prio_a=9, prio_b=1)
    vol = np.array([q(0.1), q(0.0)])
    b0 = MotionRequest("b", "pick", 1, SubtaskType.NRM, path=vol, bundle="b", bundle_start=True, volume_path=vol)
    mc.request(b0)
    rep = mc.cycle()
    seq0 = rep.commands[0].seq
    mc.request(rm("a", q(0.05)))
    # b finishes the first bundle sub-task: the reservation is kept
    assert mc.complete("b", seq0) is not None
    assert mc.reservation("b") is not None
    mc.request(MotionRequest("b", "pick", 2, SubtaskType.NMA, duration_s=0.5, bundle="b"))
    rep = mc.cycle()
    assert [c.robot for c in rep.commands if not c.waiting] == ["b"], "inside its bundle b is dispatched at once"
    assert [w.robot for w in rep.waits] == ["a"]
    seq1 = [c for c in rep.commands if c.robot == "b"][0].seq
    mc.request(MotionRequest("b", "pick", 3, SubtaskType.NRM, path=np.array([q(0.0), q(0.6)]), bundle="b", bundle_end=True))
    mc.complete("b", seq1)
    rep = mc.cycle()
    seq2 = [c for c in rep.commands if c.robot == "b" and not c.waiting][0].seq
    assert [w.robot for w in rep.waits] == ["a"]
    mc.observe("b", q(0.6))
    mc.complete("b", seq2)
    assert mc.reservation("b") is None
    rep = mc.cycle()
    assert [c.robot for c in rep.commands if not c.waiting] == ["a"]


def test_idle_reserves_nothing_and_nma_reserves_current_pose():
    mc, _ = make()
    mc.request(MotionRequest("a", "idle", 0, SubtaskType.IDLE, duration_s=1.0))
    mc.cycle()
    assert mc.reservation("a") is None
    mc2, _ = make()
    mc2.request(MotionRequest("b", "grip", 0, SubtaskType.NMA, duration_s=0.5))
    rep = mc2.cycle()
    res = mc2.reservation("b")
    assert res is not None
    body = np.zeros(GRID.n_voxels, bool)
    body[swept(PointRobot("b"), q(0.6), 0.0)] = True
    assert np.all(res[body])
    assert rep.commands[0].reactive is False


def test_non_reactive_motion_waits_for_a_body_in_its_way():
    mc, _ = make(prio_a=1, prio_b=9)
    mc.observe("a", q(0.0))  # a stands in the middle
    mc.request(MotionRequest("b", "nrm", 0, SubtaskType.NRM, path=np.array([q(0.6), q(-0.3)])))
    rep = mc.cycle()
    assert [w.robot for w in rep.waits] == ["b"]
    assert rep.waits[0].reason == WaitReason.BODY


def test_no_path_waits_and_retries():
    mc, planners = make()
    planners["a"].fail = True
    mc.request(rm("a", q(-0.3, 0.4)))
    rep = mc.cycle()
    assert rep.waits and rep.waits[0].reason == WaitReason.NO_PATH
    planners["a"].fail = False
    rep = mc.cycle()
    assert [c.robot for c in rep.commands if not c.waiting] == ["a"]


def test_constructed_deadlock_is_resolved_by_parking_the_lower_priority_robot():
    mc, _ = make(deadlock_after_cycles=3)
    # a and b each stand where the other wants to go (non-reactive requests: body rule)
    mc.observe("a", q(-0.1))
    mc.observe("b", q(0.1))
    mc.request(MotionRequest("a", "ta", 0, SubtaskType.NRM, path=np.array([q(-0.1), q(0.1)])))
    mc.request(MotionRequest("b", "tb", 0, SubtaskType.NRM, path=np.array([q(0.1), q(-0.1)])))
    parked = []
    for _ in range(5):
        rep = mc.cycle()
        parked += rep.parked
        if parked:
            break
    assert parked == ["b"], "the lower-priority robot retreats"
    assert mc.stats["deadlocks"] == 1 and mc.stats["deadlocks_resolved"] == 1
    park_cmd = [c for c in rep.commands if c.park][0]
    assert np.allclose(park_cmd.path[-1], q(0.8))
    assert mc.has_pending("b"), "b's own request is kept for later"


def test_interlock_zone_is_a_mutex():
    zone = ((-0.2, -1.0, -1.0), (0.2, 1.0, 1.0))
    mc, _ = make(interlock_zone=zone)
    mc.request(rm("a", q(-0.1, 0.5)))
    mc.request(rm("b", q(0.1, -0.5)))  # goals do not overlap, but both are in the zone
    rep = mc.cycle()
    assert [c.robot for c in rep.commands if not c.waiting] == ["a"]
    assert rep.waits[0].reason == WaitReason.INTERLOCK


@pytest.mark.parametrize(
    "graph,expected",
    [
        ({"a": ["b"], "b": ["a"]}, [{"a", "b"}]),
        ({"a": ["b"], "b": ["c"], "c": ["a"]}, [{"a", "b", "c"}]),
        ({"a": ["b"], "b": []}, []),
    ],
)
def test_find_cycles(graph, expected):
    assert [set(c) for c in _find_cycles(graph)] == expected
