"""``python -m services.soak.emu``: the controller emulator with a recording tap.

The same emulator as ``python -m controller_emu`` (same flags, same
:class:`~controller_emu.emulator.ControllerEmulator` loop and
:class:`~controller_emu.controller.ControllerLogic` behaviour); :class:`TapLogic` only
*observes* the logic's decisions and records, with fixed memory:

* the setpoint inter-arrival time and its jitter ``|Δt − T|`` in
  :class:`~multiflex_core.histogram.Histogram` s of 0.78 % resolution (the emulator's own
  has 6.25 %, too coarse for jitter at 4 ms);
* a bounded timeline of what a test must see: sessions opened and closed, status
  transitions (with the time since the last accepted setpoint and the missed periods at
  a watchdog trip), the robot coming to rest after a stop, resets, and the first
  setpoint accepted after every session start / reset with its *jump* — the distance of
  the setpoint from the measured position, also as a ratio of what the velocity limit
  allows in one period (``|q_sp − q| / (dq_max·T)``: a resync from the measured state
  gives ≤ 1, a stale target ≫ 1);
* the largest such ratio over all accepted setpoints (``max_lag_ratio``: ≤ 1 while every
  period gets its setpoint; larger after periods without one, when the robot held and
  the stream went on), whether the robot ever sped up while braking in a protective
  stop / fault, and setpoints accepted while stopped.

Extra flags: ``--snapshot-json PATH`` (rewritten atomically every
``--snapshot-interval-s``: counters, summaries, the recent timeline — small, so that
writing it does not hold the GIL for long) and ``--stats-json PATH`` (at exit: all of
that plus the full histograms). The process lowers ``sys.setswitchinterval`` to
``--switch-interval-us`` so that the main thread writing a snapshot hands the GIL back to
the loop thread quickly.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import signal
import sys
import threading
from collections import deque
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from controller_emu.controller import ControllerConfig, ControllerLogic, FaultInjection
from multiflex_core.clock import MonotonicClock
from multiflex_core.errors import ConfigError
from multiflex_core.histogram import MIN_FIELDS, Histogram
from multiflex_core.plant import PlantParams
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol.datagram import ControllerStatus

__all__ = ["TapLogic", "build_parser", "main"]

log = logging.getLogger("services.soak.emu")

_STOPPED = (ControllerStatus.PROTECTIVE_STOP, ControllerStatus.FAULT)


class _ArrivalTee:
    """Stands in for the logic's ``arrival`` histogram: forwards every value to it and to
    the tap's high-resolution histograms (inter-arrival and jitter)."""

    __slots__ = ("orig", "inter", "jitter", "period_s")

    def __init__(self, orig: Any, inter: Histogram, jitter: Histogram, period_s: float) -> None:
        self.orig = orig
        self.inter = inter
        self.jitter = jitter
        self.period_s = period_s

    def add(self, x: float) -> None:
        self.orig.add(x)
        self.inter.add(x)
        d = x - self.period_s
        self.jitter.add(d if d >= 0.0 else -d)

    def __getattr__(self, name: str) -> Any:  # summary(), quantile(), counts, …
        return getattr(self.orig, name)


