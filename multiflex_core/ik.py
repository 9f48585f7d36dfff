r"""Inverse kinematics of a revolute serial chain (any joint count), numba kernels.

Levenberg–Marquardt on the pose error in its :math:`\mathbb{R}^3 \times SO(3)` form,
:math:`e(q) = [\,p(q) - p_{goal};\ \log_3(R_{goal}^\top R(q))\,]`, with its exact
Jacobian :math:`J_e = [J_v;\ J_r^{-1}(\phi)\,R^\top J_\omega]` (tool point, world;
:math:`J_r^{-1}(\phi) = I + \tfrac12[\phi]_\times + (\tfrac1{\theta^2} -
\tfrac{1+\cos\theta}{2\theta\sin\theta})[\phi]_\times^2`, :math:`\theta = \|\phi\|`) and
the weighted step :math:`\Delta q = \arg\min \|e + J_e\Delta q\|_W^2 + \mu\|\Delta q\|^2`,
:math:`W = \operatorname{diag}(1, 1, 1, \rho^2, \rho^2, \rho^2)` (:math:`\rho` =
``rotation_weight_m``). (The coupled se(3) form :math:`\log_6(T_{goal}^{-1}T(q))` with
Pinocchio's ``Jlog6`` was tried first: no better convergence, and this form keeps the
position error in metres.) A step is accepted when it lowers :math:`e^\top W e` (then
:math:`\mu` shrinks) and rejected otherwise (:math:`\mu` grows); the step is limited to
1 rad per joint. Joint limits: each step solves the damped problem with the box
:math:`q_{min} \le q + \Delta q \le q_{max}` by a small active-set loop (joints that would
leave the box are fixed at the bound, the rest re-solved). For a redundant arm (:math:`n_q > 6`)
the damping picks the least-norm step. The iteration runs in a numba kernel over the chain
constants of :class:`~multiflex_core.kinematics.SerialChain` (the same model as Pinocchio's,
tested against it); final errors are re-evaluated by the caller's Pinocchio model.

When the attempt from ``q_seed`` fails, restarts are seeded from the ``np.random.Generator``
passed in (uniform in the joint box), or else from a deterministic Halton sequence; restarts
stop after ``max_solutions`` solutions and the one closest to ``q_seed`` (after shifting joints
by multiples of :math:`2\pi` inside their limits) is returned. Failure is a status
(:class:`IKStatus`), never an exception: ``UNREACHABLE`` when the wrist centre lies beyond the
arm's reach (a geometric test, six-axis spherical wrists only), ``OUT_OF_LIMITS`` when only a
search without the joint limits converges, ``NOT_CONVERGED`` otherwise, ``INVALID_INPUT`` for
a malformed goal or seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from multiflex_core.kinematics import fk_tool_kernel

__all__ = ["IKResult", "IKSolver", "IKStatus", "reach_data"]

FloatArray = NDArray[np.float64]

_IK_MAX_STEP_RAD = 1.0  # largest joint change of one LM step

Reach = tuple[FloatArray, FloatArray, float, float, float]


class IKStatus(IntEnum):
    """Outcome of :meth:`multiflex_core.robot.RobotModel.ik`."""

    OK = 0
    """Converged within tolerances and joint limits."""
    NOT_CONVERGED = 1
    """No attempt (seed and restarts) converged."""
    OUT_OF_LIMITS = 2
    """The pose is reachable only outside the joint limits (as far as the search found)."""
    UNREACHABLE = 3
    """The wrist centre of the goal lies beyond the arm's reach (no iteration was run)."""
    INVALID_INPUT = 4
    """Goal not a finite 4x4 rigid transform, or seed not a finite (nq,) vector."""


