"""The whole stack as real processes under the supervisor, on loopback.

``multiflex up`` (roadmap step, two controller emulators, the cell monitor, the RT local
planner, the planner) on a free Zenoh hub port with the controllers on free UDP ports;
then, against it: malformed / cyclic / NaN jobs get error replies, ``deburr_2`` runs to
completion through ``multiflex submit --wait``, ``multiflex status`` reports it, the
monitor's minimum separation is at least ``d_eq − μ``, the cycle time is within 10 % of
``multiflex simulate`` on the same job, and everything exits cleanly (status 0).

The emulators' watchdog is relaxed from 3 to 250 periods (1 s) here: this host is a shared
2-core VM on which other test suites run at the same time, and a 12 ms watchdog trips
under that load (a protective stop then fails the job). Real-time behaviour is the
soak tests' subject; this test checks the stack's function.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest

from multiflex_core.cell import load_cell
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(900)]

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
JOB = REPO / "deploy" / "jobs" / "deburr_2.toml"
WATCHDOG_PERIODS = 250

if not (REPO / "services" / "local_planner" / "__main__.py").is_file():
    pytest.skip("services/local_planner is not there yet", allow_module_level=True)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


def _cli(*args: str, timeout: float = 600.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _manifest(dst: Path) -> Path:
    text = (REPO / "deploy" / "manifest.toml").read_text()
    old = '"--period-ms", "{period_ms}"]\norder = 10'
    if old not in text:  # the manifest changed shape: use it as it is
        return REPO / "deploy" / "manifest.toml"
    text = text.replace(
        old,
        f'"--period-ms", "{{period_ms}}", "--watchdog-periods", "{WATCHDOG_PERIODS}"]\norder = 10',
    )
    dst.write_text(text)
    return dst


@pytest.fixture(scope="module")
def sim_summary(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``multiflex simulate`` on deburr_2 — before the stack starts (it needs a core)."""
    out = tmp_path_factory.mktemp("sim") / "sim.json"
    res = _cli("simulate", str(CELL), str(JOB), "--out", str(out), timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, sim_summary: dict[str, Any]) -> Iterator[Any]:
    from services.stack import Stack, cell_with_free_ports

    d = tmp_path_factory.mktemp("stack")
    run_dir = d / "run"
    cell = cell_with_free_ports(CELL, run_dir / "cell.toml")
    st = Stack(cell, run_dir, manifest=_manifest(d / "manifest.toml"))
    st.start()
    try:
        ok, why = st.wait_ready(600.0)
        if not ok:
            logs = "\n".join(
                f"--- {n}\n{st.log_tail(n, 20)}"
                for n in ("roadmap", "emu_r1", "monitor", "local_planner", "planner")
            )
            pytest.fail(f"stack did not start: {why}\n{logs}")
        yield st
    finally:
        st.stop(90.0)


def _zcfg(stack: Any) -> Path:
    return stack.run_dir / "zenoh.json5"


async def _submit_raw(stack: Any, payload: bytes) -> Any:
    from services.client import wait_for_service
    from services.common.bridge import Bridge

    async with Bridge.open(_zcfg(stack)) as bridge:
        assert await wait_for_service(bridge, "deburr", "planner", 30.0)
        replies = await bridge.get(keys.job_submit("deburr"), payload, timeout_s=60.0)
    assert len(replies) == 1
    return replies[0]


