"""The asyncio + Zenoh shell of the RT local planner (:class:`LocalPlannerService`).

Threads:

* the RT loop thread (:class:`~.rt_loop.RTLoop`) — started *after* the Zenoh session is
  open, so Zenoh's own threads keep normal priority when the loop raises itself to
  SCHED_FIFO;
* Zenoh's threads run no Python at all: plans and the planner's liveliness queue up in
  Zenoh channels (``FifoChannel``). Measured: with Python callbacks on Zenoh's threads,
  a callback preempted on the shared CPU while holding the GIL stalled the SCHED_FIFO
  loop for up to 16 ms (a watchdog trip); the GIL has no priority inheritance;
* the asyncio thread (this module), woken by the loop through a pipe right after a
  cycle that produced output (so its GIL bursts fall into the loop's sleep — measured at
  4 ms: wake p99 221 µs with a 5 ms polling task, 4–13 µs phase-locked), and at least
  every ``drain_interval_s``: polls the plan channels,
  decodes + validates each plan (:class:`~.rt_loop.PlanInbox`) and hands it to the
  robot's latest-value slot, or publishes a PLAN_REJECTED event; drains the loop's
  outbound ring and publishes ``robots/<r>/state`` and ``robots/<r>/event``; publishes
  ``telemetry/<name>`` every ``telemetry_interval_s``; holds the liveliness token
  ``alive/<name>``; watches the planner's token; owns the shutdown. Optionally it runs
  SCHED_FIFO below the loop (``io_rt_priority``) so that it cannot be preempted by
  ordinary processes while it holds the GIL. Its work is cut into units (one plan, one
  ring item, one piece of telemetry — a window's stages are summarised one per unit),
  started only until ``io_guard_s`` before the loop's next wake-up
  (:attr:`~.rt_loop.RTLoop.io_until`); what is left waits for the next wake-up, which it
  asks for. Measured at 1 ms (soak, emulators kept off the loop's CPU): a telemetry
  message summarised in one step held the GIL ~1 ms once a second — loop wake-ups 1.1–1.8 ms
  late, ~60 overruns a minute; cut into units: wake p99.9 16 µs, 1 overrun in 63,000.

Key expressions and payloads come from :mod:`multiflex_core.protocol` only.

Telemetry (:class:`~multiflex_core.protocol.messages.Telemetry`): ``stats`` hold the
window since the previous message — ``<stage>_us_{p50,p99,p999,max}`` for
``wake_late`` (actual wake-up minus deadline), ``read``, ``plans``, ``update``, ``send``
and ``compute`` (the whole cycle's work), plus ``period_ms``; ``counters`` are totals
since start (cycles, overruns, missed_deadlines, qp_failures, qp_fallbacks, faults, ...),
so a lost message loses no count.

Lifecycle (CONVENTIONS.md): ``run()`` opens the bridge with ``async with``, runs its
tasks in an ``asyncio.TaskGroup`` and awaits the stop event; SIGINT / SIGTERM set it
(a second SIGINT exits at once); shutdown is bounded: the loop decelerates the robots
and ends, the controllers get BYE, the remaining events are published, the session
closes.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from multiflex_core.protocol import keys
from multiflex_core.protocol.messages import EventKind, RobotEvent, RobotStateMsg, Telemetry
from services.common.bridge import Bridge

from .rt_loop import (
    OUT_EVENT,
    OUT_LOG,
    OUT_STATE,
    STAGES,
    LatencyHistogram,
    PlanRejected,
    RTLoop,
    describe,
)

__all__ = ["LocalPlannerService", "ServiceConfig", "flatten_stats"]

log = logging.getLogger(__name__)

_PLAN_QUEUE = 64
"""Capacity of each robot's plan channel (Zenoh-side queue, polled by the asyncio thread)."""
_LOUD_EVENTS = frozenset(
    {EventKind.FAULT, EventKind.CONTROLLER_LOST, EventKind.RECOVERED, EventKind.PLAN_REJECTED}
)


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    """Settings of the service shell.

    Attributes:
        cell: the cell name (first chunk of every key after ``multiflex/``).
        name: this process's name (liveliness ``alive/<name>``, ``telemetry/<name>``).
        planner_name: the planner's liveliness name (watched; when a planner instance
            reappears its plan sequence numbers start again).
        telemetry_interval_s: telemetry period [s].
        drain_interval_s: the I/O step (plans in, ring out, telemetry) runs at least this
            often [s]; normally it runs when the loop wakes it (see :meth:`RTLoop.notify_fileno`).
        log_interval_s: a loop-statistics line in the log this often [s] (0: never).
        stop_timeout_s: bound of the whole shutdown [s].
        duration_s: stop by itself after this long [s] (0: run until signalled).
        gc_interval_s: while the loop runs with the garbage collector disabled, run a
            young-generation ``gc.collect(0)`` on the asyncio thread this often [s]
            (0: never; cyclic garbage then waits until the loop ends).
        io_rt_priority: SCHED_FIFO priority of the asyncio thread, set after the Zenoh
            session is open (None: normal scheduling). The loop needs the GIL after every
            sleep and syscall; if the thread holding it is preempted on the shared CPU the
            loop waits for it (a priority inversion no switch interval can bound). Keep it
            below the loop's priority.
        io_guard_s: a woken I/O step starts a unit of work (one plan, one ring item, one
            piece of telemetry) only until this long before the loop's next wake-up
            (:attr:`RTLoop.io_until`); the rest waits for the next wake-up, which it asks
            for (:meth:`RTLoop.request_kick`). So the step holds the GIL only while the
            loop sleeps; the guard covers the longest unit (~0.1 ms here) [s].
        io_max_defer_s: work deferred this long runs anyway, one unit per wake-up (the
            loop's compute leaves no room before its next wake-up) [s].
    """

    cell: str
    name: str = "local_planner"
    planner_name: str = "planner"
    telemetry_interval_s: float = 1.0
    drain_interval_s: float = 0.05
    log_interval_s: float = 10.0
    stop_timeout_s: float = 5.0
    duration_s: float = 0.0
    gc_interval_s: float = 0.0
    io_rt_priority: int | None = None
    io_guard_s: float = 100e-6
    io_max_defer_s: float = 0.02


