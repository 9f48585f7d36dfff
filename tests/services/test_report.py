"""``multiflex report``: plots and page from a real deburr_2 simulation, bench and soak inputs.

One real simulation (summary + MCAP recording) and one ``bench deburr --seeds 1`` run
per pytest session (shared with test_recording.py / test_view.py through the session's
base temp directory).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
JOB = REPO / "deploy" / "jobs" / "deburr_2.toml"




@pytest.fixture(scope="module")
def run(deburr2_run: dict[str, Path]) -> dict[str, Path]:
    return deburr2_run


@pytest.fixture(scope="module")
def report_dir(run: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "report", str(run["summary"]), str(run["bench"]), "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("index.html")
    return out


def _pixels(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.int16)


def _text(path: Path) -> dict[str, str]:
    with Image.open(path) as im:
        return dict(getattr(im, "text", {}) or {})


def _not_blank(px: np.ndarray) -> None:
    colours = np.unique(px.reshape(-1, 3), axis=0)
    assert colours.shape[0] > 50, "plot has almost no colours"
    non_white = np.any(px < 235, axis=2).mean()
    assert non_white > 0.03, f"plot is nearly empty ({non_white:.3f} of pixels drawn)"


def test_report_files_from_a_real_run(report_dir: Path, run: dict[str, Path]) -> None:
    s = json.loads(run["summary"].read_text())
    assert s["completed_tasks"] + s["skipped_tasks"] == s["total_tasks"]
    assert "series" in s and len(s["series"]["t_s"]) > 100
    names = sorted(p.name for p in report_dir.iterdir())
    assert names == ["cycle_times.png", "index.html", "s_gantt.png", "s_separation.png"]
    pngs = [report_dir / n for n in names if n.endswith(".png")]
    arrays = [_pixels(p) for p in pngs]
    for px in arrays:
        _not_blank(px)
    # different plots differ
    for i in range(len(arrays)):
        for j in range(i + 1, len(arrays)):
            a, b = arrays[i], arrays[j]
            if a.shape == b.shape:
                assert np.abs(a - b).mean() > 5.0
    page = (report_dir / "index.html").read_text()
    for n in names:
        if n.endswith(".png"):
            assert f"src='{n}'" in page
    assert f"{s['cycle_time_s']:.4g}" in page


def test_separation_plot_carries_the_run_numbers(report_dir: Path, run: dict[str, Path]) -> None:
    s = json.loads(run["summary"].read_text())
    meta = _text(report_dir / "s_separation.png")
    assert f"min separation {s['min_separation_m'] * 1000:.1f} mm" in meta["Title"]
    assert f"required {s['required_clearance_m'] * 1000:.1f} mm" in meta["Title"]
    fig = dict(kv.split("=", 1) for kv in meta["Description"].split("; "))
    assert float(fig["min_separation_m"]) == pytest.approx(s["min_separation_m"], abs=2e-5)
    assert float(fig["min_clearance_m"]) == pytest.approx(s["min_clearance_m"], abs=2e-5)
    assert float(fig["required_clearance_m"]) == pytest.approx(s["required_clearance_m"])
    # the dashed required-clearance line is drawn in its red, the RM phases shaded
    px = _pixels(report_dir / "s_separation.png")
    red = (np.abs(px[..., 0] - 192) < 20) & (px[..., 1] < 40) & (px[..., 2] < 40)
    assert red.sum() > 500


def test_gantt_shows_types_waits_bundles_and_reservations(
    report_dir: Path, run: dict[str, Path]
) -> None:
    s = json.loads(run["summary"].read_text())
    meta = _text(report_dir / "s_gantt.png")
    fig = dict(kv.split("=", 1) for kv in meta["Description"].split("; "))
    tl = s["timeline"]
    assert int(fig["entries"]) == len(tl)
    assert int(fig["waits"]) == sum(1 for e in tl if e["type"] == "Wait")
    bundles = {(e["robot"], e["task"], e["bundle"]) for e in tl if e["bundle"]}
    assert int(fig["bundles"]) == len(bundles) > 0
    assert int(fig["reservations"]) == sum(len(v) for v in s["series"]["reservations"].values()) > 0
    for typ in ("RM", "NRM", "NMA"):
        assert int(fig[f"n_{typ}"]) == sum(1 for e in tl if e["type"] == typ) > 0
    assert f"cycle {s['cycle_time_s']:.1f} s" in meta["Title"]
    px = _pixels(report_dir / "s_gantt.png")
    for hexcol in ("#4c72b0", "#dd8452", "#55a868"):  # RM, NRM, NMA fills
        rgb = np.array([int(hexcol[k : k + 2], 16) for k in (1, 3, 5)])
        assert (np.abs(px - rgb).max(axis=2) < 6).sum() > 200, hexcol


def test_cycle_time_bars_from_bench(report_dir: Path, run: dict[str, Path]) -> None:
    b = json.loads(run["bench"].read_text())
    fig = dict(
        kv.split("=", 1) for kv in _text(report_dir / "cycle_times.png")["Description"].split("; ")
    )
    assert float(fig["Multi-FLEX"]) == pytest.approx(b["multiflex_cycle_s"], abs=1e-3)
    assert float(fig["single robot"]) == pytest.approx(b["single_cycle_s"], abs=1e-3)
    assert float(fig["interlock"]) == pytest.approx(b["interlock_cycle_s"], abs=1e-3)
    assert float(fig["lower bound"]) == pytest.approx(b["bound_cycle_s"], abs=1e-3)


def test_report_from_a_recording_matches_the_summary(run: dict[str, Path], tmp_path: Path) -> None:
    from services.report import build_report

    rep = build_report([run["recording"]], tmp_path)
    s = json.loads(run["summary"].read_text())
    sep = rep.by_kind("_separation.png")[0]
    assert sep.figures["min_separation_m"] == pytest.approx(s["min_separation_m"], abs=2e-5)
    gantt = rep.by_kind("_gantt.png")[0]
    assert gantt.figures["entries"] == len(s["timeline"])
    _not_blank(_pixels(sep.path))


def test_soak_report(tmp_path: Path) -> None:
    from services.report import build_report

    rng = np.random.default_rng(3)
    late = rng.lognormal(mean=3.0, sigma=0.8, size=20_000)  # µs
    edges = np.logspace(0, 4, 81)
    counts, _ = np.histogram(late, bins=edges)
    soak = {
        "kind": "soak", "service": "local_planner", "period_ms": 4.0, "duration_s": 60.0,
        "wake_late_us": {"p50": float(np.median(late)), "p99": float(np.percentile(late, 99)),
                         "p999": float(np.percentile(late, 99.9)), "max": float(late.max())},
        "wake_late_hist": {"edges_us": edges.tolist(), "counts": counts.tolist()},
        "samples": [{"t_s": float(t), "late_us_p99": float(np.percentile(late[i * 1000:(i + 1) * 1000], 99)),
                     "late_us_max": float(late[i * 1000:(i + 1) * 1000].max()), "rss_mb": 80.0 + 0.01 * i}
                    for i, t in enumerate(np.arange(0.0, 60.0, 3.0))],
    }  # fmt: skip
    p = tmp_path / "soak.json"
    p.write_text(json.dumps(soak))
    rep = build_report([p], tmp_path / "out")
    hist = rep.by_kind("_lateness_hist.png")[0]
    ser = rep.by_kind("_soak_series.png")[0]
    assert hist.figures["n"] == int(counts.sum())
    assert hist.figures["p999_us"] == pytest.approx(soak["wake_late_us"]["p999"], abs=0.01)
    assert ser.figures["rss_mb_last"] == pytest.approx(80.19, abs=0.01)
    a, b = _pixels(hist.path), _pixels(ser.path)
    _not_blank(a)
    _not_blank(b)
    assert "p99.9" in hist.title


def test_bad_inputs_are_clear_errors(tmp_path: Path) -> None:
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"hello": 1}))
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "report", str(p), "--out", str(tmp_path / "o")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "neither a simulation" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "report", str(tmp_path / "missing.json")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "does not exist" in proc.stderr
