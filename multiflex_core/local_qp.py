r"""The Local Planner's one-step QP (trajectory optimization), solved with OSQP every period.

Written below for the paper's six joints (:math:`\mathbb{R}^6`, :math:`1_6`); the code is the
same for any joint count :math:`n_q` (``LocalQP.nq``, from the limits it is built with): every
6 of the formulas is :math:`n_q`, and every kernel takes :math:`n_q` from its arrays.

The paper's problem (Sec. "Trajectory optimization")
====================================================

Decision variables :math:`u = [\dot q[k+1];\ \ddot q[k+1]] \in \mathbb{R}^{6}\times\mathbb{R}^{6}`,
period :math:`T`, :math:`H = \mathrm{diag}(\epsilon 1_6, 1_6)`:

.. math::

    \min_u\ u^T H u - [0_6;\ c]^T u, \qquad
    c = K_p \Delta q[k] + K_d \Delta\dot q[k],\quad
    \Delta q[k] = q_d - q[k],\ \Delta\dot q[k] = \dot q_d - \dot q[k]

    \text{s.t.}\quad \dot q[k+1] = \dot q[k] + \ddot q[k+1] T                  \quad (c(u) = 0)

    q_{min} \le q[k] + \dot q[k+1] T \le q_{max},\quad
    |\dot q[k+1]| \le \dot q_{max},\quad |\ddot q[k+1]| \le \ddot q_{max}

    \hat d^T J(q[k])\, \dot q[k+1] \le \hat d^T v_r
        - \alpha \log\frac{d_{react} - \|d\|}{d_{react} - d_{eq}}
        \quad \text{for every closest point pair with } \|d\| < d_{react}.

**Sign of the linear term.** The paper writes ``+[0; K_p Δq + K_d Δq̇]ᵀu``; minimising that
drives :math:`\ddot q` *away* from the desired state (for :math:`\Delta q > 0` it makes
:math:`\ddot q < 0`). We use :math:`-c^T \ddot q[k+1]`, i.e. the tracking PD the text
describes: the unconstrained optimum is :math:`\ddot q = c/2` (a PD law with gains
:math:`K_p/2, K_d/2`). :math:`K_p, K_d` are scalars or per-joint (nq,) vectors (element-wise).
:math:`q_d, \dot q_d` are whatever the trajectory generator hands in (the paper: "the next
desired"); with :math:`q_d, \dot q_d` sampled at the time of :math:`q[k]` a ramp is tracked with
zero steady-state error, sampled one period later the robot runs one period ahead.

The equivalent, well-conditioned 6-variable form (what is solved)
=================================================================

Write :math:`v = \dot q[k+1]`. The equality is solved for the acceleration,
:math:`\ddot q[k+1] = (v - \dot q[k]) / T`, so :math:`u = \Phi(v)` is an affine bijection
between :math:`\mathbb{R}^6` and the equality's solution set. Substituting,

.. math::

    u^T H u - c^T \ddot q = \epsilon\|v\|^2 + \tfrac{1}{T^2}\|v - \dot q\|^2
        - \tfrac{1}{T} c^T (v - \dot q)
      = \left(\epsilon + \tfrac{1}{T^2}\right) \|v - v^\*\|^2 + \text{const},

    v^\* = \frac{\dot q[k] + \tfrac{T}{2} c}{1 + \epsilon T^2}

because both blocks of :math:`H` are *scalar* multiples of the identity. Every bound becomes
a bound on :math:`v`, and they intersect into one box :math:`l \le v \le h`:

.. math::

    l = \max\!\left(\tfrac{q_{min} - q}{T},\ -\dot q_{max},\ \dot q - \ddot q_{max} T\right),\quad
    h = \min\!\left(\tfrac{q_{max} - q}{T},\ \dot q_{max},\ \dot q + \ddot q_{max} T\right).

The collision rows only involve :math:`v` and stay rows :math:`G v \le h_G`. Dividing the
objective by :math:`2(\epsilon + 1/T^2)` and each row by its norm gives the problem handed to
OSQP:

.. math::

    \min_v\ \tfrac12 v^T I v - v^{\*T} v \quad\text{s.t.}\quad
    \begin{bmatrix} l \\ -\infty \end{bmatrix} \le
    \begin{bmatrix} I_6 \\ \tilde G \end{bmatrix} v \le
    \begin{bmatrix} h \\ \tilde h_G \end{bmatrix},\qquad
    \tilde G_i = G_i/\|G_i\|,\ \tilde h_{G,i} = h_{G,i}/\|G_i\|

— the Euclidean projection of :math:`v^\*` onto a polytope, with :math:`P = I` and unit-norm
constraint rows: perfectly conditioned for ADMM (the paper's 12-variable form has a
:math:`10^4` spread in :math:`H` plus a :math:`T`-scaled equality, and OSQP needs thousands of
iterations on it; ``tests/bench/bench_local_qp.py`` reproduces both).

**Equivalence.** :math:`\Phi` maps the feasible set of the 6-variable problem one-to-one onto
the feasible set of the paper's problem and the objectives differ by a positive factor and a
constant, so the problems are feasible together and (strictly convex) have the same unique
minimiser: :math:`u^\star = \Phi(v^\star)`. ``tests/core/test_local_qp.py`` checks this on
1000+ problems against quadprog solving the 12-variable form (equality as ``meq``), to 1e-6 on
both :math:`\dot q[k+1]` and :math:`\ddot q[k+1]`.

Solver: OSQP, then an exact active-set finish
=============================================

OSQP is set up once (``A = [I_6; \tilde G_{max}]`` with dense 6-entry rows for ``max_rows``
collision rows: fixed sparsity; unused rows are zero with :math:`u = +\infty`) and each period
gets ``update_data_vec``/``update_data_mat`` and a warm-started ``solve`` (fixed rho 0.1,
relaxation 1.2, eps 1e-3: ~25 ADMM iterations median, p99 ~60, on the test problems). ADMM
converges only linearly: reaching 1e-6 on :math:`\ddot q = (v - \dot q)/T` needs
:math:`|\delta v|` of a few 1e-9; measured (``tests/bench/bench_local_qp.py``), OSQP alone at
eps 1e-6 is off by up to 5e-2 on :math:`\ddot q`, and with its polishing by up to 1.4e-2
(polishing unsuccessful on 1-3 % of the problems, and it prints to stdout when no
constraint is active), so OSQP's result is finished exactly: its duals give the active set, a
Goldfarb–Idnani dual active-set method for :math:`P = I` (numba, allocation-free) is
warm-started from it — when OSQP's set is right that is one tiny KKT solve plus a KKT check;
otherwise a few exact pivots. The returned :math:`v` is the exact KKT point (violation
<= ``feas_tol``), clipped into the box, so joint bounds are never exceeded. With no collision
rows the problem is separable and solved in closed form, :math:`v = \mathrm{clip}(v^\*, l, h)`
(status ``NO_ROWS``, OSQP not called).

Collision rows (sign convention)
================================

:func:`collision_rows` takes the geometry module's convention: for a closest pair,
:math:`n = (p_{robot} - p_{obstacle}) / \|\cdot\|` points **from the obstacle to the robot**
(the paper's :math:`\hat d` is :math:`-n`). With :math:`d = p_{robot} - p_{obstacle}`,
:math:`\tfrac{d}{dt}\|d\| = n^T (J v - v_r)`, the approach speed is
:math:`-\tfrac{d}{dt}\|d\| = n^T(v_r - J v)` and the row bounds it:

.. math::

    n^T (v_r - J v) \le -\alpha \log s,\quad s = \frac{d_{react} - \|d\|}{d_{react} - d_{eq}}
    \iff \underbrace{-n^T J}_{g = \hat d^T J}\ v \le
         \underbrace{-n^T v_r - \alpha \log s}_{h = \hat d^T v_r - \alpha\log s}.

At :math:`\|d\| \to d_{react}` the allowed approach speed is unbounded, at :math:`\|d\| = d_{eq}` it
is zero and below :math:`d_{eq}` the pair must separate (at a rate growing with the depth); near
:math:`d_{eq}` the gap closes like :math:`\dot e = -\tfrac{\alpha}{d_{react} - d_{eq}} e`.
:math:`v_r` is the obstacle point's velocity: zero for static objects, the other robot's point
velocity :math:`J_{other}\dot q_{other}` for robot–robot pairs. Penetration
(:math:`\|d\| \le 0`) is clamped to :math:`\|d\| = 0`, so the row demands separation at the
bounded rate :math:`\alpha \log\frac{d_{react}}{d_{react} - d_{eq}}`; :math:`s` is floored at
``1e-9`` so rows at the edge of the reaction zone stay finite (and loose).

Real time
=========

Everything is allocated in :class:`LocalQP`'s constructor, which also runs every kernel once
(numba compiles or loads its cache there) and then forbids further compilation: a call with
other dtypes or non-contiguous arrays is a ``FALLBACK_FAULT``, never a JIT stall. Per call the
only allocations are the copy of OSQP's dual vector its binding returns and Python ints; the
public ``osqp.OSQP.update/solve`` wrappers (which build dicts and a namespace per call) are
bypassed through the wrapper's extension object. ``solve`` writes into ``dq_out``.

Faults
======

``solve`` never raises. When the box is empty (the current velocity cannot be kept inside the
position/velocity limits within the acceleration limit), the rows contradict the box, the
solver fails or the input is not finite, it commands the deceleration
:math:`v = \dot q - \mathrm{clip}(\dot q, -\ddot q_{max}T, \ddot q_{max}T)` (kept inside the
position box where the acceleration limit allows; the acceleration limit is never exceeded),
returns a negative :class:`QPStatus` and counts it (:attr:`LocalQP.failures`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numba
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from multiflex_core.errors import ConfigError
from multiflex_core.robot_description import MAX_NQ

__all__ = [
    "LocalQP",
    "LocalQPConfig",
    "LocalQPStats",
    "QPStatus",
    "collision_row",
    "collision_rows",
]

_INF = 1e30  # OSQP_INFTY
_BOX_TOL = 1e-12  # [rad/s] round-off allowed when the box collapses to a point
_S_FLOOR = 1e-9  # floor of the log argument s (rows at the edge of d_react stay finite)

# OSQP status values (osqp.SolverStatus); ints so the hot path does no enum look-ups.
_OSQP_SOLVED = 1
_OSQP_SOLVED_INACCURATE = 2
_OSQP_PRIMAL_INFEASIBLE = 3
_OSQP_PRIMAL_INFEASIBLE_INACCURATE = 4
_OSQP_MAX_ITER_REACHED = 7

# _prepare return codes
_PREP_OK = 0
_PREP_BAD_STATE = 1  # q or dq not finite
_PREP_BAD_INPUT = 2  # q_d, dq_d, G or h not finite
_PREP_BOX_EMPTY = 3

# _active_set return codes
_AS_OPTIMAL = 0
_AS_INFEASIBLE = 1
_AS_MAX_ITER = 2


class QPStatus(IntEnum):
    """Outcome of :meth:`LocalQP.solve`. Negative values are faults (a deceleration was sent)."""

    OK = 0
    """Solved (OSQP + exact active-set finish) with at least one collision row."""
    NO_ROWS = 1
    """No collision rows: the separable problem was solved in closed form."""
    FALLBACK_INFEASIBLE = -1
    """Box empty or collision rows contradict it: decelerating."""
    FALLBACK_SOLVER = -2
    """The solver did not converge: decelerating."""
    FALLBACK_INVALID_INPUT = -3
    """Non-finite input: decelerating (or holding, if the state itself is not finite)."""
    FALLBACK_FAULT = -4
    """Unexpected exception inside solve(): decelerating."""


_STATUS_MIN = -4
_N_STATUS = 6


@dataclass(frozen=True, slots=True)
class LocalQPConfig:
    """Configuration of the one-step QP.

    Attributes:
        period_s: local-planner period T [s].
        kp: position gain K_p [1/s²], scalar or 6 values (the unconstrained law is
            q̈ = (K_p Δq + K_d Δq̇)/2, so the defaults give a critically damped 25 rad/s loop).
        kd: velocity gain K_d [1/s], scalar or 6 values.
        eps: ε, the weight of ‖q̇[k+1]‖² (paper: ε ≪ 1).
        alpha: α [m/s], collision-row gain (approach speed scale).
        d_react: distance below which a pair gets a row [m].
        d_eq: equilibrium distance, 0 <= d_eq < d_react [m].
        max_rows: collision rows preallocated in the OSQP workspace.
        osqp_eps_abs: OSQP absolute tolerance. OSQP only has to find the active set; the
            exact finish makes the answer exact (1e-3: ~25 ADMM iterations median, OSQP's
            active set right in ~90 % of the test problems; see the bench).
        osqp_eps_rel: OSQP relative tolerance.
        osqp_max_iter: OSQP iteration cap (bounds the solve time; the finish takes over).
        osqp_rho: OSQP step size. The scaled problem (P = I, unit rows, v in rad/s) has a fixed
            scale, so a fixed rho works: 0.1 measured best (no rho updates, no refactoring).
        osqp_alpha: OSQP relaxation parameter (1.2 measured best with rho 0.1).
        osqp_adaptive_rho: let OSQP adapt rho (every 25 iterations: deterministic).
        osqp_check_termination: OSQP checks convergence every this many iterations.
        refine: finish OSQP's result with the exact active-set method (recommended). False
            returns OSQP's solution clipped into the box (accuracy ~ osqp_eps_*).
        feas_tol: primal feasibility tolerance of the exact finish on unit-norm rows [rad/s].
        max_active_set_iter: iteration cap of the exact finish.
        braking_bound: add the braking-distance bound on joint position (a joint approaching
            its limit at speed must still be able to stop before it; the paper's one-step
            bound alone lets the box empty out at speed). Off = exactly the paper's QP.
    """

    period_s: float = 0.004
    kp: float | tuple[float, ...] = 1250.0
    kd: float | tuple[float, ...] = 100.0
    eps: float = 1e-4
    alpha: float = 0.35
    d_react: float = 0.10
    d_eq: float = 0.03
    max_rows: int = 24
    osqp_eps_abs: float = 1e-3
    osqp_eps_rel: float = 1e-3
    osqp_max_iter: int = 200
    osqp_rho: float = 0.1
    osqp_alpha: float = 1.2
    osqp_adaptive_rho: bool = False
    osqp_check_termination: int = 5
    refine: bool = True
    feas_tol: float = 1e-11
    max_active_set_iter: int = 100
    braking_bound: bool = False

    def __post_init__(self) -> None:
        for name in ("kp", "kd"):
            value = getattr(self, name)
            if not isinstance(value, int | float):
                object.__setattr__(self, name, tuple(float(x) for x in np.ravel(value)))
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` on an inconsistent configuration."""
        where = "local_planner"
        if not (self.period_s > 0.0 and math.isfinite(self.period_s)):
            raise ConfigError(where, f"period_s must be > 0, got {self.period_s}")
        for name in ("kp", "kd"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.ndim > 1 or (arr.ndim == 1 and not 1 <= arr.shape[0] <= MAX_NQ):
                raise ConfigError(
                    where, f"{name} must be a scalar or one value per joint, got {arr.shape}"
                )
            if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
                raise ConfigError(where, f"{name} must be finite and >= 0, got {arr}")
        if not (self.eps >= 0.0 and math.isfinite(self.eps)):
            raise ConfigError(where, f"eps must be >= 0, got {self.eps}")
        if not (self.alpha > 0.0 and math.isfinite(self.alpha)):
            raise ConfigError(where, f"alpha must be > 0 [m/s], got {self.alpha}")
        if not (0.0 <= self.d_eq < self.d_react and math.isfinite(self.d_react)):
            raise ConfigError(
                where, f"need 0 <= d_eq < d_react, got d_eq={self.d_eq}, d_react={self.d_react}"
            )
        if self.max_rows < 1:
            raise ConfigError(where, f"max_rows must be >= 1, got {self.max_rows}")
        if not (self.osqp_eps_abs > 0.0 and self.osqp_eps_rel >= 0.0):
            raise ConfigError(where, "osqp_eps_abs must be > 0 and osqp_eps_rel >= 0")
        if self.osqp_check_termination < 1:
            raise ConfigError(where, "osqp_check_termination must be >= 1")
        if not (0.0 < self.osqp_alpha < 2.0):
            raise ConfigError(where, f"osqp_alpha must be in (0, 2), got {self.osqp_alpha}")
        if self.osqp_max_iter < 1 or self.max_active_set_iter < 1:
            raise ConfigError(where, "iteration caps must be >= 1")
        if not (self.osqp_rho > 0.0 and self.feas_tol > 0.0):
            raise ConfigError(where, "osqp_rho and feas_tol must be > 0")


@dataclass(slots=True)
class LocalQPStats:
    """Figures of the last :meth:`LocalQP.solve` (overwritten in place every call).

    Attributes:
        n_rows: collision rows handed in.
        n_rows_used: rows in the problem (rows with ‖g‖ ≈ 0 cannot be influenced and are dropped).
        n_rows_ignored: rows dropped because ‖g‖ ≈ 0 (counted; an unsatisfiable one would
            make every problem infeasible — such pairs should be filtered upstream).
        n_rows_over_capacity: rows beyond max_rows handed in (dropped: the first max_rows
            are used; build rows with :func:`collision_rows`, which keeps the closest).
        active_rows: collision rows active at the solution.
        osqp_status: OSQP's status_val (0 when OSQP was not called).
        osqp_iterations: ADMM iterations.
        refine_iterations: exact active-set pivots after OSQP (0 = OSQP's active set was right).
        refine_disagreed: OSQP's status was overruled by the exact finish (e.g. it said
            infeasible but the problem is feasible) — counted over the lifetime.
    """

    n_rows: int = 0
    n_rows_used: int = 0
    n_rows_ignored: int = 0
    n_rows_over_capacity: int = 0
    active_rows: int = 0
    osqp_status: int = 0
    osqp_iterations: int = 0
    refine_iterations: int = 0
    refine_disagreed: int = 0


# --------------------------------------------------------------------------------------
# numba kernels (allocation-free)
# --------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _decelerate(q, dq, T, lim, dq_out):  # type: ignore[no-untyped-def]  # pragma: no cover - numba
    """v = dq - clip(dq, ±ddq_max T), then into the position box where the accel limit allows."""
    nq = q.shape[0]
    for j in range(nq):
        a = lim[3, j] * T
        d = dq[j]
        if d > a:
            v = d - a
        elif d < -a:
            v = d + a
        else:
            v = 0.0
        lo = max((lim[0, j] - q[j]) / T, d - a)
        hi = min((lim[1, j] - q[j]) / T, d + a)
        if lo <= hi:
            if v < lo:
                v = lo
            elif v > hi:
                v = hi
        dq_out[j] = v


@numba.njit(cache=True, inline="always")
def joint_box(
    q: float, dq: float, q_min: float, q_max: float, dq_max: float, ddq_max: float, T: float,
    brake: bool,
) -> tuple[float, float]:  # pragma: no cover - numba
    """The box ``[lo, hi]`` on one joint's q̇[k+1] [rad/s]: position (through
    ``q + q̇[k+1]·T``), velocity and acceleration limits, and with ``brake`` the
    braking-distance bound — from q[k+1] the joint must still stop before its limit,
    ``v ≤ B(D) = a·(−T/2 + sqrt(T²/4 + 2D/a))`` with D the room left (the inverse of
    ``D = v²/(2a) + vT/2`` for discrete braking), never tighter than full braking.
    May come out crossed (``lo > hi``) when the state is already beyond a limit."""
    a = ddq_max * T
    lj = max(max((q_min - q) / T, -dq_max), dq - a)
    hj = min(min((q_max - q) / T, dq_max), dq + a)
    if brake:
        m = 0.125 * ddq_max * T * T  # the last, fractional braking step
        d_hi = q_max - q - m
        d_lo = q - q_min - m
        b_hi = ddq_max * (-0.5 * T + math.sqrt(0.25 * T * T + 2.0 * max(d_hi, 0.0) / ddq_max))
        b_lo = ddq_max * (-0.5 * T + math.sqrt(0.25 * T * T + 2.0 * max(d_lo, 0.0) / ddq_max))
        hj = min(hj, max(b_hi, dq - a))
        lj = max(lj, min(-b_lo, dq + a))
    return lj, hj


@numba.njit(cache=True)
def _prepare(  # type: ignore[no-untyped-def]
    q, dq, q_d, dq_d, G, h, n_rows, T, c_scale, lim, gain, vec, Gs, hs, lu, Ax2d, iinfo, brake
):  # pragma: no cover - numba
    """Build the scaled 6-variable problem (module docstring) into the preallocated buffers.

    vec rows: v*, lo, hi, -v* (OSQP's q). lu rows: OSQP l, u. Writes iinfo[0] = rows used,
    iinfo[1] = rows ignored (‖g‖ ≈ 0). Returns a _PREP_* code.
    """
    nq = q.shape[0]
    iinfo[0] = 0
    iinfo[1] = 0
    for j in range(nq):
        if not (np.isfinite(q[j]) and np.isfinite(dq[j])):
            return _PREP_BAD_STATE
    for j in range(nq):
        if not (np.isfinite(q_d[j]) and np.isfinite(dq_d[j])):
            return _PREP_BAD_INPUT
    empty = False
    for j in range(nq):
        c = gain[0, j] * (q_d[j] - q[j]) + gain[1, j] * (dq_d[j] - dq[j])
        vs = c_scale * (dq[j] + 0.5 * T * c)
        vec[0, j] = vs
        vec[3, j] = -vs
        lj, hj = joint_box(q[j], dq[j], lim[0, j], lim[1, j], lim[2, j], lim[3, j], T, brake)
        if lj > hj and lj - hj <= _BOX_TOL * (1.0 + abs(hj)):
            lj = hj = 0.5 * (lj + hj)  # a box collapsed to a point, crossed by round-off
        vec[1, j] = lj
        vec[2, j] = hj
        lu[0, j] = lj
        lu[1, j] = hj
        if lj > hj:
            empty = True
    max_rows = Gs.shape[0]
    k = 0
    for i in range(n_rows):
        nrm2 = 0.0
        for j in range(nq):
            nrm2 += G[i, j] * G[i, j]
        hi_ = h[i]
        if not np.isfinite(nrm2) or math.isnan(hi_) or hi_ == -np.inf:
            return _PREP_BAD_INPUT
        nrm = math.sqrt(nrm2)
        if nrm < 1e-9:
            iinfo[1] += 1  # cannot be influenced by any motion: dropped (and counted)
            continue
        if hi_ >= _INF:
            continue  # relaxed
        inv = 1.0 / nrm
        for j in range(nq):
            gs = G[i, j] * inv
            Gs[k, j] = gs
            Ax2d[j, 1 + k] = gs
        hs[k] = hi_ * inv
        lu[1, nq + k] = hs[k]
        k += 1
    iinfo[0] = k
    for i in range(k, max_rows):
        for j in range(nq):
            Gs[i, j] = 0.0
            Ax2d[j, 1 + i] = 0.0
        hs[i] = _INF
        lu[1, nq + i] = _INF
    if empty:
        return _PREP_BOX_EMPTY
    return _PREP_OK


@numba.njit(cache=True)
def _qr(act, start, nact, Gs, Q, R):  # type: ignore[no-untyped-def]  # pragma: no cover - numba
    """Gram-Schmidt (twice) QR of the active normals N = Q R (Q 6 x nact, R nact x nact).

    Columns before ``start`` are kept (they do not depend on later ones), so adding a
    constraint costs one column and dropping one recomputes from its position.
    Constraint c reads a_c^T v <= b_c: c < 6 upper box (a = e_c), 6 <= c < 12 lower box
    (a = -e_{c-6}), c >= 12 collision row c - 12. Returns the number of leading independent
    columns (== nact when all are independent).
    """
    nq = Q.shape[0]
    for k in range(start, nact):
        c = act[k]
        for j in range(nq):
            Q[j, k] = 0.0
        if c < nq:
            Q[c, k] = 1.0
        elif c < 2 * nq:
            Q[c - nq, k] = -1.0
        else:
            for j in range(nq):
                Q[j, k] = Gs[c - 2 * nq, j]
        for i in range(k):
            R[i, k] = 0.0
        for _ in range(2):
            for i in range(k):
                s = 0.0
                for j in range(nq):
                    s += Q[j, i] * Q[j, k]
                R[i, k] += s
                for j in range(nq):
                    Q[j, k] -= s * Q[j, i]
        nrm = 0.0
        for j in range(nq):
            nrm += Q[j, k] * Q[j, k]
        nrm = math.sqrt(nrm)
        if nrm < 1e-10:
            return k
        R[k, k] = nrm
        for j in range(nq):
            Q[j, k] /= nrm
    return nact


@numba.njit(cache=True)
def _eq_solve(act, nact, vec, Gs, hs, Q, R, lam, x, w):  # type: ignore[no-untyped-def]  # pragma: no cover - numba
    """Optimum on the active set as equalities: N^T N λ = N^T v* - b, x = v* - N λ.

    With N = Q R: R λ = Q^T v* - R^{-T} b =: w, and x = v* - Q w.
    """
    nq = vec.shape[1]
    for i in range(nact):
        c = act[i]
        if c < nq:
            b = vec[2, c]
        elif c < 2 * nq:
            b = -vec[1, c - nq]
        else:
            b = hs[c - 2 * nq]
        s = b
        for m in range(i):
            s -= R[m, i] * lam[m]
        lam[i] = s / R[i, i]  # lam holds R^{-T} b for now
    for i in range(nact):
        s = 0.0
        for j in range(nq):
            s += Q[j, i] * vec[0, j]
        w[i] = s - lam[i]
    for i in range(nact - 1, -1, -1):
        s = w[i]
        for m in range(i + 1, nact):
            s -= R[i, m] * lam[m]
        lam[i] = s / R[i, i]
    for j in range(nq):
        s = vec[0, j]
        for i in range(nact):
            s -= Q[j, i] * w[i]
        x[j] = s


@numba.njit(cache=True)
def _active_set(  # type: ignore[no-untyped-def]
    vec, Gs, hs, n_rows, y, use_y, feas_tol, max_iter, x, Q, R, fw, iw, iinfo
):  # pragma: no cover - numba
    """Goldfarb-Idnani dual active set for min ½‖v - v*‖² s.t. lo <= v <= hi, Gs v <= hs (exact).

    Warm start (use_y): OSQP's duals y (y > 0: upper side active, y < 0: lower side) give the
    initial active set, added by decreasing |y| while independent; negative multipliers are
    dropped until λ >= 0, which makes x optimal for the problem restricted to that set — the
    method's invariant. Then the most violated constraint is added, with dual (partial) steps
    dropping constraints whose multiplier reaches zero, until no constraint is violated by
    more than feas_tol (optimal) or a violated constraint cannot be added (infeasible).

    fw rows: λ, a, z, r, w, candidate |y|; iw rows: active set, candidates.
    Writes iinfo[2] = pivots, iinfo[3] = active collision rows. Returns an _AS_* code.
    """
    nq = vec.shape[1]
    lam = fw[0]
    a = fw[1]
    z = fw[2]
    r = fw[3]
    w = fw[4]
    cand_val = fw[5]
    act = iw[0]
    cand = iw[1]
    n_con = 2 * nq + n_rows
    nact = 0
    iinfo[2] = 0
    iinfo[3] = 0
    if use_y:
        nc = 0
        ymax = 0.0
        for i in range(nq + n_rows):
            if abs(y[i]) > ymax:
                ymax = abs(y[i])
        thr = 1e-6 * (1.0 + ymax)
        for i in range(nq + n_rows):
            yi = y[i]
            if yi > thr:
                cand[nc] = i if i < nq else nq + i  # row i-nq -> constraint 2NQ + i - nq
                cand_val[nc] = yi
                nc += 1
            elif yi < -thr and i < nq:
                cand[nc] = nq + i
                cand_val[nc] = -yi
                nc += 1
        for _ in range(nc):
            if nact == nq:
                break
            best = -1
            bv = 0.0
            for i in range(nc):
                if cand_val[i] > bv:
                    bv = cand_val[i]
                    best = i
            if best < 0:
                break
            cand_val[best] = -1.0
            act[nact] = cand[best]
            if _qr(act, nact, nact + 1, Gs, Q, R) == nact + 1:
                nact += 1
        while True:  # drop negative multipliers until dual feasible
            _eq_solve(act, nact, vec, Gs, hs, Q, R, lam, x, w)
            worst = -1
            wv = 0.0
            for i in range(nact):
                if lam[i] < wv:
                    wv = lam[i]
                    worst = i
            if worst < 0:
                break
            for i in range(worst, nact - 1):
                act[i] = act[i + 1]
            nact -= 1
            _qr(act, worst, nact, Gs, Q, R)
    else:
        for j in range(nq):
            x[j] = vec[0, j]

    it = 0
    while True:
        # the most violated inactive constraint
        p = -1
        sp = feas_tol
        for c in range(n_con):
            isact = False
            for i in range(nact):
                if act[i] == c:
                    isact = True
                    break
            if isact:
                continue
            if c < nq:
                s = x[c] - vec[2, c]
            elif c < 2 * nq:
                s = vec[1, c - nq] - x[c - nq]
            else:
                s = -hs[c - 2 * nq]
                for j in range(nq):
                    s += Gs[c - 2 * nq, j] * x[j]
            if s > sp:
                sp = s
                p = c
        if p < 0:
            cnt = 0
            for i in range(nact):
                if act[i] >= 2 * nq:
                    cnt += 1
            iinfo[2] = it
            iinfo[3] = cnt
            return _AS_OPTIMAL
        for j in range(nq):
            a[j] = 0.0
        if p < nq:
            a[p] = 1.0
            bp = vec[2, p]
        elif p < 2 * nq:
            a[p - nq] = -1.0
            bp = -vec[1, p - nq]
        else:
            for j in range(nq):
                a[j] = Gs[p - 2 * nq, j]
            bp = hs[p - 2 * nq]
        lam_p = 0.0
        while True:
            it += 1
            if it > max_iter:
                iinfo[2] = it
                return _AS_MAX_ITER
            # z = (I - Q Q^T) a (primal direction), r = R^{-1} Q^T a (dual direction)
            for i in range(nact):
                s = 0.0
                for j in range(nq):
                    s += Q[j, i] * a[j]
                w[i] = s
            zz = 0.0
            for j in range(nq):
                s = a[j]
                for i in range(nact):
                    s -= Q[j, i] * w[i]
                z[j] = s
                zz += s * s
            for i in range(nact - 1, -1, -1):
                s = w[i]
                for m in range(i + 1, nact):
                    s -= R[i, m] * r[m]
                r[i] = s / R[i, i]
            t1 = np.inf
            kdrop = -1
            for i in range(nact):
                if r[i] > 1e-14:
                    ratio = lam[i] / r[i]
                    if ratio < t1:
                        t1 = ratio
                        kdrop = i
            s = -bp
            for j in range(nq):
                s += a[j] * x[j]
            t2 = s / zz if zz > 1e-18 else np.inf
            if t1 == np.inf and t2 == np.inf:
                iinfo[2] = it
                return _AS_INFEASIBLE
            if t2 <= t1:  # full step: p becomes active
                for j in range(nq):
                    x[j] -= t2 * z[j]
                for i in range(nact):
                    lam[i] -= t2 * r[i]
                act[nact] = p
                lam[nact] = lam_p + t2
                nact += 1
                _qr(act, nact - 1, nact, Gs, Q, R)
                break
            # partial step: constraint kdrop's multiplier reaches zero and it leaves
            if t2 < np.inf:
                for j in range(nq):
                    x[j] -= t1 * z[j]
            for i in range(nact):
                lam[i] -= t1 * r[i]
            lam_p += t1
            for i in range(kdrop, nact - 1):
                act[i] = act[i + 1]
                lam[i] = lam[i + 1]
            nact -= 1
            _qr(act, kdrop, nact, Gs, Q, R)


@numba.njit(cache=True)
def _finish(x, vec, Gs, hs, n_rows, dq_out):  # type: ignore[no-untyped-def]  # pragma: no cover - numba
    """Clip x into the box, write dq_out; return the max violation of the (unit) rows."""
    nq = vec.shape[1]
    for j in range(nq):
        v = x[j]
        if v < vec[1, j]:
            v = vec[1, j]
        elif v > vec[2, j]:
            v = vec[2, j]
        dq_out[j] = v
    worst = 0.0
    for i in range(n_rows):
        s = -hs[i]
        for j in range(nq):
            s += Gs[i, j] * dq_out[j]
        if s > worst:
            worst = s
    return worst


@numba.njit(cache=True)
def _rows_kernel(  # type: ignore[no-untyped-def]
    normals, J, v_r, dist, m, alpha, d_react, d_eq, G_out, h_out, dist_out, idx_out
):  # pragma: no cover - numba
    nq = G_out.shape[1]
    cap = G_out.shape[0]
    has_idx = idx_out.shape[0] >= cap
    inv_span = 1.0 / (d_react - d_eq)
    n = 0
    for p in range(m):
        d = dist[p]
        if not (d < d_react):  # also drops NaN
            continue
        if n < cap:
            slot = n
            n += 1
        else:
            # full: replace the farthest kept row if this pair is closer
            far = 0
            for i in range(1, cap):
                if dist_out[i] > dist_out[far]:
                    far = i
            if not (d < dist_out[far]):
                continue
            slot = far
        dc = d if d > 0.0 else 0.0
        s = (d_react - dc) * inv_span
        if s < _S_FLOOR:
            s = _S_FLOOR
        nv = 0.0
        for k in range(3):
            nv += normals[p, k] * v_r[p, k]
        h_out[slot] = -nv - alpha * math.log(s)
        for j in range(nq):
            g = 0.0
            for k in range(3):
                g -= normals[p, k] * J[p, k, j]
            G_out[slot, j] = g
        dist_out[slot] = d
        if has_idx:
            idx_out[slot] = p
    return n


_NO_IDX = np.zeros(0, dtype=np.int64)
_HOT_KERNELS = (_prepare, _active_set, _finish, _decelerate)


def collision_rows(
    normals: NDArray[np.float64],
    J: NDArray[np.float64],
    v_r: NDArray[np.float64],
    dist: NDArray[np.float64],
    cfg: LocalQPConfig,
    G_out: NDArray[np.float64],
    h_out: NDArray[np.float64],
    dist_out: NDArray[np.float64],
    idx_out: NDArray[np.int64] | None = None,
    m: int | None = None,
) -> int:
    """Collision rows ``G_out[i] @ q̇[k+1] <= h_out[i]`` for closest point pairs (hot path).

    Row (module docstring): ``g = -nᵀJ``, ``h = -nᵀv_r - α log((d_react - d)/(d_react - d_eq))``,
    i.e. the approach speed ``nᵀ(v_r - J q̇)`` is at most ``-α log s``: unbounded at ``d_react``,
    0 at ``d_eq``, negative (must separate) below. Only pairs with ``dist < d_react`` get a
    row; when more than ``G_out.shape[0]`` qualify, the closest ones are kept (order of the
    rows is then not sorted). ``dist <= 0`` (penetration) is treated as 0.

    Args:
        normals: (m,3) unit normals **from the obstacle to the robot point**
            (``(p_robot - p_obstacle)/‖·‖``, the geometry module's ``(pa - pb)`` direction).
        J: (m,3,6) translational Jacobians of the robot points [m/rad].
        v_r: (m,3) velocities of the obstacle points [m/s] (0 for statics; the other robot's
            point velocity for robot-robot pairs).
        dist: (m,) signed distances [m].
        cfg: supplies alpha, d_react, d_eq.
        G_out: (max_rows,6) output rows (preallocated).
        h_out: (max_rows,) output right-hand sides [rad/s-scaled: m/s].
        dist_out: (max_rows,) distance of each kept row [m].
        idx_out: optional (max_rows,) int64, the pair index of each kept row.
        m: use only the first m pairs (default: all).

    Returns:
        Number of rows written (pass it as ``n_rows`` to :meth:`LocalQP.solve`).

    Raises:
        ValueError: inconsistent shapes (checked here because the kernel does not).
    """
    mm = dist.shape[0] if m is None else m
    cap = G_out.shape[0]
    if (
        mm > dist.shape[0] or mm > normals.shape[0] or mm > J.shape[0] or mm > v_r.shape[0]
        or G_out.shape[1] != J.shape[2] or h_out.shape[0] < cap or dist_out.shape[0] < cap
        or (idx_out is not None and idx_out.shape[0] < cap)
    ):  # fmt: skip
        raise ValueError("collision_rows: inconsistent array shapes")  # the kernel does not check
    return int(
        _rows_kernel(
            normals,
            J,
            v_r,
            dist,
            mm,
            cfg.alpha,
            cfg.d_react,
            cfg.d_eq,
            G_out,
            h_out,
            dist_out,
            _NO_IDX if idx_out is None else idx_out,
        )
    )


def collision_row(
    normal: NDArray[np.float64],
    J: NDArray[np.float64],
    v_r: NDArray[np.float64],
    dist: float,
    cfg: LocalQPConfig,
) -> tuple[NDArray[np.float64], float]:
    """One collision row (convenience, allocates; see :func:`collision_rows` for the hot path).

    Args:
        normal: (3,) unit normal from the obstacle to the robot point (the paper's d̂ = -normal).
        J: (3,6) translational Jacobian of the robot point.
        v_r: (3,) velocity of the obstacle point [m/s].
        dist: distance [m] (must be < d_react for the row to matter; clamped to >= 0).
        cfg: supplies alpha, d_react, d_eq.

    Returns:
        ``(g (nq,), h)`` with ``g @ q̇[k+1] <= h``; ``g = d̂ᵀJ``, ``h = d̂ᵀv_r - α log s``.
    """
    n = np.asarray(normal, dtype=np.float64)
    dc = max(float(dist), 0.0)
    s = max((cfg.d_react - dc) / (cfg.d_react - cfg.d_eq), _S_FLOOR)
    g = -(n @ np.asarray(J, dtype=np.float64))
    h = float(-(n @ np.asarray(v_r, dtype=np.float64)) - cfg.alpha * math.log(s))
    return g, h


# --------------------------------------------------------------------------------------
# the stepper
# --------------------------------------------------------------------------------------


class LocalQP:
    """The one-step QP of one robot: OSQP workspace set up once, updated every period.

    Construction sets up OSQP, allocates every buffer and runs each kernel once (numba
    compiles or loads its cache here, never in :meth:`solve`).

    Args:
        cfg: configuration.
        q_min, q_max: (nq,) joint position limits [rad].
        dq_max: (nq,) joint speed limits [rad/s] (> 0).
        ddq_max: (nq,) joint acceleration limits [rad/s²] (> 0).

    Raises:
        ConfigError: inconsistent limits.
    """

    def __init__(
        self,
        cfg: LocalQPConfig,
        q_min: NDArray[np.float64],
        q_max: NDArray[np.float64],
        dq_max: NDArray[np.float64],
        ddq_max: NDArray[np.float64],
    ) -> None:
        self.cfg = cfg
        nq = int(np.size(q_min))
        if not 1 <= nq <= MAX_NQ:
            raise ConfigError("local_qp", f"q_min must be 1..{MAX_NQ} values, got {q_min!r}")
        self.nq = nq
        self._shape = (nq,)
        self._lim = np.zeros((4, nq))
        for row, (name, arr) in enumerate(
            (("q_min", q_min), ("q_max", q_max), ("dq_max", dq_max), ("ddq_max", ddq_max))
        ):
            a = np.array(arr, dtype=np.float64).reshape(-1)
            if a.shape != (nq,) or not np.all(np.isfinite(a)):
                raise ConfigError("local_qp", f"{name} must be {nq} finite values, got {arr!r}")
            self._lim[row] = a
        self.q_min, self.q_max, self.dq_max, self.ddq_max = (self._lim[i] for i in range(4))
        if np.any(self.q_min >= self.q_max):
            raise ConfigError("local_qp", "q_min must be < q_max for every joint")
        if np.any(self.dq_max <= 0.0) or np.any(self.ddq_max <= 0.0):
            raise ConfigError("local_qp", "dq_max and ddq_max must be > 0")
        self._lim.flags.writeable = False
        T = cfg.period_s
        self._T = T
        self._gain = np.zeros((2, nq))
        for row, name in enumerate(("kp", "kd")):
            g = np.asarray(getattr(cfg, name), dtype=np.float64)
            if g.ndim == 1 and g.shape != (nq,):
                raise ConfigError(
                    "local_planner", f"{name} must be a scalar or {nq} values, got {g.shape}"
                )
            self._gain[row] = np.broadcast_to(g, (nq,))
        self._c_scale = 1.0 / (1.0 + cfg.eps * T * T)
        mr = cfg.max_rows
        self.max_rows = mr
        m = nq + mr
        self._feas_tol = float(cfg.feas_tol)
        self._max_as_iter = int(cfg.max_active_set_iter)

        # problem buffers: vec rows v*, lo, hi, -v*; lu rows OSQP l, u
        self._vec = np.zeros((4, nq))
        self._Gs = np.zeros((mr, nq))
        self._hs = np.full(mr, _INF)
        self._lu = np.empty((2, m))
        self._lu[0] = -_INF
        self._lu[1] = _INF
        self._lu[0, :nq] = -1.0
        self._lu[1, :nq] = 1.0
        self._l = self._lu[0]
        self._u = self._lu[1]
        self._qv = self._vec[3]
        self._iinfo = np.zeros(4, dtype=np.int64)
        # A = [I6; G_max] in CSC: column j holds row j (the 1) then rows 6..6+mr-1 (dense)
        indptr = np.arange(0, nq * (1 + mr) + 1, 1 + mr, dtype=np.int64)
        indices = np.empty((nq, 1 + mr), dtype=np.int64)
        indices[:, 0] = np.arange(nq)
        indices[:, 1:] = nq + np.arange(mr)
        self._Ax = np.zeros(nq * (1 + mr))
        self._Ax2d = self._Ax.reshape(nq, 1 + mr)
        self._Ax2d[:, 0] = 1.0
        A = sp.csc_matrix((self._Ax.copy(), indices.reshape(-1), indptr), shape=(m, nq))
        P = sp.csc_matrix(sp.identity(nq, format="csc"))
        self._prob = osqp.OSQP()
        self._prob.setup(
            P, self._qv.copy(), A, self._l.copy(), self._u.copy(),
            verbose=False, warm_starting=True, polishing=False, scaling=0,
            eps_abs=cfg.osqp_eps_abs, eps_rel=cfg.osqp_eps_rel, max_iter=cfg.osqp_max_iter,
            rho=cfg.osqp_rho, alpha=cfg.osqp_alpha, adaptive_rho=bool(cfg.osqp_adaptive_rho),
            adaptive_rho_interval=25, check_termination=cfg.osqp_check_termination,
        )  # fmt: skip
        # The wrapper's update()/solve() clip, build dicts and a SimpleNamespace per call;
        # its extension object is the same solver without that (osqp 1.x).
        self._solver = self._prob._solver

        # exact-finish work buffers
        self._x = np.zeros(nq)
        self._Q = np.zeros((nq, nq + 1))
        self._R = np.zeros((nq + 1, nq + 1))
        width = 2 * nq + mr
        self._fw = np.zeros((6, width))
        self._iw = np.zeros((2, width), dtype=np.int64)
        self._y0 = np.zeros(m)

        self.stats = LocalQPStats()
        self._counts = np.zeros(_N_STATUS, dtype=np.int64)
        self._warm_up()

    # ---------------------------------------------------------------- public

    @property
    def failures(self) -> dict[QPStatus, int]:
        """Lifetime count per fault status (the negative :class:`QPStatus` values)."""
        return {s: int(self._counts[s - _STATUS_MIN]) for s in QPStatus if s < 0}

    @property
    def failure_count(self) -> int:
        """Lifetime number of fallbacks (all fault statuses)."""
        return int(self._counts[:-_STATUS_MIN].sum())

    def count(self, status: QPStatus) -> int:
        """Lifetime count of one status."""
        return int(self._counts[int(status) - _STATUS_MIN])

    def reset_counts(self) -> None:
        """Zero the status counters."""
        self._counts[:] = 0
        self.stats.refine_disagreed = 0

    def box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(lo, hi): the box on q̇[k+1] of the last solve [rad/s] (views; do not modify)."""
        return self._vec[1], self._vec[2]

    def desired_velocity(self) -> NDArray[np.float64]:
        """v* of the last solve: the unconstrained optimum [rad/s] (view; do not modify)."""
        v: NDArray[np.float64] = self._vec[0]
        return v

    def solve(
        self,
        q: NDArray[np.float64],
        dq: NDArray[np.float64],
        q_d: NDArray[np.float64],
        dq_d: NDArray[np.float64],
        G: NDArray[np.float64],
        h: NDArray[np.float64],
        n_rows: int,
        dq_out: NDArray[np.float64],
    ) -> QPStatus:
        """Solve one period's QP; write q̇[k+1] into ``dq_out``. Never raises (hot path).

        The command is ``q[k+1] = q[k] + dq_out * T``; q̈[k+1] = (dq_out - dq) / T.

        Args:
            q, dq: (nq,) current joint position [rad] and velocity [rad/s]. All arrays:
                float64, C-contiguous (anything else is refused as FALLBACK_FAULT: the
                kernels are compiled at construction and never in the loop).
            q_d, dq_d: (nq,) desired position and velocity from the trajectory generator.
            G: (>= n_rows, nq) collision rows, ``G[i] @ q̇[k+1] <= h[i]`` (see
                :func:`collision_rows`); rows from ``n_rows`` on are ignored.
            h: (>= n_rows,) right-hand sides [m/s]; ``+inf`` relaxes a row.
            n_rows: rows in use (clamped to max_rows). Pass 0 during NRM and NMA: collision
                rows off, joint position/velocity/acceleration bounds stay on.
            dq_out: (nq,) output q̇[k+1] [rad/s].

        Returns:
            The status; negative: the deceleration fallback was commanded and counted.
        """
        shp = self._shape
        try:
            if (
                q.shape != shp or dq.shape != shp or q_d.shape != shp
                or dq_d.shape != shp or dq_out.shape != shp or G.ndim != 2
                or G.shape[1] != self.nq or G.shape[0] < n_rows or h.shape[0] < n_rows
            ):  # fmt: skip
                raise ValueError("local QP input of the wrong shape")  # kernels do not check
            status = self._solve(q, dq, q_d, dq_d, G, h, n_rows, dq_out)
        except Exception:  # the one boundary: a fault is a status, never an exception
            status = QPStatus.FALLBACK_FAULT
            try:
                if q.shape == shp and dq.shape == shp and dq_out.shape == shp:
                    _decelerate(q, dq, self._T, self._lim, dq_out)
                else:
                    dq_out[:] = 0.0
            except Exception:
                try:
                    dq_out[:] = 0.0
                except Exception:
                    pass
        self._counts[status - _STATUS_MIN] += 1
        return status

    # ---------------------------------------------------------------- internals

    def _solve(
        self,
        q: NDArray[np.float64],
        dq: NDArray[np.float64],
        q_d: NDArray[np.float64],
        dq_d: NDArray[np.float64],
        G: NDArray[np.float64],
        h: NDArray[np.float64],
        n_rows: int,
        dq_out: NDArray[np.float64],
    ) -> QPStatus:
        st = self.stats
        n_rows = int(n_rows)
        st.n_rows = n_rows
        st.n_rows_over_capacity = 0
        if n_rows > self.max_rows:  # collision_rows() never does this: it keeps the closest
            st.n_rows_over_capacity = n_rows - self.max_rows
            n_rows = self.max_rows
        elif n_rows < 0:
            n_rows = 0
        st.osqp_status = 0
        st.osqp_iterations = 0
        st.refine_iterations = 0
        st.active_rows = 0
        iinfo = self._iinfo
        vec = self._vec
        code = _prepare(
            q, dq, q_d, dq_d, G, h, n_rows, self._T, self._c_scale, self._lim, self._gain,
            vec, self._Gs, self._hs, self._lu, self._Ax2d, iinfo, self.cfg.braking_bound,
        )  # fmt: skip
        k = int(iinfo[0])
        st.n_rows_used = k
        st.n_rows_ignored = int(iinfo[1])
        if code != _PREP_OK:
            if code == _PREP_BAD_STATE:
                dq_out[:] = 0.0  # no usable state to decelerate from: hold
                return QPStatus.FALLBACK_INVALID_INPUT
            _decelerate(q, dq, self._T, self._lim, dq_out)
            if code == _PREP_BAD_INPUT:
                return QPStatus.FALLBACK_INVALID_INPUT
            return QPStatus.FALLBACK_INFEASIBLE
        if k == 0:
            _finish(vec[0], vec, self._Gs, self._hs, 0, dq_out)
            return QPStatus.NO_ROWS

        s = self._solver
        s.update_data_vec(self._qv, self._l, self._u)
        s.update_data_mat(None, None, self._Ax, None)
        s.solve()
        inf = s.info
        ost = inf.status_val
        st.osqp_status = ost
        st.osqp_iterations = inf.iter
        converged = (
            ost == _OSQP_SOLVED or ost == _OSQP_SOLVED_INACCURATE or ost == _OSQP_MAX_ITER_REACHED
        )
        infeasible = ost == _OSQP_PRIMAL_INFEASIBLE or ost == _OSQP_PRIMAL_INFEASIBLE_INACCURATE
        if not self.cfg.refine:
            if ost == _OSQP_SOLVED:
                viol = _finish(s.solution.x, vec, self._Gs, self._hs, k, dq_out)
                if viol <= 10.0 * (self.cfg.osqp_eps_abs + self.cfg.osqp_eps_rel):
                    return QPStatus.OK
            _decelerate(q, dq, self._T, self._lim, dq_out)
            return QPStatus.FALLBACK_INFEASIBLE if infeasible else QPStatus.FALLBACK_SOLVER

        # exact finish, warm-started from OSQP's duals (cold when OSQP did not converge)
        y = s.solution.y if converged else self._y0
        code = _active_set(
            vec, self._Gs, self._hs, k, y, converged, self._feas_tol, self._max_as_iter,
            self._x, self._Q, self._R, self._fw, self._iw, iinfo,
        )  # fmt: skip
        st.refine_iterations = int(iinfo[2])
        if code == _AS_OPTIMAL:
            if not converged:
                st.refine_disagreed += 1
            st.active_rows = int(iinfo[3])
            _finish(self._x, vec, self._Gs, self._hs, k, dq_out)
            return QPStatus.OK
        _decelerate(q, dq, self._T, self._lim, dq_out)
        if code == _AS_INFEASIBLE:
            if converged:
                st.refine_disagreed += 1
            return QPStatus.FALLBACK_INFEASIBLE
        return QPStatus.FALLBACK_SOLVER

    def _warm_up(self) -> None:
        """Run every kernel and OSQP once (numba compiles/loads here, not in the hot path)."""
        q = 0.5 * (self.q_min + self.q_max)
        nq = self.nq
        dq = np.zeros(nq)
        out = np.zeros(nq)
        G = np.zeros((2, nq))
        G[0, 0] = 1.0
        G[1, 0] = -1.0
        h = np.array([-1.0, -1.0])
        self._solve(q, dq, q, dq, G, h, 2, out)  # contradictory rows: infeasible
        self._solve(q, dq, q, dq, G, h, 0, out)  # closed form
        h[:] = 0.0
        self._solve(q, dq, q + 0.01, dq, G, h, 1, out)  # one active row
        self._solve(q, np.full(nq, np.nan), q, dq, G, h, 1, out)  # bad state
        self._solve(q, dq, np.full(nq, np.nan), dq, G, h, 1, out)  # bad input: decelerate
        nrm = np.zeros((1, 3))
        nrm[0, 0] = 1.0
        collision_rows(
            nrm, np.zeros((1, 3, nq)), np.zeros((1, 3)), np.array([0.05]), self.cfg,
            np.zeros((self.max_rows, nq)), np.zeros(self.max_rows), np.zeros(self.max_rows),
        )  # fmt: skip
        self._counts[:] = 0
        self.stats = LocalQPStats()
        # every signature the hot path uses now exists: refuse to JIT-compile in the loop
        # (other dtypes / non-contiguous arrays become a FALLBACK_FAULT, not a stall)
        for kernel in _HOT_KERNELS:
            kernel.disable_compile()
