"""Tests of multiflex_core.local_qp: the one-step QP, its equivalence to the paper's form,
the collision rows, the fallback, and closed-loop behaviour (tracking, wall, moving obstacle).

The reference is quadprog (Goldfarb-Idnani active set) solving the paper's 12-variable QP
``u = [q̇[k+1], q̈[k+1]]`` with the equality as ``meq = 6`` — an independent solver on the
untransformed problem.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import quadprog

from multiflex_core.errors import ConfigError
from multiflex_core.local_qp import (
    LocalQP,
    LocalQPConfig,
    QPStatus,
    collision_row,
    collision_rows,
)

DEG = math.pi / 180.0
# Viper 650-like limits (reference/viper650.md; acceleration: 500 deg/s², plausible)
Q_MIN = np.array([-170.0, -190.0, -29.0, -190.0, -120.0, -360.0]) * DEG
Q_MAX = np.array([170.0, 45.0, 256.0, 190.0, 120.0, 360.0]) * DEG
DQ_MAX = np.array([328.0, 300.0, 375.0, 375.0, 375.0, 600.0]) * DEG
DDQ_MAX = np.full(6, 500.0 * DEG)
CFG = LocalQPConfig()
T = CFG.period_s
MAX_ROWS = CFG.max_rows


@pytest.fixture(scope="module")
def qp() -> LocalQP:
    return LocalQP(CFG, Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX)


# --------------------------------------------------------------------------------------
# recorded-like problems and the reference solver
# --------------------------------------------------------------------------------------


def _box(q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo = np.maximum.reduce([(Q_MIN - q) / T, -DQ_MAX, dq - DDQ_MAX * T])
    hi = np.minimum.reduce([(Q_MAX - q) / T, DQ_MAX, dq + DDQ_MAX * T])
    return lo, hi


def make_problem(rng: np.random.Generator, m: int | None = None) -> dict[str, np.ndarray]:
    """A problem as the RT loop sees it.

    q within limits (10 %: one joint at its upper limit, speed capped so the limit can be
    kept), q̇ up to 80 % of the limit (10 %: one joint at 99-100 %), q_d/q̇_d one LSPB step
    ahead plus noise, 0-12 collision rows from random unit normals, Jacobians and distances
    in (0, d_react). Rows are placed like a closed loop leaves them: the obstacle velocity is
    chosen so a point inside the box satisfies the row with a small (60 %) or large slack,
    so many rows are active at the optimum and most problems are feasible (the box alone is
    empty in a few %: those exercise the fallback).
    """
    q = rng.uniform(Q_MIN, Q_MAX)
    dq = rng.uniform(-0.8, 0.8, 6) * DQ_MAX
    if rng.uniform() < 0.1:
        j = rng.integers(6)
        dq[j] = np.sign(rng.normal()) * DQ_MAX[j] * rng.uniform(0.99, 1.0)
    if rng.uniform() < 0.1:
        j = rng.integers(6)
        q[j] = Q_MAX[j] - rng.uniform(0.0, 0.01)
        dq[j] = min(dq[j], (Q_MAX[j] - q[j]) / T)
    q_d = q + dq * T + rng.normal(scale=1e-3, size=6)
    dq_d = dq + rng.normal(scale=0.05, size=6)
    m = int(rng.integers(0, 13)) if m is None else m
    lo, hi = _box(q, dq)
    v0 = lo + rng.uniform(0.05, 0.95, 6) * (hi - lo)
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    J = rng.normal(scale=0.3, size=(m, 3, 6))
    dist = rng.uniform(0.0, CFG.d_react, m)
    v_r = np.zeros((m, 3))
    for i in range(m):
        s = (CFG.d_react - dist[i]) / (CFG.d_react - CFG.d_eq)
        h0 = -CFG.alpha * math.log(s)
        g = -normals[i] @ J[i]
        scale = 0.03 if rng.uniform() < 0.6 else 1.0
        slack = rng.uniform(0.0 if scale < 1.0 else 0.03, scale) * np.linalg.norm(g)
        v_r[i] = (h0 - (g @ v0 + slack)) * normals[i]  # -> h = g @ v0 + slack
    return {"q": q, "dq": dq, "q_d": q_d, "dq_d": dq_d, "normals": normals, "J": J,
            "v_r": v_r, "dist": dist}  # fmt: skip


def save_problems(path: Path, problems: list[dict[str, np.ndarray]]) -> None:
    """Record problems (ragged rows flattened with counts) into one .npz."""
    counts = np.array([len(p["dist"]) for p in problems])
    out = {"counts": counts}
    for key in ("q", "dq", "q_d", "dq_d"):
        out[key] = np.stack([p[key] for p in problems])
    for key in ("normals", "J", "v_r", "dist"):
        out[key] = np.concatenate([p[key] for p in problems])
    np.savez_compressed(path, **out)


def load_problems(path: Path) -> list[dict[str, np.ndarray]]:
    with np.load(path) as npz:
        data = {k: npz[k] for k in npz.files}  # NpzFile decompresses on every access
    offs = np.r_[0, np.cumsum(data["counts"])]
    return [
        {**{k: data[k][i] for k in ("q", "dq", "q_d", "dq_d")},
         **{k: data[k][offs[i]:offs[i + 1]] for k in ("normals", "J", "v_r", "dist")}}
        for i in range(len(data["counts"]))
    ]  # fmt: skip


def rows_of(p: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, int]:
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    dist_out = np.zeros(MAX_ROWS)
    n = collision_rows(p["normals"], p["J"], p["v_r"], p["dist"], CFG, G, h, dist_out)
    return G, h, n


def paper_qp(p: dict[str, np.ndarray], G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """The paper's QP in u = [q̇⁺, q̈⁺] with quadprog: min ½uᵀ(2H)u - [0; c]ᵀu, Cᵀu >= b."""
    q, dq = p["q"], p["dq"]
    c = CFG.kp * (p["q_d"] - q) + CFG.kd * (p["dq_d"] - dq)
    H = np.diag(np.r_[np.full(6, CFG.eps), np.ones(6)])
    I, Z = np.eye(6), np.zeros((6, 6))
    C = [np.hstack([I, -T * I]), np.hstack([I, Z]), np.hstack([-I, Z]), np.hstack([I, Z]),
         np.hstack([-I, Z]), np.hstack([Z, I]), np.hstack([Z, -I])]  # fmt: skip
    b = [dq, (Q_MIN - q) / T, -(Q_MAX - q) / T, -DQ_MAX, -DQ_MAX, -DDQ_MAX, -DDQ_MAX]
    if len(h):
        C.append(np.hstack([-G, np.zeros((len(h), 6))]))
        b.append(-h)
    try:
        return quadprog.solve_qp(2.0 * H, np.r_[np.zeros(6), c], np.vstack(C).T,
                                 np.concatenate(b), 6)[0]  # fmt: skip
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


