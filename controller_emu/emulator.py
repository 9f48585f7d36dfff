"""The controller emulator: :class:`~controller_emu.controller.ControllerLogic` behind a
UDP socket on 127.0.0.1, driven by its own steady-period thread.

Loop (absolute deadlines ``t_k = t_0 + k·T`` on a :class:`~multiflex_core.clock.MonotonicClock`):

1. until ``t_k``: wait on the socket with ``select`` (µs timeout resolution), and
   hand every datagram to the logic with its arrival time (so receive-side
   inter-arrival jitter is measured at arrival, not at the tick);
2. at ``t_k``: drain the socket, record the wake-up lateness, run one controller
   period (watchdog, plant step, STATE to the peer), ``k += 1``.

A tick later than one whole period counts an overrun; the plant still advances
by the elapsed periods (up to 10) so its motion stays in physical time. With a
``monitor_port``, a copy of every STATE datagram also goes to ``127.0.0.1:monitor_port``
(the independent cell monitor; sent from the same socket, so the monitor knows the robot
by the sender's port). The thread optionally runs SCHED_FIFO (``rt_priority``, below the RT loop's); if the
OS refuses, a warning is logged and it runs at normal priority. An unexpected
exception in the loop becomes FAULT (robot brakes and holds), is counted and
logged at a limited rate; the loop keeps running.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import threading
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from multiflex_core.clock import Clock, MonotonicClock
from multiflex_core.histogram import FULL_FIELDS, Histogram
from multiflex_core.plant import PlantParams
from multiflex_core.protocol.datagram import ControllerCounters, ControllerStatus, Fault

from .controller import LOOPBACK, ControllerConfig, ControllerLogic, FaultInjection

__all__ = ["ControllerEmulator"]

log = logging.getLogger(__name__)

_RECV_BYTES = 2048
_MAX_CATCH_UP = 10
_MAX_DRAIN = 256


class ControllerEmulator:
    """One robot's controller emulator on ``127.0.0.1:port``.

    The socket is bound in the constructor (``port=0`` picks a free port; read it
    back from :attr:`port`); :meth:`start` runs the loop in a thread, :meth:`stop`
    ends it. Also usable as a context manager (start on enter, stop on exit).

    Args:
        cfg: controller settings.
        params: plant limits / servo dynamics.
        q_home: initial joint position [rad] (6,).
        port: UDP port to bind on 127.0.0.1 (0 = any free port).
        injection: receive-side fault injection (tests).
        clock: time source (default :class:`MonotonicClock`).
        rt_priority: SCHED_FIFO priority of the loop thread (None: normal scheduling).
        monitor_port: UDP port on 127.0.0.1 that gets a copy of every STATE datagram (the
            cell monitor; None: no copies).
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        params: PlantParams,
        q_home: ArrayLike,
        port: int = 0,
        injection: FaultInjection | None = None,
        clock: Clock | None = None,
        rt_priority: int | None = None,
        monitor_port: int | None = None,
    ) -> None:
        self.cfg = cfg
        self.logic = ControllerLogic(cfg, params, q_home, injection)
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.rt_priority = rt_priority
        self.wake_late = Histogram()
        """Lateness of each tick behind its deadline [s]."""
        self.overruns = 0
        self.send_errors = 0
        self.loop_errors = 0
        self.monitor_addr = (LOOPBACK, monitor_port) if monitor_port else None
        self.monitor_send_errors = 0
        self.rt_enabled = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._buf = bytearray(_RECV_BYTES)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((LOOPBACK, port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.port: int = self._sock.getsockname()[1]

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> ControllerEmulator:
        """Start the loop thread (once)."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._thread = threading.Thread(
            target=self._run, name=f"ctl-emu-{self.cfg.robot or self.port}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop thread and close the socket (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout_s)
        try:
            self._sock.close()
        except OSError:  # pragma: no cover
            pass

    @property
    def running(self) -> bool:
        """True while the loop thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> ControllerEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ observation (thread-safe)

    @property
    def status(self) -> ControllerStatus:
        return self.logic.status

    @property
    def faults(self) -> Fault:
        return self.logic.faults

    @property
    def counters(self) -> ControllerCounters:
        with self._lock:
            return self.logic.counters.frozen()

    def joint_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Copies of the plant's ``(q, dq)``."""
        with self._lock:
            return self.logic.plant.q.copy(), self.logic.plant.dq.copy()

    def reset(self) -> bool:
        """Local reset (like the pendant's reset button); see :meth:`ControllerLogic.reset`."""
        with self._lock:
            return self.logic.reset()

    def stats(self) -> dict[str, Any]:
        """Counters, status, jitter summaries [µs], overruns (a JSON-able dict)."""
        with self._lock:
            s = self.logic.snapshot()
            s["wake_late_us"] = self.wake_late.summary_us(FULL_FIELDS)
        s.update(
            robot=self.cfg.robot,
            port=self.port,
            period_ms=self.cfg.period_s * 1e3,
            overruns=self.overruns,
            send_errors=self.send_errors,
            loop_errors=self.loop_errors,
            monitor_port=self.monitor_addr[1] if self.monitor_addr else None,
            monitor_send_errors=self.monitor_send_errors,
            rt=self.rt_enabled,
        )
        return s

    # ------------------------------------------------------------------ loop

    def _set_rt(self) -> None:
        if self.rt_priority is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            self.rt_enabled = True
            log.info("controller %s: SCHED_FIFO priority %d", self.cfg.robot, self.rt_priority)
        except (AttributeError, PermissionError, OSError) as exc:
            log.warning(
                "controller %s: SCHED_FIFO priority %s not permitted (%s); running at normal priority",
                self.cfg.robot,
                self.rt_priority,
                exc,
            )

    def _send(
        self, out: list[tuple[bytes, tuple[str, int]]] | tuple[bytes, tuple[str, int]] | None
    ) -> None:
        if out is None:
            return
        items = [out] if isinstance(out, tuple) else out
        for data, addr in items:
            try:
                self._sock.sendto(data, addr)
            except OSError:
                self.send_errors += 1

    def _copy_to_monitor(self, out: tuple[bytes, tuple[str, int]] | None) -> None:
        if out is None or self.monitor_addr is None:
            return
        try:
            self._sock.sendto(out[0], self.monitor_addr)
        except OSError:  # the monitor is not the robot's peer: never a send error of the link
            self.monitor_send_errors += 1

    def _drain(self) -> None:
        sock = self._sock
        buf = self._buf
        clock = self.clock
        logic = self.logic
        for _ in range(_MAX_DRAIN):  # bounded: a flood cannot starve the tick
            try:
                n, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP errors reported on the socket
                self.send_errors += 1
                continue
            t = clock.now()
            with self._lock:
                out = logic.on_datagram(bytes(buf[:n]), addr, t)
            if out:
                self._send(out)

    def _on_loop_error(self, exc: BaseException) -> None:
        self.loop_errors += 1
        with self._lock:
            self.logic.fault()
        if self.loop_errors <= 3 or self.loop_errors % 1000 == 0:
            log.error("controller %s: loop error #%d: %r", self.cfg.robot, self.loop_errors, exc)

    def _run(self) -> None:
        self._set_rt()
        clock = self.clock
        logic = self.logic
        T = self.cfg.period_s
        spin = float(getattr(clock, "spin_s", 0.0))
        sock = self._sock
        next_t = clock.now() + T
        while not self._stop.is_set():
            try:
                # 1. receive until the deadline
                while True:
                    now = clock.now()
                    wait = next_t - now - spin
                    due = logic.next_delayed_due()
                    if due is not None and due - now < wait:
                        wait = due - now
                    if wait <= 0.0:
                        break
                    readable, _, _ = select.select([sock], [], [], wait)
                    if readable:
                        self._drain()
                    if due is not None:
                        with self._lock:
                            out = logic.release_delayed(clock.now())
                        self._send(out)
                # 2. the tick
                clock.sleep_until(next_t)
                self._drain()
                now = clock.now()
                with self._lock:
                    self._send(logic.release_delayed(now))
                    late = now - next_t
                    self.wake_late.add(late)
                    if late >= T:
                        missed = int(late // T)
                        self.overruns += missed
                        for _ in range(min(missed, _MAX_CATCH_UP)):
                            logic.tick(now, send=False)
                        next_t += missed * T
                    out1 = logic.tick(now)
                self._send(out1)
                self._copy_to_monitor(out1)
                next_t += T
            except Exception as exc:  # the boundary: never let the loop die
                self._on_loop_error(exc)
                next_t = clock.now() + T
        log.debug("controller %s: loop stopped", self.cfg.robot)
