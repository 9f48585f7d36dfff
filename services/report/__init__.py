"""``multiflex report``: PNG plots and one HTML page from runs of multiflex.

:func:`build_report` takes any mix of inputs (:mod:`.data`): simulation or job
summaries, ``multiflex bench deburr --json`` results, soak reports and MCAP recordings,
and writes into ``out_dir``:

=============================  ===================================================
``<run>_separation.png``       per summary with a series: separation and clearance
                               over time, required clearance, RM phases shaded
``<run>_gantt.png``            per summary: the timeline as a Gantt chart
``cycle_times.png``            bench result (or the summaries' cycle times) as bars
``<soak>_lateness_hist.png``   per soak report: wake-lateness histogram
``<soak>_soak_series.png``     per soak report: lateness and RSS over time
``index.html``                 one page with every figure and the key numbers
=============================  ===================================================

Reports import the core and the services' readers, never the reverse.
"""

from __future__ import annotations

import html
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .data import InputKind, ReportInput, ReportInputError, load_input
from .plots import (
    Plot,
    plot_cycle_times,
    plot_gantt,
    plot_lateness_histogram,
    plot_separation,
    plot_soak_series,
)

__all__ = ["Report", "ReportInputError", "build_report", "load_input"]

_MODE_LABEL = {"multiflex": "Multi-FLEX", "single": "single robot", "interlock": "interlock"}


@dataclass(slots=True)
class Report:
    """What :func:`build_report` wrote."""

    out_dir: Path
    index: Path
    plots: list[Plot] = field(default_factory=list)
    inputs: list[ReportInput] = field(default_factory=list)

    def by_kind(self, suffix: str) -> list[Plot]:
        """The plots whose file name ends with ``suffix`` (e.g. ``"_gantt.png"``)."""
        return [p for p in self.plots if p.path.name.endswith(suffix)]


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")
    return s or "run"


def build_report(inputs: Sequence[str | Path | ReportInput], out_dir: str | Path) -> Report:
    """Write the plots and the page for ``inputs`` into ``out_dir``.

    Raises:
        ReportInputError: an input is unreadable or of an unknown kind.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    items = [i if isinstance(i, ReportInput) else load_input(i) for i in inputs]
    rep = Report(out, out / "index.html", inputs=items)
    used: set[str] = set()

    def stem(item: ReportInput) -> str:
        base = _slug(item.name)
        s, k = base, 2
        while s in used:
            s, k = f"{base}_{k}", k + 1
        used.add(s)
        return s

    summaries = [i for i in items if i.kind is InputKind.SUMMARY]
    benches = [i for i in items if i.kind is InputKind.BENCH]
    soaks = [i for i in items if i.kind is InputKind.SOAK]
    sections: list[tuple[str, list[Plot], str]] = []
    for it in summaries:
        s = it.data
        st = stem(it)
        prefix = f"{s.get('cell') or ''} {_MODE_LABEL.get(str(s.get('mode', '')), '')} ".strip()
        prefix = f"{prefix}: " if prefix else ""
        plots: list[Plot] = []
        if it.series is not None and it.series.t_s:
            plots.append(plot_separation(s, it.series, out / f"{st}_separation.png", prefix))
        plots.append(plot_gantt(s, it.series, out / f"{st}_gantt.png", prefix))
        rep.plots.extend(plots)
        sections.append((f"Run {it.path.name}", plots, _summary_table(s, it)))
    bars: list[tuple[str, float]] = []
    note = ""
    if benches:
        b = benches[-1].data
        bars = [
            ("Multi-FLEX", float(b["multiflex_cycle_s"])),
            ("single robot", float(b["single_cycle_s"])),
            ("interlock", float(b["interlock_cycle_s"])),
            ("lower bound", float(b["bound_cycle_s"])),
        ]
        note = f"multiflex bench deburr, median over {b.get('seeds', '?')} seed(s)"
    elif summaries:
        for it in summaries:
            c = it.data.get("cycle_time_s")
            if c is not None:
                label = _MODE_LABEL.get(str(it.data.get("mode", "")), it.name)
                bars.append((label if len(summaries) == 1 else f"{label}\n{it.name}", float(c)))
        bars.sort(key=lambda b: 0 if b[0].startswith("Multi-FLEX") else 1)
        note = "cycle time of the given run(s)"
    if bars:
        p = plot_cycle_times(bars, out / "cycle_times.png", note)
        rep.plots.append(p)
        table = _bench_table(benches[-1].data) if benches else ""
        sections.append(("Cycle times", [p], table))
    for it in soaks:
        st = stem(it)
        plots = [
            p
            for p in (
                plot_lateness_histogram(it.data, out / f"{st}_lateness_hist.png"),
                plot_soak_series(it.data, out / f"{st}_soak_series.png"),
            )
            if p is not None
        ]
        rep.plots.extend(plots)
        sections.append((f"Soak {it.path.name}", plots, _soak_table(it.data)))
    rep.index.write_text(_page(sections, items))
    return rep


# --------------------------------------------------------------------------- page

_CSS = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1250px; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.9em; }
td, th { border: 1px solid #ddd; padding: 3px 8px; text-align: left; }
figure { margin: 0.5em 0 1.5em; } img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.85em; color: #555; }
"""


