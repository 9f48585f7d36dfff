"""Local Planner stepper: tracking, reactive avoidance head-on, non-reactive motion, fault boundary."""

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
    RobotPhase,
    StepStatus,
)
from multiflex_core.plant import PlantParams, PlantState, step

CELL = Path(__file__).resolve().parents[2] / "deploy" / "cells" / "deburr.toml"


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
    return lp, robots, plants, params, cfg


def _run(lp, plants, params, cfg, steps, record=None):
    n = len(plants)
    inp = LocalPlannerInput.zeros(n)
    out = LocalPlannerOutput.zeros(n)
    done = {}
    t = 0.0
    for k in range(steps):
        inp.t = t
        for i in range(n):
            inp.q[i] = plants[i].q
            inp.dq[i] = plants[i].dq
        st = lp.update(inp, out)
        assert st in (StepStatus.OK, StepStatus.QP_FALLBACK)
        for i in range(n):
            step(plants[i], out.q_cmd[i], cfg.period_s, params[i])
            if out.done_seq[i]:
                done.setdefault(i, []).append((int(out.done_seq[i]), t))
        if record is not None:
            record(k, t, out)
        t += cfg.period_s
    return done


def _goal(cell, robot, station, dz, q_seed):
    T = cell.station(station).pose()
    T[2, 3] += dz
    res = robot.ik(T, q_seed)
    assert res.ok
    return res.q


def test_tracks_an_lspb_trajectory_with_nothing_near(cell):
    lp, robots, plants, params, cfg = _setup(cell)
    r = robots[0]
    q0 = plants[0].q.copy()
    goal = _goal(cell, r, "brush_r1", 0.08, q0)
    lp.set_plan(0, 7, np.vstack([q0, goal]), reactive=True)
    traj = lp._buf[0].plan.trajectory
    errs, lag = [], []

    def rec(k, t, out):
        # the reference the stepper tracks is the trajectory at its own (lag-scaled) time
        qd, dqd = np.zeros(6), np.zeros(6)
        traj.sample(lp._buf[0].tau, qd, dqd)
        errs.append(np.max(np.abs(out.q_cmd[0] - qd)))
        lag.append(t + cfg.period_s - lp._buf[0].tau)

    steps = int((traj.duration + 1.0) / cfg.period_s)
    done = _run(lp, plants, params, cfg, steps, rec)
    assert done.get(0) == [(7, done[0][0][1])], "done reported exactly once"
    assert lp.counters()["oscillations"] == 0
    assert np.max(np.abs(plants[0].q - goal)) < 5e-3
    assert max(errs) < 0.05, f"tracking error {max(errs):.4f} rad"
    assert lag[-1] < 0.1, f"the reference was held back {lag[-1]:.3f} s on a free path"
    # the commanded stream respects the velocity and acceleration limits
    assert np.all(np.abs(lp.dq[0]) <= r.dq_max + 1e-9)


def test_two_robots_head_on_keep_d_eq_and_settle(cell):
    lp, robots, plants, params, cfg = _setup(cell)
    goals = [_goal(cell, r, "wheel", 0.10, plants[i].q) for i, r in enumerate(robots)]
    for i in range(2):
        lp.set_plan(i, i + 1, np.vstack([plants[i].q, goals[i]]), reactive=True)
    dist, speed = [], []

    def rec(k, t, out):
        dist.append(float(out.min_distance.min()))
        speed.append(float(np.max(np.abs(lp.dq))))

    _run(lp, plants, params, cfg, 1500, rec)
    dmin = min(d for d in dist if np.isfinite(d))
    assert dmin >= cfg.d_eq - cfg.mu, f"came to {dmin:.4f} m < d_eq - mu"
    assert lp.counters()["qp_fallbacks"] == 0
    # settled: the last second is nearly still, and the distance does not oscillate
    tail = int(1.0 / cfg.period_s)
    assert max(speed[-tail:]) < 0.05
    assert lp.counters()["oscillations"] <= 1, "the blocked robot may be pushed back once, not back and forth"
    d_tail = np.array(dist[-tail:])
    assert d_tail.max() - d_tail.min() < 0.005


