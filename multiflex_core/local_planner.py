"""The Local Planner: per period, per robot — trajectory sample → collision rows → one-step QP.

This is the real-time stepper shared by the lockstep simulation (:mod:`multiflex_core.sim`)
and the RT local-planner process (``services/local_planner``). Its shape follows
CONVENTIONS.md: a configured object with reusable input/output buffers,
``update(inp, out) -> StepStatus``; everything it touches is allocated at construction.

Per period k and robot i (period T):

1. Trajectory generation (:mod:`multiflex_core.trajectory`): the active plan's LSPB
   trajectory is sampled at its own time τ to give the desired ``q_d``, ``q̇_d``. τ
   advances by ``s·T`` with a lag factor ``s ∈ [0, 1]`` that falls to 0 when the robot
   lags the reference by more than ``lag_stop_rad`` (it was held back by a collision
   constraint): the reference waits for the robot instead of running away from it. In a
   reactive motion ``s`` is also capped by speed and separation: when a robot–robot pair
   closes faster than it could stop before d_eq at ``brake_decel_mps2``, the reference
   slows by that ratio, so the reference slows down before the collision rows have to
   brake (smoother; safety does not rest on it — the braking barrier of step 2 holds the
   clearance with this slow-down off, see the safety tests).
2. Collision rows, when the sub-task is reactive (Idle, RM, park): for every closest
   point pair between robot i's capsules and (a) every other robot's capsules (v_r = that
   robot's point velocity J_j(p)·q̇_j), (b) the static objects (v_r = 0) that is within its
   *activation distance* (below), one row

       d̂ᵀ J(q) q̇[k+1] ≤ d̂ᵀ v_r + A,
       A = min( max(−α·log((d_react − ‖d‖)/(d_react − d_eq)), c_k − a·T)   [‖d‖ < d_react],
                B(‖d‖ − d_eq) ),
       B(e) = a·(−τ + sqrt(τ² + 2e/a)),  τ = T/2 + T_lat,

   with d̂ the unit vector from the robot's point to the object's point and d̂ᵀv_r taken
   as min(d̂ᵀv_r, 0): another robot's approach is answered, its retreat is not used as
   credit (both robots react; credit for a retreat that stops would leave the pair
   closing faster than it can brake). The first term is the paper's log barrier (robot–
   robot pairs use ``d_react``, static pairs the shorter ``d_react_static``), limited so
   that it never asks for more than ``a·T`` less closing speed than the current one,
   ``c_k = d̂ᵀ(J q̇[k] − v_r)``; the second is the *braking barrier*: B(e) is the largest
   closing speed from which the pair still stops before d_eq when it keeps that speed for
   τ (half a period of discrete stepping plus ``barrier_latency_periods`` of latency) and
   then decelerates at ``a`` along d̂. The deceleration a row relies on is what the QP's
   box can give along d̂, with a margin: ``a = min(a_max, β·Σ_j |d̂ᵀJ_j|·q̈_max,j)`` for
   this robot (``a_max = barrier_decel_mps2``, ``β = barrier_brake_fraction``), plus the
   same for the other robot when its rows are on (it brakes as well). The ``max_rows``
   most urgent pairs (smallest time to d_eq at their closing speed) are kept.

   *Activation.* A pair gets a row when ‖d‖ < d_act = max(d_react_x, d_eq + c·τ +
   c²/(2·a_max)), with c the pair's closing speed measured as the distance rate over the
   last period plus what it can gain until the next command acts (1.5 periods at the
   bound Σ_j lever_j·q̈_max,j on any point's acceleration, for both robots; the speed
   bound Σ_j lever_j·|q̇_j| when there is no previous distance). Beyond d_react, a pair whose
   closing speed cannot exceed B next period even at full joint acceleration cannot bind
   and is dropped before the QP, so free motion keeps the closed-form (``NO_ROWS``) QP.

   *Static rows: the joint-line stop barrier.* A robot–static pair uses, instead of B,
   the stop the robot can always make: every joint braked in proportion along the
   straight joint-space line of its next velocity q̇' (``q̇(t) = q̇'(1 − t/t_s)``, inside
   the box whatever the rows say), which takes ``t_s ≤ t_stop = max_j |q̇_j|/q̈_max,j + T``
   and covers ``q̇'·S``, ``S = τ + T·stop_extra_periods + t_stop/2``. To second order the
   distance at the end of that stop is ``d − S·g·q̇' − ½·S²·δ``, with ``δ = d̂ᵀJ̇q̇`` the
   drift acceleration of the robot's witness point (how the joint line curves towards the
   object; :meth:`~multiflex_core.robot.RobotModel.point_drift_accelerations`), so the
   row allows ``g·q̇' ≤ (d − d_eq − ½·S²·max(δ, 0))/S``. All static rows share the one
   manoeuvre, so the proportional stop satisfies all of them at once; the per-row braking
   directions B assumes can conflict when two capsules close on a fixture together (no box
   gives both), and a line at 4–5 rad/s curves by ~|q̇|²·L, more than ``a``. The static
   pairs' activation distance is that stop's, ``d_eq + c·S + ½·δ̂·S²`` (δ̂ from the last two
   distance rates). The relaxation (``_relax_rows``) brakes in proportion, not joint-wise,
   when that violates the static rows less.

   *Clearance guarantee* (``deploy/safety.md``). Assumptions: (A1) the controller executes
   the command stream within the model's joint velocity and acceleration limits, with at
   most one period of latency (the lockstep plant is dead-beat: the measured position of
   period k+1 is the command of period k); (A2) the capsules enclose the robot and the
   part it holds, and static objects are modelled as capsules, spheres or boxes enclosing
   the fixture; (A3) robot–robot: both robots run with collision rows on (a non-reactive
   motion of the other robot is protected by its Motion Coordinator reservation, not by
   these rows), and a robot counts on the other's braking only for the share of the
   closing speed the other contributes; (A4) the joints are not at a position or
   braking-distance limit in the direction that would slow the pair (the box then gives
   less than a), and at most ``max_rows`` pairs are urgent at once. Under these, a robot
   that starts with every distance ≥ d_eq at rest stays on or below its braking curves:
   for a static pair the proportional stop of the current velocity stays available and
   keeps the row's stop distance, period after period (it shortens by exactly what the
   robot moved, up to the linearisation the extra period covers); for a robot pair each
   period needs at most a·T less closing speed, which the box gives along d̂. A row that
   falls above its curve anyway is relaxed to ask for ``a_max/β`` of deceleration, more
   than the curve needs, so it gets back under it. The distance to every object therefore
   stays ≥ d_eq − μ, with μ covering the second-order remainder of one period; the
   adversarial tests (``tests/core/test_local_planner_safety.py``) check it at 1, 4 and
   16 ms, with the QP feasible throughout (``_relax_rows`` keeps it feasible by
   construction), and the randomized campaign (``multiflex bench safety``, 2,000
   reference episodes with timing faults on three cells) finds no violation.

   *Oscillation* (``counters()["oscillations"]``): a reactive motion whose distance to
   its goal (∞-norm) rises by more than ``oscillation_rad`` above its last local minimum
   is pushed back; ``oscillation_pushbacks`` push-backs within ``oscillation_window_s``
   without progress (the distance shrinking by ``progress_rad`` below its last progress
   mark) is an oscillation episode, and each of its push-backs is counted. The output's
   ``rows_active`` (a collision row binds the command) and ``no_progress_s`` (time since
   the last progress) are the per-robot standoff signal for the planning side.
3. Trajectory optimization (:mod:`multiflex_core.local_qp`): the one-step QP gives
   q̇[k+1]; the command is ``q[k+1] = q[k] + q̇[k+1]·T``.

The stepper integrates its own commanded state (q[k], q̇[k]) — the controller receives
exactly what the QP planned, so velocity and acceleration limits hold for the setpoint
stream — and re-synchronizes from the measured state when asked (start, restart, fault).

Never raises: an unexpected exception in a robot's step is caught at one boundary,
that robot's command decelerates within its acceleration limits, the fault is counted.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import NDArray

from .local_qp import LocalQP, LocalQPConfig, QPStatus, joint_box
from .trajectory import Trajectory, plan_lspb

if TYPE_CHECKING:  # pragma: no cover
    from .clock import Clock
    from .geometry import StaticObstacles
    from .robot import RobotModel

STAGE_NAMES = ("kin_dist", "traj", "qp")
"""Stages timed by :class:`LocalPlanner` when it is given a clock (``stage_s`` order):
kinematics + distances + collision rows, trajectory sample + reference scaling, QP."""

__all__ = [
    "STAGE_NAMES",
    "ActivePlan",
    "LocalPlanner",
    "LocalPlannerConfig",
    "LocalPlannerInput",
    "LocalPlannerOutput",
    "RobotPhase",
    "StepStatus",
]


class StepStatus(enum.IntEnum):
    """Outcome of one period (negative values are faults)."""

    OK = 0
    QP_FALLBACK = 1  # at least one robot's QP failed and decelerated instead
    FAULT = -1  # an unexpected exception was caught; affected robots decelerate


class RobotPhase(enum.IntEnum):
    """What a robot's local planner is doing."""

    HOLD = 0  # no plan: hold the commanded pose (reactive)
    MOVING = 1
    DONE = 2  # plan finished; holding its end (reactive if the plan was)
    FAULT = -1


