"""``multiflex demo CELL.toml JOB.toml``: the whole stack end to end, then a clean stop.

1. writes a copy of the cell with free UDP ports for the controllers and the cell monitor
   (``--free-ports``, the default; the roadmap cache does not depend on ports) into a
   fresh run directory;
2. starts the supervisor (``multiflex up … --port 0``: a free Zenoh hub port) as a
   child in its own process group;
3. waits until the supervisor reports every process ready and the planner's liveliness
   token is visible;
4. submits the job over Zenoh and follows it (task transitions on stderr);
5. prints the summary (JSON on stdout, as ``multiflex submit --wait``);
6. stops the stack: SIGTERM to the supervisor's process group → its ordered shutdown →
   wait; SIGKILL to that group (and to any child group it left) only after
   ``--stop-timeout``. Only processes this command started are signalled, by PID /
   process group.

Exit status: 0 the job succeeded and every process stopped cleanly; 1 the job failed or
the shutdown was not clean; 2 bad arguments; 3 the stack did not start / timeout; 130
interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from services.stack import Stack, cell_with_free_ports


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cell", type=Path, help="cell TOML (deploy/cells/deburr.toml)")
    parser.add_argument("job", type=Path, help="job TOML (deploy/jobs/deburr_6.toml)")
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="run directory (default: a new .multiflex/demo-<time>)",
    )
    parser.add_argument(
        "--manifest",
        type=Path,
        default=None,
        help="process manifest (default: deploy/manifest.toml)",
    )
    parser.add_argument("--period-ms", type=float, default=None, help="local-planner period [ms]")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="VAR=VALUE",
        help="override a manifest [vars] entry (passed to `multiflex up`; repeatable)",
    )
    parser.add_argument(
        "--no-free-ports",
        dest="free_ports",
        action="store_false",
        help="use the cell's UDP ports as they are",
    )
    parser.add_argument(
        "--startup-timeout",
        type=float,
        default=1200.0,
        help="wait this long for the stack [s] (a first roadmap build is slow)",
    )
    parser.add_argument(
        "--timeout", type=float, default=1800.0, help="wait this long for the job [s]"
    )
    parser.add_argument(
        "--stop-timeout", type=float, default=90.0, help="SIGKILL after this long [s]"
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the summary JSON here")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


def _diagnose(stack: Stack) -> None:
    doc = stack.control() or {}
    for name, c in sorted(doc.get("children", {}).items()):
        if c.get("state") not in ("ready", "exited"):
            print(f"--- {name} ({c.get('state')}), last lines of its log:", file=sys.stderr)
            print(stack.log_tail(name), file=sys.stderr)
    tail = ""
    try:
        tail = "\n".join(
            (stack.run_dir / "demo-supervisor.out").read_text(errors="replace").splitlines()[-10:]
        )
    except OSError:
        pass
    if tail:
        print(f"--- supervisor output:\n{tail}", file=sys.stderr)


# ----------------------------------------------------------------------------- command


def run(args: argparse.Namespace) -> int:
    import asyncio

    from services.cli.submit import submit_and_follow
    from services.client import (
        EXIT_OK,
        EXIT_REJECTED,
        EXIT_UNREACHABLE,
        load_spec,
        resolve_cell_name,
        wait_for_service,
        wait_planner_ready,
    )

    def say(line: str) -> None:
        if not args.quiet:
            print(f"demo: {line}", file=sys.stderr, flush=True)

    try:
        spec = load_spec(args.job)
        cell_name = resolve_cell_name(args.cell, None)
    except Exception as exc:
        print(f"multiflex demo: {exc}", file=sys.stderr)
        return EXIT_REJECTED
    run_dir = args.run_dir or (
        Path(".multiflex") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    )
    run_dir = run_dir.resolve()
    cell = args.cell
    if args.free_ports:
        try:
            cell = cell_with_free_ports(args.cell, run_dir / "cell.toml")
        except Exception as exc:
            print(f"multiflex demo: {exc}", file=sys.stderr)
            return EXIT_REJECTED
    stack = Stack(
        cell,
        run_dir,
        manifest=args.manifest,
        period_ms=args.period_ms,
        say=say,
        var_overrides=args.set,
    )
    code = EXIT_UNREACHABLE
    try:
        stack.start()
        ok, why = stack.wait_ready(args.startup_timeout)
        if not ok:
            print(f"multiflex demo: {why}", file=sys.stderr)
            _diagnose(stack)
            return EXIT_UNREACHABLE
        say("all processes ready; submitting the job")

        async def go() -> int:
            from services.common.bridge import Bridge

            async with Bridge.open(run_dir / "zenoh.json5") as bridge:
                if not await wait_for_service(bridge, cell_name, "planner", 30.0):
                    print(
                        "multiflex demo: the planner's liveliness token is not visible",
                        file=sys.stderr,
                    )
                    return EXIT_UNREACHABLE
                # submit once the roadmaps are loaded, so the latency figure is the planner's,
                # not the start-up's (a job submitted earlier is queued, not refused)
                if not await wait_planner_ready(bridge, cell_name, "planner", args.startup_timeout):
                    say("the planner did not report ready; submitting anyway (the job queues)")
                return await submit_and_follow(
                    bridge,
                    cell_name,
                    spec,
                    client_id="multiflex-demo",
                    wait=True,
                    timeout_s=args.timeout,
                    quiet=args.quiet,
                    out=args.out,
                )

        code = asyncio.run(go())
    except KeyboardInterrupt:
        code = 130
    finally:
        say("stopping the stack")
        status = stack.stop(args.stop_timeout)
        bad = stack.unclean_exits()
        say(
            f"supervisor exit status {status}"
            + (f"; unclean exits: {', '.join(bad)}" if bad else "; all processes exited cleanly")
        )
        if code == EXIT_OK and (status != 0 or bad):
            code = 1
    return code
