"""The servo model of a robot controller: one plant shared by the lockstep simulation
and the controller emulator.

Pure: no clock, no socket, no randomness. ``step`` advances a :class:`PlantState`
in place by ``dt`` toward a commanded joint position; ``decelerate`` brings it to
rest (protective stop). Both are compiled numba kernels on (nq,) float64 arrays and
allocate nothing (about 1 µs per call, see ``tests/core/test_plant.py``).

Model (per joint, independently; discrete time, step ``T = dt``):

A first-order position servo with time constant ``tau`` (exactly discretised for a
command held over the step), limited like a real drive::

    g      = 1 - exp(-T / tau)                  (g = 1 when tau = 0: dead-beat)
    c[k]   = clip(q_cmd, q_min, q_max)
    e      = c[k] - q[k]
    v_c    = clip((c[k] - c[k-1]) / T, -dq_max, dq_max)   (command velocity, feed-forward)
    v_des  = g · e / T                          (the velocity that closes g·e in one step)
    v_des  = clip(v_des, v_c - B(|e|), v_c + B(|e|))      (no overshoot of a command that stops)
    v      = clip(v_des, -B(q[k] - q_min - m), +B(q_max - q[k] - m))   (joint limits)
    v      = clip(v, dq[k] - ddq_max·T, dq[k] + ddq_max·T)             (acceleration)
    v      = clip(v, -dq_max, dq_max)                                  (velocity)
    dq[k+1] = v ;   q[k+1] = q[k] + v · T

``B(D)`` is the largest velocity from which the discrete system (``q += v·T``,
``|Δv| <= a·T``) can still stop within a distance ``D`` [rad]:
``B(D) = a·(-T/2 + sqrt(T²/4 + 2·D/a))`` (the inverse of ``D = v²/(2a) + v·T/2``,
exact along a full-braking sequence). Bounding ``v - v_c`` rather than ``v``
lets a moving stream of setpoints be followed at its own speed while a step
command is approached along the braking curve. The margin ``m = a·T²/8`` covers the last,
fractional braking step, so a plant that starts within its limits never leaves
them. Velocity and acceleration bounds are applied last, so they hold always
(for a state that starts within them); the position bound is an invariant kept by
braking early, not a clip.

With the default ``tau = 0`` the servo is dead-beat: a command reachable within
the limits is reached at the end of the step it was applied for, i.e. the
measured position lags the stream of setpoints by exactly one period (a
streaming interface such as KUKA RSI or ABB EGM behaves like this: the setpoint
of cycle k is the position of cycle k+1). ``tau > 0`` adds a first-order lag
(servo bandwidth ``1/(2π·tau)``): a ramp command at speed ``v`` is then followed
with a steady error ``v·T/g`` (≈ 1.58 periods for ``tau = T``).

A non-finite command is treated as "hold": the joint brakes to rest.
The state keeps the previous (clipped) command ``c[k-1]`` for the feed-forward;
:func:`decelerate` resets it to the current position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigError
from .robot_description import MAX_NQ

__all__ = ["PlantParams", "PlantState", "decelerate", "step"]


def _vec(name: str, value: ArrayLike, nq: int | None) -> NDArray[np.float64]:
    a = np.array(value, dtype=np.float64).reshape(-1)
    if nq is None and not 1 <= a.shape[0] <= MAX_NQ:
        raise ConfigError(
            f"PlantParams.{name}", f"expected 1..{MAX_NQ} values, got shape {np.shape(value)}"
        )
    if nq is not None and a.shape != (nq,):
        raise ConfigError(
            f"PlantParams.{name}", f"expected {nq} values (as q_min), got shape {np.shape(value)}"
        )
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"PlantParams.{name}", f"values must be finite, got {a.tolist()}")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True, eq=False)
class PlantParams:
    """Limits and servo dynamics of one robot. Arrays are (nq,) float64, read-only copies.

    Attributes:
        q_min: lower joint limits [rad].
        q_max: upper joint limits [rad].
        dq_max: velocity limits [rad/s] (> 0).
        ddq_max: acceleration limits [rad/s²] (> 0).
        tau_s: first-order servo time constant [s]; 0 = dead-beat (one-period lag).
    """

    q_min: NDArray[np.float64]
    q_max: NDArray[np.float64]
    dq_max: NDArray[np.float64]
    ddq_max: NDArray[np.float64]
    tau_s: float = 0.0

    def __post_init__(self) -> None:
        nq: int | None = None
        for name in ("q_min", "q_max", "dq_max", "ddq_max"):
            a = _vec(name, getattr(self, name), nq)
            nq = a.shape[0]
            object.__setattr__(self, name, a)
        if not np.all(self.q_min < self.q_max):
            raise ConfigError("PlantParams", "q_min must be < q_max for every joint")
        if not np.all(self.dq_max > 0.0):
            raise ConfigError("PlantParams.dq_max", "velocity limits must be > 0")
        if not np.all(self.ddq_max > 0.0):
            raise ConfigError("PlantParams.ddq_max", "acceleration limits must be > 0")
        tau = float(self.tau_s)
        if not (math.isfinite(tau) and tau >= 0.0):
            raise ConfigError(
                "PlantParams.tau_s", f"must be a finite number >= 0, got {self.tau_s!r}"
            )
        object.__setattr__(self, "tau_s", tau)

    @classmethod
    def from_model(cls, model: Any, tau_s: float = 0.0) -> PlantParams:
        """From any object with ``q_min, q_max, dq_max, ddq_max`` (e.g. a ``RobotModel``)."""
        return cls(model.q_min, model.q_max, model.dq_max, model.ddq_max, tau_s)

    def within_limits(self, q: ArrayLike, tol: float = 0.0) -> bool:
        """True when every joint of ``q`` lies in ``[q_min - tol, q_max + tol]``."""
        a = np.asarray(q, dtype=np.float64)
        return bool(np.all(a >= self.q_min - tol) and np.all(a <= self.q_max + tol))

    def gain(self, dt: float) -> float:
        """The discrete servo gain ``g = 1 - exp(-dt/tau)`` (1 for a dead-beat servo)."""
        return 1.0 if self.tau_s <= 0.0 else -math.expm1(-dt / self.tau_s)


class PlantState:
    """Measured joint state of the plant: position ``q`` [rad] and velocity ``dq`` [rad/s].

    Mutable; :func:`step` and :func:`decelerate` update the arrays in place (the
    array objects never change, so references to them stay valid).
    """

    __slots__ = ("q", "dq", "q_cmd_prev")

    def __init__(self, q: ArrayLike, dq: ArrayLike | None = None) -> None:
        self.q: NDArray[np.float64] = np.array(q, dtype=np.float64).reshape(-1)
        nq = self.q.shape[0]
        if not 1 <= nq <= MAX_NQ:
            raise ValueError(f"PlantState: q must have 1..{MAX_NQ} joints, got {nq}")
        self.dq: NDArray[np.float64] = (
            np.zeros(nq) if dq is None else np.array(dq, dtype=np.float64).reshape(nq)
        )
        self.q_cmd_prev: NDArray[np.float64] = self.q.copy()
        """The previous step's (clipped) command [rad] (feed-forward; internal)."""

    def copy(self) -> PlantState:
        """An independent copy."""
        c = PlantState(self.q, self.dq)
        c.q_cmd_prev[:] = self.q_cmd_prev
        return c

    def is_at_rest(self, tol: float = 1e-9) -> bool:
        """True when every joint velocity is below ``tol`` [rad/s]."""
        return bool(np.all(np.abs(self.dq) <= tol))

    def __repr__(self) -> str:
        return f"PlantState(q={self.q.tolist()}, dq={self.dq.tolist()})"


