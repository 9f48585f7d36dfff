"""``multiflex`` — command-line entry point (dispatches to ``services.cli.<command>``)."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

# name -> (module, one-line help). Modules are imported lazily.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("services.cli.simulate", "run a job on a cell in virtual time (lockstep simulation)"),
    "roadmap": ("services.cli.roadmap", "build / inspect the per-robot dynamic roadmaps of a cell"),
    "bench": ("services.cli.bench", "benchmarks that print side-by-side figures"),
    "up": ("services.cli.up", "start the whole stack (supervisor) for a cell"),
    "down": ("services.cli.down", "stop a stack started with `multiflex up`"),
    "submit": ("services.cli.submit", "submit a job over Zenoh and follow it"),
    "status": ("services.cli.status", "robots, sub-tasks, waits, loop statistics, process health"),
    "demo": ("services.cli.demo", "start the stack, run a job end to end, print the summary, stop"),
    "soak": ("services.cli.soak", "real-time soak test with a loop-jitter report"),
    "report": ("services.cli.report", "PNG plots + an HTML page from summaries, bench / soak results, recordings"),
    "replay": ("services.cli.replay", "publish an MCAP recording again over Zenoh (recorded or scaled speed)"),
    "view": ("services.cli.view", "live 3D view of the cell in the browser (Zenoh state or a recording)"),
}


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (mod, text) in COMMANDS.items():
        if importlib.util.find_spec(mod) is not None:
            out[name] = (mod, text)
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="multiflex",
        description="multiflex: task allocation, motion coordination and reactive motion "
        "planning for multi-robot workcells.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, text) in _available().items():
        p = sub.add_parser(name, help=text, description=text)
        importlib.import_module(mod).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Build only the subparser that is called when we can tell which one it is.
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose + 1, 2),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not args.command:
        parser.print_help()
        return 2
    mod = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(mod.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
