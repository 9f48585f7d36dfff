"""Client side of the controller datagram link, for the RT local-planner service.

:class:`ControllerLink` owns one non-blocking UDP socket on 127.0.0.1 connected to
one controller (so the kernel drops datagrams from anyone else). The RT loop
calls only :meth:`~ControllerLink.send_setpoint` and :meth:`~ControllerLink.poll`,
which never block and never raise: a send that fails is counted, ``poll`` reads
until ``EAGAIN`` and keeps the newest STATE. :meth:`~ControllerLink.handshake`
blocks (bounded by a timeout) and belongs to start-up, outside the loop.

Example::

    with ControllerLink(port=47101, robot="r1") as link:
        welcome = link.handshake(timeout_s=1.0)
        q = np.array(welcome.q)
        ...                                      # every period:
        state = link.poll()                      # None if no new STATE arrived
        link.send_setpoint(q_next, t)
"""

from __future__ import annotations

import select
import socket
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from multiflex_core.clock import Clock, MonotonicClock
from multiflex_core.errors import ProtocolError
from multiflex_core.protocol import datagram as dg

__all__ = ["ControllerLink", "LinkCounters"]

_LOOPBACK = "127.0.0.1"
_RECV_BYTES = 2048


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


class ControllerLink:
    """UDP client of one robot controller on 127.0.0.1.

    Args:
        port: the controller's UDP port.
        robot: robot name to ask for in the HELLO ("" = any).
        local_port: local port to bind (0 = any free port).
    """

    def __init__(self, port: int, robot: str = "", local_port: int = 0) -> None:
        if not 0 < port <= 65535:
            raise ValueError(f"not a UDP port: {port}")
        self.port = port
        self.robot = robot
        self.session = 0
        self.seq = 0
        self.welcome: dg.Welcome | None = None
        self.state: dg.State | None = None
        self.counters = LinkCounters()
        self._nonce = 0
        self._pending_nonce = -1
        self._buf = bytearray(_RECV_BYTES)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((_LOOPBACK, local_port))
            self._sock.connect((_LOOPBACK, port))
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

    def __enter__(self) -> ControllerLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ handshake (blocking, start-up)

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

        Blocks at most ``timeout_s`` [s]; call it before the RT loop starts.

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
                    f"no WELCOME from the controller on {_LOOPBACK}:{self.port} within {timeout_s:.3f} s"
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
        """Send the next setpoint ``q`` (6,) [rad] stamped ``t`` [s] (seq += 1).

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
