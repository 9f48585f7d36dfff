"""The hardware-interface seam of the RT loop, shaped like ros2_control's hardware components.

One :class:`HardwareInterface` per robot. The RT loop calls, on its own thread:

* ``activate(t)`` once before the first cycle (the driver starts connecting);
* every cycle ``read(t)`` → the newest :class:`MeasuredState` (or None), then, only while
  the loop's mode of that robot is ``ACTIVE``, ``write(q, t)`` with the next joint setpoint;
* ``deactivate()`` after the loop ended (session closed, socket released).

``health()`` (any thread, off the hot path) reports the driver's :class:`Health`.

Each driver owns its connection lifecycle — sessions, handshakes, resync, reconnects,
resets — and tells the loop what happened through :attr:`HardwareInterface.events`, a list
of ``(DriverEvent, a, b)`` it appends to during ``read`` (rare: transitions only) and the
loop empties after each read. The loop never sees a wire protocol: it resyncs its planner
when a driver reports ``SYNCED``, holds the robot on ``STOPPED`` / ``REJECTED`` / ``LOST``
and turns each report into an event for the planner. The status vocabulary is the one
every controller maps to (:class:`~multiflex_core.protocol.datagram.ControllerStatus`,
:class:`~multiflex_core.protocol.datagram.Fault`).

``read`` and ``write`` are the hot path: they never block, never raise, allocate nothing
beyond what decoding one datagram needs, and cost what a raw socket call costs.

Pacing (:class:`Pacing`): a driver whose controller sets the pace (KUKA RSI, ABB EGM: the
controller sends its state every cycle and expects the answer within it) also implements
``wait(timeout_s)``: block until its controller's next state is ready to read, at most
``timeout_s``. The loop then starts each cycle on that driver's state instead
of its own clock (:class:`~services.local_planner.rt_loop.RTLoop`); at most one driver of
a loop may pace it.

Drivers are chosen per robot by the cell's ``[robots.controller]`` table
(:class:`~multiflex_core.cell.ControllerSpec`): ``driver = "emu_udp"`` names a factory in
the registry (:func:`register`, :func:`create`).
"""

from __future__ import annotations

import enum
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from multiflex_core.errors import ConfigError
from multiflex_core.protocol.datagram import ControllerStatus, Fault

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import ControllerSpec

__all__ = [
    "DriverEvent",
    "DriverFactory",
    "HardwareInterface",
    "HardwareMode",
    "Health",
    "MeasuredState",
    "Pacing",
    "create",
    "driver_names",
    "register",
]


class HardwareMode(enum.IntEnum):
    """A robot's connection state as the loop sees it."""

    CONNECTING = 0
    """No synced controller: no setpoints (the driver keeps trying)."""
    ACTIVE = 1
    """Synced: one setpoint every cycle."""
    STOPPED = 2
    """The controller stopped (protective stop, fault, rejected setpoint): no setpoints
    until it reports OK with its faults cleared."""


class Pacing(enum.StrEnum):
    """Who triggers the loop's cycles."""

    LOOP = "loop"
    """The loop's own clock (absolute deadlines, sleep + spin)."""
    CONTROLLER = "controller"
    """The controller's state datagrams: each cycle answers the state that started it."""


class DriverEvent(enum.IntEnum):
    """What a driver reports to the loop (``(kind, a, b)`` in :attr:`HardwareInterface.events`)."""

    SYNCED = 1
    """Synced at the measured state (just returned by ``read``): the loop resyncs, ACTIVE."""
    STOPPED = 2
    """The controller stopped (``a`` status, ``b`` faults): the loop holds, STOPPED."""
    REJECTED = 3
    """The controller rejected a setpoint (``a`` status, ``b`` the new fault bits) and
    keeps its last accepted one: the loop holds, STOPPED."""
    LOST = 4
    """No state for ``a`` [s]: the loop holds, CONNECTING (the driver reconnects)."""
    SYNC_TIMEOUT = 5
    """Not synced within ``a`` [s] (the driver keeps trying)."""
    WAIT_REST = 6
    """Log: connected while the robot moves (``a`` its largest |dq|, ``b`` the limit)."""
    RESET_SENT = 7
    """Log: a reset was sent to a stopped controller at rest."""
    PERIOD_MISMATCH = 8
    """Log: the controller's period ``a`` [s] differs from the loop's ``b`` [s]."""


@runtime_checkable
class MeasuredState(Protocol):
    """What ``read`` returns: measured joint positions [rad] and velocities [rad/s] (nq,)."""

    @property
    def q(self) -> tuple[float, ...]: ...
    @property
    def dq(self) -> tuple[float, ...]: ...


@dataclass(frozen=True, slots=True)
class Health:
    """A driver's status (``health()``), for logs, telemetry and tests.

    Attributes:
        mode: the driver's connection state.
        status: the controller's last reported status.
        faults: the controller's latched fault bits.
        endpoint: where the controller is (e.g. ``udp://10.0.0.5:47101``).
        counters: the driver's own counters (sent, received, errors, ...).
    """

    mode: HardwareMode
    status: ControllerStatus
    faults: Fault
    endpoint: str = ""
    counters: Mapping[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode.name.lower(),
            "status": self.status.name,
            "faults": int(self.faults),
            "endpoint": self.endpoint,
            "counters": dict(self.counters),
        }


class HardwareInterface(Protocol):
    """One robot's hardware driver (see the module docstring for the call contract)."""

    robot: str
    pacing: Pacing
    events: list[tuple[DriverEvent, float, float]]

    def activate(self, t: float) -> None: ...
    def read(self, t: float) -> MeasuredState | None: ...
    def write(self, q: NDArray[np.float64], t: float) -> bool: ...
    def health(self) -> Health: ...
    def deactivate(self) -> None: ...


class PacingDriver(HardwareInterface, Protocol):
    """A driver whose controller paces the loop (``pacing = Pacing.CONTROLLER``)."""

    def wait(self, timeout_s: float) -> bool: ...


DriverFactory = Callable[..., HardwareInterface]
"""``factory(spec, robot, period_s, **overrides) -> HardwareInterface``; raises
:class:`~multiflex_core.errors.ConfigError` for an option it does not know or accept."""

_REGISTRY: dict[str, DriverFactory] = {}
_BUILTIN = {"emu_udp": "services.local_planner.drivers.emu_udp"}


def register(name: str) -> Callable[[DriverFactory], DriverFactory]:
    """Decorator: register a driver factory under ``name`` (the cell's ``driver = name``)."""

    def deco(factory: DriverFactory) -> DriverFactory:
        _REGISTRY[name] = factory
        return factory

    return deco


def driver_names() -> tuple[str, ...]:
    """Names of the known drivers (built-in and registered)."""
    return tuple(sorted(set(_REGISTRY) | set(_BUILTIN)))


def create(
    spec: ControllerSpec, robot: str, period_s: float, **overrides: Any
) -> HardwareInterface:
    """Build the driver the cell chose for ``robot`` (start-up, not the loop).

    Args:
        spec: the robot's ``[robots.controller]`` table.
        robot: the robot's name.
        period_s: the loop period [s].
        overrides: driver settings given on the command line (win over the cell's).

    Raises:
        ConfigError: unknown driver, or an option the driver rejects.
    """
    name = spec.driver
    if name not in _REGISTRY and name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    factory = _REGISTRY.get(name)
    if factory is None:
        raise ConfigError(
            f"robots[{robot}].controller.driver",
            f"unknown driver {name!r} (known: {', '.join(driver_names())})",
        )
    return factory(spec, robot, period_s, **overrides)
