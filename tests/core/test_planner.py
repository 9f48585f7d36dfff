"""CellPlanner.for_cell: the one wiring of the planner from a cell (simulation and service)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from multiflex_core.cell import CellInfoView, load_cell
from multiflex_core.job_file import parse_job
from multiflex_core.local_planner import LocalPlannerConfig
from multiflex_core.planner import INFLATE_MARGIN_M, CellPlanner, interlock_zone_of

CELL = load_cell(Path(__file__).resolve().parents[2] / "deploy" / "cells" / "deburr.toml")
JOB = parse_job(
    {"tasks": [{"id": "wait", "subtasks": [{"type": "Idle", "duration_s": 0.1}]}]},
    CellInfoView(CELL),
)


class FakePlanner:
    def __init__(self, robot: Any) -> None:
        self.robot = robot


def planners() -> dict[str, FakePlanner]:
    return {n: FakePlanner(CELL.build_robot(n)) for n in CELL.robot_names}


def test_for_cell_wires_from_the_cell() -> None:
    ps = planners()
    cp = CellPlanner.for_cell(CELL, JOB, ps)
    d_eq = LocalPlannerConfig.from_mapping(dict(CELL.local_planner)).d_eq
    cc = cp.cfg.coordinator
    assert cc.inflate_m == pytest.approx(
        float(CELL.planner.get("inflate_m", d_eq + INFLATE_MARGIN_M))
    )
    assert cc.body_inflate_m == pytest.approx(float(CELL.planner.get("body_inflate_m", d_eq)))
    assert cc.interlock_zone is None and cp.cfg.mode == "multiflex"
    assert cp.cfg.cycle_s == pytest.approx(float(CELL.planner.get("cycle_ms", 40.0)) / 1000.0)
    assert set(cp.robot_names) == set(CELL.robot_names)
    for n in CELL.robot_names:
        assert cp.models[n] is ps[n].robot  # the planners' models (holding state shared)
        np.testing.assert_allclose(cp.park[n], CELL.robot(n).home_q())
    # the highest priority first
    prios = [CELL.robot(n).priority for n in cp.robot_names]
    assert prios == sorted(prios, reverse=True)


def test_for_cell_overrides() -> None:
    ps = planners()
    r1 = CELL.robot_names[0]
    cp = CellPlanner.for_cell(
        CELL, JOB, {r1: ps[r1]}, cycle_s=0.1, mode="interlock", d_eq=0.2, event_times={}
    )
    assert cp.robot_names == (r1,) and cp.cfg.cycle_s == 0.1 and cp.cfg.mode == "interlock"
    assert cp.cfg.coordinator.interlock_zone == interlock_zone_of(CELL)
    if "inflate_m" not in CELL.planner:
        assert cp.cfg.coordinator.inflate_m == pytest.approx(0.2 + INFLATE_MARGIN_M)
    # a cell that sets the inflations wins over d_eq
    cell = dataclasses.replace(
        CELL, planner={**dict(CELL.planner), "inflate_m": 0.07, "body_inflate_m": 0.03}
    )
    cp = CellPlanner.for_cell(cell, JOB, ps, d_eq=0.2)
    assert cp.cfg.coordinator.inflate_m == 0.07 and cp.cfg.coordinator.body_inflate_m == 0.03
