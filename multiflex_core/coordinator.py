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
   While Y re-enters (its re-entry RM waits or runs, resumption rule below) the volume of
   the request the re-entry leads to counts as Y's pending volume, so a robot that was
   moved out of Y's way cannot come back during the re-entry and block Y again.
3. X's motion is non-reactive (NRM / NMA / bundle) and V ∩ body(Y) ≠ ∅ → Wait:
   a non-reactive motion cannot avoid Y.
4. X's request is an RM and its goal intersects Y's body while Y is standing still
   → Wait (Y will move on, or be parked if it has nothing to do).

Otherwise: RM requests are planned on X's roadmap, with the bodies and reservations of
all other robots registered as occupied (minus X's own current body, so a robot close
to another can always back out; the local planner keeps it clear reactively). A path
found → the goal is reserved and the path dispatched; no path → Wait, retry next cycle.

Deadlock, livelock and the escalation ladder (DESIGN.md "Safety and liveness"). The
wait-for graph (X → Y when X waits because of Y) is built every cycle. A resolution must
*change the state*: parking a robot that is already at its park pose is not a resolution
(:meth:`MotionCoordinator._park` refuses it). Every Wait climbs this ladder, one rung at a
time, never silently:

0. **wait** — retried every cycle (a brief mutual wait resolves by itself);
1. **move the blocker** — a wait-for cycle older than ``deadlock_after_cycles``, or a wait
   on a robot that has nothing to do (older than ``idle_blocker_after_cycles``), moves the
   blocker (an idle blocker that has no clearing path now — boxed in, often by the waiting
   robot itself — makes the waiting robot retreat to its park pose first) (the lowest-priority robot of a cycle that is not inside a bundle; the idle
   robot) to its park pose if it is not there and that pose clears the waiting robot's
   volume, else to a *clearing pose*: the nearest (weighted joint metric) vertex of the
   blocker's roadmap whose inflated body voxels do not intersect the waiting robot's goal /
   swept volume, reached by a planned path (:meth:`MotionCoordinator._clearing_path`). Its
   own pending request stays pending. A robot is never parked *into* another robot's
   reservation or pending volume (it stays where it cleared). A clearing move is taken at
   once only if it is *quick* (nominal duration <= ``quick_clear_s``): a blocker whose only
   clearing paths are long detours around the waiting robot (a tucked robot next to a
   station another robot descends to, whose roadmap path winds through 18 vertices and
   10+ s) first lets the alternative act — the waiting robot retreats to its park pose and the
   blocker then clears on a direct path, or another member of the wait-for cycle moves —
   and the slow move is sent only when there is no alternative;
2. **another allowed robot** — a request whose conflict was resolved ``max_resolutions``
   times and still waits, or that has waited ``wait_timeout_s``, is handed back
   (``CycleReport.handoffs``): the Cell Planner gives the task back to the Task Planner for
   another allowed robot if the task has done nothing irreversible yet, else
3. **fail the task** with the reason (who it waited for, how long, what was tried).
   RM requests are always planned with the other robots' bodies and reservations as
   obstacles (the "replan with the other robot as an obstacle" rung); a NO_PATH wait climbs
   the same ladder.

Fairness (no starvation): a robot Y that has waited ``fair_wait_s`` or longer *for X*
has *precedence* over X if X's current task was given to X after Y's Wait began: X's new
task may not claim (rule 2, as if Y had the higher priority) a volume Y is waiting for, and
in a wait-for cycle between them X is the one that moves out of the way. Within a task, and
between robots whose tasks started before the other's Wait, the fixed priority decides as
before. Precedence follows the order of Wait start times, so it is acyclic; a robot that
keeps taking new work at a shared station cannot hold off a waiting one for longer than
about ``fair_wait_s`` plus one sub-task.

