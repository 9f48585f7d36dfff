r"""Trajectory generation: joint-synchronized LSPB through a path's waypoints.

The Local Planner's first step (paper, "Trajectory generation"): a geometric path
(waypoints :math:`q_0 \dots q_{m-1}` in joint space) becomes a time-parameterized
trajectory made of linear segments with parabolic blends (LSPB, trapezoidal velocity),
all joints synchronized, within the velocity and acceleration bounds
:math:`|\dot q_j| \le \dot q_{j,\max}\,s` (``s`` = ``speed_scale``) and
:math:`|\ddot q_j| \le \ddot q_{j,\max}`. It may start with a non-zero velocity
:math:`\dot q(0) = \dot q_0` (a new path arriving while the robot moves) and always
ends at rest on the last waypoint. The local planner samples it every period ``T``
for the desired position and velocity :math:`(q_d, \dot q_d)` of the one-step QP.

Segment model (one two-point boundary value problem per pair of waypoints)
-------------------------------------------------------------------------
Segment ``i`` goes from :math:`(q_i, v_i)` to :math:`(q_{i+1}, v_{i+1})` in a time
:math:`T_i` common to all joints. Per joint (drop the index ``j``; :math:`\Delta =
q_{i+1} - q_i`, bounds :math:`\bar v, a`) the profile is accelerate – cruise –
accelerate: ramp from :math:`v_0` to a cruise velocity :math:`v_c` at :math:`\pm a`,
cruise, ramp from :math:`v_c` to :math:`v_1` at :math:`\pm a`. With
:math:`t_1 = |v_c - v_0|/a`, :math:`t_3 = |v_1 - v_c|/a`, :math:`t_c = T - t_1 - t_3
\ge 0` the displacement is

.. math::
    D(v_c, T) = v_c T - \frac{(v_c - v_0)|v_c - v_0| + (v_c - v_1)|v_c - v_1|}{2a},
    \qquad \partial D / \partial v_c = t_c \ge 0 ,

so for a fixed ``T`` the reachable displacements are the interval
:math:`[D(v_{lo}), D(v_{hi})]` with :math:`v_{hi} = \min(\bar v, (v_0+v_1+aT)/2)`,
:math:`v_{lo} = \max(-\bar v, (v_0+v_1-aT)/2)` (valid for :math:`T \ge |v_1-v_0|/a`),
and the :math:`v_c` that hits :math:`\Delta` exactly is unique; ``D`` is piecewise
quadratic in :math:`v_c` (breakpoints :math:`v_0, v_1`), so it is solved in closed form.

The feasible durations of one joint are :math:`[T_{\min}, \infty)` minus at most one
open *blocked interval* :math:`(T_{b1}, T_{b2})`: with both boundary velocities of the
same sign and a short displacement (:math:`|\Delta| < (v_0^2+v_1^2)/2a`) the joint can
either pass straight through or must reverse, nothing in between. Both
:math:`T_{\min}` and the blocked interval are computed in closed form from
:math:`D_{\min}(T) = D(v_{lo}(T), T)` (triangular: :math:`(v_0^2+v_1^2-2v_c^2)/2a`;
cruise at :math:`-\bar v`: :math:`-\bar v T + ((\bar v+v_0)^2+(\bar v+v_1)^2)/2a`) and
its mirror for :math:`D_{\max}`. The segment time is the smallest
:math:`T \ge \max_j T_{\min,j}` that lies in no joint's blocked interval (the
*synchronization*; the slowest joint sets it). For a rest-to-rest segment this is the
analytic LSPB time :math:`T = |\Delta|/\bar v + \bar v/a` if :math:`|\Delta| \ge
\bar v^2/a`, else :math:`2\sqrt{|\Delta|/a}`, of the limiting joint.

The other joints are stretched to that ``T``. First choice: the *phase-synchronized*
profile (same :math:`t_1, t_c, t_3` as the limiting joint, the joint's own ramp
accelerations :math:`a_1 = (v_c - v_0)/t_1`, :math:`a_3 = (v_1 - v_c)/t_3` and
:math:`v_c = (\Delta - (v_0 t_1 + v_1 t_3)/2)/(T - (t_1+t_3)/2)`), used when it is within
the bounds and the joint moves monotonically (:math:`v_0, v_c, v_1` all of the sign of
:math:`\Delta`); for a rest-to-rest segment it keeps the motion on the straight line
:math:`q_i \to q_{i+1}`. Otherwise the full-acceleration profile with the :math:`v_c`
solved from :math:`D(v_c, T) = \Delta` (full-acceleration braking keeps any excursion
to the braking distance :math:`v^2/2a`).

Via velocities (the heuristic)
------------------------------
:math:`v_0 = \dot q_0` (clipped to the joint's physical limit), :math:`v_{m-1} = 0`.
For an interior waypoint ``k`` and joint ``j``, with :math:`\Delta_{k}` the
displacement of segment ``k`` and :math:`\hat T_k` its rest-to-rest synchronized
time: :math:`v_{k,j} = 0` if the joint reverses or stops there
(:math:`\Delta_{k-1,j}\Delta_{k,j} \le 0`), else the mean of the adjacent segments'
average velocities :math:`\tfrac12(\Delta_{k-1,j}/\hat T_{k-1} + \Delta_{k,j}/\hat T_k)`,
limited to :math:`\bar v_j` and to :math:`\sqrt{a_j \min(|\Delta_{k-1,j}|, |\Delta_{k,j}|)}`.
The last bound gives :math:`v_0^2 + v_1^2 \le 2a|\Delta|` on every interior segment:
no blocked interval there, and every joint moves monotonically between the two
waypoints (no overshoot; only the first segment, from an arbitrary :math:`\dot q_0`,
may overshoot, by at most the braking distance :math:`\dot q_0^2/2a`).

If :math:`|\dot q_{0,j}|` exceeds the (speed-scaled) bound, a braking prefix first
decelerates those joints at :math:`a_j` to :math:`\pm\bar v_j`; the first segment
then starts from the state at the prefix's end.

Waypoints are passed exactly (each segment is a BVP between them): the position at
``waypoint_times[k]`` is ``waypoints[k]`` (the piece starting there is built from it),
and the previous piece arrives there to float round-off (measured < 1e-14 rad and
rad/s over random paths of a few rad; the tests allow 1e-9). Between waypoints the default mode may
leave the straight joint-space line (non-zero via velocities of different ratios);
``stop_at_waypoints=True`` stops at every waypoint and scales each segment as a 1-D
LSPB along the line (bounds :math:`\min_j \bar v_j/|\Delta_j|`,
:math:`\min_j a_j/|\Delta_j|`), so the path is followed exactly (NRM), at the cost of
time.

Representation and sampling
---------------------------
The trajectory is stored as ``K`` pieces with common breakpoints for all joints; piece
``k`` starts at :math:`t_k` with coefficients :math:`(q_k, \dot q_k, \ddot q_k)`, so
:math:`q(t) = q_k + \dot q_k\tau + \tfrac12\ddot q_k\tau^2`, :math:`\tau = t - t_k`.
:meth:`Trajectory.sample` is a numba kernel that finds the piece from a cached index
(the RT loop asks for increasing times) or by binary search, and writes into the
caller's arrays: no allocation. A final piece holds the goal at rest.

Cost (2-core dev VM, Python 3.11, numba 0.68): :meth:`Trajectory.sample` about
1.0 µs per call (a numpy ``out=`` version measured 9–14 µs); :func:`plan_lspb` about
0.1–0.2 ms for 2–50 waypoints (mostly input validation). The numba kernels are cached
on disk (``cache=True``); the first compile after a change of this file takes a few
seconds of CPU.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from multiflex_core.errors import MultiflexError

__all__ = ["Trajectory", "TrajectoryError", "hold", "plan_lspb"]

#: Consecutive waypoints closer than this (max-norm) [rad] are one waypoint.
DUPLICATE_TOL_RAD = 1e-12

_REL = 1e-12  # relative slack for accepting a phase-synchronized profile / blocked-interval edges


class TrajectoryError(MultiflexError):
    """Bad input to the trajectory generator (shape, NaN, non-positive limits).

    Args:
        problem: what is wrong, in words (``"waypoints[3, 2] is nan"``).
    """

    def __init__(self, problem: str) -> None:
        self.problem = problem
        super().__init__(f"trajectory: {problem}")


# --------------------------------------------------------------------------------------
# 1-D two-point BVP (numba kernels; scalar math)
# --------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _disp(vc: float, T: float, v0: float, v1: float, a: float) -> float:
    """Displacement of the ramp–cruise–ramp profile with cruise velocity ``vc``."""
    e0 = vc - v0
    e1 = vc - v1
    return vc * T - (e0 * abs(e0) + e1 * abs(e1)) / (2.0 * a)


@numba.njit(cache=True)
def _falling_root(X: float, w0: float, w1: float, vm: float, a: float) -> float:
    """The T on the falling branch of D_min(T; w0, w1) with D_min(T) = X."""
    s2 = w0 * w0 + w1 * w1
    d_c = (s2 - 2.0 * vm * vm) / (2.0 * a)
    if X >= d_c:
        vc = -math.sqrt(max(0.0, 0.5 * (s2 - 2.0 * a * X)))
        return (w0 + w1 - 2.0 * vc) / a
    return (((vm + w0) ** 2 + (vm + w1) ** 2) / (2.0 * a) - X) / vm


@numba.njit(cache=True)
def _lower_set(X: float, w0: float, w1: float, vm: float, a: float) -> tuple[float, float, float]:
    """{T >= |w1-w0|/a : D_min(T; w0, w1) <= X} as ``[lo, inf) minus (g1, g2)``."""
    tv = abs(w1 - w0) / a
    m0 = min(w0, w1)
    s2 = w0 * w0 + w1 * w1
    d_tv = (s2 - 2.0 * m0 * m0) / (2.0 * a)
    if m0 > 0.0:
        # D_min rises from d_tv to the peak s2/2a (stop and restart), then falls.
        if X >= s2 / (2.0 * a):
            return tv, tv, tv
        if X >= d_tv:
            vc = math.sqrt(max(0.0, 0.5 * (s2 - 2.0 * a * X)))
            r1 = (w0 + w1 - 2.0 * vc) / a
            r2 = _falling_root(X, w0, w1, vm, a)
            return tv, r1, r2
        r = _falling_root(X, w0, w1, vm, a)
        return r, r, r
    if X >= d_tv:
        return tv, tv, tv
    r = _falling_root(X, w0, w1, vm, a)
    return r, r, r


@numba.njit(cache=True)
def _joint_window(
    d: float, v0: float, v1: float, vm: float, a: float
) -> tuple[float, float, float]:
    """Feasible durations of one joint: ``[t_min, inf)`` minus the open gap (g1, g2)."""
    lo_a, ga1, ga2 = _lower_set(d, v0, v1, vm, a)  # D_min(T) <= d
    lo_b, gb1, gb2 = _lower_set(-d, -v0, -v1, vm, a)  # D_max(T) >= d (mirrored)
    lo = max(lo_a, lo_b)
    if ga2 > ga1:
        g1, g2 = ga1, ga2
    else:
        g1, g2 = gb1, gb2
    if g1 < lo < g2:
        lo = g2
    if g2 <= lo:
        g1 = lo
        g2 = lo
    return lo, g1, g2


@numba.njit(cache=True)
def _solve_vc(d: float, v0: float, v1: float, vm: float, a: float, T: float) -> float:
    """Cruise velocity of the full-acceleration profile of duration T hitting ``d``."""
    b1 = min(v0, v1)
    b2 = max(v0, v1)
    vlo = min(max(-vm, 0.5 * (v0 + v1 - a * T)), b1)
    vhi = max(min(vm, 0.5 * (v0 + v1 + a * T)), b2)
    if d <= _disp(vlo, T, v0, v1, a):
        return vlo
    if d >= _disp(vhi, T, v0, v1, a):
        return vhi
    if d <= _disp(b1, T, v0, v1, a):
        # vc below both: vc^2 + B vc + C = 0, larger root
        B = a * T - (v0 + v1)
        C = 0.5 * (v0 * v0 + v1 * v1) - a * d
        sq = math.sqrt(max(0.0, B * B - 4.0 * C))
        vc = -2.0 * C / (B + sq) if B > 0.0 else 0.5 * (sq - B)
        return min(max(vc, vlo), b1)
    if d >= _disp(b2, T, v0, v1, a):
        # vc above both: vc^2 - B vc + C = 0, smaller root
        B = a * T + (v0 + v1)
        C = 0.5 * (v0 * v0 + v1 * v1) + a * d
        sq = math.sqrt(max(0.0, B * B - 4.0 * C))
        vc = 2.0 * C / (B + sq) if B > 0.0 else 0.5 * (B - sq)
        return min(max(vc, b2), vhi)
    # vc between v0 and v1: D is linear in vc with slope t_c = T - |v1 - v0|/a
    slope = T - (b2 - b1) / a
    if slope <= 0.0:
        return 0.5 * (b1 + b2)
    vc = (d - (b2 - b1) * (v0 + v1) / (2.0 * a)) / slope
    return min(max(vc, b1), b2)


@numba.njit(cache=True)
def _set_full(P: NDArray[np.float64], j: int, vc: float, v0: float, v1: float, a: float, T: float) -> None:
    """Write the full-acceleration profile (t1, a1, vc, tc, t3, a3) into P[j]."""
    e0 = vc - v0
    e1 = v1 - vc
    t1 = abs(e0) / a
    t3 = abs(e1) / a
    P[j, 0] = t1
    P[j, 1] = a if e0 > 0.0 else (-a if e0 < 0.0 else 0.0)
    P[j, 2] = vc
    P[j, 3] = max(0.0, T - t1 - t3)
    P[j, 4] = t3
    P[j, 5] = a if e1 > 0.0 else (-a if e1 < 0.0 else 0.0)


@numba.njit(cache=True)
def _rest_time(d: float, vm: float, a: float) -> float:
    """Analytic rest-to-rest LSPB time of one joint."""
    d = abs(d)
    if d * a >= vm * vm:
        return d / vm + vm / a
    return 2.0 * math.sqrt(d / a)


@numba.njit(cache=True)
def _segment(
    q0: NDArray[np.float64],
    q1: NDArray[np.float64],
    v0: NDArray[np.float64],
    v1: NDArray[np.float64],
    vm: NDArray[np.float64],
    am: NDArray[np.float64],
    exact: bool,
    P: NDArray[np.float64],
) -> float:
    """Solve one synchronized segment; profiles into P (n joints, 6 LSPB values each: t1, a1, vc, tc, t3, a3); returns its duration."""
    n = q0.shape[0]
    for j in range(n):
        for c in range(6):
            P[j, c] = 0.0
    at_rest = True
    for j in range(n):
        if v0[j] != 0.0 or v1[j] != 0.0:
            at_rest = False
    if exact and at_rest:
        vs = np.inf
        as_ = np.inf
        for j in range(n):
            d = abs(q1[j] - q0[j])
            if d > 0.0:
                vs = min(vs, vm[j] / d)
                as_ = min(as_, am[j] / d)
        if vs == np.inf:
            return 0.0
        if vs * vs <= as_:
            ta = vs / as_
            T = 1.0 / vs + ta
        else:
            ta = math.sqrt(1.0 / as_)
            T = 2.0 * ta
        for j in range(n):
            vc = (q1[j] - q0[j]) / (T - ta)
            acc = vc / ta
            P[j, 0] = ta
            P[j, 1] = acc
            P[j, 2] = vc
            P[j, 3] = max(0.0, T - 2.0 * ta)
            P[j, 4] = ta
            P[j, 5] = -acc
        return T

    # P[j, 0:3] hold joint j's feasible window (t_min, gap start, gap end) until solved
    T = 0.0
    r = 0
    for j in range(n):
        lo, g1, g2 = _joint_window(q1[j] - q0[j], v0[j], v1[j], vm[j], am[j])
        P[j, 0] = lo
        P[j, 1] = g1
        P[j, 2] = g2
        if lo > T:
            T = lo
            r = j
    for _ in range(n + 1):  # leave every joint's blocked interval (T only grows)
        changed = False
        for j in range(n):
            if P[j, 1] + _REL * (1.0 + P[j, 1]) < T < P[j, 2]:
                T = P[j, 2]
                changed = True
        if not changed:
            break
    for j in range(n):
        P[j, 0] = 0.0
        P[j, 1] = 0.0
        P[j, 2] = 0.0
    if T <= 0.0:
        return 0.0

    vc_r = _solve_vc(q1[r] - q0[r], v0[r], v1[r], vm[r], am[r], T)
    _set_full(P, r, vc_r, v0[r], v1[r], am[r], T)
    t1r = P[r, 0]
    tcr = P[r, 3]
    t3r = P[r, 4]
    sync = t1r > 1e-9 * T and t3r > 1e-9 * T
    for j in range(n):
        if j == r:
            continue
        d = q1[j] - q0[j]
        # phase-synchronize only monotone motions (gentler ramps would overshoot more)
        if sync and d * v0[j] >= 0.0 and d * v1[j] >= 0.0 and (d != 0.0 or v0[j] == v1[j] == 0.0):
            vc = (d - 0.5 * (v0[j] * t1r + v1[j] * t3r)) / (T - 0.5 * (t1r + t3r))
            a1 = (vc - v0[j]) / t1r
            a3 = (v1[j] - vc) / t3r
            lim_a = am[j] * (1.0 + _REL)
            if (
                abs(vc) <= vm[j] * (1.0 + _REL)
                and abs(a1) <= lim_a
                and abs(a3) <= lim_a
                and vc * d >= 0.0
            ):
                P[j, 0] = t1r
                P[j, 1] = a1
                P[j, 2] = vc
                P[j, 3] = tcr
                P[j, 4] = t3r
                P[j, 5] = a3
                continue
        vc = _solve_vc(d, v0[j], v1[j], vm[j], am[j], T)
        _set_full(P, j, vc, v0[j], v1[j], am[j], T)
    return T


@numba.njit(cache=True)
def _eval(P: NDArray[np.float64], j: int, q0: float, v0: float, tau: float) -> tuple[float, float]:
    """Position and velocity of joint j's 3-phase profile at segment time tau."""
    t1 = P[j, 0]
    a1 = P[j, 1]
    if tau <= t1:
        return q0 + tau * (v0 + 0.5 * a1 * tau), v0 + a1 * tau
    q = q0 + t1 * (v0 + 0.5 * a1 * t1)
    vc = P[j, 2]
    tau -= t1
    tc = P[j, 3]
    if tau <= tc:
        return q + vc * tau, vc
    q += vc * tc
    tau -= tc
    a3 = P[j, 5]
    return q + tau * (vc + 0.5 * a3 * tau), vc + a3 * tau


