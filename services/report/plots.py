"""The report's figures (matplotlib, Agg canvas, no pyplot state).

Each function draws one PNG and returns a :class:`Plot` with the figure's title and the
figures it shows (also written into the PNG's ``Title`` / ``Description`` text chunks,
so a PNG carries the run's numbers even out of its page).

* :func:`plot_separation` — the paper's verification figure: robot–robot separation and
  robot–static clearance over time, the required clearance ``d_eq − μ`` as a line,
  each robot's reactive-motion (RM) phases shaded.
* :func:`plot_gantt` — one lane per robot: sub-tasks coloured by type (Idle, RM, NRM,
  NMA, Park), Wait intervals hatched, bundles outlined, Motion Coordinator reservations
  as a strip under the lane, task names above.
* :func:`plot_cycle_times` — cycle-time bars: Multi-FLEX vs single robot vs interlock
  vs the makespan lower bound (``multiflex bench deburr``) or of the given runs.
* :func:`plot_lateness_histogram`, :func:`plot_soak_series` — soak reports: wake
  lateness histogram (log scales), lateness percentiles and RSS over time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .data import RunSeries

__all__ = [
    "TYPE_COLOURS",
    "Plot",
    "plot_cycle_times",
    "plot_gantt",
    "plot_lateness_histogram",
    "plot_separation",
    "plot_soak_series",
    "robot_colour",
]

TYPE_COLOURS: dict[str, str] = {
    "Idle": "#b8b8b8",
    "RM": "#4c72b0",
    "NRM": "#dd8452",
    "NMA": "#55a868",
    "Wait": "#c44e52",
    "Park": "#8172b3",
}
RESERVATION_COLOUR = "#5a5a5a"
ROBOT_COLOURS = ("#e6550d", "#3182bd", "#31a354", "#756bb1", "#636363", "#e7ba52")
DPI = 110


def robot_colour(i: int) -> str:
    """The colour of robot ``i`` (same order as the live view)."""
    return ROBOT_COLOURS[i % len(ROBOT_COLOURS)]


@dataclass(slots=True)
class Plot:
    """One written figure.

    Attributes:
        path: the PNG.
        title: its title.
        caption: one line for the page.
        figures: the numbers it shows (name → value).
    """

    path: Path
    title: str
    caption: str
    figures: dict[str, Any] = field(default_factory=dict)


def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path, title: str, caption: str, figures: dict[str, Any]) -> Plot:
    path.parent.mkdir(parents=True, exist_ok=True)
    desc = "; ".join(f"{k}={_fmt(v)}" for k, v in figures.items())
    fig.savefig(
        path,
        format="png",
        metadata={"Title": title, "Description": desc, "Software": "multiflex report"},
    )
    return Plot(path, title, caption, figures)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _robots_of(timeline: Sequence[dict[str, Any]], summary: dict[str, Any]) -> list[str]:
    names = list(summary.get("robots") or [])
    for e in timeline:
        if e.get("robot") not in names:
            names.append(str(e.get("robot")))
    return names


# ------------------------------------------------------------------ separation


def _shade_rm(ax: Any, timeline: Sequence[dict[str, Any]], robots: list[str]) -> list[Any]:
    from matplotlib.patches import Patch

    handles = []
    for i, r in enumerate(robots):
        spans = [
            (float(e["start_s"]), float(e["end_s"]))
            for e in timeline
            if e.get("robot") == r and e.get("type") == "RM"
        ]
        for a, b in spans:
            if b > a:
                ax.axvspan(a, b, color=robot_colour(i), alpha=0.13, lw=0)
        if spans:
            handles.append(
                Patch(color=robot_colour(i), alpha=0.3, label=f"{r} reactive motion (RM)")
            )
    return handles


def plot_separation(
    summary: dict[str, Any], series: RunSeries, path: Path, title_prefix: str = ""
) -> Plot:
    """Separation and clearance over time (see the module docstring)."""
    import numpy as np

    timeline = summary.get("timeline") or []
    robots = _robots_of(timeline, summary)
    req = summary.get("required_clearance_m")
    t = np.asarray(series.t_s, dtype=float)
    sep = np.asarray([np.nan if v is None else v for v in series.separation_m], dtype=float)
    clr = np.asarray([np.nan if v is None else v for v in series.clearance_m], dtype=float)
    fig = _figure(12.0, 6.2)
    axes = fig.subplots(2, 1, sharex=True)
    figures: dict[str, Any] = {}
    for ax, y, what, key in (
        (axes[0], sep, "robot–robot separation", "separation"),
        (axes[1], clr, "robot–static clearance (constraints on)", "clearance"),
    ):
        handles = _shade_rm(ax, timeline, robots)
        (line,) = ax.plot(t, y, color="#222222", lw=1.2, label=what)
        handles.insert(0, line)
        if req is not None:
            rl = ax.axhline(
                float(req),
                color="#c00000",
                ls="--",
                lw=1.3,
                label=f"required d_eq − μ = {float(req) * 1000:.0f} mm",
            )
            handles.insert(1, rl)
        ok = np.isfinite(y)
        if ok.any():
            k = int(np.nanargmin(np.where(ok, y, np.inf)))
            ax.plot([t[k]], [y[k]], "o", color="#c00000", ms=5)
            ax.annotate(
                f"min {y[k] * 1000:.1f} mm at {t[k]:.1f} s",
                (t[k], y[k]),
                xytext=(8, 14),
                textcoords="offset points",
                fontsize=9,
                color="#c00000",
                arrowprops={"arrowstyle": "-", "color": "#c00000", "lw": 0.8},
            )
            figures[f"min_{key}_m"] = round(float(y[k]), 5)
            figures[f"min_{key}_t_s"] = round(float(t[k]), 3)
            top = float(np.nanpercentile(y[ok], 98)) * 1.15
            ax.set_ylim(0.0, max(top, (float(req) if req else 0.0) * 3.0, float(y[k]) * 1.5, 0.05))
        else:
            ax.text(
                0.5,
                0.5,
                "no samples",
                transform=ax.transAxes,
                ha="center",
                va="center",
                color="#888888",
            )
            ax.set_ylim(0.0, 0.5)
        ax.set_ylabel(f"{key} [m]")
        ax.grid(True, alpha=0.3)
        ax.legend(
            handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False
        )
        ax.set_title(what, fontsize=10, loc="left")
    axes[1].set_xlabel("time [s]")
    if t.size:
        axes[1].set_xlim(0.0, max(float(t[-1]), float(summary.get("cycle_time_s") or 0.0)))
    viol = summary.get("clearance_violations")
    title = (
        f"{title_prefix}minimum separation over time — min separation "
        f"{_mm(figures.get('min_separation_m'))}, min clearance {_mm(figures.get('min_clearance_m'))}, "
        f"required {_mm(req)}, violations {viol if viol is not None else '?'}"
    )
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    figures["required_clearance_m"] = req
    figures["clearance_violations"] = viol
    figures["samples"] = int(t.size)
    return _save(
        fig,
        path,
        title,
        "Separation (robot–robot) and clearance (robot–static) over time; dashed: required clearance d_eq − μ; shaded: RM phases.",
        figures,
    )


def _mm(v: Any) -> str:
    return "n/a" if v is None else f"{float(v) * 1000:.1f} mm"


# ----------------------------------------------------------------------- gantt


def plot_gantt(
    summary: dict[str, Any], series: RunSeries | None, path: Path, title_prefix: str = ""
) -> Plot:
    """Per-robot Gantt chart of the timeline (see the module docstring)."""
    from matplotlib.patches import Patch, Rectangle

    timeline = [
        e
        for e in (summary.get("timeline") or [])
        if _finite(e.get("start_s")) and _finite(e.get("end_s"))
    ]
    robots = _robots_of(timeline, summary)
    n = max(1, len(robots))
    fig = _figure(12.0, 1.6 + 1.25 * n)
    ax = fig.subplots()
    lane = {r: n - 1 - i for i, r in enumerate(robots)}  # first robot on top
    h = 0.5
    counts: dict[str, int] = {}
    t_end = float(summary.get("cycle_time_s") or 0.0)
    for e in timeline:
        r, typ = str(e["robot"]), str(e.get("type", ""))
        y = lane[r]
        a, b = float(e["start_s"]), float(e["end_s"])
        t_end = max(t_end, b)
        counts[typ] = counts.get(typ, 0) + 1
        colour = TYPE_COLOURS.get(typ, "#dddddd")
        if typ == "Wait":
            ax.add_patch(
                Rectangle(
                    (a, y - h / 2),
                    b - a,
                    h,
                    facecolor="white",
                    edgecolor=colour,
                    hatch="////",
                    lw=1.0,
                )
            )
            if b - a > 0.06 * max(1.0, float(summary.get("cycle_time_s") or 0.0)):
                text = "Wait" + (f" ({e['detail']})" if e.get("detail") else "")
                ax.text((a + b) / 2, y, text, ha="center", va="center", fontsize=7, color=colour,
                        bbox={"facecolor": "white", "edgecolor": "none", "pad": 1.0}, clip_on=True)  # fmt: skip
        else:
            ax.add_patch(
                Rectangle((a, y - h / 2), b - a, h, facecolor=colour, edgecolor="white", lw=0.6)
            )
    # bundles: consecutive entries of one robot, task and bundle id
    groups: dict[tuple[str, str, str], list[float]] = {}
    n_bundles = 0
    for e in timeline:
        if not e.get("bundle"):
            continue
        k = (str(e["robot"]), str(e.get("task", "")), str(e["bundle"]))
        g = groups.get(k)
        if g is None:
            groups[k] = [float(e["start_s"]), float(e["end_s"])]
        else:
            g[0], g[1] = min(g[0], float(e["start_s"])), max(g[1], float(e["end_s"]))
    for (r, _task, _b), (a, b) in groups.items():
        y = lane[r]
        ax.add_patch(
            Rectangle((a, y - h / 2 - 0.05), b - a, h + 0.1, fill=False, edgecolor="black", lw=1.6)
        )
        n_bundles += 1
    # task names above each task's span
    spans: dict[tuple[str, str], list[float]] = {}
    for e in timeline:
        if e.get("task"):
            tk = (str(e["robot"]), str(e["task"]))
            s = spans.setdefault(tk, [float(e["start_s"]), float(e["end_s"])])
            s[0], s[1] = min(s[0], float(e["start_s"])), max(s[1], float(e["end_s"]))
    for (r, task), (a, b) in spans.items():
        ax.text(
            (a + b) / 2,
            lane[r] + h / 2 + 0.07,
            task,
            ha="center",
            va="bottom",
            fontsize=7,
            clip_on=True,
        )
    # reservations
    n_res = 0
    if series is not None:
        for r in robots:
            for iv in series.reservations.get(r, []):
                a, b = float(iv[0]), float(iv[1])
                ax.add_patch(
                    Rectangle(
                        (a, lane[r] - h / 2 - 0.2),
                        b - a,
                        0.1,
                        facecolor=RESERVATION_COLOUR,
                        edgecolor="white",
                        lw=0.6,
                    )
                )
                n_res += 1
    ax.set_yticks([lane[r] for r in robots], robots)
    ax.set_ylim(-0.7, n - 0.2)
    ax.set_xlim(0.0, max(t_end, 1.0) * 1.01)
    ax.set_xlabel("time [s]")
    ax.grid(True, axis="x", alpha=0.3)
    cycle = summary.get("cycle_time_s")
    if cycle:
        ax.axvline(float(cycle), color="black", ls=":", lw=1.0)
        ax.text(
            float(cycle), n - 0.25, f"cycle {float(cycle):.1f} s ", fontsize=8, va="top", ha="right"
        )
    handles = [
        Patch(facecolor=TYPE_COLOURS[k], label=k) for k in ("Idle", "RM", "NRM", "NMA", "Park")
    ]
    handles.append(
        Patch(facecolor="white", edgecolor=TYPE_COLOURS["Wait"], hatch="////", label="Wait")
    )
    handles.append(Patch(facecolor="none", edgecolor="black", lw=1.6, label="bundle"))
    if n_res:
        handles.append(Patch(facecolor=RESERVATION_COLOUR, label="reservation"))
    ax.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.18 if n > 1 else -0.3),
        ncol=len(handles),
        fontsize=8,
        frameon=False,
    )
    waits = sum(1 for e in timeline if e.get("type") == "Wait")
    done, total = summary.get("completed_tasks"), summary.get("total_tasks")
    title = (
        f"{title_prefix}timeline — {done if done is not None else '?'}/{total if total is not None else '?'} tasks, "
        f"cycle {float(cycle or t_end):.1f} s, {waits} wait(s), {n_bundles} bundles"
    )
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    figures = {
        "cycle_time_s": float(cycle or t_end),
        "entries": len(timeline),
        "waits": waits,
        "bundles": n_bundles,
        "reservations": n_res,
        **{f"n_{k}": v for k, v in sorted(counts.items())},
    }
    return _save(
        fig,
        path,
        title,
        "Sub-tasks per robot coloured by type; hatched: Wait; outlined: bundles; strip below a lane: reservations.",
        figures,
    )


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


# ----------------------------------------------------------------- cycle times


def plot_cycle_times(bars: Sequence[tuple[str, float]], path: Path, note: str = "") -> Plot:
    """Cycle-time bars; the first bar is the reference for the ratios."""
    fig = _figure(7.5, 4.2)
    ax = fig.subplots()
    names = [b[0] for b in bars]
    vals = [float(b[1]) for b in bars]
    colours = []
    for nm in names:
        low = nm.lower()
        colours.append(
            "#4c72b0"
            if "multi" in low
            else "#dd8452"
            if "single" in low
            else "#8172b3"
            if "interlock" in low
            else "#7f7f7f"
        )
    rects = ax.bar(range(len(vals)), vals, color=colours, width=0.6)
    ref = vals[0] if vals else 1.0
    for i, (rect, v) in enumerate(zip(rects, vals, strict=True)):
        txt = f"{v:.1f} s" if i == 0 or ref <= 0 else f"{v:.1f} s\n×{v / ref:.2f}"
        ax.text(rect.get_x() + rect.get_width() / 2, v, txt, ha="center", va="bottom", fontsize=9)
    ax.set_xticks(range(len(vals)), names, fontsize=9)
    ax.set_ylabel("cycle time [s]")
    ax.set_ylim(0.0, max(vals or [1.0]) * 1.22)
    ax.grid(True, axis="y", alpha=0.3)
    title = "cycle time" + (f" — {note}" if note else "")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    figures = {nm: round(v, 3) for nm, v in zip(names, vals, strict=True)}
    return _save(
        fig,
        path,
        title,
        "Cycle (makespan) per configuration; ×: relative to the first bar.",
        figures,
    )


# ------------------------------------------------------------------------ soak


def plot_lateness_histogram(soak: dict[str, Any], path: Path) -> Plot | None:
    """Wake-lateness histogram on log–log axes (None when the report has no lateness data)."""
    import numpy as np

    hist = soak.get("wake_late_hist")
    raw = soak.get("wake_late_samples_us")
    summ = soak.get("wake_late_us") or {}
    fig = _figure(8.0, 4.2)
    ax = fig.subplots()
    figures: dict[str, Any] = {}
    if isinstance(hist, dict) and hist.get("counts"):
        edges = np.asarray(hist["edges_us"], dtype=float)
        counts = np.asarray(hist["counts"], dtype=float)
        edges = np.maximum(edges, 1e-3)
        ax.stairs(counts, edges, fill=True, color="#4c72b0", alpha=0.8)
        figures["n"] = int(counts.sum())
    elif raw:
        x = np.maximum(np.asarray(raw, dtype=float), 1e-3)
        bins = np.logspace(math.log10(max(x.min(), 1e-3)), math.log10(x.max() * 1.01 + 1e-3), 60)
        ax.hist(x, bins=bins, color="#4c72b0", alpha=0.8)
        figures["n"] = int(x.size)
        for q, nm in ((50, "p50"), (99, "p99"), (99.9, "p999")):
            summ = dict(summ)
            summ.setdefault(nm, float(np.percentile(x, q)))
        summ.setdefault("max", float(x.max()))
    elif summ:
        keys = [k for k in ("p50", "p99", "p999", "max") if k in summ]
        ax.bar(keys, [max(float(summ[k]), 1e-3) for k in keys], color="#4c72b0")
        ax.set_yscale("log")
        ax.set_ylabel("wake lateness [µs]")
    else:
        return None
    if hist or raw:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wake lateness [µs]")
        ax.set_ylabel("wakes")
        for nm, ls in (("p50", ":"), ("p99", "--"), ("p999", "-."), ("max", "-")):
            if nm in summ:
                v = float(summ[nm])
                ax.axvline(max(v, 1e-3), color="#c00000", ls=ls, lw=1.0, label=f"{nm} {v:.0f} µs")
        ax.legend(fontsize=8)
    for nm in ("p50", "p99", "p999", "max"):
        if nm in summ:
            figures[f"{nm}_us"] = round(float(summ[nm]), 2)
    ax.grid(True, which="both", alpha=0.25)
    period = soak.get("period_ms")
    title = (
        "wake lateness"
        + (f" at {float(period):g} ms" if period else "")
        + (
            f" — p99.9 {float(summ['p999']):.0f} µs, max {float(summ['max']):.0f} µs"
            if "p999" in summ and "max" in summ
            else ""
        )
    )
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(
        fig, path, title, "Distribution of how late the real-time loop woke (log scales).", figures
    )


def plot_soak_series(soak: dict[str, Any], path: Path) -> Plot | None:
    """Lateness percentiles and RSS over time (None without samples)."""
    samples = soak.get("samples") or []
    if not samples:
        return None
    t = [float(s["t_s"]) for s in samples]
    fig = _figure(10.0, 4.6)
    ax = fig.subplots()
    figures: dict[str, Any] = {"samples": len(samples)}
    plotted = False
    for key, colour in (
        ("late_us_p50", "#55a868"),
        ("late_us_p99", "#4c72b0"),
        ("late_us_p999", "#8172b3"),
        ("late_us_max", "#c44e52"),
    ):
        ys = [s.get(key) for s in samples]
        if any(v is not None for v in ys):
            ax.plot(
                t,
                [math.nan if v is None else max(float(v), 1e-3) for v in ys],
                color=colour,
                lw=1.2,
                label=key.replace("late_us_", "lateness "),
            )
            vals = [float(v) for v in ys if v is not None]
            figures[f"{key}_max"] = round(max(vals), 2)
            plotted = True
    if plotted:
        ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("wake lateness [µs]")
    ax.grid(True, which="both", alpha=0.25)
    handles, labels = ax.get_legend_handles_labels()
    rss = [s.get("rss_mb") for s in samples]
    if any(v is not None for v in rss):
        ax2 = ax.twinx()
        (ln,) = ax2.plot(
            t,
            [math.nan if v is None else float(v) for v in rss],
            color="black",
            lw=1.4,
            ls="--",
            label="RSS",
        )
        ax2.set_ylabel("RSS [MiB]")
        vals = [float(v) for v in rss if v is not None]
        figures["rss_mb_first"] = round(vals[0], 2)
        figures["rss_mb_last"] = round(vals[-1], 2)
        handles.append(ln)
        labels.append("RSS")
        lo, hi = min(vals), max(vals)
        pad = max(1.0, 0.2 * (hi - lo))
        ax2.set_ylim(lo - pad, hi + pad)
    ax.legend(handles, labels, fontsize=8, loc="upper left")
    title = "lateness and RSS over time" + (
        f" — RSS {figures['rss_mb_first']:.1f} → {figures['rss_mb_last']:.1f} MiB"
        if "rss_mb_last" in figures
        else ""
    )
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(
        fig,
        path,
        title,
        "Per-window lateness percentiles (log) and resident memory (dashed, right axis).",
        figures,
    )