@dataclass(frozen=True, slots=True)
class LocalPlannerConfig:
    """Local-planner settings (documented defaults; the cell's ``[local_planner]`` overrides).

    Attributes:
        period_s: period T [s].
        kp, kd: PD gains of the QP objective [1/s²], [1/s].
        eps: ε of H = diag(ε·1, 1).
        alpha: collision-constraint gain α [m/s].
        d_react: distance below which a pair gets a row [m].
        d_eq: equilibrium distance [m].
        mu: clearance tolerance μ (violation below d_eq − μ) [m].
        max_rows: collision rows per robot per period.
        goal_tol_rad: the end of a motion is reached within this [rad] (∞-norm) ...
        settle_dq: ... and with joint speeds below this [rad/s].
        lag_start_rad, lag_stop_rad: reference time scaling (see module docstring).
        lag_start_near_rad, lag_stop_near_rad: the same while another robot is within
            d_react: the reference waits early instead of letting the PD push into the
            collision barrier.
        traj_speed_scale, traj_accel_scale: the reference trajectory is planned within
            these fractions of the velocity / acceleration limits, so the QP keeps some
            authority to correct tracking lag (a reference at the limits cannot be caught up).
        d_react_static: d_react for pairs with static objects [m] (they do not move, so a
            short barrier suffices; a long one would crawl into every fixture).
        brake_decel_mps2: speed and separation: when a robot–robot pair closes faster than
            it could stop before d_eq at this deceleration, the reference of a reactive
            motion is slowed by the ratio (an arm at full speed cannot brake inside d_react).
            0 disables it.
        slow_min_scale: the slowest reference scale it applies.
        oscillation_rad: a reactive motion whose distance to its goal (∞-norm) grows by more
            than this above its last local minimum is *pushed back* once [rad].
        oscillation_pushbacks, oscillation_window_s: ``oscillation_pushbacks`` push-backs
            within ``oscillation_window_s`` without progress (see ``progress_rad``) make an
            oscillation episode; every push-back of the episode is counted in
            ``counters()["oscillations"]`` (advancing and retreating without reaching the
            goal, the paper's failure mode of pure reactive planning). A single push-back
            (ordinary interaction: one robot yields to another once) is not counted.
        progress_rad: the distance to the goal (∞-norm) must shrink by this below its last
            progress mark to count as progress [rad]; progress resets the push-back count
            and the per-robot ``no_progress_s`` output.
        barrier_decel_mps2: the braking barrier's Cartesian deceleration per robot along d̂
            [m/s²] (upper bound; see "Clearance guarantee"). A row's own part is
            ``min(barrier_decel_mps2, barrier_brake_fraction·Σ_j |d̂ᵀJ_j|·q̈_max,j)``.
        barrier_brake_fraction: β, the fraction of the acceleration-limited deceleration
            along d̂ the barrier relies on (the rest covers the change of J and d̂ while
            braking, and joints whose box is cut by position or velocity limits).
        barrier_latency_periods: periods of latency the braking barrier allows for (the
            other robot's velocity is one period old when the first robot is stepped).
        stop_extra_periods: periods the static rows' joint-line stop adds to its horizon for
            what a second-order expansion along the line misses (the row is linearised at
            q[k] with the drift of q̇[k]; the command acts from q[k+1] at q̇[k+1], and a
            wrist turning at 4–5 rad/s moves the witness points on the fingers). The
            campaign set it: at 16 ms, 0 leaves 2 of 2,000 reference episodes inside
            d_eq − μ, 1 leaves one (−12.6 mm, a wrist at 5 rad/s), 2 none.
        escape_decel_mps2: a collision row that joint-wise full braking cannot satisfy (the
            robot comes in too fast, or it is inside d_eq) is relaxed to ask for this much
            deceleration / acceleration away along the row per period, within what the joint
            limits give (``_relax_rows``) [m/s²]. Before, such a row only asked for joint-wise
            braking: a robot at rest inside d_eq never retreated.
        follow_tol_rad: following-error guard. The stepper plans on its own commanded state;
            when the measured joints are farther than this (∞-norm, plus half a period of
            motion) from every one of its last ``follow_history`` commands — the robot fell
            behind its setpoints after a stalled stream, a lagging servo, a controller that
            held — the reference stops and the command brakes within the limits until the
            robot has caught up, so the robot is never far from the state the collision rows
            were computed for. 0 disables it [rad].
        follow_history: commands kept for that comparison (the measured state is that many
            periods old at most).
    """

    period_s: float = 0.004
    kp: float = 1250.0
    kd: float = 100.0
    eps: float = 1e-4
    alpha: float = 0.45
    d_react: float = 0.30
    d_eq: float = 0.04
    mu: float = 0.005
    max_rows: int = 24
    goal_tol_rad: float = 2e-3
    settle_dq: float = 0.05
    lag_start_rad: float = 0.08
    lag_stop_rad: float = 0.30
    lag_start_near_rad: float = 0.03
    lag_stop_near_rad: float = 0.15
    traj_speed_scale: float = 0.95
    traj_accel_scale: float = 0.85
    d_react_static: float = 0.10
    brake_decel_mps2: float = 3.0
    slow_min_scale: float = 0.2
    oscillation_rad: float = 0.05
    escape_decel_mps2: float = 3.0
    barrier_decel_mps2: float = 3.0
    barrier_brake_fraction: float = 0.5
    barrier_latency_periods: float = 1.0
    stop_extra_periods: float = 2.0
    oscillation_pushbacks: int = 2
    oscillation_window_s: float = 10.0
    progress_rad: float = 0.01
    follow_tol_rad: float = 0.05
    follow_history: int = 3

    @classmethod
    def from_mapping(cls, m: dict[str, object] | None) -> LocalPlannerConfig:
        """Build from a cell's ``[local_planner]`` table (``period_ms`` accepted)."""
        kw: dict[str, object] = {}
        names = set(cls.__dataclass_fields__)
        for k, v in (m or {}).items():
            if k == "period_ms":
                kw["period_s"] = float(v) / 1000.0  # type: ignore[arg-type]
            elif k in names:
                kw[k] = v
        return cls(**kw)  # type: ignore[arg-type]

    def qp_config(self) -> LocalQPConfig:
        return LocalQPConfig(
            period_s=self.period_s,
            kp=self.kp,
            kd=self.kd,
            eps=self.eps,
            alpha=self.alpha,
            d_react=self.d_react,
            d_eq=self.d_eq,
            max_rows=self.max_rows,
            braking_bound=True,
        )

    @property
    def escape_decel(self) -> float:
        """Deceleration a relaxed row asks for along d̂ [m/s²]: never below the braking
        barrier's ``barrier_decel_mps2 / barrier_brake_fraction`` — a robot pushed above its
        braking curve (by the change of J and d̂ along the motion, which the one-step rows
        do not see) gets back under it."""
        beta = self.barrier_brake_fraction if self.barrier_brake_fraction > 0.0 else 1.0
        return max(self.escape_decel_mps2, self.barrier_decel_mps2 / beta)


@dataclass(slots=True)
class ActivePlan:
    """A plan being executed by one robot (built outside the hot path by ``set_plan``)."""

    seq: int
    trajectory: Trajectory
    q_end: NDArray[np.float64]
    reactive: bool
    duration_s: float  # Idle / NMA duration; NRM dwell
    hold_only: bool  # a Wait hold: never reports done


@dataclass(slots=True)
class LocalPlannerInput:
    """Per-period input (reused). ``q``/``dq``: measured state (R, nq_max), used on resync.

    Row ``i`` holds robot ``i``'s joints in its first ``nq_i`` columns (the rest is unused
    padding when the cell mixes arms of different joint counts).
    """

    t: float
    q: NDArray[np.float64]
    dq: NDArray[np.float64]

    @classmethod
    def zeros(cls, n_robots: int, nq_max: int = 6) -> LocalPlannerInput:
        """Zeroed input; ``nq_max``: :attr:`LocalPlanner.nq_max` (6 for six-axis cells)."""
        return cls(0.0, np.zeros((n_robots, nq_max)), np.zeros((n_robots, nq_max)))


