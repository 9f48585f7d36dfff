"""Real-time setup of the RT loop's thread and process, and the timing defaults.

:func:`setup_rt` runs on the loop thread before its first deadline; every step is
optional and a refused one is a warning in the :class:`RTReport` (logged), never an
error: CPU affinity of the thread, SCHED_FIFO, 1 ns timer slack, ``sys.setswitchinterval``,
``gc.collect(); gc.freeze(); gc.disable()`` (process-wide) and ``mlockall(MCL_CURRENT)``.
Never ``MCL_FUTURE``: in a process that also runs Zenoh it caused 30–60 ms stalls
(DESIGN.md "Real-time notes"), so at most the pages present after setup are locked.
:func:`teardown_rt` undoes what can be undone (the garbage collector, the switch
interval, the memory lock) when the loop ends.
"""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import sys
import threading
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RTReport", "default_spin_s", "default_switch_interval_s", "setup_rt", "teardown_rt"]

log = logging.getLogger("services.local_planner.rt_loop")

_PR_SET_TIMERSLACK = 29
_MCL_CURRENT = 1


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
    # what teardown_rt restores
    old_switch_interval_s: float | None = None
    gc_was_enabled: bool = True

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


def setup_rt(
    rep: RTReport,
    *,
    cpu: int | None,
    rt_priority: int | None,
    switch_interval_s: float | None,
    freeze_gc: bool,
    lock_memory: bool,
) -> RTReport:
    """Apply the RT settings to the calling thread (and process), recording into ``rep``."""
    rep.tid = tid = threading.get_native_id()
    if cpu is not None:
        try:
            os.sched_setaffinity(tid, {cpu})
            rep.cpu = cpu
        except (OSError, ValueError, AttributeError) as exc:
            rep.warnings.append(f"CPU affinity {cpu} not permitted: {exc}")
    if rt_priority is not None:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(rt_priority))
            rep.fifo_priority = rt_priority
        except (OSError, AttributeError) as exc:
            rep.warnings.append(
                f"SCHED_FIFO priority {rt_priority} not permitted ({exc}); normal scheduling"
            )
    try:  # 1 ns timer slack: matters when not SCHED_FIFO (RT threads have none)
        if _libc().prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
            rep.timer_slack_ns = 1
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if switch_interval_s is not None:
        rep.old_switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(switch_interval_s)
    rep.switch_interval_s = sys.getswitchinterval()
    if freeze_gc:
        rep.gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        rep.gc_frozen = True
    if lock_memory:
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
    return rep


def teardown_rt(rep: RTReport) -> None:
    """Undo :func:`setup_rt` where it can be undone (gc, switch interval, memory lock)."""
    if rep.gc_frozen:
        gc.unfreeze()
        if rep.gc_was_enabled:
            gc.enable()
    if rep.old_switch_interval_s is not None:
        sys.setswitchinterval(rep.old_switch_interval_s)
    if rep.memory_locked:
        try:
            _libc().munlockall()
        except (OSError, AttributeError):  # pragma: no cover
            pass
