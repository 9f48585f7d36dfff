"""Local Planner clearance guarantee and oscillation signal (issue 10 item 2, issue 11 item 6).

Adversarial references the Global Planner would never hand out — a straight line through a
fixture at full joint speed, two arms driven through each other head-on, random straight
joint-space lines — must keep every robot–static and robot–robot distance ≥ d_eq − μ while
the collision rows are on, at 1, 4 and 16 ms, with the QP feasible (no fallback). The
guarantee and its assumptions are in ``multiflex_core/local_planner.py`` and
``deploy/safety.md`` ("Clearance guarantee").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from multiflex_core.cell import load_cell
from multiflex_core.geometry import StaticObstacles
from multiflex_core.local_planner import (
    LocalPlanner,
    LocalPlannerConfig,
    LocalPlannerInput,
    LocalPlannerOutput,
    StepStatus,
)
from multiflex_core.monitor import ClearanceMonitor
from multiflex_core.plant import PlantParams, PlantState, step

CELL = Path(__file__).resolve().parents[2] / "deploy" / "cells" / "deburr.toml"
PERIODS_MS = (1.0, 4.0, 16.0)
# references at the joint limits, and none of the reference-side help (speed-and-separation
# slow-down, waiting for a lagging robot): the collision rows alone must keep the distance
ADVERSARIAL = {
    "traj_speed_scale": 1.0,
    "traj_accel_scale": 1.0,
    "brake_decel_mps2": 0.0,
    "lag_start_rad": 10.0,
    "lag_stop_rad": 20.0,
    "lag_start_near_rad": 10.0,
    "lag_stop_near_rad": 20.0,
}


@pytest.fixture(scope="module")
def cell():
    return load_cell(CELL)


def _setup(cell, statics=True, **over):
    robots = cell.build_robots()
    st = cell.build_statics() if statics else StaticObstacles.empty()
    cfg = LocalPlannerConfig.from_mapping({**dict(cell.local_planner), **over})
    lp = LocalPlanner(robots, st, cfg)
    plants = [PlantState(cell.robot(r.name).home_q()) for r in robots]
    params = [PlantParams.from_model(r) for r in robots]
    for i, p in enumerate(plants):
        lp.resync(i, p.q)
    mon = ClearanceMonitor(cell.build_robots(), st, cfg.d_eq, cfg.mu, decimate=10**9)
    return lp, robots, plants, params, cfg, mon


def _run(lp, plants, params, cfg, mon, steps, on_step=None):
    """Run ``steps`` periods; the monitor measures the plants (the measured state) every period.

    Returns (min separation, min clearance, QP fallbacks seen in the outputs).
    """
    n = len(plants)
    inp = LocalPlannerInput.zeros(n)
    out = LocalPlannerOutput.zeros(n)
    reactive = np.ones(n, dtype=bool)
    qs = np.zeros((n, 6))
    sep = clr = np.inf
    fallbacks = 0
    t = 0.0
    for k in range(steps):
        inp.t = t
        for i in range(n):
            inp.q[i] = plants[i].q
            inp.dq[i] = plants[i].dq
        st = lp.update(inp, out)
        assert st in (StepStatus.OK, StepStatus.QP_FALLBACK)
        fallbacks += int(np.sum(out.qp_status < 0))
        for i in range(n):
            step(plants[i], out.q_cmd[i], cfg.period_s, params[i])
            qs[i] = plants[i].q
        s, c = mon.distances(qs, reactive)
        sep = min(sep, s)
        clr = min(clr, c)
        if on_step is not None:
            on_step(k, t, out)
        t += cfg.period_s
    return sep, clr, fallbacks


def _ik(cell, robot, station, dz, q_seed, dx=0.0, dy=0.0):
    T = cell.station(station).pose()
    T[0, 3] += dx
    T[1, 3] += dy
    T[2, 3] += dz
    res = robot.ik(T, q_seed)
    assert res.ok
    return res.q


def _steps(lp, i, extra_s, cfg):
    return int((lp._buf[i].plan.trajectory.duration + extra_s) / cfg.period_s)


@pytest.mark.parametrize("start", ["above", "home"])
@pytest.mark.parametrize("period_ms", PERIODS_MS)
def test_straight_line_through_the_feeder_at_full_speed_keeps_clearance(cell, period_ms, start):
    """r1 is driven in a straight joint-space line, from 0.35 m above the feeder box or from
    its home pose, down through the feeder (the goal puts the tool 14 cm below the table
    top) at full joint speed: the braking barrier must stop it at d_eq − μ at the latest.

    Before the braking barrier, static rows started at d_react_static = 0.10 m with no
    closing-speed handling, and the arm went 6–9 cm into the feeder."""
    lp, robots, plants, params, cfg, mon = _setup(cell, period_ms=period_ms, **ADVERSARIAL)
    r = robots[0]
    q_top = _ik(cell, r, "feeder", 0.35, plants[0].q)
    q_low = _ik(cell, r, "feeder", -0.30, q_top)
    if start == "above":
        plants[0] = PlantState(q_top)  # (a fresh plant: its command history starts here)
        lp.resync(0, q_top)
    lp.set_plan(0, 1, np.vstack([plants[0].q, q_low]), reactive=True)
    peak = []
    sep, clr, fb = _run(lp, plants, params, cfg, mon, _steps(lp, 0, 0.5, cfg),
                        lambda k, t, out: peak.append(float(np.max(np.abs(lp.dq[0]) / r.dq_max))))  # fmt: skip
    assert max(peak) > 0.5, "the reference must be fast (it drives the arm at speed)"
    assert clr >= cfg.d_eq - cfg.mu, f"{period_ms} ms: came to {clr:.4f} m of a fixture"
    assert fb == 0 and lp.counters()["qp_fallbacks"] == 0


@pytest.mark.parametrize("period_ms", PERIODS_MS)
def test_two_arms_head_on_at_full_speed_keep_separation(cell, period_ms):
    """Both arms are driven through each other (each one's goal beyond the other's tool) at
    full joint speed: the robot–robot rows must brake both before d_eq − μ."""
    lp, robots, plants, params, cfg, mon = _setup(
        cell, statics=False, period_ms=period_ms, **ADVERSARIAL
    )
    # r1's goal is on r2's side of the wheel station and vice versa (robots face each other)
    goals = [
        _ik(cell, robots[0], "wheel", 0.15, plants[0].q, dx=0.10, dy=0.30),
        _ik(cell, robots[1], "wheel", 0.15, plants[1].q, dx=-0.10, dy=0.30),
    ]
    for i in range(2):
        lp.set_plan(i, i + 1, np.vstack([plants[i].q, goals[i]]), reactive=True)
    peak = []
    sep, clr, fb = _run(lp, plants, params, cfg, mon, _steps(lp, 0, 1.0, cfg),
                        lambda k, t, out: peak.append(float(np.max(np.abs(lp.dq[0]) / robots[0].dq_max))))  # fmt: skip
    assert max(peak) > 0.5
    assert sep >= cfg.d_eq - cfg.mu, f"{period_ms} ms: the arms came to {sep:.4f} m"
    assert fb == 0 and lp.counters()["qp_fallbacks"] == 0


def test_random_straight_references_at_full_speed_keep_clearance(cell):
    """Seeded property test: 30 random pairs of straight joint-space references at full speed
    from random collision-free starts, periods cycling through 1, 4 and 16 ms, with the cell's
    fixtures: no distance below d_eq − μ and the QP never falls back."""
    rng = np.random.default_rng(20261217)
    robots0 = cell.build_robots()
    lo = np.array([r.q_min for r in robots0])
    hi = np.array([r.q_max for r in robots0])
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    probe = ClearanceMonitor(cell.build_robots(), cell.build_statics(), 0.04, 0.005, decimate=10**9)
    worst = []
    for case in range(30):
        period_ms = PERIODS_MS[case % 3]
        while True:  # a start with every distance above d_eq (+ 1 cm)
            q0 = mid + rng.uniform(-0.7, 0.7, (2, 6)) * half
            s0, c0 = probe.distances(q0, np.ones(2, dtype=bool))
            if min(s0, c0) > 0.05:
                break
        q1 = mid + rng.uniform(-0.7, 0.7, (2, 6)) * half
        lp, robots, plants, params, cfg, mon = _setup(cell, period_ms=period_ms, **ADVERSARIAL)
        for i in range(2):
            plants[i] = PlantState(q0[i])
            lp.resync(i, q0[i])
            lp.set_plan(i, i + 1, np.vstack([q0[i], q1[i]]), reactive=True)
        horizon = min(
            1.5, max(lp._buf[0].plan.trajectory.duration, lp._buf[1].plan.trajectory.duration)
        )
        sep, clr, fb = _run(lp, plants, params, cfg, mon, int(horizon / cfg.period_s))
        worst.append((min(sep, clr), case, period_ms, fb))
    bad = [w for w in worst if w[0] < 0.04 - 0.005 or w[3]]
    assert not bad, f"(distance, case, period_ms, fallbacks) below d_eq - mu or falling back: {bad}"


def test_standoff_counts_oscillations_and_reports_no_progress(cell):
    """A constructed standoff: r1's goal (above the wheel) lies on r2's path, which sweeps
    back and forth through it (non-reactive, so r2 does not give way). r1 is pushed back
    from its goal again and again without progress: that is an oscillation, unlike the
    single yield of ordinary interaction. The per-robot outputs show the standoff: collision
    rows active and a growing time without progress."""
    lp, robots, plants, params, cfg, mon = _setup(cell, statics=False)
    g1 = _ik(cell, robots[0], "wheel", 0.10, plants[0].q)
    ends = [_ik(cell, robots[1], "wheel", 0.10, plants[1].q, dy=dy) for dy in (0.10, -0.10)]
    lp.set_plan(0, 1, np.vstack([plants[0].q, g1]), reactive=True)
    n = len(plants)
    inp = LocalPlannerInput.zeros(n)
    out = LocalPlannerOutput.zeros(n)
    no_progress, active = 0.0, 0
    t, seq, leg = 0.0, 10, 1.0
    steps = int(8.0 / cfg.period_s)
    for _ in range(steps):
        if t >= (seq - 10) * leg:  # a new sweep leg every second
            lp.set_plan(1, seq, np.vstack([lp.q[1], ends[seq % 2]]), reactive=False)
            seq += 1
        inp.t = t
        for i in range(n):
            inp.q[i] = plants[i].q
            inp.dq[i] = plants[i].dq
        lp.update(inp, out)
        for i in range(n):
            step(plants[i], out.q_cmd[i], cfg.period_s, params[i])
        assert out.done_seq[0] == 0, "r1 cannot reach a goal that r2 keeps sweeping through"
        no_progress = max(no_progress, float(out.no_progress_s[0]))
        active += int(out.rows_active[0])
        t += cfg.period_s
    assert lp.counters()["oscillations"] >= 2
    assert no_progress > 1.0
    assert active > 0.5 * steps


def test_a_single_push_back_is_not_an_oscillation(cell):
    """Ordinary interaction — one robot yields once, then goes on — is not counted; a second
    push-back without progress makes it an oscillation episode (both push-backs count)."""
    lp, robots, plants, params, cfg, mon = _setup(cell, statics=False)
    q0 = plants[0].q.copy()
    goal = q0.copy()
    goal[0] += 0.6
    lp.set_plan(0, 1, np.vstack([q0, goal]), reactive=True)
    inp = LocalPlannerInput.zeros(2)
    out = LocalPlannerOutput.zeros(2)

    def run(steps, t0):
        for k in range(steps):
            inp.t = t0 + k * cfg.period_s
            for i in range(2):
                inp.q[i] = plants[i].q
                inp.dq[i] = plants[i].dq
            lp.update(inp, out)
            for i in range(2):
                step(plants[i], out.q_cmd[i], cfg.period_s, params[i])
        return t0 + steps * cfg.period_s

    def push_back():  # the robot and its command (a command moved alone is a following error)
        lp.q[0] = q0
        lp.dq[0] = 0.0
        plants[0].q[:] = q0
        plants[0].dq[:] = 0.0
        plants[0].q_cmd_prev[:] = q0

    t = run(100, 0.0)
    push_back()  # pushed back once (as a stronger reactive constraint would)
    t = run(60, t)
    assert lp.counters()["oscillations"] == 0
    assert out.no_progress_s[0] > 0.0
    push_back()  # and again, without having made progress in between
    run(60, t)
    assert lp.counters()["oscillations"] == 2


# ----------------------------------------------------------------------------- following error
def _stalled_following_error(cell, follow_tol_rad: float, period_ms: float) -> tuple[float, int]:
    """r1 swings its base and wrist at full speed; its setpoint stream stalls for 60 ms
    mid-motion (the loop does not run, the controller holds the last setpoint); returns the
    largest distance of the measured joints from the commanded state after the stall [rad]
    and the periods the guard held the reference."""
    lp, robots, plants, params, cfg, _ = _setup(
        cell, statics=False, period_ms=period_ms, follow_tol_rad=follow_tol_rad
    )
    T = cfg.period_s
    q0 = plants[0].q.copy()
    goal = q0 + np.radians([100.0, 0.0, 0.0, 0.0, 0.0, 300.0])
    lp.set_plan(0, 1, np.vstack([q0, goal]), reactive=True)
    n = len(plants)
    inp = LocalPlannerInput.zeros(n)
    out = LocalPlannerOutput.zeros(n)
    for i in range(n):
        out.q_cmd[i] = plants[i].q
    stall = range(int(0.15 / T), int(0.15 / T) + max(1, int(0.06 / T)))
    worst = 0.0
    for k in range(int(3.0 / T)):
        if k not in stall:
            inp.t = k * T
            for i in range(n):
                inp.q[i] = plants[i].q
                inp.dq[i] = plants[i].dq
            assert lp.update(inp, out) in (StepStatus.OK, StepStatus.QP_FALLBACK)
        for i in range(n):
            step(plants[i], out.q_cmd[i], T, params[i])
        if k > stall[-1]:
            worst = max(worst, float(np.max(np.abs(plants[0].q - out.q_cmd[0]))))
    assert np.max(np.abs(plants[0].q - goal)) < 1e-2  # it still gets there
    return worst, int(lp.follow_holds[0])


@pytest.mark.parametrize("period_ms", PERIODS_MS)
def test_a_robot_that_fell_behind_its_setpoints_is_waited_for(cell, period_ms):
    """After a stalled stream the robot is behind its commands (it braked while the controller
    held); the stepper must not run on ahead of it (its collision rows are computed for the
    commanded state): it holds the reference and brakes the command until the robot has
    caught up, where without the guard the command keeps its whole lead."""
    guarded, holds = _stalled_following_error(cell, 0.05, period_ms)
    unguarded, holds0 = _stalled_following_error(cell, 0.0, period_ms)
    assert holds > 0 and holds0 == 0
    # the command cannot stop at once (the stream must stay within the acceleration limits),
    # so some lag remains; it must be clearly smaller than the lead an unguarded command builds
    assert guarded < 0.8 * unguarded, (guarded, unguarded)
