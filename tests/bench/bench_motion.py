"""Benchmark: local-planner cycle, local QP vs quadprog, roadmap replanning vs OMPL RRTConnect.

A thin runner around :mod:`services.bench.motion` (the same code as ``multiflex bench motion``);
see that module's docstring for what is measured and how. Prints a table, or one JSON object
with ``--json``. Never fails on absolute times.

The roadmap (``--vertices``, default 5000) is built once and cached under ``--cache-dir``
(about 25 s on a 2-core machine, progress on stderr). A default run takes 2–4 min there,
most of it RRTConnect (``pip install ompl`` — the ``bench`` extra; without it the RRTConnect
figures are null and a note says why).

Run: ``python tests/bench/bench_motion.py [--json] [--queries N] [--cycles N] [--vertices N]
[--seed S] [--rrt-time-s T] [--no-rrt]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.bench.motion import main

ROOT = Path(__file__).resolve().parents[2]


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cell", type=Path, default=ROOT / "deploy/cells/deburr.toml")
    p.add_argument("--queries", type=int, default=200, help="replanning queries (default 200)")
    p.add_argument(
        "--cycles", type=int, default=5000, help="local-planner cycles timed (default 5000)"
    )
    p.add_argument("--vertices", type=int, default=5000, help="roadmap size (default 5000)")
    p.add_argument("--cache-dir", type=Path, default=ROOT / ".cache" / "roadmaps")
    p.add_argument("--seed", type=int, default=0, help="query seed (default 0)")
    p.add_argument(
        "--rrt-time-s", type=float, default=1.0, help="RRTConnect time limit per query [s]"
    )
    p.add_argument("--inflate-m", type=float, default=0.03, help="inflation of the other robot [m]")
    p.add_argument("--no-rrt", action="store_true", help="skip the RRTConnect comparison")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p.parse_args(argv)


if __name__ == "__main__":
    sys.exit(main(parse()))
