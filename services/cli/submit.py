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
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.protocol.messages import JobStatus
    from services.common.bridge import Bridge

DEFAULT_RUN_DIR = Path(".multiflex") / "run"

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_REJECTED = 2
EXIT_UNREACHABLE = 3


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


# ----------------------------------------------------------------------------- helpers


def resolve_zenoh_config(zenoh_config: Path | None, run_dir: Path | None) -> Path | None:
    """The Zenoh config to use (None: the bridge's default)."""
    if zenoh_config is not None:
        return zenoh_config
    rd = run_dir if run_dir is not None else DEFAULT_RUN_DIR
    p = rd / "zenoh.json5"
    return p if p.is_file() else None


def resolve_cell_name(cell: Path | None, run_dir: Path | None) -> str:
    """The cell name from ``--cell`` or the run directory.

    Raises:
        ValueError: neither is usable.
    """
    if cell is not None:
        from deploy.supervisor import read_cell

        return read_cell(cell)[0]
    rd = run_dir if run_dir is not None else DEFAULT_RUN_DIR
    try:
        doc = json.loads((rd / "supervisor.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(
            f"no --cell given and no stack state in {rd} ({exc}); pass --cell CELL.toml"
        ) from exc
    name = doc.get("cell")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{rd}/supervisor.json names no cell; pass --cell CELL.toml")
    return name


def load_spec(path: Path) -> dict[str, Any]:
    """The job file as a map (TOML parsed; validation is the planner's)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the job file ({exc.strerror})") from exc
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc


async def wait_for_service(bridge: Bridge, cell: str, name: str, timeout_s: float) -> bool:
    """Whether the liveliness token of ``name`` appears within ``timeout_s``."""
    import asyncio

    from multiflex_core.protocol import keys

    key = keys.alive(cell, name)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    for _ in range(int(timeout_s / 0.25) + 2):
        if key in await bridge.alive_tokens(keys.alive_all(cell), timeout_s=1.0):
            return True
        if loop.time() >= deadline:
            break
        await asyncio.sleep(0.25)
    return False


async def wait_planner_ready(bridge: Bridge, cell: str, name: str, timeout_s: float) -> bool:
    """Whether the planner's telemetry reports its Global Planners loaded within ``timeout_s``."""
    import asyncio

    from multiflex_core.errors import ProtocolError
    from multiflex_core.protocol import keys
    from multiflex_core.protocol import messages as m

    sub = bridge.subscribe(keys.telemetry(cell, name), maxsize=16)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    try:
        for _ in range(int(timeout_s / 0.1) + 2):
            left = deadline - loop.time()
            if left <= 0:
                return False
            try:
                item = await asyncio.wait_for(sub.get(), timeout=min(left, 2.0))
            except TimeoutError:
                continue
            try:
                t = m.Telemetry.decode(item.payload)
            except ProtocolError:
                continue
            if t.counters.get("ready") == 1:
                return True
    finally:
        sub.undeclare()
    return False


async def submit_spec(
    bridge: Bridge, cell: str, payload: bytes, timeout_s: float = 60.0
) -> tuple[int, str]:
    """Send a JobSubmit payload. Returns ``(EXIT_OK, job_id)`` or ``(code, error text)``."""
    from multiflex_core.errors import ProtocolError
    from multiflex_core.protocol import keys
    from multiflex_core.protocol import messages as m

    replies = await bridge.get(keys.job_submit(cell), payload, timeout_s=timeout_s)
    if not replies:
        return (
            EXIT_UNREACHABLE,
            f"no planner answered on {keys.job_submit(cell)} within {timeout_s:g} s",
        )
    rep = replies[0]
    if rep.ok:
        try:
            return EXIT_OK, m.JobAccepted.decode(rep.payload).job_id
        except ProtocolError as exc:
            return EXIT_UNREACHABLE, f"unexpected reply: {exc}"
    try:
        rej = m.JobRejected.decode(rep.payload)
        where = ""
        if rej.task or rej.field:
            where = (
                f" [task '{rej.task}', field '{rej.field}']"
                if rej.task
                else f" [field '{rej.field}']"
            )
        return EXIT_REJECTED, f"job rejected: {rej.error}{where}"
    except ProtocolError:
        return EXIT_REJECTED, "job rejected: " + rep.payload.decode("utf-8", "replace")


async def query_status(
    bridge: Bridge, cell: str, job_id: str, timeout_s: float = 3.0
) -> JobStatus | None:
    """The planner's latest status of a job (None: no answer)."""
    from multiflex_core.errors import ProtocolError
    from multiflex_core.protocol import keys
    from multiflex_core.protocol import messages as m

    for rep in await bridge.get(keys.job_status(cell, job_id), timeout_s=timeout_s):
        if rep.ok:
            try:
                return m.JobStatus.decode(rep.payload)
            except ProtocolError:
                continue
    return None


async def follow_job(
    bridge: Bridge,
    cell: str,
    job_id: str,
    sub: Any,
    timeout_s: float,
    say: Callable[[str], None],
) -> JobStatus | None:
    """Follow a job's statuses (subscription + a query every 2 s) until it finishes.

    Args:
        sub: a subscription on ``keys.job_status_all(cell)`` made *before* the submit.
        say: where progress lines go.

    Returns:
        The final status, or None after ``timeout_s``.
    """
    import asyncio

    from multiflex_core.errors import ProtocolError
    from multiflex_core.protocol import messages as m

    loop = asyncio.get_running_loop()
    t0 = loop.time()
    seen: dict[str, m.TaskState] = {}
    last_state: m.JobState | None = None

    def show(st: m.JobStatus) -> bool:
        nonlocal last_state
        t = loop.time() - t0
        rank = {m.JobState.QUEUED: 0, m.JobState.RUNNING: 1}
        if last_state is not None and rank.get(st.state, 2) < rank.get(last_state, 2):
            return False  # an older status that arrived late (query reply vs publication)
        if st.state is not last_state:
            say(
                f"[{t:7.2f} s] job {job_id}: {st.state.value}"
                + (f" ({st.reason})" if st.reason else "")
            )
            last_state = st.state
        for tid, ts in st.tasks.items():
            if seen.get(tid) is not ts and not (ts is m.TaskState.PENDING and tid not in seen):
                done = sum(
                    1
                    for s in st.tasks.values()
                    if s in (m.TaskState.DONE, m.TaskState.SKIPPED, m.TaskState.FAILED)
                )
                say(
                    f"[{t:7.2f} s]   {tid:<16} {ts.value:<8} ({done}/{len(st.tasks)}, {100.0 * st.progress:5.1f} %)"
                )
            seen[tid] = ts
        return st.state.finished

    next_query = t0
    for _ in range(int(timeout_s / 0.05) + 100):
        now = loop.time()
        if now - t0 > timeout_s:
            return None
        if now >= next_query:
            next_query = now + 2.0
            st = await query_status(bridge, cell, job_id)
            if st is not None and show(st):
                return st
        try:
            item = await asyncio.wait_for(sub.get(), timeout=max(0.05, next_query - loop.time()))
        except TimeoutError:
            continue
        try:
            st = m.JobStatus.decode(item.payload)
        except ProtocolError:
            continue
        if st.job_id == job_id and show(st):
            return st
    return None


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
