"""The real-time loop of the local-planner process: one thread, absolute deadlines, all robots.

Each period ``k`` (deadline ``t_k = t_0 + k·T``)::

    wait until t_k            sleep to ``spin_s`` before t_k, spin the rest (the Clock);
                              always a real kernel sleep, even when late (RT throttling)
    read                      every controller's newest STATE (non-blocking); sync /
                              fault / loss state machine per robot
    plans                     newest validated PlanMsg per robot from its LatestSlot
                              (at most ``max_plans_per_cycle``: set_plan allocates)
    update                    LocalPlanner.update(inp, out): trajectory → rows → QP
    send                      one setpoint per synced robot; done_seq → SUBTASK_DONE;
                              decimated state → outbound ring

Timing is recorded into fixed-size log-linear histograms (:class:`LatencyHistogram`):
wake lateness ``actual − t_k`` and the compute time of each stage. A cycle whose work ends
after ``t_{k+1}`` is an *overrun*: the loop skips to the next future deadline and counts
the deadlines it missed (``missed_deadlines``) — never absorbed silently.

Hand-over (no locks, no blocking in the loop):

* in: :class:`PlanInbox` — a Zenoh callback decodes and validates a plan (shape,
  finiteness, joint limits, robot, seq) and puts it into that robot's
  :class:`~services.common.bridge.LatestSlot`; a bad plan never reaches the loop.
* out: a ``collections.deque(maxlen=ring_size)`` of plain tuples (``OUT_STATE`` /
  ``OUT_EVENT`` / ``OUT_LOG``), appended by the loop, drained and published by an
  asyncio task; a full ring drops the oldest item and counts it. The consumer is woken
  through a pipe just before the loop sleeps and told when the loop wakes again
  (:attr:`RTLoop.io_until`), so that its GIL holds fit into the loop's sleep.

Per robot, the controller state machine (``LinkMode``):

* ``CONNECTING``: HELLO every ``hello_retry_s`` until WELCOME + first STATE; then
  ``lp.resync(i, q, dq)`` from the measured state (no setpoint jump after a restart)
  and ``ACTIVE``. Not answering within ``sync_timeout_s`` → one FAULT event; keeps
  retrying, sends no setpoints.
* ``ACTIVE``: setpoints every period. STATE with status ≠ OK (protective stop, fault)
  → plan dropped, hold at measured, FAULT event, ``STOPPED``. A newly latched fault bit
  with status OK (the controller rejected a setpoint and keeps tracking its last
  accepted one) → the same: no further setpoints (its limit checks run against that
  accepted setpoint, so a stream resumed from the measured state would be rejected as
  well), the controller's watchdog brings the robot to rest.
  No STATE for ``state_timeout_s`` → CONTROLLER_LOST event, ``CONNECTING``.
* ``STOPPED``: no setpoints; when the controller reports OK with its faults cleared
  (reset by the operator, or by us with ``auto_reset`` once it is at rest) → resync at
  the measured state, RECOVERED event.

If the planner goes silent nothing special is needed: the active plan runs to its end,
then the robot holds (reactive) — the loop never waits for the planner.

Never raises out of the loop: one boundary handler turns an unexpected exception into
FAULT — every synced robot decelerates within its limits and holds, its plan is dropped,
the error is counted and logged at a limited rate.

RT setup (all optional, each refused step logged as a warning): CPU affinity of the loop
thread, SCHED_FIFO, ``gc.freeze()`` + ``gc.disable()`` while the loop runs,
``sys.setswitchinterval``, ``mlockall(MCL_CURRENT)``. Never ``MCL_FUTURE``: in a process
that also runs Zenoh it caused 30–60 ms stalls (DESIGN.md "Real-time notes"), so at most
the pages present after setup are locked. The Zenoh session must be opened before
:meth:`RTLoop.start` so that Zenoh's threads keep normal priority.
"""

from __future__ import annotations

import ctypes
import enum
import gc
import logging
import math
import os
import sys
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from multiflex_core.clock import Clock
from multiflex_core.errors import ConfigError, ProtocolError
from multiflex_core.histogram import Histogram as LatencyHistogram
from multiflex_core.local_planner import (
    LocalPlanner,
    LocalPlannerInput,
    LocalPlannerOutput,
    RobotPhase,
)
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol.messages import EventKind, PlanMsg, RobotEvent, RobotStatus
from services.common.bridge import LatestSlot

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.robot import RobotModel

__all__ = [
    "OUT_EVENT",
    "OUT_LOG",
    "OUT_STATE",
    "Detail",
    "LatencyHistogram",
    "LinkMode",
    "PlanInbox",
    "PlanRejected",
    "RTLoop",
    "RTLoopConfig",
    "default_spin_s",
    "default_switch_interval_s",
    "describe",
]

log = logging.getLogger(__name__)

OUT_STATE = 0
"""``(OUT_STATE, i, t, q, dq, plan_seq, progress, RobotStatus, waiting)`` (q, dq: tuples)."""
OUT_EVENT = 1
"""``(OUT_EVENT, i, EventKind, plan_seq, t, Detail, a, b)``; ``a``, ``b``: detail numbers."""
OUT_LOG = 2
"""``(OUT_LOG, i, Detail, a, b)``: something for the service's log, not the planner."""


class LinkMode(enum.IntEnum):
    """Per-robot controller connection state (see module docstring)."""

    CONNECTING = 0
    ACTIVE = 1
    STOPPED = 2


class Detail(enum.IntEnum):
    """Why an event was emitted (formatted into text by :func:`describe`, off the loop)."""

    NONE = 0
    SYNC_TIMEOUT = 1
    CONTROLLER_STOPPED = 2
    SETPOINT_REJECTED = 3
    CONTROLLER_LOST = 4
    LOOP_FAULT = 5
    PLANNER_FAULT = 6
    NOT_READY = 7
    PLAN_FAILED = 8
    RECOVERED = 9
    SYNCED = 10
    PERIOD_MISMATCH = 11
    RESET_SENT = 12
    WAIT_REST = 13


