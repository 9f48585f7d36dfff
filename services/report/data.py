"""What ``multiflex report`` reads: simulation summaries, bench results, soak reports, recordings.

Every input is classified by :func:`load_input`:

* **simulation summary** (``multiflex simulate … --out s.json``): a JSON object with a
  ``timeline``; its ``series`` (added by ``simulate``, see
  :meth:`services.recorder.SimRecorder.series`) gives separation / clearance over time.
  A job summary of the running stack (``multiflex submit --wait --out``) has the same
  shape (without ``series``).
* **bench result** (``multiflex bench deburr --json``): a JSON object with
  ``multiflex_cycle_s``, ``single_cycle_s``, ``interlock_cycle_s``, ``bound_cycle_s``.
* **soak report**: a JSON object with ``"kind": "soak"`` or any of the keys below
  (the format ``multiflex report`` reads; all optional, times in µs / s)::

      {"kind": "soak", "service": "local_planner", "period_ms": 4.0, "duration_s": 600,
       "wake_late_us": {"n": …, "p50": …, "p99": …, "p999": …, "max": …},
       "wake_late_hist": {"edges_us": [e0, …, eN], "counts": [c1, …, cN]},
       "samples": [{"t_s": 10.0, "late_us_p50": …, "late_us_p99": …, "late_us_max": …,
                    "rss_mb": …}, …]}

  ``wake_late_samples_us`` (a list of raw lateness values) may replace the histogram;
  ``timing_us.wake_late`` (the local planner's statistics file) is read as
  ``wake_late_us``; ``rss_bytes`` is accepted for ``rss_mb``.
* **recording** (``*.mcap``, :mod:`services.recorder`): the summary stored in it (or
  the last job status that carries one) plus, when that has no series, the cell
  monitor's samples; without a summary, the timeline is rebuilt from the recorded plans
  and events (types from each plan, ``Wait`` from the planner's telemetry).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from multiflex_core.errors import MultiflexError

__all__ = ["InputKind", "ReportInput", "RunSeries", "load_input"]


class InputKind(StrEnum):
    """What a report input is."""

    SUMMARY = "summary"
    BENCH = "bench"
    SOAK = "soak"


class ReportInputError(MultiflexError):
    """A report input could not be read or recognised."""


@dataclass(slots=True)
class RunSeries:
    """Separation / clearance over time of one run.

    Attributes:
        t_s: sample times [s since the job started].
        separation_m: robot–robot separation (None: not measured).
        clearance_m: robot–static clearance of robots with constraints on (None: none).
        reactive: robot → intervals ``[start_s, end_s]`` with collision constraints on.
        reservations: robot → ``[start_s, end_s, voxels]`` of Motion Coordinator reservations.
    """

    t_s: list[float] = field(default_factory=list)
    separation_m: list[float | None] = field(default_factory=list)
    clearance_m: list[float | None] = field(default_factory=list)
    reactive: dict[str, list[list[float]]] = field(default_factory=dict)
    reservations: dict[str, list[list[float]]] = field(default_factory=dict)

    @classmethod
    def from_summary(cls, s: dict[str, Any] | None) -> RunSeries | None:
        if not isinstance(s, dict) or not s.get("t_s"):
            return None
        return cls(
            t_s=[float(x) for x in s["t_s"]],
            separation_m=list(s.get("separation_m") or [None] * len(s["t_s"])),
            clearance_m=list(s.get("clearance_m") or [None] * len(s["t_s"])),
            reactive={k: list(v) for k, v in (s.get("reactive") or {}).items()},
            reservations={k: list(v) for k, v in (s.get("reservations") or {}).items()},
        )


@dataclass(slots=True)
class ReportInput:
    """One classified input.

    Attributes:
        kind: what it is.
        path: where it came from.
        data: the JSON object (summary / bench / soak).
        series: for a summary: separation over time, when known.
        source: ``"summary"``, ``"recording"``.
    """

    kind: InputKind
    path: Path
    data: dict[str, Any]
    series: RunSeries | None = None
    source: str = "summary"

    @property
    def name(self) -> str:
        return self.path.stem


_SOAK_KEYS = ("wake_late_hist", "wake_late_samples_us", "samples")


def classify(obj: dict[str, Any]) -> InputKind | None:
    """The kind of a JSON object, or None."""
    if "timeline" in obj:
        return InputKind.SUMMARY
    if "multiflex_cycle_s" in obj:
        return InputKind.BENCH
    if obj.get("kind") == "soak" or any(k in obj for k in _SOAK_KEYS):
        return InputKind.SOAK
    if isinstance(obj.get("timing_us"), dict) and "wake_late" in obj["timing_us"]:
        return InputKind.SOAK
    return None


def load_input(path: str | Path) -> ReportInput:
    """Read and classify one report input (JSON file or MCAP recording).

    Raises:
        ReportInputError: unreadable, or not a kind the report knows.
    """
    p = Path(path)
    if not p.is_file():
        raise ReportInputError(f"report input {p} does not exist")
    if p.suffix == ".mcap":
        return _load_recording(p)
    try:
        obj = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ReportInputError(f"report input {p} is not readable JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ReportInputError(f"report input {p}: expected a JSON object")
    kind = classify(obj)
    if kind is None:
        raise ReportInputError(
            f"report input {p}: neither a simulation / job summary (has 'timeline'), a bench "
            "result (has 'multiflex_cycle_s'), nor a soak report (has 'kind': 'soak')"
        )
    series = RunSeries.from_summary(obj.get("series")) if kind is InputKind.SUMMARY else None
    if kind is InputKind.SOAK:
        obj = normalise_soak(obj)
    return ReportInput(kind, p, obj, series)


# --------------------------------------------------------------------------- soak


def normalise_soak(obj: dict[str, Any]) -> dict[str, Any]:
    """Fill the canonical soak keys from the accepted aliases (see the module docstring)."""
    out = dict(obj)
    out["kind"] = "soak"
    timing = obj.get("timing_us")
    if (
        "wake_late_us" not in out
        and isinstance(timing, dict)
        and isinstance(timing.get("wake_late"), dict)
    ):
        out["wake_late_us"] = timing["wake_late"]
    samples = []
    for s in obj.get("samples") or []:
        if not isinstance(s, dict) or "t_s" not in s:
            continue
        row = dict(s)
        if "rss_mb" not in row and "rss_bytes" in row:
            row["rss_mb"] = float(row["rss_bytes"]) / 2**20
        samples.append(row)
    out["samples"] = samples
    return out


# ---------------------------------------------------------------------- recordings


def _load_recording(p: Path) -> ReportInput:
    from services.recorder import iter_recording, read_metadata

    try:
        meta = read_metadata(p).get("multiflex", {})
        msgs = list(iter_recording(p))
    except Exception as exc:
        raise ReportInputError(f"recording {p} is not readable: {exc}") from None
    if not msgs:
        raise ReportInputError(f"recording {p} holds no messages")
    from services.recorder import SUMMARY_META_NAME

    summary: dict[str, Any] | None = None
    allmeta = read_metadata(p)
    if SUMMARY_META_NAME in allmeta:
        try:
            summary = json.loads(allmeta[SUMMARY_META_NAME]["json"])
        except (KeyError, ValueError):
            summary = None
    if summary is None:
        for rm in msgs:
            if rm.type == "JobStatus" and isinstance(rm.data.get("summary"), dict):
                summary = rm.data["summary"]
    t0_ns = _job_start_ns(msgs, meta)
    if summary is None or not summary.get("timeline"):
        rebuilt = _rebuild_summary(msgs, t0_ns)
        summary = {**rebuilt, **(summary or {})} if summary else rebuilt
        summary["timeline"] = rebuilt["timeline"]
    summary.setdefault("cell", meta.get("cell", ""))
    if "required_clearance_m" not in summary:
        req = _required_from_cell(meta.get("cell_file"))
        if req is not None:
            summary["required_clearance_m"] = req
    series = RunSeries.from_summary(summary.get("series"))
    if series is None:
        series = _series_from_monitor(msgs, t0_ns, summary)
    return ReportInput(InputKind.SUMMARY, p, summary, series, source="recording")


def _job_start_ns(msgs: list[Any], meta: dict[str, str]) -> int:
    if meta.get("time_base") == "virtual":
        return 0
    for rm in msgs:
        if rm.type == "PlanMsg":
            return rm.log_time_ns
    return msgs[0].log_time_ns


def _required_from_cell(cell_file: str | None) -> float | None:
    if not cell_file:
        return None
    try:
        from multiflex_core.cell import load_cell
        from multiflex_core.local_planner import LocalPlannerConfig

        cell = load_cell(cell_file)
        cfg = LocalPlannerConfig.from_mapping(dict(cell.local_planner))
        return round(cfg.d_eq - cfg.mu, 4)
    except Exception:
        return None


def _series_from_monitor(msgs: list[Any], t0_ns: int, summary: dict[str, Any]) -> RunSeries | None:
    s = RunSeries()
    for rm in msgs:
        if rm.type != "MonitorMsg":
            continue
        s.t_s.append((rm.log_time_ns - t0_ns) * 1e-9)
        s.separation_m.append(rm.data.get("min_separation_m"))
        s.clearance_m.append(rm.data.get("min_clearance_m"))
    if not s.t_s:
        return None
    # constraints on = the robot's current plan is reactive
    open_at: dict[str, float] = {}
    for rm in msgs:
        if rm.type != "PlanMsg":
            continue
        r, t = str(rm.data.get("robot")), (rm.log_time_ns - t0_ns) * 1e-9
        on = bool(rm.data.get("reactive", True))
        if on and r not in open_at:
            open_at[r] = t
        elif not on and r in open_at:
            s.reactive.setdefault(r, []).append([open_at.pop(r), t])
    t_end = s.t_s[-1]
    for r, t in open_at.items():
        s.reactive.setdefault(r, []).append([t, t_end])
    return s


def _rebuild_summary(msgs: list[Any], t0_ns: int) -> dict[str, Any]:
    """A summary-like dict from plans, events, monitor and telemetry (no summary recorded)."""
    timeline: list[dict[str, Any]] = []
    open_entry: dict[str, dict[str, Any]] = {}
    wait_entry: dict[str, dict[str, Any]] = {}
    min_sep = math.inf
    min_clr = math.inf
    t_last = 0.0

    def rel(rm: Any) -> float:
        return round((rm.log_time_ns - t0_ns) * 1e-9, 4)

    for rm in msgs:
        t = rel(rm)
        t_last = max(t_last, t)
        d = rm.data
        if rm.type == "PlanMsg":
            r = str(d.get("robot"))
            prev = open_entry.pop(r, None)
            if prev is not None:
                prev["end_s"] = t
            e = {
                "robot": r,
                "task": d.get("task_id", ""),
                "subtask": int(d.get("subtask_index", 0)),
                "type": d.get("subtask", "RM"),
                "start_s": t,
                "end_s": math.nan,
                "label": "",
                "bundle": "",
                "detail": f"seq {d.get('seq')}",
                "_seq": int(d.get("seq", 0)),
            }
            if not d.get("task_id"):
                e["type"] = "Park"
            open_entry[r] = e
            timeline.append(e)
        elif rm.type == "RobotEvent" and d.get("kind") == "subtask_done":
            r = str(d.get("robot"))
            oe = open_entry.get(r)
            if oe is not None and oe["_seq"] == int(d.get("plan_seq", -1)):
                oe["end_s"] = t
                open_entry.pop(r)
        elif rm.type == "Telemetry" and d.get("service") == "planner":
            for k, v in (d.get("counters") or {}).items():
                if not (k.startswith("robot.") and k.endswith(".waiting")):
                    continue
                r = k[len("robot.") : -len(".waiting")]
                if v and r not in wait_entry:
                    w = {
                        "robot": r, "task": "", "subtask": -1, "type": "Wait", "start_s": t,
                        "end_s": math.nan, "label": "", "bundle": "", "detail": "", "_seq": -1,
                    }  # fmt: skip
                    wait_entry[r] = w
                    timeline.append(w)
                elif not v and r in wait_entry:
                    wait_entry.pop(r)["end_s"] = t
        elif rm.type == "MonitorMsg":
            if d.get("min_separation_m") is not None:
                min_sep = min(min_sep, float(d["min_separation_m"]))
            if d.get("min_clearance_m") is not None:
                min_clr = min(min_clr, float(d["min_clearance_m"]))
    # waits of a held robot show as a hold plan: drop holds that overlap a Wait
    for e in timeline:
        if math.isnan(e["end_s"]):
            e["end_s"] = t_last
        e.pop("_seq", None)
    timeline = [e for e in timeline if e["end_s"] > e["start_s"]]
    timeline.sort(key=lambda e: (e["start_s"], e["robot"]))
    return {
        "timeline": timeline,
        "cycle_time_s": t_last,
        "min_separation_m": None if math.isinf(min_sep) else min_sep,
        "min_clearance_m": None if math.isinf(min_clr) else min_clr,
        "waits": sum(1 for e in timeline if e["type"] == "Wait"),
        "rebuilt_from_messages": True,
    }