def test_non_reactive_motion_has_no_collision_rows(cell):
    lp, robots, plants, params, cfg = _setup(cell)
    goal = _goal(cell, robots[0], "feeder", 0.08, plants[0].q)
    lp.set_plan(0, 3, np.vstack([plants[0].q, goal]), reactive=False)
    rows = []
    _run(lp, plants, params, cfg, 200, lambda k, t, out: rows.append(int(out.n_rows[0])))
    assert max(rows) == 0


def test_hold_plan_never_reports_done_and_holds(cell):
    lp, robots, plants, params, cfg = _setup(cell)
    q0 = plants[0].q.copy()
    lp.set_plan(0, 5, q0[None, :], reactive=True, hold_only=True)
    done = _run(lp, plants, params, cfg, 250)
    assert 0 not in done
    assert np.max(np.abs(plants[0].q - q0)) < 1e-6


def test_unexpected_exception_becomes_fault_and_decelerates(cell):
    lp, robots, plants, params, cfg = _setup(cell, statics=False)
    goal = _goal(cell, robots[0], "brush_r1", 0.08, plants[0].q)
    lp.set_plan(0, 1, np.vstack([plants[0].q, goal]), reactive=True)
    _run(lp, plants, params, cfg, 150)  # moving now
    v0 = lp.dq[0].copy()
    assert np.max(np.abs(v0)) > 0.1

    def boom(*args):
        raise RuntimeError("injected")

    lp._pair_cc = boom  # the distance kernel fails inside the period
    inp = LocalPlannerInput.zeros(2)
    out = LocalPlannerOutput.zeros(2)
    st = lp.update(inp, out)
    assert st == StepStatus.FAULT
    assert out.phase[0] == int(RobotPhase.FAULT)
    dv = np.abs(lp.dq[0] - v0)
    assert np.all(dv <= robots[0].ddq_max * cfg.period_s + 1e-9), "deceleration within limits"
    assert np.all(np.abs(lp.dq[0]) <= np.abs(v0) + 1e-12)
    assert lp.counters()["faults"] == 1


def test_oscillation_is_detected_and_counted(cell):
    """A robot pushed away from its goal again and again counts each retreat."""
    lp, robots, plants, params, cfg = _setup(cell, statics=False)
    q0 = plants[0].q.copy()
    goal = q0.copy()
    goal[0] += 0.6
    lp.set_plan(0, 1, np.vstack([q0, goal]), reactive=True)
    _run(lp, plants, params, cfg, 100)
    # emulate being pushed back twice (as a stronger reactive constraint would): the robot
    # and its command both (a command moved without the robot is a following error, which
    # the stepper now waits out instead of moving)
    for _ in range(2):
        lp.q[0] = q0
        lp.dq[0] = 0.0
        plants[0].q[:] = q0
        plants[0].dq[:] = 0.0
        plants[0].q_cmd_prev[:] = q0
        _run(lp, plants, params, cfg, 60)
    assert lp.counters()["oscillations"] >= 2


def _robot_distance(robots, qs):
    """Smallest capsule–capsule distance between robot 0 and robot 1 at joints qs."""
    from multiflex_core.geometry import all_pairs_capsule_capsule

    caps = []
    for r, q in zip(robots, qs, strict=True):
        r.update(q)
        caps.append(r.capsules_cached().copy())
    na, nb = caps[0].shape[0], caps[1].shape[0]
    D, PA, PB = np.zeros((na, nb)), np.zeros((na, nb, 3)), np.zeros((na, nb, 3))
    all_pairs_capsule_capsule(caps[0], robots[0].capsule_radius, caps[1], robots[1].capsule_radius, D, PA, PB)
    return float(D[np.outer(robots[0].capsule_active, robots[1].capsule_active)].min())


