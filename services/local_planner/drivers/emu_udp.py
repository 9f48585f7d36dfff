"""The ``emu_udp`` driver: the controller datagram protocol over UDP (the emulator's, and
any controller speaking :mod:`multiflex_core.protocol.datagram`).

Two layers:

* :class:`EmuUdpClient` — one non-blocking UDP socket connected to one controller (the
  kernel drops datagrams from anyone else): HELLO / WELCOME sessions, SETPOINT, RESET,
  BYE out, STATE in. ``send_setpoint`` and ``poll`` never block and never raise: a send
  that fails is counted, ``poll`` reads until ``EAGAIN`` and keeps the newest STATE.
  :meth:`~EmuUdpClient.handshake` and :meth:`~EmuUdpClient.rtt` block (bounded) and
  belong to start-up and diagnostics, never to the loop.
* :class:`EmuUdpDriver` — the :class:`~.base.HardwareInterface` over a client: the
  connection state machine of one robot (below), reported to the loop as
  :class:`~.base.DriverEvent`\\ s.

The state machine (``HardwareMode``):

* ``CONNECTING``: HELLO every ``hello_retry_s`` until WELCOME + first STATE; then SYNCED
  (the loop resyncs its planner at the measured state: no setpoint jump after a restart)
  and ``ACTIVE`` — but only once the robot moves slower than ``sync_rest_dq`` on every
  joint (a robot still braking after the previous process ended would anchor the stream
  behind it and the controller's acceleration check rejects it); a session whose
  controller goes silent while we wait for rest is dropped and a new one opened. Not
  synced within ``sync_timeout_s`` → one SYNC_TIMEOUT; it keeps retrying.
* ``ACTIVE``: the loop writes a setpoint every period. STATE with status ≠ OK
  (protective stop, fault) → STOPPED. A newly latched fault bit with status OK (the
  controller rejected a setpoint and keeps tracking its last accepted one) → REJECTED:
  no further setpoints (its limit checks run against that accepted setpoint, so a
  stream resumed from the measured state would be rejected as well); the controller's
  watchdog brings the robot to rest. No STATE for ``state_timeout_s`` (or the controller
  reports NOT_CONNECTED) → LOST, and ``CONNECTING`` in a *new* session: resuming the old
  one (its STATEs may come back after a stall) would continue a stream the controller
  checks against the setpoints sent before the gap.
* ``STOPPED``: no setpoints; when the controller reports OK with its faults cleared
  (reset by the operator, or by the driver with ``auto_reset`` once the robot is at
  rest) → SYNCED again.

Pacing (``pacing = "controller"``): the controller's STATE starts each loop cycle
(:meth:`EmuUdpDriver.wait`), and each setpoint echoes the stamp ``t`` of the STATE it
answers (like KUKA RSI's IPOC), so that the controller can tell answers in time from
late ones. With ``pacing = "loop"`` (default) setpoints carry the loop's deadline.

Addresses: ``host`` is any IPv4/IPv6 address or host name (resolved once, at
construction); the shipped cells and the tests use 127.0.0.1. On loopback the socket
binds 127.0.0.1, otherwise the wildcard address of the family.
"""

from __future__ import annotations

import math
import select
import socket
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from multiflex_core.clock import Clock, MonotonicClock
from multiflex_core.errors import ConfigError, ProtocolError
from multiflex_core.protocol import datagram as dg

from .base import DriverEvent, HardwareMode, Health, Pacing, register

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import ControllerSpec

__all__ = ["EmuUdpClient", "EmuUdpConfig", "EmuUdpDriver", "LinkCounters", "make_driver"]

LOOPBACK = "127.0.0.1"
_RECV_BYTES = 2048
_OK = dg.ControllerStatus.OK
_NOT_CONNECTED = dg.ControllerStatus.NOT_CONNECTED


