"""``python -m services.local_planner``: the RT local-planner process of one cell.

Examples::

    python -m services.local_planner --cell deploy/cells/deburr.toml
    python -m services.local_planner --cell deploy/cells/deburr.toml --period-ms 1 \\
        --connect tcp/127.0.0.1:7447 --port r1=47201,r2=47202 --cpu 1 --rt-priority 80

Order of start-up (DESIGN.md "Real-time notes"): the non-loop threads are moved off the
loop's CPU, the models are built, the Zenoh session is opened (its threads at normal
priority), *then* the loop thread pins itself, raises itself to SCHED_FIFO, freezes and
disables the garbage collector and runs. Refused RT steps are logged as warnings and the
loop runs anyway. SIGTERM / SIGINT stop it cleanly (robots decelerate, controllers get
BYE); the last log line holds the run's statistics (JSON).

Exit status: 0 after a clean stop, 1 if the loop failed, 2 for a configuration error.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from multiflex_core.cpus import split_cpus
from multiflex_core.errors import ConfigError, MultiflexError

log = logging.getLogger("services.local_planner")

_LOOPBACK = "127.0.0.1"


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Show a flag's default unless the text names it already or it is None / False."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return text + " (default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(
        prog="python -m services.local_planner",
        description="RT local planner: one real-time loop thread for every robot of a cell "
        "(plans in over Zenoh, joint setpoints out over UDP to the robot controllers).",
        formatter_class=_Help,
    )
    g = p.add_argument_group("cell and identity")
    g.add_argument("--cell", type=Path, required=True, help="cell TOML (robots, ports, tuning)")
    g.add_argument(
        "--name",
        default="local_planner",
        help="process name: liveliness token alive/NAME and telemetry/NAME",
    )
    g.add_argument(
        "--planner-name", default="planner", help="liveliness name of the planner to watch"
    )
    z = p.add_argument_group("Zenoh (loopback, multicast scouting always off)")
    z.add_argument(
        "--zenoh-config",
        type=Path,
        help="Zenoh JSON5 config (default: deploy/zenoh/peer.json5)",
    )
    z.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="connect to this endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the file's)",
    )
    z.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="listen on this endpoint, e.g. tcp/127.0.0.1:0 (repeatable; replaces the file's)",
    )
    t = p.add_argument_group("loop timing and real-time setup")
    t.add_argument(
        "--period-ms",
        type=float,
        help="loop period [ms] (default: the cell's local_planner.period_ms, else 4; "
        "the paper used 16, 1 is the target)",
    )
    t.add_argument(
        "--rt-priority",
        type=int,
        default=80,
        help="SCHED_FIFO priority of the loop thread (a warning is logged if not permitted)",
    )
    t.add_argument(
        "--cpu",
        type=int,
        help="CPU the loop thread owns; the process's other threads move to the other CPUs "
        "(default: the last CPU when there are at least 2)",
    )
    t.add_argument(
        "--spin-us",
        type=float,
        help="busy-wait the last N µs before each deadline (default: 200 at <= 2 ms, else 100)",
    )
    t.add_argument(
        "--io-rt-priority",
        type=int,
        help="SCHED_FIFO priority of the asyncio (publishing) thread, below --rt-priority: "
        "the loop needs the GIL after every sleep and syscall, and a GIL holder preempted "
        "on the shared CPU stalls it for milliseconds; its work is cut into units that start only "
        "while the loop sleeps (ServiceConfig.io_guard_s) "
        "(default: --rt-priority minus 5; 0: off)",
    )
    t.add_argument(
        "--no-rt",
        action="store_true",
        help="no SCHED_FIFO, no CPU affinity, no memory locking (normal scheduling)",
    )
    t.add_argument(
        "--no-gc-freeze",
        action="store_true",
        help="keep the garbage collector enabled while the loop runs",
    )
    t.add_argument(
        "--mlock",
        action="store_true",
        help="mlockall(MCL_CURRENT) after setup (never MCL_FUTURE: it stalls Zenoh 30-60 ms)",
    )
    t.add_argument(
        "--switch-interval-us",
        type=float,
        help="sys.setswitchinterval while the loop runs [µs]: how long another Python "
        "thread may keep the GIL when the loop wants it (default: period/4 within "
        "[200, 5000]; measured: at 1 ms 200 µs cut wake p99 from 360 to 1.2 µs, at >= 4 ms "
        "the phase-locked I/O makes it irrelevant and smaller values only force the loop "
        "off the GIL mid-cycle)",
    )
    c = p.add_argument_group("controllers")
    c.add_argument(
        "--controller-host",
        default=_LOOPBACK,
        help="host of the robot controllers (loopback only)",
    )
    c.add_argument(
        "--port",
        metavar="R=PORT,...",
        help="override the cell's controller UDP ports, e.g. r1=47201,r2=47202",
    )
    c.add_argument(
        "--sync-timeout-s",
        type=float,
        default=1.0,
        help="a controller that does not answer within this gets a FAULT event (retrying)",
    )
    c.add_argument(
        "--state-timeout-ms",
        type=float,
        default=100.0,
        help="no controller state for this long: controller lost, reconnect",
    )
    c.add_argument(
        "--auto-reset",
        action="store_true",
        help="reset a protectively stopped controller once the robot is at rest "
        "(default: an operator resets it)",
    )
    o = p.add_argument_group("outputs")
    o.add_argument(
        "--state-interval-ms", type=float, default=10.0, help="robot state publication period"
    )
    o.add_argument("--telemetry-interval-s", type=float, default=1.0, help="telemetry period")
    o.add_argument(
        "--gc-interval-s",
        type=float,
        default=0.0,
        help="young-generation gc.collect() on the non-RT thread this often (0: never)",
    )
    o.add_argument("--duration-s", type=float, default=0.0, help="stop after this long (0: never)")
    o.add_argument("--stats-json", type=Path, help="write the final statistics to this file")
    o.add_argument("--log-level", default="INFO", help="logging level")
    return p


def parse_ports(text: str | None, names: tuple[str, ...]) -> dict[str, int]:
    """``"r1=47201,r2=47202"`` → ``{"r1": 47201, "r2": 47202}`` (robots must exist).

    Raises:
        ConfigError: unknown robot or bad port.
    """
    out: dict[str, int] = {}
    if not text:
        return out
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        robot, sep, port = part.partition("=")
        robot = robot.strip()
        if not sep or robot not in names:
            raise ConfigError("--port", f"{part!r}: expected ROBOT=PORT with ROBOT in {names}")
        try:
            value = int(port)
        except ValueError:
            raise ConfigError("--port", f"{part!r}: {port!r} is not a port number") from None
        if not 0 < value <= 65535:
            raise ConfigError("--port", f"{part!r}: port outside 1..65535")
        out[robot] = value
    return out


def _split_cpus(loop_cpu: int | None) -> None:
    """Move this process's (current and future) non-loop threads off the loop's CPU."""
    if loop_cpu is None:
        return
    try:
        allowed = os.sched_getaffinity(0)
        try:
            others = split_cpus(allowed, loop_cpu).others
        except ConfigError:
            log.warning("CPU %d is not available to this process (allowed %s)", loop_cpu, allowed)
            return
        if others:
            os.sched_setaffinity(0, others)
            log.info("loop thread gets CPU %d; other threads use CPUs %s", loop_cpu, sorted(others))
    except OSError as exc:
        log.warning("cannot set CPU affinity: %s", exc)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        return _main(args)
    except (ConfigError, MultiflexError, ValueError, FileNotFoundError) as exc:
        log.error("cannot start the local planner: %s", exc)
        return 2


def _main(args: argparse.Namespace) -> int:
    from multiflex_core.cell import load_cell

    if args.controller_host != _LOOPBACK:
        raise ConfigError("--controller-host", f"only {_LOOPBACK} is supported")
    cell = load_cell(args.cell)
    names = tuple(r.name for r in cell.robots)
    ports = {r.name: r.udp_port for r in cell.robots}
    ports.update(parse_ports(args.port, names))
    period_ms = args.period_ms
    if period_ms is None:
        period_ms = float(cell.local_planner.get("period_ms", 4.0))
    if not 0.2 <= period_ms <= 1000.0:
        raise ConfigError("--period-ms", f"{period_ms} is outside [0.2, 1000]")
    T = period_ms * 1e-3
    rt_on = not args.no_rt
    cpu = args.cpu
    if cpu is None and rt_on:
        cpu = split_cpus(os.sched_getaffinity(0)).loop
    if not rt_on:
        cpu = None
    _split_cpus(cpu)  # before Zenoh / numba threads exist, so they inherit it

    from controller_emu.link import ControllerLink
    from multiflex_core.clock import MonotonicClock
    from multiflex_core.local_planner import LocalPlanner, LocalPlannerConfig
    from services.common.bridge import Bridge, merge_overrides

    from .rt_loop import RTLoop, RTLoopConfig, default_spin_s, default_switch_interval_s
    from .service import LocalPlannerService, ServiceConfig

    spin_s = default_spin_s(T) if args.spin_us is None else max(0.0, args.spin_us * 1e-6)
    lp_cfg = replace(LocalPlannerConfig.from_mapping(dict(cell.local_planner)), period_s=T)
    log.info(
        "cell %s: robots %s, period %.3f ms, controllers %s",
        cell.name, ",".join(names), period_ms,
        ", ".join(f"{n}@{_LOOPBACK}:{ports[n]}" for n in names),
    )  # fmt: skip
    robots = cell.build_robots()
    clock = MonotonicClock(spin_s=spin_s)
    # the planner times its stages (kinematics + distances, trajectory, QP) with the loop's clock
    planner = LocalPlanner(robots, cell.build_statics(), lp_cfg, clock=clock)
    rt_cfg = RTLoopConfig(
        period_s=T,
        rt_priority=args.rt_priority if rt_on else None,
        cpu=cpu,
        freeze_gc=not args.no_gc_freeze,
        lock_memory=bool(args.mlock and rt_on),
        switch_interval_s=(
            default_switch_interval_s(T)
            if args.switch_interval_us is None
            else max(1e-6, args.switch_interval_us * 1e-6)
        ),
        state_interval_s=args.state_interval_ms * 1e-3,
        sync_timeout_s=args.sync_timeout_s,
        state_timeout_s=max(args.state_timeout_ms * 1e-3, 3 * T),
        auto_reset=args.auto_reset,
    )
    io_prio: int | None = None
    if rt_on:
        io_prio = (
            max(1, args.rt_priority - 5) if args.io_rt_priority is None else args.io_rt_priority
        )
        io_prio = io_prio if io_prio > 0 else None
    links = [ControllerLink(ports[n], robot=n) for n in names]
    try:
        loop = RTLoop(
            planner,
            links,
            clock,
            rt_cfg,
            initial_q=np.array([r.home_q() for r in cell.robots]),
        )
        overrides = merge_overrides(
            {"connect/endpoints": list(args.connect)} if args.connect else None,
            {"listen/endpoints": list(args.listen)} if args.listen else None,
        )
        svc_cfg = ServiceConfig(
            cell=cell.name,
            name=args.name,
            planner_name=args.planner_name,
            telemetry_interval_s=args.telemetry_interval_s,
            duration_s=args.duration_s,
            gc_interval_s=args.gc_interval_s,
            io_rt_priority=io_prio,
        )
        service = LocalPlannerService(
            loop, svc_cfg, lambda: Bridge.open(args.zenoh_config, overrides)
        )
        rc = asyncio.run(service.run())
    finally:
        for link in links:
            link.close()
    if args.stats_json is not None:
        try:
            args.stats_json.write_text(json.dumps(service.final_stats, indent=2, default=float))
        except OSError as exc:
            log.error("cannot write %s: %s", args.stats_json, exc)
    return rc


if __name__ == "__main__":
    sys.exit(main())
