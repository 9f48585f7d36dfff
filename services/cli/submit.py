"""``multiflex submit JOB.toml [--wait]``: submit a job to a running stack over Zenoh.

Prints the job id; with ``--wait`` it follows the job — one line per task transition on
stderr — and prints the final summary as JSON on stdout: the fields of ``multiflex
simulate`` plus ``setpoint_latency_ms`` (submit → the local planner streaming the first
plan) and the monitor's measured clearance.

Where the stack is: ``--zenoh-config`` if given, else the ``zenoh.json5`` the
supervisor wrote in ``--run-dir`` (default ``.multiflex/run``), else
``deploy/zenoh/peer.json5``. The cell name comes from ``--cell`` (a cell TOML), else the
run directory's ``supervisor.json``.

Exit status: 0 accepted (and, with ``--wait``, succeeded); 1 the job failed; 2 the job
was rejected or the file is invalid; 3 no planner answered / ``--timeout``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.client import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_REJECTED,
    EXIT_UNREACHABLE,
    follow_job,
    load_spec,
    resolve_cell_name,
    resolve_zenoh_config,
    submit_spec,
    wait_for_service,
)

if TYPE_CHECKING:  # pragma: no cover
    from services.common.bridge import Bridge


def add_common(parser: argparse.ArgumentParser) -> None:
    """Flags that say where the stack is (shared by submit / status)."""
    parser.add_argument("--cell", type=Path, default=None, help="cell TOML (for the cell name)")
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="run directory of `multiflex up` (default: .multiflex/run)",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, default=None, help="Zenoh JSON5 (default: the run dir's)"
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("job", type=Path, help="job TOML (deploy/jobs/*.toml)")
    parser.add_argument("--wait", action="store_true", help="follow the job and print its summary")
    add_common(parser)
    parser.add_argument(
        "--timeout", type=float, default=3600.0, help="give up waiting after this long [s]"
    )
    parser.add_argument(
        "--connect-timeout", type=float, default=30.0, help="wait this long for the planner [s]"
    )
    parser.add_argument("--client-id", default="multiflex-cli", help="who submits (journal)")
    parser.add_argument("--out", type=Path, default=None, help="also write the summary JSON here")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


# ----------------------------------------------------------------------------- output


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as JSON, one timeline entry per line (still valid JSON)."""
    body = {k: v for k, v in summary.items() if k != "timeline"}
    text = json.dumps(body, indent=2)
    timeline = summary.get("timeline")
    if timeline is None:
        return text
    rows = ",\n".join("    " + json.dumps(e) for e in timeline)
    tl = '  "timeline": [\n' + rows + "\n  ]" if timeline else '  "timeline": []'
    return text[:-2] + ",\n" + tl + "\n}"


def headline(summary: dict[str, Any]) -> str:
    """One human line of the key figures."""
    g = summary.get
    return (
        f"{g('completed_tasks')}/{g('total_tasks')} tasks ({g('skipped_tasks')} skipped) in "
        f"{g('cycle_time_s')} s; min separation {g('min_separation_m')} m, min clearance "
        f"{g('min_clearance_m')} m, violations {g('clearance_violations')}, waits {g('waits')}, "
        f"deadlock {g('deadlock')}, setpoint latency {g('setpoint_latency_ms')} ms"
    )


async def submit_and_follow(
    bridge: Bridge,
    cell: str,
    spec: dict[str, Any],
    *,
    client_id: str,
    wait: bool,
    timeout_s: float,
    quiet: bool = False,
    out: Path | None = None,
) -> int:
    """Submit ``spec`` and (optionally) follow it; prints as the command does."""
    from multiflex_core.errors import ProtocolError
    from multiflex_core.protocol import keys
    from multiflex_core.protocol import messages as m

    def say(line: str) -> None:
        if not quiet:
            print(line, file=sys.stderr, flush=True)

    try:
        payload = m.JobSubmit(spec, client_id).encode()
    except ProtocolError as exc:
        print(f"multiflex submit: the job cannot be sent: {exc}", file=sys.stderr)
        return EXIT_REJECTED
    sub = bridge.subscribe(keys.job_status_all(cell), maxsize=4096)
    try:
        code, text = await submit_spec(bridge, cell, payload)
        if code != EXIT_OK:
            print(f"multiflex submit: {text}", file=sys.stderr)
            return code
        job_id = text
        print(f"job {job_id}", flush=True)
        if not wait:
            return EXIT_OK
        final = await follow_job(bridge, cell, job_id, sub, timeout_s, say)
    finally:
        sub.undeclare()
    if final is None:
        print(f"multiflex submit: job {job_id} not finished after {timeout_s:g} s", file=sys.stderr)
        return EXIT_UNREACHABLE
    summary = final.summary or {}
    text = format_summary(summary)
    print(text, flush=True)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(summary, indent=2) + "\n")
    say(f"job {job_id} {final.state.value}: {headline(summary)}")
    if final.state is not m.JobState.SUCCEEDED:
        print(
            f"multiflex submit: job {job_id} {final.state.value}: {final.reason}", file=sys.stderr
        )
        return EXIT_FAILED
    return EXIT_OK


# ----------------------------------------------------------------------------- command


def run(args: argparse.Namespace) -> int:
    import asyncio

    try:
        cell = resolve_cell_name(args.cell, args.run_dir)
        spec = load_spec(args.job)
    except ValueError as exc:
        print(f"multiflex submit: {exc}", file=sys.stderr)
        return EXIT_REJECTED
    zcfg = resolve_zenoh_config(args.zenoh_config, args.run_dir)

    async def main() -> int:
        from services.common.bridge import Bridge

        async with Bridge.open(zcfg) as bridge:
            if not await wait_for_service(bridge, cell, "planner", args.connect_timeout):
                print(
                    f"multiflex submit: no planner of cell '{cell}' is alive "
                    f"(is `multiflex up` running?)",
                    file=sys.stderr,
                )
                return EXIT_UNREACHABLE
            return await submit_and_follow(
                bridge,
                cell,
                spec,
                client_id=args.client_id,
                wait=args.wait,
                timeout_s=args.timeout,
                quiet=args.quiet,
                out=args.out,
            )

    return asyncio.run(main())
