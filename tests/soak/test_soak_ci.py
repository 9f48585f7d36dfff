"""CI-size soak: ``multiflex soak`` for 60 s at 4 ms on the deburring cell, inside ``make test``.

The whole stack runs under the supervisor (controller emulators at SCHED_FIFO 70 with the
recording tap, the cell monitor, the planner, the RT local planner); the soak job
(reactive tours and a shared station) is submitted over Zenoh back to back for the whole
duration. Asserted — the functional invariants, which must hold on a loaded machine:

* 0 watchdog trips, 0 setpoints lost (sequence gaps) and 0 out of order at the
  controllers, 0 setpoints rejected by a joint / velocity / acceleration check;
* every job submitted succeeded (and at least three ran), no process restarted, every
  process exited cleanly;
* RSS growth of every process ≤ 25 MiB (measured: < 1 MiB in 40–60 s).

Printed, never asserted: the RT loop's wake-lateness and compute percentiles, overruns,
the controllers' setpoint inter-arrival and jitter percentiles, plan latency.

Watchdog: 1 s (250 periods at 4 ms) instead of the controllers' default 3 periods. This
VM has two cores that other test suites share, including their own RT stacks (a second
SCHED_FIFO 80 loop on the same core): with 3 periods (12 ms) the soak measured 2–22
watchdog trips in 30–40 s, from stalls of the loop and of the emulators of 0.1–0.2 s
(inter-arrival max 202 ms), with no setpoint lost. The invariant checked here is that
the stream is never *interrupted* (a dead or hung sender trips a 1 s watchdog too); the
3-period watchdog itself is checked by ``tests/integration/test_faults.py`` (kill -9 of
the RT process: every controller in protective stop within 3 periods). Jitter figures are
printed for the record.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.soak, pytest.mark.integration, pytest.mark.timeout(300)]

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
PERIOD_MS = 4.0
DURATION_S = 60.0
WATCHDOG_S = 1.0
RSS_LIMIT_MB = 25.0


def test_soak_60s_at_4ms_holds_the_functional_invariants(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    watchdog = int(round(WATCHDOG_S / (PERIOD_MS * 1e-3)))
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    res = subprocess.run(
        [sys.executable, "-m", "services.cli", "soak", str(CELL), "--duration", f"{DURATION_S:g}",
         "--period-ms", f"{PERIOD_MS:g}", "--out", str(out), "--json", "--drive", "jobs",
         "--watchdog-periods", str(watchdog), "--auto-reset", "--rss-limit-mb", f"{RSS_LIMIT_MB:g}"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=280,
    )  # fmt: skip
    assert res.returncode in (0, 1), (
        f"soak did not run (status {res.returncode}):\n{res.stderr[-4000:]}"
    )
    fig = json.loads(res.stdout.strip().splitlines()[-1])
    report = json.loads((out / "report.json").read_text())
    s = report["summary"]
    print(
        f"\nsoak {fig['duration_s']} s at {fig['period_ms']} ms, {fig['cycles']} cycles: wake lateness "
        f"p50 {fig['wake_p50_us']} p99 {fig['wake_p99_us']} p99.9 {fig['wake_p999_us']} max "
        f"{fig['wake_max_us']} µs; compute p50 {fig['compute_p50_us']} p99 {fig['compute_p99_us']} "
        f"max {fig['compute_max_us']} µs; overruns {fig['overruns']}; setpoint inter-arrival p50 "
        f"{fig['setpoint_interarrival_p50_us']} p99.9 {fig['setpoint_interarrival_p999_us']} max "
        f"{fig['setpoint_interarrival_max_us']} µs, jitter p99.9 {fig['setpoint_jitter_p999_us']} µs; "
        f"plan latency p50 {fig['plan_latency_p50_us']} p99 {fig['plan_latency_p99_us']} µs; "
        f"jobs {fig['jobs_completed']}; RSS growth {fig['rss_growth_mb']} MiB; load {s['load_avg_end']}"
    )
    why = f"\n{res.stderr[-3000:]}"
    assert fig["drive"] == "jobs", why
    assert fig["watchdog_trips"] == 0, why
    assert fig["seq_gaps"] == 0 and fig["late_setpoints"] == 0, why  # no setpoint lost
    assert fig["rejected_limit"] == 0, why  # no limit violation at the controllers
    assert s["controller_counters"]["accepted"] > 0.9 * 2 * DURATION_S / (PERIOD_MS * 1e-3)
    assert fig["jobs_completed"] >= 3 and fig["jobs_failed"] == 0, why
    assert not s["submit_errors"], why
    assert fig["restarts"] == 0 and s["unclean_exits"] == [] and s["stack_exit_status"] == 0, why
    assert fig["rss_growth_mb"] is not None and fig["rss_growth_mb"] <= RSS_LIMIT_MB, s[
        "rss_by_process"
    ]
    assert fig["invariants_ok"] is True and res.returncode == 0, why
    for name in ("jitter.png", "lateness.png", "rss.png"):
        assert (out / name).stat().st_size > 10_000