def rel_err(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(x - ref) / np.maximum(1.0, np.abs(ref))))


# --------------------------------------------------------------------------------------
# (a) equivalence with the paper's 12-variable form, (b) bounds
# --------------------------------------------------------------------------------------


def test_equivalent_to_paper_qp_on_recorded_problems(qp: LocalQP, tmp_path: Path) -> None:
    rng = np.random.default_rng(20240611)
    path = tmp_path / "local_qp_problems.npz"
    save_problems(path, [make_problem(rng) for _ in range(1250)])
    problems = load_problems(path)

    out = np.zeros(6)
    compared = with_rows = active_rows = infeasible = 0
    worst_v = worst_a = 0.0
    for p in problems:
        G, h, n = rows_of(p)
        status = qp.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, n, out)
        ref = paper_qp(p, G[:n], h[:n])
        if ref is None:
            assert status == QPStatus.FALLBACK_INFEASIBLE
            infeasible += 1
            continue
        assert status == (QPStatus.OK if n else QPStatus.NO_ROWS)
        ddq = (out - p["dq"]) / T
        worst_v = max(worst_v, rel_err(out, ref[:6]))
        worst_a = max(worst_a, rel_err(ddq, ref[6:]))
        compared += 1
        with_rows += n > 0
        active_rows += qp.stats.active_rows > 0
    assert compared >= 1000
    assert with_rows >= 800 and active_rows >= 400  # the rows really shape the answers
    assert 0 < infeasible < 0.1 * len(problems)
    assert worst_v <= 1e-6, worst_v
    assert worst_a <= 1e-6, worst_a