@dataclass(slots=True)
class LocalPlannerOutput:
    """Per-period output (reused).

    Attributes:
        q_cmd, dq_cmd: commanded state (R, nq_max); robot i in its first nq_i columns.
        qp_status: per robot :class:`QPStatus` value.
        phase: per robot :class:`RobotPhase` value.
        done_seq: per robot, the seq of a plan that finished this period (0: none).
        progress: per robot, fraction of the active plan's reference time.
        min_distance: per robot, smallest distance to anything seen this period [m].
        n_rows: per robot, collision rows used.
        rows_active: per robot, 1 when a collision row binds the command this period (the
            robot is held back or pushed by a collision constraint), else 0.
        no_progress_s: per robot, time since a reactive motion last made progress towards
            its goal (``progress_rad``) [s]; 0 when not in a reactive motion. With
            ``rows_active`` this is the standoff signal for the planning side.
    """

    q_cmd: NDArray[np.float64]
    dq_cmd: NDArray[np.float64]
    qp_status: NDArray[np.int64]
    phase: NDArray[np.int64]
    done_seq: NDArray[np.int64]
    progress: NDArray[np.float64]
    min_distance: NDArray[np.float64]
    n_rows: NDArray[np.int64]
    rows_active: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    no_progress_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def zeros(cls, n_robots: int, nq_max: int = 6) -> LocalPlannerOutput:
        """Zeroed output; ``nq_max``: :attr:`LocalPlanner.nq_max` (6 for six-axis cells)."""
        return cls(
            np.zeros((n_robots, nq_max)),
            np.zeros((n_robots, nq_max)),
            np.zeros(n_robots, dtype=np.int64),
            np.zeros(n_robots, dtype=np.int64),
            np.zeros(n_robots, dtype=np.int64),
            np.zeros(n_robots),
            np.full(n_robots, np.inf),
            np.zeros(n_robots, dtype=np.int64),
            np.zeros(n_robots, dtype=np.int64),
            np.zeros(n_robots),
        )


@numba.njit(cache=True)
def _collect_pairs(
    D: NDArray[np.float64],
    PA: NDArray[np.float64],
    PB: NDArray[np.float64],
    NN: NDArray[np.float64],
    active_a: NDArray[np.bool_],
    active_b: NDArray[np.bool_],
    d_react: float,
    src: int,
    buf_d: NDArray[np.float64],
    buf_pa: NDArray[np.float64],
    buf_pb: NDArray[np.float64],
    buf_n: NDArray[np.float64],
    buf_dr: NDArray[np.float64],
    buf_cap: NDArray[np.int64],
    buf_ocap: NDArray[np.int64],
    buf_src: NDArray[np.int64],
    n: int,
) -> tuple[int, float]:
    """Append pairs with distance < d_react into the buffers, keeping the closest ones.

    Returns the new count and the smallest distance of all (active) pairs.
    """
    cap = buf_d.shape[0]
    dmin = np.inf
    na, nb = D.shape
    for a in range(na):
        if not active_a[a]:
            continue
        for b in range(nb):
            if not active_b[b]:
                continue
            d = D[a, b]
            if d < dmin:
                dmin = d
            if d >= d_react:
                continue
            if n < cap:
                k = n
                n += 1
            else:  # replace the kept pair nearest to its own d_react if this one is deeper
                k = 0
                for j in range(1, cap):
                    if buf_d[j] - buf_dr[j] > buf_d[k] - buf_dr[k]:
                        k = j
                if buf_d[k] - buf_dr[k] <= d - d_react:
                    continue
            buf_d[k] = d
            for c in range(3):
                buf_pa[k, c] = PA[a, b, c]
                buf_pb[k, c] = PB[a, b, c]
                buf_n[k, c] = NN[a, b, c]
            buf_cap[k] = a
            buf_ocap[k] = b
            buf_src[k] = src
            buf_dr[k] = d_react
    return n, dmin


@numba.njit(cache=True)
def _stop_time(dq: NDArray[np.float64], ddq_max: NDArray[np.float64]) -> float:
    """Time [s] to stop every joint in proportion at the acceleration limits:
    ``max_j |q̇_j| / q̈_max,j``."""
    t = 0.0
    for j in range(dq.shape[0]):
        tj = abs(dq[j]) / ddq_max[j]
        if tj > t:
            t = tj
    return t


@numba.njit(cache=True)
def _relax_rows(
    n: int,
    src: NDArray[np.int64],
    G: NDArray[np.float64],
    h: NDArray[np.float64],
    q: NDArray[np.float64],
    dq: NDArray[np.float64],
    q_min: NDArray[np.float64],
    q_max: NDArray[np.float64],
    dq_max: NDArray[np.float64],
    ddq_max: NDArray[np.float64],
    T: float,
    margin: float,
    a_esc: float,
    work: NDArray[np.float64],
) -> int:
    """Keep the QP feasible with the most separation one period can give.

    The QP's box on q̇[k+1] (position, velocity and acceleration limits and the
    braking-distance bound, as :func:`multiflex_core.local_qp._prepare` builds it) is
    rebuilt here. A row is *violated* when joint-wise full braking ``x_b`` (``q̇ −
    clip(q̇, ±q̈_max T)``, in the box) does not satisfy it: the robot comes in faster than
    it can stop, another robot pushes in, or the pair is inside d_eq and the robot is
    slow. Lowering such a row to ``G_k·x_b`` (what this did before) asks only for
    joint-wise braking — a robot at rest inside d_eq was never asked to retreat, and a
    robot whose joints brake against each other along d̂ was hardly slowed down at all.

    Instead the violated rows' escape direction ``c = Σ_k viol_k·G_k/‖G_k‖`` gives the
    box corner ``x_e`` that separates fastest along ``c`` (every joint with ``c_j ≠ 0``
    at its bound); the relaxation point is ``x_r = x_b + λ(x_e − x_b)`` with the largest
    ``λ ∈ [0, 1]`` that keeps every row ``x_b`` satisfies satisfied. A violated row is
    lowered to ``max(G_k·x_r, min(G_k·x_b, G_k·q̇ − a_esc·T)) + margin``: it asks for
    ``a_esc`` of deceleration (or acceleration away) along d̂ per period — the same
    response at any period T — never for less than joint-wise braking and never for
    more than ``x_r`` gives. ``x_r`` satisfies every row at once and lies in the box, so
    the QP is always feasible. Rows that ``x_b`` satisfies are unchanged; with
    ``λ = 0`` this is the old braking relaxation. ``work``: (5, nq) scratch (no
    allocation). Returns the number of rows relaxed.

    ``x_b`` is joint-wise full braking or, when it violates the rows less, the
    proportional stop ``q̇·(1 − T/t_s)`` (``t_s = max_j |q̇_j|/q̈_max,j``) the static rows'
    joint-line stop barrier is built on, when that violates the static rows (``src < 0``)
    less and the robot–robot rows no more (``work`` row 4).
    """
    nj = dq.shape[0]
    xb = work[0]
    xr = work[1]
    lo = work[2]
    hi = work[3]
    xp = work[4]
    t_s = _stop_time(dq, ddq_max)  # proportional stop: every joint braked in proportion
    keep = 1.0 - T / t_s if t_s > T else 0.0
    for j in range(nj):
        a = ddq_max[j] * T
        v = dq[j]
        # the QP's box, with its braking-distance bound (the one definition: local_qp)
        lj, hj = joint_box(q[j], v, q_min[j], q_max[j], dq_max[j], ddq_max[j], T, True)
        if lj > hj:
            lj = hj
        lo[j] = lj
        hi[j] = hj
        x = v - (a if v > a else (-a if v < -a else v))
        xb[j] = lj if x < lj else (hj if x > hj else x)
        x = v * keep
        xp[j] = lj if x < lj else (hj if x > hj else x)
        xr[j] = 0.0  # escape direction c
    # brake along the joint line (the static rows' stop) when it violates the static rows
    # less and the robot-robot rows no more
    vb = 0.0
    vp = 0.0
    vb_rr = 0.0
    vp_rr = 0.0
    for k in range(n):
        gb = 0.0
        gp = 0.0
        for j in range(nj):
            gb += G[k, j] * xb[j]
            gp += G[k, j] * xp[j]
        eb = gb + margin - h[k]
        ep = gp + margin - h[k]
        if src[k] < 0:
            if eb > 0.0:
                vb += eb
            if ep > 0.0:
                vp += ep
        else:
            if eb > 0.0:
                vb_rr += eb
            if ep > 0.0:
                vp_rr += ep
    if vp < vb and vp_rr <= vb_rr:
        for j in range(nj):
            xb[j] = xp[j]
    n_viol = 0
    for k in range(n):
        g = 0.0
        nrm2 = 0.0
        for j in range(nj):
            g += G[k, j] * xb[j]
            nrm2 += G[k, j] * G[k, j]
        viol = g + margin - h[k]
        if viol > 0.0 and nrm2 > 1e-18:
            n_viol += 1
            w = viol / math.sqrt(nrm2)
            for j in range(nj):
                xr[j] += w * G[k, j]
    if n_viol == 0:
        return 0
    # x_e - x_b into xr (the direction of the relaxation point from x_b)
    for j in range(nj):
        c = xr[j]
        if c > 0.0:
            xr[j] = lo[j] - xb[j]
        elif c < 0.0:
            xr[j] = hi[j] - xb[j]
        else:
            xr[j] = 0.0
    lam = 1.0
    for k in range(n):
        g = 0.0
        gd = 0.0
        for j in range(nj):
            g += G[k, j] * xb[j]
            gd += G[k, j] * xr[j]
        room = h[k] - g
        if room >= margin and gd > 0.0:  # a row x_b satisfies: keep it satisfied
            lk = 0.999 * (room - 0.5 * margin) / gd
            if lk < lam:
                lam = lk
    if lam < 0.0:
        lam = 0.0
    for j in range(nj):
        x = xb[j] + lam * xr[j]
        xr[j] = lo[j] if x < lo[j] else (hi[j] if x > hi[j] else x)
    relaxed = 0
    for k in range(n):
        g = 0.0
        gb = 0.0
        gv = 0.0
        for j in range(nj):
            g += G[k, j] * xr[j]
            gb += G[k, j] * xb[j]
            gv += G[k, j] * dq[j]
        if h[k] < gb + margin:  # violated at x_b
            # demand at most a_esc of deceleration along the row (never less than braking,
            # never more than x_r can give)
            hn = gv - a_esc * T
            if hn > gb + margin:
                hn = gb + margin
            if hn < g + margin:
                hn = g + margin
            if h[k] < hn:
                if h[k] < hn - 1e-4:
                    relaxed += 1
                h[k] = hn
        elif h[k] < g + margin:
            h[k] = g + margin  # round-off only: λ keeps x_r inside the rows x_b satisfies
    return relaxed