@pytest.mark.parametrize("period_ms", [1.0, 4.0])
def test_robots_at_rest_inside_d_eq_retreat(cell, period_ms):
    """Two holding robots 2.8 cm apart (inside d_eq) must separate to d_eq − mu, at any period.

    Regression: the relaxation lowered every row that joint-wise full braking violates to
    what braking gives — for a robot at rest that is "do not approach", so a robot inside
    d_eq was never asked to retreat (the soak job reached 2.8 cm at 1 ms this way).
    """
    lp, robots, plants, params, cfg = _setup(cell, statics=False, period_ms=period_ms)
    homes = [p.q.copy() for p in plants]
    goals = [_goal(cell, r, "wheel", 0.10, homes[i]) for i, r in enumerate(robots)]
    for i in range(2):  # both 58.5 % of the way to the shared station: 2.8 cm apart
        plants[i].q[:] = homes[i] + 0.585 * (goals[i] - homes[i])
        lp.resync(i, plants[i].q)
    d0 = _robot_distance(robots, [p.q for p in plants])
    assert d0 < cfg.d_eq - cfg.mu
    dist = []
    _run(lp, plants, params, cfg, int(round(0.5 / cfg.period_s)),
         lambda k, t, out: dist.append(_robot_distance(robots, [p.q for p in plants])))  # fmt: skip
    assert dist[-1] >= cfg.d_eq - cfg.mu, f"still {dist[-1]:.4f} m apart after 0.5 s (start {d0:.4f} m)"
    assert min(dist) >= d0 - 1e-4, "retreating, never closer"
    assert lp.counters()["qp_fallbacks"] == 0
    for i, r in enumerate(robots):
        assert np.all(np.abs(lp.dq[i]) <= r.dq_max + 1e-9)


def test_relaxation_keeps_the_qp_feasible_and_decelerates_along_the_row(cell):
    """Rows that full braking violates are lowered only to what one period can give.

    Every relaxed row set admits one common command (the QP never falls back), and a single
    violated row asks for at least ``escape_decel_mps2`` of deceleration along it when the
    acceleration limits allow it, even where joint-wise braking would hardly slow it down.
    """
    from multiflex_core.local_planner import _relax_rows
    from multiflex_core.local_qp import LocalQP, QPStatus

    r = cell.build_robots()[0]
    cfg = LocalPlannerConfig.from_mapping({**dict(cell.local_planner), "period_ms": 1.0})
    T = cfg.period_s
    qp = LocalQP(cfg.qp_config(), r.q_min, r.q_max, r.dq_max, r.ddq_max)
    rng = np.random.default_rng(3)
    work = np.zeros((5, 6))
    out = np.zeros(6)
    mid = 0.5 * (r.q_min + r.q_max)
    span = 0.5 * (r.q_max - r.q_min)
    for _ in range(300):
        n = int(rng.integers(1, 8))
        q = mid + rng.uniform(-0.9, 0.9, 6) * span
        dq = rng.uniform(-0.6, 0.6, 6) * r.dq_max
        G = np.zeros((cfg.max_rows, 6))
        G[:n] = rng.normal(size=(n, 6)) * 0.3
        h = np.zeros(cfg.max_rows)
        h[:n] = G[:n] @ dq + rng.uniform(-1.0, 0.2, n)  # most rows violated by braking
        src = rng.choice(np.array([-1, 1], dtype=np.int64), size=cfg.max_rows)  # static / robot rows
        _relax_rows(n, src, G, h, q, dq, r.q_min, r.q_max, r.dq_max, r.ddq_max, T, 1e-6,
                    cfg.escape_decel_mps2, work)  # fmt: skip
        st = qp.solve(q, dq, q, np.zeros(6), G, h, n, out)
        assert st >= 0, f"relaxed rows infeasible: {QPStatus(st).name}"
    # one row whose joints brake against each other: joint-wise braking keeps G·q̇ unchanged
    q = mid.copy()
    dq = np.array([1.0, -1.0, 0.0, 0.0, 0.0, 0.0])
    G = np.zeros((cfg.max_rows, 6))
    G[0, :2] = [0.3, 0.3 * r.ddq_max[0] / r.ddq_max[1]]  # braking j0 and j1 cancels along G
    h = np.full(cfg.max_rows, 0.0)
    h[0] = -1.0  # the barrier asks for a fast retreat
    src = np.full(cfg.max_rows, 1, dtype=np.int64)
    _relax_rows(1, src, G, h, q, dq, r.q_min, r.q_max, r.dq_max, r.ddq_max, T, 1e-6, cfg.escape_decel_mps2, work)
    g_v = float(G[0] @ dq)
    assert h[0] <= g_v - cfg.escape_decel_mps2 * T + 1e-9, "the row must decelerate, not just brake joint-wise"
    st = qp.solve(q, dq, q, np.zeros(6), G, h, 1, out)
    assert st >= 0
    assert float(G[0] @ out) <= h[0] + 1e-9