@dataclass(frozen=True, slots=True)
class IKResult:
    """Result of :meth:`multiflex_core.robot.RobotModel.ik`.

    Attributes:
        status: the outcome.
        q: (nq,) joints [rad]; the solution when OK, else the best attempt (within limits).
        position_error_m: ||p_tool(q) - p_goal|| [m].
        rotation_error_rad: rotation angle of R_tool(q)^T R_goal [rad].
        iterations: LM iterations summed over all attempts.
        attempts: number of LM attempts run (seed + restarts + unconstrained probes).
    """

    status: IKStatus
    q: FloatArray
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    attempts: int = 0

    @property
    def ok(self) -> bool:
        """True when ``status is IKStatus.OK``."""
        return self.status == IKStatus.OK


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _log3(R: FloatArray, out: FloatArray) -> float:  # pragma: no cover - compiled
    """phi = log(R) into out (3,); returns the angle theta = |phi| in [0, pi]."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = min(1.0, max(-1.0, 0.5 * (tr - 1.0)))
    theta = math.acos(c)
    vx = 0.5 * (R[2, 1] - R[1, 2])
    vy = 0.5 * (R[0, 2] - R[2, 0])
    vz = 0.5 * (R[1, 0] - R[0, 1])
    if theta < 1e-6:
        out[0] = vx
        out[1] = vy
        out[2] = vz
    elif theta < math.pi - 1e-6:
        f = theta / math.sin(theta)
        out[0] = f * vx
        out[1] = f * vy
        out[2] = f * vz
    else:
        # near pi: the axis from (R + I) / 2 = a a^T
        d0 = max(0.0, 0.5 * (R[0, 0] + 1.0))
        d1 = max(0.0, 0.5 * (R[1, 1] + 1.0))
        d2 = max(0.0, 0.5 * (R[2, 2] + 1.0))
        if d0 >= d1 and d0 >= d2:
            ax = math.sqrt(d0)
            ay = 0.25 * (R[0, 1] + R[1, 0]) / ax
            az = 0.25 * (R[0, 2] + R[2, 0]) / ax
        elif d1 >= d2:
            ay = math.sqrt(d1)
            ax = 0.25 * (R[0, 1] + R[1, 0]) / ay
            az = 0.25 * (R[1, 2] + R[2, 1]) / ay
        else:
            az = math.sqrt(d2)
            ax = 0.25 * (R[0, 2] + R[2, 0]) / az
            ay = 0.25 * (R[1, 2] + R[2, 1]) / az
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if ax * vx + ay * vy + az * vz < 0.0:
            n = -n
        out[0] = theta * ax / n
        out[1] = theta * ay / n
        out[2] = theta * az / n
    return theta


@numba.njit(cache=True)
def _ik_residual(
    q: FloatArray,
    kin: FloatArray,
    p_goal: FloatArray,
    R_goal: FloatArray,
    w_rot: float,
    Z: FloatArray,
    O: FloatArray,
    R: FloatArray,
    p: FloatArray,
    Re: FloatArray,
    e: FloatArray,
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """e = [p - p_goal; log(R_goal^T R)]; returns (cost, position error, rotation error)."""
    fk_tool_kernel(q, kin, Z, O, R, p)
    for r in range(3):
        for c in range(3):
            Re[r, c] = R_goal[0, r] * R[0, c] + R_goal[1, r] * R[1, c] + R_goal[2, r] * R[2, c]
    theta = _log3(Re, e[3:])
    for r in range(3):
        e[r] = p[r] - p_goal[r]
    pe2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    return pe2 + w_rot * theta * theta, math.sqrt(pe2), theta


@numba.njit(cache=True)
def _solve_box(
    H: FloatArray,
    g: FloatArray,
    mu: float,
    lo: FloatArray,
    hi: FloatArray,
    clamp: bool,
    dq: FloatArray,
    A: FloatArray,
    b: FloatArray,
    idx: NDArray[np.int64],
    fixed: NDArray[np.bool_],
) -> None:  # pragma: no cover - compiled
    """dq = argmin 1/2 dq^T (H + mu I) dq + g^T dq, with lo <= dq <= hi when clamp.

    Small active-set loop: joints whose step leaves the box are fixed at that bound and the
    others re-solved (Gaussian elimination with partial pivoting); A, b, idx, fixed: scratch.
    """
    n = g.shape[0]
    for j in range(n):
        fixed[j] = False
        dq[j] = 0.0
    for _ in range(n + 1):
        m = 0
        for j in range(n):
            if not fixed[j]:
                idx[m] = j
                m += 1
        for a in range(m):
            ja = idx[a]
            s = -g[ja]
            for j in range(n):
                if fixed[j]:
                    s -= H[ja, j] * dq[j]
            b[a] = s
            for c in range(m):
                A[a, c] = H[ja, idx[c]]
            A[a, a] += mu
        for k in range(m):
            piv = k
            best = abs(A[k, k])
            for r in range(k + 1, m):
                if abs(A[r, k]) > best:
                    best = abs(A[r, k])
                    piv = r
            if piv != k:
                for c in range(m):
                    tmp = A[k, c]
                    A[k, c] = A[piv, c]
                    A[piv, c] = tmp
                tmp = b[k]
                b[k] = b[piv]
                b[piv] = tmp
            for r in range(k + 1, m):
                f = A[r, k] / A[k, k]
                for c in range(k, m):
                    A[r, c] -= f * A[k, c]
                b[r] -= f * b[k]
        for k in range(m - 1, -1, -1):
            s = b[k]
            for c in range(k + 1, m):
                s -= A[k, c] * b[c]
            b[k] = s / A[k, k]
        for a in range(m):
            dq[idx[a]] = b[a]
        if not clamp:
            return
        changed = False
        for a in range(m):
            j = idx[a]
            if dq[j] > hi[j]:
                dq[j] = hi[j]
                fixed[j] = True
                changed = True
            elif dq[j] < lo[j]:
                dq[j] = lo[j]
                fixed[j] = True
                changed = True
        if not changed:
            return


@numba.njit(cache=True)
def _ik_attempts_kernel(
    seeds: FloatArray,
    q_min: FloatArray,
    q_max: FloatArray,
    clamp: bool,
    kin: FloatArray,
    p_goal: FloatArray,
    R_goal: FloatArray,
    w_rot: float,
    max_iterations: int,
    pos_tol: float,
    rot_tol: float,
    max_step: float,
    stop_after: int,
    q_out: FloatArray,
    info: FloatArray,
) -> int:  # pragma: no cover - compiled
    """Levenberg–Marquardt attempts from each seed row, in order.

    Stops after ``stop_after`` converged attempts. Writes q_out[a] (final q of attempt a) and
    info[a] = (converged, iterations, position error, rotation error); returns the number of
    attempts run.
    """
    n = seeds.shape[1]  # joints; the pose error has 6 rows
    Z = np.empty((n, 3))
    O = np.empty((n, 3))
    R = np.empty((3, 3))
    Re = np.empty((3, 3))
    p = np.empty(3)
    e = np.empty(6)
    e_new = np.empty(6)
    J = np.empty((6, n))
    H = np.empty((n, n))
    g = np.empty(n)
    dq = np.empty(n)
    lo = np.empty(n)
    hi = np.empty(n)
    q = np.empty(n)
    q_new = np.empty(n)
    A = np.empty((n, n))
    bb = np.empty(n)
    idx = np.empty(n, dtype=np.int64)
    fixed = np.empty(n, dtype=np.bool_)
    n_ok = 0
    n_run = 0
    for a in range(seeds.shape[0]):
        n_run += 1
        for j in range(n):
            q[j] = seeds[a, j]
            if clamp:
                q[j] = min(q_max[j], max(q_min[j], q[j]))
        cost, pe, re = _ik_residual(q, kin, p_goal, R_goal, w_rot, Z, O, R, p, Re, e)
        mu = 1e-3
        stall = 0
        it = 0
        converged = False
        while True:
            if pe < pos_tol and re < rot_tol:
                converged = True
                break
            if it >= max_iterations or stall >= 10:
                break
            it += 1
            # Jacobian of e: position rows z_i x (p - o_i); rotation rows Jr^-1(phi) R^T z_i
            phx, phy, phz = e[3], e[4], e[5]
            th2 = phx * phx + phy * phy + phz * phz
            th = math.sqrt(th2)
            if th < 1e-6:
                kk = 1.0 / 12.0
            elif th < math.pi - 1e-3:
                kk = 1.0 / th2 - (1.0 + math.cos(th)) / (2.0 * th * math.sin(th))
            else:
                kk = 0.0
            for i in range(n):
                zx, zy, zz = Z[i, 0], Z[i, 1], Z[i, 2]
                dx = p[0] - O[i, 0]
                dy = p[1] - O[i, 1]
                dz = p[2] - O[i, 2]
                J[0, i] = zy * dz - zz * dy
                J[1, i] = zz * dx - zx * dz
                J[2, i] = zx * dy - zy * dx
                wx = R[0, 0] * zx + R[1, 0] * zy + R[2, 0] * zz
                wy = R[0, 1] * zx + R[1, 1] * zy + R[2, 1] * zz
                wz = R[0, 2] * zx + R[1, 2] * zy + R[2, 2] * zz
                cx = phy * wz - phz * wy
                cy = phz * wx - phx * wz
                cz = phx * wy - phy * wx
                J[3, i] = wx + 0.5 * cx + kk * (phy * cz - phz * cy)
                J[4, i] = wy + 0.5 * cy + kk * (phz * cx - phx * cz)
                J[5, i] = wz + 0.5 * cz + kk * (phx * cy - phy * cx)
            for c1 in range(n):
                s = 0.0
                for r in range(6):
                    s += J[r, c1] * (1.0 if r < 3 else w_rot) * e[r]
                g[c1] = s
                for c2 in range(n):
                    s = 0.0
                    for r in range(6):
                        s += J[r, c1] * (1.0 if r < 3 else w_rot) * J[r, c2]
                    H[c1, c2] = s
            for j in range(n):
                lo[j] = q_min[j] - q[j]
                hi[j] = q_max[j] - q[j]
            blown = False
            while True:
                _solve_box(H, g, mu, lo, hi, clamp, dq, A, bb, idx, fixed)
                step = 0.0
                for j in range(n):
                    step = max(step, abs(dq[j]))
                scale = max_step / step if step > max_step else 1.0
                for j in range(n):
                    q_new[j] = q[j] + scale * dq[j]
                    if clamp:
                        q_new[j] = min(q_max[j], max(q_min[j], q_new[j]))
                cost_new, pe_new, re_new = _ik_residual(
                    q_new, kin, p_goal, R_goal, w_rot, Z, O, R, p, Re, e_new
                )
                if cost_new < cost:
                    stall = stall + 1 if cost_new > (1.0 - 1e-4) * cost else 0
                    for j in range(n):
                        q[j] = q_new[j]
                    for j in range(6):
                        e[j] = e_new[j]
                    cost, pe, re = cost_new, pe_new, re_new
                    mu = max(mu * 0.25, 1e-12)
                    break
                mu *= 8.0
                if mu > 1e8:
                    blown = True
                    break
            if blown:
                # Z, O, R, p hold the rejected trial; q, e, pe, re the last accepted iterate
                break
        for j in range(n):
            q_out[a, j] = q[j]
        info[a, 0] = 1.0 if converged else 0.0
        info[a, 1] = it
        info[a, 2] = pe
        info[a, 3] = re
        if converged:
            n_ok += 1
            if n_ok >= stop_after:
                break
    return n_run


def _halton(n: int, dim: int) -> FloatArray:
    """First ``n`` points (skipping the origin) of the Halton sequence in [0, 1)^dim."""
    primes = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37)[:dim]
    out = np.empty((n, dim))
    for i in range(n):
        for d, b in enumerate(primes):
            f, r, k = 1.0, 0.0, i + 1
            while k > 0:
                f /= b
                r += f * (k % b)
                k //= b
            out[i, d] = r
    return out


def reach_data(
    axes: FloatArray, placements: list[Any], joint_tool: Any
) -> tuple[Reach | None, FloatArray | None]:
    """Reach test data for a six-axis arm with a spherical wrist.

    The wrist centre w is the origin of joint 5 when it lies on the axes of joints 4 and
    6; then w is fixed in the tool frame and moves with q1..q3 only, and
    |w - o2| <= L = |t3| + |t4 + R4 t5|, where o2 (joint-2 origin) runs on a circle of
    radius rho2 at height h2 about the joint-1 axis (o1, a1 in the world).

    Args:
        axes: (nq + 1, 3) joint axes in their own frames (row 0 unused).
        placements: the nq + 1 Pinocchio joint placements (``model.jointPlacements``).
        joint_tool: the tool placement (``pinocchio.SE3``) in the last joint's frame.

    Returns:
        ((o1, a1, rho2, h2, L), w_in_tool), or (None, None) without a six-axis spherical wrist.
    """
    if len(placements) != 7:
        return None, None
    t4 = placements[4].translation
    R4 = placements[4].rotation
    t5 = placements[5].translation
    t6 = placements[6].translation
    R6 = placements[6].rotation
    if np.linalg.norm(np.cross(axes[4], t5)) > 1e-9:
        return None, None
    if np.linalg.norm(np.cross(R6 @ axes[6], t6)) > 1e-9:
        return None, None
    w_in_j6 = -R6.T @ t6
    w_in_tool = _readonly(np.array(joint_tool.actInv(w_in_j6)))
    t2 = placements[2].translation
    a1_local = axes[1]
    h2 = float(a1_local @ t2)
    rho2 = float(np.linalg.norm(t2 - h2 * a1_local))
    L = float(np.linalg.norm(placements[3].translation) + np.linalg.norm(t4 + R4 @ t5))
    o1 = _readonly(np.array(placements[1].translation))
    a1 = _readonly(np.array(placements[1].rotation @ a1_local))
    return (o1, a1, rho2, h2, L), w_in_tool


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


class IKSolver:
    """The inverse kinematics of one placed arm (built by :class:`~multiflex_core.robot.RobotModel`).

    Args:
        kin: (nq + 1, 15) packed chain (:meth:`~multiflex_core.kinematics.SerialChain.packed`),
            base folded in, world frame.
        q_min, q_max: (nq,) joint limits [rad].
        reach: the reach test of :func:`reach_data` (or None).
        wrist_in_tool: the wrist centre in the tool frame (or None).
        errors: ``(q, (p_goal, R_goal)) -> (position error [m], rotation error [rad])`` by the
            reference model (Pinocchio), used for the reported errors.
    """

    __slots__ = (
        "nq", "q_min", "q_max", "_kin", "_q_min_c", "_q_max_c", "_halton", "_reach",
        "_wrist_in_tool", "_errors",
    )  # fmt: skip

    def __init__(
        self,
        kin: FloatArray,
        q_min: FloatArray,
        q_max: FloatArray,
        reach: Reach | None,
        wrist_in_tool: FloatArray | None,
        errors: Callable[[FloatArray, tuple[FloatArray, FloatArray]], tuple[float, float]],
    ) -> None:
        self.nq = int(q_min.shape[0])
        self.q_min = q_min
        self.q_max = q_max
        self._kin = np.ascontiguousarray(kin, dtype=np.float64)
        self._q_min_c = np.array(q_min)
        self._q_max_c = np.array(q_max)
        self._halton = _readonly(q_min + _halton(64, self.nq) * (q_max - q_min))
        self._reach = reach
        self._wrist_in_tool = wrist_in_tool
        self._errors = errors

    @property
    def kin(self) -> FloatArray:
        """(nq + 1, 15) the packed chain the kernels iterate on (do not modify)."""
        return self._kin

    def _within(self, q: FloatArray, tol: float = 0.0) -> bool:
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))

    def _clip(self, q: FloatArray) -> FloatArray:
        return np.clip(np.asarray(q, dtype=np.float64), self.q_min, self.q_max)

    def solve(
        self,
        tool_in_world_target: NDArray[np.float64],
        q_seed: NDArray[np.float64],
        *,
        rng: np.random.Generator | None = None,
        n_restarts: int = 32,
        max_solutions: int = 3,
        max_iterations: int = 100,
        position_tol_m: float = 1e-7,
        rotation_tol_rad: float = 1e-6,
        rotation_weight_m: float = 0.3,
        n_unconstrained_probes: int = 4,
    ) -> IKResult:
        """Joints that put the tool frame at a pose, within the joint limits.

        Tries from ``q_seed`` first. If that fails, up to ``n_restarts`` restarts from seeds
        drawn from ``rng`` (uniform in the joint box) or, when ``rng`` is None, from a fixed
        Halton sequence; restarts stop once ``max_solutions`` solutions are found and the one
        closest to ``q_seed`` is returned. Joints are shifted by multiples of 2*pi (inside
        their limits) towards ``q_seed``.

        Args:
            tool_in_world_target: (4, 4) goal ``tool_in_world``.
            q_seed: (nq,) start and preferred configuration [rad] (clipped into the limits).
            rng: generator for restart seeds; None -> deterministic seeds.
            n_restarts: restarts after a failed first attempt.
            max_solutions: stop restarting after this many solutions.
            max_iterations: LM iterations per attempt.
            position_tol_m: convergence tolerance on the position error [m].
            rotation_tol_rad: convergence tolerance on the rotation error [rad].
            rotation_weight_m: rho, the length that weighs rotation against position [m].
            n_unconstrained_probes: searches without joint limits run after every constrained
                attempt failed, to tell OUT_OF_LIMITS from NOT_CONVERGED.

        Returns:
            IKResult; never raises for unreachable goals or bad input.
        """
        T = np.asarray(tool_in_world_target, dtype=np.float64)
        seed_in = np.asarray(q_seed, dtype=np.float64)
        if (
            T.shape != (4, 4)
            or seed_in.shape != (self.nq,)
            or not np.all(np.isfinite(T))
            or not np.all(np.isfinite(seed_in))
            or np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > 1e-6
            or np.linalg.det(T[:3, :3]) <= 0.0
            or np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9
        ):
            q_out = self._clip(seed_in) if seed_in.shape == (self.nq,) else np.zeros(self.nq)
            return IKResult(IKStatus.INVALID_INPUT, np.nan_to_num(q_out), math.inf, math.inf, 0, 0)
        seed = self._clip(seed_in)
        U, _, Vt = np.linalg.svd(T[:3, :3])  # re-orthonormalize (within the 1e-6 tolerance)
        target = (np.ascontiguousarray(T[:3, 3]), np.ascontiguousarray(U @ Vt))
        w_rot = float(rotation_weight_m) ** 2
        tols = (float(position_tol_m), float(rotation_tol_rad))

        if not self._maybe_reachable(T):
            pe, re = self._errors(seed, target)
            return IKResult(IKStatus.UNREACHABLE, seed, pe, re, 0, 0)

        # 1. from the seed
        q_run, info, n_run = self._attempts(seed, target, w_rot, True, max_iterations, tols, 1)
        total_it = int(info[:n_run, 1].sum())
        attempts = n_run
        if info[0, 0]:
            q = self._wrap_towards(q_run[0], seed)
            pe, re = self._errors(q, target)
            return IKResult(IKStatus.OK, q, pe, re, total_it, attempts)
        best_q = q_run[0]
        best_score = info[0, 2] + rotation_weight_m * info[0, 3]

        # 2. restarts; keep the solution closest to the seed
        if rng is not None:
            restart_seeds = rng.uniform(self.q_min, self.q_max, size=(n_restarts, self.nq))
        else:
            restart_seeds = self._halton[np.arange(n_restarts) % self._halton.shape[0]]
        if n_restarts > 0:
            q_run, info, n_run = self._attempts(
                restart_seeds, target, w_rot, True, max_iterations, tols, max_solutions
            )
            total_it += int(info[:n_run, 1].sum())
            attempts += n_run
            ok_rows = np.flatnonzero(info[:n_run, 0] > 0.0)
            if ok_rows.size:
                sols = [self._wrap_towards(q_run[i], seed) for i in ok_rows]
                q = min(sols, key=lambda sol: float(np.linalg.norm(sol - seed)))
                pe, re = self._errors(q, target)
                return IKResult(IKStatus.OK, q, pe, re, total_it, attempts)
            scores = info[:n_run, 2] + rotation_weight_m * info[:n_run, 3]
            i_best = int(np.argmin(scores))
            if scores[i_best] < best_score:
                best_q = q_run[i_best]

        # 3. unconstrained probes: does the pose exist outside the joint limits?
        status = IKStatus.NOT_CONVERGED
        if n_unconstrained_probes > 0:
            probes = np.vstack([seed[None, :], restart_seeds[: n_unconstrained_probes - 1]])
            q_run, info, n_run = self._attempts(
                probes, target, w_rot, False, max_iterations, tols, 1
            )
            total_it += int(info[:n_run, 1].sum())
            attempts += n_run
            ok_rows = np.flatnonzero(info[:n_run, 0] > 0.0)
            if ok_rows.size:
                qw = self._wrap_towards(q_run[ok_rows[0]], seed)
                if self._within(qw):  # the limits only blocked the constrained search
                    pe, re = self._errors(qw, target)
                    return IKResult(IKStatus.OK, qw, pe, re, total_it, attempts)
                status = IKStatus.OUT_OF_LIMITS
        q = best_q.copy()
        pe, re = self._errors(q, target)
        return IKResult(status, q, pe, re, total_it, attempts)

    def _maybe_reachable(self, T: FloatArray) -> bool:
        """False when the goal's wrist centre is provably out of reach (spherical wrist)."""
        if self._reach is None or self._wrist_in_tool is None:
            return True
        o1, a1, rho2, h2, L = self._reach
        d = T[:3, :3] @ self._wrist_in_tool + T[:3, 3] - o1
        h = float(a1 @ d)
        rho = float(np.linalg.norm(d - h * a1))
        return math.hypot(rho - rho2, h - h2) <= L + 1e-9

    def _attempts(
        self,
        seeds: FloatArray,
        target: tuple[FloatArray, FloatArray],
        w_rot: float,
        clamp: bool,
        max_iterations: int,
        tols: tuple[float, float],
        stop_after: int,
    ) -> tuple[FloatArray, FloatArray, int]:
        """LM attempts from the seed rows; returns (q (k, 6), info (k, 4), attempts run)."""
        seeds = np.ascontiguousarray(seeds, dtype=np.float64).reshape(-1, self.nq)
        q_out = np.empty_like(seeds)
        info = np.zeros((seeds.shape[0], 4))
        n_run = _ik_attempts_kernel(
            seeds,
            self._q_min_c,
            self._q_max_c,
            clamp,
            self._kin,
            target[0],
            target[1],
            w_rot,
            int(max_iterations),
            float(tols[0]),
            float(tols[1]),
            _IK_MAX_STEP_RAD,
            int(stop_after),
            q_out,
            info,
        )
        return q_out, info, int(n_run)

    def _wrap_towards(self, q: FloatArray, ref: FloatArray) -> FloatArray:
        """Shift joints by multiples of 2*pi, inside the limits, towards ref."""
        out = q.copy()
        two_pi = 2.0 * math.pi
        for j in range(self.nq):
            k = round((ref[j] - q[j]) / two_pi)
            for kk in (k, k - 1, k + 1):
                v = q[j] + kk * two_pi
                if self.q_min[j] <= v <= self.q_max[j] and abs(v - ref[j]) < abs(out[j] - ref[j]):
                    out[j] = v
        return out
