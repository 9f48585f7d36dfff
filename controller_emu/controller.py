"""The robot controller's logic, without socket or clock: sessions, setpoint checks,
watchdog, servo model, fault injection, counters.

:class:`ControllerLogic` is driven by its shell (:mod:`controller_emu.emulator`, real
time over UDP) or by a test in virtual time: ``on_datagram(data, addr, t)`` for each
received datagram and ``tick(t)`` once per controller period. Times ``t`` [s] come
from the caller's clock.

Behaviour (what a real streaming controller does; cf. KUKA RSI, UR RTDE, ABB EGM):

- **Session.** Only datagrams from the configured peer host (and port, if set) are
  considered. A HELLO opens a session (WELCOME carries a random token); SETPOINT,
  RESET and BYE must come from the session's address with its token, otherwise they
  are ignored and counted ``foreign``. A HELLO from another port cannot take over a
  session that was active within ``session_takeover_s``.
- **Sequence.** ``seq`` must increase: a jump counts the skipped numbers in
  ``seq_gaps``; an older ``seq`` is ``late`` (dropped) unless it was already seen
  (``duplicates``, dropped; a 64-wide window remembers what was seen).
- **Limit checks** on each in-order setpoint ``q_sp`` (``n`` = seq distance to the
  previous accepted setpoint, ``T`` = period):

      joint:         q_min - joint_tol <= q_sp <= q_max + joint_tol
      velocity:      |v_sp| <= dq_max·(1+limit_tol),   v_sp = (q_sp - q_prev)/(n·T)
      acceleration:  |a_sp| <= ddq_max·(1+limit_tol),  a_sp = (v_sp - v_prev)/(½(n + n_prev)·T)

  After a handshake or a reset, ``q_prev`` and ``v_prev`` are the measured plant
  state (``n_prev = 1``) and ``n`` counts from the session's start (the client numbers
  from 1) or from the newest seq seen before the reset; a seq jump longer than the
  watchdog anchors at the plant with ``n = 1``. A failing setpoint is
  rejected (counted ``rejected_limit``, its fault bit latched, its seq reported as
  ``rejected_seq``); the robot never follows it and keeps tracking the last accepted one.
- **Watchdog.** Armed by the first accepted setpoint of a session (or after a
  reset); ``watchdog_periods`` consecutive periods without a new accepted setpoint →
  PROTECTIVE_STOP: the plant brakes to rest within ``ddq_max`` and holds; setpoints are
  ignored until a RESET (accepted only at rest) clears it.
- **Fault injection** (tests), on the receive side with a seeded generator: each
  received datagram is dropped with ``loss_p``, delivered twice with ``dup_p``, or held
  for ``delay_s`` with ``delay_p`` (independently per datagram, so a delayed setpoint
  may arrive after newer ones and count as late).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from multiflex_core.errors import ConfigError, ProtocolError
from multiflex_core.histogram import FULL_FIELDS, Histogram
from multiflex_core.plant import PlantParams, PlantState, decelerate, step
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol.datagram import ControllerCounters, ControllerStatus, Fault

__all__ = ["ControllerConfig", "ControllerLogic", "FaultInjection", "LOOPBACK"]

LOOPBACK = "127.0.0.1"
Address = tuple[str, int]


@dataclass(frozen=True, slots=True)
class FaultInjection:
    """Receive-side fault injection (for tests). Probabilities in [0, 1].

    Attributes:
        loss_p: probability that a received datagram is dropped.
        dup_p: probability that it is processed twice.
        delay_p: probability that it is held back for ``delay_s`` [s].
        delay_s: the delay spike duration [s].
        seed: seed of the injection's random generator.
    """

    loss_p: float = 0.0
    dup_p: float = 0.0
    delay_p: float = 0.0
    delay_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss_p", "dup_p", "delay_p"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ConfigError(
                    f"FaultInjection.{name}", f"must be a probability in [0, 1], got {v}"
                )
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0.0):
            raise ConfigError("FaultInjection.delay_s", f"must be >= 0, got {self.delay_s}")

    @property
    def enabled(self) -> bool:
        """True when any injection is active."""
        return self.loss_p > 0.0 or self.dup_p > 0.0 or (self.delay_p > 0.0 and self.delay_s > 0.0)


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """Controller settings (defaults as documented).

    Attributes:
        robot: robot name (a HELLO naming another robot is ignored; "" in a HELLO matches any).
        period_s: controller period [s].
        watchdog_periods: consecutive periods without a valid setpoint before a protective stop.
        limit_tol: relative tolerance on the implied velocity / acceleration checks.
        joint_tol: absolute tolerance on the joint-limit check [rad].
        peer_host: the only host setpoints are accepted from (loopback only).
        peer_port: the only client port accepted; 0 = any port of ``peer_host``.
        session_takeover_s: a HELLO from another port may replace a session silent this long [s].
        session_seed: seed of the session-token generator (None: from the OS).
    """

    robot: str = ""
    period_s: float = 0.004
    watchdog_periods: int = 3
    limit_tol: float = 0.05
    joint_tol: float = 1e-9
    peer_host: str = LOOPBACK
    peer_port: int = 0
    session_takeover_s: float = 0.5
    session_seed: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 1e-4 <= self.period_s <= 1.0):
            raise ConfigError(
                "ControllerConfig.period_s", f"must be in [0.1 ms, 1 s], got {self.period_s}"
            )
        if self.watchdog_periods < 1:
            raise ConfigError("ControllerConfig.watchdog_periods", "must be >= 1")
        if not (0.0 <= self.limit_tol <= 1.0):
            raise ConfigError(
                "ControllerConfig.limit_tol", f"must be in [0, 1], got {self.limit_tol}"
            )
        if not (self.joint_tol >= 0.0):
            raise ConfigError("ControllerConfig.joint_tol", "must be >= 0")
        if self.peer_host != LOOPBACK:
            raise ConfigError(
                "ControllerConfig.peer_host",
                f"only {LOOPBACK} is supported, got {self.peer_host!r}",
            )
        if not (0 <= self.peer_port <= 65535):
            raise ConfigError("ControllerConfig.peer_port", f"not a port: {self.peer_port}")
        if len(self.robot) > dg.MAX_ROBOT_NAME:
            raise ConfigError("ControllerConfig.robot", "name too long")


class _Counters:
    """Mutable twin of :class:`ControllerCounters` (plus injection counters)."""

    __slots__ = (*ControllerCounters._fields, "injected_loss", "injected_dup", "injected_delay")

    def __init__(self) -> None:
        self.received = 0
        self.accepted = 0
        self.rejected_limit = 0
        self.seq_gaps = 0
        self.late = 0
        self.duplicates = 0
        self.foreign = 0
        self.watchdog_trips = 0
        self.malformed = 0
        self.missed_periods = 0
        self.injected_loss = 0
        self.injected_dup = 0
        self.injected_delay = 0

    def frozen(self) -> ControllerCounters:
        return ControllerCounters(*[getattr(self, n) for n in ControllerCounters._fields])

    def as_list(self) -> list[int]:
        return [getattr(self, n) for n in ControllerCounters._fields]

    def as_dict(self) -> dict[str, int]:
        return {n: getattr(self, n) for n in self.__slots__}


_WINDOW = 64
_MAX_DELAYED = 1024
_WINDOW_MASK = (1 << _WINDOW) - 1


class ControllerLogic:
    """One robot controller's state machine (no I/O, no clock).

    Args:
        cfg: controller settings.
        params: plant limits and servo dynamics.
        q_home: initial joint position [rad] (nq,), inside the joint limits (nq: the
            plant's joint count; setpoints of another count are malformed).
        injection: receive-side fault injection (None: none).
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        params: PlantParams,
        q_home: ArrayLike,
        injection: FaultInjection | None = None,
    ) -> None:
        self.cfg = cfg
        self.params = params
        nq = int(params.q_min.shape[0])
        self.nq = nq
        q0 = np.array(q_home, dtype=np.float64).reshape(-1)
        if q0.shape != (nq,) or not np.all(np.isfinite(q0)):
            raise ConfigError(
                "ControllerLogic.q_home", f"expected {nq} finite joint values, got {q_home!r}"
            )
        if not params.within_limits(q0, tol=1e-9):
            raise ConfigError(
                "ControllerLogic.q_home", f"home {q0.tolist()} is outside the joint limits"
            )
        self.plant = PlantState(q0)
        scratch = PlantState(q0)  # compile / load the plant kernels now, not in the first period
        step(scratch, q0, cfg.period_s, params)
        decelerate(scratch, cfg.period_s, params)
        self.target: NDArray[np.float64] = q0.copy()
        self.status = ControllerStatus.NOT_CONNECTED
        self.faults = Fault.NONE
        self.counters = _Counters()
        self.arrival = Histogram()
        """Inter-arrival time of in-order setpoints of the session [s]."""
        self.injection = injection if injection is not None and injection.enabled else None
        self._inj_rng = np.random.default_rng(injection.seed if injection is not None else 0)
        self._delayed: deque[tuple[float, bytes, Address]] = deque()
        self._token_rng = np.random.default_rng(cfg.session_seed)
        # session
        self.session = 0
        self.peer: Address | None = None
        self._hello_nonce = -1
        self._last_peer_rx = -math.inf
        # sequence tracking
        self._last_seq = -1
        self._seen = 0  # bit i: seq (last_seq - 1 - i) was seen
        self._last_arrival = math.nan
        # setpoint reference for the limit checks
        self._fresh = True
        self._ref_seq = 0
        self._ref_n = 1
        self._q_ref = q0.copy()
        self._v_ref = np.zeros(nq)
        self._q_sp = np.zeros(nq)
        self._v_sp = np.zeros(nq)
        self._a_sp = np.zeros(nq)
        self._vel_lim = params.dq_max * (1.0 + cfg.limit_tol)
        self._acc_lim = params.ddq_max * (1.0 + cfg.limit_tol)
        self._q_lo = params.q_min - cfg.joint_tol
        self._q_hi = params.q_max + cfg.joint_tol
        # watchdog / reporting
        self._armed = False
        self._fresh_this_period = False
        self._missed = 0
        self.seq_ack = 0
        self.rejected_seq = 0
        self.state_seq = 0

    # ------------------------------------------------------------------ receive side

    def on_datagram(self, data: bytes, addr: Address, t: float) -> list[tuple[bytes, Address]]:
        """Handle one datagram received at time ``t`` [s] from ``addr``.

        Returns:
            datagrams to send (at most one WELCOME), as ``(bytes, address)``.
        """
        self.counters.received += 1
        inj = self.injection
        if inj is not None:
            rng = self._inj_rng
            if inj.loss_p > 0.0 and rng.random() < inj.loss_p:
                self.counters.injected_loss += 1
                return []
            if inj.delay_p > 0.0 and inj.delay_s > 0.0 and rng.random() < inj.delay_p:
                if len(self._delayed) >= _MAX_DELAYED:  # bounded memory: drop instead
                    self.counters.injected_loss += 1
                    return []
                self.counters.injected_delay += 1
                self._delayed.append((t + inj.delay_s, bytes(data), addr))
                return []
            if inj.dup_p > 0.0 and rng.random() < inj.dup_p:
                self.counters.injected_dup += 1
                out = self._handle(data, addr, t)
                out += self._handle(data, addr, t)
                return out
        return self._handle(data, addr, t)

    def next_delayed_due(self) -> float | None:
        """Due time [s] of the earliest held-back datagram (None when none)."""
        if not self._delayed:
            return None
        return min(d[0] for d in self._delayed)

    def release_delayed(self, t: float) -> list[tuple[bytes, Address]]:
        """Deliver the held-back datagrams whose delay has expired by ``t``."""
        out: list[tuple[bytes, Address]] = []
        if not self._delayed:
            return out
        keep: deque[tuple[float, bytes, Address]] = deque()
        while self._delayed:
            item = self._delayed.popleft()
            if item[0] <= t:
                out += self._handle(item[1], item[2], item[0])
            else:
                keep.append(item)
        self._delayed = keep
        return out

    def _handle(self, data: bytes, addr: Address, t: float) -> list[tuple[bytes, Address]]:
        c = self.counters
        if addr[0] != self.cfg.peer_host or (self.cfg.peer_port and addr[1] != self.cfg.peer_port):
            c.foreign += 1
            return []
        try:
            msg = dg.decode(data, self.nq)  # a setpoint of another joint count is malformed
        except ProtocolError:
            c.malformed += 1
            return []
        if isinstance(msg, dg.Setpoint):
            if addr != self.peer or msg.session != self.session or self.session == 0:
                c.foreign += 1
                return []
            self._last_peer_rx = t
            self._on_setpoint(msg, t)
            return []
        if isinstance(msg, dg.Hello):
            return self._on_hello(msg, addr, t)
        if isinstance(msg, dg.Reset | dg.Bye):
            if addr != self.peer or msg.session != self.session or self.session == 0:
                c.foreign += 1
                return []
            self._last_peer_rx = t
            if isinstance(msg, dg.Reset):
                self.reset()
            else:
                self._close_session()
            return []
        c.malformed += 1  # a WELCOME / STATE sent to a controller: wrong direction
        return []

    def _on_hello(self, msg: dg.Hello, addr: Address, t: float) -> list[tuple[bytes, Address]]:
        if msg.robot and self.cfg.robot and msg.robot != self.cfg.robot:
            self.counters.foreign += 1
            return []
        if self.session and addr == self.peer and msg.nonce == self._hello_nonce:
            pass  # a retransmitted HELLO: answer with the same session
        elif (
            self.session
            and addr != self.peer
            and t - self._last_peer_rx < self.cfg.session_takeover_s
        ):
            self.counters.foreign += 1
            return []
        else:
            self._open_session(addr, msg.nonce, t)
        reply = dg.encode_welcome(
            msg.nonce, self.session, self.cfg.robot, self.cfg.period_s, self.plant.q
        )
        return [(reply, addr)]

    def _open_session(self, addr: Address, nonce: int, t: float) -> None:
        token = self.session
        while token == self.session or token == 0:
            token = int(self._token_rng.integers(1, dg.U32_MAX, endpoint=True))
        self.session = token
        self.peer = addr
        self._hello_nonce = nonce
        self._last_peer_rx = t
        self._last_seq = -1
        self._seen = 0
        self._last_arrival = math.nan
        self._fresh = True
        self._ref_seq = 0  # the client numbers a new session's setpoints from 1
        self._armed = False
        self._missed = 0
        if self.status == ControllerStatus.NOT_CONNECTED:
            self.status = ControllerStatus.OK

    def _close_session(self) -> None:
        self.session = 0
        self.peer = None
        self._armed = False
        self._fresh = True
        if self.status == ControllerStatus.OK:
            self.status = ControllerStatus.NOT_CONNECTED

    def _on_setpoint(self, sp: dg.Setpoint, t: float) -> None:
        c = self.counters
        seq = sp.seq
        last = self._last_seq
        if last >= 0:
            if seq <= last:
                d = last - seq
                if d == 0:
                    c.duplicates += 1
                    return
                bit = 1 << (d - 1)
                if d <= _WINDOW and self._seen & bit:
                    c.duplicates += 1
                    return
                c.late += 1
                if d <= _WINDOW:
                    self._seen |= bit
                return
            gap = seq - last
            if gap > 1:
                c.seq_gaps += gap - 1
            if gap > _WINDOW:
                self._seen = 0
            else:
                self._seen = ((self._seen << gap) | (1 << (gap - 1))) & _WINDOW_MASK
        self._last_seq = seq
        if self._last_arrival == self._last_arrival:  # not NaN
            self.arrival.add(t - self._last_arrival)
        self._last_arrival = t
        if self.status != ControllerStatus.OK:
            return  # stopped: ignored until a reset
        self._check_and_accept(sp)

    def _check_and_accept(self, sp: dg.Setpoint) -> None:
        q = self._q_sp
        q[:] = sp.q
        bad = Fault.NONE
        if np.any(q < self._q_lo) or np.any(q > self._q_hi):
            bad |= Fault.JOINT_LIMIT
        n = sp.seq - self._ref_seq
        if n > self.cfg.watchdog_periods or n < 1:
            q_ref = self.plant.q  # a jump in seq: anchor at the robot, strictly
            v_ref = self.plant.dq
            n = 1
            n_prev = 1
        elif self._fresh:
            q_ref = self.plant.q  # first setpoint(s): anchor at the robot
            v_ref = self.plant.dq
            n_prev = 1
        else:
            q_ref = self._q_ref
            v_ref = self._v_ref
            n_prev = self._ref_n
        T = self.cfg.period_s
        v = self._v_sp
        np.subtract(q, q_ref, out=v)
        v /= n * T
        if np.any(np.abs(v) > self._vel_lim):
            bad |= Fault.VELOCITY_LIMIT
        a = self._a_sp
        np.subtract(v, v_ref, out=a)
        a /= 0.5 * (n + n_prev) * T
        if np.any(np.abs(a) > self._acc_lim):
            bad |= Fault.ACCELERATION_LIMIT
        if bad:
            self.counters.rejected_limit += 1
            self.faults |= bad
            self.rejected_seq = sp.seq
            return
        self.counters.accepted += 1
        self.target[:] = q
        self._q_ref[:] = q
        self._v_ref[:] = v
        self._ref_seq = sp.seq
        self._ref_n = n
        self._fresh = False
        self._armed = True
        self._fresh_this_period = True
        self.seq_ack = sp.seq

    # ------------------------------------------------------------------ commands

    def reset(self) -> bool:
        """Clear latched faults and a protective stop / fault, if the robot is at rest.

        Returns:
            True when the reset was accepted.
        """
        if not self.plant.is_at_rest():
            return False
        self.faults = Fault.NONE
        self.rejected_seq = 0
        if self.status in (ControllerStatus.PROTECTIVE_STOP, ControllerStatus.FAULT):
            self.status = ControllerStatus.OK if self.session else ControllerStatus.NOT_CONNECTED
        self.target[:] = self.plant.q
        self._fresh = True
        self._ref_seq = max(self._last_seq, 0)  # the client continues its numbering
        self._armed = False
        self._missed = 0
        return True

    def fault(self) -> None:
        """Enter FAULT (an internal error was caught by the shell): brake and hold until reset."""
        self.status = ControllerStatus.FAULT
        self.faults |= Fault.INTERNAL
        self._armed = False

    # ------------------------------------------------------------------ period

    def tick(self, t: float, send: bool = True) -> tuple[bytes, Address] | None:
        """Advance one controller period ending at ``t`` [s]: watchdog, plant, STATE.

        Returns:
            the STATE datagram for the session's peer (None without a session or
            when ``send`` is False).
        """
        T = self.cfg.period_s
        c = self.counters
        if self.status == ControllerStatus.OK and self._armed:
            if self._fresh_this_period:
                self._missed = 0
            else:
                self._missed += 1
                c.missed_periods += 1
                if self._missed >= self.cfg.watchdog_periods:
                    self.status = ControllerStatus.PROTECTIVE_STOP
                    self.faults |= Fault.WATCHDOG
                    c.watchdog_trips += 1
                    self._armed = False
        self._fresh_this_period = False
        if self.status == ControllerStatus.OK:
            step(self.plant, self.target, T, self.params)
        else:
            decelerate(self.plant, T, self.params)
            self.target[:] = self.plant.q
        self.state_seq += 1
        if not send or self.peer is None:
            return None
        data = dg.encode_state(
            self.session,
            self.state_seq,
            self.seq_ack,
            self.rejected_seq,
            t,
            self.plant.q,
            self.plant.dq,
            int(self.status),
            int(self.faults),
            c.as_list(),
        )
        return data, self.peer

    # ------------------------------------------------------------------ reporting

    def snapshot(self) -> dict[str, object]:
        """Counters, status and the arrival-jitter summary (for logs and tests)."""
        return {
            "status": self.status.name,
            "faults": int(self.faults),
            "session": self.session,
            "q": self.plant.q.tolist(),
            "dq": self.plant.dq.tolist(),
            "counters": self.counters.as_dict(),
            "arrival_interval_us": self.arrival.summary_us(FULL_FIELDS),
        }
