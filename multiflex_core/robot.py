r"""Robot model: kinematics, collision capsules, point Jacobians and inverse kinematics.

A :class:`RobotModel` wraps a Pinocchio model built from a URDF (kinematics and joint
limits) plus a TOML description (acceleration limits, collision capsules, the held-part
slot and the tool frame), e.g. ``deploy/robots/viper650.toml``. The robot base is placed in
the cell by ``base_in_world`` (4x4), which is folded into the Pinocchio model at load, so
every pose, capsule and Jacobian this module returns is in the world frame.

Kinematics
    Serial chain of six revolute joints. With :math:`{}^{i-1}X_i` the constant joint
    placement and :math:`R_{a_i}(q_i)` the rotation about the joint axis,
    :math:`{}^{w}T_i(q) = {}^{w}T_{i-1}(q)\,{}^{i-1}X_i\,R_{a_i}(q_i)`, with
    :math:`{}^wT_0 = ` ``base_in_world``. The tool (TCP) pose is
    :math:`{}^wT_{tool} = {}^wT_6\,{}^6X_{tool}`.

    For the Viper 650 the URDF joint zero is the standard-DH zero of
    ``shared/reference/viper650.md`` with its theta offsets: :math:`\theta_i = q_i + o_i`,
    :math:`o = (0, 0, -\pi, 0, 0, 0)`, URDF axes equal to the DH :math:`z_{i-1}` at
    :math:`q = 0` (so the joint signs agree), and the DH flange frame is
    :math:`{}^{0}T_6^{DH}(q) = {}^{0}T_{link6}(q)\,R_z(\pi)`.

Capsules
    Capsule :math:`c` is the segment :math:`(p_0, p_1)` swept by a sphere of radius
    :math:`r_c`, rigidly attached to a link. Its end points are stored in the frame of the
    link's parent joint :math:`j(c)`; in the world
    :math:`p_k^w = {}^wR_{j(c)}\,p_k + {}^wt_{j(c)}`.
    The count is fixed: the arm links, the gripper body, two fingers (at a fixed opening)
    and one held-part slot whose ``capsule_active`` flag is off until ``set_holding(True)``.
    A capsule is *fixed* when it never moves with the joints: attached to the base, or to
    link 1 with both end points on the joint-1 axis (a solid of revolution about that axis).
    Fixed capsules are static obstacles for the other robots.

    Self-collision is *not* a concern of this module: capsules of adjacent links overlap at
    the joints by design (the chain has no gaps) and no self-distance is ever computed; the
    joint limits keep the arm clear of itself in the cell's working poses.

Point Jacobians
    :func:`pinocchio.computeJointJacobians` gives the world spatial Jacobian
    :math:`J = [J_v; J_\omega]` (6 x 6): column :math:`k` is the twist of joint :math:`k`
    expressed at the world origin. The translational Jacobian of a point :math:`p` rigidly
    attached to the link of joint :math:`j` is, for the columns :math:`k \le j` of its
    support (zero otherwise),

    .. math:: J_p[:, k] = J_v[:, k] + J_\omega[:, k] \times p
              = J_v[:, k] - [p]_\times J_\omega[:, k].

    (Equivalently :math:`J_p = J_v^{o} - [p - o]_\times J_\omega` with the Jacobian taken
    at the link origin :math:`o`.) Computed by a numba kernel into an output array.

Speed bound
    For a point :math:`p` moved by joint :math:`k`, :math:`\|\dot p\| \le \sum_k
    \ell_k |\dot q_k|` with :math:`\ell_k \ge \max_q \operatorname{dist}(p, \text{axis}_k)`.
    :math:`\ell_k` is bounded once at load with the triangle inequality along the chain:
    the distance of the next joint origin to axis :math:`k`, plus the lengths of the joint
    offsets up to the capsule's link, plus the farthest end point and the radius
    (the held part at its ``max_radius``). The bound also holds for finite motions, so a
    joint segment :math:`\Delta q` moves no capsule point by more than
    :math:`\sum_k \ell_k |\Delta q_k|`.

Inverse kinematics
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
    leave the box are fixed at the bound, the rest re-solved). The iteration runs in a numba
    kernel over the same chain constants as the Pinocchio model (tested against it); final
    errors are re-evaluated with Pinocchio.
    When the attempt from ``q_seed`` fails, restarts are seeded from the
    ``np.random.Generator`` passed in (uniform in the joint box), or else from a
    deterministic Halton sequence; restarts stop after ``max_solutions`` solutions and the
    one closest to ``q_seed`` (after shifting joints by multiples of :math:`2\pi` inside
    their limits) is returned. Failure is a status (:class:`IKStatus`), never an exception:
    ``UNREACHABLE`` when the wrist centre lies beyond the arm's reach (a geometric test,
    spherical wrists only), ``OUT_OF_LIMITS`` when only a search without the joint limits
    converges, ``NOT_CONVERGED`` otherwise, ``INVALID_INPUT`` for a malformed goal or seed.

Hot path
    ``update(q)`` (one :func:`pinocchio.computeJointJacobians`, which also does the forward
    kinematics, plus one numba kernel for the capsule end points), ``capsules_cached()`` and
    ``point_jacobians(...)`` allocate nothing: the kernels read Pinocchio's ``data.J`` and the
    joint placements ``data.oMi`` through zero-copy views made at load (the ``oMi`` view
    is checked against Pinocchio at load; if the memory layout is not the expected one, a
    per-joint copy into a preallocated buffer is used instead). Frame placements
    (``updateFramePlacements``) are not needed there: the frame offsets of the capsule
    links are folded into the capsule end points at load. The hot path trusts its input
    (shape (6,), float64, finite); validate at the boundary.
"""

from __future__ import annotations

import ctypes
import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

import numba
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from multiflex_core.errors import ConfigError

__all__ = [
    "CapsuleSpec",
    "IKResult",
    "IKStatus",
    "RobotModel",
]

FloatArray = NDArray[np.float64]

_NQ = 6
_LIMIT_TOL_RAD = 1e-6  # URDF vs TOML limit agreement [rad, rad/s]
_ON_AXIS_TOL_M = 1e-9
_IK_MAX_STEP_RAD = 1.0  # largest joint change of one LM step
_SE3_DOUBLES = 12  # pinocchio SE3 in memory: rotation (3x3, column-major) then translation