@numba.njit(cache=True)
def _acc(P: NDArray[np.float64], j: int, tau: float) -> float:
    if tau < P[j, 0]:
        return float(P[j, 1])
    if tau < P[j, 0] + P[j, 3]:
        return 0.0
    return float(P[j, 5])


@numba.njit(cache=True)
def _emit(C: NDArray[np.float64], k: int, t0: float, T: float, q0: NDArray[np.float64], v0: NDArray[np.float64], P: NDArray[np.float64]) -> int:
    """Append the pieces of one segment (start t0, duration T) to C; returns new count."""
    n = q0.shape[0]
    bp = np.empty(2 * n)
    for j in range(n):
        bp[2 * j] = P[j, 0]
        bp[2 * j + 1] = P[j, 0] + P[j, 3]
    for i in range(1, 2 * n):  # insertion sort (tiny array; np.sort is slow to compile)
        x = bp[i]
        h = i - 1
        while h >= 0 and bp[h] > x:
            bp[h + 1] = bp[h]
            h -= 1
        bp[h + 1] = x
    tol = 1e-12 * max(1.0, T)
    starts = np.empty(2 * n + 1)
    ns = 1
    starts[0] = 0.0
    for i in range(2 * n):
        s = bp[i]
        if tol < s < T - tol and s > starts[ns - 1] + tol:
            starts[ns] = s
            ns += 1
    for i in range(ns):
        s = starts[i]
        e = starts[i + 1] if i + 1 < ns else T
        mid = 0.5 * (s + e)
        C[k, 0] = t0 + s
        for j in range(n):
            q, v = _eval(P, j, q0[j], v0[j], s)
            C[k, 1 + j] = q
            C[k, 1 + n + j] = v
            C[k, 1 + 2 * n + j] = _acc(P, j, mid)
        k += 1
    return k


