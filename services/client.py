"""The job client: submit a job to a running stack over Zenoh, follow it, ask its status.

The library behind ``multiflex submit`` / ``status`` / ``demo``, the soak and the
integration tests (the command line itself is :mod:`services.cli.submit`): where the
stack is (:func:`resolve_zenoh_config`, :func:`resolve_cell_name`), whether a service is
up (:func:`wait_for_service`: its liveliness token; :func:`wait_planner_ready`: the
planner's telemetry reports its Global Planners loaded), :func:`submit_spec` (the
``jobs/submit`` query), :func:`query_status` and :func:`follow_job` (statuses until the
job ends).

Where the stack is: an explicit Zenoh config if given, else the ``zenoh.json5`` the
supervisor wrote in the run directory (default ``.multiflex/run``), else the bridge's
default (``deploy/zenoh/peer.json5``). The cell name comes from a cell TOML, else the run
directory's ``supervisor.json``.

Results are exit-status-like codes (the ``multiflex submit`` ones): :data:`EXIT_OK`,
:data:`EXIT_FAILED` (the job failed), :data:`EXIT_REJECTED` (rejected / invalid file),
:data:`EXIT_UNREACHABLE` (no planner answered / timeout).
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.protocol.messages import JobStatus
    from services.common.bridge import Bridge

__all__ = [
    "DEFAULT_RUN_DIR",
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_REJECTED",
    "EXIT_UNREACHABLE",
    "follow_job",
    "load_spec",
    "query_status",
    "resolve_cell_name",
    "resolve_zenoh_config",
    "submit_spec",
    "wait_for_service",
    "wait_planner_ready",
]

DEFAULT_RUN_DIR = Path(".multiflex") / "run"

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_REJECTED = 2
EXIT_UNREACHABLE = 3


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
        from multiflex_core.cell import load_cell
        from multiflex_core.errors import ConfigError

        try:
            return load_cell(cell).name
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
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
