"""multiflex_core.plant: the servo model shared by the simulation and the emulator."""

from __future__ import annotations

import math
import timeit

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from multiflex_core.errors import ConfigError
from multiflex_core.plant import PlantParams, PlantState, decelerate, step

Q_MIN = np.radians([-170.0, -190.0, -29.0, -190.0, -120.0, -360.0])
Q_MAX = np.radians([170.0, 45.0, 256.0, 190.0, 120.0, 360.0])
DQ_MAX = np.radians([328.0, 300.0, 375.0, 375.0, 375.0, 600.0])
DDQ_MAX = np.radians([500.0, 500.0, 600.0, 900.0, 900.0, 1200.0])
REL = 1e-9  # floating-point slack on the limit checks


def params(tau_s: float = 0.0) -> PlantParams:
    return PlantParams(Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX, tau_s)


def assert_step_within_limits(p: PlantParams, q0, dq0, s: PlantState, dt: float) -> None:
    assert np.all(np.abs(s.dq) <= p.dq_max * (1 + REL))
    assert np.all(np.abs(s.dq - dq0) <= p.ddq_max * dt * (1 + REL) + 1e-12)
    assert np.all(s.q >= p.q_min - 1e-12) and np.all(s.q <= p.q_max + 1e-12)
    np.testing.assert_allclose(s.q, q0 + s.dq * dt, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- params


def test_params_validate_and_are_read_only() -> None:
    p = params()
    assert p.q_min.flags.writeable is False
    with pytest.raises(ValueError):
        p.q_min[0] = 0.0
    with pytest.raises(ConfigError, match=r"q_max: expected 5 values \(as q_min\)"):
        PlantParams(Q_MIN[:5], Q_MAX, DQ_MAX, DDQ_MAX)  # the arrays disagree on nq
    with pytest.raises(ConfigError, match="1..12 values"):
        PlantParams(np.zeros(13), np.ones(13), np.ones(13), np.ones(13))
    with pytest.raises(ConfigError, match="q_min must be < q_max"):
        PlantParams(Q_MAX, Q_MIN, DQ_MAX, DDQ_MAX)
    with pytest.raises(ConfigError, match="velocity"):
        PlantParams(Q_MIN, Q_MAX, -DQ_MAX, DDQ_MAX)
    with pytest.raises(ConfigError, match="acceleration"):
        PlantParams(Q_MIN, Q_MAX, DQ_MAX, np.zeros(6))
    with pytest.raises(ConfigError, match="finite"):
        PlantParams(Q_MIN, Q_MAX, DQ_MAX, np.full(6, np.nan))
    with pytest.raises(ConfigError, match="tau_s"):
        PlantParams(Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX, tau_s=-1.0)
    assert p.gain(0.004) == 1.0
    assert params(0.004).gain(0.004) == pytest.approx(1 - math.exp(-1))


def test_from_model_duck_typed() -> None:
    class M:
        q_min, q_max, dq_max, ddq_max = Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX

    p = PlantParams.from_model(M(), tau_s=0.002)
    np.testing.assert_array_equal(p.ddq_max, DDQ_MAX)
    assert p.tau_s == 0.002


# ----------------------------------------------------------------------------- step


@pytest.mark.parametrize(
    ("tau_s", "dt"), [(0.0, 0.001), (0.0, 0.004), (0.0, 0.016), (0.004, 0.004), (0.02, 0.016)]
)
def test_step_command_converges_within_limits(tau_s: float, dt: float) -> None:
    p = params(tau_s)
    s = PlantState(np.zeros(6))
    q_cmd = np.radians([90.0, -120.0, 200.0, -150.0, 100.0, 300.0])
    q_id, dq_id = id(s.q), id(s.dq)
    peak = np.zeros(6)
    for _ in range(int(20.0 / dt)):
        q0, dq0 = s.q.copy(), s.dq.copy()
        step(s, q_cmd, dt, p)
        assert_step_within_limits(p, q0, dq0, s, dt)
        peak = np.maximum(peak, np.abs(s.dq))
        if np.allclose(s.q, q_cmd, atol=1e-9) and s.is_at_rest(1e-9):
            break
    np.testing.assert_allclose(s.q, q_cmd, atol=1e-9)
    assert s.is_at_rest(1e-9)
    assert id(s.q) == q_id and id(s.dq) == dq_id  # updated in place
    # the big moves run at (close to) the speed limit: the model does not crawl
    assert peak[5] > 0.9 * DQ_MAX[5]


def test_dead_beat_reaches_a_reachable_command_in_one_step() -> None:
    p = params(0.0)
    s = PlantState(np.zeros(6))
    dt = 0.004
    q_cmd = 0.5 * DDQ_MAX * dt * dt  # needs half the available acceleration
    step(s, q_cmd, dt, p)
    np.testing.assert_allclose(s.q, q_cmd, rtol=1e-12)


def test_dead_beat_follows_a_ramp_with_one_period_lag() -> None:
    p = params(0.0)
    dt = 0.004
    sign = np.array([1.0, -1.0, 1.0, 1.0, 1.0, 1.0])  # away from the near limits
    v = 0.25 * DQ_MAX
    s = PlantState(np.zeros(6))
    # accelerate feasibly first (the ramp starts at rest), then cruise
    k_acc = int(np.ceil(np.max(v / (0.5 * DDQ_MAX * dt))))
    vel = np.zeros(6)
    q_sp = np.zeros(6)
    for k in range(k_acc + 80):
        vel = np.minimum(vel + 0.5 * DDQ_MAX * dt, v)
        q_sp = q_sp + sign * vel * dt
        step(s, q_sp, dt, p)
        if k > k_acc:
            np.testing.assert_allclose(s.q, q_sp, atol=1e-12)  # reached at the end of its period
            np.testing.assert_allclose(s.dq, sign * v, rtol=1e-9)


def test_first_order_lag_is_monotone_without_overshoot() -> None:
    p = params(0.02)
    s = PlantState(np.zeros(6))
    q_cmd = np.full(6, 0.01)
    prev = s.q.copy()
    for _ in range(500):
        step(s, q_cmd, 0.004, p)
        assert np.all(s.q >= prev - 1e-15) and np.all(s.q <= q_cmd + 1e-15)
        prev = s.q.copy()
    np.testing.assert_allclose(s.q, q_cmd, atol=1e-9)


def test_command_beyond_joint_limits_is_clipped_and_limits_never_crossed() -> None:
    p = params(0.0)
    dt = 0.004
    s = PlantState(Q_MAX - 0.3)
    for _ in range(600):
        q0, dq0 = s.q.copy(), s.dq.copy()
        step(s, Q_MAX + 1.0, dt, p)
        assert_step_within_limits(p, q0, dq0, s, dt)
    # it parks at the limit (within the braking margin a·dt²/8)
    assert np.all(Q_MAX - s.q <= DDQ_MAX * dt * dt / 8 + 1e-12)
    assert s.is_at_rest()


def test_non_finite_command_brakes_to_rest() -> None:
    p = params()
    s = PlantState(np.zeros(6), 0.5 * DQ_MAX)
    cmd = np.full(6, np.nan)
    cmd[0] = np.inf
    for _ in range(1000):
        dq0 = s.dq.copy()
        step(s, cmd, 0.004, p)
        assert np.all(np.abs(s.dq - dq0) <= DDQ_MAX * 0.004 * (1 + REL))
    assert s.is_at_rest()
    assert np.all(np.isfinite(s.q))


def test_zero_or_negative_dt_does_nothing() -> None:
    p = params()
    s = PlantState(np.zeros(6), np.ones(6))
    step(s, np.ones(6), 0.0, p)
    decelerate(s, -1.0, p)
    np.testing.assert_array_equal(s.q, np.zeros(6))
    np.testing.assert_array_equal(s.dq, np.ones(6))


finite_q = st.lists(st.floats(-8.0, 8.0), min_size=6, max_size=6)
any_q = st.lists(
    st.one_of(st.floats(-8.0, 8.0), st.sampled_from([math.nan, math.inf, -math.inf, 1e300])),
    min_size=6,
    max_size=6,
)


@settings(max_examples=60, deadline=None)
@given(
    q0=finite_q,
    cmds=st.lists(any_q, min_size=1, max_size=12),
    hold=st.integers(1, 25),
    dt=st.sampled_from([0.001, 0.002, 0.004, 0.016]),
    tau=st.sampled_from([0.0, 0.004, 0.05]),
)
def test_property_limits_hold_for_any_command_stream(q0, cmds, hold, dt, tau) -> None:
    p = params(tau)
    s = PlantState(np.clip(np.array(q0), Q_MIN, Q_MAX))
    for c in cmds:
        cmd = np.array(c)
        for _ in range(hold):
            qa, dqa = s.q.copy(), s.dq.copy()
            step(s, cmd, dt, p)
            assert_step_within_limits(p, qa, dqa, s, dt)


# ----------------------------------------------------------------------------- decelerate


@pytest.mark.parametrize("dt", [0.001, 0.004, 0.016])
def test_decelerate_stops_within_ddq_max_and_holds(dt: float) -> None:
    p = params()
    v0 = 0.9 * DQ_MAX * np.array([1, -1, 1, -1, 1, -1])
    s = PlantState(np.zeros(6), v0)
    n_expected = int(np.ceil(np.max(np.abs(v0) / (DDQ_MAX * dt))))
    for k in range(n_expected + 5):
        q0, dq0 = s.q.copy(), s.dq.copy()
        decelerate(s, dt, p)
        assert_step_within_limits(p, q0, dq0, s, dt)
        # braking: speed never increases, direction never reverses
        assert np.all(np.abs(s.dq) <= np.abs(dq0) + 1e-15)
        assert np.all(s.dq * v0 >= 0.0)
        if k == n_expected - 1:
            assert s.is_at_rest()
    held = s.q.copy()
    for _ in range(100):
        decelerate(s, dt, p)
    np.testing.assert_array_equal(s.q, held)
    assert s.is_at_rest(0.0)


def test_decelerate_near_joint_limit_stays_inside() -> None:
    p = params()
    dt = 0.004
    s = PlantState(Q_MAX - 0.5, np.zeros(6))
    for _ in range(1000):  # drive at the limit envelope, then stop
        step(s, Q_MAX, dt, p)
        if np.any(Q_MAX - s.q < 0.05):
            break
    for _ in range(400):
        q0, dq0 = s.q.copy(), s.dq.copy()
        decelerate(s, dt, p)
        assert_step_within_limits(p, q0, dq0, s, dt)
    assert s.is_at_rest()


def test_plant_state_helpers() -> None:
    s = PlantState([1, 2, 3, 4, 5, 6])
    c = s.copy()
    c.q[0] = 9.0
    assert s.q[0] == 1.0 and s.is_at_rest()
    assert "PlantState" in repr(s)
    assert PlantState([1, 2, 3]).dq.shape == (3,)  # nq comes from q
    with pytest.raises(ValueError):
        PlantState([1, 2, 3], [0.0, 0.0])  # dq of another joint count
    with pytest.raises(ValueError):
        PlantState([])


def test_step_cost_is_microseconds() -> None:
    """Prints the per-call cost (a figure, not an assertion on absolute time)."""
    p = params()
    s = PlantState(np.zeros(6))
    cmd = np.full(6, 0.3)
    n = 20000
    t_step = timeit.timeit(lambda: step(s, cmd, 0.004, p), number=n) / n
    t_dec = timeit.timeit(lambda: decelerate(s, 0.004, p), number=n) / n
    print(f"\nplant.step {t_step * 1e6:.2f} us/call, plant.decelerate {t_dec * 1e6:.2f} us/call")


# ----------------------------------------------------------------------------- stalls
J = 2  # the elbow: its range (-29..256 deg) holds every test stream from 0

def _stalled_stream(v_peak: float, a: float, dt: float, stall_at: int, stall_n: int):
    """A feasible LSPB-like setpoint stream on one joint (accelerate, cruise, brake to a
    stop at exactly ``a``) with ``stall_n`` periods missing from ``stall_at`` on (the
    controller then keeps its last setpoint, as after a late RT loop). Yields the setpoint
    of each period (None while stalled) and returns the stop position."""
    q = 0.0
    v = 0.0
    out = []
    k = 0
    phase = 0
    while True:
        if phase == 0:
            v = min(v + a * dt, v_peak)
            if v >= v_peak:
                phase = 1
                k_cruise = k
        elif phase == 1:
            if k - k_cruise > 10:
                phase = 2
        else:
            v = max(v - a * dt, 0.0)
        q += v * dt
        out.append(q)
        k += 1
        if phase == 2 and v <= 0.0:
            break
    last = len(out) - 1  # the final setpoint always arrives
    stream = [None if stall_at <= i < min(stall_at + stall_n, last) else x for i, x in enumerate(out)]
    return stream, out[-1]


@pytest.mark.parametrize("dt", [0.001, 0.004, 0.016])
@pytest.mark.parametrize("stall_n", [1, 5, 25, 60])
def test_catching_up_after_a_stall_never_passes_the_commands_stop(dt: float, stall_n: int) -> None:
    """A setpoint stream that stalls (the loop woke late) and then resumes at its old speed
    and brakes to a stop: the plant catches up but never overshoots the stop position.

    The soak's clearance violation (a 2.8 cm finger into the feeder): after a 100 ms stall
    the dead-beat plant caught up on r1's shoulder at 226 deg/s, faster than its command,
    and overshot the command's stop by 24 degrees (the old bound was relative to the
    moving command, and the command decelerated as fast as the plant can)."""
    p = params(0.0)
    a = float(DDQ_MAX[J])
    rng = np.random.default_rng(stall_n)
    for v_peak_frac in (0.3, 0.6, 0.9):
        v_peak = v_peak_frac * float(DQ_MAX[J])
        n_acc = int(v_peak / (a * dt))
        for stall_at in sorted(set(rng.integers(1, max(2, n_acc + 10), 6).tolist())):
            stream, q_stop = _stalled_stream(v_peak, a, dt, stall_at, stall_n)
            s = PlantState(np.zeros(6))
            last = np.zeros(6)
            q_max_seen = 0.0
            for sp in stream + [None] * 400:
                if sp is not None:
                    last[J] = sp
                step(s, last, dt, p)
                q_max_seen = max(q_max_seen, float(s.q[J]))
            # braking during the stall stops short of the stream's own stop (the stream is
            # feasible: from any of its states it can stop by q_stop at a); after it resumes,
            # catching up must not pass it either
            assert q_max_seen <= q_stop + a * dt * dt, (v_peak, stall_at, q_max_seen - q_stop)
            np.testing.assert_allclose(s.q[J], q_stop, atol=1e-9)


def test_seven_joint_plant_steps_within_its_limits() -> None:
    """nq comes from the limits: a 7-axis plant (the Panda's figures) follows a ramp."""
    q_max = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    q_min = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    dq_max = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
    ddq_max = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    p = PlantParams(q_min, q_max, dq_max, ddq_max, tau_s=0.0)
    s = PlantState(0.5 * (q_min + q_max))
    assert s.q.shape == (7,) and s.dq.shape == (7,)
    goal = s.q + 0.3
    for _ in range(2000):
        v_prev = s.dq.copy()
        step(s, goal, 0.004, p)
        assert np.all(np.abs(s.dq) <= dq_max + 1e-12)
        assert np.all(np.abs(s.dq - v_prev) <= ddq_max * 0.004 + 1e-9)
    np.testing.assert_allclose(s.q, goal, atol=1e-9)