def test_equivalent_on_degenerate_problems(qp: LocalQP) -> None:
    """Duplicate and near-parallel rows, rows parallel to a box face, degenerate vertices."""
    rng = np.random.default_rng(99)
    out = np.zeros(6)
    compared = 0
    for it in range(600):
        p = make_problem(rng, m=int(rng.integers(3, 13)))
        G, h, n = rows_of(p)
        kind = it % 4
        if kind == 0:
            G[n - 1], h[n - 1] = G[0], h[0]
        elif kind == 1:
            G[n - 1], h[n - 1] = G[0] * (1 + 1e-9) + 1e-10 * rng.normal(size=6), h[0]
        elif kind == 2:
            lo, hi = _box(p["q"], p["dq"])
            j = rng.integers(6)
            G[0] = 0.0
            G[0, j] = rng.uniform(0.1, 2.0)
            h[0] = G[0, j] * (lo[j] + rng.uniform(0.0, 1.0) * (hi[j] + 0.01 - lo[j]))
        else:
            lo, hi = _box(p["q"], p["dq"])
            h[:3] = G[:3] @ (0.5 * (lo + hi))
        status = qp.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, n, out)
        ref = paper_qp(p, G[:n], h[:n])
        if ref is None:
            assert status == QPStatus.FALLBACK_INFEASIBLE
            continue
        assert status == QPStatus.OK
        assert rel_err(out, ref[:6]) <= 1e-6
        assert rel_err((out - p["dq"]) / T, ref[6:]) <= 1e-6
        compared += 1
    assert compared >= 500


def test_osqp_result_is_refined_not_replaced(qp: LocalQP) -> None:
    """OSQP is the primary solver: its active set is right most of the time."""
    rng = np.random.default_rng(7)
    out = np.zeros(6)
    solved = exact_guess = 0
    for _ in range(300):
        p = make_problem(rng)
        G, h, n = rows_of(p)
        if qp.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, n, out) == QPStatus.OK:
            solved += 1
            assert qp.stats.osqp_status == 1  # OSQP_SOLVED
            exact_guess += qp.stats.refine_iterations == 0
    assert exact_guess >= 0.8 * solved


def test_bounds_never_exceeded(qp: LocalQP) -> None:
    rng = np.random.default_rng(3)
    out = np.zeros(6)
    for _ in range(600):
        p = make_problem(rng)
        if rng.uniform() < 0.3:  # also far-off targets: the box must bind
            p["q_d"] = rng.uniform(Q_MIN, Q_MAX)
            p["dq_d"] = rng.uniform(-DQ_MAX, DQ_MAX)
        G, h, n = rows_of(p)
        status = qp.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, n, out)
        q_next = p["q"] + out * T
        ddq = (out - p["dq"]) / T
        assert np.all(np.abs(ddq) <= DDQ_MAX * (1 + 1e-9))  # always, fallback included
        if status >= 0:
            assert np.all(q_next >= Q_MIN - 1e-12) and np.all(q_next <= Q_MAX + 1e-12)
            assert np.all(np.abs(out) <= DQ_MAX + 1e-12)
            assert np.all(G[:n] @ out <= h[:n] + 1e-9)


