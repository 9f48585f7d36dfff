"""Smoke test of ``multiflex bench motion`` (services.bench.motion) at tiny sizes.

Checks that the JSON object has the documented keys and sane values; never asserts an
absolute time. Also: the collision checker agrees with the roadmap's own checks, and a
missing OMPL gives null RRTConnect figures with a note instead of a crash.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.bench import motion

CELL = Path(__file__).resolve().parents[2] / "deploy" / "cells" / "deburr.toml"
KEYS = (
    "cycle_compute_p50_us", "cycle_compute_p99_us", "qp_p50_us", "qp_p99_us", "qp_max_rel_error",
    "replan_p50_ms", "replan_p95_ms", "replan_success", "rrtconnect_p50_ms", "rrtconnect_p95_ms",
    "rrtconnect_success", "roadmap_vertices",
)  # fmt: skip


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("roadmaps")


@pytest.fixture(scope="module")
def result(cache_dir: Path) -> tuple[dict, str]:
    args = argparse.Namespace(
        cell=CELL, queries=4, cycles=300, vertices=150, cache_dir=cache_dir, json=True,
        rrt_time_s=0.3, quiet=True,
    )  # fmt: skip
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = motion.main(args)
    assert rc == 0
    return json.loads(buf.getvalue()), buf.getvalue()


def _pos(x: object) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_json_has_the_keys_and_sane_values(result: tuple[dict, str]) -> None:
    r, raw = result
    assert raw.count("\n") == 1, "one JSON object on one line"
    for k in KEYS:
        assert k in r, k
    assert r["cycles"] == 300
    assert (
        _pos(r["cycle_compute_p50_us"]) and r["cycle_compute_p99_us"] >= r["cycle_compute_p50_us"]
    )
    assert _pos(r["qp_p50_us"]) and r["qp_p99_us"] >= r["qp_p50_us"]
    assert r["qp_problems"] == 2 * 300
    assert r["qp_compared"] > 0
    # agreement with the reference within 1e-6, except where quadprog itself is the less
    # accurate one: ours is then feasible with an objective <= quadprog's
    assert r["qp_max_rel_error"] < 1e-5 or (
        r["qp_disagreements_over_1e-6"] == r["qp_disagreements_ours_optimal"]
    ), (r["qp_max_rel_error"], r["qp_disagreements_over_1e-6"], r["qp_disagreements_ours_optimal"])
    assert r["cycle_rows_active_fraction"] > 0.5, "the robots are close: collision rows are active"
    assert r["same_run_recorded"], "the recording run reproduces the timed run"
    assert r["roadmap_vertices"] >= 150 and r["queries"] == 4
    assert _pos(r["replan_p50_ms"]) and r["replan_p95_ms"] >= r["replan_p50_ms"]
    assert 0.0 <= r["replan_success"] <= 1.0
    if r["rrtconnect_p50_ms"] is None:  # ompl not installed: a note says so
        assert "OMPL" in r["rrtconnect_note"]
    else:
        assert _pos(r["rrtconnect_p50_ms"]) and r["rrtconnect_p95_ms"] >= r["rrtconnect_p50_ms"]
        assert 0.0 <= r["rrtconnect_success"] <= 1.0
    table = motion.format_table(r)
    assert "RRTConnect" in table and "cycle compute" in table


def test_checker_matches_the_roadmap_model(cache_dir: Path) -> None:
    """Configurations the exact checker accepts pass the roadmap's start/goal check and the
    other way round (no other robot; same statics, margin and self-collision pairs)."""
    from multiflex_core.cell import load_cell

    cell = load_cell(CELL)
    models = cell.build_robots()
    rm, _, cached = motion._roadmap(cell, models, 150, cache_dir, motion._Progress(False))
    assert cached
    chk = motion.ExactChecker(
        models[0], rm.obstacles, rm.self_pairs, rm.config.margin_m, rm.step, rm.config.max_refine
    )
    rng = np.random.default_rng(3)
    agree = 0
    for _ in range(150):
        q = rng.uniform(models[0].q_min, models[0].q_max)
        mine = chk.state_valid(q)
        theirs = rm.segment_free(q, q)
        agree += mine == theirs
    assert agree >= 148


def test_without_ompl_the_figures_are_null(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(
        motion, "_ompl", lambda: (None, "ModuleNotFoundError: No module named 'ompl'")
    )
    rr, ver, note = motion._bench_rrt([], None, np.ones(6), 0.1, 0, motion._Progress(False))  # type: ignore[arg-type]
    assert rr is None and "OMPL not available" in note
