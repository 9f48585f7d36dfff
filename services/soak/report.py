"""The soak report: ``report.json``, the one-line figures of ``--json``, and the PNG plots.

Figures and where they come from
--------------------------------
===============================  ===========================================================
``wake_*_us``                    the RT loop's wake lateness (actual wake − deadline), whole
                                 run, from its histograms (``--stats-json`` of
                                 ``services.local_planner``; 6.25 % buckets, quantiles are
                                 bucket upper edges clamped to the max)
``compute_*_us``, ``stage_us``   the loop's work per cycle and per stage: ``read``
                                 (controller I/O in), ``plans`` (new plans: trajectory
                                 generation), ``update`` (kinematics, distances, collision
                                 rows, trajectory sampling and the QP of every robot),
                                 ``send`` (setpoints out, events, decimated states)
``kin_dist_*``, ``traj_*``,      ``update`` split by the local planner itself, timed with
``qp_*`` (µs)                    the loop's clock inside the RT thread, every cycle (summed
                                 over the robots): kinematics + distances + collision rows,
                                 trajectory sample + reference scaling, QP; ``io_*``: the
                                 loop's controller I/O (``read`` + ``send`` stages)
``stage_profile_us``             ``update`` split by :mod:`services.soak.profile` after the
                                 run (same code, in-process, normal priority): kinematics,
                                 distances + collision rows, trajectory sample, QP (per
                                 robot and call), ``set_plan`` (trajectory generation)
``overruns``                     cycles whose work ended after the next deadline
``setpoint_interarrival_*_us``   at the controller emulators: time between consecutive
                                 in-order setpoints (0.8 % buckets; the worst robot);
                                 ``setpoint_jitter_*_us`` = ``|Δt − T|``
``gaps_over_3T``                 setpoints that arrived more than 3 periods after the
                                 previous one (all robots): what a strict 3-period watchdog
                                 would have tripped on, whatever the run's watchdog was
``seq_gaps``, ``late_setpoints``  setpoint numbers never received / received out of order
``watchdog_trips``, ``rejected_limit``  protective stops; setpoints failing a limit check
``plan_latency_*_us``            plan on Zenoh → the local planner's ``plan_accepted``
``jobs_completed``               jobs that ended ``succeeded`` (``jobs_failed`` the others)
``rss_growth_mb``                largest per-process RSS growth: median of the last
                                 window minus median of the window after the warm-up
===============================  ===========================================================

:func:`check_invariants` lists the functional invariants the CI soak asserts.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path
from typing import Any

from multiflex_core.histogram import MIN_FIELDS, Histogram

__all__ = ["ONE_LINE_KEYS", "build_report", "check_invariants", "write_plots", "write_report"]

ONE_LINE_KEYS = (
    "period_ms", "duration_s", "cycles", "wake_p50_us", "wake_p99_us", "wake_p999_us",
    "wake_max_us", "overruns", "missed_deadlines", "compute_p50_us", "compute_p99_us",
    "compute_max_us", "setpoint_interarrival_p50_us", "setpoint_interarrival_p999_us",
    "setpoint_interarrival_max_us", "setpoint_jitter_p999_us", "watchdog_trips", "seq_gaps",
    "late_setpoints", "rejected_limit", "jobs_completed", "jobs_failed", "plans_completed",
    "plan_latency_p50_us", "plan_latency_p99_us", "rss_growth_mb", "min_separation_m",
    "clearance_violations", "qp_fallbacks", "restarts", "drive", "watchdog_periods",
    "gaps_over_3T", "kin_dist_p99_us", "traj_p99_us", "qp_p99_us", "io_p99_us",
)  # fmt: skip
"""The keys of the one-object ``--json`` output, in order."""


def _r(x: Any, nd: int = 1) -> Any:
    if isinstance(x, float):
        return round(x, nd) if math.isfinite(x) else None
    return x


def _merge_hists(docs: list[dict[str, Any] | None]) -> Histogram | None:
    out: Histogram | None = None
    for d in docs:
        if not d:
            continue
        h = Histogram.from_dict(d)
        if out is None:
            out = h
        else:
            out.merge(h)
    return out


def _rss_growth(samples: list[dict[str, Any]], warmup_s: float) -> dict[str, dict[str, float]]:
    """Per process: baseline (median after the warm-up) and final (median of the end)."""
    series: dict[str, list[tuple[float, float, int]]] = {}
    for s in samples:
        t = s.get("t_s")
        if t is None or not math.isfinite(t):
            continue
        for name, mb in s.get("rss_mb_by_process", {}).items():
            series.setdefault(name, []).append((t, mb, s.get("pid_by_process", {}).get(name, 0)))
    out = {}
    for name, pts in series.items():
        pid = pts[-1][2]
        pts = [p for p in pts if p[2] == pid]  # the last incarnation only (restarts)
        if len(pts) < 4:
            continue
        t_last = pts[-1][0]
        t_first = pts[0][0]
        w = max(3.0, min(10.0, 0.2 * (t_last - t_first)))
        base = [mb for t, mb, _ in pts if t_first + warmup_s <= t <= t_first + warmup_s + w]
        if len(base) < 2:
            base = [mb for t, mb, _ in pts[: max(2, len(pts) // 5)]]
        end = [mb for t, mb, _ in pts if t >= t_last - w]
        b, e = statistics.median(base), statistics.median(end)
        out[name] = {"baseline_mb": round(b, 3), "final_mb": round(e, 3), "growth_mb": round(e - b, 3),
                     "max_mb": round(max(mb for _, mb, _ in pts), 3)}  # fmt: skip
    return out


def build_report(c: dict[str, Any], rss_warmup_s: float = 10.0) -> dict[str, Any]:
    """``report.json``'s content from what :class:`~services.soak.runner.SoakRunner` collected.

    The ``summary`` entry holds the flat figures (:data:`ONE_LINE_KEYS` first).
    """
    obs = c["obs"]
    cfg = c["config"]
    lp = c.get("lp_stats") or {}
    timing = lp.get("timing_us", {})
    counters = lp.get("counters", {})
    wake = timing.get("wake_late", {})
    comp = timing.get("compute", {})
    if not lp and obs.lp_windows:  # no statistics file (unclean stop): the telemetry windows
        st = [w["stats"] for w in obs.lp_windows]
        wake = {
            q: max(s.get(f"wake_late_us_{q}", 0.0) for s in st)
            for q in ("p50", "p99", "p999", "max")
        }
        comp = {
            q: max(s.get(f"compute_us_{q}", 0.0) for s in st) for q in ("p50", "p99", "p999", "max")
        }
        counters = obs.lp_windows[-1]["counters"]
        wake["note"] = comp["note"] = "max over 1-s telemetry windows (no statistics file)"
    emus = {r: (d or {}) for r, d in c.get("emu_stats", {}).items()}
    # controller figures: totals over robots, worst robot for timing
    csum: dict[str, int] = {}
    for d in emus.values():
        for k, v in d.get("counters", {}).items():
            csum[k] = csum.get(k, 0) + int(v)
    inter = {r: (d.get("tap", {}).get("interarrival_us") or {}) for r, d in emus.items()}
    jit = {r: (d.get("tap", {}).get("jitter_us") or {}) for r, d in emus.items()}

    def worst(m: dict[str, dict[str, float]], q: str) -> float:
        vals = [v[q] for v in m.values() if q in v]
        return max(vals) if vals else math.nan

    dur = obs.t_stop - obs.t0 if math.isfinite(obs.t_stop) else math.nan
    growth = _rss_growth(obs.samples, rss_warmup_s)
    jobs = obs.jobs
    done = [j for j in jobs if j["state"] == "succeeded"]
    plan_lat = obs.plan_latency.summary_us(MIN_FIELDS, ndigits=3)
    min_sep = [j["min_separation_m"] for j in jobs if j.get("min_separation_m") is not None]
    if math.isfinite(obs.monitor_min_sep):
        min_sep.append(obs.monitor_min_sep)
    viol = max(0, obs.monitor_violations_last - (obs.monitor_violations_first or 0))
    summary: dict[str, Any] = {
        "period_ms": cfg["period_ms"],
        "duration_s": _r(dur),
        "cycles": counters.get("cycles"),
        "wake_p50_us": _r(wake.get("p50")),
        "wake_p99_us": _r(wake.get("p99")),
        "wake_p999_us": _r(wake.get("p999")),
        "wake_max_us": _r(wake.get("max")),
        "overruns": counters.get("overruns"),
        "missed_deadlines": counters.get("missed_deadlines"),
        "compute_p50_us": _r(comp.get("p50")),
        "compute_p99_us": _r(comp.get("p99")),
        "compute_max_us": _r(comp.get("max")),
        "setpoint_interarrival_p50_us": _r(worst(inter, "p50")),
        "setpoint_interarrival_p999_us": _r(worst(inter, "p999")),
        "setpoint_interarrival_max_us": _r(worst(inter, "max")),
        "setpoint_jitter_p999_us": _r(worst(jit, "p999")),
        "watchdog_trips": csum.get("watchdog_trips"),
        "seq_gaps": csum.get("seq_gaps"),
        "late_setpoints": csum.get("late"),
        "rejected_limit": csum.get("rejected_limit"),
        "jobs_completed": len(done) if obs.drive == "jobs" else None,
        "jobs_failed": len(jobs) - len(done) if obs.drive == "jobs" else None,
        "plans_completed": obs.plans_done if obs.drive == "plans" else None,
        "plan_latency_p50_us": _r(plan_lat.get("p50")),
        "plan_latency_p99_us": _r(plan_lat.get("p99")),
        "rss_growth_mb": _r(max((g["growth_mb"] for g in growth.values()), default=math.nan), 2),
        "min_separation_m": _r(min(min_sep), 4) if min_sep else None,
        "clearance_violations": viol,
        "qp_fallbacks": counters.get("qp_fallbacks"),
        "restarts": sum(c.get("restarts", {}).values()),
        "drive": obs.drive,
        # more
        "wake_n": wake.get("n"),
        "compute_p999_us": _r(comp.get("p999")),
        "stage_us": {s: {q: _r(v) for q, v in t.items()} for s, t in timing.items() if s not in ("wake_late", "compute")},
        "setpoint_interarrival_us": {r: {q: _r(v) for q, v in s.items()} for r, s in inter.items()},
        "setpoint_jitter_us": {r: {q: _r(v) for q, v in s.items()} for r, s in jit.items()},
        "controller_counters": csum,
        "controller_status_end": {r: d.get("status") for r, d in emus.items()},
        "controller_wake_late_us": {r: {q: _r(v) for q, v in (d.get("wake_late_us") or {}).items()} for r, d in emus.items()},
        "controller_overruns": {r: d.get("overruns") for r, d in emus.items()},
        "controller_rt": {r: d.get("rt") for r, d in emus.items()},
        "max_setpoint_lag_ratio": _r(max((d.get("tap", {}).get("max_lag_ratio", 0.0) for d in emus.values()), default=math.nan), 3),
        "lp_counters": counters,
        "lp_rt": lp.get("rt"),
        "plan_latency_us": {q: _r(v) for q, v in plan_lat.items()},
        "plan_latency_negative": obs.plan_latency_negative,
        "plans_seen": obs.plans_seen,
        "jobs_submitted": len(jobs) if obs.drive == "jobs" else None,
        "submit_errors": obs.submit_errors,
        "min_clearance_m": _r(obs.monitor_min_clear, 4) if math.isfinite(obs.monitor_min_clear) else None,
        "monitor_messages": obs.monitor_messages,
        "rss_by_process": growth,
        "events": obs.events,
        "faults": list(obs.faults),
        "bad_messages": obs.bad_messages,
        "restarts_by_process": c.get("restarts", {}),
        "unclean_exits": c.get("unclean_exits", []),
        "stack_exit_status": c.get("stack_exit_status"),
        "stage_profile_us": {
            k: {q: _r(v.get(q)) for q in ("p50", "p99", "max")}
            for k, v in (c.get("stage_profile") or {}).get("stages_us", {}).items()
        },
        "load_avg_start": [round(x, 2) for x in obs.load_avg_start],
        "load_avg_end": [round(x, 2) for x in obs.load_avg_end],
    }  # fmt: skip
    inter_hist = _merge_hists([d.get("tap", {}).get("interarrival_hist") for d in emus.values()])
    summary["watchdog_periods"] = cfg.get("watchdog_periods")
    summary["gaps_over_3T"] = (
        inter_hist.count_above_s(3.0 * cfg["period_ms"] * 1e-3) if inter_hist is not None else None
    )
    for st in ("kin_dist", "traj", "qp"):
        summary[f"{st}_p99_us"] = _r(timing.get(st, {}).get("p99"))
    io = [timing[k]["p99"] for k in ("read", "send") if "p99" in timing.get(k, {})]
    summary["io_p99_us"] = _r(float(sum(io))) if io else None  # an upper bound of read + send
    report: dict[str, Any] = {
        "kind": "soak",
        "service": "local_planner",
        "period_ms": cfg["period_ms"],
        "duration_s": summary["duration_s"],
        "summary": summary,
        "config": cfg,
        "wake_late_us": wake,
        "timing_us": timing,
        "samples": obs.samples,
        "lp_windows": obs.lp_windows,
        "jobs": jobs,
        "controllers": {
            r: {
                "counters": d.get("counters"),
                "status": d.get("status"),
                "interarrival_hist": d.get("tap", {}).get("interarrival_hist"),
                "jitter_hist": d.get("tap", {}).get("jitter_hist"),
                "timeline": d.get("tap", {}).get("timeline", [])[-100:],
            }
            for r, d in emus.items()
        },
        "run_dir": c.get("run_dir"),
        "stage_profile": c.get("stage_profile"),
        "lp_histograms_us": lp.get("histograms_us"),
    }
    if inter_hist is not None:
        edges, counts = inter_hist.edges_counts_us()
        report["setpoint_interarrival_hist"] = {"edges_us": edges, "counts": counts}
    return report


def check_invariants(summary: dict[str, Any], rss_growth_limit_mb: float = 30.0) -> list[str]:
    """The functional invariants of a soak; returns what failed (empty: all hold).

    0 watchdog trips, 0 setpoints lost (sequence gaps) or out of order at the controllers,
    0 setpoints rejected by a limit check, 0 clearance violations seen by the cell monitor,
    every job succeeded (at least one ran) or, when the soak drove plans itself, plans
    completed, no process restarted, RSS growth of every process ≤ ``rss_growth_limit_mb``.
    """
    bad = []
    for k in ("watchdog_trips", "seq_gaps", "late_setpoints", "rejected_limit"):
        v = summary.get(k)
        if v is None or v != 0:
            bad.append(f"{k} = {v} (expected 0)")
    if summary.get("drive") == "jobs":
        if not summary.get("jobs_completed"):
            bad.append("no job completed")
        if summary.get("jobs_failed"):
            bad.append(f"{summary['jobs_failed']} job(s) did not succeed")
    elif not summary.get("plans_completed"):
        bad.append("no plan completed")
    if summary.get("clearance_violations"):
        bad.append(
            f"clearance_violations = {summary['clearance_violations']} (the cell monitor: a distance "
            f"below d_eq - mu; min clearance {summary.get('min_clearance_m')} m)"
        )
    if summary.get("restarts"):
        bad.append(f"process restarts: {summary.get('restarts_by_process')}")
    g = summary.get("rss_growth_mb")
    if g is None or not g <= rss_growth_limit_mb:
        bad.append(f"rss_growth_mb = {g} (limit {rss_growth_limit_mb})")
    return bad


def write_report(out_dir: Path, report: dict[str, Any]) -> Path:
    """Write ``report.json``; returns its path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    p = out_dir / "report.json"
    p.write_text(json.dumps(report, indent=1, default=float) + "\n")
    return p