def test_no_rows_is_the_clipped_unconstrained_optimum(qp: LocalQP) -> None:
    q = np.zeros(6)
    dq = np.full(6, 0.5)
    q_d = q + 0.01
    out = np.zeros(6)
    G = np.ones((MAX_ROWS, 6))  # stale rows must not matter with n_rows = 0 (NRM, NMA)
    h = np.full(MAX_ROWS, -5.0)
    assert qp.solve(q, dq, q_d, dq, G, h, 0, out) == QPStatus.NO_ROWS
    c = CFG.kp * (q_d - q)
    v_star = (dq + 0.5 * T * c) / (1 + CFG.eps * T * T)
    np.testing.assert_allclose(out, np.clip(v_star, dq - DDQ_MAX * T, dq + DDQ_MAX * T))
    assert np.all(out > dq)  # the sign: a positive position error accelerates towards q_d


def test_per_joint_gains_and_refine_off() -> None:
    cfg = LocalQPConfig(kp=(1250.0, 0, 1250, 0, 1250, 0), kd=np.full(6, 100.0), refine=False)
    assert cfg.kp == (1250.0, 0.0, 1250.0, 0.0, 1250.0, 0.0) and isinstance(cfg.kd, tuple)
    qp2 = LocalQP(cfg, Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX)
    q = np.zeros(6)
    out = np.zeros(6)
    G = np.zeros((cfg.max_rows, 6))
    G[0, 0] = 1.0
    h = np.zeros(cfg.max_rows)
    h[0] = 0.01
    status = qp2.solve(q, np.zeros(6), q + 0.01, np.zeros(6), G, h, 1, out)
    assert status == QPStatus.OK
    assert out[0] == pytest.approx(0.01, abs=1e-3)  # row active (OSQP accuracy, no finish)
    assert out[1] == 0.0 and out[3] == 0.0  # kp = 0, kd acts on a zero velocity error
    assert out[2] > 0.0


# --------------------------------------------------------------------------------------
# (c) fallback
# --------------------------------------------------------------------------------------


def _expected_deceleration(dq: np.ndarray) -> np.ndarray:
    return dq - np.clip(dq, -DDQ_MAX * T, DDQ_MAX * T)


def test_fallback_on_contradicting_rows() -> None:
    qp2 = LocalQP(CFG, Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX)
    q = np.zeros(6)
    dq = np.array([1.0, -0.02, 0.0, 0.5, -3.0, 0.01])
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    G[0, 0], h[0] = 1.0, -0.1  # v0 <= -0.1
    G[1, 0], h[1] = -1.0, -0.1  # v0 >= 0.1
    out = np.zeros(6)
    status = qp2.solve(q, dq, q, dq, G, h, 2, out)
    assert status == QPStatus.FALLBACK_INFEASIBLE and status < 0
    np.testing.assert_allclose(out, _expected_deceleration(dq), atol=1e-15)
    assert np.all(np.abs(out - dq) <= DDQ_MAX * T * (1 + 1e-12))
    assert qp2.failures[QPStatus.FALLBACK_INFEASIBLE] == 1
    assert qp2.failure_count == 1 and qp2.count(QPStatus.OK) == 0
    qp2.solve(q, dq, q, dq, G, h, 2, out)
    assert qp2.failures[QPStatus.FALLBACK_INFEASIBLE] == 2


def test_fallback_when_rows_contradict_the_box(qp: LocalQP) -> None:
    """A row demanding more than the acceleration limit allows."""
    before = qp.count(QPStatus.FALLBACK_INFEASIBLE)
    q = np.zeros(6)
    dq = np.zeros(6)
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    G[0, 0], h[0] = -1.0, -1.0  # v0 >= 1 rad/s, but |v0| <= ddq_max T = 0.035
    out = np.ones(6)
    assert qp.solve(q, dq, q, dq, G, h, 1, out) == QPStatus.FALLBACK_INFEASIBLE
    np.testing.assert_array_equal(out, np.zeros(6))
    assert qp.count(QPStatus.FALLBACK_INFEASIBLE) == before + 1