# --------------------------------------------------------------------------------------------
# Public value types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CapsuleSpec:
    """One collision capsule as described in the robot TOML.

    Attributes:
        link: URDF link the capsule is rigidly attached to.
        p0: first segment end point in the link frame [m].
        p1: second segment end point in the link frame [m].
        radius: sphere radius swept along the segment [m].
        name: capsule name, unique within the robot.
    """

    link: str
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    radius: float
    name: str


class IKStatus(IntEnum):
    """Outcome of :meth:`RobotModel.ik`."""

    OK = 0
    """Converged within tolerances and joint limits."""
    NOT_CONVERGED = 1
    """No attempt (seed and restarts) converged."""
    OUT_OF_LIMITS = 2
    """The pose is reachable only outside the joint limits (as far as the search found)."""
    UNREACHABLE = 3
    """The wrist centre of the goal lies beyond the arm's reach (no iteration was run)."""
    INVALID_INPUT = 4
    """Goal not a finite 4x4 rigid transform, or seed not a finite (6,) vector."""


@dataclass(frozen=True, slots=True)
class IKResult:
    """Result of :meth:`RobotModel.ik`.

    Attributes:
        status: the outcome.
        q: (6,) joints [rad]; the solution when OK, else the best attempt (within limits).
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
# numba kernels (hot path)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, fastmath=False)
def _capsules_kernel(
    oMi: FloatArray, cap_joint: NDArray[np.int64], cap_local: FloatArray, out: FloatArray
) -> None:  # pragma: no cover - compiled
    """World end points of all capsules.

    Args:
        oMi: (njoints, 12) joint placements, rotation column-major then translation.
        cap_joint: (n,) parent joint of each capsule.
        cap_local: (n, 2, 3) end points in the parent joint frame.
        out: (n, 2, 3) world end points (written).
    """
    for c in range(cap_joint.shape[0]):
        j = cap_joint[c]
        for e in range(2):
            x = cap_local[c, e, 0]
            y = cap_local[c, e, 1]
            z = cap_local[c, e, 2]
            for r in range(3):
                out[c, e, r] = oMi[j, 9 + r] + oMi[j, r] * x + oMi[j, 3 + r] * y + oMi[j, 6 + r] * z


@numba.njit(cache=True, fastmath=False)
def _point_jacobians_kernel(
    J: FloatArray,
    ncols: NDArray[np.int64],
    capsule_idx: NDArray[np.int64],
    points: FloatArray,
    out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Translational Jacobians of world points attached to capsule links.

    Args:
        J: (6, nv) world spatial Jacobian (pinocchio ``data.J`` after computeJointJacobians).
        ncols: (n_capsules,) number of supporting joint columns of each capsule's link.
        capsule_idx: (m,) capsule of each point.
        points: (m, 3) world points.
        out: (m, 3, nv) written: out[i, :, k] = J_v[:, k] + J_w[:, k] x p_i for k < ncols.
    """
    nv = J.shape[1]
    for i in range(capsule_idx.shape[0]):
        nc = ncols[capsule_idx[i]]
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        for k in range(nc):
            wx = J[3, k]
            wy = J[4, k]
            wz = J[5, k]
            out[i, 0, k] = J[0, k] + wy * pz - wz * py
            out[i, 1, k] = J[1, k] + wz * px - wx * pz
            out[i, 2, k] = J[2, k] + wx * py - wy * px
        for k in range(nc, nv):
            out[i, 0, k] = 0.0
            out[i, 1, k] = 0.0
            out[i, 2, k] = 0.0