@numba.njit(cache=True)
def _build(
    W: NDArray[np.float64],
    vm: NDArray[np.float64],
    am: NDArray[np.float64],
    dq0: NDArray[np.float64],
    exact: bool,
    C: NDArray[np.float64],
    wp_times: NDArray[np.float64],
    vias: NDArray[np.float64],
    Wp: NDArray[np.float64],
    P: NDArray[np.float64],
    Th: NDArray[np.float64],
) -> int:
    """Plan through W (m, n) from velocity dq0; pieces into C; returns the piece count.

    Work arrays: Wp (m, n) = a copy of W, P (n, 6), Th (m,); vias (m, n) must be zero.
    """
    m, n = W.shape
    k = 0
    t = 0.0
    # braking prefix for joints faster than the (speed-scaled) bound
    tb = 0.0
    for j in range(n):
        tb = max(tb, (abs(dq0[j]) - vm[j]) / am[j])
    for j in range(n):
        vias[0, j] = dq0[j]
    if tb > 0.0:
        for j in range(n):
            tj = max(0.0, (abs(dq0[j]) - vm[j]) / am[j])
            vc = min(max(dq0[j], -vm[j]), vm[j])
            P[j, 0] = tj
            P[j, 1] = 0.0 if tj == 0.0 else (-am[j] if dq0[j] > 0.0 else am[j])
            P[j, 2] = vc
            P[j, 3] = tb - tj
            P[j, 4] = 0.0
            P[j, 5] = 0.0
        k = _emit(C, k, t, tb, W[0], dq0, P)
        for j in range(n):
            Wp[0, j], _ = _eval(P, j, W[0, j], dq0[j], tb)
            vias[0, j] = P[j, 2]
        t = tb
    # via velocities (heuristic)
    if m > 2 and not exact:
        for i in range(m - 1):
            Th[i] = 0.0
            for j in range(n):
                Th[i] = max(Th[i], _rest_time(Wp[i + 1, j] - Wp[i, j], vm[j], am[j]))
        for i in range(1, m - 1):
            for j in range(n):
                dp = Wp[i, j] - Wp[i - 1, j]
                dn = Wp[i + 1, j] - Wp[i, j]
                if dp * dn > 0.0 and Th[i - 1] > 0.0 and Th[i] > 0.0:
                    v = 0.5 * (dp / Th[i - 1] + dn / Th[i])
                    lim = min(vm[j], math.sqrt(am[j] * min(abs(dp), abs(dn))))
                    vias[i, j] = min(max(v, -lim), lim)
    wp_times[0] = 0.0
    for i in range(m - 1):
        T = _segment(Wp[i], Wp[i + 1], vias[i], vias[i + 1], vm, am, exact, P)
        if T > 0.0:
            k = _emit(C, k, t, T, Wp[i], vias[i], P)
            t += T
        wp_times[i + 1] = t
    # terminal piece: the goal, at rest
    C[k, 0] = t
    for j in range(n):
        C[k, 1 + j] = W[m - 1, j]
        C[k, 1 + n + j] = 0.0
        C[k, 1 + 2 * n + j] = 0.0
    return k + 1


