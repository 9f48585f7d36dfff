"""``multiflex bench motion|deburr|safety`` — benchmarks that print side-by-side figures."""

from __future__ import annotations

import argparse
import os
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
    for name, text in (
        ("safety", "randomized safety + liveness campaign (reference and job episodes, timing faults, "
                   "core monitor and coal swept check)"),
        ("liveness", "the same campaign, liveness (job) episodes only unless --episodes is given"),
    ):
        s = sub.add_parser(name, help=text, description=text)
        s.add_argument("--episodes", type=int, default=2000 if name == "safety" else 0,
                       help="safety (reference) episodes (default %(default)s)")
        s.add_argument("--liveness", type=int, default=1000,
                       help="liveness (random job) episodes (default 1000)")
        s.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                       help="worker processes (default: 2)")
        s.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
        s.add_argument("--max-wall", type=float, default=None, metavar="S",
                       help="stop after S seconds of wall time and report the finished episodes (partial)")
        s.add_argument("--replay", default=None, metavar="EPISODE",
                       help="run one episode again (e.g. ref-tri-4ms-17, job-quad-16ms-3) and print its record")
        s.add_argument("--cache-dir", type=Path, default=_ROOT / ".cache" / "roadmaps")
        s.add_argument("--out-dir", type=Path, default=_ROOT / ".cache" / "campaign",
                       help="failing job episodes are written here as job TOML (default .cache/campaign)")
        s.add_argument("--json", action="store_true",
                       help="print one JSON object: episodes, violations (monitor / coal), min_clearance_m, "
                            "min_separation_m, standoffs_*, qp_fallbacks, stalled, completed, "
                            "failed_with_reason, wall_s, per_period, per_cell, failing (with replay commands)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    if args.bench in ("safety", "liveness"):
        from services.bench.safety import main as safety_main

        return safety_main(args)
    if args.bench == "deburr":
        from services.bench.deburr import main

        return main(args)
    from services.bench.motion import main as motion_main

    return motion_main(args)