@numba.njit(cache=True, nogil=True, fastmath=False)
def _brake_bound(dist: float, a: float, dt: float) -> float:
    """Largest velocity from which the plant can still stop within ``dist`` (0 if dist <= 0)."""
    if dist <= 0.0:
        return 0.0
    h = 0.5 * dt
    return a * (math.sqrt(h * h + 2.0 * dist / a) - h)


@numba.njit(cache=True, nogil=True, fastmath=False)
def _step_kernel(  # type: ignore[no-untyped-def]
    q, dq, c_prev, q_cmd, dt, g, q_min, q_max, dq_max, ddq_max, hold
):  # pragma: no cover
    # (compiled; covered through step()/decelerate())
    if not (dt > 0.0):
        return
    for i in range(q.shape[0]):
        a = ddq_max[i]
        v0 = dq[i]
        qi = q[i]
        margin = 0.125 * a * dt * dt
        vm = dq_max[i]
        if hold:
            v = 0.0
            c_prev[i] = qi
        else:
            c = q_cmd[i]
            if not math.isfinite(c):
                v = 0.0
                c_prev[i] = qi
            else:
                if c < q_min[i]:
                    c = q_min[i]
                elif c > q_max[i]:
                    c = q_max[i]
                vc = (c - c_prev[i]) / dt
                if vc > vm:
                    vc = vm
                elif vc < -vm:
                    vc = -vm
                c_prev[i] = c
                e = c - qi
                v = g * e / dt
                bound = _brake_bound(abs(e), a, dt)
                if v > vc + bound:
                    v = vc + bound
                elif v < vc - bound:
                    v = vc - bound
                # never pass the point where the command itself would stop (braking at a): a
                # plant catching up on a command (after a stall, a lag) must not overshoot it
                # when the command decelerates; the bound above, relative to the moving
                # command, alone let it (24 degrees on a shoulder after a 100 ms stall)
                # (with the command's speed as far as a feasible stream can have changed since
                # the last step: after a gap, (c - c_prev)/dt overstates it)
                vs = vc
                if vs > 0.0 and vs > max(v0, 0.0) + a * dt:
                    vs = max(v0, 0.0) + a * dt
                elif vs < 0.0 and vs < min(v0, 0.0) - a * dt:
                    vs = min(v0, 0.0) - a * dt
                # signed distance to the command's stop: c, then steps at vs - a·dt, vs - 2a·dt, …
                s = e + vs * (abs(vs) / (2.0 * a) - 0.5 * dt)
                if s >= 0.0:
                    hi = _brake_bound(s, a, dt) * (1.0 + 1e-9) + 1e-12  # (round-off slack)
                    if v > hi:
                        v = hi
                else:
                    lo_s = -_brake_bound(-s, a, dt) * (1.0 + 1e-9) - 1e-12
                    if v < lo_s:
                        v = lo_s
        # joint limits: keep the ability to stop inside [q_min, q_max]
        up = _brake_bound(q_max[i] - qi - margin, a, dt)
        lo = -_brake_bound(qi - q_min[i] - margin, a, dt)
        if v > up:
            v = up
        if v < lo:
            v = lo
        # acceleration, then velocity (always respected)
        dv = a * dt
        if v > v0 + dv:
            v = v0 + dv
        elif v < v0 - dv:
            v = v0 - dv
        if v > vm:
            v = vm
        elif v < -vm:
            v = -vm
        dq[i] = v
        q[i] = qi + v * dt


