"""``multiflex up CELL.toml``: start the whole stack under the process supervisor.

Runs in the foreground until Ctrl-C (SIGINT) or SIGTERM or ``multiflex down``, then
stops every process in reverse start order. A second Ctrl-C kills everything at once.
Logs and state go to the run directory (``--run-dir``, default ``.multiflex/run``).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cell", type=Path, help="the cell TOML (e.g. deploy/cells/deburr.toml)")
    parser.add_argument(
        "--manifest",
        type=Path,
        default=None,
        help="process manifest TOML (default: deploy/manifest.toml)",
    )
    parser.add_argument(
        "--run-dir", type=Path, default=None, help="logs, state, pid file (default: .multiflex/run)"
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="base Zenoh JSON5 (default: deploy/zenoh/peer.json5)",
    )
    parser.add_argument(
        "--port",
        type=int,
        default=None,
        help="Zenoh hub port on 127.0.0.1 (default: the config's connect port, 7447; 0 = any free)",
    )
    parser.add_argument(
        "--period-ms",
        type=float,
        default=None,
        help="local-planner period [ms] ({period_ms} in the manifest)",
    )
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="FILE.mcap",
        help="record every plan, state, event, job status and telemetry message into an MCAP file",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="VAR=VALUE",
        help="override a manifest [vars] entry (repeatable)",
    )


def run(args: argparse.Namespace) -> int:
    from deploy.supervisor import DEFAULT_RUN_DIR, run_supervisor
    from multiflex_core.errors import ConfigError

    overrides: dict[str, str] = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep or not name:
            print(f"multiflex up: --set expects VAR=VALUE, got {item!r}")
            return 2
        overrides[name] = value
    if args.period_ms is not None:
        if not args.period_ms > 0:
            print(f"multiflex up: --period-ms must be > 0, got {args.period_ms}")
            return 2
        overrides["period_ms"] = f"{args.period_ms:g}"
    if args.record is not None:
        overrides["record"] = str(args.record.resolve())
    run_dir = args.run_dir if args.run_dir is not None else DEFAULT_RUN_DIR
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(run_dir / "supervisor.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    sup_log = logging.getLogger("multiflex.supervisor")
    sup_log.addHandler(handler)
    if sup_log.getEffectiveLevel() > logging.INFO:
        sup_log.setLevel(logging.INFO)
    try:
        return run_supervisor(
            args.cell,
            manifest=args.manifest,
            run_dir=run_dir,
            zenoh_config=args.zenoh_config,
            port=args.port,
            var_overrides=overrides,
        )
    except ConfigError as exc:
        print(f"multiflex up: {exc}")
        return 2
    finally:
        sup_log.removeHandler(handler)
        handler.close()
