r"""The Task Planner: DAG state, breadth-first allocation of tasks to free robots.

State per task (:class:`TaskState`)::

    PENDING --deps resolved, run_if true, wait_event arrived--> READY --assigned--> RUNNING --> DONE
       |                                                                  |
       +--run_if false / all deps skipped / a dep failed--> SKIPPED       +--fail_task--> FAILED

Dependencies. A task's dependencies are *resolved* when each is DONE, SKIPPED or FAILED.
Then, in this order:

1. a dependency FAILED -> the task is SKIPPED ("dependency 'x' failed"): what it needs
   did not happen;
2. it has dependencies and **all** of them were SKIPPED -> SKIPPED (the branch it is on
   is dead); a SKIPPED dependency next to a DONE one counts as satisfied (the task also
   depends on a live branch: a join after ``place_3`` *or* ``discard_3``);
3. ``run_if = {task, outcome}`` and that task did not end DONE with that outcome ->
   SKIPPED (``run_if.task`` is always a dependency);
4. otherwise READY as soon as its ``wait_event`` (if any) has arrived
   (:meth:`TaskPlanner.event`; events may arrive before they are needed).

Skips propagate transitively. Skipped tasks are reported with their reason
(:meth:`TaskPlanner.summary`).

Breadth-first order. Multi-source BFS over the dependency edges (parent -> child), from
the roots (tasks without dependencies) in declaration order, children in declaration order,
gives each task a level (shortest dependency distance from a root) and a discovery index.
Ready tasks are offered in the order (level, -priority, discovery index) — the paper's BFS,
with the task ``priority`` hint breaking ties inside a level. Fixed at construction.

Allocation (one planning cycle, :meth:`TaskPlanner.next_tasks`). The free robots are served
one after another in the order of the priority rule; each takes the first READY task in BFS
order, not yet taken in this cycle, that

* allows it (``robots``),
* is not pinned to another robot: ``same_robot_as = 'pick_3'`` pins a task to the robot that
  did ``pick_3`` (if ``pick_3`` was SKIPPED the pin is void),
* and, if the robot *holds a part* — it has pinned work that is not finished — is pinned to
  it: a robot holding gear 3 never picks gear 4; its pinned work comes first, and it idles
  while that work is not ready yet.

Priority rules (:class:`PriorityRule`, configurable):

* ``FIXED`` (default): by fixed robot priority — ``priorities`` (larger value = higher
  priority) if given, else the order of ``robots``; ties by the order of ``robots``.
* ``LEAST_BUSY``: the robot with the least accumulated busy time (sum of its finished tasks'
  durations, start at assignment, end at completion) first; ties by fixed priority.
* ``LONGEST_IDLE``: the robot that has been idle longest (earliest last completion) first;
  ties by fixed priority.

:meth:`TaskPlanner.robot_priority` gives the fixed rank (0 = highest), the ordering the
Motion Coordinator uses for goal overlaps.

Sub-tasks are released in order: :meth:`TaskPlanner.current_subtask` gives the robot's
current sub-task (resolved for it: ``camera_{robot}`` -> ``camera_r1``) with the bundle it
belongs to (:class:`~multiflex_core.tasks.BundleSpan`, recorded in each
:class:`Assignment` for the coordinator); :meth:`TaskPlanner.subtask_done` must be called
for that index and advances; the last one completes the task. A sub-task that declares
``outcomes`` reports one (or the default: ``simulated_outcome``, else the first declared);
the task's outcome is the last one reported.

Deterministic: no randomness, no iteration over hash-ordered sets; ties are broken by robot
order and task order. Misuse (unknown robot, reporting a sub-task that is not current) raises
:class:`TaskPlannerError`.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, IntEnum
from typing import Any

from multiflex_core.errors import JobSpecError, MultiflexError
from multiflex_core.tasks import BundleSpan, JobSpec, Subtask, Task, validate_graph

__all__ = [
    "Assignment",
    "PlannerSummary",
    "PriorityRule",
    "SubtaskRelease",
    "TaskPlanner",
    "TaskPlannerError",
    "TaskState",
]


class TaskPlannerError(MultiflexError):
    """The Task Planner was used inconsistently (a programming / protocol error)."""


class TaskState(IntEnum):
    """State of one task."""

    PENDING = 0
    READY = 1
    RUNNING = 2
    DONE = 3
    SKIPPED = 4
    FAILED = 5

    @property
    def terminal(self) -> bool:
        """DONE, SKIPPED or FAILED."""
        return self >= TaskState.DONE


class PriorityRule(Enum):
    """Order in which free robots are served in one planning cycle (module docstring)."""

    FIXED = "fixed"
    LEAST_BUSY = "least_busy"
    LONGEST_IDLE = "longest_idle"


@dataclass(frozen=True, slots=True)
class Assignment:
    """A task given to a robot.

    Attributes:
        robot: the robot.
        task_id: the task.
        subtasks: its sub-tasks resolved for the robot (``{robot}`` substituted).
        bundles: its bundles (sub-task index ranges) for the Motion Coordinator.
        t_s: planning time of the assignment [s].
        pinned: the task was pinned to this robot (``same_robot_as``).
        part: the task's part number, or None.
    """

    robot: str
    task_id: str
    subtasks: tuple[Subtask, ...]
    bundles: tuple[BundleSpan, ...]
    t_s: float
    pinned: bool = False
    part: int | None = None

    def bundle_at(self, index: int) -> BundleSpan | None:
        """The bundle sub-task ``index`` belongs to, or None."""
        for b in self.bundles:
            if b.first <= index <= b.last:
                return b
        return None


@dataclass(frozen=True, slots=True)
class SubtaskRelease:
    """The sub-task a robot is to execute now.

    Attributes:
        robot: the robot.
        task_id: its task.
        index: sub-task index in the task.
        subtask: the sub-task, resolved for the robot.
        bundle: the bundle it is part of, or None.
        last: it is the task's last sub-task.
    """

    robot: str
    task_id: str
    index: int
    subtask: Subtask
    bundle: BundleSpan | None
    last: bool

    @property
    def starts_bundle(self) -> bool:
        """First sub-task of a bundle (reserve the whole bundle now)."""
        return self.bundle is not None and self.bundle.first == self.index


@dataclass(frozen=True, slots=True)
class PlannerSummary:
    """Counts and reasons (a snapshot).

    Attributes:
        total: number of tasks.
        counts: tasks per state name (``"PENDING"`` ... ``"FAILED"``).
        done_per_robot: DONE tasks per robot.
        busy_s_per_robot: accumulated busy time per robot [s].
        skipped: (task id, reason) of SKIPPED tasks, in declaration order.
        failed: (task id, reason) of FAILED tasks, in declaration order.
        complete: every task is DONE, SKIPPED or FAILED.
    """

    total: int
    counts: Mapping[str, int]
    done_per_robot: Mapping[str, int]
    busy_s_per_robot: Mapping[str, float]
    skipped: tuple[tuple[str, str], ...]
    failed: tuple[tuple[str, str], ...]
    complete: bool

    @property
    def done(self) -> int:
        """Number of DONE tasks."""
        return self.counts["DONE"]

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON / msgpack)."""
        return {
            "total": self.total,
            "counts": dict(self.counts),
            "done_per_robot": dict(self.done_per_robot),
            "busy_s_per_robot": dict(self.busy_s_per_robot),
            "skipped": [{"task": t, "reason": r} for t, r in self.skipped],
            "failed": [{"task": t, "reason": r} for t, r in self.failed],
            "complete": self.complete,
        }