def describe(code: Detail | int, a: float = 0, b: float = 0) -> str:
    """Human-readable detail text of an event / log item (non-RT side)."""
    code = Detail(code)
    if code == Detail.SYNC_TIMEOUT:
        return (
            f"controller did not answer within {a:.3g} s: robot not synced (no setpoints); retrying"
        )
    if code == Detail.CONTROLLER_STOPPED:
        return (
            f"controller reports {_status_name(int(a))} (faults {_fault_names(int(b))}): "
            "plan dropped, robot holds at its measured position"
        )
    if code == Detail.SETPOINT_REJECTED:
        return (
            f"controller rejected a setpoint (faults {_fault_names(int(b))}): "
            "plan dropped, robot holds at its measured position"
        )
    if code == Detail.CONTROLLER_LOST:
        return f"no state from the controller for {a:.3g} s: plan dropped, reconnecting"
    if code == Detail.LOOP_FAULT:
        return f"RT loop error #{int(a)}: robot decelerates and holds, plan dropped"
    if code == Detail.PLANNER_FAULT:
        return "local planner step failed: robot decelerates and holds, plan dropped"
    if code == Detail.NOT_READY:
        return f"robot not ready ({LinkMode(int(a)).name.lower()}): plan rejected"
    if code == Detail.PLAN_FAILED:
        return "trajectory generation failed for this plan: plan rejected"
    if code == Detail.RECOVERED:
        return "controller OK again: resynced at its measured state, robot holds"
    if code == Detail.SYNCED:
        return "controller synced at its measured state"
    if code == Detail.PERIOD_MISMATCH:
        return f"controller period {a * 1e3:.3g} ms differs from the loop period {b * 1e3:.3g} ms"
    if code == Detail.RESET_SENT:
        return "robot at rest after a protective stop: RESET sent (auto_reset)"
    if code == Detail.WAIT_REST:
        return (
            f"controller connected while the robot moves ({a:.3g} rad/s > {b:.3g}): "
            "waiting for it to come to rest before taking over"
        )
    return ""


def _status_name(v: int) -> str:
    try:
        return dg.ControllerStatus(v).name
    except ValueError:
        return str(v)


def _fault_names(v: int) -> str:
    if v == 0:
        return "none"
    return "|".join(f.name or "" for f in dg.Fault if f and v & f) or str(v)


# --------------------------------------------------------------------------- histogram

_UPPER_NS = LatencyHistogram().upper_ns  # upper bucket edges [ns] of the default layout

STAGES = ("wake_late", "read", "plans", "update", "send", "compute", "kin_dist", "traj", "qp")
"""Histogram names: wake lateness, the four stages of a cycle (read = controller I/O in,
send = setpoints out + events), the whole cycle's work, and the parts of ``update`` that the
local planner times itself when it was given the loop's clock
(:data:`multiflex_core.local_planner.STAGE_NAMES`: kinematics + distances + rows,
trajectory, QP; summed over the robots)."""


class _Window:
    """One set of stage histograms (the loop fills one while the service reads the other)."""

    __slots__ = ("hists",)

    def __init__(self, *, array: bool = False) -> None:
        self.hists = {s: LatencyHistogram(array=array) for s in STAGES}


# --------------------------------------------------------------------------- config


def default_spin_s(period_s: float) -> float:
    """Default busy-wait tail before each deadline [s]: 200 µs at periods ≤ 2 ms, 100 µs
    above (sleeping gets relatively cheaper); never more than a quarter period."""
    spin = 200e-6 if period_s <= 0.002 + 1e-12 else 100e-6
    return min(spin, period_s / 4.0)


def default_switch_interval_s(period_s: float) -> float:
    """Default ``sys.setswitchinterval`` [s]: a quarter period within [200 µs, 5 ms].

    Measured (2 vCPUs, other core stressed): at 1 ms the non-RT I/O step sometimes
    overlaps the next cycle; 200 µs cut the loop's wake p99 from 360 µs (5 ms interval)
    to 1.2 µs. At ≥ 4 ms the phase-locked I/O step ends while the loop sleeps, and a
    small interval only forces the loop itself off the GIL mid-cycle.
    """
    return min(5e-3, max(200e-6, period_s / 4.0))


@dataclass(frozen=True, slots=True)
class RTLoopConfig:
    """Settings of the RT loop (documented defaults).

    Attributes:
        period_s: loop period T [s] (1 ms target, 4 ms default, the paper's 16 ms works).
        rt_priority: SCHED_FIFO priority of the loop thread (None: normal scheduling).
        cpu: CPU the loop thread is pinned to (None: no affinity change).
        freeze_gc: ``gc.collect(); gc.freeze(); gc.disable()`` while the loop runs
            (process-wide: the garbage collector is off for every thread meanwhile;
            re-enabled on exit).
        lock_memory: ``mlockall(MCL_CURRENT)`` after setup. Never MCL_FUTURE (Zenoh stalls).
        switch_interval_s: ``sys.setswitchinterval`` while the loop runs (None: keep).
        min_sleep_s: the loop sleeps at least this long each cycle even when late, so a
            SCHED_FIFO thread is never throttled by the kernel (950 ms / 1 s budget).
        state_interval_s: decimation of the RobotStateMsg output [s].
        hello_retry_s: HELLO retransmission while connecting [s].
        sync_timeout_s: no sync within this → a FAULT event (retrying continues) [s].
        sync_rest_dq: a (re)connected controller is taken over only once its robot moves
            slower than this on every joint [rad/s]. The measured state is up to a period
            or two old when the first setpoint arrives; taking over a moving robot would
            anchor the stream behind it and the controller's acceleration check rejects
            it (seen in a soak after a 100 ms host stall). A new session without setpoints
            holds the last target, so the robot comes to rest by itself.
        state_timeout_s: no STATE for this long → controller lost [s].
        auto_reset: send RESET to a stopped controller once it is at rest (default: the
            operator resets it, e.g. the emulator's ``reset()`` / a pendant).
        auto_reset_interval_s: RESET retransmission while stopped [s].
        ring_size: capacity of the outbound ring (oldest dropped and counted when full).
        max_plans_per_cycle: plans applied per period (``set_plan`` costs ~0.1–0.3 ms).
        warmup_cycles: ``update`` calls before the first deadline (caches, JIT loads).
        stop_decel_s: on stop, hold and decelerate the robots for at most this long [s]
            before the thread ends (0: end at once).
    """

    period_s: float = 0.004
    rt_priority: int | None = None
    cpu: int | None = None
    freeze_gc: bool = True
    lock_memory: bool = False
    switch_interval_s: float | None = None
    min_sleep_s: float = 30e-6
    state_interval_s: float = 0.01
    hello_retry_s: float = 0.1
    sync_timeout_s: float = 1.0
    sync_rest_dq: float = 1e-3
    state_timeout_s: float = 0.1
    auto_reset: bool = False
    auto_reset_interval_s: float = 0.2
    ring_size: int = 4096
    max_plans_per_cycle: int = 1
    warmup_cycles: int = 20
    stop_decel_s: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 2e-4 <= self.period_s <= 1.0):
            raise ConfigError(
                "RTLoopConfig.period_s", f"must be in [0.2 ms, 1 s], got {self.period_s}"
            )
        if self.rt_priority is not None and not 1 <= self.rt_priority <= 99:
            raise ConfigError(
                "RTLoopConfig.rt_priority", f"must be in [1, 99], got {self.rt_priority}"
            )
        if self.cpu is not None and self.cpu < 0:
            raise ConfigError("RTLoopConfig.cpu", f"must be >= 0, got {self.cpu}")
        if self.switch_interval_s is not None and not self.switch_interval_s > 0.0:
            raise ConfigError("RTLoopConfig.switch_interval_s", "must be > 0")
        if self.ring_size < 16:
            raise ConfigError("RTLoopConfig.ring_size", "must be >= 16")
        if self.max_plans_per_cycle < 1:
            raise ConfigError("RTLoopConfig.max_plans_per_cycle", "must be >= 1")
        if self.state_timeout_s <= self.period_s:
            raise ConfigError("RTLoopConfig.state_timeout_s", "must exceed the period")
        if not self.sync_rest_dq > 0.0:
            raise ConfigError("RTLoopConfig.sync_rest_dq", "must be > 0")