@numba.njit(cache=True)
def _closing_speed(
    n: int,
    buf_src: NDArray[np.int64],
    buf_d: NDArray[np.float64],
    G: NDArray[np.float64],
    dq: NDArray[np.float64],
    buf_n: NDArray[np.float64],
    v_r: NDArray[np.float64],
    d_eq: float,
    a_brake: float,
) -> float:
    """Reference scale from robot–robot closing speeds (speed and separation monitoring).

    For every robot–robot row, the closing speed ``c = d̂ᵀ(J q̇ − v_r)`` is compared with
    the speed from which the pair can still stop before d_eq at ``a_brake``,
    ``v_b = sqrt(2·a_brake·(d − d_eq))``; the result is ``min(1, v_b / c)`` over closing
    pairs (1 when nothing closes in too fast).
    """
    nj = dq.shape[0]
    s = 1.0
    for k in range(n):
        if buf_src[k] < 0:
            continue
        c = 0.0
        for j in range(nj):
            c += G[k, j] * dq[j]
        c += buf_n[k, 0] * v_r[k, 0] + buf_n[k, 1] * v_r[k, 1] + buf_n[k, 2] * v_r[k, 2]
        if c <= 1e-6:
            continue
        gap = buf_d[k] - d_eq
        vb = math.sqrt(2.0 * a_brake * gap) if gap > 0.0 else 0.0
        if vb < c:
            r = vb / c
            if r < s:
                s = r
    return s


@numba.njit(cache=True)
def _collect_pairs_barrier(
    D: NDArray[np.float64],
    D_prev: NDArray[np.float64],
    prev_ok: bool,
    D_prev2: NDArray[np.float64],
    prev2_ok: bool,
    stop_s: float,
    PA: NDArray[np.float64],
    PB: NDArray[np.float64],
    NN: NDArray[np.float64],
    active_a: NDArray[np.bool_],
    active_b: NDArray[np.bool_],
    d_react: float,
    d_eq: float,
    c_slack: float,
    c_unknown: float,
    c_min: float,
    a_act: float,
    tau: float,
    T: float,
    src: int,
    buf_d: NDArray[np.float64],
    buf_pa: NDArray[np.float64],
    buf_pb: NDArray[np.float64],
    buf_n: NDArray[np.float64],
    buf_dr: NDArray[np.float64],
    buf_act: NDArray[np.float64],
    buf_cap: NDArray[np.int64],
    buf_ocap: NDArray[np.int64],
    buf_src: NDArray[np.int64],
    n: int,
) -> tuple[int, float]:
    """Collect the pairs within their speed-dependent activation distance.

    Per pair, the closing speed is estimated from the distance rate over the last period,
    ``c = (D_prev − D)/T`` (``c_unknown`` when there is no previous distance), plus
    ``c_slack`` (how much it can grow until the next command takes effect); the pair is
    collected when ``D < d_act = max(d_react, d_eq + c·τ + c²/(2·a_act))`` — the braking
    distance at ``a_act`` plus τ of latency. With a stop horizon ``stop_s = S > 0`` (the
    static pairs' joint-line stop barrier, :func:`_assemble_barrier_rows`) the braking
    distance is the stop's instead, ``c·S + ½·δ·S²``, with δ ≥ 0 the closing acceleration
    from the last two distance rates (``D_prev2``, when ``prev2_ok``; it includes the drift
    of a curving path). When more pairs qualify than the buffer holds,
    it keeps the most urgent ones: the smallest time to d_eq, ``(D − d_eq)/(c + c_min)``
    (``buf_act``); ``buf_dr`` is the log barrier's d_react. Copies
    ``D`` into ``D_prev`` (and, with a stop horizon, ``D_prev`` into ``D_prev2``; every
    entry) for the next period. Returns the new count and the smallest distance of all
    (active) pairs.
    """
    cap = buf_d.shape[0]
    dmin = np.inf
    na, nb = D.shape
    inv_T = 1.0 / T
    for a in range(na):
        for b in range(nb):
            d = D[a, b]
            dp = D_prev[a, b]
            D_prev[a, b] = d
            dp2 = np.inf
            if stop_s > 0.0:
                dp2 = D_prev2[a, b]
                D_prev2[a, b] = dp
            if not (active_a[a] and active_b[b]):
                continue
            if d < dmin:
                dmin = d
            if not np.isfinite(d):
                continue
            acc = 0.0
            if prev_ok and np.isfinite(dp):
                c = (dp - d) * inv_T
                if prev2_ok and np.isfinite(dp2):
                    acc = (c - (dp2 - dp) * inv_T) * inv_T
                    if acc < 0.0:
                        acc = 0.0
                if c < 0.0:
                    c = 0.0
            else:
                c = c_unknown
            c += c_slack
            if stop_s > 0.0:
                d_act = d_eq + c * stop_s + 0.5 * acc * stop_s * stop_s
            else:
                d_act = d_eq + c * tau + 0.5 * c * c / a_act
            if d_act < d_react:
                d_act = d_react
            if d >= d_act:
                continue
            key = (d - d_eq) / (c + c_min)  # time to d_eq at the closing speed (urgency)
            if n < cap:
                k = n
                n += 1
            else:  # replace the least urgent kept pair if this one is more urgent
                k = 0
                for j in range(1, cap):
                    if buf_act[j] > buf_act[k]:
                        k = j
                if buf_act[k] <= key:
                    continue
            buf_d[k] = d
            for cc in range(3):
                buf_pa[k, cc] = PA[a, b, cc]
                buf_pb[k, cc] = PB[a, b, cc]
                buf_n[k, cc] = NN[a, b, cc]
            buf_cap[k] = a
            buf_ocap[k] = b
            buf_src[k] = src
            buf_dr[k] = d_react
            buf_act[k] = key
    return n, dmin


@numba.njit(cache=True)
def _braking_speed(e: float, a: float, tau: float) -> float:
    """Largest closing speed c [m/s] with ``c·τ + c²/(2a) ≤ e`` (0 for e ≤ 0)."""
    if e <= 0.0:
        return 0.0
    if a <= 1e-9:
        return e / tau
    return a * (-tau + math.sqrt(tau * tau + 2.0 * e / a))


