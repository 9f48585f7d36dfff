"""The CPU split of a host: which CPU the RT loop owns, which CPUs everything else uses.

DESIGN.md "Real-time notes": with two cores the RT loop owns one, everything else (its
own process's other threads, the planner, Zenoh, the controller emulators) shares the
rest; two SCHED_FIFO loops on one CPU trip the kernel's RT throttling. The rule, written
once here and applied by the two shells that set affinities (``services.local_planner``'s
``--cpu`` and ``controller_emu``'s ``--cpus``):

* the loop's CPU is the one given, else the *last* CPU the process may use when it may
  use at least two, else none (one CPU: no dedicated core, nothing moves);
* the others are every allowed CPU but the loop's.

Pure: the caller reads ``os.sched_getaffinity`` and applies the result.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from .errors import ConfigError

__all__ = ["CpuSplit", "cpus_from_spec", "split_cpus"]


@dataclass(frozen=True, slots=True)
class CpuSplit:
    """Attributes:
    loop: the CPU the RT loop owns (None: no dedicated CPU).
    others: the CPUs of everything else, ascending (all allowed CPUs when ``loop`` is None).
    """

    loop: int | None
    others: tuple[int, ...]


def split_cpus(allowed: Iterable[int], loop: int | None = None) -> CpuSplit:
    """The RT loop's CPU and the rest.

    Args:
        allowed: the CPUs the process may use (``os.sched_getaffinity(0)``).
        loop: the loop's CPU if chosen (``--cpu``); None: the last allowed CPU when there
            are at least two.

    Raises:
        ConfigError: ``loop`` is not an allowed CPU, or nothing is allowed.
    """
    cpus = tuple(sorted(set(allowed)))
    if not cpus:
        raise ConfigError("CPU affinity", "no CPU is allowed")
    if loop is None:
        if len(cpus) < 2:
            return CpuSplit(None, cpus)
        loop = cpus[-1]
    elif loop not in cpus:
        raise ConfigError("--cpu", f"CPU {loop} is not available (allowed {list(cpus)})")
    return CpuSplit(loop, tuple(c for c in cpus if c != loop))


def cpus_from_spec(spec: str, allowed: Iterable[int]) -> tuple[int, ...] | None:
    """The CPUs of a process that is not the RT loop, from a ``--cpus`` spec.

    Args:
        spec: ``"auto"`` (every CPU but the RT loop's default one, :func:`split_cpus`),
            ``"all"`` (no change) or a comma list (``"0"``, ``"0,1"``).
        allowed: the CPUs the process may use.

    Returns:
        The CPUs, ascending, or None for "leave the affinity as it is" (``all``, or
        ``auto`` on a single CPU).

    Raises:
        ConfigError: a malformed list, or CPUs that are not allowed.
    """
    allowed_t = tuple(sorted(set(allowed)))
    s = spec.strip().lower()
    if s == "all":
        return None
    if s == "auto":
        split = split_cpus(allowed_t)
        return split.others if split.loop is not None else None
    try:
        cpus = sorted({int(x) for x in s.split(",") if x.strip()})
    except ValueError:
        raise ConfigError("--cpus", f"not a CPU list: {spec!r} (e.g. 0 or 0,1)") from None
    bad = [c for c in cpus if c not in allowed_t]
    if not cpus or bad:
        raise ConfigError("--cpus", f"CPUs {bad or spec} not available (allowed {list(allowed_t)})")
    return tuple(cpus)