@dataclass(slots=True)
class LinkCounters:
    """Client-side counters.

    Attributes:
        sent: setpoints handed to the socket.
        send_errors: sends that failed (buffer full, controller not listening).
        states: STATE datagrams received and decoded.
        stale_states: STATEs older than one already received (reordered), ignored.
        malformed: datagrams that failed to decode.
        unexpected: valid datagrams of the wrong type or session.
    """

    sent: int = 0
    send_errors: int = 0
    states: int = 0
    stale_states: int = 0
    malformed: int = 0
    unexpected: int = 0


def _resolve(host: str, port: int) -> tuple[int, Any]:
    """``(family, sockaddr)`` of ``host:port`` for UDP (start-up: may ask the resolver)."""
    try:
        infos = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ConfigError("controller.host", f"cannot resolve {host!r}: {exc}") from None
    infos.sort(key=lambda x: x[0] != socket.AF_INET)  # IPv4 first
    family, _, _, _, addr = infos[0]
    return family, addr


class EmuUdpClient:
    """UDP client of one robot controller.

    Args:
        port: the controller's UDP port.
        robot: robot name to ask for in the HELLO ("" = any).
        local_port: local port to bind (0 = any free port).
        host: the controller's address or host name (default loopback).
    """

    def __init__(
        self, port: int, robot: str = "", local_port: int = 0, host: str = LOOPBACK
    ) -> None:
        if not 0 < port <= 65535:
            raise ValueError(f"not a UDP port: {port}")
        self.port = port
        self.host = host
        self.robot = robot
        self.session = 0
        self.seq = 0
        self.welcome: dg.Welcome | None = None
        self.state: dg.State | None = None
        self.counters = LinkCounters()
        self._nonce = 0
        self._pending_nonce = -1
        self._buf = bytearray(_RECV_BYTES)
        family, addr = _resolve(host, port)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            loopback = addr[0] in (LOOPBACK, "::1")
            bind_host = addr[0] if loopback else ("::" if family == socket.AF_INET6 else "0.0.0.0")
            self._sock.bind((bind_host, local_port))
            self._sock.connect(addr)
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.local_port: int = self._sock.getsockname()[1]

    # ------------------------------------------------------------------ lifecycle

    def fileno(self) -> int:
        """The socket's descriptor (for ``select`` / an event loop's reader)."""
        return self._sock.fileno()

    def close(self) -> None:
        """Send BYE if a session is open, then close the socket (idempotent)."""
        if self._sock.fileno() < 0:
            return
        if self.session:
            self._send(dg.encode_bye(self.session))
            self.session = 0
        self._sock.close()

    def __enter__(self) -> EmuUdpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ sessions

    def forget_session(self) -> None:
        """Drop the current session locally (no BYE): its STATEs are ignored from now on and
        only a WELCOME answering the next :meth:`send_hello` opens a session again. For a
        controller that went silent: its old session may still be open over there, and a
        stream resumed in it would be checked against the setpoints sent before the gap."""
        self.session = 0
        self.state = None
        self.welcome = None

    def send_hello(self) -> int:
        """Send a HELLO (non-blocking); returns its nonce."""
        self._nonce = (self._nonce + 1) & dg.U32_MAX
        nonce = (self.local_port << 16 | self._nonce) & dg.U32_MAX
        self._pending_nonce = nonce
        self._send(dg.encode_hello(nonce, self.robot))
        return nonce

    def handshake(
        self, timeout_s: float = 1.0, retry_s: float = 0.05, clock: Clock | None = None
    ) -> dg.Welcome:
        """Open a session: HELLO (re-sent every ``retry_s``) until a matching WELCOME.

        Blocks at most ``timeout_s`` [s]; never call it from the RT loop.

        Raises:
            TimeoutError: no WELCOME within ``timeout_s``.
        """
        clk = clock if clock is not None else MonotonicClock()
        deadline = clk.now() + timeout_s
        self.session = 0
        self.welcome = None
        self.state = None
        nonce = self.send_hello()
        next_hello = clk.now() + retry_s
        while True:
            now = clk.now()
            if now >= deadline:
                raise TimeoutError(
                    f"no WELCOME from the controller on {self.host}:{self.port} within {timeout_s:.3f} s"
                )
            if now >= next_hello:
                self._send(dg.encode_hello(nonce, self.robot))
                next_hello = now + retry_s
            wait = max(0.0, min(deadline, next_hello) - now)
            readable, _, _ = select.select([self._sock], [], [], wait)
            if readable:
                self.poll()
                if self.welcome is not None and self.welcome.nonce == nonce:
                    self.seq = 0
                    return self.welcome

    def rtt(self, timeout_s: float = 0.1, clock: Clock | None = None) -> float | None:
        """Round-trip time [s] of the session's HELLO re-sent (the controller answers the
        same WELCOME at once, from its receive path); None on timeout. Blocking: a
        diagnostic, not for the RT loop. STATEs arriving meanwhile are kept as usual.
        """
        if not self.session:
            return None
        clk = clock if clock is not None else MonotonicClock()
        self.welcome = None
        t0 = clk.now()
        self._send(dg.encode_hello(self._pending_nonce, self.robot))
        deadline = t0 + timeout_s
        while True:
            wait = deadline - clk.now()
            if wait <= 0.0:
                return None
            readable, _, _ = select.select([self._sock], [], [], wait)
            if readable:
                self.poll()
                if self.welcome is not None:
                    return clk.now() - t0

    # ------------------------------------------------------------------ RT side (never blocks)

    def send_setpoint(self, q: NDArray[np.float64], t: float) -> bool:
        """Send the next setpoint ``q`` (nq,) [rad] stamped ``t`` [s] (seq += 1).

        Returns:
            False when the datagram could not be handed to the socket (counted).
        """
        self.seq += 1
        ok = self._send(dg.encode_setpoint(self.session, self.seq, t, q))
        if ok:
            self.counters.sent += 1
        return ok

    def send_reset(self) -> bool:
        """Ask the controller to clear a protective stop (it must be at rest)."""
        return self._send(dg.encode_reset(self.session))

    def poll(self, max_datagrams: int = 64) -> dg.State | None:
        """Read the pending datagrams (until EAGAIN, at most ``max_datagrams``); return the
        newest new STATE, or None.

        Also available afterwards as :attr:`state`. Never blocks, never raises.
        """
        newest: dg.State | None = None
        sock = self._sock
        buf = self._buf
        c = self.counters
        for _ in range(max_datagrams):
            try:
                n = sock.recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable reported on a connected socket, closed socket
                c.send_errors += 1
                if sock.fileno() < 0:
                    break
                continue
            try:
                msg = dg.decode(bytes(buf[:n]))
            except ProtocolError:
                c.malformed += 1
                continue
            if isinstance(msg, dg.State):
                if msg.session != self.session or self.session == 0:
                    c.unexpected += 1
                    continue
                c.states += 1
                last = self.state
                if last is not None and last.session == msg.session and msg.seq <= last.seq:
                    c.stale_states += 1
                    continue
                self.state = newest = msg
            elif isinstance(msg, dg.Welcome):
                if msg.nonce == self._pending_nonce:
                    if msg.session != self.session:
                        self.seq = 0  # a new session's setpoints are numbered from 1
                        self.state = None
                    self.welcome = msg
                    self.session = msg.session
                else:
                    c.unexpected += 1
            else:
                c.unexpected += 1
        return newest

    def _send(self, data: bytes) -> bool:
        try:
            self._sock.send(data)
            return True
        except OSError:  # BlockingIOError (buffer full), ConnectionRefusedError (nobody listening)
            self.counters.send_errors += 1
            return False


