"""``multiflex down``: stop a stack started with ``multiflex up``.

Sends SIGTERM to the supervisor whose pid is recorded in the run directory (after
checking that pid is still the same process) and waits for its ordered shutdown.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="the run directory of `up` (default: .multiflex/run)",
    )
    parser.add_argument(
        "--timeout", type=float, default=60.0, help="how long to wait for the shutdown [s]"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="SIGKILL the supervisor if it has not stopped after --timeout",
    )


def run(args: argparse.Namespace) -> int:
    from deploy.supervisor import DEFAULT_RUN_DIR, stop_supervisor

    run_dir = args.run_dir if args.run_dir is not None else DEFAULT_RUN_DIR
    status, message = stop_supervisor(run_dir, timeout_s=args.timeout, force=args.force)
    print(f"multiflex down: {message}")
    return status