def test_fallback_when_velocity_above_limit(qp: LocalQP) -> None:
    q = np.zeros(6)
    dq = DQ_MAX * 1.5  # the box is empty: cannot get under dq_max within one period
    out = np.zeros(6)
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    assert qp.solve(q, dq, q, dq, G, h, 0, out) == QPStatus.FALLBACK_INFEASIBLE
    np.testing.assert_allclose(out, dq - DDQ_MAX * T)


def test_fallback_respects_position_limits_where_possible(qp: LocalQP) -> None:
    q = Q_MIN - 1e-4  # slightly outside: position box forces v >= 1e-4/T > 0
    dq = np.zeros(6)
    out = np.zeros(6)
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    G[0, 0], h[0] = 1.0, -10.0  # infeasible anyway
    assert qp.solve(q, dq, q, dq, G, h, 1, out) == QPStatus.FALLBACK_INFEASIBLE
    np.testing.assert_allclose(out, np.full(6, 1e-4 / T))  # back inside, within accel limit
    assert np.all(out <= DDQ_MAX * T)


def test_fallback_on_solver_failure() -> None:
    cfg = LocalQPConfig(osqp_max_iter=1, osqp_check_termination=1, max_active_set_iter=1)
    qp2 = LocalQP(cfg, Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX)
    rng = np.random.default_rng(11)
    out = np.zeros(6)
    for _ in range(200):
        p = make_problem(rng)
        G, h, n = rows_of(p)
        status = qp2.solve(p["q"], p["dq"], p["q_d"], p["dq_d"], G, h, n, out)
        if status == QPStatus.FALLBACK_SOLVER:
            np.testing.assert_allclose(out, _expected_deceleration(p["dq"]), atol=1e-12)
    assert qp2.failures[QPStatus.FALLBACK_SOLVER] > 0


def test_invalid_input_and_faults_never_raise(qp: LocalQP) -> None:
    q = np.zeros(6)
    dq = np.full(6, 0.1)
    out = np.zeros(6)
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    bad = np.full(6, np.nan)
    assert qp.solve(q, dq, bad, dq, G, h, 0, out) == QPStatus.FALLBACK_INVALID_INPUT
    np.testing.assert_allclose(out, _expected_deceleration(dq))
    G[0, 0] = np.inf
    assert qp.solve(q, dq, q, dq, G, h, 1, out) == QPStatus.FALLBACK_INVALID_INPUT
    out[:] = 1.0
    assert qp.solve(q, bad, q, dq, G, h, 0, out) == QPStatus.FALLBACK_INVALID_INPUT
    np.testing.assert_array_equal(out, 0.0)  # no state to decelerate from: hold
    before = qp.count(QPStatus.FALLBACK_FAULT)
    wrong = np.zeros((MAX_ROWS, 3))  # wrong shape: the kernel raises, solve() does not
    assert qp.solve(q, dq, q, dq, wrong, h, 1, out) == QPStatus.FALLBACK_FAULT
    np.testing.assert_allclose(out, _expected_deceleration(dq))
    assert qp.count(QPStatus.FALLBACK_FAULT) == before + 1