# --------------------------------------------------------------------------- the driver


@dataclass(frozen=True, slots=True)
class EmuUdpConfig:
    """Settings of the ``emu_udp`` driver's connection lifecycle (documented defaults).

    Attributes:
        hello_retry_s: HELLO retransmission while connecting [s].
        sync_timeout_s: not synced within this → one SYNC_TIMEOUT (retrying continues) [s].
        sync_rest_dq: a (re)connected controller is taken over only once its robot moves
            slower than this on every joint [rad/s]. The measured state is up to a period
            or two old when the first setpoint arrives; taking over a moving robot would
            anchor the stream behind it and the controller's acceleration check rejects
            it (seen in a soak after a 100 ms host stall). A new session without setpoints
            holds the last target, so the robot comes to rest by itself.
        state_timeout_s: no STATE for this long → controller lost [s]; must exceed the period.
        auto_reset: send RESET to a stopped controller once it is at rest (default: the
            operator resets it, e.g. the emulator's ``reset()`` / a pendant).
        auto_reset_interval_s: RESET retransmission while stopped [s].
        pacing: ``"loop"`` (the loop's clock) or ``"controller"`` (the controller's STATE
            starts each cycle; setpoints echo its stamp).
    """

    hello_retry_s: float = 0.1
    sync_timeout_s: float = 1.0
    sync_rest_dq: float = 1e-3
    state_timeout_s: float = 0.1
    auto_reset: bool = False
    auto_reset_interval_s: float = 0.2
    pacing: Pacing = Pacing.LOOP

    def __post_init__(self) -> None:
        for name in ("hello_retry_s", "sync_timeout_s", "state_timeout_s", "auto_reset_interval_s"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not (math.isfinite(v) and v > 0)
            ):
                raise ConfigError(f"EmuUdpConfig.{name}", f"must be a time > 0 [s], got {v!r}")
        if not (isinstance(self.sync_rest_dq, int | float) and self.sync_rest_dq > 0.0):
            raise ConfigError("EmuUdpConfig.sync_rest_dq", "must be > 0")
        if not isinstance(self.auto_reset, bool):
            raise ConfigError(
                "EmuUdpConfig.auto_reset", f"must be true or false, got {self.auto_reset!r}"
            )
        try:
            object.__setattr__(self, "pacing", Pacing(self.pacing))
        except ValueError:
            raise ConfigError(
                "EmuUdpConfig.pacing", f"must be 'loop' or 'controller', got {self.pacing!r}"
            ) from None


