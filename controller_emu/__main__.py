"""``python -m controller_emu``: run one robot's controller emulator on 127.0.0.1.

Examples::

    python -m controller_emu --robot r1 --port 47101 --period-ms 4 \\
        --description deploy/robots/viper650.toml --home-deg 0 -90 180 0 0 0
    python -m controller_emu --cell deploy/cells/deburr.toml --robot r1   # port, home, description from the cell

SIGTERM / SIGINT stop it cleanly; the last log line holds the final counters (JSON).
Exit status: 0 after a clean stop, 2 for a configuration error, 1 if the loop died.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

import numpy as np

from multiflex_core.clock import MonotonicClock
from multiflex_core.cpus import cpus_from_spec
from multiflex_core.errors import ConfigError

from .controller import LOOPBACK, ControllerConfig, FaultInjection
from .description import DEFAULT_DESCRIPTION, load_plant_params
from .emulator import ControllerEmulator

log = logging.getLogger("controller_emu")


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog="python -m controller_emu", description=__doc__.splitlines()[0]
    )
    p.add_argument("--robot", default="", help="robot name (as in the cell file)")
    p.add_argument("--cell", type=Path, help="cell TOML: port, home and description of --robot")
    p.add_argument(
        "--port",
        type=int,
        help="UDP port on 127.0.0.1 (0 = any free port; default: the cell's udp_port)",
    )
    p.add_argument(
        "--period-ms",
        type=float,
        help="controller period [ms] (default: cell local_planner.period_ms, else 4)",
    )
    p.add_argument(
        "--description",
        type=Path,
        help=f"robot description TOML (default: the cell's, else {DEFAULT_DESCRIPTION.name})",
    )
    p.add_argument(
        "--home-deg",
        type=float,
        nargs="+",  # one per joint of the description
        metavar="Q",
        help="initial joints [deg] (default: the cell's home_deg, else zeros)",
    )
    p.add_argument(
        "--peer",
        default=LOOPBACK,
        help="the only host setpoints are accepted from (127.0.0.1 only)",
    )
    p.add_argument(
        "--peer-port", type=int, default=0, help="the only client port accepted (0 = any)"
    )
    p.add_argument(
        "--monitor-port",
        type=int,
        help="send a copy of every STATE datagram to this UDP port on 127.0.0.1 (the cell "
        "monitor; 0 = none; default: the cell's [monitor] port, else none)",
    )
    p.add_argument(
        "--watchdog-periods", type=int, default=3, help="missed periods before a protective stop"
    )
    p.add_argument(
        "--limit-tol",
        type=float,
        default=0.05,
        help="relative tolerance of the velocity/acceleration checks",
    )
    p.add_argument(
        "--tau-ms",
        type=float,
        default=0.0,
        help="servo time constant [ms] (0 = dead-beat, one-period lag)",
    )
    for key, unit in (
        ("q-min-deg", "deg"),
        ("q-max-deg", "deg"),
        ("dq-max-deg-s", "deg/s"),
        ("ddq-max-deg-s2", "deg/s^2"),
    ):
        p.add_argument(
            f"--{key}",
            type=float,
            nargs="+",  # one per joint (checked by the description reader)
            metavar="V",
            help=f"override the description's {key.replace('-', '_')} [{unit}]",
        )
    p.add_argument("--loss", type=float, default=0.0, help="injected receive loss probability")
    p.add_argument("--dup", type=float, default=0.0, help="injected duplication probability")
    p.add_argument("--delay-prob", type=float, default=0.0, help="injected delay-spike probability")
    p.add_argument("--delay-ms", type=float, default=0.0, help="injected delay-spike duration [ms]")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault injection")
    p.add_argument(
        "--rt-priority",
        type=int,
        help="SCHED_FIFO priority of the loop (below the RT loop's); warns if not permitted",
    )
    p.add_argument(
        "--cpus",
        default="auto",
        help="CPUs the emulator runs on: a comma list (e.g. 0), 'all' (no change), or 'auto' "
        "(default): every CPU but the last, which the RT local planner takes for its loop by "
        "default — a SCHED_FIFO emulator on the loop's CPU saturates it with real-time threads "
        "and the kernel's RT throttling stops both for tens of ms",
    )
    p.add_argument(
        "--spin-us",
        type=float,
        default=100.0,
        help="busy-wait the last N µs before each deadline (steadier ticks; 0 = sleep only)",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=0.0,
        help="stop after this long (0 = until SIGTERM/SIGINT)",
    )
    p.add_argument(
        "--stats-interval-s",
        type=float,
        default=0.0,
        help="log the counters every N s (0 = only at exit)",
    )
    p.add_argument(
        "--stats-json", type=Path, help="also write the final statistics to this JSON file"
    )
    p.add_argument("--log-level", default="INFO")
    return p


def apply_cpus(spec: str) -> list[int] | None:
    """Restrict this thread (and the threads it starts later) to the CPUs of ``spec``
    (``--cpus``); returns them, or None when unchanged. Call before starting the loop.

    Raises:
        ConfigError: a malformed list, or CPUs this process may not use.
    """
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - not Linux
        return None
    cpus = cpus_from_spec(spec, os.sched_getaffinity(0))
    if cpus is None:
        return None
    os.sched_setaffinity(0, cpus)
    return list(cpus)


def make_emulator(args: argparse.Namespace) -> ControllerEmulator:
    """Build the emulator from parsed flags (flags override the cell file)."""
    port, period_ms, description, home_deg = (
        args.port,
        args.period_ms,
        args.description,
        args.home_deg,
    )
    monitor_port = args.monitor_port
    if args.cell is not None:
        from multiflex_core.cell import load_cell

        cell = load_cell(args.cell)
        spec = cell.robot(args.robot)
        port = spec.udp_port if port is None else port
        description = spec.description if description is None else description
        home_deg = list(spec.home_deg) if home_deg is None else home_deg
        if period_ms is None and "period_ms" in cell.local_planner:
            period_ms = float(cell.local_planner["period_ms"])
        monitor_port = cell.monitor_port if monitor_port is None else monitor_port
    if port is None:
        raise ConfigError("--port", "give --port or --cell with the robot's udp_port")
    if not 0 <= port <= 65535:
        raise ConfigError("--port", f"not a UDP port: {port}")
    if monitor_port is not None and not 0 <= monitor_port <= 65535:
        raise ConfigError("--monitor-port", f"not a UDP port: {monitor_port}")
    period_ms = 4.0 if period_ms is None else period_ms
    description = DEFAULT_DESCRIPTION if description is None else description
    params = load_plant_params(
        description,
        tau_s=args.tau_ms * 1e-3,
        overrides_deg={
            "q_min_deg": args.q_min_deg,
            "q_max_deg": args.q_max_deg,
            "dq_max_deg_s": args.dq_max_deg_s,
            "ddq_max_deg_s2": args.ddq_max_deg_s2,
        },
    )
    home_deg = [0.0] * params.q_min.shape[0] if home_deg is None else home_deg
    cfg = ControllerConfig(
        robot=args.robot,
        period_s=period_ms * 1e-3,
        watchdog_periods=args.watchdog_periods,
        limit_tol=args.limit_tol,
        peer_host=args.peer,
        peer_port=args.peer_port,
        session_seed=None,
    )
    injection = FaultInjection(
        loss_p=args.loss,
        dup_p=args.dup,
        delay_p=args.delay_prob,
        delay_s=args.delay_ms * 1e-3,
        seed=args.seed,
    )
    return ControllerEmulator(
        cfg,
        params,
        np.radians(home_deg),
        port=port,
        injection=injection,
        clock=MonotonicClock(spin_s=max(args.spin_us, 0.0) * 1e-6),
        rt_priority=args.rt_priority,
        monitor_port=monitor_port or None,
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        cpus = apply_cpus(args.cpus)
        emu = make_emulator(args)
    except (ConfigError, OSError) as exc:
        log.error("cannot start the controller emulator: %s", exc)
        return 2
    if cpus is not None:
        log.info("controller %s runs on CPUs %s", args.robot or "-", cpus)

    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    clock = MonotonicClock()
    t_end = clock.now() + args.duration_s if args.duration_s > 0 else float("inf")
    next_stats = clock.now() + args.stats_interval_s if args.stats_interval_s > 0 else float("inf")
    emu.start()
    log.info(
        "controller %s listening on %s:%d, period %.3f ms, watchdog %d periods",
        args.robot or "-", LOOPBACK, emu.port, emu.cfg.period_s * 1e3, emu.cfg.watchdog_periods,
    )  # fmt: skip
    if emu.monitor_addr is not None:
        log.info(
            "controller %s: state copies to the cell monitor at %s:%d",
            args.robot or "-",
            *emu.monitor_addr,
        )
    rc = 0
    while not stop.is_set():
        now = clock.now()
        if now >= t_end:
            break
        if not emu.running:
            log.error("controller %s: loop thread died", args.robot)
            rc = 1
            break
        if now >= next_stats:
            log.info("stats %s", json.dumps(emu.stats()["counters"]))
            next_stats = now + args.stats_interval_s
        stop.wait(min(0.2, max(0.0, min(t_end, next_stats) - now)))
    emu.stop()
    stats = emu.stats()
    if args.stats_json is not None:
        try:
            args.stats_json.write_text(json.dumps(stats, indent=2))
        except OSError as exc:
            log.error("cannot write %s: %s", args.stats_json, exc)
    log.info("final %s", json.dumps(stats))
    return rc


if __name__ == "__main__":
    sys.exit(main())