def test_rows_that_no_motion_influences_are_dropped_and_counted(qp: LocalQP) -> None:
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    h[0] = -1.0  # a point on a link that cannot move: 0 <= -1
    out = np.zeros(6)
    assert qp.solve(np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), G, h, 1, out) == (
        QPStatus.NO_ROWS
    )
    assert qp.stats.n_rows_ignored == 1 and qp.stats.n_rows_used == 0
    big_G = np.zeros((MAX_ROWS + 3, 6))
    big_h = np.full(MAX_ROWS + 3, 1.0)
    qp.solve(np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), big_G, big_h, MAX_ROWS + 3, out)
    assert qp.stats.n_rows_over_capacity == 3


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        LocalQPConfig(d_eq=0.2, d_react=0.1)
    with pytest.raises(ConfigError):
        LocalQPConfig(kp=np.ones(13))  # more values than any robot has joints
    # per-joint gains are checked against the robot's joint count where it is known
    with pytest.raises(ConfigError, match="kp must be a scalar or 6 values"):
        LocalQP(LocalQPConfig(kp=(1.0, 2.0)), Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX)
    with pytest.raises(ConfigError, match="kd must be a scalar or 6 values"):
        LocalQP(LocalQPConfig(kd=np.full(7, 100.0)), Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX)
    with pytest.raises(ConfigError):
        LocalQPConfig(period_s=0.0)
    with pytest.raises(ConfigError):
        LocalQP(CFG, Q_MAX, Q_MIN, DQ_MAX, DDQ_MAX)
    with pytest.raises(ConfigError):
        LocalQP(CFG, Q_MIN, Q_MAX, -DQ_MAX, DDQ_MAX)


# --------------------------------------------------------------------------------------
# collision rows
# --------------------------------------------------------------------------------------


def test_collision_row_sign_convention() -> None:
    """At d_eq the approach speed must be <= 0; below it the pair must separate."""
    n = np.array([0.0, 0.0, 1.0])  # obstacle below the robot point
    J = np.zeros((3, 6))
    J[2, 0] = 1.0  # joint 0 moves the point up (away from the obstacle)
    v_r = np.zeros(3)
    g, h = collision_row(n, J, v_r, CFG.d_eq, CFG)
    assert h == pytest.approx(0.0, abs=1e-15)
    towards, away = -np.eye(6)[0] * 0.1, np.eye(6)[0] * 0.1
    assert g @ towards > h and g @ away <= h
    g, h = collision_row(n, J, v_r, 0.5 * CFG.d_eq, CFG)
    assert h < 0.0 and g @ np.zeros(6) > h  # standing still is not allowed: must move away
    g, h = collision_row(n, J, v_r, 0.5 * (CFG.d_eq + CFG.d_react), CFG)
    assert g @ (0.5 * CFG.alpha * towards / 0.1) <= h  # approach allowed further out
    # the obstacle approaching at 0.2 m/s: the robot must retreat at >= 0.2 m/s at d_eq
    g, h = collision_row(n, J, np.array([0.0, 0.0, 0.2]), CFG.d_eq, CFG)
    assert g @ (np.eye(6)[0] * 0.19) > h and g @ (np.eye(6)[0] * 0.21) <= h


def test_collision_rows_filter_keep_closest_and_clamp() -> None:
    rng = np.random.default_rng(5)
    m = 40
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    J = rng.normal(size=(m, 3, 6))
    v_r = rng.normal(size=(m, 3))
    dist = rng.uniform(-0.02, 2 * CFG.d_react, m)
    dist[3] = CFG.d_react  # exactly at d_react: no row
    cap = 8
    G = np.zeros((cap, 6))
    h = np.zeros(cap)
    d_out = np.zeros(cap)
    idx = np.zeros(cap, dtype=np.int64)
    n = collision_rows(normals, J, v_r, dist, CFG, G, h, d_out, idx)
    inside = np.flatnonzero(dist < CFG.d_react)
    assert len(inside) > cap and n == cap
    closest = inside[np.argsort(dist[inside])[:cap]]
    assert set(idx.tolist()) == set(closest.tolist())
    for i in range(n):
        g_ref, h_ref = collision_row(normals[idx[i]], J[idx[i]], v_r[idx[i]], dist[idx[i]], CFG)
        np.testing.assert_allclose(G[i], g_ref, rtol=1e-14, atol=1e-14)
        assert h[i] == pytest.approx(h_ref, rel=1e-14, abs=1e-14)
        assert d_out[i] == dist[idx[i]]
        assert np.isfinite(h[i])
    # penetration: bounded separation demand, as at contact
    _, h_pen = collision_row(normals[0], J[0], np.zeros(3), -0.5, CFG)
    _, h_zero = collision_row(normals[0], J[0], np.zeros(3), 0.0, CFG)
    expected = -CFG.alpha * math.log(CFG.d_react / (CFG.d_react - CFG.d_eq))
    assert h_pen == h_zero == pytest.approx(expected)
    # at the edge of the reaction zone the row stays finite (and loose)
    _, h_edge = collision_row(normals[0], J[0], np.zeros(3), np.nextafter(CFG.d_react, 0), CFG)
    assert np.isfinite(h_edge) and h_edge > 1.0
    with pytest.raises(ValueError):
        collision_rows(normals[:3], J, v_r, dist, CFG, G, h, d_out)
    # few pairs: all inside kept, in order; m limits the pairs read
    n2 = collision_rows(normals, J, v_r, dist, CFG, G, h, d_out, idx, m=5)
    assert n2 == int(np.sum(dist[:5] < CFG.d_react))
    assert list(idx[:n2]) == [i for i in range(5) if dist[i] < CFG.d_react]