class TapLogic(ControllerLogic):
    """:class:`ControllerLogic` that records what it decides (see the module docstring).

    Args:
        cfg, params, q_home, injection: as :class:`ControllerLogic`.
        timeline_len: how many timeline entries are kept (oldest dropped).
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        params: PlantParams,
        q_home: ArrayLike,
        injection: FaultInjection | None = None,
        timeline_len: int = 2048,
    ) -> None:
        super().__init__(cfg, params, q_home, injection)
        self.interarrival = Histogram(8, 44)
        self.jitter = Histogram(8, 44)
        self.arrival = _ArrivalTee(self.arrival, self.interarrival, self.jitter, cfg.period_s)  # type: ignore[assignment]
        self.timeline: deque[dict[str, Any]] = deque(maxlen=timeline_len)
        self.timeline_dropped = 0
        self._step_lim = params.dq_max * cfg.period_s
        self._t_rx = math.nan
        self.t_last_accept = math.nan
        self._await_first = True
        self.max_lag_ratio = 0.0
        self.accepted_while_stopped = 0
        self.stop_speedups = 0
        self._stop_t = math.nan
        self._stop_dq = math.inf
        self._rest_logged = True
        self.ticks = 0

    # ------------------------------------------------------------------ recording

    def _log(self, kind: str, t: float, **data: Any) -> None:
        if len(self.timeline) == self.timeline.maxlen:
            self.timeline_dropped += 1
        self.timeline.append({"kind": kind, "t": t, **data})

    def _handle(
        self, data: bytes, addr: tuple[str, int], t: float
    ) -> list[tuple[bytes, tuple[str, int]]]:
        self._t_rx = t  # the arrival time of the datagram being handled
        return super()._handle(data, addr, t)

    def _check_and_accept(self, sp: dg.Setpoint) -> None:
        before = self.counters.accepted
        stopped = self.status in _STOPPED
        super()._check_and_accept(sp)
        if self.counters.accepted == before:
            return
        if stopped:
            self.accepted_while_stopped += 1
        jump = np.abs(np.subtract(sp.q, self.plant.q))
        ratio = float(np.max(jump / self._step_lim))
        if ratio > self.max_lag_ratio:
            self.max_lag_ratio = ratio
        self.t_last_accept = self._t_rx
        if self._await_first:
            self._await_first = False
            self._log(
                "first_setpoint", self._t_rx, seq=sp.seq, jump_rad=float(np.max(jump)),
                step_ratio=ratio, dq_max_abs=float(np.max(np.abs(self.plant.dq))),
            )  # fmt: skip

    def tick(self, t: float, send: bool = True) -> tuple[bytes, tuple[str, int]] | None:
        st0 = self.status
        missed0 = self._missed
        trips0 = self.counters.watchdog_trips
        out = super().tick(t, send)
        self.ticks += 1
        st1 = self.status
        if st1 != st0:
            self._log(
                "status", t, frm=st0.name, to=st1.name, faults=int(self.faults),
                watchdog=self.counters.watchdog_trips != trips0, missed=missed0 + 1,
                since_last_setpoint_s=t - self.t_last_accept,
                dq_max_abs=float(np.max(np.abs(self.plant.dq))),
            )  # fmt: skip
            if st1 in _STOPPED:
                self._stop_t = t
                self._stop_dq = math.inf
                self._rest_logged = False
        if st1 in _STOPPED:
            dq = float(np.max(np.abs(self.plant.dq)))
            if dq > self._stop_dq + 1e-12:
                self.stop_speedups += 1
            self._stop_dq = dq
            if not self._rest_logged and self.plant.is_at_rest():
                self._rest_logged = True
                self._log("rest", t, after_stop_s=t - self._stop_t)
        return out

    def reset(self) -> bool:
        ok = super().reset()
        self._log("reset", float(self._t_rx), ok=ok)
        if ok:
            self._await_first = True
        return ok

    def _open_session(self, addr: tuple[str, int], nonce: int, t: float) -> None:
        super()._open_session(addr, nonce, t)
        self._await_first = True
        self._log("session", t, session=self.session, peer_port=addr[1], status=self.status.name)

    def _close_session(self) -> None:
        super()._close_session()
        self._log("bye", float(self._t_rx))

    # ------------------------------------------------------------------ reporting

    def tap_summary(self, recent: int = 200) -> dict[str, Any]:
        """The tap's figures (small; the recent timeline only)."""
        tl = list(self.timeline)
        return {
            "interarrival_us": self.interarrival.summary_us(MIN_FIELDS, ndigits=3),
            "jitter_us": self.jitter.summary_us(MIN_FIELDS, ndigits=3),
            "max_lag_ratio": self.max_lag_ratio,
            "accepted_while_stopped": self.accepted_while_stopped,
            "stop_speedups": self.stop_speedups,
            "t_last_accept": self.t_last_accept,
            "ticks": self.ticks,
            "timeline": tl[-recent:],
            "timeline_dropped": self.timeline_dropped,
        }


def _tap_of(emu: Any) -> TapLogic:
    logic = emu.logic
    assert isinstance(logic, TapLogic)
    return logic