Resumption rule. A non-reactive request (NRM, NMA, or the first sub-task of a bundle) was
resolved from a definite start configuration (its path's first row: the measured pose when
the Cell Planner released it). Once the robot has been displaced since the request was
queued — it was held in a Wait (the reactive hold may push it), parked, or moved to a
clearing pose — the request is only dispatched when the robot's measured configuration is
within ``resume_tol_rad`` (∞-norm) of that start.
Otherwise — the robot was parked or moved to a clearing pose after its approach, or was
pushed by the reactive hold — the coordinator first dispatches a *re-entry* RM (reactive,
planned on the roadmap like any RM, ``MotionRequest.reentry``) to that start pose and only
then the original request; the re-entry RM's completion does not advance the task. A
non-reactive sub-task therefore never runs from a pose it was not written from, and an
interrupted bundle re-enters through its approach. Inside a running bundle no park ever
happens (bundles are not pre-empted), so the rule is only checked at a bundle's start and
for un-bundled non-reactive sub-tasks.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .subtasks import SEMANTICS, Reservation, SubtaskType, is_reactive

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
        reentry: a re-entry RM the coordinator inserted before a non-reactive request whose
            start pose the robot is not at (its completion does not advance the task).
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
    reentry: bool = False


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
    failed: list[tuple[str, str, int, str]] = field(
        default_factory=list
    )  # robot, task, idx, reason
    # requests taken off a robot by the escalation ladder (rung 2/3): robot, task, idx, reason
    handoffs: list[tuple[str, str, int, str]] = field(default_factory=list)
    # conflict resolutions: (waiting robot, moved robot, what was done)
    resolutions: list[tuple[str, str, str]] = field(default_factory=list)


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
        cycle_s: virtual time of one cycle when :meth:`MotionCoordinator.cycle` is called
            without ``t`` [s].
        max_resolutions: a request whose conflict was resolved this many times and that
            still waits climbs to rung 2 (hand-off / fail) of the ladder.
        wait_timeout_s: a single Wait longer than this climbs to rung 2 [s].
        fair_wait_s: a robot waiting this long has precedence over robots that got their
            current task after its Wait began (module docstring, "Fairness") [s]; <= 0
            disables.
        resume_tol_rad: a non-reactive request starts only within this of the pose it was
            resolved from (∞-norm) [rad], else a re-entry RM goes first.
        clearing_candidates: roadmap vertices checked (nearest first) for a clearing pose.
        min_move_rad: a clearing pose is at least this far (∞-norm) from where the robot is.
        quick_clear_s: a clearing move is *quick* if its nominal (LSPB) duration is at most
            this [s]. Where a resolution has an alternative (the waiting robot retreats first,
            another member of a wait-for cycle moves), a blocker whose only clearing paths are
            longer takes the alternative first (module docstring, rung 1); <= 0 disables.
    """

    inflate_m: float = 0.05
    body_inflate_m: float = 0.05
    deadlock_after_cycles: int = 5
    idle_blocker_after_cycles: int = 5
    interlock_zone: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    cycle_s: float = 0.04
    max_resolutions: int = 3
    wait_timeout_s: float = 120.0
    fair_wait_s: float = 10.0
    resume_tol_rad: float = 0.02
    clearing_candidates: int = 40
    min_move_rad: float = 0.05
    quick_clear_s: float = 3.0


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
    wait_t0: float = 0.0  # when the current Wait began [s]
    resolutions: int = 0  # conflict resolutions done for the pending request
    resume_req: MotionRequest | None = None  # the request a re-entry RM leads to
    resume_volume: NDArray[np.bool_] | None = None  # its volume (valid while resume_req is set)
    move_reason: str = ""  # why the current park / clearing move was sent
    displaced: bool = False  # held or moved since its pending request was queued
    clear_retry_t: float = -1.0  # no clearing-pose search before this time (after a failed one)
    last_resolution_cycle: int = -1
    task_id: str = ""  # the task of the latest request
    task_t0: float = 0.0  # when the first request of that task was queued
    clear_for: tuple[str, NDArray[np.bool_]] | None = None  # (waiter, volume) to clear once it left
    slow_clear: tuple[int, bytes, NDArray[np.float64]] | None = None  # (cycle, keep, path) found
    # by a quick-only search this cycle: a slow clearing path, reused if no alternative works
    wait_key: tuple[str, int] | None = None  # (task, sub-task) whose Wait clock runs
    wait_key_t0: float = 0.0  # when that sub-task first waited (kept across re-requests)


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
        self._now = 0.0
        self._yields: list[tuple[str, str]] = []
        self._unresolvable: dict[tuple[str, ...], int] = {}
        # statistics
        self.stats: dict[str, Any] = {
            "cycles": 0,
            "waits": 0,
            "wait_cycles": {n: 0 for n in self._slots},
            "deadlocks": 0,
            "deadlocks_resolved": 0,
            "parks": 0,
            "clearing_moves": 0,
            "refused_resolutions": 0,  # a park that would not change the state
            "escalations": 0,  # requests taken off a robot by the ladder (rung 2/3)
            "reentries": 0,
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

    def request(self, req: MotionRequest, requeued: bool = False) -> None:
        """Queue the next sub-task of a robot (replaces a not-yet-dispatched one).

        ``requeued``: the request was queued before (and taken back): the resumption rule
        applies whatever happened since.
        """
        s = self._slots[req.robot]
        if req.task_id != s.task_id:
            s.task_id, s.task_t0 = req.task_id, self._now
        s.pending = req
        s.pending_volume = None
        s.hold_sent = False
        s.resume_req = None
        s.resolutions = 0
        s.displaced = s.parking or requeued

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
        if req.reentry:
            # the re-entry RM is done: the request it leads to is pending again
            s.reservation = None
            s.pending = s.resume_req
            s.pending_volume = None
            s.resume_req = None
            s.hold_sent = False
            s.displaced = False
            return req
        if req.bundle and not req.bundle_end:
            return req  # keep the bundle reservation
        s.reservation = None
        s.in_bundle = False
        return req

    def abort(self, robot: str) -> None:
        """Drop everything of a robot (fault): reservations are released."""
        s = self._slots[robot]
        s.pending = s.active = None
        s.pending_volume = None
        s.resume_req = None
        s.reservation = None
        s.in_bundle = False
        s.waiting = None
        s.wait_cycles = 0
        s.resolutions = 0
        s.parking = False
        s.clear_for = None
        for o in self._slots.values():
            if o.clear_for is not None and o.clear_for[0] == robot:
                o.clear_for = None
        if self._zone_owner == robot:
            self._zone_owner = None

    def reservation(self, robot: str) -> NDArray[np.bool_] | None:
        """The robot's current reservation mask (n_voxels,) or None."""
        return self._slots[robot].reservation

    def waiting(self, robot: str) -> WaitInfo | None:
        return self._slots[robot].waiting

    def active(self, robot: str) -> MotionRequest | None:
        """The dispatched, not yet finished request of a robot (None while parking)."""
        return self._slots[robot].active

    def priority(self, robot: str) -> int:
        return self._slots[robot].priority

    def has_precedence(self, robot: str, over: str) -> bool:
        """``robot`` has waited ``fair_wait_s`` for ``over``, and ``over`` got its current task
        after that Wait began."""
        y, x = self._slots[robot], self._slots[over]
        f = self.cfg.fair_wait_s
        return (
            y.waiting is not None
            and f > 0.0
            and over in y.waiting.waiting_for
            and self._now - y.wait_t0 >= f
            and y.wait_t0 < x.task_t0
        )

    def rank(self, robot: str) -> tuple[int, int, str]:
        """Order for yielding (larger stays): precedence over any other robot, then the
        fixed priority, then the name."""
        s = self._slots[robot]
        prec = any(self.has_precedence(robot, o) for o in self._slots if o != robot)
        return (int(prec), s.priority, robot)

    def bodies_near(self, robot: str, distance_m: float) -> list[str]:
        """Other robots whose bodies are within about ``distance_m`` of this robot's body
        (voxel test on the measured configurations; conservative by a voxel)."""
        s = self._slots[robot]
        me = self._volume(s, s.q, 0.5 * distance_m)
        out = []
        for o in self._slots.values():
            if o is s:
                continue
            if np.any(me & self._volume(o, o.q, 0.5 * distance_m)):
                out.append(o.name)
        return out

    def now(self) -> float:
        return self._now

    # ------------------------------------------------------------------ volumes
    def _mask(self, idx: NDArray[np.int64]) -> NDArray[np.bool_]:
        m = np.zeros(self._n_vox, dtype=bool)
        if idx.size:
            m[idx] = True
        return m

    def _box_mask(self, lo: Sequence[float], hi: Sequence[float]) -> NDArray[np.bool_]:
        """Voxels whose centre lies in the world box [lo, hi]."""
        c = self.grid.centers(np.arange(self._n_vox, dtype=np.int64))
        mask: NDArray[np.bool_] = np.all((c >= np.asarray(lo)) & (c <= np.asarray(hi)), axis=1)
        return mask

    def _volume(self, s: _Slot, path: NDArray[np.float64], extra: float) -> NDArray[np.bool_]:
        return self._mask(self._swept(s.model, np.atleast_2d(path), extra))

    def _request_volume(self, s: _Slot, req: MotionRequest) -> NDArray[np.bool_] | None:
        half = 0.5 * self.cfg.inflate_m
        reservation = SEMANTICS[req.kind].reservation  # DESIGN.md's table (subtasks.py)
        if reservation is Reservation.NONE:
            return None
        if reservation is Reservation.GOAL:
            assert req.q_goal is not None
            return self._volume(s, req.q_goal, half)
        # SWEPT (the path) / POSE (the current pose, or the action's swept volume)
        vol_path = req.volume_path if req.volume_path is not None else req.path
        if vol_path is None:
            vol_path = s.q[None, :]
        return self._volume(s, vol_path, half)

    # ------------------------------------------------------------------ the cycle
    def cycle(self, t: float | None = None) -> CycleReport:
        """One coordination cycle over all robots (effective-priority order).

        Args:
            t: the planning time [s] (None: ``cycles · cycle_s``); Wait ages and timeouts
                are measured in it.
        """
        rep = CycleReport()
        self.stats["cycles"] += 1
        self._now = float(t) if t is not None else self.stats["cycles"] * self.cfg.cycle_s
        half = 0.5 * self.cfg.inflate_m
        for s in self._slots.values():
            s.body = self._volume(s, s.q, half)
            s.body_plain = self._volume(s, s.q, 0.5 * self.cfg.body_inflate_m)
        if self._zone_mask is not None:
            self._update_interlock()
        for y, x in self._yields:
            self._yield(self._slots[y], self._slots[x], rep)
        self._yields.clear()
        for o in self._slots.values():
            if o.clear_for is None:
                continue
            w = self._slots[o.clear_for[0]]
            if w.parking:
                continue  # the waiting robot is still retreating
            done = self._clear_for(o, [w], rep, reason="blocking", keep=o.clear_for[1].copy())
            if done is None:
                continue
            o.clear_for = None
            if done is False and w.pending is not None:
                self._escalate(
                    w,
                    rep,
                    f"robot {o.name} has no reachable pose clear of this sub-task's volume "
                    f"(conflict with {o.name} persists)",
                )

        order = self._order
        for name in order:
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
        s.displaced = True  # a reactive hold may push it off the pose it was resolved from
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
            key = (req.task_id, req.subtask_index)
            if s.wait_key != key:
                s.wait_key, s.wait_key_t0 = key, self._now
            # the timeout / ageing clock of a sub-task survives re-requests and re-entries
            s.wait_t0 = s.wait_key_t0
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
        clearing = [
            o.name
            for o in self._slots.values()
            if o.clear_for is not None and o.clear_for[0] == s.name
        ]
        if clearing:
            self._wait(s, rep, WaitReason.BODY, clearing)  # until they moved out of its way
            return
        if req.kind == SubtaskType.IDLE:
            self._dispatch(s, rep, req, s.q[None, :].copy(), keep_reservation=False)
            return
        if s.displaced and not req.reentry and (not is_reactive(req.kind) or req.bundle_start):
            q_from = _start_pose(req)
            if q_from is not None and float(np.max(np.abs(s.q - q_from))) > self.cfg.resume_tol_rad:
                # resumption rule: re-enter through a reactive RM to the pose it was written from
                self.stats["reentries"] += 1
                s.resume_req = req
                s.resume_volume = s.pending_volume
                if s.resume_volume is None:
                    s.resume_volume = self._request_volume(s, req)
                req = MotionRequest(
                    s.name,
                    req.task_id,
                    req.subtask_index,
                    SubtaskType.RM,
                    q_goal=q_from.copy(),
                    speed_scale=1.0,
                    tag=f"re-enter {req.tag}".strip(),
                    reentry=True,
                )
                s.pending = req
                s.pending_volume = None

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
            ranks_above = self.has_precedence(oname, s.name) or (
                o.priority > s.priority and not self.has_precedence(s.name, oname)
            )
            if ranks_above and (
                (
                    o.waiting is not None
                    and o.pending_volume is not None
                    and np.any(vol & o.pending_volume)
                )
                or (
                    # o is re-entering (its re-entry RM waits or runs) towards a request whose
                    # volume this one would claim: that volume is o's as if o were waiting for
                    # it. Without this a robot parked for o comes back during o's re-entry RM,
                    # blocks o's non-reactive sub-task again, and the two park each other in
                    # turn (a livelock of deadlock resolutions).
                    o.resume_req is not None
                    and o.resume_volume is not None
                    and (o.waiting is not None or (o.active is not None and o.active.reentry))
                    and np.any(vol & o.resume_volume)
                )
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
                blockers.append(self._zone_owner)
                reason = WaitReason.INTERLOCK
        if blockers:
            assert reason is not None
            self._wait(s, rep, reason, blockers)
            return

        if SEMANTICS[req.kind].global_path:  # RM: the Global Planner's path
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

    def _plan_rm(
        self, s: _Slot, req: MotionRequest, rep: CycleReport
    ) -> NDArray[np.float64] | None:
        from .roadmap import PlanStatus

        assert req.q_goal is not None
        occ = self._occupied_for(s)
        res = s.planner.plan(s.q.copy(), req.q_goal, occ)
        self.stats["plans"] += 1
        if res.status == PlanStatus.OK:
            return np.asarray(res.path, dtype=float)
        if res.status in (
            PlanStatus.GOAL_IN_COLLISION,
            PlanStatus.INVALID_INPUT,
        ) and not self._goal_blocked_by_robot(s, req, occ):
            # a static collision or a bad goal: the job cannot be done this way
            rep.failed.append(
                (s.name, req.task_id, req.subtask_index, f"global planner: {res.status.name}")
            )
            s.pending = None
            s.pending_volume = None
            s.waiting = None
            return None
        self.stats["no_path"] += 1
        blockers = [
            o.name for o in self._slots.values() if o is not s and o.reservation is not None
        ]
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
        self,
        s: _Slot,
        rep: CycleReport,
        req: MotionRequest,
        path: NDArray[np.float64],
        keep_reservation: bool,
    ) -> None:
        seq = self._next_seq()
        s.active = req
        s.active_seq = seq
        s.pending = None
        s.pending_volume = None
        s.waiting = None
        s.wait_cycles = 0
        s.hold_sent = False
        s.resolutions = 0
        if not req.reentry:
            s.wait_key = None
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

    # ------------------------------------------------------------------ deadlock / ladder
    def _resolve_deadlocks(self, rep: CycleReport) -> None:
        graph = {
            n: [w for w in s.waiting.waiting_for if w in self._slots]
            if s.waiting is not None
            else []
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
            self.stats["deadlocks"] += 1
            rep.deadlocks.append(tuple(cyc))
            self._wait_graph_age.pop(key, None)
            # the lowest-priority member that is not in a bundle moves out of the way of the
            # members that wait for it; if it cannot (or that changes nothing), the next one
            candidates = sorted(
                (self._slots[n] for n in cyc if not self._slots[n].in_bundle),
                key=lambda s: self.rank(s.name),
            )
            tried: list[bool | None] = []
            slow: set[str] = set()  # members whose only clearing moves are slow
            # first pass: quick clearing moves only; a member that has none (no clearing path,
            # or only slow detours — often around the very robot that waits for it) lets that
            # waiter retreat first and clears once it has gone (as for an idle blocker), so
            # the waiter, not the member, goes first. Second pass: the slow clearing moves.
            for quick in (True, False) if self.cfg.quick_clear_s > 0.0 else (False,):
                if not quick and tried and not slow:
                    break  # nothing left to try: the first pass' outcome stands
                tried = []
                for victim in candidates:
                    if not quick and victim.name not in slow and self.cfg.quick_clear_s > 0.0:
                        tried.append(False)
                        continue
                    waiters = [self._slots[n] for n in cyc if victim.name in graph[n]]
                    tried.append(
                        self._clear_for(victim, waiters, rep, reason="deadlock", quick=quick)
                    )
                    if tried[-1]:
                        break
                    if quick and tried[-1] is False:
                        if victim.slow_clear is not None:
                            slow.add(victim.name)
                        if self._retreat_for(victim, waiters, rep):
                            tried[-1] = True
                            break
                if tried and tried[-1]:
                    self.stats["deadlocks_resolved"] += 1
                    self._unresolvable.pop(key, None)
                    break
            if tried and all(x is False for x in tried):
                # nobody can get out of the way: after max_resolutions such detections the
                # lowest-priority waiting member gives its request up (rung 2/3)
                n = self._unresolvable.get(key, 0) + 1
                self._unresolvable[key] = n
                if n >= self.cfg.max_resolutions and candidates:
                    self._unresolvable.pop(key, None)
                    v = candidates[0]
                    if v.waiting is not None and v.pending is not None:
                        self._escalate(
                            v,
                            rep,
                            f"deadlock with {', '.join(x for x in cyc if x != v.name)}: "
                            f"no robot of the cycle can move out of the way",
                        )
        for key in list(self._wait_graph_age):
            if key not in seen_now:
                del self._wait_graph_age[key]
        # a robot waiting on a robot with nothing to do: move the idle one out of the way
        for s in self._slots.values():
            if s.waiting is None or s.wait_cycles < self.cfg.idle_blocker_after_cycles:
                continue
            for w in s.waiting.waiting_for:
                o = self._slots.get(w)
                if (
                    o is None
                    or o.pending is not None
                    or o.active is not None
                    or o.parking
                    or o.in_bundle
                ):
                    continue
                quick = self.cfg.quick_clear_s > 0.0
                if self._clear_for(o, [s], rep, reason="blocking", quick=quick) is False:
                    # the idle robot is boxed in (no clearing path now, or only a slow detour,
                    # often because of the waiting robot itself): the waiting robot retreats
                    # first, then it is cleared for; the waiter's request stays pending
                    # (resumption rule applies)
                    if self._retreat_for(o, [s], rep):
                        break
                    if quick:  # the waiter cannot retreat: the slow clearing move, if any
                        self._clear_for(o, [s], rep, reason="blocking")
        # the ladder's upper rungs: repeated resolutions or a Wait that lasts too long
        for s in self._slots.values():
            if s.waiting is None or s.pending is None or s.in_bundle:
                continue
            waited = self._now - s.wait_t0
            why = ""
            if (
                s.resolutions >= self.cfg.max_resolutions
                and s.wait_cycles >= self.cfg.deadlock_after_cycles
            ):
                why = f"conflict with {', '.join(s.waiting.waiting_for)} persists after {s.resolutions} resolutions"
            elif self.cfg.wait_timeout_s > 0.0 and waited >= self.cfg.wait_timeout_s:
                why = f"waited {waited:.1f} s ({s.waiting.reason.value}) for {', '.join(s.waiting.waiting_for)}"
            if why:
                self._escalate(s, rep, why)

    def _escalate(self, s: _Slot, rep: CycleReport, why: str) -> None:
        """Rung 2/3: take the request off the robot (the Cell Planner hands it off or fails it)."""
        req = s.pending
        assert req is not None
        if s.resume_req is not None:
            req = s.resume_req
        self.stats["escalations"] += 1
        rep.handoffs.append((s.name, req.task_id, req.subtask_index, why))
        s.pending = None
        s.pending_volume = None
        s.resume_req = None
        s.waiting = None
        s.wait_cycles = 0
        s.resolutions = 0

    def _retreat_for(self, o: _Slot, waiters: Sequence[_Slot], rep: CycleReport) -> bool:
        """A waiter of ``o`` retreats to its park pose so that ``o`` can clear for it once it
        has gone (``o.clear_for``); the waiter's request stays pending. False: none can."""
        for s in waiters:
            keep = s.pending_volume
            if (
                not s.in_bundle
                and s.active is None
                and keep is not None
                and o.clear_for is None
                and self._park(s, rep, reason=f"retreat: let {o.name} clear")
            ):
                o.clear_for = (s.name, keep.copy())
                self._note_resolution(s, [s], rep, f"{s.name} retreated to let {o.name} clear")
                return True
        return False

    def clearing_pose_exists(self, robot: str, keep: NDArray[np.bool_]) -> bool:
        """Whether ``robot`` has a roadmap vertex whose body clears ``keep`` (no path check;
        a planner without a roadmap counts as yes)."""
        s = self._slots[robot]
        rm = getattr(s.planner, "roadmap", None)
        Q = getattr(rm, "q", None)
        if Q is None:
            return True
        half = 0.5 * self.cfg.inflate_m + self.grid.resolution
        for i in self._clearing_candidates(s, keep)[:1000]:
            if not np.any(self._volume(s, np.asarray(Q[int(i)], dtype=np.float64), half) & keep):
                return True
        return False

    def request_yield(self, robot: str, for_robot: str) -> bool:
        """Standoff resolution: ``robot`` gives way to ``for_robot`` at the next cycle (its RM,
        if any, goes back to pending; it moves to its park pose or a clearing pose of the other
        robot's goal). False if it cannot move now (bundle, non-reactive motion, parking)."""
        s = self._slots[robot]
        if s.in_bundle or s.parking or (s.active is not None and s.active.kind != SubtaskType.RM):
            return False
        self._yields.append((robot, for_robot))
        return True

    def _clear_for(
        self,
        o: _Slot,
        waiters: Sequence[_Slot],
        rep: CycleReport,
        reason: str,
        keep: NDArray[np.bool_] | None = None,
        quick: bool = False,
    ) -> bool | None:
        """Move ``o`` so that it no longer blocks ``waiters`` (rung 1). True if it was sent.

        Its park pose if it is not there and that pose clears every waiter's volume, else the
        nearest clearing pose of its roadmap. False: no such pose / path exists now (with
        ``quick``: none whose clearing move takes at most ``quick_clear_s``; a slower one found
        is kept for a call without ``quick`` in the same cycle). None: not tried now (``o`` is
        parking, in a bundle, runs a non-reactive motion, or a failed search backs off).
        """
        if o.parking or o.in_bundle:
            return None
        if o.active is not None and o.active.kind != SubtaskType.RM:
            return None
        if keep is None:
            keep = np.zeros(self._n_vox, dtype=bool)
        for w in waiters:
            if w.pending_volume is not None:
                keep |= w.pending_volume
            elif w.pending is not None:
                v = self._request_volume(w, w.pending)
                if v is not None:
                    keep |= v
        half = 0.5 * self.cfg.inflate_m
        names = ", ".join(w.name for w in waiters)
        if not self._at(o, o.park_q) and not np.any(self._volume(o, o.park_q, half) & keep):
            if self._park(o, rep, reason=reason):
                self._note_resolution(o, waiters, rep, f"parked {o.name}")
                return True
        if self._now < o.clear_retry_t:
            return None
        tag = np.packbits(keep).tobytes()
        cyc = int(self.stats["cycles"])
        sc = o.slow_clear
        if not quick and sc is not None and sc[0] == cyc and sc[1] == tag:
            path: NDArray[np.float64] | None = sc[2]
        else:
            path, slow = self._clearing_path(o, keep, self.cfg.quick_clear_s if quick else None)
            o.slow_clear = (cyc, tag, slow) if slow is not None else None
            if path is None and slow is not None:
                return False  # only a slow detour: the caller tries its alternatives first
        o.slow_clear = None
        if path is None:
            self.stats["refused_resolutions"] += 1
            o.clear_retry_t = self._now + 1.0  # the search is not cheap: back off
            return False
        self._send_move(o, rep, path, f"{reason}: clear for {names}")
        self.stats["clearing_moves"] += 1
        self._note_resolution(o, waiters, rep, f"moved {o.name} to a clearing pose")
        return True

    def _yield(self, y: _Slot, x: _Slot, rep: CycleReport) -> bool | None:
        """``y`` clears the way for ``x`` (standoff): keep clear ``x``'s goal reservation (or
        its pending goal volume) and its body."""
        keep = np.zeros(self._n_vox, dtype=bool)
        if x.reservation is not None:
            keep |= x.reservation
        elif x.pending_volume is not None:
            keep |= x.pending_volume
        elif x.active is not None and x.active.q_goal is not None:
            keep |= self._volume(x, x.active.q_goal, 0.5 * self.cfg.inflate_m)
        assert x.body is not None
        keep |= x.body
        return self._clear_for(y, [], rep, reason=f"standoff with {x.name}", keep=keep)

    def _note_resolution(
        self, o: _Slot, waiters: Sequence[_Slot], rep: CycleReport, what: str
    ) -> None:
        for w in waiters:
            if w.last_resolution_cycle != self.stats["cycles"]:
                w.resolutions += 1  # at most one per cycle, however many robots were moved
                w.last_resolution_cycle = self.stats["cycles"]
            rep.resolutions.append((w.name, o.name, what))

    def _at(self, s: _Slot, q: NDArray[np.float64], tol_rad: float = 1e-2) -> bool:
        return bool(np.max(np.abs(s.q - q)) <= tol_rad)

    def _clearing_path(
        self, o: _Slot, keep: NDArray[np.bool_], max_s: float | None = None
    ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """A planned path for ``o`` to the nearest roadmap vertex whose inflated body clears
        ``keep`` (and the other robots' bodies and reservations): ``(path, None)``, or
        ``(None, None)`` if there is none.

        ``max_s``: only a path whose nominal LSPB duration is at most this [s] is returned;
        ``(None, slow)`` when the candidates only gave longer ones (``slow``: the fastest).
        """
        from .roadmap import PlanStatus

        rm = getattr(o.planner, "roadmap", None)
        Q = getattr(rm, "q", None)
        if Q is None or len(Q) == 0:
            return None, None
        Q = np.asarray(Q, dtype=float)
        cand = self._clearing_candidates(o, keep)
        occ = self._occupied_for(o)
        others = np.zeros(self._n_vox, dtype=bool)
        for x in self._slots.values():
            if x is not o:
                assert x.body is not None
                others |= x.body
                if x.reservation is not None:
                    others |= x.reservation
                if x.pending_volume is not None:
                    others |= x.pending_volume
        half = 0.5 * self.cfg.inflate_m
        tried = 0
        slow: NDArray[np.float64] | None = None
        slow_s = float("inf")
        for i in cand:
            if tried >= self.cfg.clearing_candidates:
                break
            qv = Q[int(i)]
            if float(np.max(np.abs(qv - o.q))) < self.cfg.min_move_rad:
                continue  # a move that changes (almost) nothing is not a resolution
            # one voxel of margin: the robot stops within the local planner's goal tolerance
            vol = self._volume(o, qv, half + self.grid.resolution)
            if np.any(vol & keep) or np.any(vol & others):
                continue
            tried += 1
            res = o.planner.plan(o.q.copy(), qv.copy(), occ)
            self.stats["plans"] += 1
            if res.status == PlanStatus.OK:
                path = np.asarray(res.path, dtype=float)
                if max_s is None:
                    return path, None
                dur = _path_duration(o.model, path)
                if dur <= max_s:
                    return path, None
                if dur < slow_s:
                    slow, slow_s = path, dur
        return None, slow

    def _clearing_candidates(self, o: _Slot, keep: NDArray[np.bool_]) -> NDArray[np.int64]:
        """Roadmap vertices of ``o`` whose stored body voxels do not touch ``keep``, nearest
        (weighted joint metric, from its measured configuration) first."""
        rm = o.planner.roadmap
        Q = np.asarray(rm.q, dtype=float)
        ok = np.ones(Q.shape[0], dtype=bool)
        ptr = getattr(rm, "vox2vert_indptr", None)
        v2v = getattr(rm, "vox2vert", None)
        ids = np.flatnonzero(keep)
        if ptr is not None and v2v is not None and ids.size:
            lo = np.asarray(ptr)[ids]
            n = np.asarray(ptr)[ids + 1] - lo
            tot = int(n.sum())
            if tot:
                starts = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n)
                ok[np.asarray(v2v)[starts + np.arange(tot)]] = False
        w = np.asarray(getattr(rm, "weights", np.ones(Q.shape[1])), dtype=float)
        d = np.linalg.norm((Q - o.q) * w, axis=1)
        cand = np.flatnonzero(ok)
        return cand[np.argsort(d[cand], kind="stable")]

    def _park(self, s: _Slot, rep: CycleReport, reason: str = "deadlock") -> bool:
        """Send ``s`` to its parking configuration (reactive). Its pending request stays.

        ``reason``: ``deadlock`` (a wait-for cycle), ``blocking`` (an idle robot others
        wait for) or ``idle`` (nothing to do: clear the shared workspace).

        Refused (False): ``s`` is already at its park pose (that would change nothing), is
        parking or in a bundle, runs a non-reactive motion, the park pose lies in another
        robot's reservation or pending volume (parking *into* someone's goal), or there is no
        path home now.
        """
        if s.parking or s.in_bundle:
            return False
        if s.active is not None and s.active.kind != SubtaskType.RM:
            return False
        if self._at(s, s.park_q):
            self.stats["refused_resolutions"] += 1
            return False
        home = self._volume(s, s.park_q, 0.5 * self.cfg.inflate_m)
        for o in self._slots.values():
            if o is s:
                continue
            if (o.reservation is not None and np.any(home & o.reservation)) or (
                o.pending_volume is not None and np.any(home & o.pending_volume)
            ):
                return False
        occ = self._occupied_for(s)
        res = s.planner.plan(s.q.copy(), s.park_q, occ)
        from .roadmap import PlanStatus

        if res.status != PlanStatus.OK:
            return False
        self._send_move(s, rep, np.asarray(res.path, dtype=float), reason)
        self.stats["parks"] += 1
        return True

    def _send_move(
        self, s: _Slot, rep: CycleReport, path: NDArray[np.float64], reason: str
    ) -> None:
        """A reactive retreat (park or clearing pose); an RM in progress goes back to pending."""
        if s.active is not None:
            s.pending = s.active
            s.pending_volume = None
            s.active = None
        s.reservation = None
        s.waiting = None
        s.wait_cycles = 0
        s.parking = True
        s.displaced = True
        s.move_reason = reason
        seq = self._next_seq()
        s.active_seq = seq
        rep.parked.append(s.name)
        rep.park_reasons.append(reason)
        rep.commands.append(
            PlanCommand(
                robot=s.name,
                seq=seq,
                kind=SubtaskType.RM,
                path=path,
                reactive=True,
                speed_scale=1.0,
                duration_s=0.0,
                task_id="",
                subtask_index=-1,
                park=True,
            )
        )


def _path_duration(model: Any, path: NDArray[np.float64]) -> float:
    """Nominal duration of a joint path [s]: LSPB at the model's limits (a model without
    limits: the ∞-norm length at 1 rad/s)."""
    dq_max = getattr(model, "dq_max", None)
    ddq_max = getattr(model, "ddq_max", None)
    if dq_max is None or ddq_max is None:
        P = np.atleast_2d(path)
        return float(np.sum(np.max(np.abs(np.diff(P, axis=0)), axis=1))) if len(P) > 1 else 0.0
    from .trajectory import plan_lspb

    return float(plan_lspb(path, dq_max, ddq_max).duration)


def _start_pose(req: MotionRequest) -> NDArray[np.float64] | None:
    """The configuration a non-reactive request was resolved from (first row of its path)."""
    p = req.path if req.path is not None else req.volume_path
    if p is None:
        return None
    p = np.atleast_2d(np.asarray(p, dtype=float))
    return p[0] if p.shape[0] else None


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