# --------------------------------------------------------------------------------------
# (d) tracking, (e) wall and moving obstacle
# --------------------------------------------------------------------------------------


def test_tracks_a_smooth_reference_without_rows(qp: LocalQP) -> None:
    amp = np.array([0.3, 0.2, 0.3, 0.5, 0.4, 0.5])
    omega = 2 * math.pi * 0.5  # amp * omega² <= 5 rad/s² < ddq_max
    phase = np.linspace(0, math.pi, 6)
    q0 = np.array([0.0, -0.5, 1.0, 0.0, 0.3, 0.0])

    def ref(t: float) -> tuple[np.ndarray, np.ndarray]:
        return q0 + amp * np.sin(omega * t + phase), amp * omega * np.cos(omega * t + phase)

    q, dq = ref(0.0)
    q = q + 0.02  # start off the reference
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    out = np.zeros(6)
    worst = 0.0
    for k in range(1500):  # 6 s
        q_d, dq_d = ref(k * T)
        assert qp.solve(q, dq, q_d, dq_d, G, h, 0, out) == QPStatus.NO_ROWS
        assert np.all(np.abs(out - dq) <= DDQ_MAX * T * (1 + 1e-12))
        q, dq = q + out * T, out.copy()
        if k * T > 1.0:
            worst = max(worst, float(np.max(np.abs(q - ref((k + 1) * T)[0]))))
    assert worst < 0.01  # ~ 2 q̈_d / K_p with q̈_d <= 5 rad/s²


def _point_robot_qp() -> tuple[LocalQP, np.ndarray]:
    """Joints 0-2 move a point in x, y, z (J = [I3 0]) [m]; joints 3-5 idle."""
    lim = np.ones(6)
    qp2 = LocalQP(CFG, -2 * lim, 2 * lim, 1.0 * lim, 5.0 * lim)
    J = np.zeros((1, 3, 6))
    J[0, :, :3] = np.eye(3)
    return qp2, J


def test_wall_is_approached_to_d_eq_and_never_crossed() -> None:
    qp2, J = _point_robot_qp()
    mu = 1e-3
    n_hat = np.array([[1.0, 0.0, 0.0]])  # wall x = 0, from the wall to the point
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    d_out = np.zeros(MAX_ROWS)
    q = np.array([0.3, 0.1, 0.2, 0, 0, 0])
    dq = np.zeros(6)
    out = np.zeros(6)
    q_d = q.copy()
    speed = 0.3  # the reference goes straight through the wall at 0.3 m/s
    dq_d = np.array([-speed, 0, 0, 0, 0, 0])
    dists = []
    for _ in range(1000):  # 4 s
        q_d = q_d + dq_d * T
        if q_d[0] < -0.2:
            q_d[0], dq_d[0] = -0.2, 0.0
        dist = np.array([q[0]])
        n = collision_rows(n_hat, J, np.zeros((1, 3)), dist, CFG, G, h, d_out)
        status = qp2.solve(q, dq, q_d, dq_d, G, h, n, out)
        assert status >= 0, status
        q, dq = q + out * T, out.copy()
        dists.append(q[0])
    dists = np.array(dists)
    assert dists.min() >= CFG.d_eq - mu
    assert abs(dists[-1] - CFG.d_eq) < 2e-3 and abs(dq[0]) < 1e-2  # settled at the wall
    assert qp2.failure_count == 0


