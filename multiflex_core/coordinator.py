"""The Motion Coordinator: goal-overlap detection, reservations, Wait, deadlock resolution.

Every planning cycle the coordinator takes each robot's measured configuration and
the motion requests the Task Planner released (one per robot at most), and decides
for each request: dispatch (with a path from the robot's Global Planner) or Wait.

Occupancy is voxelized (:mod:`multiflex_core.voxels`). Every volume the coordinator
compares is rasterized from capsules inflated by ``inflate_m / 2`` on each side, so
two volumes with disjoint voxel sets are at least ``inflate_m`` apart (conservative
rasterization: every voxel that touches a capsule is occupied, so an intersection
of the inflated capsules would share a voxel).

Reservations by sub-task type (DESIGN.md, the paper's Fig. 10):

========  ===================================================  =========================
type      reserved                                              until
========  ===================================================  =========================
Idle      nothing                                               —
RM        the goal-pose occupancy, after a feasible path        the goal is reached
NRM       the whole swept volume of the path, before it starts  the motion is done
NMA       the current pose (or the action's swept volume)       the action is done
bundle    the union of every volume of the bundle, at its start the bundle's last sub-task
========  ===================================================  =========================

Conflict rules for a request of robot X with volume V (goal occupancy for RM, swept
volume for NRM/NMA/bundle), against every other robot Y:

1. V ∩ reservation(Y) ≠ ∅  → Wait. Reservations are never overridden, so a bundle
   runs without interference even if X has a higher priority.
2. Y has higher priority and its pending (waiting) goal or volume intersects V
   → Wait (priority decides simultaneous requests; the cycle processes robots in
   priority order, so the higher-priority robot has reserved first when it could).
3. X's motion is non-reactive (NRM / NMA / bundle) and V ∩ body(Y) ≠ ∅ → Wait:
   a non-reactive motion cannot avoid Y.
4. X's request is an RM and its goal intersects Y's body while Y is standing still
   → Wait (Y will move on, or be parked if it has nothing to do).

Otherwise: RM requests are planned on X's roadmap, with the bodies and reservations of
all other robots registered as occupied (minus X's own current body, so a robot close
to another can always back out; the local planner keeps it clear reactively). A path
found → the goal is reserved and the path dispatched; no path → Wait, retry next cycle.

Deadlock: the wait-for graph (X → Y when X waits because of Y) is built every cycle.
A cycle in it, or a robot waiting on a robot that has nothing to do, is resolved by
sending the lowest-priority robot of the cycle that is not inside a bundle (or the idle
robot) to its parking configuration; its own request stays pending and is retried.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .tasks import SubtaskType

if TYPE_CHECKING:  # pragma: no cover
    from .global_planner import GlobalPlanner
    from .robot import RobotModel
    from .voxels import VoxelGrid

__all__ = [
    "CoordinatorConfig",
    "CycleReport",
    "MotionCoordinator",
    "MotionRequest",
    "PlanCommand",
    "is_reactive",
    "WaitInfo",
    "WaitReason",
]


def is_reactive(kind: SubtaskType) -> bool:
    """Whether the local planner keeps collision constraints on for this sub-task type."""
    return kind in (SubtaskType.IDLE, SubtaskType.RM)


class WaitReason(enum.Enum):
    RESERVED = "reserved"  # volume overlaps another robot's reservation
    GOAL_OVERLAP = "goal_overlap"  # overlaps a higher-priority robot's goal
    BODY = "body"  # overlaps another robot's current body
    NO_PATH = "no_path"  # the Global Planner found no path now
    INTERLOCK = "interlock"  # baseline: the shared zone is owned by another robot


@dataclass(frozen=True, slots=True)
class MotionRequest:
    """A sub-task resolved to joint space, ready for coordination.

    Attributes:
        robot: robot name.
        task_id: the job task it belongs to.
        subtask_index: index within the task.
        kind: sub-task type.
        q_goal: RM / PARK goal configuration [rad] (6,), else None.
        path: NRM joint path (m, 6) [rad] starting near the current configuration, else None.
        speed_scale: fraction (0, 1] of the joint velocity limits for the motion.
        duration_s: Idle / NMA duration, or NRM dwell at the end [s].
        bundle: bundle id ('' when not bundled).
        bundle_start: first sub-task of its bundle (its volume covers the whole bundle).
        bundle_end: last sub-task of its bundle (the reservation is released after it).
        volume_path: joint path whose swept volume this request reserves (the whole
            bundle's for a bundle start; the NRM path; the current pose for NMA).
        holding: whether the robot holds a part during / after this sub-task (None: unchanged).
        tag: free text for logs (action name, station).
    """

    robot: str
    task_id: str
    subtask_index: int
    kind: SubtaskType
    q_goal: NDArray[np.float64] | None = None
    path: NDArray[np.float64] | None = None
    speed_scale: float = 1.0
    duration_s: float = 0.0
    bundle: str = ""
    bundle_start: bool = False
    bundle_end: bool = False
    volume_path: NDArray[np.float64] | None = None
    holding: bool | None = None
    tag: str = ""


@dataclass(frozen=True, slots=True)
class PlanCommand:
    """What the local planner must execute for one robot (becomes a PlanMsg on the wire)."""

    robot: str
    seq: int
    kind: SubtaskType
    path: NDArray[np.float64]  # (m, 6) waypoints [rad]; a single row = hold there
    reactive: bool
    speed_scale: float
    duration_s: float
    task_id: str
    subtask_index: int
    holding: bool | None = None
    waiting: bool = False  # a hold issued because the robot must Wait
    park: bool = False  # a retreat to the parking configuration (deadlock resolution)


@dataclass(frozen=True, slots=True)
class WaitInfo:
    robot: str
    task_id: str
    subtask_index: int
    reason: WaitReason
    waiting_for: tuple[str, ...]


@dataclass(slots=True)
class CycleReport:
    """The outcome of one coordination cycle."""

    commands: list[PlanCommand] = field(default_factory=list)
    waits: list[WaitInfo] = field(default_factory=list)
    deadlocks: list[tuple[str, ...]] = field(default_factory=list)
    parked: list[str] = field(default_factory=list)
    park_reasons: list[str] = field(default_factory=list)
    failed: list[tuple[str, str, int, str]] = field(default_factory=list)  # robot, task, idx, reason


@dataclass(frozen=True, slots=True)
class CoordinatorConfig:
    """Motion Coordinator settings.

    Attributes:
        inflate_m: clearance built into every compared volume [m] (typically d_eq + margin).
        body_inflate_m: inflation of the other robots' bodies registered as occupied for a
            roadmap query [m].
        deadlock_after_cycles: a wait-for cycle must persist this many planning cycles
            before it counts as a deadlock (brief mutual waits resolve by themselves).
        idle_blocker_after_cycles: a robot waiting this long on a robot that has no request
            gets that robot parked.
        interlock_zone: (lo (3,), hi (3,)) world box of the shared zone for the interlock
            baseline, or None for Multi-FLEX coordination.
    """

    inflate_m: float = 0.05
    body_inflate_m: float = 0.05
    deadlock_after_cycles: int = 5
    idle_blocker_after_cycles: int = 5
    interlock_zone: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None


# Signature of the volume rasterizer: (robot model, path (m,6), extra radius) -> flat voxel ids.
SweptFn = Callable[["RobotModel", NDArray[np.float64], float], NDArray[np.int64]]


@dataclass(slots=True)
class _Slot:
    name: str
    priority: int
    model: RobotModel
    planner: GlobalPlanner
    park_q: NDArray[np.float64]
    q: NDArray[np.float64]
    moving: bool = False
    pending: MotionRequest | None = None  # released by the Task Planner, not yet dispatched
    pending_volume: NDArray[np.bool_] | None = None
    active: MotionRequest | None = None  # dispatched, not yet done
    active_seq: int = 0
    reservation: NDArray[np.bool_] | None = None  # held reservation (goal / swept / bundle)
    in_bundle: bool = False
    waiting: WaitInfo | None = None
    wait_cycles: int = 0
    hold_sent: bool = False
    parking: bool = False
    park_requested: bool = False
    body: NDArray[np.bool_] | None = None  # inflated current body
    body_plain: NDArray[np.bool_] | None = None  # body with the roadmap query inflation


class MotionCoordinator:
    """Goal-overlap detection and reservations for all robots of a cell.

    Args:
        models: robot models by name (holding state is read from them).
        planners: one Global Planner per robot.
        grid: the cell's voxel grid.
        priorities: robot name -> priority (higher wins).
        park: robot name -> parking configuration [rad] (used to resolve deadlocks).
        swept: rasterizer ``(model, path, extra_radius) -> voxel ids`` (swept volume of a
            joint path, a single row = one pose).
        config: settings.
    """

    def __init__(
        self,
        models: Mapping[str, RobotModel],
        planners: Mapping[str, GlobalPlanner],
        grid: VoxelGrid,
        priorities: Mapping[str, int],
        park: Mapping[str, NDArray[np.float64]],
        swept: SweptFn,
        config: CoordinatorConfig | None = None,
    ) -> None:
        self.cfg = config or CoordinatorConfig()
        self.grid = grid
        self._swept = swept
        self._n_vox = int(grid.n_voxels)
        self._slots: dict[str, _Slot] = {}
        for name, model in models.items():
            self._slots[name] = _Slot(
                name=name,
                priority=int(priorities.get(name, 0)),
                model=model,
                planner=planners[name],
                park_q=np.asarray(park[name], dtype=float).copy(),
                q=np.asarray(park[name], dtype=float).copy(),
            )
        # processing order: priority high → low, then name
        self._order = sorted(self._slots, key=lambda n: (-self._slots[n].priority, n))
        self._seq = 0
        self._zone_mask: NDArray[np.bool_] | None = None
        self._zone_owner: str | None = None
        if self.cfg.interlock_zone is not None:
            self._zone_mask = self._box_mask(*self.cfg.interlock_zone)
        self._wait_graph_age: dict[tuple[str, ...], int] = {}
        # statistics
        self.stats: dict[str, Any] = {
            "cycles": 0,
            "waits": 0,
            "wait_cycles": {n: 0 for n in self._slots},
            "deadlocks": 0,
            "deadlocks_resolved": 0,
            "parks": 0,
            "no_path": 0,
            "plans": 0,
        }

    # ------------------------------------------------------------------ inputs
    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(self._order)

    def observe(self, robot: str, q: NDArray[np.float64], moving: bool = False) -> None:
        """Latest measured configuration of a robot (from its controller state)."""
        s = self._slots[robot]
        s.q[:] = q
        s.moving = moving

    def request(self, req: MotionRequest) -> None:
        """Queue the next sub-task of a robot (replaces a not-yet-dispatched one)."""
        s = self._slots[req.robot]
        s.pending = req
        s.pending_volume = None
        s.hold_sent = False

    def request_park(self, robot: str) -> None:
        """Send an idle robot to its parking configuration at the next cycle (if still idle)."""
        self._slots[robot].park_requested = True

    def at_park(self, robot: str, tol_rad: float = 1e-2) -> bool:
        s = self._slots[robot]
        return bool(np.max(np.abs(s.q - s.park_q)) <= tol_rad)

    def has_pending(self, robot: str) -> bool:
        return self._slots[robot].pending is not None

    def is_busy(self, robot: str) -> bool:
        """Whether the robot has a pending or active sub-task (or is parking)."""
        s = self._slots[robot]
        return s.pending is not None or s.active is not None or s.parking

    def complete(self, robot: str, seq: int) -> MotionRequest | None:
        """The local planner reports command ``seq`` of ``robot`` done.

        Releases the reservation it held (RM goal; NRM/NMA; bundle at its last sub-task).
        Returns the finished request (None for a park or an unknown / stale seq).
        """
        s = self._slots[robot]
        if seq != s.active_seq:
            return None
        if s.parking:
            s.parking = False
            return None
        req = s.active
        s.active = None
        if req is None:
            return None
        if req.bundle and not req.bundle_end:
            return req  # keep the bundle reservation
        s.reservation = None
        s.in_bundle = False
        return req

    def abort(self, robot: str) -> None:
        """Drop everything of a robot (fault): reservations are released."""
        s = self._slots[robot]
        s.pending = s.active = None
        s.reservation = None
        s.in_bundle = False
        s.waiting = None
        s.parking = False
        if self._zone_owner == robot:
            self._zone_owner = None

    def reservation(self, robot: str) -> NDArray[np.bool_] | None:
        """The robot's current reservation mask (n_voxels,) or None."""
        return self._slots[robot].reservation

    def waiting(self, robot: str) -> WaitInfo | None:
        return self._slots[robot].waiting

    # ------------------------------------------------------------------ volumes
    def _mask(self, idx: NDArray[np.int64]) -> NDArray[np.bool_]:
        m = np.zeros(self._n_vox, dtype=bool)
        if idx.size:
            m[idx] = True
        return m

    def _box_mask(self, lo: Sequence[float], hi: Sequence[float]) -> NDArray[np.bool_]:
        """Voxels whose centre lies in the world box [lo, hi]."""
        c = self.grid.centers(np.arange(self._n_vox, dtype=np.int64))
        return np.all((c >= np.asarray(lo)) & (c <= np.asarray(hi)), axis=1)

    def _volume(self, s: _Slot, path: NDArray[np.float64], extra: float) -> NDArray[np.bool_]:
        return self._mask(self._swept(s.model, np.atleast_2d(path), extra))

    def _request_volume(self, s: _Slot, req: MotionRequest) -> NDArray[np.bool_] | None:
        half = 0.5 * self.cfg.inflate_m
        if req.kind in (SubtaskType.IDLE,):
            return None
        if req.kind == SubtaskType.RM:
            assert req.q_goal is not None
            return self._volume(s, req.q_goal, half)
        vol_path = req.volume_path if req.volume_path is not None else req.path
        if vol_path is None:
            vol_path = s.q[None, :]
        return self._volume(s, vol_path, half)

    # ------------------------------------------------------------------ the cycle
    def cycle(self) -> CycleReport:
        """One coordination cycle over all robots (priority order)."""
        rep = CycleReport()
        self.stats["cycles"] += 1
        half = 0.5 * self.cfg.inflate_m
        for s in self._slots.values():
            s.body = self._volume(s, s.q, half)
            s.body_plain = self._volume(s, s.q, 0.5 * self.cfg.body_inflate_m)
        if self._zone_mask is not None:
            self._update_interlock()

        for name in self._order:
            s = self._slots[name]
            if s.park_requested:
                s.park_requested = False
                if s.pending is None and s.active is None and not s.parking:
                    self._park(s, rep, reason="idle")
                continue
            if s.pending is None or s.active is not None or s.parking:
                continue
            self._try_dispatch(s, rep)

        self._resolve_deadlocks(rep)
        for s in self._slots.values():
            if s.waiting is not None:
                self.stats["wait_cycles"][s.name] += 1
        return rep

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _hold(self, s: _Slot, rep: CycleReport, req: MotionRequest) -> None:
        if s.hold_sent:
            return
        s.hold_sent = True
        rep.commands.append(
            PlanCommand(
                robot=s.name,
                seq=self._next_seq(),
                kind=SubtaskType.IDLE,
                path=s.q[None, :].copy(),
                reactive=True,
                speed_scale=1.0,
                duration_s=0.0,
                task_id=req.task_id,
                subtask_index=req.subtask_index,
                waiting=True,
            )
        )

    def _wait(self, s: _Slot, rep: CycleReport, reason: WaitReason, who: Sequence[str]) -> None:
        req = s.pending
        assert req is not None
        info = WaitInfo(s.name, req.task_id, req.subtask_index, reason, tuple(sorted(set(who))))
        if s.waiting is None:
            self.stats["waits"] += 1
            s.wait_cycles = 0
        s.waiting = info
        s.wait_cycles += 1
        rep.waits.append(info)
        self._hold(s, rep, req)

    def _try_dispatch(self, s: _Slot, rep: CycleReport) -> None:
        req = s.pending
        assert req is not None
        # inside a running bundle: the reservation is already held
        if s.in_bundle and req.bundle and not req.bundle_start:
            self._dispatch(s, rep, req, self._direct_path(s, req), keep_reservation=True)
            return
        if req.kind == SubtaskType.IDLE:
            self._dispatch(s, rep, req, s.q[None, :].copy(), keep_reservation=False)
            return

        if s.pending_volume is None:
            s.pending_volume = self._request_volume(s, req)
        vol = s.pending_volume
        assert vol is not None
        non_reactive = not is_reactive(req.kind) or bool(req.bundle)

        blockers: list[str] = []
        reason: WaitReason | None = None
        for oname in self._order:
            if oname == s.name:
                continue
            o = self._slots[oname]
            if o.reservation is not None and np.any(vol & o.reservation):
                blockers.append(oname)
                reason = reason or WaitReason.RESERVED
                continue
            if (
                o.priority > s.priority
                and o.waiting is not None
                and o.pending_volume is not None
                and np.any(vol & o.pending_volume)
            ):
                blockers.append(oname)
                reason = reason or WaitReason.GOAL_OVERLAP
                continue
            assert o.body is not None
            if (non_reactive or not o.moving) and np.any(vol & o.body):
                blockers.append(oname)
                reason = reason or WaitReason.BODY
        if self._zone_mask is not None and not blockers:
            if self._needs_zone(s, req) and self._zone_owner not in (None, s.name):
                blockers.append(self._zone_owner)  # type: ignore[arg-type]
                reason = WaitReason.INTERLOCK
        if blockers:
            assert reason is not None
            self._wait(s, rep, reason, blockers)
            return

        if req.kind == SubtaskType.RM:
            path = self._plan_rm(s, req, rep)
            if path is None:
                return
        else:
            path = self._direct_path(s, req)
        if self._zone_mask is not None and self._needs_zone(s, req):
            self._zone_owner = s.name
        s.reservation = vol
        s.in_bundle = bool(req.bundle)
        self._dispatch(s, rep, req, path, keep_reservation=True)

    def _occupied_for(self, s: _Slot) -> NDArray[np.bool_]:
        occ = np.zeros(self._n_vox, dtype=bool)
        for o in self._slots.values():
            if o is s:
                continue
            assert o.body_plain is not None
            occ |= o.body_plain
            if o.reservation is not None:
                occ |= o.reservation
        assert s.body_plain is not None
        occ &= ~s.body_plain  # a robot may always back out of where it is
        return occ

    def _plan_rm(self, s: _Slot, req: MotionRequest, rep: CycleReport) -> NDArray[np.float64] | None:
        from .roadmap import PlanStatus

        assert req.q_goal is not None
        occ = self._occupied_for(s)
        res = s.planner.plan(s.q.copy(), req.q_goal, occ)
        self.stats["plans"] += 1
        if res.status == PlanStatus.OK:
            return np.asarray(res.path, dtype=float)
        if res.status in (PlanStatus.GOAL_IN_COLLISION, PlanStatus.INVALID_INPUT) and not self._goal_blocked_by_robot(s, req, occ):
            # a static collision or a bad goal: the job cannot be done this way
            rep.failed.append((s.name, req.task_id, req.subtask_index, f"global planner: {res.status.name}"))
            s.pending = None
            s.pending_volume = None
            s.waiting = None
            return None
        self.stats["no_path"] += 1
        blockers = [o.name for o in self._slots.values() if o is not s and o.reservation is not None]
        if not blockers:
            blockers = [o.name for o in self._slots.values() if o is not s]
        self._wait(s, rep, WaitReason.NO_PATH, blockers)
        return None

    def _goal_blocked_by_robot(self, s: _Slot, req: MotionRequest, occ: NDArray[np.bool_]) -> bool:
        assert req.q_goal is not None
        g = self._volume(s, req.q_goal, 0.0)
        return bool(np.any(g & occ))

    def _direct_path(self, s: _Slot, req: MotionRequest) -> NDArray[np.float64]:
        if req.path is not None:
            p = np.asarray(req.path, dtype=float)
            return p
        return s.q[None, :].copy()

    def _dispatch(
        self, s: _Slot, rep: CycleReport, req: MotionRequest, path: NDArray[np.float64], keep_reservation: bool
    ) -> None:
        seq = self._next_seq()
        s.active = req
        s.active_seq = seq
        s.pending = None
        s.pending_volume = None
        s.waiting = None
        s.wait_cycles = 0
        s.hold_sent = False
        if not keep_reservation and not s.in_bundle:
            s.reservation = None
        rep.commands.append(
            PlanCommand(
                robot=s.name,
                seq=seq,
                kind=req.kind,
                path=path,
                reactive=is_reactive(req.kind) and not req.bundle,
                speed_scale=req.speed_scale,
                duration_s=req.duration_s,
                task_id=req.task_id,
                subtask_index=req.subtask_index,
                holding=req.holding,
            )
        )

    # ------------------------------------------------------------------ interlock baseline
    def _needs_zone(self, s: _Slot, req: MotionRequest) -> bool:
        assert self._zone_mask is not None
        vol = s.pending_volume
        return vol is not None and bool(np.any(vol & self._zone_mask))

    def _update_interlock(self) -> None:
        """Release the shared zone once its owner is out of it and wants nothing in it."""
        owner = self._zone_owner
        if owner is None:
            return
        o = self._slots[owner]
        assert self._zone_mask is not None and o.body is not None
        in_zone = bool(np.any(o.body & self._zone_mask))
        res_in_zone = o.reservation is not None and bool(np.any(o.reservation & self._zone_mask))
        if not in_zone and not res_in_zone and not o.in_bundle:
            self._zone_owner = None

    # ------------------------------------------------------------------ deadlock
    def _resolve_deadlocks(self, rep: CycleReport) -> None:
        graph = {
            n: [w for w in s.waiting.waiting_for if w in self._slots] if s.waiting is not None else []
            for n, s in self._slots.items()
        }
        seen_now: set[tuple[str, ...]] = set()
        for cyc in _find_cycles(graph):
            key = tuple(sorted(cyc))
            seen_now.add(key)
            age = self._wait_graph_age.get(key, 0) + 1
            self._wait_graph_age[key] = age
            if age < self.cfg.deadlock_after_cycles:
                continue
            candidates = [self._slots[n] for n in cyc if not self._slots[n].in_bundle]
            if not candidates:
                continue
            victim = min(candidates, key=lambda s: (s.priority, s.name))
            self.stats["deadlocks"] += 1
            rep.deadlocks.append(tuple(cyc))
            if self._park(victim, rep, reason="deadlock"):
                self.stats["deadlocks_resolved"] += 1
            self._wait_graph_age.pop(key, None)
        for key in list(self._wait_graph_age):
            if key not in seen_now:
                del self._wait_graph_age[key]
        # a robot waiting on a robot with nothing to do: park the idle one
        for s in self._slots.values():
            if s.waiting is None or s.wait_cycles < self.cfg.idle_blocker_after_cycles:
                continue
            for w in s.waiting.waiting_for:
                o = self._slots.get(w)
                if o is None or o.pending is not None or o.active is not None or o.parking or o.in_bundle:
                    continue
                if np.allclose(o.q, o.park_q, atol=1e-3):
                    continue
                self._park(o, rep, reason="blocking")

    def _park(self, s: _Slot, rep: CycleReport, reason: str = "deadlock") -> bool:
        """Send ``s`` to its parking configuration (reactive). Its pending request stays.

        ``reason``: ``deadlock`` (a wait-for cycle), ``blocking`` (an idle robot others
        wait for) or ``idle`` (nothing to do: clear the shared workspace).
        """
        if s.parking or s.in_bundle:
            return False
        if s.active is not None and s.active.kind != SubtaskType.RM:
            return False
        occ = self._occupied_for(s)
        res = s.planner.plan(s.q.copy(), s.park_q, occ)
        from .roadmap import PlanStatus

        if res.status != PlanStatus.OK:
            return False
        if s.active is not None:
            # an RM in progress is given up: its request goes back to pending
            s.pending = s.active
            s.pending_volume = None
            s.active = None
        s.reservation = None
        s.waiting = None
        s.parking = True
        seq = self._next_seq()
        s.active_seq = seq
        self.stats["parks"] += 1
        rep.parked.append(s.name)
        rep.park_reasons.append(reason)
        rep.commands.append(
            PlanCommand(
                robot=s.name,
                seq=seq,
                kind=SubtaskType.RM,
                path=np.asarray(res.path, dtype=float),
                reactive=True,
                speed_scale=1.0,
                duration_s=0.0,
                task_id="",
                subtask_index=-1,
                park=True,
            )
        )
        return True


def _find_cycles(graph: Mapping[str, Sequence[str]]) -> list[list[str]]:
    """Elementary cycles of a small directed graph (each reported once, as a node list)."""
    cycles: list[list[str]] = []
    seen: set[frozenset[str]] = set()
    nodes = sorted(graph)

    def dfs(start: str, node: str, stack: list[str], on: set[str]) -> None:
        for nxt in graph.get(node, ()):
            if nxt == start:
                key = frozenset(stack)
                if key not in seen:
                    seen.add(key)
                    cycles.append(list(stack))
            elif nxt not in on and nxt > start:
                on.add(nxt)
                stack.append(nxt)
                dfs(start, nxt, stack, on)
                stack.pop()
                on.discard(nxt)

    for n in nodes:
        dfs(n, n, [n], {n})
    return cycles