@numba.njit(cache=True)
def _assemble_barrier_rows(
    n: int,
    buf_d: NDArray[np.float64],
    buf_n: NDArray[np.float64],
    buf_dr: NDArray[np.float64],
    buf_src: NDArray[np.int64],
    J: NDArray[np.float64],
    v_r: NDArray[np.float64],
    a_other: NDArray[np.float64],
    dq: NDArray[np.float64],
    ddq_max: NDArray[np.float64],
    alpha: float,
    d_eq: float,
    a_fix: float,
    beta: float,
    tau: float,
    T: float,
    drift: NDArray[np.float64],
    stop_s: float,
    t_stop: float,
    G: NDArray[np.float64],
    h: NDArray[np.float64],
) -> int:
    """Rows ``G q̇ ≤ h`` for the collected pairs: the paper's log barrier and a braking barrier.

    Per pair, with d̂ = −n, g = d̂ᵀJ, closing speed ``c = g·q̇[k+1] − d̂ᵀv_r`` (d̂ᵀv_r
    clipped to ≤ 0: no credit for the other robot's retreat), the allowed closing speed is

        A = min(max(−α·log((d_react − d)/(d_react − d_eq)), c_k − a·T)  [only for d < d_react],
                B(d − d_eq)),   B(e) = a(−τ + sqrt(τ² + 2e/a))

    with ``c_k = g·q̇[k] − d̂ᵀv_r`` the current closing speed: the log barrier may ask for at
    most ``a·T`` of deceleration per period (the paper's barrier alone asks for more than
    the joints can give when a pair enters d_react fast).

    B is the largest speed from which the pair still stops before d_eq when it closes at
    that speed for τ (half a period of discrete stepping plus the latency) and then
    decelerates at ``a`` along d̂. ``a = min(a_fix, β·Σ_j|g_j|·q̈_max,j)`` (this robot),
    plus the other robot's own part ``a_other[k]`` (0 for a static object or a robot whose
    rows are off) in proportion to its share of the closing speed, ``c_j/(c_i + c_j)``
    (its braking removes only the closing speed it contributes; stopping both robots takes
    ``c_i²/2a_i + c_j²/2a_j``, which this bounds): never more than the QP box can give along d̂, so once on the braking
    curve the row stays reachable from one period to the next (each period asks for at
    most ``a·T`` less closing speed). Pairs beyond d_react whose closing speed cannot
    exceed B next period even at full joint acceleration (``g·q̇ + Σ|g_j| q̈_max,j T``)
    cannot bind: they are dropped. Rows are compacted in place (``buf_d``, ``buf_n``,
    ``buf_src``, ``v_r`` follow); returns the number of rows.

    Static pairs (``buf_src < 0``) use the *joint-line stop barrier* instead of B: the
    robot must be able to stop along the straight joint-space line of its next velocity,
    braking every joint in proportion (``q̇(t) = q̇'(1 − t/t_s)``, which the box always
    allows; ``t_s ≤ t_stop`` = this period's ``max_j |q̇_j|/q̈_max,j`` + T), and end that
    stop outside d_eq. The stop covers ``q̇'·S`` in joint space (``S = stop_s = τ +
    t_stop/2``), and the distance along it is, to second order,
    ``d − S·g·q̇' − ½·S²·δ`` with ``δ = d̂ᵀJ̇q̇`` the drift acceleration of the robot's
    point (``drift[k]``, at this period's q̇: how the joint line curves towards the
    object). So ``B_s = (d − d_eq − ½·S²·max(δ, 0)) / S``. All static rows share one
    braking manoeuvre, so the proportional stop satisfies them all at once (a per-row
    braking direction, as B assumes, can ask for joint accelerations no box gives when
    two capsules close on a fixture together); the log barrier's reach is that stop's,
    ``c_k·(1 − T/t_stop)``.
    """
    nj = dq.shape[0]
    max_log = 3.0  # bounds the demanded separation speed when deep inside d_eq
    m = 0
    for k in range(n):
        dx = -buf_n[k, 0]
        dy = -buf_n[k, 1]
        dz = -buf_n[k, 2]
        gq = 0.0
        ga = 0.0
        for j in range(nj):
            g = dx * J[k, 0, j] + dy * J[k, 1, j] + dz * J[k, 2, j]
            G[m, j] = g
            gq += g * dq[j]
            ga += abs(g) * ddq_max[j]
        vr = dx * v_r[k, 0] + dy * v_r[k, 1] + dz * v_r[k, 2]
        if vr > 0.0:
            vr = 0.0
        a = beta * ga
        if a > a_fix:
            a = a_fix
        # the other robot's braking helps only with the closing speed it contributes: a
        # robot standing still (or retreating) gives no braking credit
        ci = gq if gq > 0.0 else 0.0
        cj = -vr
        if cj > 0.0:
            a += a_other[k] * cj / (ci + cj)
        d = buf_d[k]
        static = buf_src[k] < 0
        if static:
            e = d - d_eq
            if e <= 0.0:
                allowed = 0.0
            else:
                dd = dx * drift[k, 0] + dy * drift[k, 1] + dz * drift[k, 2]
                if dd < 0.0:
                    dd = 0.0
                allowed = (e - 0.5 * stop_s * stop_s * dd) / stop_s
        else:
            allowed = _braking_speed(d - d_eq, a, tau)
        if d < buf_dr[k]:
            ratio = (buf_dr[k] - d) / (buf_dr[k] - d_eq)
            lg = math.log(ratio)
            if lg > max_log:
                lg = max_log
            lb = -alpha * lg
            # the log barrier never asks for more than a·T less closing speed per period
            # (reachable); the braking curve B stays the upper bound
            if static:
                reach = gq - (gq * T / t_stop if gq > 0.0 else 0.0)
            else:
                reach = gq - vr - a * T
            if lb < reach:
                lb = reach
            if lb < allowed:
                allowed = lb
        elif gq + ga * T - vr <= allowed:
            continue  # beyond d_react and cannot close faster than B next period
        h[m] = vr + allowed
        if m != k:
            buf_d[m] = d
            buf_src[m] = buf_src[k]
            for c in range(3):
                buf_n[m, c] = buf_n[k, c]
                v_r[m, c] = v_r[k, c]
        m += 1
    return m


@numba.njit(cache=True)
def _scatter_vr_a(
    n: int,
    buf_src: NDArray[np.int64],
    j: int,
    Jo: NDArray[np.float64],
    dq_j: NDArray[np.float64],
    ddq_max_j: NDArray[np.float64],
    buf_n: NDArray[np.float64],
    a_scale: float,
    a_fix: float,
    v_r: NDArray[np.float64],
    a_other: NDArray[np.float64],
) -> None:
    """v_r[k] = J_j(p_k)·q̇_j for the rows whose object is robot ``j`` (in gather order), and
    the other robot's own braking deceleration along d̂:
    ``a_other[k] = min(a_fix, a_scale·Σ_i |n_kᵀ J_j(p_k)_i|·q̈_max,i)`` (a_scale = β when
    robot j reacts, 0 when its rows are off)."""
    nj = dq_j.shape[0]  # robot j's joints (Jo may be wider)
    m = 0
    for k in range(n):
        if buf_src[k] == j:
            for c in range(3):
                acc = 0.0
                for i in range(nj):
                    acc += Jo[m, c, i] * dq_j[i]
                v_r[k, c] = acc
            ga = 0.0
            for i in range(nj):
                g = (
                    buf_n[k, 0] * Jo[m, 0, i]
                    + buf_n[k, 1] * Jo[m, 1, i]
                    + buf_n[k, 2] * Jo[m, 2, i]
                )
                ga += abs(g) * ddq_max_j[i]
            a = a_scale * ga
            a_other[k] = a_fix if a > a_fix else a
            m += 1


@numba.njit(cache=True)
def _speed_bounds(
    lever: NDArray[np.float64], dq: NDArray[np.float64], ddq_max: NDArray[np.float64]
) -> tuple[float, float]:
    """(Σ_j lever_j·|q̇_j|, Σ_j lever_j·q̈_max,j): bounds on any capsule point's speed
    [m/s] and on its acceleration from the joint accelerations [m/s²]."""
    v = 0.0
    a = 0.0
    for j in range(lever.shape[0]):
        v += lever[j] * abs(dq[j])
        a += lever[j] * ddq_max[j]
    return v, a


@numba.njit(cache=True)
def _rows_binding(
    n: int, G: NDArray[np.float64], h: NDArray[np.float64], v: NDArray[np.float64]
) -> int:
    """1 when some row ``G_k v ≤ h_k`` is active (within 1e-6 m/s) at the command, else 0."""
    nj = v.shape[0]
    for k in range(n):
        g = 0.0
        for j in range(nj):
            g += G[k, j] * v[j]
        if g >= h[k] - 1e-6:
            return 1
    return 0


@numba.njit(cache=True)
def _gather_src(
    n: int,
    buf_src: NDArray[np.int64],
    j: int,
    buf_ocap: NDArray[np.int64],
    buf_pb: NDArray[np.float64],
    out_idx: NDArray[np.int64],
    out_pts: NDArray[np.float64],
) -> int:
    """Collect the rows whose object is robot ``j`` (its capsule index and point)."""
    m = 0
    for k in range(n):
        if buf_src[k] == j:
            out_idx[m] = buf_ocap[k]
            for c in range(3):
                out_pts[m, c] = buf_pb[k, c]
            m += 1
    return m


@dataclass(slots=True)
class _RobotBuffers:
    qp: LocalQP
    G: NDArray[np.float64]
    h: NDArray[np.float64]
    buf_d: NDArray[np.float64]
    buf_pa: NDArray[np.float64]
    buf_pb: NDArray[np.float64]
    buf_n: NDArray[np.float64]
    buf_dr: NDArray[np.float64]
    buf_cap: NDArray[np.int64]
    buf_ocap: NDArray[np.int64]
    buf_src: NDArray[np.int64]
    J: NDArray[np.float64]
    Jo: NDArray[np.float64]
    v_r: NDArray[np.float64]
    q_d: NDArray[np.float64]
    dq_d: NDArray[np.float64]
    dq_next: NDArray[np.float64]
    D_static: NDArray[np.float64]
    PA_static: NDArray[np.float64]
    PB_static: NDArray[np.float64]
    N_static: NDArray[np.float64]
    active_moving: NDArray[np.bool_]
    buf_act: NDArray[np.float64]  # per collected pair: its activation distance [m]
    a_other: NDArray[np.float64]  # per row: the other robot's braking deceleration along d̂
    D_static_prev: NDArray[np.float64]  # last period's static distances (closing speed)
    D_static_prev2: NDArray[np.float64]  # the period before's (closing acceleration)
    drift: NDArray[np.float64]  # per row: the robot point's drift acceleration J̇q̇ [m/s²]
    prev_ok_static: bool = False  # D_static_prev holds last period's distances
    prev2_ok_static: bool = False  # D_static_prev2 holds the distances of the period before
    prev_ok_rr: bool = False  # the robot-robot D_prev buffers hold last period's distances
    tau: float = 0.0
    d_robot: float = np.inf  # distance to the nearest other robot, last period [m]
    closing: float = 1.0  # reference scale from closing speed vs braking distance, last period
    plan: ActivePlan | None = None
    phase: int = int(RobotPhase.HOLD)
    t_done: float = -1.0
    faults: int = 0
    fallbacks: int = 0
    best_err: float = np.inf  # local minimum of the distance to the plan's end [rad]
    peak_err: float = np.inf  # local maximum after a push-back (retreating while finite)
    mark_err: float = np.inf  # progress mark: the distance to the goal at the last progress
    t_progress: float = -1.0  # time of the last progress (-1: set at the next period)
    pushbacks: int = 0  # push-backs since the last progress (within the window)
    t_push: float = 0.0  # time of the first push-back of the current episode
    oscillations: int = 0
    slow_lag: int = 0  # periods the reference waited for a lagging robot
    slow_closing: int = 0  # periods the reference was slowed by speed and separation
    extra: dict[str, float] = field(default_factory=dict)
    # _relax_rows scratch (allocated once, with the buffers)
    relax_work: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))