# --------------------------------------------------------------------------- links


class Link(Protocol):
    """What the loop needs of a controller link (:class:`controller_emu.link.ControllerLink`)."""

    port: int
    session: int
    welcome: dg.Welcome | None

    def send_hello(self) -> int: ...
    def forget_session(self) -> None: ...
    def poll(self, max_datagrams: int = 64) -> dg.State | None: ...
    def send_setpoint(self, q: NDArray[np.float64], t: float) -> bool: ...
    def send_reset(self) -> bool: ...


# --------------------------------------------------------------------------- plan inbox


class PlanRejected(Exception):
    """A received plan failed validation; ``event`` is the PLAN_REJECTED reply."""

    def __init__(self, event: RobotEvent) -> None:
        super().__init__(event.detail)
        self.event = event


@dataclass(slots=True)
class InboxCounters:
    """Counts of the plan inbox (written by Zenoh callback threads)."""

    offered: int = 0
    accepted: int = 0
    rejected: int = 0
    undecodable: int = 0


class PlanInbox:
    """Decode + validate plans where they arrive (a Zenoh thread), hand valid ones to the loop.

    Checks, in order: the bytes decode as a :class:`PlanMsg` (shape (m, 6), finite
    values, field ranges — the schema's own validation); the message names this robot;
    ``seq`` is greater than the last one offered; every waypoint lies within the joint
    limits (``tol`` [rad]). A valid plan replaces the robot's slot content (latest wins);
    an invalid one is counted and returned as a PLAN_REJECTED :class:`RobotEvent` for
    the caller to publish — it never reaches the loop.

    Args:
        names: robot names, in the planner's robot order.
        q_min, q_max: per robot joint limits (6,) [rad].
        clock: time source for event stamps.
        tol: joint-limit tolerance [rad].
    """

    def __init__(
        self,
        names: Sequence[str],
        q_min: Sequence[NDArray[np.float64]],
        q_max: Sequence[NDArray[np.float64]],
        clock: Clock,
        tol: float = 1e-9,
    ) -> None:
        self.names = tuple(names)
        self.q_min = [np.asarray(q, dtype=float) - tol for q in q_min]
        self.q_max = [np.asarray(q, dtype=float) + tol for q in q_max]
        self.clock = clock
        self.slots: list[LatestSlot[PlanMsg]] = [LatestSlot() for _ in self.names]
        self.last_seq = [0] * len(self.names)
        self.counters = InboxCounters()

    @classmethod
    def for_robots(cls, robots: Sequence[RobotModel], clock: Clock) -> PlanInbox:
        """Inbox for these robot models (their names and joint limits)."""
        return cls(
            [r.name for r in robots], [r.q_min for r in robots], [r.q_max for r in robots], clock
        )

    def reset_sequences(self) -> None:
        """Forget the last seq of every robot (a new planner instance numbers from 1)."""
        for i in range(len(self.last_seq)):
            self.last_seq[i] = 0

    def validate(self, i: int, msg: PlanMsg) -> str | None:
        """Why ``msg`` cannot be executed by robot ``i`` (None: it can)."""
        name = self.names[i]
        if msg.robot != name:
            return f"plan names robot '{msg.robot}' but arrived on robot '{name}''s key"
        if msg.seq <= self.last_seq[i]:
            return f"seq {msg.seq} is not greater than the last accepted seq {self.last_seq[i]}"
        path = msg.path
        if path.shape[1] != self.q_min[i].shape[0]:  # the wire carries any nq: check the robot's
            return (
                f"path has {path.shape[1]} joints per waypoint, robot '{name}' has "
                f"{self.q_min[i].shape[0]}"
            )
        lo = path < self.q_min[i]
        hi = path > self.q_max[i]
        if lo.any() or hi.any():
            row, joint = np.argwhere(lo | hi)[0]
            v = float(path[row, joint])
            return (
                f"waypoint {int(row)} joint {int(joint) + 1} = {math.degrees(v):.3f} deg is outside "
                f"[{math.degrees(self.q_min[i][joint]):.3f}, {math.degrees(self.q_max[i][joint]):.3f}] deg"
            )
        return None

    def check(self, i: int, data: bytes | bytearray | memoryview) -> PlanMsg:
        """Decode and validate one payload for robot ``i``; on success the plan becomes the
        robot's newest accepted seq (the caller puts it into ``slots[i]``).

        Raises:
            PlanRejected: with the PLAN_REJECTED event to publish (nothing else).
        """
        c = self.counters
        c.offered += 1
        try:
            try:
                msg = PlanMsg.decode(data)
            except ProtocolError as exc:
                c.undecodable += 1
                c.rejected += 1
                raise PlanRejected(self._reject(i, 0, str(exc))) from None
            why = self.validate(i, msg)
            if why is not None:
                c.rejected += 1
                raise PlanRejected(self._reject(i, msg.seq, why))
            self.last_seq[i] = msg.seq
            c.accepted += 1
            return msg
        except PlanRejected:
            raise
        except Exception as exc:  # defensive: never another exception type
            c.rejected += 1
            raise PlanRejected(self._reject(i, 0, f"{type(exc).__name__}: {exc}")) from None

    def offer(self, i: int, data: bytes | bytearray | memoryview) -> RobotEvent | None:
        """:meth:`check` and hand the plan to the loop (any thread; never raises).

        Returns:
            None when the plan was handed to the loop, else the PLAN_REJECTED event.
        """
        try:
            msg = self.check(i, data)
        except PlanRejected as rej:
            return rej.event
        self.slots[i].put(msg)
        return None

    def _reject(self, i: int, seq: int, why: str) -> RobotEvent:
        return RobotEvent(
            self.names[i], EventKind.PLAN_REJECTED, seq, float(self.clock.now()), why[:4000]
        )