def step(state: PlantState, q_cmd: NDArray[np.float64], dt: float, params: PlantParams) -> None:
    """Advance ``state`` in place by ``dt`` [s] toward the joint command ``q_cmd`` (nq,) [rad].

    Never exceeds ``dq_max`` or ``ddq_max`` (for a state that starts within them)
    and never leaves ``[q_min, q_max]`` (for a state that starts inside). A command
    outside the joint limits is clipped to them; a non-finite one brakes to rest.
    ``dt <= 0`` does nothing. No allocation.
    """
    _step_kernel(
        state.q, state.dq, state.q_cmd_prev, q_cmd, dt, params.gain(dt),
        params.q_min, params.q_max, params.dq_max, params.ddq_max, False,
    )  # fmt: skip


def decelerate(state: PlantState, dt: float, params: PlantParams) -> None:
    """Protective stop: brake every joint toward rest at up to ``ddq_max``, in place.

    Once at rest the state holds (``dq = 0``, ``q`` constant). The joint-limit
    invariant of :func:`step` still applies. ``dt <= 0`` does nothing.
    """
    _step_kernel(
        state.q, state.dq, state.q_cmd_prev, state.q, dt, 1.0,
        params.q_min, params.q_max, params.dq_max, params.ddq_max, True,
    )  # fmt: skip
