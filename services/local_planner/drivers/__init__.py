"""Hardware drivers of the RT local planner (:mod:`.base`: the seam; :mod:`.emu_udp`: the
controller datagram protocol over UDP, spoken by :mod:`controller_emu`)."""

from .base import (
    DriverEvent,
    HardwareInterface,
    HardwareMode,
    Health,
    MeasuredState,
    Pacing,
    create,
    driver_names,
    register,
)

__all__ = [
    "DriverEvent",
    "HardwareInterface",
    "HardwareMode",
    "Health",
    "MeasuredState",
    "Pacing",
    "create",
    "driver_names",
    "register",
]