def test_moving_obstacle_pushes_the_robot_away() -> None:
    """Robot-robot pair: the other point approaches at 0.1 m/s; v_r enters the row."""
    qp2, J = _point_robot_qp()
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    d_out = np.zeros(MAX_ROWS)
    q = np.array([0.2, 0.0, 0.0, 0, 0, 0])
    q_hold = q.copy()
    dq = np.zeros(6)
    out = np.zeros(6)
    x_obs, v_obs = 0.0, 0.1
    dists = []
    for _ in range(1500):  # 6 s: the obstacle travels 0.6 m
        dist = np.array([q[0] - x_obs])
        n = collision_rows(np.array([[1.0, 0, 0]]), J, np.array([[v_obs, 0, 0]]), dist, CFG,
                           G, h, d_out)  # fmt: skip
        assert qp2.solve(q, dq, q_hold, np.zeros(6), G, h, n, out) >= 0
        q, dq = q + out * T, out.copy()
        x_obs += v_obs * T
        dists.append(q[0] - x_obs)
    assert min(dists) >= CFG.d_eq - 1e-3
    assert q[0] > 0.6 and dq[0] == pytest.approx(v_obs, abs=2e-3)  # retreating with it


def test_other_dtypes_are_a_fault_not_a_jit_stall(qp: LocalQP) -> None:
    out = np.zeros(6)
    G = np.zeros((MAX_ROWS, 6))
    h = np.zeros(MAX_ROWS)
    q32 = np.zeros(6, dtype=np.float32)
    assert qp.solve(q32, np.zeros(6), np.zeros(6), np.zeros(6), G, h, 0, out) == (
        QPStatus.FALLBACK_FAULT
    )
    strided = np.zeros(12)[::2]
    assert qp.solve(np.zeros(6), strided, np.zeros(6), np.zeros(6), G, h, 0, out) == (
        QPStatus.FALLBACK_FAULT
    )
    assert qp.solve(np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), G, h, np.int32(0), out) == (
        QPStatus.NO_ROWS
    )


def test_braking_bound_stops_before_a_joint_limit_at_full_speed():
    """With braking_bound, a joint driven at full speed toward its limit never crosses it."""
    q_min = np.full(6, -1.0)
    q_max = np.full(6, 1.0)
    dq_max = np.full(6, 3.0)
    ddq_max = np.full(6, 10.0)
    cfg = LocalQPConfig(braking_bound=True)
    qp = LocalQP(cfg, q_min, q_max, dq_max, ddq_max)
    q = np.full(6, 0.2)
    dq = np.full(6, 3.0)
    out = np.zeros(6)
    G = np.zeros((cfg.max_rows, 6))
    h = np.zeros(cfg.max_rows)
    for _ in range(400):
        st = qp.solve(q, dq, np.full(6, 2.0), np.full(6, 3.0), G, h, 0, out)
        assert st >= 0, (st, q, dq)
        assert np.all(np.abs(out - dq) <= ddq_max * cfg.period_s + 1e-9)
        q = q + out * cfg.period_s
        dq = out.copy()
        assert np.all(q <= q_max + 1e-12), q
    assert np.allclose(q, q_max, atol=1e-3) and np.all(np.abs(dq) < 0.05)