@numba.njit(cache=True, fastmath=False)
def _point_drift_kernel(
    J: FloatArray,
    ncols: NDArray[np.int64],
    capsule_idx: NDArray[np.int64],
    points: FloatArray,
    dq: FloatArray,
    out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Drift accelerations ``J̇(q, q̇)·q̇`` of world points attached to capsule links.

    The acceleration each point would have at ``q̈ = 0``: the part of its acceleration the
    joint accelerations do not control (centripetal and Coriolis terms). With the joint
    twists ``S_k`` (columns of the world spatial Jacobian, [v at the world origin; ω]) of
    the supporting joints, the link's spatial velocity is ``V = Σ_k S_k q̇_k``, each twist
    moves with its parent body (``Ṡ_k = V_{<k} ×ₘ S_k``, the motion cross product), so the
    spatial acceleration is ``A = Σ_k (V_{<k} ×ₘ S_k) q̇_k`` and the point's classical
    acceleration is ``A_v + A_ω × p + ω × (V_v + ω × p)``.

    Args:
        J, ncols, capsule_idx, points: as :func:`_point_jacobians_kernel`.
        dq: (nv,) joint velocities [rad/s].
        out: (m, 3) written [m/s²].
    """
    for i in range(capsule_idx.shape[0]):
        nc = ncols[capsule_idx[i]]
        wvx = wvy = wvz = 0.0  # V_v (linear part at the world origin)
        wwx = wwy = wwz = 0.0  # V_ω
        avx = avy = avz = 0.0  # A_v
        awx = awy = awz = 0.0  # A_ω
        for k in range(nc):
            sv0 = J[0, k]
            sv1 = J[1, k]
            sv2 = J[2, k]
            sw0 = J[3, k]
            sw1 = J[4, k]
            sw2 = J[5, k]
            qd = dq[k]
            # (V ×ₘ S) = (V_ω × S_v + V_v × S_ω,  V_ω × S_ω)
            avx += (wwy * sv2 - wwz * sv1 + wvy * sw2 - wvz * sw1) * qd
            avy += (wwz * sv0 - wwx * sv2 + wvz * sw0 - wvx * sw2) * qd
            avz += (wwx * sv1 - wwy * sv0 + wvx * sw1 - wvy * sw0) * qd
            awx += (wwy * sw2 - wwz * sw1) * qd
            awy += (wwz * sw0 - wwx * sw2) * qd
            awz += (wwx * sw1 - wwy * sw0) * qd
            wvx += sv0 * qd
            wvy += sv1 * qd
            wvz += sv2 * qd
            wwx += sw0 * qd
            wwy += sw1 * qd
            wwz += sw2 * qd
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        # point velocity v_p = V_v + ω × p
        vx = wvx + wwy * pz - wwz * py
        vy = wvy + wwz * px - wwx * pz
        vz = wvz + wwx * py - wwy * px
        out[i, 0] = avx + awy * pz - awz * py + wwy * vz - wwz * vy
        out[i, 1] = avy + awz * px - awx * pz + wwz * vx - wwx * vz
        out[i, 2] = avz + awx * py - awy * px + wwx * vy - wwy * vx


@numba.njit(cache=True, fastmath=False)
def _point_jacobian_kernel(
    J: FloatArray, nc: int, point: FloatArray, out: FloatArray
) -> None:  # pragma: no cover - compiled
    """Single-point version of :func:`_point_jacobians_kernel`; out (3, nv)."""
    nv = J.shape[1]
    px = point[0]
    py = point[1]
    pz = point[2]
    for k in range(nc):
        wx = J[3, k]
        wy = J[4, k]
        wz = J[5, k]
        out[0, k] = J[0, k] + wy * pz - wz * py
        out[1, k] = J[1, k] + wz * px - wx * pz
        out[2, k] = J[2, k] + wx * py - wy * px
    for k in range(nc, nv):
        out[0, k] = 0.0
        out[1, k] = 0.0
        out[2, k] = 0.0


# --------------------------------------------------------------------------------------------
# numba kernels (inverse kinematics)
# --------------------------------------------------------------------------------------------

# Packed chain constants for the IK kernels, (7, 15) float64: rows 0..5 are the joints
# [R (3x3, row-major) | t (3) | axis (3)] of the joint placement in the parent frame and the
# joint axis in the joint frame; row 6 is the tool placement in the joint-6 frame [R | t | 0].


@numba.njit(cache=True)
def _fk_chain(
    q: FloatArray, kin: FloatArray, Z: FloatArray, O: FloatArray, R: FloatArray, p: FloatArray
) -> None:  # pragma: no cover - compiled
    """Forward kinematics of the serial chain (the same model as Pinocchio's), for the IK.

    T_i = T_{i-1} X_i Rot(a_i, q_i) with T_0 = I (the base is folded into X_1). Writes the
    world joint axes Z (6, 3), joint origins O (6, 3), tool rotation R (3, 3), position p (3,).
    """
    r00, r01, r02 = 1.0, 0.0, 0.0
    r10, r11, r12 = 0.0, 1.0, 0.0
    r20, r21, r22 = 0.0, 0.0, 1.0
    px, py, pz = 0.0, 0.0, 0.0
    for i in range(6):
        k = kin[i]
        ox = px + r00 * k[9] + r01 * k[10] + r02 * k[11]
        oy = py + r10 * k[9] + r11 * k[10] + r12 * k[11]
        oz = pz + r20 * k[9] + r21 * k[10] + r22 * k[11]
        a00 = r00 * k[0] + r01 * k[3] + r02 * k[6]
        a01 = r00 * k[1] + r01 * k[4] + r02 * k[7]
        a02 = r00 * k[2] + r01 * k[5] + r02 * k[8]
        a10 = r10 * k[0] + r11 * k[3] + r12 * k[6]
        a11 = r10 * k[1] + r11 * k[4] + r12 * k[7]
        a12 = r10 * k[2] + r11 * k[5] + r12 * k[8]
        a20 = r20 * k[0] + r21 * k[3] + r22 * k[6]
        a21 = r20 * k[1] + r21 * k[4] + r22 * k[7]
        a22 = r20 * k[2] + r21 * k[5] + r22 * k[8]
        ax, ay, az = k[12], k[13], k[14]
        Z[i, 0] = a00 * ax + a01 * ay + a02 * az
        Z[i, 1] = a10 * ax + a11 * ay + a12 * az
        Z[i, 2] = a20 * ax + a21 * ay + a22 * az
        O[i, 0] = ox
        O[i, 1] = oy
        O[i, 2] = oz
        s = math.sin(q[i])
        v = 1.0 - math.cos(q[i])
        # Rodrigues: Rot = I + s [a]x + v [a]x^2
        b00 = 1.0 - v * (ay * ay + az * az)
        b01 = -s * az + v * ax * ay
        b02 = s * ay + v * ax * az
        b10 = s * az + v * ax * ay
        b11 = 1.0 - v * (ax * ax + az * az)
        b12 = -s * ax + v * ay * az
        b20 = -s * ay + v * ax * az
        b21 = s * ax + v * ay * az
        b22 = 1.0 - v * (ax * ax + ay * ay)
        r00 = a00 * b00 + a01 * b10 + a02 * b20
        r01 = a00 * b01 + a01 * b11 + a02 * b21
        r02 = a00 * b02 + a01 * b12 + a02 * b22
        r10 = a10 * b00 + a11 * b10 + a12 * b20
        r11 = a10 * b01 + a11 * b11 + a12 * b21
        r12 = a10 * b02 + a11 * b12 + a12 * b22
        r20 = a20 * b00 + a21 * b10 + a22 * b20
        r21 = a20 * b01 + a21 * b11 + a22 * b21
        r22 = a20 * b02 + a21 * b12 + a22 * b22
        px, py, pz = ox, oy, oz
    k = kin[6]
    p[0] = px + r00 * k[9] + r01 * k[10] + r02 * k[11]
    p[1] = py + r10 * k[9] + r11 * k[10] + r12 * k[11]
    p[2] = pz + r20 * k[9] + r21 * k[10] + r22 * k[11]
    R[0, 0] = r00 * k[0] + r01 * k[3] + r02 * k[6]
    R[0, 1] = r00 * k[1] + r01 * k[4] + r02 * k[7]
    R[0, 2] = r00 * k[2] + r01 * k[5] + r02 * k[8]
    R[1, 0] = r10 * k[0] + r11 * k[3] + r12 * k[6]
    R[1, 1] = r10 * k[1] + r11 * k[4] + r12 * k[7]
    R[1, 2] = r10 * k[2] + r11 * k[5] + r12 * k[8]
    R[2, 0] = r20 * k[0] + r21 * k[3] + r22 * k[6]
    R[2, 1] = r20 * k[1] + r21 * k[4] + r22 * k[7]
    R[2, 2] = r20 * k[2] + r21 * k[5] + r22 * k[8]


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
    _fk_chain(q, kin, Z, O, R, p)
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
    n = 6
    Z = np.empty((n, 3))
    O = np.empty((n, 3))
    R = np.empty((3, 3))
    Re = np.empty((3, 3))
    p = np.empty(3)
    e = np.empty(n)
    e_new = np.empty(n)
    J = np.empty((n, n))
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
                for r in range(n):
                    s += J[r, c1] * (1.0 if r < 3 else w_rot) * e[r]
                g[c1] = s
                for c2 in range(n):
                    s = 0.0
                    for r in range(n):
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


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


def _halton(n: int, dim: int) -> FloatArray:
    """First ``n`` points (skipping the origin) of the Halton sequence in [0, 1)^dim."""
    primes = (2, 3, 5, 7, 11, 13, 17, 19)[:dim]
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


def _se3_block_view(data: Any, njoints: int) -> FloatArray | None:
    """Zero-copy (njoints, 12) view of ``data.oMi`` when its memory is one contiguous block.

    Returns None when the layout is not the expected one (the caller then copies per joint).
    The view is only valid while ``data`` lives; the owner keeps both together.
    """
    try:
        base = int(data.oMi[0].rotation.__array_interface__["data"][0])
        stride = _SE3_DOUBLES * 8
        for i in range(njoints):
            rot = data.oMi[i].rotation
            tr = data.oMi[i].translation
            if int(rot.__array_interface__["data"][0]) != base + i * stride:
                return None
            if int(tr.__array_interface__["data"][0]) != base + i * stride + 72:
                return None
            if rot.strides != (8, 24) or tr.strides != (8,):
                return None
        buf = (ctypes.c_double * (_SE3_DOUBLES * njoints)).from_address(base)
        view = np.frombuffer(memoryview(buf), dtype=np.float64).reshape(njoints, _SE3_DOUBLES)
    except (AttributeError, TypeError, ValueError, KeyError):  # pragma: no cover - defensive
        return None
    return view


def _as_vec3(value: Any, where: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise ConfigError(where, f"expected 3 numbers, got {value!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConfigError(where, f"expected 3 finite numbers, got {value!r}")
    return (v[0], v[1], v[2])


def _as_vec(value: Any, n: int, where: str) -> FloatArray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(where, f"expected {n} numbers, got {value!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ConfigError(where, f"expected {n} finite numbers, got {value!r}")
    return a


def _get(table: dict[str, Any], key: str, where: str) -> Any:
    if key not in table:
        raise ConfigError(where, f"missing key '{key}'")
    return table[key]


def _parse_capsule(t: Any, where: str, *, radius_key: str = "radius") -> CapsuleSpec:
    if not isinstance(t, dict):
        raise ConfigError(where, "expected a table")
    name = _get(t, "name", where)
    link = _get(t, "link", where)
    if not isinstance(name, str) or not name:
        raise ConfigError(where + ".name", "expected a non-empty string")
    if not isinstance(link, str) or not link:
        raise ConfigError(where + ".link", "expected a non-empty string")
    radius = _get(t, radius_key, where)
    if not isinstance(radius, int | float) or not math.isfinite(radius) or radius <= 0.0:
        raise ConfigError(
            f"{where}.{radius_key}", f"expected a positive radius [m], got {radius!r}"
        )
    return CapsuleSpec(
        link=link,
        p0=_as_vec3(_get(t, "p0", where), where + ".p0"),
        p1=_as_vec3(_get(t, "p1", where), where + ".p1"),
        radius=float(radius),
        name=name,
    )


def _check_base(base_in_world: Any, where: str) -> FloatArray:
    try:
        T = np.array(base_in_world, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(where, "base_in_world must be a 4x4 homogeneous transform") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(where, "base_in_world must be a finite 4x4 homogeneous transform")
    R = T[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > 1e-6
        or np.linalg.det(R) <= 0.0
        or np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-12
    ):
        raise ConfigError(where, "base_in_world is not a rigid transform (rotation + translation)")
    return T


# --------------------------------------------------------------------------------------------
# RobotModel
# --------------------------------------------------------------------------------------------


class RobotModel:
    """A six-axis arm with its collision capsules, placed in the cell.

    Build with :meth:`load`. Arrays exposed as attributes are read-only; ``capsule_active``
    and ``capsule_radius`` change in place only through :meth:`set_holding`, so views kept by
    other components stay current.

    Threading: the hot path (``update``, ``capsules_cached``, ``point_jacobians``,
    ``point_jacobian``) owns one Pinocchio data object; ``tool_pose``, ``capsules``,
    ``link_pose`` and ``ik`` share a second one. So one thread may run the hot path while
    another plans, but two threads must not call the second group at the same time.

    Attributes:
        name: robot name in the cell (``"r1"``).
        nq: number of joints (6).
        joint_names: URDF joint names in q order.
        q_min, q_max: (6,) position limits [rad].
        dq_max: (6,) speed limits [rad/s].
        ddq_max: (6,) acceleration limits [rad/s^2] (from the TOML).
        base_in_world: (4, 4) base placement.
        n_capsules: fixed capsule count (arm, gripper, fingers, held-part slot).
        capsule_names: capsule names, index order.
        capsule_links: URDF link of each capsule.
        capsule_specs: the capsules as described (link frames).
        capsule_radius: (n_capsules,) radii [m].
        capsule_active: (n_capsules,) bool; the held-part slot is off until set_holding(True).
        fixed_capsules: (n_capsules,) bool; capsules that never move with the joints.
        held_capsule_index: index of the held-part slot, -1 if the description has none.
        tool_link: URDF link of the tool frame (TCP).
        description_path: the TOML the model was loaded from.
    """

    __slots__ = (
        "name",
        "nq",
        "joint_names",
        "q_min",
        "q_max",
        "dq_max",
        "ddq_max",
        "base_in_world",
        "n_capsules",
        "capsule_names",
        "capsule_links",
        "capsule_specs",
        "capsule_radius",
        "capsule_active",
        "fixed_capsules",
        "held_capsule_index",
        "held_radius_default",
        "held_radius_max",
        "tool_link",
        "description_path",
        "_model",
        "_data",
        "_data_aux",
        "_tip_joint",
        "_joint_tool",
        "_joint_tool_h",
        "_kin",
        "_q_min_c",
        "_q_max_c",
        "_cap_joint",
        "_cap_ncols",
        "_cap_local",
        "_caps",
        "_caps_ro",
        "_oMi",
        "_oMi_aux",
        "_gather",
        "_gather_aux",
        "_J",
        "_lever",
        "_halton",
        "_reach",
        "_wrist_in_tool",
    )

    name: str
    nq: int
    joint_names: tuple[str, ...]
    q_min: FloatArray
    q_max: FloatArray
    dq_max: FloatArray
    ddq_max: FloatArray
    base_in_world: FloatArray
    n_capsules: int
    capsule_names: tuple[str, ...]
    capsule_links: tuple[str, ...]
    capsule_specs: tuple[CapsuleSpec, ...]
    capsule_radius: FloatArray
    capsule_active: NDArray[np.bool_]
    fixed_capsules: NDArray[np.bool_]
    held_capsule_index: int
    held_radius_default: float
    held_radius_max: float
    tool_link: str
    description_path: Path

    # ---------------------------------------------------------------- construction

    @classmethod
    def load(
        cls, description_toml: str | Path, name: str, base_in_world: NDArray[np.float64]
    ) -> RobotModel:
        """Load a robot description and place the robot in the cell.

        Args:
            description_toml: robot TOML (``deploy/robots/viper650.toml``); its ``urdf`` path
                is relative to the TOML file.
            name: the robot's name in the cell.
            base_in_world: (4, 4) rigid transform of the base link in the world.

        Returns:
            The model, with the configuration-dependent buffers preallocated.

        Raises:
            ConfigError: unreadable or malformed description, a capsule on an unknown link,
                URDF and TOML limits that disagree, a non-rigid base transform, a chain that
                is not six revolute joints in series.
        """
        path = Path(description_toml)
        where = str(path)
        try:
            with path.open("rb") as fh:
                doc = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(where, "robot description file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(where, f"not valid TOML: {exc}") from None
        base = _check_base(base_in_world, f"{where} (robot '{name}')")

        robot_t = _get(doc, "robot", where)
        limits_t = _get(doc, "limits", where)
        if not isinstance(robot_t, dict) or not isinstance(limits_t, dict):
            raise ConfigError(where, "[robot] and [limits] must be tables")
        urdf_rel = _get(robot_t, "urdf", where + ": [robot]")
        if not isinstance(urdf_rel, str):
            raise ConfigError(where + ": [robot].urdf", "expected a path string")
        urdf_path = (path.parent / urdf_rel).resolve()
        if not urdf_path.is_file():
            raise ConfigError(where + ": [robot].urdf", f"URDF file not found: {urdf_path}")
        try:
            model = pin.buildModelFromUrdf(str(urdf_path))
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(str(urdf_path), f"cannot parse URDF: {exc}") from None

        joints = _get(robot_t, "joints", where + ": [robot]")
        if not isinstance(joints, list) or len(joints) != _NQ:
            raise ConfigError(where + ": [robot].joints", f"expected {_NQ} joint names")
        cls._check_chain(model, joints, str(urdf_path))
        tool_link = _get(robot_t, "tool_link", where + ": [robot]")
        if not isinstance(tool_link, str) or not model.existBodyName(tool_link):
            raise ConfigError(where + ": [robot].tool_link", f"no URDF link named {tool_link!r}")

        lw = where + ": [limits]"
        q_min = np.deg2rad(_as_vec(_get(limits_t, "q_min_deg", lw), _NQ, lw + ".q_min_deg"))
        q_max = np.deg2rad(_as_vec(_get(limits_t, "q_max_deg", lw), _NQ, lw + ".q_max_deg"))
        dq_max = np.deg2rad(_as_vec(_get(limits_t, "dq_max_deg_s", lw), _NQ, lw + ".dq_max_deg_s"))
        ddq_max = np.deg2rad(
            _as_vec(_get(limits_t, "ddq_max_deg_s2", lw), _NQ, lw + ".ddq_max_deg_s2")
        )
        if np.any(q_min >= q_max):
            raise ConfigError(lw, "q_min_deg must be below q_max_deg for every joint")
        if np.any(dq_max <= 0.0) or np.any(ddq_max <= 0.0):
            raise ConfigError(lw, "speed and acceleration limits must be positive")
        for label, toml_v, urdf_v in (
            ("lower", q_min, model.lowerPositionLimit),
            ("upper", q_max, model.upperPositionLimit),
            ("velocity", dq_max, model.velocityLimit),
        ):
            bad = np.flatnonzero(np.abs(toml_v - np.asarray(urdf_v)) > _LIMIT_TOL_RAD)
            if bad.size:
                j = int(bad[0])
                raise ConfigError(
                    lw,
                    f"{joints[j]}: {label} limit {np.rad2deg(toml_v[j]):.4f} deg disagrees with "
                    f"the URDF ({np.rad2deg(urdf_v[j]):.4f} deg)",
                )

        caps_t = _get(doc, "capsules", where)
        if not isinstance(caps_t, list) or not caps_t:
            raise ConfigError(where + ": [[capsules]]", "expected at least one capsule")
        specs = [_parse_capsule(t, f"{where}: capsules[{i}]") for i, t in enumerate(caps_t)]
        held_t = doc.get("held_part")
        held_index = -1
        held_default = 0.0
        held_max = 0.0
        if held_t is not None:
            hw = where + ": [held_part]"
            held = _parse_capsule(held_t, hw)
            held_default = held.radius
            held_max_v = held_t.get("max_radius", held.radius)
            if not isinstance(held_max_v, int | float) or held_max_v < held.radius:
                raise ConfigError(hw + ".max_radius", "must be a number >= radius")
            held_max = float(held_max_v)
            held_index = len(specs)
            specs.append(held)
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise ConfigError(where + ": [[capsules]]", f"duplicate capsule name {dup!r}")
        for i, s in enumerate(specs):
            if not model.existBodyName(s.link):
                label = "[held_part]" if i == held_index else f"capsules[{i}] '{s.name}'"
                raise ConfigError(f"{where}: {label}", f"no URDF link named {s.link!r}")

        self = cls.__new__(cls)
        self.name = str(name)
        self.nq = _NQ
        self.joint_names = tuple(str(j) for j in joints)
        self.q_min = _readonly(q_min)
        self.q_max = _readonly(q_max)
        self.dq_max = _readonly(dq_max)
        self.ddq_max = _readonly(ddq_max)
        self.base_in_world = _readonly(base.copy())
        self.tool_link = tool_link
        self.description_path = path
        self.held_capsule_index = held_index
        self.held_radius_default = held_default
        self.held_radius_max = held_max
        self._build(model, base, specs)
        return self

    @staticmethod
    def _check_chain(model: Any, joints: Sequence[Any], where: str) -> None:
        if model.nq != _NQ or model.nv != _NQ or model.njoints != _NQ + 1:
            raise ConfigError(where, f"expected {_NQ} one-dof joints, got nq={model.nq}")
        for i in range(1, _NQ + 1):
            if model.names[i] != joints[i - 1]:
                raise ConfigError(
                    where, f"joint {i} is {model.names[i]!r}, the TOML lists {joints[i - 1]!r}"
                )
            if model.parents[i] != i - 1 or model.idx_vs[i] != i - 1 or model.nvs[i] != 1:
                raise ConfigError(where, "joints must form one serial chain in the listed order")
            kind = model.joints[i].shortname()
            if not kind.startswith("JointModelR") or "Unbounded" in kind:
                raise ConfigError(where, f"joint {joints[i - 1]!r} is {kind}, expected revolute")

    def _build(self, model: Any, base: FloatArray, specs: list[CapsuleSpec]) -> None:
        """Fold the base into the model, precompute capsule data, allocate buffers."""
        base_se3 = pin.SE3(base[:3, :3].copy(), base[:3, 3].copy())
        model.jointPlacements[1] = base_se3 * model.jointPlacements[1]
        for fid in range(1, len(model.frames)):
            fr = model.frames[fid]
            if fr.parentJoint == 0:
                fr.placement = base_se3 * fr.placement
                model.frames[fid] = fr
        self._model = model
        self._data = model.createData()
        self._data_aux = model.createData()
        self._tip_joint = _NQ

        n = len(specs)
        self.n_capsules = n
        self.capsule_specs = tuple(specs)
        self.capsule_names = tuple(s.name for s in specs)
        self.capsule_links = tuple(s.link for s in specs)
        cap_joint = np.empty(n, dtype=np.int64)
        cap_local = np.empty((n, 2, 3))
        for c, s in enumerate(specs):
            fr = model.frames[model.getFrameId(s.link, pin.BODY)]
            cap_joint[c] = fr.parentJoint
            cap_local[c, 0] = fr.placement.act(np.array(s.p0))
            cap_local[c, 1] = fr.placement.act(np.array(s.p1))
        self._cap_joint = _readonly(cap_joint)
        self._cap_local = _readonly(cap_local)
        self._cap_ncols = _readonly(cap_joint.copy())  # serial chain: joint j has j columns

        # joint axes in their own frames (local Jacobian angular part), at any q
        q0 = np.zeros(_NQ)
        axes = np.empty((_NQ + 1, 3))
        axes[0] = 0.0
        for j in range(1, _NQ + 1):
            Jl = pin.computeJointJacobian(model, self._data_aux, q0, j)
            axes[j] = Jl[3:, j - 1]
        placements = [model.jointPlacements[j] for j in range(_NQ + 1)]

        fixed = np.zeros(n, dtype=bool)
        for c in range(n):
            j = cap_joint[c]
            if j == 0:
                fixed[c] = True
            elif j == 1:
                on_axis = all(
                    np.linalg.norm(np.cross(axes[1], cap_local[c, e])) < _ON_AXIS_TOL_M
                    for e in range(2)
                )
                fixed[c] = on_axis
        self.fixed_capsules = _readonly(fixed)
        radius = np.array([s.radius for s in specs])
        active = np.ones(n, dtype=bool)
        if self.held_capsule_index >= 0:
            active[self.held_capsule_index] = False
        self.capsule_radius = _readonly(radius)
        self.capsule_active = _readonly(active)

        # tool frame
        tool_fr = model.frames[model.getFrameId(self.tool_link, pin.BODY)]
        if tool_fr.parentJoint != self._tip_joint:
            raise ConfigError(str(self.description_path), "tool_link must be attached to joint 6")
        self._joint_tool = tool_fr.placement.copy()
        self._joint_tool_h = _readonly(tool_fr.placement.homogeneous.copy())
        kin = np.zeros((_NQ + 1, 15))
        for j in range(1, _NQ + 1):
            kin[j - 1, :9] = model.jointPlacements[j].rotation.ravel()  # row-major
            kin[j - 1, 9:12] = model.jointPlacements[j].translation
            kin[j - 1, 12:] = axes[j]
        kin[_NQ, :9] = tool_fr.placement.rotation.ravel()
        kin[_NQ, 9:12] = tool_fr.placement.translation
        self._kin = kin
        self._q_min_c = np.array(self.q_min)
        self._q_max_c = np.array(self.q_max)

        # lever-arm bound per joint
        radius_bound = radius.copy()
        if self.held_capsule_index >= 0:
            radius_bound[self.held_capsule_index] = self.held_radius_max
        self._lever = _readonly(
            self._compute_lever(axes, placements, cap_joint, cap_local, radius_bound)
        )

        # reach test (spherical wrist only)
        self._reach, self._wrist_in_tool = self._compute_reach(axes, placements)

        # restart seeds (deterministic) and hot-path buffers / views
        self._halton = _readonly(self.q_min + _halton(64, _NQ) * (self.q_max - self.q_min))
        self._caps = np.zeros((n, 2, 3))
        caps_ro = self._caps.view()
        caps_ro.flags.writeable = False
        self._caps_ro = caps_ro
        self._J = self._data.J
        if self._J.shape != (6, _NQ):  # pragma: no cover - defensive
            raise ConfigError(str(self.description_path), "unexpected Jacobian shape")
        self._oMi, self._gather = self._placement_view(self._data)
        self._oMi_aux, self._gather_aux = self._placement_view(self._data_aux)
        self.update(np.clip(np.zeros(_NQ), self.q_min, self.q_max))

    def _placement_view(self, data: Any) -> tuple[FloatArray, Callable[[], None] | None]:
        """(njoints, 12) array of joint placements that the capsule kernel reads.

        Zero-copy view of ``data.oMi`` when verified; otherwise a buffer plus a gather
        function that copies the placements into it after each FK.
        """
        nj = self._model.njoints
        view = _se3_block_view(data, nj)
        if view is not None:
            q = 0.5 * (self.q_min + self.q_max) + 0.1
            pin.forwardKinematics(self._model, data, q)
            ok = all(
                np.array_equal(view[i, :9].reshape(3, 3, order="F"), data.oMi[i].rotation)
                and np.array_equal(view[i, 9:], data.oMi[i].translation)
                for i in range(nj)
            )
            if ok:
                return view, None
        buf = np.zeros((nj, _SE3_DOUBLES))  # pragma: no cover - fallback layout
        pairs = [  # pragma: no cover
            (
                buf[i, :9].reshape(3, 3, order="F"),
                data.oMi[i].rotation,
                buf[i, 9:],
                data.oMi[i].translation,
            )
            for i in range(nj)
        ]

        def gather() -> None:  # pragma: no cover - fallback layout
            for dst_r, src_r, dst_t, src_t in pairs:
                np.copyto(dst_r, src_r)
                np.copyto(dst_t, src_t)

        return buf, gather  # pragma: no cover

    @staticmethod
    def _compute_lever(
        axes: FloatArray,
        placements: list[Any],
        cap_joint: NDArray[np.int64],
        cap_local: FloatArray,
        radius: FloatArray,
    ) -> FloatArray:
        """Per-joint lever arm bound [m/rad] over all configurations and capsule points."""
        lever = np.zeros(_NQ)
        # offset lengths |o_{j+1} - o_j| (fixed in frame j)
        seg = np.array([np.linalg.norm(placements[j].translation) for j in range(_NQ + 1)])
        for k in range(1, _NQ + 1):
            a = axes[k]
            best = 0.0
            for c in range(cap_joint.shape[0]):
                i = int(cap_joint[c])
                if i < k:
                    continue
                if i == k:
                    d = max(float(np.linalg.norm(np.cross(a, cap_local[c, e]))) for e in range(2))
                else:
                    t_next = placements[k + 1].translation  # o_{k+1} in frame k
                    d = float(np.linalg.norm(np.cross(a, t_next)))
                    d += float(seg[k + 2 : i + 1].sum())
                    d += max(float(np.linalg.norm(cap_local[c, e])) for e in range(2))
                best = max(best, d + float(radius[c]))
            lever[k - 1] = best
        return lever

    def _compute_reach(
        self, axes: FloatArray, placements: list[Any]
    ) -> tuple[tuple[FloatArray, FloatArray, float, float, float] | None, FloatArray | None]:
        """Reach test data for a spherical wrist.

        The wrist centre w is the origin of joint 5 when it lies on the axes of joints 4 and
        6; then w is fixed in the tool frame and moves with q1..q3 only, and
        |w - o2| <= L = |t3| + |t4 + R4 t5|, where o2 (joint-2 origin) runs on a circle of
        radius rho2 at height h2 about the joint-1 axis (o1, a1 in the world).

        Returns:
            ((o1, a1, rho2, h2, L), w_in_tool), or (None, None) without a spherical wrist.
        """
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
        w_in_tool = _readonly(np.array(self._joint_tool.actInv(w_in_j6)))
        t2 = placements[2].translation
        a1_local = axes[1]
        h2 = float(a1_local @ t2)
        rho2 = float(np.linalg.norm(t2 - h2 * a1_local))
        L = float(np.linalg.norm(placements[3].translation) + np.linalg.norm(t4 + R4 @ t5))
        o1 = _readonly(np.array(placements[1].translation))
        a1 = _readonly(np.array(placements[1].rotation @ a1_local))
        return (o1, a1, rho2, h2, L), w_in_tool

    # ---------------------------------------------------------------- state

    def set_holding(self, holding: bool, part_radius: float | None = None) -> None:
        """Activate (or deactivate) the held-part capsule.

        Args:
            holding: True when a part is held between the fingers.
            part_radius: the part's capsule radius [m]; None -> the description's default.
                Must lie in (0, held_part.max_radius].

        Raises:
            ConfigError: the description has no held-part slot, or part_radius is out of range.
        """
        h = self.held_capsule_index
        if h < 0:
            raise ConfigError(str(self.description_path), "robot description has no [held_part]")
        radius = self.held_radius_default if part_radius is None else float(part_radius)
        if not (0.0 < radius <= self.held_radius_max):
            raise ConfigError(
                f"robot '{self.name}' set_holding(part_radius)",
                f"{radius!r} m is outside (0, {self.held_radius_max}] m",
            )
        self.capsule_active.flags.writeable = True
        self.capsule_radius.flags.writeable = True
        try:
            self.capsule_active[h] = bool(holding)
            if holding:
                self.capsule_radius[h] = radius
        finally:
            self.capsule_active.flags.writeable = False
            self.capsule_radius.flags.writeable = False

    @property
    def holding(self) -> bool:
        """True while the held-part capsule is active."""
        return self.held_capsule_index >= 0 and bool(self.capsule_active[self.held_capsule_index])

    @property
    def capsule_parent_joint(self) -> NDArray[np.int64]:
        """(n_capsules,) Pinocchio joint each capsule moves with (0 = base, 1..6), read-only."""
        return self._cap_joint

    @property
    def pin_model(self) -> Any:
        """The Pinocchio model (base folded into joint 1). Do not modify."""
        return self._model

    # ---------------------------------------------------------------- kinematics

    def within_limits(self, q: NDArray[np.float64], tol: float = 0.0) -> bool:
        """True when q_min - tol <= q <= q_max + tol for every joint."""
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))

    def clip(self, q: NDArray[np.float64]) -> FloatArray:
        """q clipped into the joint limits (a new array)."""
        return np.clip(np.asarray(q, dtype=np.float64), self.q_min, self.q_max)

    def tool_pose(self, q: NDArray[np.float64]) -> FloatArray:
        """Tool (TCP) pose ``tool_in_world`` (4, 4) at q. Does not touch the update() state."""
        pin.forwardKinematics(self._model, self._data_aux, np.asarray(q, dtype=np.float64))
        return self._data_aux.oMi[self._tip_joint].homogeneous @ self._joint_tool_h

    def link_pose(self, link: str, q: NDArray[np.float64]) -> FloatArray:
        """Pose (4, 4) of any URDF link in the world at q (not for the hot path).

        Raises:
            ConfigError: unknown link.
        """
        if not self._model.existBodyName(link):
            raise ConfigError(f"robot '{self.name}'", f"no URDF link named {link!r}")
        fid = self._model.getFrameId(link, pin.BODY)
        pin.forwardKinematics(self._model, self._data_aux, np.asarray(q, dtype=np.float64))
        return pin.updateFramePlacement(self._model, self._data_aux, fid).homogeneous.copy()

    def capsules(
        self, q: NDArray[np.float64], out: NDArray[np.float64] | None = None
    ) -> FloatArray:
        """World end points of all capsules at q (inactive held slot included).

        Does not touch the update() state.

        Args:
            q: (6,) joints [rad].
            out: optional (n_capsules, 2, 3) float64 C-contiguous output.

        Returns:
            (n_capsules, 2, 3) segment end points [m] (``out`` when given).
        """
        if out is None:
            out = np.empty((self.n_capsules, 2, 3))
        pin.forwardKinematics(self._model, self._data_aux, np.asarray(q, dtype=np.float64))
        if self._gather_aux is not None:  # pragma: no cover - fallback layout
            self._gather_aux()
        _capsules_kernel(self._oMi_aux, self._cap_joint, self._cap_local, out)
        return out

    def update(self, q: NDArray[np.float64]) -> None:
        """Hot path: forward kinematics, all joint Jacobians and capsule end points at q.

        Args:
            q: (6,) float64 joints [rad]; trusted (validated by the caller).
        """
        pin.computeJointJacobians(self._model, self._data, q)
        if self._gather is not None:  # pragma: no cover - fallback layout
            self._gather()
        _capsules_kernel(self._oMi, self._cap_joint, self._cap_local, self._caps)

    def capsules_cached(self) -> FloatArray:
        """(n_capsules, 2, 3) world capsule end points of the last update() (read-only view).

        The same array every call; its content changes at the next update().
        """
        return self._caps_ro

    def point_jacobian(
        self,
        capsule_index: int,
        point_world: NDArray[np.float64],
        out: NDArray[np.float64] | None = None,
    ) -> FloatArray:
        """Translational Jacobian (3, 6) of a world point rigidly attached to a capsule's link.

        Evaluated at the q of the last update(). Zero for capsules on the base link.

        Args:
            capsule_index: capsule index in [0, n_capsules).
            point_world: (3,) point [m] (e.g. the witness point of a distance query).
            out: optional (3, 6) float64 output.

        Returns:
            (3, 6) [m/rad] (``out`` when given).
        """
        if not 0 <= capsule_index < self.n_capsules:
            raise IndexError(f"capsule index {capsule_index} not in [0, {self.n_capsules})")
        if out is None:
            out = np.empty((3, _NQ))
        p = np.asarray(point_world, dtype=np.float64)
        _point_jacobian_kernel(self._J, int(self._cap_ncols[capsule_index]), p, out)
        return out

    def point_jacobians(
        self,
        capsule_idx: NDArray[np.int64],
        points: NDArray[np.float64],
        out: NDArray[np.float64],
    ) -> None:
        """Batch :meth:`point_jacobian` (hot path, no allocation).

        Args:
            capsule_idx: (m,) int64 capsule indices, each in [0, n_capsules) (not checked).
            points: (m, 3) float64 world points [m].
            out: (m, 3, 6) float64, written.
        """
        _point_jacobians_kernel(self._J, self._cap_ncols, capsule_idx, points, out)

    def point_drift_accelerations(
        self,
        capsule_idx: NDArray[np.int64],
        points: NDArray[np.float64],
        dq: NDArray[np.float64],
        out: NDArray[np.float64],
    ) -> None:
        """Drift accelerations ``J̇q̇`` [m/s²] of world points on capsule links at velocity ``dq``.

        Evaluated at the q of the last update(): the acceleration each point has when the
        joints keep their velocity (``q̈ = 0``) — how a joint-space straight line curves in
        Cartesian space. Hot path, no allocation.

        Args:
            capsule_idx: (m,) int64 capsule indices (not checked).
            points: (m, 3) float64 world points [m].
            dq: (6,) float64 joint velocities [rad/s].
            out: (m, 3) float64, written.
        """
        _point_drift_kernel(self._J, self._cap_ncols, capsule_idx, points, dq, out)

    def jacobian_world(self) -> FloatArray:
        """(6, 6) world spatial Jacobian of the last update() (read-only by convention).

        Column k is joint k's twist [v at the world origin; omega], in the world frame.
        """
        return self._J

    def max_point_speed_bound(self) -> FloatArray:
        """(6,) lever arms [m/rad]: ||dp|| <= sum_j lever[j] |dq_j| for any capsule point.

        Covers every capsule's solid (radius included, the held part at its max radius),
        for every configuration; computed once at load.
        """
        return self._lever

    # ---------------------------------------------------------------- inverse kinematics

    def ik(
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
            q_seed: (6,) start and preferred configuration [rad] (clipped into the limits).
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
            or seed_in.shape != (_NQ,)
            or not np.all(np.isfinite(T))
            or not np.all(np.isfinite(seed_in))
            or np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > 1e-6
            or np.linalg.det(T[:3, :3]) <= 0.0
            or np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9
        ):
            q_out = self.clip(seed_in) if seed_in.shape == (_NQ,) else np.zeros(_NQ)
            return IKResult(IKStatus.INVALID_INPUT, np.nan_to_num(q_out), math.inf, math.inf, 0, 0)
        seed = self.clip(seed_in)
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
            restart_seeds = rng.uniform(self.q_min, self.q_max, size=(n_restarts, _NQ))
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
                if self.within_limits(qw):  # the limits only blocked the constrained search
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

    def _errors(self, q: FloatArray, target: tuple[FloatArray, FloatArray]) -> tuple[float, float]:
        """(position error [m], rotation error [rad]) of the tool at q, with Pinocchio."""
        pin.forwardKinematics(self._model, self._data_aux, q)
        M = self._data_aux.oMi[self._tip_joint] * self._joint_tool
        pe = float(np.linalg.norm(M.translation - target[0]))
        re = float(np.linalg.norm(pin.log3(M.rotation.T @ target[1])))
        return pe, re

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
        seeds = np.ascontiguousarray(seeds, dtype=np.float64).reshape(-1, _NQ)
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
        for j in range(_NQ):
            k = round((ref[j] - q[j]) / two_pi)
            for kk in (k, k - 1, k + 1):
                v = q[j] + kk * two_pi
                if self.q_min[j] <= v <= self.q_max[j] and abs(v - ref[j]) < abs(out[j] - ref[j]):
                    out[j] = v
        return out

    def __repr__(self) -> str:
        return (
            f"RobotModel(name={self.name!r}, description={str(self.description_path)!r}, "
            f"n_capsules={self.n_capsules})"
        )