class LocalPlanner:
    """The per-period stepper for every robot of a cell.

    Args:
        robots: the robot models (their ``update``/``capsules_cached``/``point_jacobians``
            are used; each model is owned by this planner while it runs).
        statics: the cell's static objects.
        config: settings.
        clock: when given, each :meth:`update` times its stages with ``clock.now()`` into
            :attr:`stage_s` (seconds, summed over the robots, :data:`STAGE_NAMES` order);
            None (the simulation): no timing.
    """

    def __init__(
        self,
        robots: list[RobotModel],
        statics: StaticObstacles,
        config: LocalPlannerConfig | None = None,
        clock: Clock | None = None,
    ) -> None:
        from .geometry import all_pairs_capsule_capsule_kernel, all_pairs_capsule_static_kernel

        self.cfg = cfg = config or LocalPlannerConfig()
        self.robots = robots
        self.names = tuple(r.name for r in robots)
        self.statics = statics
        # the raw numba kernels (shapes are fixed here at construction, so the checked
        # wrappers' per-call validation is not needed in the loop)
        self._pair_cc = all_pairs_capsule_capsule_kernel
        self._pair_cs = all_pairs_capsule_static_kernel
        st = statics
        self._st_arrays = (
            np.ascontiguousarray(st.capsule_a), np.ascontiguousarray(st.capsule_b),
            np.ascontiguousarray(st.capsule_r), np.ascontiguousarray(st.box_center),
            np.ascontiguousarray(st.box_rot), np.ascontiguousarray(st.box_half),
        )  # fmt: skip
        self.n = len(robots)
        self.T = cfg.period_s
        self.nq = tuple(int(r.nq) for r in robots)
        """Joints of each robot."""
        self.nq_max = max(self.nq, default=0)
        """Width of the (R, nq_max) arrays (inputs, outputs, history)."""
        # commanded state q[k], (R, nq_max): robot i in its first nq_i columns (the rest is
        # padding, kept at 0, when the cell mixes joint counts); _qv[i] / _dqv[i] are robot
        # i's (nq_i,) views, which the per-robot code uses
        self.q = np.zeros((self.n, self.nq_max))
        self.dq = np.zeros((self.n, self.nq_max))
        self._qv = [self.q[i, : self.nq[i]] for i in range(self.n)]
        self._dqv = [self.dq[i, : self.nq[i]] for i in range(self.n)]
        n_static = int(statics.capsule_r.shape[0] + statics.box_half.shape[0])
        self._n_static = n_static
        self._static_active = np.ones(max(n_static, 1), dtype=bool)
        cap = cfg.max_rows
        self._buf: list[_RobotBuffers] = []
        for r in robots:
            nc = r.n_capsules
            nq = int(r.nq)
            self._buf.append(
                _RobotBuffers(
                    qp=LocalQP(cfg.qp_config(), r.q_min, r.q_max, r.dq_max, r.ddq_max),
                    G=np.zeros((cap, nq)),
                    h=np.zeros(cap),
                    buf_d=np.zeros(cap),
                    buf_pa=np.zeros((cap, 3)),
                    buf_pb=np.zeros((cap, 3)),
                    buf_n=np.zeros((cap, 3)),
                    buf_dr=np.zeros(cap),
                    buf_cap=np.zeros(cap, dtype=np.int64),
                    buf_ocap=np.zeros(cap, dtype=np.int64),
                    buf_src=np.zeros(cap, dtype=np.int64),
                    J=np.zeros((cap, 3, nq)),
                    Jo=np.zeros((cap, 3, nq)),
                    v_r=np.zeros((cap, 3)),
                    q_d=np.zeros(nq),
                    dq_d=np.zeros(nq),
                    dq_next=np.zeros(nq),
                    D_static=np.zeros((nc, max(n_static, 1))),
                    PA_static=np.zeros((nc, max(n_static, 1), 3)),
                    PB_static=np.zeros((nc, max(n_static, 1), 3)),
                    N_static=np.zeros((nc, max(n_static, 1), 3)),
                    active_moving=np.zeros(nc, dtype=bool),
                    buf_act=np.zeros(cap),
                    a_other=np.zeros(cap),
                    D_static_prev=np.full((nc, max(n_static, 1)), np.inf),
                    D_static_prev2=np.full((nc, max(n_static, 1)), np.inf),
                    drift=np.zeros((cap, 3)),
                    relax_work=np.zeros((5, nq)),
                )
            )
        # robot-robot pair buffers, one per ordered pair (i, j), i != j
        self._rr: dict[tuple[int, int], tuple[NDArray[np.float64], ...]] = {}
        for i, ri in enumerate(robots):
            for j, rj in enumerate(robots):
                if i != j:
                    self._rr[(i, j)] = (
                        np.zeros((ri.n_capsules, rj.n_capsules)),
                        np.zeros((ri.n_capsules, rj.n_capsules, 3)),
                        np.zeros((ri.n_capsules, rj.n_capsules, 3)),
                        np.zeros((ri.n_capsules, rj.n_capsules, 3)),
                    )
        self._rr_prev = {k: np.full(v[0].shape, np.inf) for k, v in self._rr.items()}
        self._lever = [np.ascontiguousarray(r.max_point_speed_bound(), dtype=float) for r in robots]
        self._pair_list = [(i, j) for i in range(self.n) for j in range(self.n) if i != j]
        self._caps = [np.zeros((r.n_capsules, 2, 3)) for r in robots]
        self._g_idx = np.zeros(cap, dtype=np.int64)
        self._g_pts = np.zeros((cap, 3))
        self._g_J = np.zeros((cap, 3, self.nq_max))  # any other robot's point Jacobians
        from .monitor import structural_static_pairs

        rng = np.random.default_rng(0)
        self._structural = [
            structural_static_pairs(r, statics, cfg.d_react, rng)
            if n_static
            else np.zeros((r.n_capsules, 1), bool)
            for r in robots
        ]
        self.faults = 0
        self.cycles = 0
        self.relaxed_rows = 0
        self.synced = np.zeros(self.n, dtype=bool)
        # following-error guard: the last commands, and the measured state's distance to them
        hist = max(1, int(cfg.follow_history))
        self._cmd_hist = np.zeros((self.n, hist, self.nq_max))
        self._hist_k = 0
        self._dev_work = np.zeros((self.n, hist, self.nq_max))
        self._dev_max = np.zeros((self.n, hist))
        self.follow_dev = np.zeros(self.n)
        """Per robot, the measured state's distance to its nearest recent command [rad]."""
        self.follow_holds = np.zeros(self.n, dtype=np.int64)
        self._now = clock.now if clock is not None else None
        self.timed = clock is not None
        self.stage_s = np.zeros(len(STAGE_NAMES))
        """Stage times of the last :meth:`update` [s] (only with a clock)."""

    # ------------------------------------------------------------------ non-RT entry points
    def index(self, robot: str) -> int:
        return self.names.index(robot)

    def resync(self, i: int, q: NDArray[np.float64], dq: NDArray[np.float64] | None = None) -> None:
        """Take robot i's commanded state from a measurement (start / restart / after fault).

        The velocity is clipped to the robot's limits; the active plan is dropped (hold).
        """
        r = self.robots[i]
        nq = self.nq[i]
        self._qv[i][:] = np.asarray(q)[:nq]  # (a row of an (R, nq_max) input is fine)
        self._dqv[i][:] = 0.0 if dq is None else np.clip(np.asarray(dq)[:nq], -r.dq_max, r.dq_max)
        b = self._buf[i]
        b.plan = None
        b.phase = int(RobotPhase.HOLD)
        b.prev_ok_static = False
        b.prev2_ok_static = False
        b.prev_ok_rr = False
        self._cmd_hist[i] = self.q[i]
        self.synced[i] = True

    def set_plan(
        self,
        i: int,
        seq: int,
        path: NDArray[np.float64],
        *,
        reactive: bool,
        speed_scale: float = 1.0,
        duration_s: float = 0.0,
        hold_only: bool = False,
    ) -> None:
        """Start executing a plan on robot i (replaces the active one, from the current state).

        The trajectory starts at the robot's current commanded configuration and velocity
        (the path's first waypoint is replaced by it), so a replan mid-motion is continuous.
        This allocates (it builds the trajectory): call it when a plan arrives, not every period.
        """
        r = self.robots[i]
        path = np.asarray(path, dtype=float)
        if path.ndim == 1:
            path = path.reshape(1, -1)
        if path.ndim != 2 or path.shape[1] != self.nq[i] or path.shape[0] < 1:
            raise ValueError(
                f"robot {self.names[i]!r} has {self.nq[i]} joints; a path of shape "
                f"{path.shape} is not (m, {self.nq[i]})"
            )
        wps = np.vstack([self._qv[i][None, :], path[1:] if path.shape[0] > 1 else path])
        cfg = self.cfg
        dq_lim = r.dq_max * cfg.traj_speed_scale
        traj = plan_lspb(
            wps, dq_lim, r.ddq_max * cfg.traj_accel_scale,
            dq0=np.clip(self._dqv[i], -dq_lim, dq_lim), speed_scale=speed_scale,
        )  # fmt: skip
        b = self._buf[i]
        b.plan = ActivePlan(
            seq=int(seq),
            trajectory=traj,
            q_end=wps[-1].copy(),
            reactive=bool(reactive),
            duration_s=float(duration_s),
            hold_only=bool(hold_only),
        )
        b.tau = 0.0
        b.t_done = -1.0
        b.best_err = np.inf
        b.peak_err = np.inf
        b.mark_err = np.inf
        b.t_progress = -1.0
        b.pushbacks = 0
        b.phase = int(RobotPhase.MOVING)

    def set_holding(self, i: int, holding: bool) -> None:
        """The robot grasped (True) or released (False) a part: its capsules change."""
        self.robots[i].set_holding(holding)

    def active_seq(self, i: int) -> int:
        p = self._buf[i].plan
        return p.seq if p is not None else 0

    def counters(self) -> dict[str, int]:
        return {
            "cycles": self.cycles,
            "faults": self.faults,
            "qp_fallbacks": sum(b.fallbacks for b in self._buf),
            "relaxed_rows": self.relaxed_rows,
            "oscillations": sum(b.oscillations for b in self._buf),
            "slowed_lag_periods": sum(b.slow_lag for b in self._buf),
            "slowed_closing_periods": sum(b.slow_closing for b in self._buf),
            "qp_failures": sum(int(sum(b.qp.failures.values())) for b in self._buf),
            "follow_hold_periods": int(self.follow_holds.sum()),
        }

    # ------------------------------------------------------------------ hot path
    def update(self, inp: LocalPlannerInput, out: LocalPlannerOutput) -> StepStatus:
        """One period for every robot. Never raises."""
        status = StepStatus.OK
        self.cycles += 1
        now = self._now
        try:
            if now is not None:
                self.stage_s.fill(0.0)
                t0 = now()
            for i, r in enumerate(self.robots):
                if not self.synced[i]:
                    self.resync(i, inp.q[i], inp.dq[i])
                r.update(self._qv[i])
                self._caps[i][:] = r.capsules_cached()
            # following error: measured joints vs the nearest of the last commands (no allocation)
            np.subtract(self._cmd_hist, inp.q[:, None, :], out=self._dev_work)  # padding: 0 - 0
            np.abs(self._dev_work, out=self._dev_work)
            np.max(self._dev_work, axis=2, out=self._dev_max)
            np.min(self._dev_max, axis=1, out=self.follow_dev)
            if now is not None:
                self.stage_s[0] += now() - t0
            for i in range(self.n):
                st = self._step_robot(i, inp.t, out)
                if st < 0:
                    status = StepStatus.FAULT
                elif st > 0 and status == StepStatus.OK:
                    status = StepStatus.QP_FALLBACK
            k = self._hist_k = (self._hist_k + 1) % self._cmd_hist.shape[1]
            self._cmd_hist[:, k, :] = self.q
        except Exception:  # the one boundary: decelerate everything
            self.faults += 1
            status = StepStatus.FAULT
            for i in range(self.n):
                self._decelerate(i, out)
        return status

    def _decelerate(self, i: int, out: LocalPlannerOutput) -> None:
        r = self.robots[i]
        step = r.ddq_max * self.T
        dq_next = self._dqv[i] - np.clip(self._dqv[i], -step, step)
        self._qv[i][:] += dq_next * self.T
        np.clip(self._qv[i], r.q_min, r.q_max, out=self._qv[i])
        self._dqv[i][:] = dq_next
        out.q_cmd[i] = self.q[i]
        out.dq_cmd[i] = self.dq[i]
        out.phase[i] = int(RobotPhase.FAULT)
        out.qp_status[i] = int(QPStatus.FALLBACK_SOLVER)
        out.done_seq[i] = 0

    def _step_robot(self, i: int, t: float, out: LocalPlannerOutput) -> int:
        cfg = self.cfg
        b = self._buf[i]
        q = self._qv[i]
        dq = self._dqv[i]
        out.done_seq[i] = 0
        plan = b.plan
        now = self._now
        if now is not None:
            t0 = now()

        # 1. reference
        if plan is None:
            b.q_d[:] = q
            b.dq_d[:] = 0.0
            reactive = True
            out.progress[i] = 0.0
        else:
            plan.trajectory.sample(b.tau, b.q_d, b.dq_d)
            err = float(np.max(np.abs(b.q_d - q)))
            if b.d_robot < cfg.d_react:  # another robot is near: wait early, do not push
                l0, l1 = cfg.lag_start_near_rad, cfg.lag_stop_near_rad
            else:
                l0, l1 = cfg.lag_start_rad, cfg.lag_stop_rad
            if err <= l0:
                s = 1.0
            elif err >= l1:
                s = 0.0
            else:
                s = (l1 - err) / (l1 - l0)
            if s < 1.0:
                b.slow_lag += 1
            if plan.reactive and cfg.brake_decel_mps2 > 0.0 and b.closing < 1.0:
                sp = cfg.slow_min_scale if b.closing < cfg.slow_min_scale else b.closing
                if sp < s:
                    s = sp
                b.slow_closing += 1
            dev = self.follow_dev[i]
            tol = cfg.follow_tol_rad
            # (the cheap test first: the speed term allocates, and is only needed past tol)
            if tol > 0.0 and dev > tol and dev > tol + 0.5 * self.T * float(np.max(np.abs(dq))):
                # the robot fell behind its commands: hold the reference, brake the command
                s = 0.0
                b.q_d[:] = q
                b.dq_d[:] = 0.0
                self.follow_holds[i] += 1
            if s < 1.0:
                b.dq_d *= s
            b.tau += s * self.T
            reactive = plan.reactive
            dur = plan.trajectory.duration
            out.progress[i] = 1.0 if dur <= 0.0 else min(1.0, b.tau / dur)

        if now is not None:
            t1 = now()
            self.stage_s[1] += t1 - t0
        # 2. collision rows
        n_rows = 0
        dmin = np.inf
        if reactive:
            n_rows, dmin = self._rows(i)
        else:
            dmin = self._min_distance_only(i)
        out.min_distance[i] = dmin
        out.n_rows[i] = n_rows
        if now is not None:
            t2 = now()
            self.stage_s[0] += t2 - t1

        # 3. QP
        st = b.qp.solve(q, dq, b.q_d, b.dq_d, b.G, b.h, n_rows, b.dq_next)
        if now is not None:
            self.stage_s[2] += now() - t2
        ret = 0
        if st < 0:
            b.fallbacks += 1
            ret = 1
        out.qp_status[i] = int(st)
        out.rows_active[i] = _rows_binding(n_rows, b.G, b.h, b.dq_next) if n_rows else 0
        q += b.dq_next * self.T
        dq[:] = b.dq_next
        out.q_cmd[i] = self.q[i]
        out.dq_cmd[i] = self.dq[i]

        # 4. completion
        out.no_progress_s[i] = 0.0
        if plan is None:
            out.phase[i] = int(RobotPhase.HOLD)
        elif b.phase == int(RobotPhase.MOVING):
            if plan.reactive and not plan.hold_only:
                self._watch_progress(b, float(np.max(np.abs(q - plan.q_end))), t)
                out.no_progress_s[i] = t - b.t_progress
            traj_done = b.tau >= plan.trajectory.duration
            if plan.hold_only:
                out.phase[i] = int(RobotPhase.MOVING)
            elif traj_done and (
                float(np.max(np.abs(q - plan.q_end))) <= cfg.goal_tol_rad
                and float(np.max(np.abs(dq))) <= cfg.settle_dq
            ):
                if b.t_done < 0.0:
                    b.t_done = t
                if t - b.t_done >= plan.duration_s - 1e-9:
                    b.phase = int(RobotPhase.DONE)
                    out.done_seq[i] = plan.seq
            out.phase[i] = b.phase
        else:
            out.phase[i] = b.phase
        return ret

    def _watch_progress(self, b: _RobotBuffers, e_goal: float, t: float) -> None:
        """Progress towards the goal, push-backs and oscillation episodes (module docstring)."""
        cfg = self.cfg
        if b.t_progress < 0.0:
            b.t_progress = t
        if e_goal < b.mark_err - cfg.progress_rad or b.mark_err == np.inf:
            b.mark_err = e_goal  # progress: a new best by more than progress_rad
            b.t_progress = t
            b.pushbacks = 0
        if b.peak_err != np.inf:  # retreating after a push-back: wait for the turn
            if e_goal > b.peak_err:
                b.peak_err = e_goal
            elif e_goal < b.peak_err - cfg.oscillation_rad:
                b.peak_err = np.inf  # advancing again
                b.best_err = e_goal
        elif e_goal < b.best_err:
            b.best_err = e_goal
        elif e_goal > b.best_err + cfg.oscillation_rad:  # pushed back from its local minimum
            b.peak_err = e_goal
            if b.pushbacks == 0 or t - b.t_push > cfg.oscillation_window_s:
                b.pushbacks = 0
                b.t_push = t
            b.pushbacks += 1
            n_min = cfg.oscillation_pushbacks
            if b.pushbacks == n_min:
                b.oscillations += n_min  # the episode's push-backs so far
            elif b.pushbacks > n_min:
                b.oscillations += 1

    def _rows(self, i: int) -> tuple[int, float]:
        cfg = self.cfg
        b = self._buf[i]
        r = self.robots[i]
        caps = self._caps[i]
        # rows only for capsules that move with the joints (a fixed base has J = 0)
        np.logical_and(r.capsule_active, ~r.fixed_capsules, out=b.active_moving)
        n = 0
        dmin = np.inf
        b.closing = 1.0
        T = self.T
        tau = (0.5 + cfg.barrier_latency_periods) * T
        a_fix = cfg.barrier_decel_mps2
        v_i, acc_i = _speed_bounds(self._lever[i], self._dqv[i], r.ddq_max)
        # the joint-line stop of the static rows: time to stop every joint in proportion
        # (this period's, + T for what the next command can add), and the distance it covers
        t_stop = _stop_time(self._dqv[i], r.ddq_max) + T
        stop_s = tau + cfg.stop_extra_periods * T + 0.5 * t_stop
        for j in range(self.n):
            if j == i:
                continue
            D, PA, PB, NN = self._rr[(i, j)]
            rj = self.robots[j]
            self._pair_cc(caps, r.capsule_radius, self._caps[j], rj.capsule_radius, D, PA, PB, NN)
            v_j, acc_j = _speed_bounds(self._lever[j], self._dqv[j], rj.ddq_max)
            Dp = self._rr_prev[(i, j)]
            n, dm = _collect_pairs_barrier(
                D, Dp, b.prev_ok_rr, Dp, False, 0.0, PA, PB, NN, b.active_moving, rj.capsule_active,
                cfg.d_react, cfg.d_eq, 1.5 * T * (acc_i + acc_j), v_i + v_j, 0.05, a_fix, tau, T, j,
                b.buf_d, b.buf_pa, b.buf_pb, b.buf_n, b.buf_dr, b.buf_act, b.buf_cap, b.buf_ocap,
                b.buf_src, n,
            )  # fmt: skip
            dmin = min(dmin, dm)
        b.prev_ok_rr = True
        b.d_robot = dmin
        if self._n_static:
            self._pair_cs(
                caps,
                r.capsule_radius,
                *self._st_arrays,
                b.D_static,
                b.PA_static,
                b.PB_static,
                b.N_static,
            )
            # structural pairs (always within d_react, e.g. the turret over its table) are masked
            np.copyto(b.D_static, np.inf, where=self._structural[i])
            n, dm = _collect_pairs_barrier(
                b.D_static, b.D_static_prev, b.prev_ok_static, b.D_static_prev2, b.prev2_ok_static,
                stop_s, b.PA_static, b.PB_static, b.N_static, b.active_moving, self._static_active,
                cfg.d_react_static, cfg.d_eq, 1.5 * T * acc_i, v_i, 0.05, a_fix, tau, T, -1, b.buf_d,
                b.buf_pa, b.buf_pb, b.buf_n, b.buf_dr, b.buf_act, b.buf_cap, b.buf_ocap, b.buf_src, n,
            )  # fmt: skip
            b.prev2_ok_static = b.prev_ok_static
            b.prev_ok_static = True
            dmin = min(dmin, dm)
        if n == 0:
            return 0, dmin
        # Jacobians at the robot's points; object velocity (and its own braking along d̂) at
        # the other robot's points
        r.point_jacobians(b.buf_cap[:n], b.buf_pa[:n], b.J[:n])
        r.point_drift_accelerations(b.buf_cap[:n], b.buf_pa[:n], self._dqv[i], b.drift[:n])
        b.v_r[:n] = 0.0
        b.a_other[:n] = 0.0
        beta = cfg.barrier_brake_fraction
        for j in range(self.n):
            if j == i:
                continue
            m = _gather_src(n, b.buf_src, j, b.buf_ocap, b.buf_pb, self._g_idx, self._g_pts)
            if m:
                rj = self.robots[j]
                rj.point_jacobians(self._g_idx[:m], self._g_pts[:m], self._g_J[:m])
                pj = self._buf[j].plan
                a_scale = beta if (pj is None or pj.reactive) else 0.0  # does robot j brake too?
                _scatter_vr_a(
                    n, b.buf_src, j, self._g_J, self._dqv[j], rj.ddq_max, b.buf_n, a_scale, a_fix,
                    b.v_r, b.a_other,
                )  # fmt: skip
        n = _assemble_barrier_rows(
            n, b.buf_d, b.buf_n, b.buf_dr, b.buf_src, b.J, b.v_r, b.a_other, self._dqv[i], r.ddq_max,
            cfg.alpha, cfg.d_eq, a_fix, beta, tau, T, b.drift, stop_s, t_stop, b.G, b.h,
        )  # fmt: skip
        if n == 0:
            return 0, dmin
        b.closing = _closing_speed(
            n, b.buf_src, b.buf_d, b.G, self._dqv[i], b.buf_n, b.v_r, cfg.d_eq, cfg.brake_decel_mps2
        )
        self.relaxed_rows += _relax_rows(
            n, b.buf_src, b.G, b.h, self._qv[i], self._dqv[i], r.q_min, r.q_max, r.dq_max, r.ddq_max, T, 1e-6,
            cfg.escape_decel, b.relax_work,
        )  # fmt: skip
        return n, dmin

    def _min_distance_only(self, i: int) -> float:
        """Smallest distance to the other robots (non-reactive motion: no rows)."""
        r = self.robots[i]
        b = self._buf[i]
        dmin = np.inf
        for j in range(self.n):
            if j == i:
                continue
            D, PA, PB, NN = self._rr[(i, j)]
            rj = self.robots[j]
            self._pair_cc(
                self._caps[i], r.capsule_radius, self._caps[j], rj.capsule_radius, D, PA, PB, NN
            )
            # the pair collector with d_react = -inf keeps no pair and only returns the minimum
            # over active capsules: no mask arrays built in the loop
            _, dm = _collect_pairs(
                D, PA, PB, NN, r.capsule_active, rj.capsule_active, -np.inf, j,
                b.buf_d, b.buf_pa, b.buf_pb, b.buf_n, b.buf_dr, b.buf_cap, b.buf_ocap, b.buf_src, 0,
            )  # fmt: skip
            dmin = min(dmin, dm)
        b.d_robot = dmin
        b.prev_ok_rr = False  # no closing-speed history while the rows are off
        b.prev_ok_static = False
        b.prev2_ok_static = False
        return dmin

    # ------------------------------------------------------------------ start-up
    def warm_up(self) -> None:
        """Run every kernel of the hot path once, without changing the planner's state.

        The collision-row kernels (pair collection, point Jacobians, object velocities, row
        assembly, closing speed, relaxation) run only when a pair is within d_react; on
        their first call numba loads them from its cache (measured: a 27 ms first cycle
        in a soak, an overrun). Here every pair is taken as near (d_react = 1 km for one
        pass), so each kernel runs; the rows are thrown away and the counters and
        per-robot memory (closing-speed scale, nearest-robot distance) are restored.
        Call it before the first deadline (the RT process does, in its warm-up).
        """
        import dataclasses

        saved = self.cfg
        relaxed = self.relaxed_rows
        keep = [(b.closing, b.d_robot, b.prev_ok_rr, b.prev_ok_static) for b in self._buf]
        try:
            self.cfg = dataclasses.replace(saved, d_react=1e3, d_react_static=1e3)
            for i, r in enumerate(self.robots):
                r.update(self._qv[i])
                self._caps[i][:] = r.capsules_cached()
            for i in range(self.n):
                n, _ = self._rows(i)
                self._min_distance_only(i)
                b = self._buf[i]
                _rows_binding(n, b.G, b.h, b.dq_next)  # (only called when rows exist)
        finally:
            self.cfg = saved
            self.relaxed_rows = relaxed
            for b, (closing, d_robot, ok_rr, ok_st) in zip(self._buf, keep, strict=True):
                b.closing = closing
                b.d_robot = d_robot
                b.prev_ok_rr = ok_rr
                b.prev_ok_static = ok_st