def _rows(pairs: Sequence[tuple[str, Any]]) -> str:
    return (
        "<table>"
        + "".join(
            f"<tr><th>{html.escape(k)}</th><td>{html.escape(_cell(v))}</td></tr>" for k, v in pairs
        )
        + "</table>"
    )


def _cell(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _summary_table(s: dict[str, Any], it: ReportInput) -> str:
    pairs = [
        ("source", f"{it.source}: {it.path}"),
        ("mode", s.get("mode")),
        ("tasks", f"{s.get('completed_tasks', '?')} done / {s.get('total_tasks', '?')} "
                  f"({s.get('skipped_tasks', 0)} skipped, {s.get('failed_tasks', 0)} failed)"),
        ("cycle time [s]", s.get("cycle_time_s")),
        ("min separation [m]", s.get("min_separation_m")),
        ("min clearance [m]", s.get("min_clearance_m")),
        ("required clearance d_eq − μ [m]", s.get("required_clearance_m")),
        ("clearance violations", s.get("clearance_violations")),
        ("waits", s.get("waits")),
        ("deadlock", s.get("deadlock")),
        ("QP failures / fallbacks", f"{s.get('qp_failures', '—')} / {s.get('qp_fallbacks', '—')}"),
    ]  # fmt: skip
    return _rows(pairs)


def _bench_table(b: dict[str, Any]) -> str:
    keys = (
        "seeds", "multiflex_cycle_s", "single_cycle_s", "interlock_cycle_s", "bound_cycle_s",
        "ratio_vs_single", "ratio_vs_interlock", "gap_to_bound", "clearance_violations",
        "min_separation_m", "deadlocks",
    )  # fmt: skip
    return _rows([(k, b.get(k)) for k in keys if k in b])


def _soak_table(d: dict[str, Any]) -> str:
    pairs: list[tuple[str, Any]] = [
        (k, d.get(k)) for k in ("service", "period_ms", "duration_s") if k in d
    ]
    for k, v in (d.get("wake_late_us") or {}).items():
        pairs.append((f"wake lateness {k} [µs]", v))
    return _rows(pairs)


def _page(sections: list[tuple[str, list[Plot], str]], items: list[ReportInput]) -> str:
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<title>multiflex report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>multiflex report</h1>",
        "<p>Inputs: " + ", ".join(html.escape(str(i.path)) for i in items) + "</p>",
    ]
    for title, plots, table in sections:
        parts.append(f"<h2>{html.escape(title)}</h2>")
        parts.append(table)
        for p in plots:
            parts.append(
                f"<figure><img src='{html.escape(p.path.name)}' alt='{html.escape(p.title)}'>"
                f"<figcaption>{html.escape(p.caption)}</figcaption></figure>"
            )
    parts.append("</body></html>\n")
    return "\n".join(parts)