# --------------------------------------------------------------------------- RT setup


_PR_SET_TIMERSLACK = 29
_MCL_CURRENT = 1


@dataclass(slots=True)
class RTReport:
    """What the RT setup achieved (for logs and telemetry)."""

    tid: int = 0
    cpu: int | None = None
    fifo_priority: int | None = None
    gc_frozen: bool = False
    switch_interval_s: float = 0.0
    memory_locked: bool = False
    timer_slack_ns: int | None = None
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "tid": self.tid,
            "cpu": self.cpu,
            "fifo_priority": self.fifo_priority,
            "gc_frozen": self.gc_frozen,
            "switch_interval_s": self.switch_interval_s,
            "memory_locked": self.memory_locked,
            "timer_slack_ns": self.timer_slack_ns,
            "warnings": list(self.warnings),
        }


def _libc() -> Any:
    return ctypes.CDLL(None, use_errno=True)


# --------------------------------------------------------------------------- the loop


class RTLoop:
    """The RT thread driving one :class:`LocalPlanner` and one controller link per robot.

    Args:
        planner: the local planner (owned by the loop while it runs; call its non-RT
            methods only through the loop).
        links: one controller link per robot, in the planner's robot order; the loop
            opens their sessions (HELLO) itself, the caller closes them after :meth:`stop`.
        clock: time source; its ``spin_s`` (if any) is the spin tail before each deadline.
        config: loop settings.
        inbox: the plan inbox (default: one built from the planner's robots).
        initial_q: per robot joint position [rad] (R, 6) the planner assumes until a
            controller answers (default: the planner's current commanded state).
        hook: test seam, called as ``hook(cycle)`` right after ``update`` (e.g. to slow
            the compute down); its time counts into the ``update`` stage.
    """

    def __init__(
        self,
        planner: LocalPlanner,
        links: Sequence[Link],
        clock: Clock,
        config: RTLoopConfig | None = None,
        *,
        inbox: PlanInbox | None = None,
        initial_q: NDArray[np.float64] | None = None,
        hook: Callable[[int], None] | None = None,
    ) -> None:
        cfg = config or RTLoopConfig(period_s=planner.T)
        if abs(cfg.period_s - planner.T) > 1e-12:
            raise ConfigError(
                "RTLoopConfig.period_s",
                f"loop period {cfg.period_s} s differs from the local planner's {planner.T} s",
            )
        if len(links) != planner.n:
            raise ValueError(f"{len(links)} links for {planner.n} robots")
        self.cfg = cfg
        self.lp = planner
        self._lp_timed = planner.timed
        self.links = list(links)
        self.clock = clock
        self.names = planner.names
        self.n = n = planner.n
        self.T = cfg.period_s
        self.spin_s = float(getattr(clock, "spin_s", 0.0))
        self.inbox = inbox if inbox is not None else PlanInbox.for_robots(planner.robots, clock)
        self.ring: deque[tuple[Any, ...]] = deque(maxlen=cfg.ring_size)
        self.hook = hook
        self.inp = LocalPlannerInput.zeros(n)
        self.out = LocalPlannerOutput.zeros(n)
        q0 = planner.q.copy() if initial_q is None else np.asarray(initial_q, float).reshape(n, 6)
        for i in range(n):
            self.inp.q[i] = q0[i]
            planner.resync(i, q0[i])
        # per robot state (plain lists: fast scalar access from Python)
        self.mode = [LinkMode.CONNECTING] * n
        self._t_connect = [0.0] * n
        self._next_hello = [0.0] * n
        self._next_reset = [0.0] * n
        self._last_state_t = [0.0] * n
        self._last_faults = [0] * n
        self._sync_reported = [False] * n
        self._fault_reported = [False] * n
        self._rest_wait = [False] * n
        self._meas_q: list[tuple[float, ...]] = [tuple(float(x) for x in q0[i]) for i in range(n)]
        self._meas_dq: list[tuple[float, ...]] = [(0.0,) * 6 for _ in range(n)]
        self.plan_seq = [0] * n
        self._waiting = [False] * n
        self._holding = [False] * n
        self._last_planner_fault_t = [-math.inf] * n
        self._last_loop_fault_t = -math.inf
        self._rr = 0
        self._state_every = max(1, int(round(cfg.state_interval_s / self.T)))
        self._state_countdown = 1
        self._dq_step = [r.ddq_max * self.T for r in planner.robots]
        self._dq_tmp = np.zeros(6)
        # counters (written by the loop thread only)
        self.cycles = 0
        self.deadlines = 0
        """Deadlines passed so far: always ``cycles + missed_deadlines``."""
        self.overruns = 0
        self.missed_deadlines = 0
        self.short_waits = 0
        self.loop_errors = 0
        self.planner_faults = 0
        self.ring_drops = 0
        self.plans_applied = 0
        self.plans_refused = 0
        self.plans_taken = 0
        self.setpoints = 0
        self.controller_faults = 0
        self.controller_lost = 0
        self.resyncs = 0
        self.sync_rest_waits = 0
        self.states_out = 0
        self.last_error = ""
        # timing windows: the loop fills _win, the service reads _spare after a swap
        self._win = _Window()
        self._spare = _Window()
        self._total = _Window(array=True)
        self._swap_req = False
        self._swap_ack = 0
        self._lp_counters: dict[str, int] = dict(planner.counters())
        # wake-up of the consumer (phase lock): one byte on a non-blocking pipe at the end
        # of a cycle that produced output, i.e. just before the loop sleeps
        self._notify_r, self._notify_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._notify = False
        self._kick = False
        self.notify_drops = 0
        self.io_until = 0.0
        """When the loop next wants the GIL (its next deadline minus the spin tail), written
        just before each wake-up byte: the consumer's work should end before it."""
        # thread
        self.rt = RTReport()
        self._stop_evt = threading.Event()
        self._started_evt = threading.Event()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._t_stop = 0.0
        self._gc_was_enabled = True
        self._old_switch = sys.getswitchinterval()

    # ------------------------------------------------------------------ lifecycle (non-RT)

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the loop thread; returns once it runs its first deadline (bounded)."""
        if self._thread is not None:
            raise RuntimeError("RT loop already started")
        self._thread = threading.Thread(target=self._main, name="rt-loop", daemon=True)
        self._thread.start()
        self._started_evt.wait(timeout_s)

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Ask the loop to end (robots decelerate for up to ``stop_decel_s``), join it.

        Returns:
            True when the thread ended within ``timeout_s`` + ``stop_decel_s``.
        """
        self._stop_evt.set()
        t = self._thread
        if t is None:
            return True
        t.join(timeout_s + self.cfg.stop_decel_s)
        return not t.is_alive()

    def notify_fileno(self) -> int:
        """Read end of the wake-up pipe; calling this enables the notifications.

        After every cycle that appended to :attr:`ring` (states every
        ``state_interval_s``, events), the loop writes one byte — just before it sleeps,
        so that a consumer woken by it (the asyncio thread) holds the GIL while the loop
        does not need it. The consumer reads and discards the bytes.
        """
        self._notify = True
        return self._notify_r

    def request_kick(self) -> None:
        """Ask for a wake-up byte at the end of the next cycle even if it has no output
        (any thread): a consumer that ran out of :attr:`io_until` continues there."""
        self._kick = True

    def close(self) -> None:
        """Close the links (BYE) and the wake-up pipe (after :meth:`stop`; idempotent)."""
        self.close_links()
        for fd in (self._notify_r, self._notify_w):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:  # pragma: no cover
                    pass
        self._notify_r = self._notify_w = -1

    def close_links(self) -> None:
        """Send BYE on every link and close it (after :meth:`stop`; idempotent)."""
        if self.alive:
            raise RuntimeError("stop the RT loop before closing its links")
        for link in self.links:
            close = getattr(link, "close", None)
            if close is not None:
                try:
                    close()
                except OSError:  # pragma: no cover
                    pass

    @property
    def alive(self) -> bool:
        """True while the loop thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def running(self) -> bool:
        """True once the loop thread passed its setup and runs deadlines."""
        return self._started_evt.is_set() and self.alive

    # ------------------------------------------------------------------ statistics (non-RT)

    def request_window(self) -> int:
        """Ask the loop to swap its timing window at the end of the next cycle.

        Returns a token for :meth:`window_ready`.
        """
        token = self._swap_ack
        self._swap_req = True
        return token

    def window_ready(self, token: int) -> bool:
        """Whether the swap requested with ``token`` happened (or the loop is not running)."""
        return self._swap_ack != token or not self.alive

    def take_window(self) -> dict[str, dict[str, float]]:
        """Summaries [µs] of the window swapped out, merged into the run totals.

        Call after :meth:`window_ready`. If the loop is not running, the live window is
        taken directly.
        """
        self.begin_take()
        return {s: self.take_stage(s) for s in STAGES}

    def begin_take(self) -> None:
        """First step of a piecewise :meth:`take_window` (then :meth:`take_stage` for each
        of :data:`STAGES`, e.g. one per wake-up so that no single step holds the GIL long)."""
        if not self.alive:
            self._win, self._spare = self._spare, self._win
            self._lp_counters = dict(self.lp.counters())

    def take_stage(self, stage: str) -> dict[str, float]:
        """Summary [µs] of one stage of the swapped-out window, merged into the run totals."""
        return self._spare.hists[stage].drain_into(self._total.hists[stage])

    def totals(self) -> dict[str, dict[str, float]]:
        """Summaries [µs] since start, over the windows taken so far."""
        return {s: h.summary_us() for s, h in self._total.hists.items()}

    def totals_bins(
        self, stages: tuple[str, ...] = ("wake_late", "compute")
    ) -> dict[str, list[list[float]]]:
        """The run-total histograms of ``stages`` as ``[[lower_us, upper_us, count], …]`` of
        the non-empty buckets (for plots and offline percentiles; fixed size)."""
        out: dict[str, list[list[float]]] = {}
        for s in stages:
            h = self._total.hists[s]
            rows = []
            for i, c in enumerate(h.counts):
                if c:
                    lo = _UPPER_NS[i - 1] if i else 0  # buckets are contiguous
                    rows.append([lo * 1e-3, _UPPER_NS[i] * 1e-3, int(c)])
            out[s] = rows
        return out

    def counters(self) -> dict[str, int]:
        """Loop counters since start (plus the planner's, as of the last window swap)."""
        lpc = self._lp_counters
        return {
            "cycles": self.cycles,
            "deadlines": self.deadlines,
            "overruns": self.overruns,
            "missed_deadlines": self.missed_deadlines,
            "short_waits": self.short_waits,
            "loop_errors": self.loop_errors,
            "planner_faults": self.planner_faults,
            "faults": self.loop_errors + int(lpc.get("faults", 0)),
            "qp_failures": int(lpc.get("qp_failures", 0)),
            "qp_fallbacks": int(lpc.get("qp_fallbacks", 0)),
            "ring_drops": self.ring_drops,
            "plans_applied": self.plans_applied,
            "plans_refused": self.plans_refused,
            # replaced in a slot by a newer plan before the loop took it (+ at most one
            # pending per robot)
            "plans_superseded": max(0, self.inbox.counters.accepted - self.plans_taken),
            "plans_rejected_inbox": self.inbox.counters.rejected,
            "setpoints": self.setpoints,
            "controller_faults": self.controller_faults,
            "controller_lost": self.controller_lost,
            "resyncs": self.resyncs,
            "sync_rest_waits": self.sync_rest_waits,
            "states_out": self.states_out,
            "notify_drops": self.notify_drops,
        }

    # ------------------------------------------------------------------ thread body

    def _setup_rt(self) -> None:
        cfg = self.cfg
        rep = self.rt
        rep.tid = tid = threading.get_native_id()
        if cfg.cpu is not None:
            try:
                os.sched_setaffinity(tid, {cfg.cpu})
                rep.cpu = cfg.cpu
            except (OSError, ValueError, AttributeError) as exc:
                rep.warnings.append(f"CPU affinity {cfg.cpu} not permitted: {exc}")
        if cfg.rt_priority is not None:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(cfg.rt_priority))
                rep.fifo_priority = cfg.rt_priority
            except (OSError, AttributeError) as exc:
                rep.warnings.append(
                    f"SCHED_FIFO priority {cfg.rt_priority} not permitted ({exc}); normal scheduling"
                )
        try:  # 1 ns timer slack: matters when not SCHED_FIFO (RT threads have none)
            if _libc().prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
                rep.timer_slack_ns = 1
        except (OSError, AttributeError):  # pragma: no cover - not Linux
            pass
        if cfg.switch_interval_s is not None:
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(cfg.switch_interval_s)
        rep.switch_interval_s = sys.getswitchinterval()
        if cfg.freeze_gc:
            self._gc_was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
            rep.gc_frozen = True
        if cfg.lock_memory:
            # MCL_CURRENT only, after setup: MCL_FUTURE stalls Zenoh 30-60 ms (DESIGN.md).
            try:
                if _libc().mlockall(_MCL_CURRENT) != 0:
                    err = ctypes.get_errno()
                    rep.warnings.append(f"mlockall(MCL_CURRENT) failed: {os.strerror(err)}")
                else:
                    rep.memory_locked = True
            except (OSError, AttributeError) as exc:  # pragma: no cover
                rep.warnings.append(f"mlockall not available: {exc}")
        for w in rep.warnings:
            log.warning("RT loop: %s", w)

    def _teardown_rt(self) -> None:
        if self.rt.gc_frozen:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
        if self.cfg.switch_interval_s is not None:
            sys.setswitchinterval(self._old_switch)
        if self.rt.memory_locked:
            try:
                _libc().munlockall()
            except (OSError, AttributeError):  # pragma: no cover
                pass

    def _warmup(self) -> None:
        """Exercise every code path of a cycle once before the first deadline: the first
        ``set_plan`` / trajectory sample / QP call load JIT kernels (measured: 13 ms), and
        the collision-row kernels, which run only with a pair within d_react, load on the
        first near approach (measured: a 27 ms cycle) — ``LocalPlanner.warm_up`` runs them."""
        lp, inp, out = self.lp, self.inp, self.out
        for i in range(self.n):  # the assumed state until the controllers answer
            lp.resync(i, inp.q[i])
        lp.warm_up()
        w = _Window()
        clock = self.clock
        cycles = max(1, self.cfg.warmup_cycles)
        for reactive in (True, False):
            for i in range(self.n):
                r = lp.robots[i]
                q = np.clip(inp.q[i], r.q_min, r.q_max)
                goal = np.clip(q + 1e-3, r.q_min, r.q_max)
                lp.set_plan(i, 0, np.vstack([q, goal]), reactive=reactive)
            for _ in range(cycles):
                t = clock.now()
                lp.update(inp, out)
                for h in w.hists.values():
                    h.add(clock.now() - t)
        for i in range(self.n):  # the warm-up moved the model: restore the assumed state
            lp.resync(i, inp.q[i])

    def _main(self) -> None:
        try:
            self._setup_rt()
        except Exception as exc:  # pragma: no cover - setup must not kill the loop
            log.error("RT loop setup failed: %r", exc)
        try:
            self._warmup()
            self._run()
        except BaseException as exc:  # pragma: no cover - the per-cycle boundary catches all
            log.critical("RT loop died: %r", exc)
            raise
        finally:
            self._teardown_rt()
            self._started_evt.set()

    def _run(self) -> None:
        clock = self.clock
        T = self.T
        cfg = self.cfg
        spin = self.spin_s
        min_sleep = cfg.min_sleep_s
        stop_evt = self._stop_evt
        nap = threading.Event()
        now = clock.now()
        for i in range(self.n):
            self._t_connect[i] = now
            self._next_hello[i] = now
            self._last_state_t[i] = now
        t0 = now + T
        k = 0
        self._started_evt.set()
        while True:
            t_dl = t0 + k * T
            # ---- wait for the deadline: always a real sleep (RT throttling), then spin
            remaining = t_dl - clock.now()
            if remaining <= spin + min_sleep:
                self.short_waits += 1
                if remaining > 0.0:  # a real (futex) sleep, never set: the kernel sees a sleep
                    nap.wait(min_sleep if min_sleep < remaining else remaining)
            clock.sleep_until(t_dl)
            now = clock.now()
            if stop_evt.is_set():
                if not self._stopping:
                    self._begin_stop(now)
                if self._stop_done(now):
                    break
            # ---- one cycle, inside the one boundary
            try:
                self._cycle(t_dl, now)
            except Exception as exc:
                self._on_loop_error(exc, now)
            # ---- bookkeeping: never absorb an overrun
            try:
                end = clock.now()
                w = self._win.hists
                w["wake_late"].add(now - t_dl)
                w["compute"].add(end - now)
                self.cycles += 1
                k += 1
                nxt = t0 + k * T
                if end >= nxt:  # overrun: skip to the next future deadline, count the missed
                    missed = int((end - nxt) / T) + 1
                    while t0 + (k + missed) * T <= end:
                        missed += 1
                    self.overruns += 1
                    self.missed_deadlines += missed
                    k += missed
                self.deadlines = k
                if self._swap_req:
                    self._win, self._spare = self._spare, self._win
                    self._lp_counters = self.lp.counters()
                    self._swap_req = False
                    self._swap_ack += 1
                    self._kick = True
                if self._kick and self._notify:
                    self._kick = False
                    self.io_until = t0 + k * T - spin  # the next wake (k: next future deadline)
                    try:
                        os.write(self._notify_w, b"\x01")
                    except OSError:  # pipe full: the consumer is behind; it will drain
                        self.notify_drops += 1
            except Exception as exc:  # pragma: no cover - defensive
                self._on_loop_error(exc, now)
                k += 1
        log.debug("RT loop ended after %d cycles", self.cycles)

    # ------------------------------------------------------------------ one cycle (hot path)

    def _cycle(self, t_dl: float, now: float) -> None:
        clock = self.clock
        n = self.n
        w = self._win.hists
        # 1. read every controller
        for i in range(n):
            self._read(i, now)
        t1 = clock.now()
        # 2. plans
        if not self._stopping:
            self._take_plans(now)
        t2 = clock.now()
        # 3. update
        inp = self.inp
        out = self.out
        inp.t = t_dl
        status = self.lp.update(inp, out)
        if self.hook is not None:
            self.hook(self.cycles)
        t3 = clock.now()
        # 4. send
        mode = self.mode
        links = self.links
        active = LinkMode.ACTIVE
        for i in range(n):
            if mode[i] == active:
                links[i].send_setpoint(out.q_cmd[i], t_dl)
                self.setpoints += 1
                d = out.done_seq[i]
                if d:
                    self._push(
                        (OUT_EVENT, i, EventKind.SUBTASK_DONE, int(d), now, Detail.NONE, 0, 0)
                    )
        if status < 0:
            self._on_planner_fault(now)
        self._state_countdown -= 1
        if self._state_countdown <= 0:
            self._state_countdown = self._state_every
            self._emit_states(now)
        t4 = clock.now()
        w["read"].add(t1 - now)
        w["plans"].add(t2 - t1)
        w["update"].add(t3 - t2)
        w["send"].add(t4 - t3)
        if self._lp_timed:
            ss = self.lp.stage_s
            w["kin_dist"].add(ss[0])
            w["traj"].add(ss[1])
            w["qp"].add(ss[2])

    def _push(self, item: tuple[Any, ...]) -> None:
        self._kick = True
        ring = self.ring
        if len(ring) >= ring.maxlen:  # type: ignore[operator]
            self.ring_drops += 1
        ring.append(item)

    def _read(self, i: int, now: float) -> None:
        link = self.links[i]
        st = link.poll()
        mode = self.mode[i]
        cfg = self.cfg
        if st is not None:
            self._last_state_t[i] = now
            self._meas_q[i] = st.q
            self._meas_dq[i] = st.dq
            inp = self.inp
            inp.q[i] = st.q
            inp.dq[i] = st.dq
        if mode == LinkMode.ACTIVE:
            if st is None:
                if now - self._last_state_t[i] > cfg.state_timeout_s:
                    self._lose(i, now)
                return
            status = st.status
            if status != dg.ControllerStatus.OK:
                if status == dg.ControllerStatus.NOT_CONNECTED:
                    self._lose(i, now)
                    return
                self._stopped(i, now, Detail.CONTROLLER_STOPPED, int(status), int(st.faults))
            elif st.faults != self._last_faults[i]:
                new = int(st.faults) & ~self._last_faults[i]
                self._last_faults[i] = int(st.faults)
                if new:  # a rejected setpoint: the controller keeps its last accepted one
                    self._stopped(i, now, Detail.SETPOINT_REJECTED, int(status), new)
            return
        if mode == LinkMode.CONNECTING:
            if (
                st is None
                and self._rest_wait[i]
                and now - self._last_state_t[i] > cfg.state_timeout_s
            ):
                # went silent while we waited for rest: a new session from scratch
                self._rest_wait[i] = False
                link.forget_session()
                self._next_hello[i] = now
            if link.session != 0 and (st is not None or self._rest_wait[i]):
                st = st if st is not None else link.state
                if st is None:
                    return
                if st.status == dg.ControllerStatus.OK:
                    dq = st.dq
                    lim = cfg.sync_rest_dq
                    if (
                        abs(dq[0]) <= lim and abs(dq[1]) <= lim and abs(dq[2]) <= lim
                        and abs(dq[3]) <= lim and abs(dq[4]) <= lim and abs(dq[5]) <= lim
                    ):  # fmt: skip
                        self._rest_wait[i] = False
                        self._activate(i, now, st)
                        return
                    if not self._rest_wait[i]:  # session open, robot still moving: wait
                        self._rest_wait[i] = True
                        self.sync_rest_waits += 1
                        self._push((OUT_LOG, i, Detail.WAIT_REST, max(abs(x) for x in dq), lim))
                elif st.status != dg.ControllerStatus.NOT_CONNECTED:
                    self._rest_wait[i] = False
                    self._stopped(i, now, Detail.CONTROLLER_STOPPED, int(st.status), int(st.faults))
                    return
                self._check_sync_timeout(i, now)
                return
            if now >= self._next_hello[i]:
                link.send_hello()
                self._next_hello[i] = now + cfg.hello_retry_s
            self._check_sync_timeout(i, now)
            return
        # STOPPED
        if st is None:
            if now - self._last_state_t[i] > cfg.state_timeout_s:
                self._lose(i, now)
            return
        if st.status == dg.ControllerStatus.OK and not st.faults:  # reset: faults cleared
            self._activate(i, now, st)
            return
        if st.status == dg.ControllerStatus.NOT_CONNECTED:
            self._lose(i, now)
            return
        if cfg.auto_reset and now >= self._next_reset[i]:
            dq = st.dq
            if max(abs(dq[0]), abs(dq[1]), abs(dq[2]), abs(dq[3]), abs(dq[4]), abs(dq[5])) <= 1e-9:
                link.send_reset()
                self._next_reset[i] = now + cfg.auto_reset_interval_s
                self._push((OUT_LOG, i, Detail.RESET_SENT, 0, 0))

    def _check_sync_timeout(self, i: int, now: float) -> None:
        """One FAULT event when robot i's controller has not synced within sync_timeout_s."""
        if not self._sync_reported[i] and now - self._t_connect[i] > self.cfg.sync_timeout_s:
            self._sync_reported[i] = True
            self._fault_reported[i] = True
            self.controller_faults += 1
            self._event(i, EventKind.FAULT, now, Detail.SYNC_TIMEOUT, self.cfg.sync_timeout_s, 0)

    # ---- per-robot transitions (rare: may allocate)

    def _activate(self, i: int, now: float, st: dg.State) -> None:
        lp = self.lp
        lp.resync(i, self.inp.q[i], self.inp.dq[i])
        self.resyncs += 1
        self.mode[i] = LinkMode.ACTIVE
        self._last_faults[i] = int(st.faults)
        self._waiting[i] = False
        self._sync_reported[i] = True
        welcome = self.links[i].welcome
        if welcome is not None and abs(welcome.period_s - self.T) > 1e-9:
            self._push((OUT_LOG, i, Detail.PERIOD_MISMATCH, welcome.period_s, self.T))
        if self._fault_reported[i]:
            self._fault_reported[i] = False
            self._event(i, EventKind.RECOVERED, now, Detail.RECOVERED, 0, 0)
        else:
            self._push((OUT_LOG, i, Detail.SYNCED, 0, 0))

    def _stopped(self, i: int, now: float, code: Detail, a: int, b: int) -> None:
        self.mode[i] = LinkMode.STOPPED
        self.controller_faults += 1
        self._hold_at_measured(i)
        self._fault_reported[i] = True
        self._next_reset[i] = now
        self._event(i, EventKind.FAULT, now, code, a, b)

    def _lose(self, i: int, now: float) -> None:
        self.mode[i] = LinkMode.CONNECTING
        self.controller_lost += 1
        self._hold_at_measured(i)
        self._fault_reported[i] = True
        self._sync_reported[i] = True  # lost already reported; no SYNC_TIMEOUT on top
        self._rest_wait[i] = False
        # reconnect in a new session: resuming the old one (its STATEs may come back after a
        # stall) would continue a stream the controller checks against the setpoints sent
        # before the gap — seen in a soak as a rejected setpoint (VELOCITY|ACCELERATION)
        self.links[i].forget_session()
        self._t_connect[i] = now
        self._next_hello[i] = now
        self._event(
            i, EventKind.CONTROLLER_LOST, now, Detail.CONTROLLER_LOST, self.cfg.state_timeout_s, 0
        )

    def _hold_at_measured(self, i: int) -> None:
        """Drop robot i's plan; its commanded state becomes the measured one (hold)."""
        self.lp.resync(i, self.inp.q[i], self.inp.dq[i])
        self._waiting[i] = False

    def _event(self, i: int, kind: EventKind, now: float, code: Detail, a: float, b: float) -> None:
        self._push((OUT_EVENT, i, kind, self.plan_seq[i], now, code, a, b))

    def _take_plans(self, now: float) -> None:
        n = self.n
        slots = self.inbox.slots
        budget = self.cfg.max_plans_per_cycle
        start = self._rr
        self._rr = (start + 1) % n
        for j in range(n):
            if budget <= 0:
                return
            i = (start + j) % n
            msg = slots[i].take()
            if msg is None:
                continue
            budget -= 1
            self.plans_taken += 1
            self._apply_plan(i, msg, now)

    def _apply_plan(self, i: int, msg: PlanMsg, now: float) -> None:
        mode = self.mode[i]
        if mode != LinkMode.ACTIVE:
            self.plans_refused += 1
            self._push(
                (
                    OUT_EVENT,
                    i,
                    EventKind.PLAN_REJECTED,
                    msg.seq,
                    now,
                    Detail.NOT_READY,
                    int(mode),
                    0,
                )
            )
            return
        hold_only = bool(getattr(msg, "waiting", False))
        try:
            if msg.holding != self._holding[i]:
                radius = msg.part_radius_m if msg.part_radius_m > 0.0 else None
                self.lp.robots[i].set_holding(msg.holding, radius)
                self._holding[i] = msg.holding
            self.lp.set_plan(
                i,
                msg.seq,
                msg.path,
                reactive=msg.reactive,
                speed_scale=msg.speed_scale,
                duration_s=msg.duration_s,
                hold_only=hold_only,
            )
        except Exception:
            self.plans_refused += 1
            self._push(
                (OUT_EVENT, i, EventKind.PLAN_REJECTED, msg.seq, now, Detail.PLAN_FAILED, 0, 0)
            )
            return
        self.plans_applied += 1
        self.plan_seq[i] = msg.seq
        self._waiting[i] = hold_only
        self._push((OUT_EVENT, i, EventKind.PLAN_ACCEPTED, msg.seq, now, Detail.NONE, 0, 0))

    def _emit_states(self, now: float) -> None:
        out = self.out
        mode = self.mode
        for i in range(self.n):
            m = mode[i]
            if m == LinkMode.ACTIVE:
                ph = out.phase[i]
                if ph == RobotPhase.MOVING:
                    status = RobotStatus.EXECUTING
                elif ph == RobotPhase.FAULT:
                    status = RobotStatus.FAULT
                else:
                    status = RobotStatus.IDLE
            elif m == LinkMode.STOPPED:
                status = RobotStatus.FAULT
            else:
                status = RobotStatus.DISCONNECTED
            p = float(out.progress[i])
            self._push(
                (OUT_STATE, i, now, self._meas_q[i], self._meas_dq[i], self.plan_seq[i],
                 p if p <= 1.0 else 1.0, status, self._waiting[i])
            )  # fmt: skip
            self.states_out += 1

    def _on_planner_fault(self, now: float) -> None:
        """The planner's own boundary caught an exception: it decelerated every robot."""
        self.planner_faults += 1
        for i in range(self.n):
            if self.out.phase[i] == RobotPhase.FAULT:
                self.lp.resync(
                    i, self.lp.q[i], self.lp.dq[i]
                )  # keep the decelerated state, drop plan
                self._waiting[i] = False
                if now - self._last_planner_fault_t[i] >= 1.0:
                    self._last_planner_fault_t[i] = now
                    self._event(i, EventKind.FAULT, now, Detail.PLANNER_FAULT, 0, 0)

    def _on_loop_error(self, exc: BaseException, now: float) -> None:
        """The boundary: decelerate every synced robot within its limits, drop plans, count."""
        self.loop_errors += 1
        try:
            self.last_error = repr(exc)
            if self.loop_errors <= 3 or self.loop_errors % 1000 == 0:
                log.error("RT loop error #%d: %r", self.loop_errors, exc, exc_info=exc)
            lp = self.lp
            T = self.T
            report = now - self._last_loop_fault_t >= 1.0
            if report:
                self._last_loop_fault_t = now
            for i in range(self.n):
                r = lp.robots[i]
                dq = lp.dq[i]
                np.clip(dq, -self._dq_step[i], self._dq_step[i], out=self._dq_tmp)
                dq -= self._dq_tmp
                lp.q[i] += dq * T
                np.clip(lp.q[i], r.q_min, r.q_max, out=lp.q[i])
                lp.resync(i, lp.q[i].copy(), dq.copy())
                self._waiting[i] = False
                if self.mode[i] == LinkMode.ACTIVE:
                    self.links[i].send_setpoint(lp.q[i], now)
                    if report:
                        self._event(i, EventKind.FAULT, now, Detail.LOOP_FAULT, self.loop_errors, 0)
        except Exception as exc2:  # pragma: no cover - last resort
            if self.loop_errors <= 3:
                log.critical("RT loop fault handler failed: %r", exc2)

    # ---- stopping

    def _begin_stop(self, now: float) -> None:
        self._stopping = True
        self._t_stop = now
        for i in range(self.n):  # drop plans: the planner holds and decelerates each robot
            self.lp.resync(i, self.lp.q[i].copy(), self.lp.dq[i].copy())
            self._waiting[i] = False

    def _stop_done(self, now: float) -> bool:
        if now - self._t_stop >= self.cfg.stop_decel_s:
            return True
        lp = self.lp
        for i in range(self.n):
            if self.mode[i] == LinkMode.ACTIVE and float(np.max(np.abs(lp.dq[i]))) > 1e-6:
                return False
        return True

    # ------------------------------------------------------------------ hand-over helpers

    def drain(self, max_items: int = 100_000) -> list[tuple[Any, ...]]:
        """Pop up to ``max_items`` outbound items (any thread but the loop)."""
        ring = self.ring
        items = []
        for _ in range(max_items):
            try:
                items.append(ring.popleft())
            except IndexError:
                break
        return items
