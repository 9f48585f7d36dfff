"""CI-size soak: ``multiflex soak`` for 60 s at 4 ms on the deburring cell, inside ``make test``.

The whole stack runs under the supervisor (controller emulators at SCHED_FIFO 70 with the
recording tap, the cell monitor, the planner, the RT local planner); the soak job
(reactive tours through the camera stations, crossing routes, a shared station) is submitted over Zenoh back to back for the whole
duration. Asserted — the functional invariants, which must hold on a loaded machine:

* 0 watchdog trips, 0 setpoints lost (sequence gaps) and 0 out of order at the
  controllers, 0 setpoints rejected by a joint / velocity / acceleration check, 0
  clearance violations seen by the independent cell monitor;
* every job submitted succeeded (and at least three ran), no process restarted, every
  process exited cleanly;
* RSS growth of every process ≤ 25 MiB (measured: < 1 MiB in 40–60 s).

Also (fast): the fixed-size histogram's quantiles against numpy, and the soak manifest
loads in the supervisor's own manifest loader.

Printed, never asserted: the RT loop's wake-lateness and compute percentiles, overruns,
the controllers' setpoint inter-arrival and jitter percentiles, plan latency.

Watchdog: 0.25 s (62 periods at 4 ms) instead of the controllers' default 3 periods. In
session 1 this VM's two cores were shared with other suites' RT stacks and the soak saw
host stalls of 0.1–0.2 s; with the emulators kept off the loop's CPU (``--cpus auto``) a
10-minute soak at 4 ms had no setpoint gap over 3 periods (max inter-arrival 9.8 ms), but
a shared CI machine gives no such promise. The invariant checked here is that the stream
is never *interrupted* for a quarter second (a dead or hung sender trips it); the
3-period watchdog itself is checked by ``tests/integration/test_faults.py`` (kill -9 of
the RT process: every controller in protective stop within 3 periods), and the figure a
3-period watchdog would have tripped on is printed (``gaps_over_3T``). The local
planner's controller-state timeout is set to the same 0.25 s. (The rejected setpoint
after a controller-lost reconnect that session 1 found is fixed: the loop reconnects in a
new session and takes over only at rest — ``tests/services/test_local_planner_service.py``.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(300)

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
PERIOD_MS = 4.0
DURATION_S = 60.0
WATCHDOG_S = 0.25
RSS_LIMIT_MB = 25.0


def test_histogram_is_fixed_size_and_accurate() -> None:
    import numpy as np

    from multiflex_core.histogram import Histogram as HdrHistogram

    rng = np.random.default_rng(5)
    x = np.concatenate([rng.lognormal(np.log(4e-3), 0.05, 50_000), rng.exponential(2e-4, 5_000)])
    h = HdrHistogram()
    size = len(h.counts)
    for v in x:
        h.add(float(v))
    assert len(h.counts) == size and h.n == x.size
    for p in (0.5, 0.99, 0.999):
        ref = float(np.quantile(x, p))
        got = h.quantile_s(p)
        assert (
            ref <= got * (1 + 1e-9) and got <= ref * (1 + 2 ** -(h.sub_bits - 1)) + 1e-9
        )  # one bucket
    assert h.max_ns == int(x.max() * 1e9)
    g = HdrHistogram.from_dict(json.loads(json.dumps(h.to_dict())))
    assert g.counts == h.counts and g.quantiles_s((0.5, 0.999)) == h.quantiles_s((0.5, 0.999))
    g.merge(h)
    assert g.n == 2 * h.n and g.quantile_s(0.5) == h.quantile_s(0.5)
    # values above a threshold (the "would trip a 3-period watchdog" count), to one bucket
    for thr in (4.2e-3, 4.5e-3, 1e-4):
        exact = int(np.sum(x > thr))
        slack = int(np.sum((x > thr / (1 + 2 ** -(h.sub_bits - 1))) & (x <= thr)))
        got = h.count_above_s(thr)
        assert exact - int(np.sum((x > thr) & (x < thr * (1 + 2 ** -(h.sub_bits - 1))))) <= got
        assert got <= exact + slack
    assert h.count_above_s(x.max() * 2) == 0 and h.count_above_s(0.0) == h.n


def test_soak_manifest_loads_in_the_supervisor(tmp_path: Path) -> None:
    from deploy.supervisor import load_manifest
    from services.soak.manifest import ManifestOptions, build_manifest, dumps_toml

    opts = ManifestOptions(robots=("r1", "r2"), watchdog_periods=7, emu_rt_priority=70,
                           emu_extra={"r2": ["--loss", "0.05"]}, lp_extra=("--auto-reset",))  # fmt: skip
    p = tmp_path / "m.toml"
    p.write_text(dumps_toml(build_manifest(opts)))
    vals = {"python": sys.executable, "cell": str(CELL), "cell_name": "deburr", "zenoh_config": "z.json5",
            "port": "0", "run_dir": str(tmp_path)}  # fmt: skip
    man = load_manifest(p, vals, ("r1", "r2"))
    by = {s.name: s for s in man.processes}
    order = [s.name for s in man.processes]
    assert order.index("planner") < order.index("planner_ready") < order.index("local_planner")
    assert "services.soak.emu" in by["emu_r1"].argv and "--loss" in by["emu_r2"].argv
    argv = list(by["emu_r1"].argv)
    last = (
        len(argv) - 1 - argv[::-1].index("--watchdog-periods")
    )  # the soak's (argparse: last wins)
    assert "--loss" not in argv and argv[last + 1] == "7"
    assert "--auto-reset" in by["local_planner"].argv and by["planner_ready"].ready == "exit"
    no_planner = build_manifest(ManifestOptions(robots=("r1", "r2"), with_planner=False))
    assert all(
        "planner" not in str(e["name"]) or e["name"] == "local_planner"
        for e in no_planner["process"]
    )


@pytest.mark.soak
@pytest.mark.integration
def test_soak_60s_at_4ms_holds_the_functional_invariants(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    watchdog = int(round(WATCHDOG_S / (PERIOD_MS * 1e-3)))
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    res = subprocess.run(
        [sys.executable, "-m", "services.cli", "soak", str(CELL), "--duration", f"{DURATION_S:g}",
         "--period-ms", f"{PERIOD_MS:g}", "--out", str(out), "--json", "--drive", "jobs",
         "--watchdog-periods", str(watchdog), "--state-timeout-ms", f"{WATCHDOG_S * 1e3:g}", "--auto-reset", "--rss-limit-mb", f"{RSS_LIMIT_MB:g}",
         "--profile-cycles", "1000"],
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
        f"jobs {fig['jobs_completed']}; RSS growth {fig['rss_growth_mb']} MiB; load {s['load_avg_end']}; "
        f"stage p99 kin+dist {fig['kin_dist_p99_us']} traj {fig['traj_p99_us']} qp {fig['qp_p99_us']} "
        f"io {fig['io_p99_us']} µs; setpoint gaps > 3T {fig['gaps_over_3T']}"
    )
    why = f"\n{res.stderr[-3000:]}"
    assert fig["drive"] == "jobs", why
    assert fig["watchdog_trips"] == 0, why
    assert fig["seq_gaps"] == 0 and fig["late_setpoints"] == 0, why  # no setpoint lost
    assert fig["rejected_limit"] == 0, why  # no limit violation at the controllers
    assert fig["clearance_violations"] == 0, (s["min_clearance_m"], why)  # the cell monitor
    assert s["controller_counters"]["accepted"] > 0.9 * 2 * DURATION_S / (PERIOD_MS * 1e-3)
    assert fig["jobs_completed"] >= 3 and fig["jobs_failed"] == 0, why
    assert not s["submit_errors"], why
    assert fig["restarts"] == 0 and s["unclean_exits"] == [] and s["stack_exit_status"] == 0, why
    assert fig["rss_growth_mb"] is not None and fig["rss_growth_mb"] <= RSS_LIMIT_MB, s[
        "rss_by_process"
    ]
    assert fig["invariants_ok"] is True and res.returncode == 0, why
    # the RT thread timed the local planner's own stages every cycle (parts of `update`)
    for st in ("kin_dist", "traj", "qp"):
        assert s["stage_us"][st]["n"] == s["stage_us"]["update"]["n"] == fig["cycles"], st
        assert 0 < fig[f"{st}_p99_us"] <= s["stage_us"]["update"]["max"], st
    assert fig["watchdog_periods"] == watchdog and fig["gaps_over_3T"] is not None
    for name in ("jitter.png", "lateness.png", "rss.png"):
        assert (out / name).stat().st_size > 10_000