_CONFIG_FIELDS = frozenset(f.name for f in fields(EmuUdpConfig))


class EmuUdpDriver:
    """The hardware interface of one robot over an :class:`EmuUdpClient` (module docstring).

    Args:
        client: the UDP client (the driver owns it: :meth:`deactivate` closes it).
        period_s: the loop period [s].
        config: connection-lifecycle settings.
    """

    def __init__(
        self, client: EmuUdpClient, period_s: float, config: EmuUdpConfig | None = None
    ) -> None:
        cfg = config or EmuUdpConfig()
        if cfg.state_timeout_s <= period_s:
            raise ConfigError(
                "EmuUdpConfig.state_timeout_s",
                f"must exceed the period ({cfg.state_timeout_s} s <= {period_s} s)",
            )
        self.client = client
        self.cfg = cfg
        self.T = period_s
        self.robot = client.robot
        self.pacing = cfg.pacing
        self.events: list[tuple[DriverEvent, float, float]] = []
        self.mode = HardwareMode.CONNECTING
        self.sync_rest_waits = 0
        self._t_connect = 0.0
        self._next_hello = 0.0
        self._next_reset = 0.0
        self._last_state_t = 0.0
        self._last_faults = 0
        self._sync_reported = False
        self._rest_wait = False
        self._echo_t = 0.0
        self._rlist = [client]
        # hot path: a loop-paced write is the client's send itself (no extra call layer)
        self.write = (  # type: ignore[method-assign]
            client.send_setpoint if cfg.pacing == Pacing.LOOP else self._write_echo
        )

    # ------------------------------------------------------------------ lifecycle

    def activate(self, t: float) -> None:
        """Start connecting at time ``t`` (the first HELLO goes out on the first read)."""
        self.mode = HardwareMode.CONNECTING
        self._t_connect = t
        self._next_hello = t
        self._last_state_t = t
        self._sync_reported = False
        self._rest_wait = False

    def deactivate(self) -> None:
        """BYE (if a session is open) and close the socket (idempotent)."""
        try:
            self.client.close()
        except OSError:  # pragma: no cover
            pass

    def health(self) -> Health:
        st = self.client.state
        c = self.client.counters
        return Health(
            self.mode,
            st.status if st is not None else _NOT_CONNECTED,
            st.faults if st is not None else dg.Fault.NONE,
            f"udp://{self.client.host}:{self.client.port}",
            {f.name: getattr(c, f.name) for f in fields(c)},
        )

    # ------------------------------------------------------------------ hot path

    def write(self, q: NDArray[np.float64], t: float) -> bool:  # replaced per instance
        """Send the next setpoint ``q`` (nq,) [rad] stamped ``t`` (loop pacing) or with the
        stamp of the STATE it answers (controller pacing). Never blocks or raises."""
        return self.client.send_setpoint(q, t)

    def _write_echo(self, q: NDArray[np.float64], t: float) -> bool:
        return self.client.send_setpoint(q, self._echo_t)

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is ready to read, at most ``timeout_s`` [s]; True when one
        is ready. The loop's wait in controller pacing (a real sleep in the kernel)."""
        if timeout_s < 0.0:
            timeout_s = 0.0
        try:
            r, _, _ = select.select(self._rlist, (), (), timeout_s)
        except (OSError, ValueError):  # closed socket
            return False
        return bool(r)

    def read(self, t: float) -> dg.State | None:
        """Poll the socket, run the state machine; the newest new STATE (or None)."""
        client = self.client
        st = client.poll()
        mode = self.mode
        if st is not None:
            self._last_state_t = t
            self._echo_t = st.t
        if mode == HardwareMode.ACTIVE:
            if st is None:
                if t - self._last_state_t > self.cfg.state_timeout_s:
                    self._lose(t)
                return None
            status = st.status
            if status != _OK:
                if status == _NOT_CONNECTED:
                    self._lose(t)
                    return st
                self._stop(t, DriverEvent.STOPPED, int(status), int(st.faults))
            elif st.faults != self._last_faults:
                new = int(st.faults) & ~self._last_faults
                self._last_faults = int(st.faults)
                if new:  # a rejected setpoint: the controller keeps its last accepted one
                    self._stop(t, DriverEvent.REJECTED, int(status), new)
            return st
        if mode == HardwareMode.CONNECTING:
            self._connecting(t, st)
            return st
        self._stopped(t, st)
        return st

    # ------------------------------------------------------------------ the state machine (rare)

    def _connecting(self, t: float, st: dg.State | None) -> None:
        cfg = self.cfg
        client = self.client
        if st is None and self._rest_wait and t - self._last_state_t > cfg.state_timeout_s:
            # went silent while we waited for rest: a new session from scratch
            self._rest_wait = False
            client.forget_session()
            self._next_hello = t
        if client.session != 0 and (st is not None or self._rest_wait):
            cur = st if st is not None else client.state
            if cur is None:
                return
            if cur.status == _OK:
                lim = cfg.sync_rest_dq
                dq_max = max(abs(x) for x in cur.dq)
                if dq_max <= lim:
                    self._rest_wait = False
                    self._activate(cur)
                    return
                if not self._rest_wait:  # session open, robot still moving: wait
                    self._rest_wait = True
                    self.sync_rest_waits += 1
                    self.events.append((DriverEvent.WAIT_REST, dq_max, lim))
            elif cur.status != _NOT_CONNECTED:
                self._rest_wait = False
                self._stop(t, DriverEvent.STOPPED, int(cur.status), int(cur.faults))
                return
            self._check_sync_timeout(t)
            return
        if t >= self._next_hello:
            client.send_hello()
            self._next_hello = t + cfg.hello_retry_s
        self._check_sync_timeout(t)

    def _stopped(self, t: float, st: dg.State | None) -> None:
        cfg = self.cfg
        if st is None:
            if t - self._last_state_t > cfg.state_timeout_s:
                self._lose(t)
            return
        if st.status == _OK and not st.faults:  # reset: faults cleared
            self._activate(st)
            return
        if st.status == _NOT_CONNECTED:
            self._lose(t)
            return
        if cfg.auto_reset and t >= self._next_reset:
            if max(abs(x) for x in st.dq) <= 1e-9:
                self.client.send_reset()
                self._next_reset = t + cfg.auto_reset_interval_s
                self.events.append((DriverEvent.RESET_SENT, 0.0, 0.0))

    def _check_sync_timeout(self, t: float) -> None:
        """One SYNC_TIMEOUT when the controller has not synced within sync_timeout_s."""
        if not self._sync_reported and t - self._t_connect > self.cfg.sync_timeout_s:
            self._sync_reported = True
            self.events.append((DriverEvent.SYNC_TIMEOUT, self.cfg.sync_timeout_s, 0.0))

    def _activate(self, st: dg.State) -> None:
        self.mode = HardwareMode.ACTIVE
        self._last_faults = int(st.faults)
        self._sync_reported = True
        welcome = self.client.welcome
        if welcome is not None and abs(welcome.period_s - self.T) > 1e-9:
            self.events.append((DriverEvent.PERIOD_MISMATCH, welcome.period_s, self.T))
        self.events.append((DriverEvent.SYNCED, 0.0, 0.0))

    def _stop(self, t: float, kind: DriverEvent, a: int, b: int) -> None:
        self.mode = HardwareMode.STOPPED
        self._next_reset = t
        self.events.append((kind, float(a), float(b)))

    def _lose(self, t: float) -> None:
        self.mode = HardwareMode.CONNECTING
        self._sync_reported = True  # lost already reported; no SYNC_TIMEOUT on top
        self._rest_wait = False
        # reconnect in a new session: resuming the old one (its STATEs may come back after a
        # stall) would continue a stream the controller checks against the setpoints sent
        # before the gap — seen in a soak as a rejected setpoint (VELOCITY|ACCELERATION)
        self.client.forget_session()
        self._t_connect = t
        self._next_hello = t
        self.events.append((DriverEvent.LOST, self.cfg.state_timeout_s, 0.0))