@dataclass(slots=True)
class _Running:
    index: int
    assignment: Assignment
    current: int = 0
    t_start: float = 0.0
    outcome: str | None = None
    outcome_reported: bool = field(default=False)


def _bfs_order(
    tasks: Sequence[Task], index: Mapping[str, int], children: Sequence[Sequence[int]]
) -> list[int]:
    """Multi-source BFS from the roots; returns tasks sorted by (level, -priority, discovery)."""
    n = len(tasks)
    level = [-1] * n
    discovery = [0] * n
    queue = [k for k in range(n) if not tasks[k].depends_on]
    for k in queue:
        level[k] = 0
    head = 0
    while head < len(queue):
        k = queue[head]
        discovery[k] = head
        head += 1
        for c in children[k]:
            if level[c] < 0:
                level[c] = level[k] + 1
                queue.append(c)
    return sorted(range(n), key=lambda k: (level[k], -tasks[k].priority, discovery[k]))


class TaskPlanner:
    """DAG state and breadth-first task allocation (see the module docstring).

    Args:
        job: the validated job.
        robots: the robots this planner allocates to, in fixed-priority order (the first is
            the highest unless ``priorities`` says otherwise). May be a subset of the
            cell's robots (a single-robot baseline run).
        priority_rule: a :class:`PriorityRule` or its value string.
        priorities: optional fixed priority per robot, larger = higher (a cell's
            ``[[robots]] priority``); robots not listed get 0.

    Raises:
        JobSpecError: a task no robot of ``robots`` may do; graph errors
            (:func:`~multiflex_core.tasks.validate_graph`).
        TaskPlannerError: empty or duplicate robots, unknown rule.
    """

    def __init__(
        self,
        job: JobSpec,
        robots: Sequence[str],
        priority_rule: PriorityRule | str = PriorityRule.FIXED,
        priorities: Mapping[str, float] | None = None,
    ) -> None:
        if not robots:
            raise TaskPlannerError("a Task Planner needs at least one robot")
        if len(set(robots)) != len(robots):
            raise TaskPlannerError(f"robots listed twice: {list(robots)}")
        try:
            self.rule = PriorityRule(priority_rule)
        except ValueError as e:
            names = ", ".join(r.value for r in PriorityRule)
            raise TaskPlannerError(
                f"unknown priority rule '{priority_rule}' (known: {names})"
            ) from e
        validate_graph(job.tasks)
        self.job = job
        self.robots: tuple[str, ...] = tuple(robots)
        tasks = job.tasks
        n = len(tasks)
        self._tasks = tasks
        self._index = {t.id: k for k, t in enumerate(tasks)}
        pr = dict(priorities or {})
        order = sorted(
            range(len(self.robots)), key=lambda k: (-float(pr.get(self.robots[k], 0.0)), k)
        )
        self._fixed_rank = {self.robots[k]: rank for rank, k in enumerate(order)}
        robot_set = set(self.robots)
        self._allowed: list[frozenset[str]] = []
        for t in tasks:
            allowed = frozenset(r for r in t.robots if r in robot_set)
            if not allowed:
                raise JobSpecError(
                    t.id,
                    "robots",
                    f"none of its robots ({', '.join(t.robots)}) is run by this planner "
                    f"({', '.join(self.robots)})",
                )
            self._allowed.append(allowed)
        self._deps = [[self._index[d] for d in t.depends_on] for t in tasks]
        self._children: list[list[int]] = [[] for _ in range(n)]
        for k, ds in enumerate(self._deps):
            for d in ds:
                self._children[d].append(k)
        self._pin_src = [
            self._index[t.same_robot_as] if t.same_robot_as is not None else -1 for t in tasks
        ]
        self._pin_children: list[list[int]] = [[] for _ in range(n)]
        for k, s in enumerate(self._pin_src):
            if s >= 0:
                self._pin_children[s].append(k)
        order_bfs = _bfs_order(tasks, self._index, self._children)
        self._rank = [0] * n
        for r, k in enumerate(order_bfs):
            self._rank[k] = r
        self._bfs = tuple(order_bfs)

        self._state = [TaskState.PENDING] * n
        self._open_deps = [len(ds) for ds in self._deps]
        self._deps_ok = [False] * n
        self._robot_of: list[str | None] = [None] * n
        self._pin_robot: list[str | None] = [None] * n
        self._outcome: list[str | None] = [None] * n
        self._reason: list[str] = [""] * n
        self._t_start = [0.0] * n
        self._t_end = [0.0] * n
        self._ready: list[tuple[int, int]] = []  # (bfs rank, task index), sorted
        self._events: dict[str, float | None] = {}
        self._waiting: dict[str, list[int]] = {}
        self._running: dict[str, _Running] = {}
        self._held: dict[str, int] = {r: 0 for r in self.robots}
        self._busy: dict[str, float] = {r: 0.0 for r in self.robots}
        self._idle_since: dict[str, float] = {r: float("-inf") for r in self.robots}
        self._done_per_robot: dict[str, int] = {r: 0 for r in self.robots}
        self._n_terminal = 0
        self._now = 0.0
        for k in range(n):
            if not self._deps[k]:
                self._resolve(k)

    # ------------------------------------------------------------------ queries
    @property
    def bfs_order(self) -> tuple[str, ...]:
        """Task ids in the order ready tasks are offered."""
        return tuple(self._tasks[k].id for k in self._bfs)

    def state(self, task_id: str) -> TaskState:
        """State of a task."""
        return self._state[self._idx(task_id)]

    def states(self) -> dict[str, TaskState]:
        """State of every task, in declaration order."""
        return {t.id: self._state[k] for k, t in enumerate(self._tasks)}

    def robot_of(self, task_id: str) -> str | None:
        """The robot a task was assigned to (None if not yet)."""
        return self._robot_of[self._idx(task_id)]

    def outcome_of(self, task_id: str) -> str | None:
        """The outcome a task ended with (None if none / not yet)."""
        return self._outcome[self._idx(task_id)]

    def reason(self, task_id: str) -> str:
        """Why a task was SKIPPED or FAILED ('' otherwise)."""
        return self._reason[self._idx(task_id)]

    def running(self, robot: str) -> Assignment | None:
        """The robot's running assignment, or None."""
        self._check_robot(robot)
        r = self._running.get(robot)
        return r.assignment if r is not None else None

    def allowed(self, task_id: str) -> frozenset[str]:
        """The robots that may still do a task (its ``robots`` minus those dropped)."""
        return self._allowed[self._idx(task_id)]

    def is_pinned(self, task_id: str) -> bool:
        """The task is pinned to a robot (``same_robot_as`` resolved)."""
        return self._pin_robot[self._idx(task_id)] is not None

    def disallow(self, task_id: str, robot: str, reason: str, t: float | None = None) -> bool:
        """Drop ``robot`` from the robots that may do a (not yet running) task.

        If no allowed robot remains the task FAILS with ``reason`` (dependents are skipped).

        Returns:
            True if the task failed because of it.

        Raises:
            TaskPlannerError: unknown task or robot, or the task runs on that robot.
        """
        k = self._idx(task_id)
        self._check_robot(robot)
        if self._state[k].terminal:
            return False
        if self._state[k] is TaskState.RUNNING and self._robot_of[k] == robot:
            raise TaskPlannerError(f"task '{task_id}' runs on robot '{robot}': give it back first")
        self._allowed[k] = self._allowed[k] - {robot}
        if not self._allowed[k] and self._state[k] is not TaskState.RUNNING:
            self.fail_task(task_id, reason, t)
            return True
        return False

    def give_back(self, robot: str, task_id: str, reason: str, t: float | None = None) -> bool:
        """The robot cannot do its running task: offer it to another allowed robot.

        The robot is dropped from the task's allowed robots and the task becomes READY again
        (it restarts at its first sub-task on the next robot). Only for a task that is not
        pinned to the robot; with no other allowed robot the task FAILS with ``reason``.

        Returns:
            True if the task was given back (READY), False if it failed.

        Raises:
            TaskPlannerError: the robot does not run that task.
        """
        r = self._running_task(robot, task_id)
        k = r.index
        tt = self._now if t is None else float(t)
        rest = self._allowed[k] - {robot}
        if self._pin_robot[k] is not None or not rest:
            why = reason if not rest else f"{reason} (pinned to '{robot}')"
            self.fail_task(task_id, why if rest else f"{reason}; no other allowed robot", tt)
            return False
        del self._running[robot]
        self._busy[robot] += max(0.0, tt - r.t_start)
        self._idle_since[robot] = tt
        self._allowed[k] = rest
        self._robot_of[k] = None
        self._make_ready(k)
        return True

    def holds_part(self, robot: str) -> bool:
        """The robot has pinned work that is not finished (it holds the part)."""
        self._check_robot(robot)
        return self._held[robot] > 0

    def ready_tasks(self) -> tuple[str, ...]:
        """READY task ids in BFS order."""
        return tuple(self._tasks[k].id for _, k in self._ready)

    def waiting_for_events(self) -> dict[str, tuple[str, ...]]:
        """Event name -> tasks whose dependencies are resolved but wait for it."""
        return {e: tuple(self._tasks[k].id for k in ks) for e, ks in self._waiting.items() if ks}

    def events_arrived(self) -> dict[str, float | None]:
        """Events that arrived, with their time (None if not given)."""
        return dict(self._events)

    def robot_priority(self, robot: str) -> int:
        """Fixed priority rank of a robot, 0 = highest (what the coordinator uses)."""
        self._check_robot(robot)
        return self._fixed_rank[robot]

    def service_order(self, robots: Iterable[str] | None = None) -> list[str]:
        """Robots in the order the priority rule serves them now (all robots by default)."""
        rs = list(self.robots if robots is None else robots)
        for r in rs:
            self._check_robot(r)
        fixed = self._fixed_rank
        if self.rule is PriorityRule.LEAST_BUSY:
            return sorted(rs, key=lambda r: (self._busy[r], fixed[r]))
        if self.rule is PriorityRule.LONGEST_IDLE:
            return sorted(rs, key=lambda r: (self._idle_since[r], fixed[r]))
        return sorted(rs, key=lambda r: fixed[r])

    def is_complete(self) -> bool:
        """Every task is DONE, SKIPPED or FAILED."""
        return self._n_terminal == len(self._tasks)

    def summary(self) -> PlannerSummary:
        """Counts per state and per robot, skipped / failed tasks with reasons."""
        counts = {s.name: 0 for s in TaskState}
        for s in self._state:
            counts[s.name] += 1
        return PlannerSummary(
            total=len(self._tasks),
            counts=counts,
            done_per_robot=dict(self._done_per_robot),
            busy_s_per_robot=dict(self._busy),
            skipped=tuple(
                (t.id, self._reason[k])
                for k, t in enumerate(self._tasks)
                if self._state[k] is TaskState.SKIPPED
            ),
            failed=tuple(
                (t.id, self._reason[k])
                for k, t in enumerate(self._tasks)
                if self._state[k] is TaskState.FAILED
            ),
            complete=self.is_complete(),
        )

    # ------------------------------------------------------------------ allocation
    def next_tasks(self, free_robots: Iterable[str], t: float) -> list[Assignment]:
        """One planning cycle: give each free robot its next task (see the module docstring).

        Args:
            free_robots: robots with nothing to do; robots that still run a task are ignored.
            t: planning time [s] (recorded as the tasks' start).

        Returns:
            The new assignments, in the order the robots were served (may be empty).
        """
        self._now = float(t)
        free = [
            r for r in dict.fromkeys(free_robots) if self._check_robot(r) and r not in self._running
        ]
        out: list[Assignment] = []
        taken: list[int] = []
        for robot in self.service_order(free):
            hold = self._held[robot] > 0
            for _, k in self._ready:
                if k in taken or robot not in self._allowed[k]:
                    continue
                pin = self._pin_robot[k]
                if pin is not None and pin != robot:
                    continue
                if hold and pin != robot:
                    continue
                taken.append(k)
                out.append(self._assign(k, robot))
                break
        for k in taken:
            self._remove_ready(k)
        return out

    def _assign(self, k: int, robot: str) -> Assignment:
        task = self._tasks[k]
        a = Assignment(
            robot=robot,
            task_id=task.id,
            subtasks=task.resolved_subtasks(robot),
            bundles=task.bundles,
            t_s=self._now,
            pinned=self._pin_robot[k] is not None,
            part=task.part,
        )
        self._state[k] = TaskState.RUNNING
        self._robot_of[k] = robot
        self._t_start[k] = self._now
        self._running[robot] = _Running(k, a, t_start=self._now)
        return a

    def current_subtask(self, robot: str) -> SubtaskRelease | None:
        """The sub-task the robot is to execute now (None if it runs no task)."""
        self._check_robot(robot)
        r = self._running.get(robot)
        if r is None:
            return None
        a = r.assignment
        return SubtaskRelease(
            robot,
            a.task_id,
            r.current,
            a.subtasks[r.current],
            a.bundle_at(r.current),
            r.current == len(a.subtasks) - 1,
        )

    def subtask_done(
        self, robot: str, task_id: str, idx: int, outcome: str | None = None, t: float | None = None
    ) -> bool:
        """Report sub-task ``idx`` of the robot's running task finished.

        Args:
            robot: the robot.
            task_id: its running task.
            idx: the current sub-task index (sub-tasks finish in order).
            outcome: the action's outcome, for sub-tasks that declare ``outcomes``
                (None: the default — ``simulated_outcome``, else the first declared).
            t: time [s] (default: the last planning time).

        Returns:
            True when this completed the task (it is DONE now).

        Raises:
            TaskPlannerError: the robot does not run that task, ``idx`` is not the current
                sub-task, or the outcome is not declared.
        """
        r = self._running_task(robot, task_id)
        if idx != r.current:
            raise TaskPlannerError(
                f"robot '{robot}', task '{task_id}': sub-task {idx} reported done, but the current one is {r.current}"
            )
        sub = r.assignment.subtasks[idx]
        if sub.outcomes:
            out = outcome if outcome is not None else sub.default_outcome
            if out not in sub.outcomes:
                raise TaskPlannerError(
                    f"task '{task_id}', sub-task {idx}: outcome '{out}' is not one of {list(sub.outcomes)}"
                )
            r.outcome = out
            r.outcome_reported = True
        elif outcome is not None:
            r.outcome = outcome
        r.current += 1
        if r.current == len(r.assignment.subtasks):
            self._complete(robot, r, t)
            return True
        return False

    def task_done(
        self, robot: str, task_id: str, outcome: str | None = None, t: float | None = None
    ) -> None:
        """Mark the robot's running task DONE (whatever sub-tasks remain).

        Args:
            robot: the robot.
            task_id: its running task.
            outcome: the task's outcome (None: the last reported, else the default of its
                last branching sub-task).
            t: time [s] (default: the last planning time).

        Raises:
            TaskPlannerError: the robot does not run that task, or the outcome is not declared.
        """
        r = self._running_task(robot, task_id)
        task = self._tasks[r.index]
        if outcome is not None:
            if task.outcomes and outcome not in task.outcomes:
                raise TaskPlannerError(
                    f"task '{task_id}': outcome '{outcome}' is not one of {list(task.outcomes)}"
                )
            r.outcome = outcome
            r.outcome_reported = True
        self._complete(robot, r, t)

    def fail_task(self, task_id: str, reason: str, t: float | None = None) -> None:
        """Mark a task FAILED (its robot becomes free; dependents are SKIPPED).

        Raises:
            TaskPlannerError: unknown task, or it already ended.
        """
        k = self._idx(task_id)
        if self._state[k].terminal:
            raise TaskPlannerError(f"task '{task_id}' already ended ({self._state[k].name})")
        tt = self._now if t is None else float(t)
        robot = self._robot_of[k]
        if self._state[k] is TaskState.RUNNING and robot is not None:
            self._busy[robot] += max(0.0, tt - self._t_start[k])
            self._idle_since[robot] = tt
            del self._running[robot]
        if self._state[k] is TaskState.READY:
            self._remove_ready(k)
        self._unwait(k)
        self._t_end[k] = tt
        self._terminate(k, TaskState.FAILED, reason or "failed")

    def event(self, name: str, t: float | None = None) -> list[str]:
        """An external event arrived (e.g. ``part_3_arrived``).

        Args:
            name: event name (undeclared names are recorded too).
            t: arrival time [s], for reports.

        Returns:
            Ids of tasks that became READY.
        """
        if name in self._events:
            return []
        self._events[name] = None if t is None else float(t)
        woken = self._waiting.pop(name, [])
        out = []
        for k in woken:
            if self._state[k] is TaskState.PENDING:
                self._make_ready(k)
                out.append(self._tasks[k].id)
        return out

    # ------------------------------------------------------------------ internals
    def _idx(self, task_id: str) -> int:
        try:
            return self._index[task_id]
        except KeyError:
            raise TaskPlannerError(f"unknown task '{task_id}'") from None

    def _check_robot(self, robot: str) -> bool:
        if robot not in self._fixed_rank:
            raise TaskPlannerError(
                f"unknown robot '{robot}' (this planner runs: {', '.join(self.robots)})"
            )
        return True

    def _running_task(self, robot: str, task_id: str) -> _Running:
        self._check_robot(robot)
        r = self._running.get(robot)
        if r is None or self._tasks[r.index].id != task_id:
            now = f"'{self._tasks[r.index].id}'" if r is not None else "nothing"
            raise TaskPlannerError(f"robot '{robot}' does not run task '{task_id}' (it runs {now})")
        return r

    def _complete(self, robot: str, r: _Running, t: float | None) -> None:
        k = r.index
        task = self._tasks[k]
        tt = self._now if t is None else float(t)
        if not r.outcome_reported and task.outcomes:
            for s in reversed(task.subtasks):
                if s.outcomes:
                    r.outcome = s.default_outcome
                    break
        self._outcome[k] = r.outcome
        del self._running[robot]
        self._busy[robot] += max(0.0, tt - r.t_start)
        self._idle_since[robot] = tt
        self._done_per_robot[robot] += 1
        self._t_end[k] = tt
        # pins: tasks pinned to this one now belong to this robot (it holds the part)
        for c in self._pin_children[k]:
            if not self._state[c].terminal:
                self._pin_robot[c] = robot
                self._held[robot] += 1
        self._terminate(k, TaskState.DONE, "")

    def _terminate(self, k0: int, state: TaskState, reason: str) -> None:
        """Set a terminal state and resolve dependents (transitive skips), iteratively."""
        work = [(k0, state, reason)]
        while work:
            k, st, why = work.pop()
            self._state[k] = st
            self._reason[k] = why
            self._n_terminal += 1
            pin = self._pin_robot[k]
            if pin is not None:
                self._held[pin] -= 1
            for c in self._children[k]:
                self._open_deps[c] -= 1
                if self._open_deps[c] == 0 and self._state[c] is TaskState.PENDING:
                    skip = self._skip_reason(c)
                    if skip is not None:
                        work.append((c, TaskState.SKIPPED, skip))
                    else:
                        self._deps_ok[c] = True
                        self._wait_or_ready(c)

    def _resolve(self, k: int) -> None:
        skip = self._skip_reason(k)
        if skip is not None:
            self._terminate(k, TaskState.SKIPPED, skip)
        else:
            self._deps_ok[k] = True
            self._wait_or_ready(k)

    def _skip_reason(self, k: int) -> str | None:
        deps = self._deps[k]
        for d in deps:
            if self._state[d] is TaskState.FAILED:
                return f"dependency '{self._tasks[d].id}' failed"
        if deps and all(self._state[d] is TaskState.SKIPPED for d in deps):
            return "all its dependencies were skipped"
        ri = self._tasks[k].run_if
        if ri is not None:
            j = self._index[ri.task]
            if self._state[j] is not TaskState.DONE:
                return f"run_if: '{ri.task}' was {self._state[j].name.lower()}"
            if self._outcome[j] != ri.outcome:
                return f"run_if: '{ri.task}' outcome '{self._outcome[j]}' is not '{ri.outcome}'"
        return None

    def _wait_or_ready(self, k: int) -> None:
        ev = self._tasks[k].wait_event
        if ev is None or ev in self._events:
            self._make_ready(k)
        else:
            self._waiting.setdefault(ev, []).append(k)

    def _unwait(self, k: int) -> None:
        ev = self._tasks[k].wait_event
        if ev is not None and ev in self._waiting and k in self._waiting[ev]:
            self._waiting[ev].remove(k)

    def _make_ready(self, k: int) -> None:
        self._state[k] = TaskState.READY
        bisect.insort(self._ready, (self._rank[k], k))

    def _remove_ready(self, k: int) -> None:
        item = (self._rank[k], k)
        j = bisect.bisect_left(self._ready, item)
        if j < len(self._ready) and self._ready[j] == item:
            del self._ready[j]
