"""``multiflex simulate CELL.toml JOB.toml`` — the whole cell in lockstep virtual time."""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("multiflex.simulate")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cell", type=Path, help="cell file (deploy/cells/*.toml)")
    p.add_argument("job", type=Path, help="job file (deploy/jobs/*.toml)")
    p.add_argument("--robots", default=None, help="comma-separated robots to run (default: all of the cell)")
    p.add_argument(
        "--baseline",
        choices=("single", "interlock"),
        default=None,
        help="run a baseline instead of Multi-FLEX: 'single' = one robot, offline-programmed "
        "non-reactive moves; 'interlock' = two robots with a mutex on the shared zone",
    )
    p.add_argument("--seed", type=int, default=0, help="varies part arrival times (default 0)")
    p.add_argument("--period-ms", type=float, default=None, help="local-planner period (default: the cell's)")
    p.add_argument("--planner-cycle-ms", type=float, default=None, help="planning cycle (default: the cell's)")
    p.add_argument("--max-time", type=float, default=1200.0, help="virtual-time limit [s] (default 1200)")
    p.add_argument("--arrival-jitter", type=float, default=3.0, help="part arrival jitter [s] (default 3)")
    p.add_argument("--servo-tau-ms", type=float, default=0.0, help="controller servo lag time constant [ms] (default 0)")
    p.add_argument(
        "--faults",
        default="none",
        metavar="SPEC",
        help="timing faults, drawn from --seed: 'delay=P×N,drop=P,miss=P×N,latency=N' (write x for ×): "
        "a state N periods old with probability P, a dropped state, 1..N missed loop periods, plans "
        "0..N periods late (default none; `multiflex bench safety` prints the spec of each episode)",
    )
    p.add_argument("--cache-dir", type=Path, default=None, help="roadmap cache (default: <repo>/.cache/roadmaps)")
    p.add_argument("--out", type=Path, default=None, help="write the summary JSON here (default: stdout)")
    p.add_argument("--timeline", type=Path, default=None, help="write the timeline as CSV here")
    p.add_argument("--series", type=Path, default=None, help="write the separation/clearance series as CSV here")
    p.add_argument("--record", type=Path, default=None, metavar="FILE.mcap", help="record plans, states, events, job status and telemetry into an MCAP file (services/recorder.py)")


def default_cache_dir() -> Path:
    return Path(__file__).resolve().parents[2] / ".cache" / "roadmaps"


def roadmap_progress(robot: str, done: int, total: int) -> None:
    """Progress line on stderr for roadmap builds."""
    if total <= 0:
        return
    end = "\n" if done >= total else "\r"
    sys.stderr.write(f"roadmap {robot}: {done}/{total} ({100.0 * done / total:5.1f} %){end}")
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    import time

    from multiflex_core.cell import CellInfoView, load_cell
    from multiflex_core.errors import MultiflexError
    from multiflex_core.sim import FaultConfig, SimConfig, Simulation
    from multiflex_core.tasks import load_job

    try:
        cell = load_cell(args.cell)
        job = load_job(args.job, CellInfoView(cell))
        robots = tuple(r.strip() for r in args.robots.split(",")) if args.robots else None
        if robots:
            for r in robots:
                cell.robot(r)
        cfg = SimConfig(
            seed=args.seed,
            mode=args.baseline or "multiflex",
            robots=robots,
            period_s=None if args.period_ms is None else args.period_ms / 1000.0,
            planner_cycle_s=None if args.planner_cycle_ms is None else args.planner_cycle_ms / 1000.0,
            max_time_s=args.max_time,
            arrival_jitter_s=args.arrival_jitter,
            servo_tau_s=args.servo_tau_ms / 1000.0,
            faults=FaultConfig.parse(args.faults),
            cache_dir=args.cache_dir or default_cache_dir(),
        )
        t0 = time.perf_counter()
        sim = Simulation(cell, job, cfg, progress=roadmap_progress)
        from services.recorder import SimRecorder

        recorder = SimRecorder(sim, args.record, {"cell_file": args.cell.resolve(), "job_file": args.job.resolve()})
        t1 = time.perf_counter()
        res = sim.run(probe=recorder)
        t2 = time.perf_counter()
    except MultiflexError as exc:
        log.error("%s", exc)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    s = res.summary
    s["wall_setup_s"] = round(t1 - t0, 3)
    s["wall_run_s"] = round(t2 - t1, 3)
    s["series"] = recorder.series()
    recorder.close(s)
    text = json.dumps(s, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
        print(
            f"{s['completed_tasks']}/{s['total_tasks']} tasks ({s['skipped_tasks']} skipped) in "
            f"{s['cycle_time_s']:.1f} s virtual, {s['wall_run_s']:.1f} s wall; "
            f"min separation {s['min_separation_m']} m, violations {s['clearance_violations']}, "
            f"waits {s['waits']}, deadlock {s['deadlock']} -> {args.out}",
            file=sys.stderr,
        )
    else:
        print(text)
    if args.timeline:
        args.timeline.parent.mkdir(parents=True, exist_ok=True)
        with args.timeline.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["robot", "task", "subtask", "type", "start_s", "end_s", "label", "bundle", "detail"])
            for e in s["timeline"]:
                w.writerow([e[k] for k in ("robot", "task", "subtask", "type", "start_s", "end_s", "label", "bundle", "detail")])
    if args.series:
        args.series.parent.mkdir(parents=True, exist_ok=True)
        with args.series.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "separation_m", "clearance_m"])
            w.writerows(res.separation_series)
    ok = s["completed_tasks"] + s["skipped_tasks"] == s["total_tasks"] and not s["deadlock"]
    return 0 if ok else 1
