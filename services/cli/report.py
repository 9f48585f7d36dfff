"""``multiflex report RUN… [--out DIR]``: PNG plots and one HTML page of past runs.

RUN is a simulation / job summary JSON (``multiflex simulate --out``), a bench result
(``multiflex bench deburr --json``), a soak report, or an MCAP recording
(``--record``); several may be given (e.g. a summary and a bench result). See
:mod:`services.report`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "runs",
        nargs="+",
        type=Path,
        metavar="RUN",
        help="summary / bench / soak JSON or a .mcap recording",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("report"), help="output directory (default: ./report)"
    )


def run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from services.report import ReportInputError, build_report

    try:
        rep = build_report(args.runs, args.out)
    except ReportInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for p in rep.plots:
        print(f"{p.path}: {p.title}", file=sys.stderr)
    print(rep.index)
    return 0