# --------------------------------------------------------------------------------------
# sampling kernels (hot path)
# --------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _locate(C: NDArray[np.float64], hint: NDArray[np.int64], t: float) -> int:
    K = C.shape[0]
    k: int = hint[0]
    if C[k, 0] <= t:
        if k + 1 >= K or t < C[k + 1, 0]:
            return k
        if k + 2 >= K or t < C[k + 2, 0]:
            hint[0] = k + 1
            return k + 1
        lo = k + 2
        hi = K - 1
    else:
        lo = 0
        hi = k - 1
    while lo < hi:  # last piece with start <= t (C[0, 0] == 0 <= t)
        mid = (lo + hi + 1) >> 1
        if C[mid, 0] <= t:
            lo = mid
        else:
            hi = mid - 1
    hint[0] = lo
    return lo


@numba.njit(cache=True)
def _sample(C: NDArray[np.float64], hint: NDArray[np.int64], t: float, q_out: NDArray[np.float64], dq_out: NDArray[np.float64]) -> None:
    n = (C.shape[1] - 1) // 3
    if q_out.shape[0] != n or dq_out.shape[0] != n:
        raise TrajectoryError("sample(): q_out and dq_out must have shape (n_joints,)")
    if not t > 0.0:  # also NaN
        t = 0.0
    k = _locate(C, hint, t)
    tau = t - C[k, 0]
    for j in range(n):
        v = C[k, 1 + n + j]
        a = C[k, 1 + 2 * n + j]
        q_out[j] = C[k, 1 + j] + tau * (v + 0.5 * a * tau)
        dq_out[j] = v + a * tau


