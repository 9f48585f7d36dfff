"""``multiflex soak CELL.toml [--duration S] [--period-ms P] [--out DIR] [--json]``.

Starts the whole stack through the supervisor (free UDP and Zenoh ports, the run
directory under ``--out``), keeps jobs running for the whole duration (the built-in soak
job or ``--job FILE``, submitted over Zenoh back to back; without a planner the soak
publishes plans itself), and records the RT loop's wake lateness, per-stage compute time
and overruns, the controllers' setpoint inter-arrival jitter, sequence gaps, late
packets and watchdog trips, plan delivery latency over Zenoh, and the RSS of every
process over time (see :mod:`services.soak`). Writes ``report.json`` and PNG plots
(``jitter.png``, ``lateness.png``, ``rss.png``) into ``--out``.

``--json`` prints one JSON object of the key figures on stdout (progress goes to
stderr): wake lateness and compute percentiles, overruns, the local planner's stage p99s
timed inside the RT thread (``kin_dist_p99_us``, ``traj_p99_us``, ``qp_p99_us``,
``io_p99_us``), setpoint inter-arrival at the controllers, ``gaps_over_3T`` (setpoints
that a strict 3-period watchdog would have tripped on), watchdog trips, sequence gaps,
jobs, plan latency, RSS growth, clearance (:data:`services.soak.report.ONE_LINE_KEYS`). Exit status: 0 the run completed and its functional invariants hold (0
watchdog trips, 0 lost / late / rejected setpoints, 0 clearance violations, every job
succeeded, no restart, RSS growth ≤ ``--rss-limit-mb``); 1 an invariant failed; 2 bad
arguments; 3 the stack did not start; 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cell", type=Path, help="cell TOML (deploy/cells/deburr.toml)")
    parser.add_argument(
        "--duration", type=float, default=120.0, help="soak duration [s] (default 120)"
    )
    parser.add_argument(
        "--period-ms", type=float, default=4.0, help="RT loop period [ms] (default 4)"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output directory (default .multiflex/soak-<time>)"
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object of the figures: wake_*_us, overruns, compute_*_us, the "
        "stage p99s timed in the RT thread (kin_dist, traj, qp, io), setpoint inter-arrival, "
        "gaps_over_3T (what a 3-period watchdog would trip on), watchdog_trips, seq_gaps, "
        "jobs_completed, rss_growth_mb, clearance_violations, ...",
    )
    parser.add_argument(
        "--job", type=Path, default=None, help="job TOML to repeat (default: the soak job)"
    )
    parser.add_argument(
        "--drive",
        choices=("auto", "jobs", "plans"),
        default="auto",
        help="jobs over Zenoh through the planner, plans published by the soak, or jobs "
        "when the planner is ready (default auto)",
    )
    parser.add_argument(
        "--watchdog-periods",
        type=int,
        default=3,
        help="controller watchdog [periods] (default 3, the controllers' own default)",
    )
    parser.add_argument(
        "--emu-rt-priority",
        type=int,
        default=70,
        help="SCHED_FIFO priority of the emulator loops, below the RT loop's 80 (0: normal)",
    )
    parser.add_argument(
        "--rss-limit-mb", type=float, default=30.0, help="RSS growth limit per process [MiB]"
    )
    parser.add_argument(
        "--auto-reset",
        action="store_true",
        help="the local planner resets a protectively stopped controller once the robot is "
        "at rest (the soak then goes on after a trip; the trip is still counted)",
    )
    parser.add_argument(
        "--state-timeout-ms",
        type=float,
        default=None,
        help="the local planner's controller-state timeout (no STATE this long: controller "
        "lost, reconnect; its default is 100 ms); with a long watchdog, set it to the watchdog",
    )
    parser.add_argument(
        "--profile-cycles",
        type=int,
        default=3000,
        help="after the run, profile the local planner's update stages for this many "
        "periods in-process (0: skip; default 3000)",
    )
    parser.add_argument("--no-plots", action="store_true", help="do not draw the PNG plots")
    parser.add_argument(
        "--startup-timeout", type=float, default=600.0, help="wait this long for the stack [s]"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    from services.soak.report import (
        ONE_LINE_KEYS,
        build_report,
        check_invariants,
        write_plots,
        write_report,
    )
    from services.soak.runner import SoakConfig, SoakRunner, SoakStartError

    def say(line: str) -> None:
        if not args.quiet:
            print(f"soak: {line}", file=sys.stderr, flush=True)

    out = args.out or Path(".multiflex") / f"soak-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        cfg = SoakConfig(
            cell=args.cell,
            out_dir=out,
            duration_s=args.duration,
            period_ms=args.period_ms,
            drive=args.drive,
            job=args.job,
            watchdog_periods=args.watchdog_periods,
            emu_rt_priority=args.emu_rt_priority if args.emu_rt_priority > 0 else None,
            startup_timeout_s=args.startup_timeout,
            lp_extra=(
                *(("--auto-reset",) if args.auto_reset else ()),
                *(
                    ("--state-timeout-ms", f"{args.state_timeout_ms:g}")
                    if args.state_timeout_ms
                    else ()
                ),
            ),
            profile_cycles=max(0, args.profile_cycles),
        )
        if not args.cell.is_file():
            raise ValueError(f"{args.cell}: no such cell file")
        if args.job is not None and not args.job.is_file():
            raise ValueError(f"{args.job}: no such job file")
    except ValueError as exc:
        print(f"multiflex soak: {exc}", file=sys.stderr)
        return 2
    try:
        collected = SoakRunner(cfg, say).run()
    except SoakStartError as exc:
        print(f"multiflex soak: the stack did not start: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130
    report = build_report(collected, cfg.rss_warmup_s)
    path = write_report(out, report)
    plots = [] if args.no_plots else write_plots(out, report)
    s = report["summary"]
    bad = check_invariants(s, args.rss_limit_mb)
    if args.json:
        print(
            json.dumps({k: s.get(k) for k in ONE_LINE_KEYS} | {"invariants_ok": not bad}),
            flush=True,
        )
    else:
        for k in ONE_LINE_KEYS:
            print(f"{k:>30}: {s.get(k)}")
    say(f"report {path}" + (f", plots {', '.join(p.name for p in plots)}" if plots else ""))
    for b in bad:
        say(f"INVARIANT FAILED: {b}")
    return 1 if bad else 0