# ----------------------------------------------------------------------------- plots


def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def write_plots(out_dir: Path, report: dict[str, Any]) -> list[Path]:
    """``jitter.png`` (setpoint inter-arrival and jitter histograms at the controllers, and
    the RT loop's wake-lateness histogram, log scales),
    ``lateness.png`` (the loop's wake-lateness percentiles per telemetry window) and
    ``rss.png`` (RSS of every process over time). Returns the files written."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    out: list[Path] = []
    period_us = float(report["period_ms"]) * 1e3
    s = report["summary"]
    ctl = report.get("controllers", {})
    # --- jitter
    fig = _figure(15.0, 4.2)
    ax1, ax2, ax3 = fig.subplots(1, 3)
    any_hist = False
    wake_bins = (report.get("lp_histograms_us") or {}).get("wake_late") or []
    if wake_bins:
        lo = [max(b[0], 0.1) for b in wake_bins]
        hi = [b[1] for b in wake_bins]
        ax3.bar(lo, [b[2] for b in wake_bins], width=[h - l for l, h in zip(lo, hi, strict=True)],
                align="edge", color="#1f4e79", label="RT loop")  # fmt: skip
        ax3.set_xscale("log")
        ax3.set_yscale("log")
        ax3.set_xlabel("wake lateness of the RT loop (actual − deadline) [µs]")
        ax3.set_ylabel("cycles")
        for q, ls in (("wake_p99_us", "--"), ("wake_p999_us", "-.")):
            if s.get(q):
                ax3.axvline(s[q], color="#c00000", ls=ls, lw=0.9, label=f"{q[5:-3]} {s[q]:.0f} µs")
        ax3.grid(True, which="both", alpha=0.25)
        ax3.legend(fontsize=8)
    for r, d in ctl.items():
        for ax, key in ((ax1, "interarrival_hist"), (ax2, "jitter_hist")):
            hd = d.get(key)
            if not hd or not hd.get("n"):
                continue
            e, cnt = Histogram.from_dict(hd).edges_counts_us()
            if key == "jitter_hist":
                e = [max(x, 0.1) for x in e]
            ax.stairs(cnt, e, label=r, lw=1.2)
            any_hist = True
    if any_hist or wake_bins:
        ax1.set_yscale("log")
        ax1.set_xlabel("setpoint inter-arrival at the controller [µs]")
        ax1.set_ylabel("setpoints")
        ax1.axvline(period_us, color="k", ls=":", lw=0.8, label=f"T = {period_us:g} µs")
        ax2.set_xscale("log")
        ax2.set_yscale("log")
        ax2.set_xlabel("|inter-arrival − T| [µs]")
        for q, ls in (("p99", "--"), ("p999", "-.")):
            vals = [v.get(q) for v in s.get("setpoint_jitter_us", {}).values() if v.get(q)]
            if vals:
                ax2.axvline(
                    max(vals), color="#c00000", ls=ls, lw=0.9, label=f"{q} {max(vals):.0f} µs"
                )
        for ax in (ax1, ax2):
            ax.grid(True, which="both", alpha=0.25)
            ax.legend(fontsize=8)
        fig.suptitle(
            f"jitter, T = {report['period_ms']:g} ms — setpoint inter-arrival at the controllers "
            f"p99.9 {s.get('setpoint_interarrival_p999_us')} µs, max {s.get('setpoint_interarrival_max_us')} µs; "
            f"RT loop wake lateness p99.9 {s.get('wake_p999_us')} µs, max {s.get('wake_max_us')} µs",
            fontsize=10,
        )
        fig.tight_layout()
        p = out_dir / "jitter.png"
        fig.savefig(p)
        out.append(p)
    # --- lateness over time
    wins = report.get("lp_windows") or []
    if wins:
        fig = _figure(11.0, 4.2)
        ax = fig.subplots()
        t = [w["t_s"] for w in wins]
        for q, col in (
            ("p50", "#55a868"),
            ("p99", "#4c72b0"),
            ("p999", "#8172b3"),
            ("max", "#c44e52"),
        ):
            ys = [max(float(w["stats"].get(f"wake_late_us_{q}", math.nan)), 0.1) for w in wins]
            ax.plot(t, ys, color=col, lw=1.1, label=f"wake lateness {q}")
        comp = [max(float(w["stats"].get("compute_us_p99", math.nan)), 0.1) for w in wins]
        ax.plot(t, comp, color="#999999", lw=0.9, ls="--", label="compute p99")
        ax.axhline(period_us, color="k", ls=":", lw=0.8, label="period")
        ax.set_yscale("log")
        ax.set_xlabel("time since the soak started [s]")
        ax.set_ylabel("[µs] per 1-s window")
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=8, ncol=3)
        ax.set_title(
            f"RT loop wake lateness over time — whole run p50 {s.get('wake_p50_us')} / p99.9 "
            f"{s.get('wake_p999_us')} / max {s.get('wake_max_us')} µs, overruns {s.get('overruns')}",
            fontsize=10,
        )
        fig.tight_layout()
        p = out_dir / "lateness.png"
        fig.savefig(p)
        out.append(p)
    # --- RSS over time
    samples = report.get("samples") or []
    names = sorted({n for smp in samples for n in smp.get("rss_mb_by_process", {})})
    if samples and names:
        fig = _figure(11.0, 4.2)
        ax = fig.subplots()
        for n in names:
            pts = [
                (smp["t_s"], smp["rss_mb_by_process"][n])
                for smp in samples
                if n in smp.get("rss_mb_by_process", {})
            ]
            ax.plot([a for a, _ in pts], [b for _, b in pts], lw=1.2, label=n)
        ax.set_xlabel("time since the soak started [s]")
        ax.set_ylabel("RSS [MiB]")
        ax.grid(True, alpha=0.25)
        ax.legend(fontsize=8, ncol=4)
        ax.set_title(
            f"resident memory per process — largest growth {s.get('rss_growth_mb')} MiB",
            fontsize=10,
        )
        fig.tight_layout()
        p = out_dir / "rss.png"
        fig.savefig(p)
        out.append(p)
    return out
