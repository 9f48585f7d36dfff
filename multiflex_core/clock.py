"""Time sources. The only module of multiflex that reads the wall clock.

Every loop takes a :class:`Clock`: :class:`MonotonicClock` in the services, a
:class:`VirtualClock` advanced by the lockstep simulation in tests and
``multiflex simulate``.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A monotonic time source [s] that can sleep until an absolute deadline."""

    def now(self) -> float:
        """Monotonic time [s]."""
        ...

    def sleep_until(self, t: float) -> None:
        """Block until ``now() >= t`` (returns at once if already past)."""
        ...


class MonotonicClock:
    """Real time: ``time.monotonic`` and an absolute-deadline sleep.

    Args:
        spin_s: the last ``spin_s`` seconds before a deadline are busy-waited instead
            of slept (DESIGN.md: sleeping to ~200 µs before the deadline and spinning
            the rest gave p99.9 49 µs with 0 misses at 1 ms). 0 disables spinning.
    """

    __slots__ = ("spin_s",)

    def __init__(self, spin_s: float = 0.0) -> None:
        if spin_s < 0.0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        self.spin_s = spin_s

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < t:
            pass


class PerfClock(MonotonicClock):
    """:class:`MonotonicClock` that reads ``time.perf_counter`` (finer on some kernels)."""

    __slots__ = ()

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < t:
            pass


class VirtualClock:
    """Simulated time, advanced explicitly by a lockstep simulation.

    ``sleep_until`` does not block: it jumps the clock forward to the deadline, so
    code written against :class:`Clock` runs unchanged in virtual time.
    """

    __slots__ = ("_t",)

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> float:
        """Move time forward by ``dt`` [s] (must be >= 0); returns the new time."""
        if not dt >= 0.0:
            raise ValueError(f"virtual time cannot go backwards (dt={dt})")
        self._t += dt
        return self._t

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            self._t = float(t)
