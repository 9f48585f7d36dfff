r"""Kinematics kernels of a revolute serial chain: the one home of the compiled FK code.

Pinocchio is the reference model (:class:`multiflex_core.robot.RobotModel` builds it from the
URDF and folds the base placement into joint 1); the numba kernels here evaluate the same chain
where Python's per-call cost matters, and are tested against Pinocchio:

* the hot path of the local planner: capsule end points from Pinocchio's joint placements
  (:func:`capsules_kernel`), point Jacobians from its spatial Jacobian
  (:func:`point_jacobians_kernel`, :func:`point_jacobian_kernel`) and point drift
  accelerations (:func:`point_drift_kernel`);
* the chain itself, from the constants :class:`SerialChain` extracts from a Pinocchio model
  once: the tool pose with the world joint axes and origins for the inverse kinematics
  (:func:`fk_tool_kernel`), and the capsule end points of many configurations for the
  voxel rasterizer and the roadmap (:func:`batch_capsules_kernel`).

Chain: :math:`{}^{w}T_j(q) = {}^{w}T_{j-1}(q)\,X_j\,\mathrm{Rot}(a_j, q_j)`,
:math:`{}^wT_0 = I` (the base is folded into :math:`X_1`), joint axis :math:`a_j` in the joint
frame, :math:`j = 1..n_q`; the tool is :math:`{}^wT_{n_q} X_{tool}`. Every kernel takes
:math:`n_q` from its arrays' shapes, so one compiled kernel serves arms of any joint count.

The two chain kernels evaluate :math:`\mathrm{Rot}(a, q)` with two algebraically equal
Rodrigues forms (``I + s[a]x + (1-c)[a]x^2`` in :func:`fk_tool_kernel`, ``c I + (1-c) a a^T +
s [a]x`` in :func:`batch_capsules_kernel`). They differ in the last bits; each is kept as it
was when they lived in ``robot.py`` and ``voxels.py`` so that the planner's numbers (IK
solutions, voxel sets) stay bit-identical. All kernels are ``fastmath=False``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "SerialChain",
    "batch_capsules_kernel",
    "capsules_kernel",
    "fk_tool_kernel",
    "point_drift_kernel",
    "point_jacobian_kernel",
    "point_jacobians_kernel",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SerialChain:
    """Constants of a revolute serial chain, extracted once from a Pinocchio model.

    Attributes:
        nq: number of joints.
        X_R: (nq + 1, 3, 3) joint placement rotations in the parent frame (row 0 = identity).
        X_t: (nq + 1, 3) joint placement translations [m] (row 0 = 0).
        axes: (nq + 1, 3) unit joint axes in the joint frames (row 0 = 0).
    """

    nq: int
    X_R: FloatArray
    X_t: FloatArray
    axes: FloatArray

    @classmethod
    def from_pinocchio(cls, model: Any, *, strict: bool = False) -> SerialChain:
        """Extract the chain of a Pinocchio model of ``nq`` one-dof joints in series.

        Args:
            model: a ``pinocchio.Model`` (the base folded into joint 1).
            strict: also require each joint to be a pure rotation through its frame origin
                and the joints to be in q order (raises ValueError otherwise).
        """
        import pinocchio as pin

        nq = int(model.nq)
        if strict and (model.njoints != nq + 1 or model.nv != nq):
            raise ValueError("not a plain serial chain")
        nj = nq + 1
        data = model.createData()
        q0 = np.zeros(nq)
        if strict:
            pin.forwardKinematics(model, data, q0)
        X_R = np.zeros((nj, 3, 3))
        X_t = np.zeros((nj, 3))
        axes = np.zeros((nj, 3))
        X_R[0] = np.eye(3)
        for j in range(1, nj):
            if strict:
                if model.joints[j].nq != 1 or model.joints[j].idx_q != j - 1:
                    raise ValueError("not a revolute chain in q order")
                if model.parents[j] != j - 1:
                    raise ValueError("not a serial chain")
            X_R[j] = model.jointPlacements[j].rotation
            X_t[j] = model.jointPlacements[j].translation
            J = pin.computeJointJacobian(model, data, q0, j)  # local frame of joint j
            w = J[3:, j - 1]
            if strict:
                v = J[:3, j - 1]
                if np.linalg.norm(v) > 1e-12 or abs(np.linalg.norm(w) - 1.0) > 1e-9:
                    raise ValueError("not a revolute joint through its frame origin")
            axes[j] = w
        return cls(nq, X_R, X_t, axes)

    def packed(self, tool_R: FloatArray, tool_t: FloatArray) -> FloatArray:
        """(nq + 1, 15) packed rows for :func:`fk_tool_kernel`.

        Rows 0..nq-1 are the joints 1..nq ``[R (3x3, row-major) | t (3) | axis (3)]``; row nq
        is the tool placement in the last joint's frame ``[R | t | 0]``.
        """
        n = self.nq
        kin = np.zeros((n + 1, 15))
        for j in range(1, n + 1):
            kin[j - 1, :9] = self.X_R[j].ravel()
            kin[j - 1, 9:12] = self.X_t[j]
            kin[j - 1, 12:] = self.axes[j]
        kin[n, :9] = np.asarray(tool_R).ravel()
        kin[n, 9:12] = tool_t
        return kin


# --------------------------------------------------------------------------------------------
# hot path: read Pinocchio's placements and Jacobian
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, fastmath=False)
def capsules_kernel(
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
def point_jacobians_kernel(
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
def point_drift_kernel(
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
        J, ncols, capsule_idx, points: as :func:`point_jacobians_kernel`.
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
def point_jacobian_kernel(
    J: FloatArray, nc: int, point: FloatArray, out: FloatArray
) -> None:  # pragma: no cover - compiled
    """Single-point version of :func:`point_jacobians_kernel`; out (3, nv)."""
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
# the chain from its constants
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def fk_tool_kernel(
    q: FloatArray, kin: FloatArray, Z: FloatArray, O: FloatArray, R: FloatArray, p: FloatArray
) -> None:  # pragma: no cover - compiled
    """Forward kinematics of the serial chain (the same model as Pinocchio's), for the IK.

    T_i = T_{i-1} X_i Rot(a_i, q_i) with T_0 = I (the base is folded into X_1). ``kin``:
    (nq + 1, 15) from :meth:`SerialChain.packed`. Writes the world joint axes Z (nq, 3),
    joint origins O (nq, 3), tool rotation R (3, 3), position p (3,).
    """
    r00, r01, r02 = 1.0, 0.0, 0.0
    r10, r11, r12 = 0.0, 1.0, 0.0
    r20, r21, r22 = 0.0, 0.0, 1.0
    px, py, pz = 0.0, 0.0, 0.0
    n = kin.shape[0] - 1
    for i in range(n):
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
    k = kin[n]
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
def batch_capsules_kernel(
    Q: NDArray[np.float64],
    X_R: NDArray[np.float64],
    X_t: NDArray[np.float64],
    axes: NDArray[np.float64],
    cap_joint: NDArray[np.int64],
    cap_local: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """World capsule end points for many configurations of a revolute serial chain.

    ``T_j = T_{j-1} · X_j · Rot(axis_j, q_j)``, ``T_0 = I``; capsule points ``T_{j(c)} p``.
    """
    nj = X_R.shape[0]
    R = np.empty((nj, 3, 3))
    t = np.empty((nj, 3))
    M = np.empty((3, 3))
    for s in range(Q.shape[0]):
        for a in range(3):
            for b in range(3):
                R[0, a, b] = 1.0 if a == b else 0.0
            t[0, a] = 0.0
        for j in range(1, nj):
            # parent · X_j
            for a in range(3):
                t[j, a] = t[j - 1, a]
                for b in range(3):
                    t[j, a] += R[j - 1, a, b] * X_t[j, b]
                    acc = 0.0
                    for k in range(3):
                        acc += R[j - 1, a, k] * X_R[j, k, b]
                    M[a, b] = acc
            # · Rot(axis, q)  (Rodrigues)
            x = axes[j, 0]
            y = axes[j, 1]
            z = axes[j, 2]
            c = math.cos(Q[s, j - 1])
            sn = math.sin(Q[s, j - 1])
            C = 1.0 - c
            r00 = c + x * x * C
            r01 = x * y * C - z * sn
            r02 = x * z * C + y * sn
            r10 = y * x * C + z * sn
            r11 = c + y * y * C
            r12 = y * z * C - x * sn
            r20 = z * x * C - y * sn
            r21 = z * y * C + x * sn
            r22 = c + z * z * C
            for a in range(3):
                m0 = M[a, 0]
                m1 = M[a, 1]
                m2 = M[a, 2]
                R[j, a, 0] = m0 * r00 + m1 * r10 + m2 * r20
                R[j, a, 1] = m0 * r01 + m1 * r11 + m2 * r21
                R[j, a, 2] = m0 * r02 + m1 * r12 + m2 * r22
        for ci in range(cap_joint.shape[0]):
            j = cap_joint[ci]
            for e in range(2):
                for a in range(3):
                    acc = t[j, a]
                    for b in range(3):
                        acc += R[j, a, b] * cap_local[ci, e, b]
                    out[s, ci, e, a] = acc