_QUANTILES = ("p50", "p99", "p999", "max")


def flatten_stats(window: dict[str, dict[str, float]]) -> dict[str, float]:
    """``{"wake_late": {"p50": ..}}`` → ``{"wake_late_us_p50": ..}`` (finite values only)."""
    out: dict[str, float] = {}
    for stage, summ in window.items():
        for q in _QUANTILES:
            v = summ.get(q)
            if v is not None and math.isfinite(v):
                out[f"{stage}_us_{q}"] = round(float(v), 3)
    return out


class LocalPlannerService:
    """The RT local-planner service (one per cell).

    Args:
        loop: the RT loop (not started; the service starts and stops it).
        config: service settings.
        open_bridge: returns the async context manager of the Zenoh bridge, e.g.
            ``lambda: Bridge.open(path, overrides)``.
        install_signals: set SIGINT / SIGTERM handlers (main thread only).
    """

    def __init__(
        self,
        loop: RTLoop,
        config: ServiceConfig,
        open_bridge: Callable[[], AbstractAsyncContextManager[Bridge]],
        *,
        install_signals: bool = True,
    ) -> None:
        self.rt = loop
        self.cfg = config
        self._open_bridge = open_bridge
        self._install_signals = install_signals
        self.names = loop.names
        self._plan_subs: list[Any] = []
        self._planner_sub: Any = None
        self._stop: asyncio.Event | None = None
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._signals = 0
        self._state_pubs: list[Any] = []
        self._event_pubs: list[Any] = []
        self._telemetry_pub: Any = None
        self.bridge: Bridge | None = None
        self.published = {"state": 0, "event": 0, "telemetry": 0}
        self.publish_errors = 0
        self.gc_collect_us_max = 0.0
        self.last_telemetry: Telemetry | None = None
        self.final_stats: dict[str, Any] = {}
        self.exit_code = 0
        self._planner_gone = False
        self._gc_at_exit = -1
        self._io_hist = LatencyHistogram()
        self._io_total = LatencyHistogram()
        self._tel_token: int | None = None
        self._tel_job: Iterator[None] | None = None
        self._last_step = 0.0
        self._last_progress = 0.0
        self.io_deferred = 0
        """I/O steps that left work for the next wake-up (the loop's next wake was near)."""
        self._next_tel = 0.0
        self._next_log = 0.0

    # ------------------------------------------------------------------ control

    def request_stop(self) -> None:
        """Ask ``run()`` to shut down (any thread, once ``run`` has started)."""
        stop, aloop = self._stop, self._aloop
        if stop is None or aloop is None:
            return
        try:
            aloop.call_soon_threadsafe(stop.set)
        except RuntimeError:  # loop already closed
            pass

    def _on_signal(self, signum: int) -> None:
        self._signals += 1
        if self._signals == 1:
            log.info("%s received: stopping", signal.Signals(signum).name)
            if self._stop is not None:
                self._stop.set()
        elif signum == signal.SIGINT:
            log.warning("second SIGINT: exiting now")
            self.rt.stop(timeout_s=0.2)
            os._exit(130)

    # ------------------------------------------------------------------ run

    async def run(self) -> int:
        """Serve until stopped; returns the exit status (0 clean, 1 loop failure)."""
        self._stop = asyncio.Event()
        self._aloop = aloop = asyncio.get_running_loop()
        if self._install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                aloop.add_signal_handler(sig, self._on_signal, sig)
        try:
            async with self._open_bridge() as bridge:
                self.bridge = bridge
                self._declare(bridge)
                # Zenoh is open (its threads exist at normal priority): now the RT thread
                await aloop.run_in_executor(None, self.rt.start)
                self._raise_io_thread()
                now = float(self.rt.clock.now())
                self._next_tel = now + self.cfg.telemetry_interval_s
                self._next_log = now + self.cfg.log_interval_s
                rep = self.rt.rt
                log.info(
                    "RT loop running: period %.3f ms, spin %.0f µs, SCHED_FIFO %s, CPU %s, "
                    "gc frozen %s, switch interval %.0f µs, mlock %s, robots %s",
                    self.rt.T * 1e3, self.rt.spin_s * 1e6,
                    rep.fifo_priority if rep.fifo_priority is not None else "off",
                    rep.cpu if rep.cpu is not None else "any", rep.gc_frozen,
                    rep.switch_interval_s * 1e6, rep.memory_locked, ",".join(self.names),
                )  # fmt: skip
                bridge.declare_token(keys.alive(self.cfg.cell, self.cfg.name))
                fd = self.rt.notify_fileno()
                aloop.add_reader(fd, self._on_kick, fd)
                try:
                    async with asyncio.TaskGroup() as tg:
                        tasks = [
                            tg.create_task(self._fallback_forever(), name="fallback"),
                        ]
                        if self.cfg.duration_s > 0:
                            tasks.append(tg.create_task(self._stop_after(), name="duration"))
                        if self.cfg.gc_interval_s > 0:
                            tasks.append(tg.create_task(self._gc_forever(), name="gc"))
                        await self._stop.wait()
                        for t in tasks:
                            t.cancel()
                finally:
                    aloop.remove_reader(fd)
                    await self._shutdown(aloop)
        finally:
            if self._install_signals and threading.current_thread() is threading.main_thread():
                for sig in (signal.SIGINT, signal.SIGTERM):
                    aloop.remove_signal_handler(sig)
            if self.rt.alive:  # the bridge failed to open or close: still stop the loop
                self.rt.stop()
            if not self.rt.alive:
                self.rt.close()
        return self.exit_code

    def _raise_io_thread(self) -> None:
        prio = self.cfg.io_rt_priority
        if prio is None:
            return
        try:
            os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(prio))
            log.info("asyncio thread: SCHED_FIFO priority %d", prio)
        except (OSError, AttributeError) as exc:
            log.warning("asyncio thread: SCHED_FIFO priority %d not permitted (%s)", prio, exc)

    def _declare(self, bridge: Bridge) -> None:
        """Publishers, and subscribers whose samples queue up in Zenoh (Rust) channels.

        No Python callback runs on a Zenoh thread: a Zenoh thread (normal priority, on
        the shared CPU) preempted while holding the GIL would stall the SCHED_FIFO loop.
        The asyncio thread polls the channels (``try_recv``) every ``drain_interval_s``.
        """
        cell = self.cfg.cell
        session = bridge.session
        for name in self.names:
            self._state_pubs.append(bridge.publisher(keys.robot_state(cell, name)))
            self._event_pubs.append(
                bridge.publisher(keys.robot_event(cell, name), must_arrive=True)
            )
            self._plan_subs.append(
                session.declare_subscriber(
                    keys.robot_plan(cell, name), zenoh.handlers.FifoChannel(_PLAN_QUEUE)
                )
            )
        self._planner_sub = session.liveliness().declare_subscriber(
            keys.alive(cell, self.cfg.planner_name), zenoh.handlers.FifoChannel(64), history=True
        )
        self._telemetry_pub = bridge.publisher(keys.telemetry(cell, self.cfg.name), express=False)

    def _poll_inputs(self, until: float = math.inf) -> bool:
        """Plans from the Zenoh channels → validated → the robots' slots (latest wins).

        Returns False when it stopped at ``until`` (clock time) with plans maybe pending.
        """
        inbox = self.rt.inbox
        clock = self.rt.clock
        for i, sub in enumerate(self._plan_subs):
            for _ in range(_PLAN_QUEUE):
                if clock.now() >= until:
                    return False
                sample = sub.try_recv()
                if sample is None:
                    break
                try:
                    msg = inbox.check(i, sample.payload.to_bytes())
                except PlanRejected as rej:
                    ev = rej.event
                    self._put(self._event_pubs[i], ev.encode(), "event")
                    log.info("robot %s: plan seq %d rejected: %s", ev.robot, ev.plan_seq, ev.detail)
                    continue
                inbox.slots[i].put(msg)
        sub = self._planner_sub
        if sub is not None:
            for _ in range(64):
                sample = sub.try_recv()
                if sample is None:
                    break
                self._on_planner_liveliness(sample.kind == zenoh.SampleKind.PUT)
        return True

    def _on_planner_liveliness(self, alive: bool) -> None:
        """Log the planner's presence; a reappearing planner restarts plan numbering."""
        if alive:
            if self._planner_gone:
                self.rt.inbox.reset_sequences()
                log.info("planner is back: accepting its plan numbering from 1 again")
            else:
                log.info("planner is alive")
            self._planner_gone = False
        else:
            self._planner_gone = True
            log.warning("planner went silent: robots finish their current motion, then hold")

    def _undeclare_inputs(self) -> None:
        for sub in [*self._plan_subs, self._planner_sub]:
            if sub is not None:
                try:
                    sub.undeclare()
                except Exception:  # session already closed
                    pass
        self._plan_subs.clear()
        self._planner_sub = None

    async def _shutdown(self, aloop: asyncio.AbstractEventLoop) -> None:
        try:
            async with asyncio.timeout(self.cfg.stop_timeout_s):
                ok = await aloop.run_in_executor(None, self.rt.stop)
                if not ok:
                    log.error("RT loop thread did not end in time")
                    self.exit_code = 1
                self.rt.close_links()
                self._undeclare_inputs()
                self._drain_once(1_000_000)
                self._finish_telemetry_job()
                await self._publish_telemetry()
        except TimeoutError:
            log.error("shutdown exceeded %.1f s", self.cfg.stop_timeout_s)
            self.exit_code = 1
        import gc

        # the collector was off while the loop ran: how much cyclic garbage piled up
        self._gc_at_exit = gc.collect() if not self.rt.alive else -1
        self.final_stats = self.summary()
        log.info("final %s", json.dumps(self.final_stats, default=float))

    async def _stop_after(self) -> None:
        await asyncio.sleep(self.cfg.duration_s)
        log.info("duration %.1f s reached: stopping", self.cfg.duration_s)
        assert self._stop is not None
        self._stop.set()

    # ------------------------------------------------------------------ outbound

    def _on_kick(self, fd: int) -> None:
        """The loop finished a cycle with output and is about to sleep: do the I/O now,
        within the loop's sleep (see ``io_guard_s``)."""
        try:
            os.read(fd, 4096)
        except OSError:
            pass
        self._step(self.rt.io_until - self.cfg.io_guard_s)

    def _step(self, until: float = math.inf) -> None:
        """One round of non-RT work: plans in, ring out, telemetry when due (never raises).

        Units of work start only before ``until`` (clock time); what is left waits for the
        next wake-up of the loop, which is asked for. Its duration is recorded (``io_step``
        in telemetry): it is how long this thread may hold the GIL while the loop could
        want it.
        """
        clock = self.rt.clock
        t = clock.now()
        self._last_step = t
        if t >= until and t - self._last_progress >= self.cfg.io_max_defer_s:
            until = t + self.cfg.io_guard_s  # deferred too long: a little work now anyway
        try:
            done = (
                self._poll_inputs(until)
                and self._drain_once(4096, until) >= 0
                and self._telemetry_step(until)
            )
        except Exception as exc:  # pragma: no cover - keep serving
            self.publish_errors += 1
            log.warning("I/O step failed: %r", exc)
            done = True
        end = clock.now()
        if done:
            self._last_progress = end
        else:
            self.io_deferred += 1
            self.rt.request_kick()
        self._io_hist.add(end - t)

    async def _fallback_forever(self) -> None:
        """Run the I/O step at least every ``drain_interval_s`` (if the loop is quiet) and
        watch the loop thread."""
        dt = self.cfg.drain_interval_s
        while True:
            await asyncio.sleep(dt)
            if not self.rt.alive:
                log.error("RT loop thread is not running: stopping (%s)", self.rt.last_error)
                self.exit_code = 1
                assert self._stop is not None
                self._stop.set()
                return
            if self.rt.clock.now() - self._last_step >= dt:  # the loop has not woken us
                self._step()

    def _telemetry_step(self, until: float = math.inf) -> bool:
        """Telemetry without waiting: ask for a window swap when due; once the loop swapped
        (it wakes us right after), summarise and publish it in pieces (one stage per unit,
        units only before ``until``). Returns False when pieces are left."""
        clock = self.rt.clock
        if self._tel_job is None:
            now = float(clock.now())
            if self._tel_token is None:
                if now >= self._next_tel:
                    self._next_tel = max(self._next_tel + self.cfg.telemetry_interval_s, now)
                    self._tel_token = self.rt.request_window()
                return True
            if not self.rt.window_ready(self._tel_token):
                return True
            self._tel_token = None
            self._tel_job = self._telemetry_job(now)
        job = self._tel_job
        while clock.now() < until:
            try:
                next(job)
            except StopIteration:
                self._tel_job = None
                return True
        return False

    def _telemetry_job(self, now: float) -> Iterator[None]:
        """The pieces of one telemetry message (each a short GIL hold)."""
        rt = self.rt
        rt.begin_take()
        window: dict[str, dict[str, float]] = {}
        for stage in STAGES:
            window[stage] = rt.take_stage(stage)
            yield
        window["io_step"] = self._io_hist.drain_into(self._io_total)
        tel = self._build_telemetry(window)
        if tel is None:
            return
        yield
        self._put(self._telemetry_pub, tel.encode(), "telemetry")
        if self.cfg.log_interval_s > 0 and now >= self._next_log:
            yield
            self._next_log = now + self.cfg.log_interval_s
            self._log_line(tel)

    def _finish_telemetry_job(self) -> None:
        """Run a telemetry message still in pieces to its end (shutdown)."""
        job, self._tel_job = self._tel_job, None
        if job is not None:
            for _ in job:
                pass

    def _drain_once(self, max_items: int, until: float = math.inf) -> int:
        """Publish up to ``max_items`` ring items, starting each only before ``until``
        (clock time). Returns the number published, −1 if it stopped at ``until`` with
        items left."""
        names = self.names
        n = 0
        ring = self.rt.ring
        clock = self.rt.clock
        while n < max_items:
            if ring and clock.now() >= until:
                return -1
            try:
                item = ring.popleft()
            except IndexError:
                break
            n += 1
            try:
                kind = item[0]
                i = item[1]
                if kind == OUT_STATE:
                    _, _, t, q, dq, seq, progress, status, waiting = item
                    msg = RobotStateMsg(
                        names[i], t, np.array(q), np.array(dq), seq, progress, status, waiting
                    )
                    self._put(self._state_pubs[i], msg.encode(), "state")
                elif kind == OUT_EVENT:
                    _, _, ek, seq, t, code, a, b = item
                    detail = describe(code, a, b)
                    ev = RobotEvent(names[i], ek, seq, t, detail)
                    self._put(self._event_pubs[i], ev.encode(), "event")
                    if ek in _LOUD_EVENTS:
                        log.info("robot %s: %s (plan %d): %s", names[i], ek.value, seq, detail)
                    else:
                        log.debug("robot %s: %s (plan %d)", names[i], ek.value, seq)
                elif kind == OUT_LOG:
                    _, _, code, a, b = item
                    log.info("robot %s: %s", names[i], describe(code, a, b))
            except Exception as exc:  # a bad item must not stop the publishing
                self.publish_errors += 1
                log.warning("cannot publish %r: %r", item[:3], exc)
        return n

    def _put(self, pub: Any, payload: bytes, what: str) -> None:
        try:
            pub.put(payload)
            self.published[what] += 1
        except Exception as exc:
            self.publish_errors += 1
            if self.publish_errors <= 3:
                log.warning("publish %s failed: %r", what, exc)

    # ------------------------------------------------------------------ telemetry

    def _log_line(self, tel: Telemetry) -> None:
        s, c = tel.stats, tel.counters
        log.info(
            "loop: wake late p50 %.0f p99 %.0f p99.9 %.0f max %.0f µs; compute p50 %.0f "
            "p99 %.0f max %.0f µs; cycles %d overruns %d (missed %d) qp fallbacks %d faults %d",
            s.get("wake_late_us_p50", math.nan), s.get("wake_late_us_p99", math.nan),
            s.get("wake_late_us_p999", math.nan), s.get("wake_late_us_max", math.nan),
            s.get("compute_us_p50", math.nan), s.get("compute_us_p99", math.nan),
            s.get("compute_us_max", math.nan), c["cycles"], c["overruns"],
            c["missed_deadlines"], c["qp_fallbacks"], c["faults"],
        )  # fmt: skip

    def _build_telemetry(self, window: dict[str, dict[str, float]]) -> Telemetry | None:
        stats = flatten_stats(window)
        stats["period_ms"] = self.rt.T * 1e3
        try:
            tel = Telemetry(self.cfg.name, float(self.rt.clock.now()), stats, self.counters())
        except Exception as exc:  # pragma: no cover - values come from us
            log.warning("telemetry not built: %r", exc)
            return None
        self.last_telemetry = tel
        return tel

    async def _publish_telemetry(self) -> None:
        """Final telemetry at shutdown (the loop has ended: the live window is taken)."""
        rt = self.rt
        token = rt.request_window()
        for _ in range(200):  # bounded (~1 s)
            if rt.window_ready(token):
                break
            await asyncio.sleep(min(rt.T, 0.005))
        tel = self._build_telemetry(rt.take_window())
        if tel is not None and self._telemetry_pub is not None:
            self._put(self._telemetry_pub, tel.encode(), "telemetry")

    def counters(self) -> dict[str, int]:
        """The loop's counters plus the shell's (totals since start)."""
        c = self.rt.counters()
        c.update(
            published_state=self.published["state"],
            published_event=self.published["event"],
            publish_errors=self.publish_errors,
            plans_undecodable=self.rt.inbox.counters.undecodable,
            io_deferred=self.io_deferred,
        )
        return c

    def summary(self) -> dict[str, Any]:
        """Run totals: timing summaries [µs] since start, counters, RT setup."""
        return {
            "service": self.cfg.name,
            "period_ms": self.rt.T * 1e3,
            "spin_us": self.rt.spin_s * 1e6,
            "robots": list(self.names),
            "modes": [m.name.lower() for m in self.rt.mode],
            "rt": self.rt.rt.as_dict(),
            "timing_us": {**self.rt.totals(), "io_step": self._io_total.summary_us()},
            "histograms_us": self.rt.totals_bins(),
            "counters": self.counters(),
            "gc_collect_us_max": self.gc_collect_us_max,
            "gc_collected_at_exit": self._gc_at_exit,
        }

    # ------------------------------------------------------------------ supervision, gc

    async def _gc_forever(self) -> None:
        import gc

        clock = self.rt.clock
        while True:
            await asyncio.sleep(self.cfg.gc_interval_s)
            t = clock.now()
            gc.collect(0)
            self.gc_collect_us_max = max(self.gc_collect_us_max, (clock.now() - t) * 1e6)