# --------------------------------------------------------------------------- factory


@register("emu_udp")
def make_driver(
    spec: ControllerSpec, robot: str, period_s: float, **overrides: Any
) -> EmuUdpDriver:
    """The ``emu_udp`` driver for ``robot`` from its ``[robots.controller]`` table.

    Options of the table beyond driver/host/port/watchdog_periods/pacing are the fields
    of :class:`EmuUdpConfig`; ``overrides`` (command-line flags) win over them.

    Raises:
        ConfigError: an unknown option, a bad value, or no port.
    """
    where = f"robots[{robot}].controller"
    opts = dict(spec.options)
    unknown = set(opts) - _CONFIG_FIELDS
    if unknown:
        raise ConfigError(
            where,
            f"unknown option(s) {', '.join(sorted(unknown))} for driver 'emu_udp' "
            f"(known: {', '.join(sorted(_CONFIG_FIELDS - {'pacing'}))})",
        )
    opts["pacing"] = spec.pacing
    opts.update({k: v for k, v in overrides.items() if v is not None})
    cfg = EmuUdpConfig(**opts)
    if not spec.port:
        raise ConfigError(f"{where}.port", "the emu_udp driver needs the controller's UDP port")
    return EmuUdpDriver(EmuUdpClient(spec.port, robot, host=spec.host), period_s, cfg)