@numba.njit(cache=True)
def _sample_full(
    C: NDArray[np.float64], hint: NDArray[np.int64], t: float, q_out: NDArray[np.float64], dq_out: NDArray[np.float64], ddq_out: NDArray[np.float64]
) -> None:
    n = (C.shape[1] - 1) // 3
    if q_out.shape[0] != n or dq_out.shape[0] != n or ddq_out.shape[0] != n:
        raise TrajectoryError("sample(): q_out, dq_out, ddq_out must have shape (n_joints,)")
    if not t > 0.0:
        t = 0.0
    k = _locate(C, hint, t)
    tau = t - C[k, 0]
    for j in range(n):
        v = C[k, 1 + n + j]
        a = C[k, 1 + 2 * n + j]
        q_out[j] = C[k, 1 + j] + tau * (v + 0.5 * a * tau)
        dq_out[j] = v + a * tau
        ddq_out[j] = a


# --------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------


class Trajectory:
    """A joint trajectory made of piecewise-quadratic pieces; made by :func:`plan_lspb`.

    Attributes:
        duration: time [s] from the start to reaching the last waypoint at rest.
        n_joints: number of joints ``n``.
        waypoints: (m, n) the waypoints actually used (consecutive duplicates removed).
        waypoint_times: (m,) [s] when each of ``waypoints`` is passed (the first is 0).
        via_velocities: (m, n) [rad/s] the velocity at each waypoint, i.e. at
            ``waypoint_times`` (the first is the clipped initial velocity; the last is 0).
        dq_max: (n,) [rad/s] the velocity bound used (``dq_max * speed_scale``).
        ddq_max: (n,) [rad/s^2] the acceleration bound used.
        n_pieces: number of stored pieces (incl. the final rest piece).

    :meth:`sample` keeps a cached piece index, so one ``Trajectory`` should be sampled
    from one thread.
    """

    __slots__ = (
        "_C",
        "_hint",
        "duration",
        "n_joints",
        "waypoints",
        "waypoint_times",
        "via_velocities",
        "dq_max",
        "ddq_max",
    )

    def __init__(
        self,
        pieces: NDArray[np.float64],
        waypoints: NDArray[np.float64],
        waypoint_times: NDArray[np.float64],
        via_velocities: NDArray[np.float64],
        dq_max: NDArray[np.float64],
        ddq_max: NDArray[np.float64],
    ) -> None:
        """Wrap precomputed pieces; use :func:`plan_lspb` or :func:`hold` instead.

        Args:
            pieces: (K, 1 + 3n) rows ``[t_k, q_k (n), dq_k (n), ddq_k (n)]``, t_0 = 0,
                increasing start times, the last row at rest.
            waypoints: (m, n) waypoints passed.
            waypoint_times: (m,) times [s] they are passed.
            via_velocities: (m, n) velocities there [rad/s].
            dq_max: (n,) velocity bound used [rad/s].
            ddq_max: (n,) acceleration bound used [rad/s^2].
        """
        self._C = np.ascontiguousarray(pieces, dtype=np.float64)
        self._hint = np.zeros(1, dtype=np.int64)
        self.n_joints = int(waypoints.shape[1])
        self.duration = float(self._C[-1, 0])
        self.waypoints = waypoints
        self.waypoint_times = waypoint_times
        self.via_velocities = via_velocities
        self.dq_max = dq_max
        self.ddq_max = ddq_max
        for arr in (self.waypoints, self.waypoint_times, self.via_velocities):
            arr.flags.writeable = False

    @property
    def n_pieces(self) -> int:
        """Number of stored pieces."""
        return int(self._C.shape[0])

    @property
    def q_start(self) -> NDArray[np.float64]:
        """(n,) position at t = 0 [rad] (a copy)."""
        return self._C[0, 1 : 1 + self.n_joints].copy()

    @property
    def q_end(self) -> NDArray[np.float64]:
        """(n,) final position [rad] (a copy), held for ``t >= duration``."""
        return self._C[-1, 1 : 1 + self.n_joints].copy()

    def sample(
        self,
        t: float,
        q_out: NDArray[np.float64],
        dq_out: NDArray[np.float64],
        ddq_out: NDArray[np.float64] | None = None,
    ) -> None:
        """Desired state at time ``t`` [s] since the start, written into the out arrays.

        Hot path (no allocation). ``t`` is clamped to ``[0, duration]`` (``t < 0`` or
        NaN gives the start state; ``t >= duration`` the goal at rest).

        Args:
            t: time since the trajectory's start [s].
            q_out: (n,) float64, receives the position [rad].
            dq_out: (n,) float64, receives the velocity [rad/s].
            ddq_out: optional (n,) float64, receives the acceleration [rad/s^2]
                (piecewise constant; at a breakpoint, the value of the piece starting there).
        """
        if ddq_out is None:
            _sample(self._C, self._hint, t, q_out, dq_out)
        else:
            _sample_full(self._C, self._hint, t, q_out, dq_out, ddq_out)

    def _pieces_at(self, ts: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        tt = np.asarray(ts, dtype=np.float64).reshape(-1)
        tt = np.where(tt > 0.0, tt, 0.0)  # NaN -> 0 as in sample()
        k = np.searchsorted(self._C[:, 0], tt, side="right") - 1
        k = np.clip(k, 0, self._C.shape[0] - 1)
        return tt - self._C[k, 0], k

    def sample_array(self, ts: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions and velocities at many times (vectorized; allocates).

        Args:
            ts: (k,) times [s]; clamped like :meth:`sample`.

        Returns:
            ``(q, dq)``, each (k, n) [rad], [rad/s].
        """
        tau, k = self._pieces_at(ts)
        n = self.n_joints
        tau = tau[:, None]
        q0 = self._C[k, 1 : 1 + n]
        v = self._C[k, 1 + n : 1 + 2 * n]
        a = self._C[k, 1 + 2 * n : 1 + 3 * n]
        return q0 + tau * (v + 0.5 * a * tau), v + a * tau

    def ddq_array(self, ts: ArrayLike) -> NDArray[np.float64]:
        """Accelerations [rad/s^2] at many times, (k, n) (piecewise constant)."""
        _, k = self._pieces_at(ts)
        n = self.n_joints
        return self._C[k, 1 + 2 * n : 1 + 3 * n].copy()

    def breakpoints(self) -> NDArray[np.float64]:
        """(K,) start times [s] of the pieces (a copy); acceleration changes only there."""
        return self._C[:, 0].copy()

    def __repr__(self) -> str:
        return (
            f"Trajectory(duration={self.duration:.4f} s, waypoints={self.waypoints.shape[0]}, "
            f"pieces={self.n_pieces})"
        )


def _vector(name: str, x: ArrayLike, n: int | None) -> NDArray[np.float64]:
    try:
        arr = np.array(x, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(f"{name} is not a numeric array ({exc})") from None
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
        want = f"({n},)" if n is not None else "(n,)"
        raise TrajectoryError(f"{name} must have shape {want}, got {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise TrajectoryError(f"{name}[{bad[0]}] is {arr[bad[0]]} (must be finite)")
    return arr


def hold(q: ArrayLike) -> Trajectory:
    """A trajectory that stays at ``q`` (duration 0, velocity 0): Idle, NMA, Wait.

    Its ``dq_max`` / ``ddq_max`` attributes are ``inf`` (no bound was involved).

    Args:
        q: (n,) joint position [rad].

    Raises:
        TrajectoryError: ``q`` is not a finite 1-D vector.
    """
    qv = _vector("q", q, None)
    n = qv.shape[0]
    pieces = np.zeros((1, 1 + 3 * n))
    pieces[0, 1 : 1 + n] = qv
    inf = np.full(n, np.inf)
    return Trajectory(pieces, qv[None, :].copy(), np.zeros(1), np.zeros((1, n)), inf, inf)


def plan_lspb(
    waypoints: ArrayLike,
    dq_max: ArrayLike,
    ddq_max: ArrayLike,
    dq0: ArrayLike | None = None,
    speed_scale: float = 1.0,
    *,
    stop_at_waypoints: bool = False,
) -> Trajectory:
    """Time-parameterize a joint path: synchronized LSPB segments through every waypoint.

    See the module docstring for the segment model and the via-velocity heuristic.

    Args:
        waypoints: (m, n) joint positions [rad], ``waypoints[0]`` is the current
            position. Consecutive duplicates (within :data:`DUPLICATE_TOL_RAD`) are removed.
        dq_max: (n,) velocity limits [rad/s], > 0.
        ddq_max: (n,) acceleration limits [rad/s^2], > 0.
        dq0: (n,) current velocity [rad/s] (default 0). Clipped to ``dq_max``; if it
            exceeds ``dq_max * speed_scale`` those joints first brake at ``ddq_max``.
        speed_scale: in (0, 1]; scales the velocity limits (NRM speed profiles).
        stop_at_waypoints: stop at every waypoint and move on the straight joint-space
            line between them (exact path following, slower). The first segment still
            starts from ``dq0``.

    Returns:
        The trajectory; it starts at ``waypoints[0]`` with velocity ``dq0`` (clipped) and
        ends at rest at ``waypoints[-1]``. A single waypoint with zero velocity gives
        :func:`hold`.

    Raises:
        TrajectoryError: wrong shapes, non-finite values, non-positive limits or a
            ``speed_scale`` outside (0, 1].
    """
    vmax = _vector("dq_max", dq_max, None)
    n = vmax.shape[0]
    amax = _vector("ddq_max", ddq_max, n)
    for name, arr in (("dq_max", vmax), ("ddq_max", amax)):
        if not (arr > 0.0).all():
            bad = np.flatnonzero(~(arr > 0.0))
            raise TrajectoryError(f"{name}[{bad[0]}] = {arr[bad[0]]} (must be > 0)")
    try:
        W = np.array(waypoints, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(f"waypoints are not a numeric array ({exc})") from None
    if W.ndim != 2 or W.shape[1] != n or W.shape[0] < 1:
        raise TrajectoryError(f"waypoints must have shape (m >= 1, {n}), got {W.shape}")
    finite = np.isfinite(W)
    if not finite.all():
        i, j = (int(x) for x in np.argwhere(~finite)[0])
        raise TrajectoryError(f"waypoints[{i}, {j}] is {W[i, j]} (must be finite)")
    try:
        s = float(speed_scale)
    except (TypeError, ValueError):
        s = math.nan
    if not (0.0 < s <= 1.0):
        raise TrajectoryError(f"speed_scale = {speed_scale} (must be in (0, 1])")
    v0 = np.zeros(n) if dq0 is None else _vector("dq0", dq0, n)
    np.clip(v0, -vmax, vmax, out=v0)

    keep = np.ones(W.shape[0], dtype=bool)
    keep[1:] = np.max(np.abs(np.diff(W, axis=0)), axis=1) > DUPLICATE_TOL_RAD
    W = np.ascontiguousarray(W[keep])
    if W.shape[0] == 1:
        if not np.any(v0):
            return hold(W[0])
        W = np.vstack([W, W])  # come back to the start and stop there

    vm = vmax * s
    m = W.shape[0]
    C = np.empty(((n + 1) + (m - 1) * (2 * n + 1) + 1, 1 + 3 * n))
    wp_times = np.empty(m)
    vias = np.zeros((m, n))
    work_p = np.zeros((n, 6))
    K = _build(
        W, vm, amax, v0, bool(stop_at_waypoints), C, wp_times, vias, W.copy(), work_p, np.empty(m)
    )
    vias[0] = v0  # the velocity at t = 0 (the first segment starts after any braking prefix)
    return Trajectory(C[:K].copy(), W, wp_times, vias, vm, amax.copy())
