r"""Robot model: kinematics, collision capsules, point Jacobians and inverse kinematics.

A :class:`RobotModel` wraps a Pinocchio model built from a URDF (kinematics and joint
limits) plus a TOML description (acceleration limits, collision capsules, the held-part
slot and the tool frame), e.g. ``deploy/robots/viper650.toml``. The robot base is placed in
the cell by ``base_in_world`` (4x4), which is folded into the Pinocchio model at load, so
every pose, capsule and Jacobian this module returns is in the world frame.

Kinematics
    Serial chain of ``nq`` revolute joints (``nq`` = the length of ``[robot].joints``: six for
    the Viper 650, seven for the Panda). With :math:`{}^{i-1}X_i` the constant joint
    placement and :math:`R_{a_i}(q_i)` the rotation about the joint axis,
    :math:`{}^{w}T_i(q) = {}^{w}T_{i-1}(q)\,{}^{i-1}X_i\,R_{a_i}(q_i)`, with
    :math:`{}^wT_0 = ` ``base_in_world``. The tool (TCP) pose is
    :math:`{}^wT_{tool} = {}^wT_{n_q}\,{}^{n_q}X_{tool}`.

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

    Self-collision is not computed here: capsules of adjacent links overlap at the joints by
    design (the chain has no gaps). The roadmap checks the pairs that are at least
    ``RoadmapConfig.self_collision_gap`` links apart (:func:`multiflex_core.roadmap.
    self_collision_pairs`) on every vertex and edge; the local planner computes no
    self-distance (it follows roadmap paths, and the joint limits keep the arm clear of itself
    in the cell's working poses).

Point Jacobians
    :func:`pinocchio.computeJointJacobians` gives the world spatial Jacobian
    :math:`J = [J_v; J_\omega]` (6 x nq): column :math:`k` is the twist of joint :math:`k`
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
    :mod:`multiflex_core.ik` (Levenberg–Marquardt in a numba kernel over the chain constants
    of :class:`~multiflex_core.kinematics.SerialChain`); the final errors are re-evaluated
    here with Pinocchio.

Modules
    The description TOML is read by :mod:`multiflex_core.robot_description` (the one reader,
    shared with the controller emulator); the compiled kinematics kernels live in
    :mod:`multiflex_core.kinematics`; this module builds the Pinocchio model, checks it
    against the description and owns the per-robot buffers.

Hot path
    ``update(q)`` (one :func:`pinocchio.computeJointJacobians`, which also does the forward
    kinematics, plus one numba kernel for the capsule end points), ``capsules_cached()`` and
    ``point_jacobians(...)`` allocate nothing: the kernels read Pinocchio's ``data.J`` and the
    joint placements ``data.oMi`` through zero-copy views made at load (the ``oMi`` view
    is checked against Pinocchio at load; if the memory layout is not the expected one, a
    per-joint copy into a preallocated buffer is used instead). Frame placements
    (``updateFramePlacements``) are not needed there: the frame offsets of the capsule
    links are folded into the capsule end points at load. The hot path trusts its input
    (shape (nq,), float64, finite); validate at the boundary.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from multiflex_core.errors import ConfigError
from multiflex_core.ik import IKResult, IKSolver, IKStatus, reach_data
from multiflex_core.kinematics import (
    SerialChain,
    capsules_kernel,
    point_drift_kernel,
    point_jacobian_kernel,
    point_jacobians_kernel,
)
from multiflex_core.robot_description import CapsuleSpec, read_description

__all__ = [
    "CapsuleSpec",
    "IKResult",
    "IKStatus",
    "RobotModel",
]

FloatArray = NDArray[np.float64]

_LIMIT_TOL_RAD = 1e-6  # URDF vs TOML limit agreement [rad, rad/s]
_ON_AXIS_TOL_M = 1e-9
_SE3_DOUBLES = 12  # pinocchio SE3 in memory: rotation (3x3, column-major) then translation


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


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
    """A revolute serial arm (any joint count) with its collision capsules, placed in the cell.

    Build with :meth:`load`. Arrays exposed as attributes are read-only; ``capsule_active``
    and ``capsule_radius`` change in place only through :meth:`set_holding`, so views kept by
    other components stay current.

    Threading: the hot path (``update``, ``capsules_cached``, ``point_jacobians``,
    ``point_jacobian``) owns one Pinocchio data object; ``tool_pose``, ``capsules``,
    ``link_pose`` and ``ik`` share a second one. So one thread may run the hot path while
    another plans, but two threads must not call the second group at the same time.

    Attributes:
        name: robot name in the cell (``"r1"``).
        nq: number of joints (the length of the description's ``[robot].joints``).
        joint_names: URDF joint names in q order.
        q_min, q_max: (nq,) position limits [rad].
        dq_max: (nq,) speed limits [rad/s].
        ddq_max: (nq,) acceleration limits [rad/s^2] (from the TOML).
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
        "_ik",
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
                is not the listed revolute joints in series.
        """
        path = Path(description_toml)
        where = str(path)
        desc = read_description(path)
        base = _check_base(base_in_world, f"{where} (robot '{name}')")
        urdf_path = desc.urdf
        if not urdf_path.is_file():
            raise ConfigError(where + ": [robot].urdf", f"URDF file not found: {urdf_path}")
        try:
            model = pin.buildModelFromUrdf(str(urdf_path))
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(str(urdf_path), f"cannot parse URDF: {exc}") from None

        joints = desc.joints
        nq = desc.nq
        cls._check_chain(model, joints, str(urdf_path))
        tool_link = desc.tool_link
        if not model.existBodyName(tool_link):
            raise ConfigError(where + ": [robot].tool_link", f"no URDF link named {tool_link!r}")

        lw = where + ": [limits]"
        lim = desc.limits
        q_min, q_max, dq_max, ddq_max = lim.q_min, lim.q_max, lim.dq_max, lim.ddq_max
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

        specs = list(desc.capsules)
        held_index = -1
        held_default = 0.0
        held_max = 0.0
        if desc.held_part is not None:
            held_default = desc.held_part.radius
            held_max = desc.held_max_radius
            held_index = len(specs)
            specs.append(desc.held_part)
        for i, s in enumerate(specs):
            if not model.existBodyName(s.link):
                label = "[held_part]" if i == held_index else f"capsules[{i}] '{s.name}'"
                raise ConfigError(f"{where}: {label}", f"no URDF link named {s.link!r}")

        self = cls.__new__(cls)
        self.name = str(name)
        self.nq = nq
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
        n = len(joints)
        if model.nq != n or model.nv != n or model.njoints != n + 1:
            raise ConfigError(where, f"expected {n} one-dof joints, got nq={model.nq}")
        for i in range(1, n + 1):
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
        nq = self.nq
        self._tip_joint = nq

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

        # the chain constants (joint axes in their own frames: local Jacobian angular part)
        chain = SerialChain.from_pinocchio(model)
        axes = chain.axes
        placements = [model.jointPlacements[j] for j in range(nq + 1)]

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
            raise ConfigError(
                str(self.description_path), f"tool_link must be attached to joint {nq}"
            )
        self._joint_tool = tool_fr.placement.copy()
        self._joint_tool_h = _readonly(tool_fr.placement.homogeneous.copy())
        kin = chain.packed(tool_fr.placement.rotation, tool_fr.placement.translation)

        # lever-arm bound per joint
        radius_bound = radius.copy()
        if self.held_capsule_index >= 0:
            radius_bound[self.held_capsule_index] = self.held_radius_max
        self._lever = _readonly(
            self._compute_lever(axes, placements, cap_joint, cap_local, radius_bound)
        )

        # inverse kinematics (reach test: six-axis spherical wrists only)
        reach, wrist_in_tool = reach_data(axes, placements, self._joint_tool)
        self._ik = IKSolver(kin, self.q_min, self.q_max, reach, wrist_in_tool, self._errors)

        # hot-path buffers / views
        self._caps = np.zeros((n, 2, 3))
        caps_ro = self._caps.view()
        caps_ro.flags.writeable = False
        self._caps_ro = caps_ro
        self._J = self._data.J
        if self._J.shape != (6, nq):  # pragma: no cover - defensive
            raise ConfigError(str(self.description_path), "unexpected Jacobian shape")
        self._oMi, self._gather = self._placement_view(self._data)
        self._oMi_aux, self._gather_aux = self._placement_view(self._data_aux)
        self.update(np.clip(np.zeros(nq), self.q_min, self.q_max))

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
        nq = axes.shape[0] - 1
        lever = np.zeros(nq)
        # offset lengths |o_{j+1} - o_j| (fixed in frame j)
        seg = np.array([np.linalg.norm(placements[j].translation) for j in range(nq + 1)])
        for k in range(1, nq + 1):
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
        """(n_capsules,) Pinocchio joint each capsule moves with (0 = base, 1..nq), read-only."""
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
        T: FloatArray = self._data_aux.oMi[self._tip_joint].homogeneous @ self._joint_tool_h
        return T

    def link_pose(self, link: str, q: NDArray[np.float64]) -> FloatArray:
        """Pose (4, 4) of any URDF link in the world at q (not for the hot path).

        Raises:
            ConfigError: unknown link.
        """
        if not self._model.existBodyName(link):
            raise ConfigError(f"robot '{self.name}'", f"no URDF link named {link!r}")
        fid = self._model.getFrameId(link, pin.BODY)
        pin.forwardKinematics(self._model, self._data_aux, np.asarray(q, dtype=np.float64))
        T: FloatArray = pin.updateFramePlacement(self._model, self._data_aux, fid).homogeneous.copy()
        return T

    def capsules(
        self, q: NDArray[np.float64], out: NDArray[np.float64] | None = None
    ) -> FloatArray:
        """World end points of all capsules at q (inactive held slot included).

        Does not touch the update() state.

        Args:
            q: (nq,) joints [rad].
            out: optional (n_capsules, 2, 3) float64 C-contiguous output.

        Returns:
            (n_capsules, 2, 3) segment end points [m] (``out`` when given).
        """
        if out is None:
            out = np.empty((self.n_capsules, 2, 3))
        pin.forwardKinematics(self._model, self._data_aux, np.asarray(q, dtype=np.float64))
        if self._gather_aux is not None:  # pragma: no cover - fallback layout
            self._gather_aux()
        capsules_kernel(self._oMi_aux, self._cap_joint, self._cap_local, out)
        return out

    def update(self, q: NDArray[np.float64]) -> None:
        """Hot path: forward kinematics, all joint Jacobians and capsule end points at q.

        Args:
            q: (nq,) float64 joints [rad]; trusted (validated by the caller).
        """
        pin.computeJointJacobians(self._model, self._data, q)
        if self._gather is not None:  # pragma: no cover - fallback layout
            self._gather()
        capsules_kernel(self._oMi, self._cap_joint, self._cap_local, self._caps)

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
        """Translational Jacobian (3, nq) of a world point rigidly attached to a capsule's link.

        Evaluated at the q of the last update(). Zero for capsules on the base link.

        Args:
            capsule_index: capsule index in [0, n_capsules).
            point_world: (3,) point [m] (e.g. the witness point of a distance query).
            out: optional (3, nq) float64 output.

        Returns:
            (3, nq) [m/rad] (``out`` when given).
        """
        if not 0 <= capsule_index < self.n_capsules:
            raise IndexError(f"capsule index {capsule_index} not in [0, {self.n_capsules})")
        if out is None:
            out = np.empty((3, self.nq))
        p = np.asarray(point_world, dtype=np.float64)
        point_jacobian_kernel(self._J, int(self._cap_ncols[capsule_index]), p, out)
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
            out: (m, 3, nq) float64, written.
        """
        point_jacobians_kernel(self._J, self._cap_ncols, capsule_idx, points, out)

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
            dq: (nq,) float64 joint velocities [rad/s].
            out: (m, 3) float64, written.
        """
        point_drift_kernel(self._J, self._cap_ncols, capsule_idx, points, dq, out)

    def jacobian_world(self) -> FloatArray:
        """(6, nq) world spatial Jacobian of the last update() (read-only by convention).

        Column k is joint k's twist [v at the world origin; omega], in the world frame.
        """
        J: FloatArray = self._J
        return J

    def max_point_speed_bound(self) -> FloatArray:
        """(nq,) lever arms [m/rad]: ||dp|| <= sum_j lever[j] |dq_j| for any capsule point.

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

        See :meth:`multiflex_core.ik.IKSolver.solve` (the arguments are passed on as they are).

        Returns:
            IKResult; never raises for unreachable goals or bad input.
        """
        return self._ik.solve(
            tool_in_world_target,
            q_seed,
            rng=rng,
            n_restarts=n_restarts,
            max_solutions=max_solutions,
            max_iterations=max_iterations,
            position_tol_m=position_tol_m,
            rotation_tol_rad=rotation_tol_rad,
            rotation_weight_m=rotation_weight_m,
            n_unconstrained_probes=n_unconstrained_probes,
        )

    def _errors(self, q: FloatArray, target: tuple[FloatArray, FloatArray]) -> tuple[float, float]:
        """(position error [m], rotation error [rad]) of the tool at q, with Pinocchio."""
        pin.forwardKinematics(self._model, self._data_aux, q)
        M = self._data_aux.oMi[self._tip_joint] * self._joint_tool
        pe = float(np.linalg.norm(M.translation - target[0]))
        re = float(np.linalg.norm(pin.log3(M.rotation.T @ target[1])))
        return pe, re

    def __repr__(self) -> str:
        return (
            f"RobotModel(name={self.name!r}, description={str(self.description_path)!r}, "
            f"n_capsules={self.n_capsules})"
        )