def test_bad_jobs_get_error_replies(stack: Any) -> None:
    rep = asyncio.run(_submit_raw(stack, b"\x00\xff not msgpack"))
    assert not rep.ok and "MessagePack" in m.JobRejected.decode(rep.payload).error
    cyc = {
        "tasks": [
            {"id": "a", "depends_on": ["b"], "subtasks": [{"type": "Idle", "duration_s": 1.0}]},
            {"id": "b", "depends_on": ["a"], "subtasks": [{"type": "Idle", "duration_s": 1.0}]},
        ]
    }
    rep = asyncio.run(_submit_raw(stack, m.JobSubmit(cyc).encode()))
    rej = m.JobRejected.decode(rep.payload)
    assert not rep.ok and "dependency cycle" in rej.error and rej.field == "depends_on"
    nan = {"tasks": [{"id": "t", "subtasks": [{"type": "Idle", "duration_s": math.nan}]}]}
    rep = asyncio.run(
        _submit_raw(stack, msgpack.packb({"_type": "JobSubmit", "_v": 1, "spec": nan}))
    )
    rej = m.JobRejected.decode(rep.payload)
    assert not rep.ok and "not finite" in rej.error and "duration_s" in rej.error
    # the command line reports a rejection with exit status 2
    bad = stack.run_dir / "bad.toml"
    bad.write_text(
        '[[tasks]]\nid = "x"\nsubtasks = [{ type = "RM", goal = { station = "nowhere" } }]\n'
    )
    res = _cli(
        "submit", str(bad), "--run-dir", str(stack.run_dir), "--cell", str(stack.cell), timeout=120
    )
    assert res.returncode == 2, res.stderr
    assert "nowhere" in res.stderr and "task 'x'" in res.stderr


def test_deburr_2_runs_on_the_stack_like_in_simulation(
    stack: Any, sim_summary: dict[str, Any]
) -> None:
    out = stack.run_dir / "summary.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "submit", str(JOB), "--wait", "--run-dir", str(stack.run_dir),
         "--cell", str(stack.cell), "--out", str(out), "--timeout", "600"],
        cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        # while it runs: `multiflex status` sees every process, both robots and the job
        status = None
        for _ in range(20):
            res = _cli(
                "status",
                "--run-dir",
                str(stack.run_dir),
                "--cell",
                str(stack.cell),
                "--json",
                timeout=60,
            )
            assert res.returncode == 0, res.stderr
            status = json.loads(res.stdout)
            if status["jobs"] and any(j["state"] == "running" for j in status["jobs"]):
                break
        assert status is not None
        assert {"planner", "local_planner", "monitor"} <= set(status["alive"])  # Zenoh tokens
        children = status["supervisor"]["children"]  # the emulators speak UDP only
        assert all(children[n]["state"] == "ready" for n in ("emu_r1", "emu_r2", "planner"))
        assert set(status["robots"]) == {"r1", "r2"}
        assert "planner" in status["telemetry"] and "local_planner" in status["telemetry"]
        stdout, stderr = proc.communicate(timeout=700)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, stderr[-4000:]
    assert stdout.splitlines()[0].startswith("job j")
    assert "pick_1" in stderr and "succeeded" in stderr
    s = json.loads(out.read_text())
    cell = load_cell(CELL)
    lp = cell.local_planner
    required = float(lp["d_eq"]) - float(lp["mu"])
    assert s["completed_tasks"] == sim_summary["completed_tasks"] == 10
    assert s["skipped_tasks"] == 2 and s["deadlock"] is False
    assert s["min_separation_m"] is not None and s["min_separation_m"] >= required
    assert s["monitor_messages"] > 10
    assert s["setpoint_latency_ms"] is not None and s["setpoint_latency_ms"] > 0
    for k in (
        "min_clearance_m",
        "clearance_violations",
        "waits",
        "qp_failures",
        "per_robot",
        "timeline",
    ):
        assert k in s
    ratio = s["cycle_time_s"] / sim_summary["cycle_time_s"]
    print(f"cycle time: stack {s['cycle_time_s']} s, simulation {sim_summary['cycle_time_s']} s "
          f"(ratio {ratio:.3f}); setpoint latency {s['setpoint_latency_ms']} ms; "
          f"min separation {s['min_separation_m']} m")  # fmt: skip
    assert abs(ratio - 1.0) <= 0.10


def test_stack_stops_cleanly(stack: Any) -> None:
    status = stack.stop(90.0)
    assert status == 0
    assert stack.unclean_exits() == []
    for pid in stack.child_pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        raise AssertionError(f"process {pid} still running after the stack stopped")
