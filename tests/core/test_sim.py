"""Lockstep simulation scenarios on the deburring cell (Task Planner + Coordinator + planners)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from multiflex_core.cell import CellInfoView, load_cell
from multiflex_core.sim import SimConfig, Simulation, build_global_planners
from multiflex_core.tasks import load_job, parse_job

ROOT = Path(__file__).resolve().parents[2]
CELL = ROOT / "deploy" / "cells" / "deburr.toml"
CACHE = ROOT / ".cache" / "roadmaps"

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cell():
    return load_cell(CELL)


@pytest.fixture(scope="module")
def planners(cell):
    models = {n: cell.build_robot(n) for n in cell.robot_names}
    return build_global_planners(cell, models, CACHE)


def _sim(cell, job, planners, **kw):
    for p in planners.values():
        p.robot.set_holding(False)
    return Simulation(cell, job, SimConfig(cache_dir=CACHE, **kw), planners=planners)


def test_deburr_2_completes_without_violations_and_is_deterministic(cell, planners):
    job = load_job(ROOT / "deploy" / "jobs" / "deburr_2.toml", CellInfoView(cell))
    a = _sim(cell, job, planners, seed=3).run().summary
    assert a["completed_tasks"] + a["skipped_tasks"] == a["total_tasks"]
    assert not a["deadlock"]
    # no gear is rejected in deburr_2: exactly the discard branch is skipped
    assert sorted(x["task"] for x in a["skipped"]) == ["discard_1", "discard_2"]
    assert a["clearance_violations"] == 0, a
    assert a["min_separation_m"] >= a["required_clearance_m"]
    types = {e["type"] for e in a["timeline"]}
    assert {"RM", "NRM", "NMA"} <= types
    assert all(e["end_s"] >= e["start_s"] for e in a["timeline"])
    b = _sim(cell, job, planners, seed=3).run().summary
    strip = lambda s: {k: v for k, v in s.items() if not k.startswith("wall")}  # noqa: E731
    assert strip(a) == strip(b), "same seed, same summary"


FEEDER_JOB = """
[job]
name = "both_to_feeder"
[[tasks]]
id = "a"
robots = ["r1"]
subtasks = [
  { type = "RM", goal = { station = "feeder", offset_z = 0.08 } },
  { type = "Idle", duration_s = 1.0 },
  { type = "RM", goal = { joints_deg = [0, -138, 208, 0, 110, 0] } },
]
[[tasks]]
id = "b"
robots = ["r2"]
subtasks = [
  { type = "RM", goal = { station = "feeder", offset_z = 0.08 } },
  { type = "Idle", duration_s = 1.0 },
  { type = "RM", goal = { joints_deg = [0, -138, 208, 0, 110, 0] } },
]
"""


def test_both_robots_sent_to_the_feeder_one_waits(cell, planners):
    job = parse_job(tomllib.loads(FEEDER_JOB), CellInfoView(cell))
    s = _sim(cell, job, planners, max_time_s=60.0).run().summary
    assert s["completed_tasks"] == 2, s["failures"]
    waits = [e for e in s["timeline"] if e["type"] == "Wait"]
    assert waits, "the lower-priority robot must wait for the feeder"
    assert {e["robot"] for e in waits} == {"r2"}, "r1 has the higher priority"
    assert s["clearance_violations"] == 0
    # r2 reaches the feeder only after r1 has left it
    r1_at = [e for e in s["timeline"] if e["robot"] == "r1" and e["task"] == "a"]
    r2_at = [e for e in s["timeline"] if e["robot"] == "r2" and e["task"] == "b" and e["type"] == "RM"]
    assert r2_at[0]["end_s"] > r1_at[1]["end_s"]


NRM_JOB = """
[job]
name = "nrm_through_middle"
[[tasks]]
id = "sweep"
robots = ["r1"]
subtasks = [
  { type = "RM", goal = { station = "wheel", offset_z = 0.10 } },
  { type = "NRM", to = { station = "feeder", offset_z = 0.10 }, speed = 0.3, bundle = "s" },
  { type = "NRM", to = { station = "wheel", offset_z = 0.10 }, speed = 0.3, bundle = "s" },
]
[[tasks]]
id = "cross"
robots = ["r2"]
subtasks = [
  { type = "Idle", duration_s = 0.5 },
  { type = "RM", goal = { station = "feeder", offset_z = 0.10 } },
  { type = "RM", goal = { station = "wheel", offset_z = 0.10 } },
]
"""


def test_nrm_reservation_keeps_the_other_robot_out(cell, planners):
    job = parse_job(tomllib.loads(NRM_JOB), CellInfoView(cell))
    sim = _sim(cell, job, planners, max_time_s=90.0)
    grid = cell.grid()
    intrusions = []
    seen_reservation = []

    def probe(t, sim):
        res = sim.planner.coordinator.reservation("r1")
        st = sim.planner._st["r1"]
        if res is None or st.request is None or st.request.kind.name != "NRM":
            return
        seen_reservation.append(t)
        i = sim.names.index("r2")
        m = sim.monitor.robots[i]
        from multiflex_core.voxels import rasterize_capsules

        idx = rasterize_capsules(grid, m.capsules(sim.plants[i].q), m.capsule_radius)
        if np.any(res[idx]):
            intrusions.append(t)

    s = sim.run(probe).summary
    assert s["completed_tasks"] == 2, s["failures"]
    assert seen_reservation, "r1's NRM ran with a reservation"
    assert not intrusions, f"r2 entered r1's reserved volume at t={intrusions[:3]}"
    assert s["clearance_violations"] == 0


def test_a_stalled_setpoint_stream_does_not_drive_an_arm_into_the_feeder(cell, planners):
    """Regression (the CI soak's 6 clearance violations, r1's finger 2.8 cm into the feeder).

    In the real-time stack the setpoint stream stalls now and then (the loop wakes late, the
    host preempts it); the controller keeps its last setpoint meanwhile. r1 heading for the
    soak's "feeder, offset_z 0.08" goal with r2 resting at home: after a 100 ms stall early
    in the motion the controller's servo caught up on the resumed stream faster than the
    stream itself and overshot its stop by 24 degrees on the shoulder — the tool 11 cm below
    its goal, tilted, the fingers in the feeder (min clearance -0.0281 m, exactly the soak's
    figure). The simulation never stalls, so it never showed it. Here the local planner
    does not run for 100 ms (the plant tracks the last command) at several phases of the
    approach; every run must keep the required clearance."""
    from multiflex_core.local_planner import StepStatus

    home = [0, -138, 208, 0, 110, 0]
    job = parse_job(
        {
            "job": {"name": "stall"},
            "tasks": [
                {"id": "r1_feeder", "robots": ["r1"], "subtasks": [
                    {"type": "RM", "goal": {"station": "feeder", "offset_z": 0.08}},
                    {"type": "Idle", "duration_s": 0.3},
                    {"type": "RM", "goal": {"joints_deg": home}},
                ]},
                {"id": "r2_hold", "robots": ["r2"], "subtasks": [{"type": "Idle", "duration_s": 0.5}]},
            ],
        },
        CellInfoView(cell),
    )  # fmt: skip
    worst = np.inf
    for t_stall in (0.05, 0.1, 0.15, 0.2, 0.3):
        sim = _sim(cell, job, planners, seed=0, max_time_s=30.0)
        real, clk = sim.local.update, sim.clock

        def stalled(inp, out, real=real, clk=clk, t0=t_stall):
            if t0 <= clk.now() < t0 + 0.1:
                return StepStatus.OK  # the loop is late: no new setpoint this period
            return real(inp, out)

        sim.local.update = stalled
        s = sim.run().summary
        assert s["clearance_violations"] == 0, (t_stall, s["min_clearance_m"])
        assert s["completed_tasks"] == 2, s["failures"]
        worst = min(worst, s["min_clearance_m"])
    assert worst >= s["required_clearance_m"]
