"""``multiflex bench motion|deburr`` — benchmarks that print side-by-side figures."""

from __future__ import annotations

import argparse
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[2]


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    m = sub.add_parser("motion", help="cycle compute, local QP vs reference, replanning vs RRTConnect")
    m.add_argument("--cell", type=Path, default=_ROOT / "deploy/cells/deburr.toml")
    m.add_argument("--queries", type=int, default=200, help="replanning queries (default 200)")
    m.add_argument("--cycles", type=int, default=5000, help="local-planner cycles timed (default 5000)")
    m.add_argument("--vertices", type=int, default=5000, help="roadmap size for the replanning bench")
    m.add_argument("--cache-dir", type=Path, default=_ROOT / ".cache" / "roadmaps")
    m.add_argument("--json", action="store_true", help="print one JSON object")
    d = sub.add_parser("deburr", help="Multi-FLEX vs single robot vs interlock vs the bound, over seeds")
    d.add_argument("--cell", type=Path, default=_ROOT / "deploy/cells/deburr.toml")
    d.add_argument("--job", type=Path, default=_ROOT / "deploy/jobs/deburr_6.toml")
    d.add_argument("--seeds", type=int, default=10, help="number of seeds (default 10)")
    d.add_argument("--period-ms", type=float, default=None)
    d.add_argument("--cache-dir", type=Path, default=_ROOT / ".cache" / "roadmaps")
    d.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.bench == "deburr":
        from services.bench.deburr import main

        return main(args)
    from services.bench.motion import main as motion_main

    return motion_main(args)