def test_warm_up_runs_the_row_kernels_and_changes_nothing(cell):
    """``warm_up`` (the RT process calls it before its first deadline) must leave the planner
    exactly as it was: a run after it equals a run without it, bit for bit."""
    runs = []
    for warm in (False, True):
        lp, robots, plants, params, cfg = _setup(cell)
        if warm:
            before = lp.counters()
            lp.warm_up()
            assert lp.counters() == before
        goals = [_goal(cell, r, "wheel", 0.10, plants[i].q) for i, r in enumerate(robots)]
        for i in range(2):
            lp.set_plan(i, i + 1, np.vstack([plants[i].q, goals[i]]), reactive=True)
        trace: list[np.ndarray] = []
        _run(lp, plants, params, cfg, 400, lambda k, t, out, tr=trace: tr.append(out.q_cmd.copy()))
        runs.append((np.array(trace), lp.counters(), lp.q.copy()))
    (a, ca, qa), (b, cb, qb) = runs
    assert np.array_equal(a, b) and ca == cb and np.array_equal(qa, qb)
    assert ca["relaxed_rows"] > 0  # the rows (and their kernels) were in use


def test_mixed_joint_counts_viper_and_panda_share_one_planner():
    """A 6-axis and a 7-axis robot in one planner: (R, nq_max) arrays, each robot in its first
    nq columns; both reach their goals at once, clear of each other and of the statics."""
    mixed = load_cell(CELL.parent / "mixed.toml")
    robots = mixed.build_robots()
    assert [r.nq for r in robots] == [6, 7]
    cfg = LocalPlannerConfig.from_mapping(dict(mixed.local_planner))
    lp = LocalPlanner(robots, mixed.build_statics(), cfg)
    assert lp.nq == (6, 7) and lp.nq_max == 7 and lp.q.shape == (2, 7)
    plants = [PlantState(mixed.robot(r.name).home_q()) for r in robots]
    params = [PlantParams.from_model(r) for r in robots]
    for i, p in enumerate(plants):
        lp.resync(i, p.q)
    with pytest.raises(ValueError, match="has 7 joints"):
        lp.set_plan(1, 1, np.zeros((2, 6)), reactive=True)  # a 6-joint path for the Panda
    # the Viper to its brush, the Panda to the shared feeder, at once (reactive)
    goals = [
        _goal(mixed, robots[0], "brush_viper", 0.08, plants[0].q),
        _goal(mixed, robots[1], "feeder", 0.08, plants[1].q),
    ]
    for i in range(2):
        lp.set_plan(i, 1, np.vstack([plants[i].q, goals[i]]), reactive=True)
    inp = LocalPlannerInput.zeros(2, lp.nq_max)
    out = LocalPlannerOutput.zeros(2, lp.nq_max)
    seps = []
    t = 0.0
    from multiflex_core.monitor import ClearanceMonitor

    mon = ClearanceMonitor(robots, mixed.build_statics(), cfg.d_eq, cfg.mu, d_react=cfg.d_react)
    for _ in range(int(8.0 / cfg.period_s)):
        inp.t = t
        for i in range(2):
            inp.q[i, : robots[i].nq] = plants[i].q
            inp.dq[i, : robots[i].nq] = plants[i].dq
        st = lp.update(inp, out)
        assert st in (StepStatus.OK, StepStatus.QP_FALLBACK)
        assert out.q_cmd[0, 6] == 0.0 and lp.q[0, 6] == 0.0  # the Viper's padding column
        for i in range(2):
            step(plants[i], out.q_cmd[i, : robots[i].nq], cfg.period_s, params[i])
        seps.append(mon.update(t, [p.q for p in plants], np.ones(2, bool)).separation)
        t += cfg.period_s
    assert min(seps) >= cfg.d_eq - cfg.mu
    errs = [float(np.max(np.abs(plants[i].q - goals[i]))) for i in range(2)]
    assert max(errs) < 1e-3, errs  # both arrived
    assert all(int(out.phase[i]) == int(RobotPhase.DONE) for i in range(2))
    assert lp.counters()["faults"] == 0
