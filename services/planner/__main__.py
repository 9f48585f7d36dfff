"""``python -m services.planner --cell CELL.toml``: the non-real-time planner process.

Flags override single fields of :class:`~services.planner.service.PlannerServiceConfig`;
the cell file gives the rest (``[planner] cycle_ms``). SIGTERM / SIGINT stop it cleanly
(exit status 0); a second SIGINT forces exit (130). Exit status 2: bad configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from pathlib import Path

log = logging.getLogger("services.planner")

REPO = Path(__file__).resolve().parents[2]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.planner", description=__doc__.splitlines()[0]
    )
    p.add_argument("--cell", type=Path, required=True, help="cell TOML (deploy/cells/*.toml)")
    p.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="Zenoh JSON5 (default: deploy/zenoh/peer.json5)",
    )
    p.add_argument(
        "--name", default="planner", help="process name (liveliness token, telemetry key)"
    )
    p.add_argument(
        "--journal",
        type=Path,
        default=Path(".multiflex") / "journal.sqlite",
        help="job journal (SQLite, WAL mode; default .multiflex/journal.sqlite)",
    )
    p.add_argument(
        "--journal-sync",
        choices=("FULL", "NORMAL"),
        default="FULL",
        help="SQLite synchronous mode: FULL survives power loss, NORMAL only a process crash",
    )
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=REPO / ".cache" / "roadmaps",
        help="roadmap cache directory",
    )
    p.add_argument(
        "--cycle-ms", type=float, default=None, help="planning cycle [ms] (default: the cell's)"
    )
    p.add_argument("--status-hz", type=float, default=4.0, help="job status publication rate [Hz]")
    p.add_argument(
        "--max-job-s", type=float, default=3600.0, help="give a job up after this long [s]"
    )
    p.add_argument(
        "--nice",
        type=int,
        default=5,
        help="raise the process's nice value by this much (the non-RT planner yields the shared "
        "core to the controller emulators and the RT process's I/O threads; 0: unchanged)",
    )
    p.add_argument("--no-uvloop", action="store_true", help="use the default asyncio loop")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


async def _main(args: argparse.Namespace) -> int:
    from multiflex_core.cell import load_cell
    from multiflex_core.clock import MonotonicClock
    from services.common.bridge import Bridge
    from services.journal import AsyncJobJournal
    from services.planner.service import PlannerService, PlannerServiceConfig

    cell = load_cell(args.cell)
    cfg = PlannerServiceConfig(
        name=args.name,
        cycle_s=None if args.cycle_ms is None else args.cycle_ms / 1000.0,
        status_period_s=1.0 / args.status_hz,
        max_job_s=args.max_job_s,
    )
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    sigints = 0

    def on_sigint() -> None:
        nonlocal sigints
        sigints += 1
        if sigints >= 2:
            log.warning("second SIGINT: exiting now")
            os._exit(130)
        stop.set()

    loop.add_signal_handler(signal.SIGINT, on_sigint)
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    journal = await AsyncJobJournal.open(args.journal, synchronous=args.journal_sync)
    try:
        async with Bridge.open(args.zenoh_config) as bridge:
            service = PlannerService(
                cell, bridge, journal, MonotonicClock(), cfg, cache_dir=args.cache_dir
            )
            await service.run(stop)
    finally:
        await journal.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose == 0 else logging.DEBUG,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    from multiflex_core.errors import ConfigError, MultiflexError

    if args.nice > 0:
        try:  # before any thread exists (Zenoh's, the executors') so that all inherit it
            os.nice(args.nice)
        except OSError as exc:
            log.warning("cannot change the nice value: %s", exc)
    try:
        if args.no_uvloop:
            return asyncio.run(_main(args))
        import uvloop

        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            return runner.run(_main(args))
    except (ConfigError, FileNotFoundError, ValueError) as exc:
        log.error("configuration error: %s", exc)
        return 2
    except MultiflexError as exc:
        log.error("%s", exc)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
