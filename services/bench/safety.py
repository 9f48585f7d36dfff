"""``multiflex bench safety`` — the randomized safety / liveness campaign.

DESIGN.md, "Safety and liveness": clearance must hold for any reference the local planner
is handed, at every period the cell allows, and every job must complete or fail specific
tasks with specific reasons. This campaign runs

- ``--episodes`` *safety* episodes (reference episodes: adversarial reactive references
  straight into fixtures, head-on, random shared / crossing / fixture goals), and
- ``--liveness`` *liveness* episodes (random valid jobs in the lockstep simulation),

over the cells ``deburr`` (2 robots), ``tri`` (3) and ``quad`` (4) at 1, 4 and 16 ms, every
episode under random timing faults (stale / dropped states, missed periods, servo lag,
plan latency), and checks each one with the core monitor **and** the independent coal
checker (swept between samples, :mod:`services.bench.coal_check`). Episodes are generated
from their id (:mod:`services.bench.episodes`), so a failing one replays exactly:
``multiflex bench safety --replay ref-tri-4ms-17``; for a job episode the generated job is
also written to ``--out-dir`` with the ``multiflex simulate`` command that replays it.

Work is spread over ``--workers`` processes (each loads a cell's roadmaps once, from
``.cache/roadmaps``); progress goes to stderr, the table to stdout, ``--json`` prints one
JSON object instead.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from .episodes import (
    CELLS,
    PERIODS_MS,
    ROOT,
    CellContext,
    EpisodeSpec,
    campaign_specs,
    run_episode,
    to_toml,
)

_CTX: dict[str, CellContext] = {}
_CACHE_DIR: Path = ROOT / ".cache" / "roadmaps"


def _init(cache_dir: str) -> None:
    global _CACHE_DIR
    _CACHE_DIR = Path(cache_dir)
    # one thread per worker: the workers are the parallelism
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _ctx(cell: str) -> CellContext:
    c = _CTX.get(cell)
    if c is None:
        c = _CTX[cell] = CellContext(cell, _CACHE_DIR)
    return c


def _work(spec_id: str) -> dict[str, Any]:
    spec = EpisodeSpec.parse(spec_id)
    t0 = time.perf_counter()
    try:
        res = run_episode(_ctx(spec.cell), spec)
    except Exception as exc:  # an episode that crashes is a finding, not the end of the campaign
        import traceback

        res = {
            "id": spec.id, "kind": spec.kind, "cell": spec.cell, "period_ms": spec.period_ms,
            "seed": spec.seed, "outcome": "error", "why": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(limit=6),
            "replay": f"multiflex bench safety --replay {spec.id}",
        }  # fmt: skip
    res["wall_s"] = round(time.perf_counter() - t0, 4)
    return res


def _violations(r: dict[str, Any]) -> tuple[int, int]:
    mon = int(r.get("monitor", {}).get("violations", 0))
    coal = int(r.get("coal", {}).get("violations", 0))
    return mon, coal


def is_failing(r: dict[str, Any]) -> bool:
    mon, coal = _violations(r)
    return mon > 0 or coal > 0 or r.get("outcome") in ("stalled", "error")


def aggregate(results: list[dict[str, Any]], wall_s: float) -> dict[str, Any]:
    """The campaign figures (see ``--json``)."""

    def block(rs: list[dict[str, Any]]) -> dict[str, Any]:
        def mn(key: str, src: str) -> float | None:
            vals = [r[src][key] for r in rs if r.get(src) and r[src].get(key) is not None]
            return round(min(vals), 5) if vals else None

        jobs = [r for r in rs if r["kind"] == "job"]
        return {
            "episodes": len(rs),
            "safety_episodes": sum(1 for r in rs if r["kind"] == "ref"),
            "liveness_episodes": len(jobs),
            "violations": {
                "monitor": sum(_violations(r)[0] for r in rs),
                "coal": sum(_violations(r)[1] for r in rs),
                "episodes_monitor": sum(1 for r in rs if _violations(r)[0]),
                "episodes_coal": sum(1 for r in rs if _violations(r)[1]),
            },
            "min_clearance_m": {"monitor": mn("min_clearance_m", "monitor"), "coal": mn("min_clearance_m", "coal"),
                                "coal_lower_bound": mn("clearance_lower_bound_m", "coal")},
            "min_separation_m": {"monitor": mn("min_separation_m", "monitor"), "coal": mn("min_separation_m", "coal"),
                                 "coal_lower_bound": mn("separation_lower_bound_m", "coal")},
            "standoffs_detected": sum(int(r.get("standoffs_detected", 0)) for r in rs),
            "standoffs_resolved": sum(int(r.get("standoffs_resolved", 0)) for r in rs),
            "standoffs_unresolved": sum(int(r.get("standoffs_unresolved", 0)) for r in rs),
            "qp_fallbacks": sum(int(r.get("qp_fallbacks", 0)) for r in rs),
            "qp_failures": sum(int(r.get("qp_failures", 0)) for r in rs),
            "completed": sum(1 for r in jobs if r.get("outcome") == "completed"),
            "failed_with_reason": sum(1 for r in jobs if r.get("outcome") == "failed_with_reason"),
            "stalled": sum(1 for r in jobs if r.get("outcome") == "stalled"),
            "over_budget": sum(1 for r in jobs if r.get("over_budget")),
            "errors": sum(1 for r in rs if r.get("outcome") == "error"),
            "episode_wall_s_mean": round(sum(r["wall_s"] for r in rs) / max(1, len(rs)), 4),
            "sim_time_s": round(sum(float(r.get("sim_time_s") or 0.0) for r in rs), 2),
        }  # fmt: skip

    out = block(results)
    out["wall_s"] = round(wall_s, 2)
    out["per_period"] = {f"{p:g}ms": block([r for r in results if r["period_ms"] == p]) for p in PERIODS_MS}
    out["per_cell"] = {c: block([r for r in results if r["cell"] == c]) for c in CELLS}
    out["per_kind"] = {k: block([r for r in results if r["kind"] == k]) for k in ("ref", "job")}
    failing = [r for r in results if is_failing(r)]
    out["failing"] = [
        {
            "id": r["id"],
            "kind": r["kind"],
            "outcome": r.get("outcome"),
            "why": r.get("why", ""),
            "monitor_violations": _violations(r)[0],
            "coal_violations": _violations(r)[1],
            "min_separation_m": r.get("coal", {}).get("min_separation_m"),
            "min_clearance_m": r.get("coal", {}).get("min_clearance_m"),
            "worst": r.get("coal", {}).get("worst"),
            "scenario": r.get("scenario"),
            "faults": r.get("faults"),
            "replay": r.get("replay"),
            "simulate": r.get("simulate"),
        }
        for r in failing
    ]
    out["failing_seeds"] = sorted({r["id"] for r in failing})
    return out


def _write_job(r: dict[str, Any], out_dir: Path) -> None:
    """A failing job episode: write its job TOML and the simulate command that replays it."""
    if r.get("kind") != "job" or "job" not in r:
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    p = out_dir / f"{r['id']}.toml"
    p.write_text(f"# {r['id']}: {r.get('outcome')} {r.get('why', '')}\n" + to_toml(r["job"]))
    cell = os.path.relpath(ROOT / "deploy" / "cells" / f"{r['cell']}.toml")
    r["simulate"] = f"multiflex simulate {cell} {os.path.relpath(p)} {r['simulate_args']}"


def run_campaign(
    n_safety: int,
    n_liveness: int,
    workers: int = 2,
    seed0: int = 0,
    cache_dir: Path | None = None,
    out_dir: Path | None = None,
    progress: bool = True,
    max_wall_s: float | None = None,
) -> dict[str, Any]:
    """Run the campaign; returns :func:`aggregate`'s figures.

    ``max_wall_s``: stop after this much wall time and report the episodes that finished
    (``partial`` is then true). Every finished episode is also appended to
    ``out_dir/episodes.jsonl``.
    """
    cache = Path(cache_dir or ROOT / ".cache" / "roadmaps")
    out_dir = Path(out_dir or ROOT / ".cache" / "campaign")
    specs = campaign_specs(n_safety, n_liveness, seed0)
    # interleave kinds so both make progress; cells ordered so each worker loads few of them
    specs.sort(key=lambda s: (s.seed % 7, s.kind, s.cell, s.period_ms, s.seed))
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    tally: dict[str, int] = defaultdict(int)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = (out_dir / "episodes.jsonl").open("w")

    def note(r: dict[str, Any]) -> None:
        results.append(r)
        log.write(json.dumps({k: v for k, v in r.items() if k != "job"}, default=str) + "\n")
        log.flush()
        mon, coal = _violations(r)
        tally["mon"] += mon > 0
        tally["coal"] += coal > 0
        tally[r.get("outcome", "n/a")] += 1
        if is_failing(r):
            _write_job(r, out_dir)
        if progress:
            el = time.perf_counter() - t0
            n = len(results)
            sys.stderr.write(
                f"\r{n}/{len(specs)} episodes  {el:6.0f} s  viol(monitor) {tally['mon']}  viol(coal) {tally['coal']}  "
                f"completed {tally['completed']}  failed {tally['failed_with_reason']}  stalled {tally['stalled']}  "
                f"errors {tally['error']}  "
            )
            sys.stderr.flush()

    partial = False
    if workers <= 1:
        _init(str(cache))
        for s in specs:
            if max_wall_s is not None and time.perf_counter() - t0 > max_wall_s:
                partial = True
                break
            note(_work(s.id))
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=_init, initargs=(str(cache),)) as ex:
            futs = [ex.submit(_work, s.id) for s in specs]
            try:
                for f in as_completed(futs, timeout=max_wall_s):
                    note(f.result())
            except TimeoutError:
                partial = True
                for f in futs:
                    f.cancel()
                seen = {r["id"] for r in results}
                for f in futs:  # episodes that ended meanwhile; the rest never start
                    if f.done() and not f.cancelled() and f.result()["id"] not in seen:
                        note(f.result())
    log.close()
    if progress:
        sys.stderr.write("\n")
    results.sort(key=lambda r: (r["kind"], r["cell"], r["period_ms"], r["seed"]))
    agg = aggregate(results, time.perf_counter() - t0)
    agg["seed0"] = seed0
    agg["partial"] = partial
    agg["requested"] = {"safety": n_safety, "liveness": n_liveness}
    return agg


def print_table(a: dict[str, Any], out: Any = sys.stdout) -> None:
    def row(name: str, b: dict[str, Any]) -> str:
        v = b["violations"]
        sep = b["min_separation_m"]["coal"]
        clr = b["min_clearance_m"]["coal"]
        return (
            f"{name:12s} {b['safety_episodes']:5d} {b['liveness_episodes']:5d} {v['monitor']:6d} {v['coal']:6d} "
            f"{_f(sep):>8s} {_f(clr):>8s} {b['completed']:5d} {b['failed_with_reason']:5d} {b['stalled']:5d} "
            f"{b['errors']:4d} {b['qp_fallbacks']:7d} {b['standoffs_detected']:4d}/{b['standoffs_resolved']}/{b['standoffs_unresolved']} "
            f"{b['episode_wall_s_mean']:6.2f}"
        )

    part = ""
    if a.get("partial"):
        req = a.get("requested", {})
        part = f" (PARTIAL: stopped by --max-wall; requested {req.get('safety')} + {req.get('liveness')})"
    print(
        f"safety / liveness campaign: {a['safety_episodes']} safety + {a['liveness_episodes']} liveness episodes "
        f"in {a['wall_s']:.0f} s wall{part}",
        file=out,
    )
    print(
        f"{'':12s} {'safe':>5s} {'live':>5s} {'v.mon':>6s} {'v.coal':>6s} {'min sep':>8s} {'min clr':>8s} "
        f"{'done':>5s} {'fail':>5s} {'stall':>5s} {'err':>4s} {'qp fb':>7s} {'standoffs':>9s} {'wall/ep':>6s}",
        file=out,
    )
    for k, b in a["per_period"].items():
        print(row(k, b), file=out)
    for k, b in a["per_cell"].items():
        print(row(k, b), file=out)
    print(row("all", a), file=out)
    print("(v.mon / v.coal: violation events of the core monitor / the coal swept check; min sep / clr: coal [m];"
          " done / fail / stall: liveness episodes completed / failed with reasons / stalled)", file=out)
    if a["failing"]:
        print(f"\nfailing episodes ({len(a['failing'])}):", file=out)
        for f in a["failing"][:40]:
            what = f"{f['outcome']}: {f['why']}" if f["outcome"] in ("stalled", "error") else ""
            viol = f"viol monitor {f['monitor_violations']} coal {f['coal_violations']}" if (f["monitor_violations"] or f["coal_violations"]) else ""
            print(f"  {f['id']:24s} {viol} {what}".rstrip(), file=out)
            print(f"      replay: {f['replay']}", file=out)
            if f.get("simulate"):
                print(f"      simulate: {f['simulate']}", file=out)
        if len(a["failing"]) > 40:
            print(f"  ... {len(a['failing']) - 40} more (--json lists all)", file=out)


def _f(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


def replay(spec_id: str, cache_dir: Path | None, out_dir: Path | None) -> dict[str, Any]:
    """Run one episode again and return its full record."""
    _init(str(cache_dir or ROOT / ".cache" / "roadmaps"))
    r = _work(spec_id)
    if r.get("kind") == "job" and "job" in r:
        _write_job(r, Path(out_dir or ROOT / ".cache" / "campaign"))
    return r


def main(args: Any) -> int:
    if args.replay:
        r = replay(args.replay, args.cache_dir, args.out_dir)
        print(json.dumps(r, indent=2, default=str))
        return 1 if is_failing(r) else 0
    a = run_campaign(
        args.episodes, args.liveness, args.workers, args.seed, args.cache_dir, args.out_dir,
        progress=True, max_wall_s=args.max_wall,
    )
    if args.json:
        print(json.dumps(a, default=str))
    else:
        print_table(a)
    return 0
