"""Tests of multiflex_core.trajectory: synchronized LSPB with via velocities and BVPs."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from multiflex_core import trajectory as tj
from multiflex_core.errors import MultiflexError
from multiflex_core.trajectory import Trajectory, TrajectoryError, hold, plan_lspb

# Viper650-like limits: datasheet speeds, plausible accelerations.
VM = np.deg2rad([328.0, 300.0, 375.0, 375.0, 375.0, 600.0])
AM = np.deg2rad([600.0, 500.0, 700.0, 900.0, 900.0, 1200.0])
REL = 1e-9  # relative tolerance on the limits
WP_TOL = 1e-9  # [rad] waypoints passed within this
PERIOD = 0.004  # local-planner period T [s]


def analytic_rest_time(d: float, v: float, a: float) -> float:
    d = abs(d)
    return d / v + v / a if d >= v * v / a else 2.0 * math.sqrt(d / a)


def dense_times(tr: Trajectory, n: int = 4000) -> np.ndarray:
    bp = tr.breakpoints()
    ts = np.concatenate(
        [np.linspace(0.0, tr.duration, n), bp, bp - 1e-9, bp + 1e-9, [tr.duration + 0.5]]
    )
    return np.unique(np.clip(ts, 0.0, None))


def check_trajectory(
    tr: Trajectory,
    W: np.ndarray,
    vm: np.ndarray,
    am: np.ndarray,
    dq0: np.ndarray | None = None,
) -> None:
    """Limits, continuity, start/end state and waypoints of a planned trajectory."""
    n = W.shape[1]
    v_start = np.zeros(n) if dq0 is None else np.clip(dq0, -vm, vm)
    ts = dense_times(tr)
    q, dq = tr.sample_array(ts)
    ddq = tr.ddq_array(ts)
    vbound = np.maximum(tr.dq_max, np.abs(v_start))  # a braking prefix may start above
    assert np.all(np.abs(dq) <= vbound * (1 + REL)), "velocity limit exceeded"
    assert np.all(np.abs(ddq) <= am * (1 + REL)), "acceleration limit exceeded"
    # continuity: velocity changes at most a*dt, position is the integral of velocity
    dt = np.diff(ts)[:, None]
    assert np.all(np.abs(np.diff(dq, axis=0)) <= am * dt * (1 + REL) + 1e-12), "velocity jump"
    trap = q[1:] - q[:-1] - 0.5 * (dq[1:] + dq[:-1]) * dt
    assert np.all(np.abs(trap) <= am * dt**2 / 2 + 1e-12), "position jump"
    # start and end
    q0, dq0s = tr.sample_array([0.0])
    np.testing.assert_allclose(q0[0], W[0], atol=0, rtol=0)
    np.testing.assert_allclose(dq0s[0], v_start, atol=1e-15)
    qe, dqe = tr.sample_array([tr.duration, tr.duration + 10.0])
    np.testing.assert_array_equal(qe[1], W[-1])
    np.testing.assert_allclose(qe[0], W[-1], atol=WP_TOL)
    np.testing.assert_array_equal(dqe, 0.0)
    # waypoints are passed at waypoint_times (without a braking prefix, waypoint 0 is exact too)
    qw, _ = tr.sample_array(tr.waypoint_times)
    np.testing.assert_allclose(qw[1:], tr.waypoints[1:], atol=WP_TOL, rtol=0)
    assert np.all(np.diff(tr.waypoint_times) >= 0)


def random_path(rng: np.random.Generator, m: int, step: float = 0.8) -> np.ndarray:
    return np.cumsum(rng.uniform(-step, step, (m, 6)), axis=0)


# --- rest-to-rest golden cases --------------------------------------------------------


def test_single_joint_golden_trapezoid() -> None:
    # d = 2, v = 1, a = 1: accelerate 1 s, cruise 1 s, decelerate 1 s.
    tr = plan_lspb([[0.0], [2.0]], [1.0], [1.0])
    assert tr.duration == pytest.approx(3.0, rel=1e-14)
    q, dq = tr.sample_array([0.5, 1.0, 1.5, 2.5, 3.0])
    np.testing.assert_allclose(q[:, 0], [0.125, 0.5, 1.0, 2.0 - 0.125, 2.0], atol=1e-14)
    np.testing.assert_allclose(dq[:, 0], [0.5, 1.0, 1.0, 0.5, 0.0], atol=1e-14)
    np.testing.assert_allclose(tr.ddq_array([0.5, 1.5, 2.5])[:, 0], [1.0, 0.0, -1.0])


def test_single_joint_golden_triangle() -> None:
    # d = 0.25 < v^2/a: triangular, T = 2 sqrt(d/a) = 1
    tr = plan_lspb([[1.0], [0.75]], [1.0], [1.0])
    assert tr.duration == pytest.approx(1.0, rel=1e-14)
    q, dq = tr.sample_array([0.5])
    assert q[0, 0] == pytest.approx(0.875, abs=1e-14)
    assert dq[0, 0] == pytest.approx(-0.5, abs=1e-14)


def test_rest_to_rest_time_equals_analytic_lspb_time() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        vm = rng.uniform(0.5, 8.0, 6)
        am = rng.uniform(2.0, 30.0, 6)
        scale = 1.0 if rng.random() < 0.5 else rng.uniform(0.1, 1.0)
        W = np.vstack([rng.uniform(-3, 3, 6), rng.uniform(-3, 3, 6)])
        W[1, rng.integers(0, 6)] = W[0, rng.integers(0, 6)]  # some joints barely move
        tr = plan_lspb(W, vm, am, speed_scale=scale)
        d = W[1] - W[0]
        T = max(analytic_rest_time(d[j], vm[j] * scale, am[j]) for j in range(6) if d[j] != 0)
        assert tr.duration == pytest.approx(T, rel=1e-12)
        check_trajectory(tr, W, vm, am)


def test_rest_to_rest_joints_are_phase_synchronized_on_a_line() -> None:
    # identical limit ratios: the phase-synchronized profile is feasible for every joint
    W = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, -0.5, 0.25, 0.1, 0.0, -0.8]])
    tr = plan_lspb(W, np.full(6, 2.0), np.full(6, 5.0))
    q, _ = tr.sample_array(np.linspace(0, tr.duration, 500))
    s = q[:, 0] / W[1, 0]
    np.testing.assert_allclose(q, s[:, None] * W[1][None, :], atol=1e-12)


# --- random paths ----------------------------------------------------------------------


def test_random_paths_respect_limits_and_pass_waypoints() -> None:
    rng = np.random.default_rng(2)
    for i in range(120):
        m = int(rng.integers(2, 9))
        W = random_path(rng, m, step=float(rng.choice([0.02, 0.3, 1.5])))
        scale = float(rng.choice([1.0, rng.uniform(0.05, 1.0)]))
        dq0 = None if i % 2 == 0 else rng.uniform(-1.2, 1.2, 6) * VM
        tr = plan_lspb(W, VM, AM, dq0=dq0, speed_scale=scale)
        check_trajectory(tr, W, VM, AM, dq0)


def test_interior_segments_move_monotonically_between_waypoints() -> None:
    rng = np.random.default_rng(3)
    for _ in range(40):
        W = random_path(rng, int(rng.integers(3, 10)))
        tr = plan_lspb(W, VM, AM)
        for i in range(W.shape[0] - 1):
            ts = np.linspace(tr.waypoint_times[i], tr.waypoint_times[i + 1], 200)
            q, _ = tr.sample_array(ts)
            lo = np.minimum(W[i], W[i + 1]) - 1e-12
            hi = np.maximum(W[i], W[i + 1]) + 1e-12
            assert np.all((q >= lo) & (q <= hi)), f"overshoot in segment {i}"


def test_via_velocities_zero_at_reversals_and_nonzero_when_passing() -> None:
    W = np.zeros((3, 6))
    W[1] = [1.0, 0.2, 0.0, 0.5, 0.0, 0.0]
    W[2] = [2.0, 0.0, 0.0, 1.0, 0.0, 0.0]  # joint 1 reverses, joints 0 and 3 pass through
    tr = plan_lspb(W, VM, AM)
    v1 = tr.via_velocities[1]
    assert v1[0] > 0 and v1[3] > 0
    assert v1[1] == 0.0 and v1[2] == 0.0
    check_trajectory(tr, W, VM, AM)
    stop = plan_lspb(W, VM, AM, stop_at_waypoints=True)
    assert tr.duration < stop.duration  # passing through is faster than stopping


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(1, 6),
    moving=st.booleans(),
    scale=st.floats(0.05, 1.0),
)
def test_property_limits_continuity_waypoints(
    seed: int, m: int, moving: bool, scale: float
) -> None:
    rng = np.random.default_rng(seed)
    vm = rng.uniform(0.3, 10.0, 6)
    am = rng.uniform(0.5, 50.0, 6)
    W = random_path(rng, m, step=float(rng.uniform(1e-3, 2.0)))
    dq0 = rng.uniform(-1.5, 1.5, 6) * vm if moving else None
    tr = plan_lspb(W, vm, am, dq0=dq0, speed_scale=scale)
    check_trajectory(tr, W, vm, am, dq0)


# --- the 1-D BVP and synchronization kernels ------------------------------------------


def test_joint_window_blocked_interval_closed_form() -> None:
    # v0 = v1 = -1, d = -0.5, v = a = 1: feasible T in [0.5, 2 - sqrt2] U [2 + sqrt2, inf)
    lo, g1, g2 = tj._joint_window(-0.5, -1.0, -1.0, 1.0, 1.0)
    assert lo == pytest.approx(0.5)
    assert g1 == pytest.approx(2 - math.sqrt(2))
    assert g2 == pytest.approx(2 + math.sqrt(2))
    lo, g1, g2 = tj._joint_window(0.5, 1.0, 1.0, 1.0, 1.0)  # mirror image
    assert (lo, g1, g2) == pytest.approx((0.5, 2 - math.sqrt(2), 2 + math.sqrt(2)))


def reachable(d: float, v0: float, v1: float, vm: float, a: float, T: float) -> bool:
    """Brute feasibility of the 1-D BVP at duration T (reachable displacement interval)."""
    if T < abs(v1 - v0) / a:
        return False
    vlo = min(max(-vm, 0.5 * (v0 + v1 - a * T)), min(v0, v1))
    vhi = max(min(vm, 0.5 * (v0 + v1 + a * T)), max(v0, v1))
    eps = 1e-9 * (1 + abs(d))
    return tj._disp(vlo, T, v0, v1, a) - eps <= d <= tj._disp(vhi, T, v0, v1, a) + eps


def test_joint_window_matches_brute_force_feasibility() -> None:
    rng = np.random.default_rng(4)
    for _ in range(500):
        vm, a = rng.uniform(0.2, 5.0), rng.uniform(0.2, 20.0)
        v0, v1 = rng.uniform(-vm, vm, 2)
        d = rng.uniform(-1, 1) * rng.choice([0.01, 0.3, 3.0])
        lo, g1, g2 = tj._joint_window(d, v0, v1, vm, a)
        assert reachable(d, v0, v1, vm, a, lo)
        assert not reachable(d, v0, v1, vm, a, lo * (1 - 1e-6) - 1e-9)
        for T in np.linspace(lo, lo + 5 * (1 + g2), 60):
            inside_gap = g1 * (1 + 1e-6) + 1e-9 < T < g2 * (1 - 1e-6) - 1e-9
            assert reachable(d, v0, v1, vm, a, T) == (not inside_gap) or (
                abs(T - g1) < 1e-6 or abs(T - g2) < 1e-6
            )


def segment_end_state(P: np.ndarray, q0: np.ndarray, v0: np.ndarray, T: float):
    q = np.empty_like(q0)
    v = np.empty_like(q0)
    for j in range(q0.shape[0]):
        q[j], v[j] = tj._eval(P, j, q0[j], v0[j], T)
    return q, v


def test_segment_bvp_with_arbitrary_boundary_velocities() -> None:
    """Any (q0, v0) -> (q1, v1) within bounds: exact end state, synchronized, bounded."""
    rng = np.random.default_rng(5)
    P = np.zeros((6, 6))
    n_gap = 0
    for _ in range(400):
        vm = rng.uniform(0.3, 5.0, 6)
        am = rng.uniform(0.5, 20.0, 6)
        q0 = rng.uniform(-2, 2, 6)
        q1 = q0 + rng.uniform(-1, 1, 6) * rng.choice([0.01, 0.5, 2.0])
        v0 = rng.uniform(-1, 1, 6) * vm
        v1 = rng.uniform(-1, 1, 6) * vm
        T = tj._segment(q0, q1, v0, v1, vm, am, False, P)
        windows = [tj._joint_window(q1[j] - q0[j], v0[j], v1[j], vm[j], am[j]) for j in range(6)]
        assert T >= max(w[0] for w in windows) - 1e-12
        for _lo, g1, g2 in windows:
            assert not (g1 + 1e-9 < T < g2 - 1e-9)
        n_gap += any(w[1] < w[2] for w in windows)
        q, v = segment_end_state(P, q0, v0, T)
        np.testing.assert_allclose(q, q1, atol=1e-10)
        np.testing.assert_allclose(v, v1, atol=1e-10)
        assert np.all(P[:, [0, 3, 4]] >= 0)
        np.testing.assert_allclose(P[:, 0] + P[:, 3] + P[:, 4], T, atol=1e-10)
        assert np.all(np.abs(P[:, 2]) <= vm * (1 + REL))  # cruise within the bound
        assert np.all(np.abs(P[:, [1, 5]]) <= am[:, None] * (1 + REL))
    assert n_gap > 10  # the blocked-interval path was exercised


# --- non-zero initial velocity and replanning -------------------------------------------


def test_initial_velocity_away_from_path_decelerates_first() -> None:
    W = np.array([[0.0] * 6, [1.0, 0.5, -0.5, 0.2, 0.0, 0.3]])
    dq0 = -0.8 * VM * np.sign(W[1] - W[0] + 1e-3)
    tr = plan_lspb(W, VM, AM, dq0=dq0)
    check_trajectory(tr, W, VM, AM, dq0)
    ts = dense_times(tr)
    q, dq = tr.sample_array(ts)
    # decelerates at once (first acceleration opposes dq0) and overshoots by at most the
    # braking distance
    a0 = tr.ddq_array([0.0])[0]
    assert np.all(a0 * dq0 <= 0)
    overshoot = np.max(np.maximum(W[0] - q, 0) * (dq0 < 0) + np.maximum(q - W[0], 0) * (dq0 > 0), 0)
    assert np.all(overshoot <= dq0**2 / (2 * AM) * (1 + REL))


def test_initial_velocity_above_scaled_limit_brakes_within_acceleration() -> None:
    W = np.array([[0.0] * 6, [2.0] * 6])
    dq0 = 0.9 * VM
    tr = plan_lspb(W, VM, AM, dq0=dq0, speed_scale=0.3)
    check_trajectory(tr, W, VM, AM, dq0)
    tb = np.max((0.9 - 0.3) * VM / AM)
    _, dq = tr.sample_array(np.linspace(tb, tr.duration, 1000))
    assert np.all(np.abs(dq) <= 0.3 * VM * (1 + REL))


def test_initial_velocity_beyond_physical_limit_is_clipped() -> None:
    W = np.array([[0.0] * 6, [1.0] * 6])
    tr = plan_lspb(W, VM, AM, dq0=3.0 * VM)
    _, dq = tr.sample_array([0.0])
    np.testing.assert_allclose(dq[0], VM)


def test_single_waypoint_with_velocity_stops_and_returns() -> None:
    W = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]])
    dq0 = np.array([1.0, -1.0, 0.5, 0.0, 2.0, -3.0])
    tr = plan_lspb(W, VM, AM, dq0=dq0)
    assert tr.duration > 0
    check_trajectory(tr, np.vstack([W, W]), VM, AM, dq0)


def test_replan_mid_motion_is_continuous() -> None:
    """Plan, switch to a new path at t from (q(t), dq(t)): no jump larger than a_max*T."""
    rng = np.random.default_rng(6)
    q, dq = np.empty(6), np.empty(6)
    for _ in range(30):
        W = random_path(rng, int(rng.integers(2, 6)))
        tr = plan_lspb(W, VM, AM)
        t = 0.0
        history_dq = []
        for _switch in range(4):  # a chain of replans, each at a random time on the period grid
            k_switch = int(rng.integers(1, max(2, int(tr.duration / PERIOD))))
            for k in range(k_switch + 1):
                tr.sample(k * PERIOD, q, dq)
                history_dq.append(dq.copy())
            q_now, dq_now = q.copy(), dq.copy()
            t += k_switch * PERIOD
            W_new = np.vstack(
                [q_now, q_now + np.cumsum(rng.uniform(-1, 1, (rng.integers(1, 4), 6)), 0)]
            )
            tr = plan_lspb(W_new, VM, AM, dq0=dq_now)
            check_trajectory(tr, W_new, VM, AM, dq_now)
            qs, dqs = np.empty(6), np.empty(6)
            tr.sample(0.0, qs, dqs)
            np.testing.assert_array_equal(qs, q_now)  # starts at the old state
            np.testing.assert_allclose(dqs, dq_now, atol=1e-15)
            history_dq.pop()  # the new trajectory's t=0 replaces the old sample at the switch
        for k in range(int(tr.duration / PERIOD) + 2):
            tr.sample(k * PERIOD, q, dq)
            history_dq.append(dq.copy())
        jumps = np.abs(np.diff(np.array(history_dq), axis=0))
        assert np.all(jumps <= AM * PERIOD * (1 + REL) + 1e-12)
        np.testing.assert_allclose(q, W_new[-1], atol=WP_TOL)


# --- options ---------------------------------------------------------------------------


def test_speed_scale_scales_the_velocity_limit() -> None:
    W = np.array([[0.0] * 6, [3.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    full = plan_lspb(W, VM, AM)
    slow = plan_lspb(W, VM, AM, speed_scale=0.25)
    assert slow.duration == pytest.approx(analytic_rest_time(3.0, 0.25 * VM[0], AM[0]), rel=1e-12)
    assert slow.duration > full.duration
    _, dq = slow.sample_array(dense_times(slow))
    assert np.max(np.abs(dq[:, 0])) == pytest.approx(0.25 * VM[0], rel=1e-12)
    np.testing.assert_allclose(slow.dq_max, 0.25 * VM)


def test_stop_at_waypoints_follows_the_straight_lines() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        W = random_path(rng, int(rng.integers(2, 7)))
        tr = plan_lspb(W, VM, AM, stop_at_waypoints=True)
        check_trajectory(tr, W, VM, AM)
        np.testing.assert_array_equal(tr.via_velocities, 0.0)
        for i in range(W.shape[0] - 1):
            ts = np.linspace(tr.waypoint_times[i], tr.waypoint_times[i + 1], 100)
            q, _ = tr.sample_array(ts)
            d = W[i + 1] - W[i]
            s = (q - W[i]) @ d / (d @ d)
            assert np.all((s >= -1e-12) & (s <= 1 + 1e-12))
            np.testing.assert_allclose(q, W[i] + s[:, None] * d, atol=1e-10)


# --- degenerate input, hold, errors -----------------------------------------------------


def test_duplicate_waypoints_are_removed() -> None:
    W = np.array([[0.0] * 6, [0.0] * 6, [1.0] * 6, [1.0] * 6, [1.0 + 1e-14] * 6, [0.5] * 6])
    tr = plan_lspb(W, VM, AM)
    assert tr.waypoints.shape[0] == 3
    ref = plan_lspb(W[[0, 2, 5]], VM, AM)
    assert tr.duration == pytest.approx(ref.duration, rel=1e-12)
    check_trajectory(tr, W, VM, AM)


def test_single_waypoint_and_hold() -> None:
    q0 = np.array([0.1, -0.2, 0.3, 0.0, 1.0, -1.0])
    for tr in (plan_lspb(q0[None, :], VM, AM), plan_lspb([q0, q0, q0], VM, AM), hold(q0)):
        assert tr.duration == 0.0
        q, dq = np.empty(6), np.empty(6)
        for t in (0.0, 1.0, -1.0):
            tr.sample(t, q, dq)
            np.testing.assert_array_equal(q, q0)
            np.testing.assert_array_equal(dq, 0.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"waypoints": [[0.0] * 6, [np.nan] + [0.0] * 5]}, r"waypoints\[1, 0\] is nan"),
        ({"waypoints": [[0.0] * 6, [np.inf] * 6]}, "must be finite"),
        ({"dq0": [np.nan] * 6}, r"dq0\[0\]"),
        ({"dq0": [0.0] * 5}, "dq0 must have shape"),
        ({"waypoints": [[0.0] * 5, [1.0] * 5]}, "waypoints must have shape"),
        ({"waypoints": np.zeros((0, 6))}, "waypoints must have shape"),
        ({"waypoints": [0.0] * 6}, "waypoints must have shape"),
        ({"dq_max": [1.0] * 5 + [0.0]}, r"dq_max\[5\] = 0.0"),
        ({"ddq_max": [1.0] * 5 + [-1.0]}, r"ddq_max\[5\]"),
        ({"ddq_max": [1.0] * 5}, "ddq_max must have shape"),
        ({"speed_scale": 0.0}, "speed_scale"),
        ({"speed_scale": 1.5}, "speed_scale"),
        ({"speed_scale": float("nan")}, "speed_scale"),
        ({"waypoints": [["a"] * 6]}, "numeric"),
    ],
)
def test_bad_input_raises_trajectory_error(kwargs: dict, match: str) -> None:
    args = {"waypoints": [[0.0] * 6, [1.0] * 6], "dq_max": VM, "ddq_max": AM}
    args.update(kwargs)
    with pytest.raises(TrajectoryError, match=match) as info:
        plan_lspb(**args)
    assert isinstance(info.value, MultiflexError)


def test_hold_rejects_nan() -> None:
    with pytest.raises(TrajectoryError):
        hold([0.0, np.nan])


# --- sampling --------------------------------------------------------------------------


def test_sample_matches_sample_array_in_any_order_and_clamps() -> None:
    rng = np.random.default_rng(8)
    W = random_path(rng, 6)
    tr = plan_lspb(W, VM, AM, dq0=0.5 * VM)
    ts = np.concatenate([rng.uniform(-1, tr.duration + 1, 300), np.arange(0, tr.duration, 0.001)])
    rng.shuffle(ts)
    qa, dqa = tr.sample_array(ts)
    ddqa = tr.ddq_array(ts)
    q, dq, ddq = np.empty((ts.size, 6)), np.empty((ts.size, 6)), np.empty((ts.size, 6))
    for i, t in enumerate(ts):
        tr.sample(float(t), q[i], dq[i], ddq[i])
    np.testing.assert_allclose(q, qa, atol=1e-13)
    np.testing.assert_allclose(dq, dqa, atol=1e-13)
    np.testing.assert_array_equal(ddq, ddqa)
    q, dq = np.empty(6), np.empty(6)
    tr.sample(float("nan"), q, dq)
    np.testing.assert_array_equal(q, W[0])
    tr.sample(-5.0, q, dq)
    np.testing.assert_array_equal(q, W[0])
    tr.sample(tr.duration + 5.0, q, dq)
    np.testing.assert_array_equal(q, W[-1])
    np.testing.assert_array_equal(dq, 0.0)


def test_sample_writes_into_views() -> None:
    W = np.array([[0.0] * 6, [1.0] * 6])
    tr = plan_lspb(W, VM, AM)
    buf = np.zeros((3, 6))
    tr.sample(0.1, buf[0], buf[1])
    cols = np.zeros((6, 2))
    tr.sample(0.1, cols[:, 0], cols[:, 1])  # non-contiguous out arrays
    np.testing.assert_array_equal(buf[0], cols[:, 0])
    np.testing.assert_array_equal(buf[1], cols[:, 1])
    assert np.all(buf[0] > 0)


def test_sample_rejects_wrong_out_shapes() -> None:
    tr = plan_lspb(np.array([[0.0] * 6, [1.0] * 6]), VM, AM)
    with pytest.raises(TrajectoryError, match="shape"):
        tr.sample(0.1, np.empty(5), np.empty(6))
    with pytest.raises(TrajectoryError, match="shape"):
        tr.sample(0.1, np.empty(6), np.empty(6), np.empty(7))


def test_pieces_join_continuously() -> None:
    rng = np.random.default_rng(9)
    for i in range(50):
        W = random_path(rng, int(rng.integers(2, 8)))
        tr = plan_lspb(W, VM, AM, dq0=None if i % 2 else rng.uniform(-1, 1, 6) * VM)
        bp = tr.breakpoints()
        left_q, left_dq = tr.sample_array(bp[1:] - 1e-13)
        q, dq = tr.sample_array(bp[1:])
        np.testing.assert_allclose(left_q, q, atol=1e-11)
        np.testing.assert_allclose(left_dq, dq, atol=1e-9)


def test_sample_does_not_allocate() -> None:
    tr = plan_lspb(random_path(np.random.default_rng(10), 5), VM, AM)
    q, dq = np.empty(6), np.empty(6)
    ts = [k * PERIOD for k in range(5000)]
    tr.sample(0.0, q, dq)
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for t in ts:
            tr.sample(t, q, dq)
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 1024
    assert peak - before < 4096
