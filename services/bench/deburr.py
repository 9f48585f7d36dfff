"""``multiflex bench deburr`` — Multi-FLEX vs single robot vs interlock vs the bound.

For each seed (part-arrival variation) the same job runs three times in the lockstep
simulation: Multi-FLEX with every robot, the single-robot offline-programmed baseline,
and the two-robot mutex-interlock baseline. Roadmaps are loaded once and shared by all
runs. Medians over seeds are reported.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any


def run_bench(
    cell_path: Path,
    job_path: Path,
    seeds: int,
    cache_dir: Path,
    period_s: float | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    from multiflex_core.cell import CellInfoView, load_cell
    from multiflex_core.job_file import load_job
    from multiflex_core.sim import SimConfig, Simulation, build_global_planners, makespan_bound

    cell = load_cell(cell_path)
    job = load_job(job_path, CellInfoView(cell))
    models = {n: cell.build_robot(n) for n in cell.robot_names}
    planners = build_global_planners(cell, models, cache_dir)
    runs: dict[str, list[dict[str, Any]]] = {"multiflex": [], "single": [], "interlock": []}
    walls: list[float] = []
    for seed in range(seeds):
        for mode in runs:
            for p in planners.values():
                p.robot.set_holding(False)
            t0 = time.perf_counter()
            sim = Simulation(cell, job, SimConfig(seed=seed, mode=mode, period_s=period_s, cache_dir=cache_dir), planners=planners)
            s = sim.run().summary
            wall = time.perf_counter() - t0
            if mode == "multiflex":
                walls.append(wall)
            s = {k: v for k, v in s.items() if k != "timeline"}
            runs[mode].append(s)
            if progress:
                sys.stderr.write(
                    f"seed {seed:3d} {mode:9s} cycle {s['cycle_time_s']:7.1f} s  "
                    f"done {s['completed_tasks']}/{s['total_tasks']}  viol {s['clearance_violations']}  "
                    f"waits {s['waits']}  wall {wall:5.1f} s\n"
                )
    bound = makespan_bound(cell, job)

    def med(mode: str) -> float:
        return statistics.median(r["cycle_time_s"] for r in runs[mode])

    mf, single, inter = med("multiflex"), med("single"), med("interlock")
    return {
        "seeds": seeds,
        "multiflex_cycle_s": round(mf, 3),
        "single_cycle_s": round(single, 3),
        "interlock_cycle_s": round(inter, 3),
        "bound_cycle_s": round(bound["bound_s"], 3),
        "bound_parts": {k: round(v, 3) for k, v in bound.items()},
        "ratio_vs_single": round(single / mf, 4),
        "ratio_vs_interlock": round(inter / mf, 4),
        "gap_to_bound": round(mf / bound["bound_s"] - 1.0, 4),
        "clearance_violations": sum(r["clearance_violations"] for r in runs["multiflex"]),
        "min_separation_m": min((r["min_separation_m"] or 0.0) for r in runs["multiflex"]),
        "deadlocks": sum(1 for r in runs["multiflex"] if r["deadlock"]),
        "deadlocks_resolved": sum(r["deadlocks_resolved"] for r in runs["multiflex"]),
        "incomplete_runs": sum(1 for r in runs["multiflex"] if r["incomplete"]),
        "baseline_incomplete_runs": sum(1 for m in ("single", "interlock") for r in runs[m] if r["incomplete"]),
        "waits_median": statistics.median(r["waits"] for r in runs["multiflex"]),
        "wall_s_per_run": round(statistics.median(walls), 3),
    }


def print_table(r: dict[str, Any], out: Any = sys.stdout) -> None:
    rows = [
        ("Multi-FLEX (2 robots)", r["multiflex_cycle_s"], 1.0),
        ("single robot, offline", r["single_cycle_s"], r["single_cycle_s"] / r["multiflex_cycle_s"]),
        ("2 robots, interlock", r["interlock_cycle_s"], r["interlock_cycle_s"] / r["multiflex_cycle_s"]),
        ("lower bound", r["bound_cycle_s"], r["bound_cycle_s"] / r["multiflex_cycle_s"]),
    ]
    print(f"deburring, median over {r['seeds']} seeds", file=out)
    print(f"{'':26s} {'cycle [s]':>10s} {'vs Multi-FLEX':>14s}", file=out)
    for name, c, ratio in rows:
        print(f"{name:26s} {c:10.1f} {ratio:14.3f}", file=out)
    print(
        f"throughput vs single: {r['ratio_vs_single']:.3f}   vs interlock: {r['ratio_vs_interlock']:.3f}   "
        f"gap to bound: {100 * r['gap_to_bound']:.1f} %",
        file=out,
    )
    print(
        f"clearance violations: {r['clearance_violations']}   min separation: {r['min_separation_m']:.4f} m   "
        f"deadlocks: {r['deadlocks']}   incomplete runs: {r['incomplete_runs']}   wall per run: {r['wall_s_per_run']:.1f} s",
        file=out,
    )


def main(args: Any) -> int:
    r = run_bench(args.cell, args.job, args.seeds, args.cache_dir, None if args.period_ms is None else args.period_ms / 1000.0)
    if args.json:
        print(json.dumps(r))
    else:
        print_table(r)
    return 0
