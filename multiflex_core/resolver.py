"""From job sub-tasks to joint space: goals by inverse kinematics, Cartesian paths, bundles.

The Task Planner releases sub-tasks as the integrator wrote them (a station, a pose, a
straight line down to the feeder). Before the Motion Coordinator can compare volumes or
a Global Planner can search, each one is *resolved* for the robot that will do it:

- RM goal → one joint configuration: the goal's tool pose by IK, seeded from the
  robot's configuration at the start of the sub-task (the nearest solution wins).
- NRM ``to`` / ``poses`` → a joint path through Cartesian samples spaced at most
  ``cartesian_step_m`` apart (position linear, orientation by slerp), each solved by IK
  seeded from the previous sample; a joint jump larger than ``max_joint_step_rad``
  between samples (a wrist flip, a singularity) is a resolution error.
- NRM ``waypoints`` → the joint path, the start configuration prepended.
- NMA → no motion; ``grasp`` / ``release`` change what the robot holds.
- A bundle is resolved whole at its first sub-task (each sub-task starts where the
  previous one ends), so its reservation covers exactly what the bundle will do.

``speed_mps`` caps the tool's linear speed of an NRM by lowering its joint speed scale.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .coordinator import MotionRequest
from .errors import MultiflexError
from .tasks import Goal, GoalKind, PathKind, Subtask, SubtaskType, Task

if TYPE_CHECKING:  # pragma: no cover
    from .robot import RobotModel

__all__ = ["ResolveError", "Resolver", "ResolverConfig", "slerp_poses"]


class ResolveError(MultiflexError):
    """A sub-task cannot be turned into joint motion for this robot (unreachable, flip)."""

    def __init__(self, robot: str, task: str, index: int, problem: str) -> None:
        self.robot = robot
        self.task = task
        self.index = index
        self.problem = problem
        super().__init__(f"task '{task}' sub-task {index + 1} on robot '{robot}': {problem}")


@dataclass(frozen=True, slots=True)
class ResolverConfig:
    cartesian_step_m: float = 0.01
    max_joint_step_rad: float = 0.25
    grasp_actions: tuple[str, ...] = ("grasp", "pick")
    release_actions: tuple[str, ...] = ("release", "place", "drop")
    part_radius_m: float | None = None  # None: the description's default


def _quat_from_R(R: NDArray[np.float64]) -> NDArray[np.float64]:
    w = np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    unit: NDArray[np.float64] = q / np.linalg.norm(q)
    return unit


def _R_from_quat(q: NDArray[np.float64]) -> NDArray[np.float64]:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def slerp_poses(
    A: NDArray[np.float64], B: NDArray[np.float64], n: int
) -> list[NDArray[np.float64]]:
    """``n`` poses from A (excluded) to B (included): linear position, slerp orientation."""
    qa, qb = _quat_from_R(A[:3, :3]), _quat_from_R(B[:3, :3])
    dot = float(qa @ qb)
    if dot < 0.0:
        qb, dot = -qb, -dot
    theta = np.arccos(min(1.0, dot))
    out = []
    for k in range(1, n + 1):
        s = k / n
        if theta < 1e-9:
            qk = qa
        else:
            qk = (np.sin((1 - s) * theta) * qa + np.sin(s * theta) * qb) / np.sin(theta)
        T = np.eye(4)
        T[:3, :3] = _R_from_quat(qk / np.linalg.norm(qk))
        T[:3, 3] = (1 - s) * A[:3, 3] + s * B[:3, 3]
        out.append(T)
    return out


class Resolver:
    """Resolves the sub-tasks of allocated tasks into :class:`MotionRequest` objects.

    Args:
        models: robot models by name (IK, FK, limits; the planner side's copies).
        station_pose: station name → ``tool_in_world`` (4, 4).
        config: settings.
    """

    def __init__(
        self,
        models: Mapping[str, RobotModel],
        station_pose: Callable[[str], NDArray[np.float64]],
        config: ResolverConfig | None = None,
    ) -> None:
        self.models = models
        self.station_pose = station_pose
        self.cfg = config or ResolverConfig()
        self._bundle_cache: dict[tuple[str, str, int], MotionRequest] = {}

    # ------------------------------------------------------------------ goals
    def goal_pose(self, goal: Goal) -> NDArray[np.float64]:
        if goal.kind is GoalKind.STATION:
            return goal.target_in_world(self.station_pose(goal.station))
        return goal.target_in_world()

    def goal_q(
        self, robot: str, goal: Goal, q_seed: NDArray[np.float64], where: tuple[str, int]
    ) -> NDArray[np.float64]:
        """Joint configuration for a goal (IK seeded at ``q_seed``)."""
        model = self.models[robot]
        if goal.kind is GoalKind.JOINTS:
            return goal.q
        target = self.goal_pose(goal)
        res = model.ik(target, q_seed)
        if not res.ok:
            raise ResolveError(
                robot, where[0], where[1], f"goal pose not reachable ({res.status.name})"
            )
        return np.asarray(res.q, dtype=float)

    def cartesian_path(
        self,
        robot: str,
        q_start: NDArray[np.float64],
        goals: tuple[Goal, ...],
        where: tuple[str, int],
    ) -> NDArray[np.float64]:
        """Joint path along straight Cartesian segments from the current tool pose through ``goals``."""
        model = self.models[robot]
        qs = [np.asarray(q_start, dtype=float).copy()]
        pose = model.tool_pose(q_start)
        for g in goals:
            target = self.goal_pose(g)
            dist = float(np.linalg.norm(target[:3, 3] - pose[:3, 3]))
            n = max(1, int(np.ceil(dist / self.cfg.cartesian_step_m)))
            for T in slerp_poses(pose, target, n):
                res = model.ik(T, qs[-1])
                if not res.ok:
                    raise ResolveError(
                        robot,
                        where[0],
                        where[1],
                        f"Cartesian path leaves the reachable space ({res.status.name})",
                    )
                q = np.asarray(res.q, dtype=float)
                if float(np.max(np.abs(q - qs[-1]))) > self.cfg.max_joint_step_rad:
                    raise ResolveError(
                        robot,
                        where[0],
                        where[1],
                        "Cartesian path needs a joint jump (wrist flip or singularity); split it or use joint waypoints",
                    )
                qs.append(q)
            pose = target
        return np.asarray(qs)

    # ------------------------------------------------------------------ sub-tasks
    def _speed_for(self, robot: str, st: Subtask, path: NDArray[np.float64]) -> float:
        s = float(st.speed)
        if st.speed_mps is None or path.shape[0] < 2:
            return s
        from .trajectory import plan_lspb

        model = self.models[robot]
        L = sum(
            float(
                np.linalg.norm(
                    model.tool_pose(path[k + 1])[:3, 3] - model.tool_pose(path[k])[:3, 3]
                )
            )
            for k in range(path.shape[0] - 1)
        )
        if L <= 1e-9:
            return s
        for _ in range(4):
            dur = plan_lspb(path, model.dq_max, model.ddq_max, speed_scale=s).duration
            if dur <= 0 or L / dur <= st.speed_mps * 1.001:
                break
            s = max(1e-3, s * (st.speed_mps * dur / L))
        return s

    def _holding(self, st: Subtask) -> bool | None:
        if st.type is not SubtaskType.NMA:
            return None
        a = st.action.lower()
        if a in self.cfg.grasp_actions:
            return True
        if a in self.cfg.release_actions:
            return False
        return None

    def _one(
        self, robot: str, task: Task, idx: int, st: Subtask, q_start: NDArray[np.float64]
    ) -> tuple[MotionRequest, NDArray[np.float64]]:
        """Resolve one sub-task from ``q_start``; returns the request and its end configuration."""
        where = (task.id, idx)
        q0 = np.asarray(q_start, dtype=float)
        tag = st.label or st.action
        if st.type is SubtaskType.IDLE:
            return MotionRequest(
                robot, task.id, idx, st.type, duration_s=st.duration_s, tag=tag
            ), q0
        if st.type is SubtaskType.NMA:
            req = MotionRequest(
                robot,
                task.id,
                idx,
                st.type,
                duration_s=st.duration_s,
                holding=self._holding(st),
                volume_path=q0[None, :],
                tag=tag,
            )
            return req, q0
        if st.type is SubtaskType.RM:
            assert st.goal is not None
            qg = self.goal_q(robot, st.goal, q0, where)
            return MotionRequest(
                robot, task.id, idx, st.type, q_goal=qg, speed_scale=st.speed, tag=tag
            ), qg
        # NRM
        assert st.path is not None
        if st.path.kind is PathKind.JOINTS:
            path = np.vstack([q0[None, :], np.asarray(st.path.waypoints, dtype=float)])
        else:
            path = self.cartesian_path(robot, q0, st.path.goals(), where)
        speed = self._speed_for(robot, st, path)
        req = MotionRequest(
            robot,
            task.id,
            idx,
            st.type,
            path=path,
            speed_scale=speed,
            duration_s=st.dwell_s,
            volume_path=path,
            tag=tag,
        )
        return req, path[-1].copy()

    def resolve(
        self, robot: str, task: Task, idx: int, q_now: NDArray[np.float64]
    ) -> MotionRequest:
        """The :class:`MotionRequest` for sub-task ``idx`` of ``task`` on ``robot``.

        Inside a bundle, the requests resolved at the bundle's start are returned (the
        reservation was computed from them).

        Raises:
            ResolveError: the robot cannot do the sub-task (unreachable goal, flip).
        """
        subtasks = task.resolved_subtasks(robot)
        st = subtasks[idx]
        span = next((b for b in task.bundles if idx in b), None)
        if span is None:
            req, _ = self._one(robot, task, idx, st, q_now)
            return req
        key = (robot, task.id, idx)
        if idx != span.first and key in self._bundle_cache:
            return self._bundle_cache.pop(key)
        # resolve the whole bundle now
        q = np.asarray(q_now, dtype=float)
        reqs: list[MotionRequest] = []
        vol: list[NDArray[np.float64]] = []
        for k in range(span.first, span.last + 1):
            r, q = self._one(robot, task, k, subtasks[k], q)
            reqs.append(r)
            vp = (
                r.volume_path
                if r.volume_path is not None
                else (r.path if r.path is not None else q[None, :])
            )
            vol.append(vp)
        volume = np.vstack(vol)
        out: list[MotionRequest] = []
        for k, r in enumerate(reqs):
            out.append(
                MotionRequest(
                    r.robot,
                    r.task_id,
                    r.subtask_index,
                    r.kind,
                    q_goal=r.q_goal,
                    path=r.path,
                    speed_scale=r.speed_scale,
                    duration_s=r.duration_s,
                    bundle=span.id,
                    bundle_start=(k == 0),
                    bundle_end=(k == len(reqs) - 1),
                    volume_path=volume if k == 0 else r.volume_path,
                    holding=r.holding,
                    tag=r.tag,
                )
            )
        for r in out[1:]:
            self._bundle_cache[(robot, task.id, r.subtask_index)] = r
        return out[idx - span.first]

    def forget(self, robot: str) -> None:
        """Drop cached bundle resolutions of a robot (its task was aborted)."""
        for k in [k for k in self._bundle_cache if k[0] == robot]:
            del self._bundle_cache[k]