def snapshot(emu: Any, full: bool = False) -> dict[str, Any]:
    """The emulator's statistics plus the tap's (``full``: with histograms, whole timeline)."""
    s = emu.stats()
    tap = _tap_of(emu)
    with emu._lock:  # the loop thread mutates the logic under this lock
        t = tap.tap_summary(recent=len(tap.timeline) if full else 200)
        if full:
            t["interarrival_hist"] = tap.interarrival.to_dict()
            t["jitter_hist"] = tap.jitter.to_dict()
            t["wake_late_hist"] = emu.wake_late.to_dict()
    s["tap"] = t
    s["pid"] = os.getpid()
    return s


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, default=float))
    tmp.replace(path)


def build_parser() -> argparse.ArgumentParser:
    """``python -m controller_emu``'s flags plus the tap's."""
    from controller_emu.__main__ import build_parser as emu_parser

    p = emu_parser()
    p.prog = "python -m services.soak.emu"
    p.description = __doc__.splitlines()[0]
    p.add_argument("--snapshot-json", type=Path, help="rewrite the statistics here periodically")
    p.add_argument("--snapshot-interval-s", type=float, default=1.0, help="snapshot period [s]")
    p.add_argument("--timeline-len", type=int, default=2048, help="timeline entries kept")
    p.add_argument(
        "--switch-interval-us",
        type=float,
        default=500.0,
        help="sys.setswitchinterval of this process [µs] (0: keep Python's 5 ms)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 clean stop, 1 loop died, 2 bad config)."""
    from controller_emu.__main__ import apply_cpus, make_emulator

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        cpus = apply_cpus(args.cpus)
        if cpus is not None:
            log.info("controller %s runs on CPUs %s", args.robot or "-", cpus)
        emu = make_emulator(args)
        injection = FaultInjection(
            loss_p=args.loss, dup_p=args.dup, delay_p=args.delay_prob,
            delay_s=args.delay_ms * 1e-3, seed=args.seed,
        )  # fmt: skip
        old = emu.logic
        emu.logic = TapLogic(
            old.cfg,
            old.params,
            old.plant.q.copy(),
            injection,
            timeline_len=max(16, args.timeline_len),
        )
    except (ConfigError, OSError, ValueError) as exc:
        log.error("cannot start the controller emulator: %s", exc)
        return 2
    if args.switch_interval_us > 0:
        sys.setswitchinterval(args.switch_interval_us * 1e-6)
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    clock = MonotonicClock()
    t_end = clock.now() + args.duration_s if args.duration_s > 0 else math.inf
    snap_dt = max(0.05, args.snapshot_interval_s)
    next_snap = clock.now() if args.snapshot_json is not None else math.inf
    emu.start()
    if args.rt_priority is not None and args.rt_priority > 1:
        # this (main) thread holds the GIL while it writes a snapshot: at normal priority a
        # busy CPU may preempt it there for tens of ms and stall the SCHED_FIFO loop thread,
        # which needs the GIL (no priority inheritance); below the loop it cannot be
        with contextlib.suppress(AttributeError, PermissionError, OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority - 1))
    log.info(
        "controller %s (tap) on 127.0.0.1:%d, period %.3f ms, watchdog %d periods, injection %s",
        args.robot or "-", emu.port, emu.cfg.period_s * 1e3, emu.cfg.watchdog_periods,
        "on" if injection.enabled else "off",
    )  # fmt: skip
    rc = 0
    while not stop.is_set():
        now = clock.now()
        if now >= t_end:
            break
        if not emu.running:
            log.error("controller %s: loop thread died", args.robot)
            rc = 1
            break
        if now >= next_snap:
            next_snap = now + snap_dt
            try:
                _write_json(args.snapshot_json, snapshot(emu))
            except OSError as exc:
                log.warning("cannot write %s: %s", args.snapshot_json, exc)
        stop.wait(max(0.0, min(0.2, t_end - now, next_snap - now)))
    emu.stop()
    final = snapshot(emu, full=True)
    for path in (args.stats_json, args.snapshot_json):
        if path is not None:
            try:
                _write_json(path, final)
            except OSError as exc:
                log.error("cannot write %s: %s", path, exc)
    log.info("final %s", json.dumps(final["counters"]))
    return rc


if __name__ == "__main__":
    sys.exit(main())
