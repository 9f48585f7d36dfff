"""The Global Planner's collision checking: static clearance of roadmap vertices and edges.

Split out of :mod:`multiflex_core.roadmap` (which builds, invalidates and searches the graph):
the obstacle set a robot's roadmap is checked against (:func:`merge_obstacles`,
:func:`fixed_capsules_of`), the self-collision pairs (:func:`self_collision_pairs`), the
numba clearance kernel (:func:`clearance_kernel`: per configuration, the minimum signed
distance of the moving capsules to the statics, the other robots' fixed capsules and the
self pairs) and :class:`_Collision`, the certified-clearance context the build and the online
local-edge checks use (the Lipschitz bisection of the roadmap module docstring, step 3).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numba
import numpy as np
from numpy.typing import NDArray

from .geometry import (
    StaticObstacles,
    all_pairs_capsule_capsule_kernel,
    all_pairs_capsule_static_kernel,
    capsule_capsule,
)
from .voxels import OccupancyIndex, Sweeper, VoxelGrid

if TYPE_CHECKING:  # pragma: no cover
    from .robot import RobotModel

__all__ = [
    "certify_segment",
    "clearance_kernel",
    "fixed_capsules_of",
    "merge_obstacles",
    "self_collision_pairs",
]

_NO_N = np.empty((0, 0, 3))  # "no normals wanted" for the geometry kernels


# --------------------------------------------------------------------------- helpers


def merge_obstacles(
    statics: StaticObstacles,
    capsules: NDArray[np.float64] | None = None,
    radii: NDArray[np.float64] | None = None,
    names: Sequence[str] | None = None,
) -> StaticObstacles:
    """Static obstacles plus extra static capsules (e.g. the other robots' fixed parts).

    Args:
        statics: the cell's static obstacles.
        capsules: (m, 2, 3) extra capsules [m] (None: none).
        radii: (m,) their radii [m].
        names: their names (default ``fixed_0``…).
    """
    if capsules is None or np.asarray(capsules).size == 0:
        return statics
    c = np.asarray(capsules, dtype=np.float64).reshape(-1, 2, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    nm = list(names) if names is not None else [f"fixed_{i}" for i in range(c.shape[0])]
    ns = statics.n_capsules
    return StaticObstacles(
        capsule_a=np.concatenate([statics.capsule_a, c[:, 0]]),
        capsule_b=np.concatenate([statics.capsule_b, c[:, 1]]),
        capsule_r=np.concatenate([statics.capsule_r, r]),
        box_center=statics.box_center,
        box_rot=statics.box_rot,
        box_half=statics.box_half,
        names=tuple(statics.names[:ns]) + tuple(nm) + tuple(statics.names[ns:]),
    )


def fixed_capsules_of(
    robots: Sequence[RobotModel],
) -> tuple[NDArray[np.float64], NDArray[np.float64], list[str]]:
    """The fixed (never moving) capsules of some robots, in world: (caps, radii, names)."""
    caps, radii, names = [], [], []
    for rb in robots:
        fixed = np.asarray(rb.fixed_capsules, dtype=bool)
        if not fixed.any():
            continue
        q0 = 0.5 * (np.asarray(rb.q_min) + np.asarray(rb.q_max))
        c = np.asarray(rb.capsules(q0))[fixed]
        caps.append(c)
        radii.append(np.asarray(rb.capsule_radius)[fixed])
        names += [f"{rb.name}.{n}" for n, f in zip(rb.capsule_names, fixed, strict=True) if f]
    if not caps:
        return np.zeros((0, 2, 3)), np.zeros(0), []
    return np.concatenate(caps), np.concatenate(radii), names


def _held_part_radius(robot: RobotModel, i: int) -> float:
    """Largest radius capsule ``i`` can take (the held-part slot may grow to its max radius)."""
    r = float(np.asarray(robot.capsule_radius)[i])
    if int(getattr(robot, "held_capsule_index", -1)) == i:
        v = getattr(robot, "held_radius_max", None)
        if isinstance(v, int | float) and math.isfinite(float(v)):
            return max(r, float(v))
    return r


def _capsule_chain_index(robot: RobotModel) -> NDArray[np.int64]:
    """Index along the kinematic chain (parent joint id) of each capsule's link."""
    model = getattr(robot, "pin_model", None)
    links = getattr(robot, "capsule_links", None)
    if model is not None and links is not None:
        out = []
        for link in links:
            fid = model.getFrameId(link)
            out.append(int(model.frames[fid].parentJoint))
        return np.asarray(out, dtype=np.int64)
    if links is not None:  # order of first appearance of the links (the description's order)
        order: dict[str, int] = {}
        for link in links:
            order.setdefault(link, len(order))
        return np.asarray([order[link] for link in links], dtype=np.int64)
    return np.arange(int(robot.n_capsules), dtype=np.int64)


def self_collision_pairs(robot: RobotModel, min_gap: int) -> NDArray[np.int64]:
    """Capsule pairs checked for self-collision: moving, active, ``min_gap`` links apart or more.

    Pairs of capsules closer than that overlap at the joints by design. A pair already
    touching at the mid-range configuration is left out too (the description chose it so).

    Returns:
        (P, 2) int64 capsule index pairs.
    """
    if min_gap <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    chain = _capsule_chain_index(robot)
    fixed = np.asarray(robot.fixed_capsules, dtype=bool)
    active = np.asarray(robot.capsule_active, dtype=bool)
    n = int(robot.n_capsules)
    pairs = [
        (i, j)
        for i in range(n)
        for j in range(i + 1, n)
        if active[i]
        and active[j]
        and not (fixed[i] and fixed[j])
        and abs(int(chain[i]) - int(chain[j])) >= min_gap
    ]
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    P = np.asarray(pairs, dtype=np.int64)
    q_mid = 0.5 * (np.asarray(robot.q_min) + np.asarray(robot.q_max))
    caps = np.asarray(robot.capsules(q_mid))
    r = np.asarray(robot.capsule_radius)
    d = capsule_capsule(
        caps[P[:, 0], 0],
        caps[P[:, 0], 1],
        r[P[:, 0]],
        caps[P[:, 1], 0],
        caps[P[:, 1], 1],
        r[P[:, 1]],
    )[0]
    return P[d > 0.0]


@numba.njit(cache=True)
def _clearance_kernel(
    caps: NDArray[np.float64],
    sel_idx: NDArray[np.int64],
    radii: NDArray[np.float64],
    margin: float,
    cap_a: NDArray[np.float64],
    cap_b: NDArray[np.float64],
    cap_r: NDArray[np.float64],
    box_c: NDArray[np.float64],
    box_R: NDArray[np.float64],
    box_h: NDArray[np.float64],
    pairs: NDArray[np.int64],
    r_all: NDArray[np.float64],
    cap_value: float,
    out: NDArray[np.float64],
    d11: NDArray[np.float64],
    pa11: NDArray[np.float64],
    pb11: NDArray[np.float64],
    no_n: NDArray[np.float64],
) -> None:
    """``out[s] = min(min_static(d) - margin, min_self(d) / 2)`` for each sample ``s``.

    Pairs whose cheap lower bound (bounding sphere of the robot capsule against the static
    capsule's bounding sphere, or the exact point-box distance) already gives a clearance of
    at least ``cap_value`` use that bound; the others get the exact signed distance from
    :mod:`multiflex_core.geometry`'s kernels. The result is a lower bound of the exact
    clearance and exact wherever it is below ``cap_value``.
    """
    S = caps.shape[0]
    ns = cap_r.shape[0]
    nb = box_h.shape[0]
    for s in range(S):
        best = np.inf
        for c in range(sel_idx.size):
            ci = sel_idx[c]
            r = radii[c]
            ax = caps[s, ci, 0, 0]
            ay = caps[s, ci, 0, 1]
            az = caps[s, ci, 0, 2]
            bx = caps[s, ci, 1, 0]
            by = caps[s, ci, 1, 1]
            bz = caps[s, ci, 1, 2]
            mx = 0.5 * (ax + bx)
            my = 0.5 * (ay + by)
            mz = 0.5 * (az + bz)
            rho = 0.5 * math.sqrt((bx - ax) ** 2 + (by - ay) ** 2 + (bz - az) ** 2) + r
            A1 = caps[s, ci : ci + 1]
            ra1 = radii[c : c + 1]
            for j in range(ns):
                cx = 0.5 * (cap_a[j, 0] + cap_b[j, 0])
                cy = 0.5 * (cap_a[j, 1] + cap_b[j, 1])
                cz = 0.5 * (cap_a[j, 2] + cap_b[j, 2])
                hl = 0.5 * math.sqrt(
                    (cap_b[j, 0] - cap_a[j, 0]) ** 2
                    + (cap_b[j, 1] - cap_a[j, 1]) ** 2
                    + (cap_b[j, 2] - cap_a[j, 2]) ** 2
                )
                lb = (
                    math.sqrt((mx - cx) ** 2 + (my - cy) ** 2 + (mz - cz) ** 2)
                    - rho
                    - hl
                    - cap_r[j]
                )
                v = lb - margin
                if v < cap_value and (v < best or cap_value == np.inf):
                    all_pairs_capsule_static_kernel(
                        A1, ra1, cap_a[j : j + 1], cap_b[j : j + 1], cap_r[j : j + 1],
                        box_c[0:0], box_R[0:0], box_h[0:0], d11, pa11, pb11, no_n,
                    )  # fmt: skip
                    v = d11[0, 0] - margin
                if v < best:
                    best = v
            for j in range(nb):
                # exact distance of the capsule's bounding-sphere centre to the box
                px = mx - box_c[j, 0]
                py = my - box_c[j, 1]
                pz = mz - box_c[j, 2]
                acc = 0.0
                for k in range(3):
                    u = px * box_R[j, 0, k] + py * box_R[j, 1, k] + pz * box_R[j, 2, k]
                    e = abs(u) - box_h[j, k]
                    if e > 0.0:
                        acc += e * e
                lb = math.sqrt(acc) - rho
                v = lb - margin
                if v < cap_value and (v < best or cap_value == np.inf):
                    all_pairs_capsule_static_kernel(
                        A1, ra1, cap_a[0:0], cap_b[0:0], cap_r[0:0],
                        box_c[j : j + 1], box_R[j : j + 1], box_h[j : j + 1], d11, pa11, pb11, no_n,
                    )  # fmt: skip
                    v = d11[0, 0] - margin
                if v < best:
                    best = v
        for p in range(pairs.shape[0]):
            i = pairs[p, 0]
            j = pairs[p, 1]
            lb = (
                math.sqrt(
                    (
                        0.5
                        * (
                            caps[s, i, 0, 0]
                            + caps[s, i, 1, 0]
                            - caps[s, j, 0, 0]
                            - caps[s, j, 1, 0]
                        )
                    )
                    ** 2
                    + (
                        0.5
                        * (
                            caps[s, i, 0, 1]
                            + caps[s, i, 1, 1]
                            - caps[s, j, 0, 1]
                            - caps[s, j, 1, 1]
                        )
                    )
                    ** 2
                    + (
                        0.5
                        * (
                            caps[s, i, 0, 2]
                            + caps[s, i, 1, 2]
                            - caps[s, j, 0, 2]
                            - caps[s, j, 1, 2]
                        )
                    )
                    ** 2
                )
                - 0.5
                * math.sqrt(
                    (caps[s, i, 1, 0] - caps[s, i, 0, 0]) ** 2
                    + (caps[s, i, 1, 1] - caps[s, i, 0, 1]) ** 2
                    + (caps[s, i, 1, 2] - caps[s, i, 0, 2]) ** 2
                )
                - 0.5
                * math.sqrt(
                    (caps[s, j, 1, 0] - caps[s, j, 0, 0]) ** 2
                    + (caps[s, j, 1, 1] - caps[s, j, 0, 1]) ** 2
                    + (caps[s, j, 1, 2] - caps[s, j, 0, 2]) ** 2
                )
                - r_all[i]
                - r_all[j]
            )
            v = 0.5 * lb
            if v < cap_value and (v < best or cap_value == np.inf):
                all_pairs_capsule_capsule_kernel(
                    caps[s, i : i + 1],
                    r_all[i : i + 1],
                    caps[s, j : j + 1],
                    r_all[j : j + 1],
                    d11,
                    pa11,
                    pb11,
                    no_n,
                )
                v = 0.5 * d11[0, 0]
            if v < best:
                best = v
        out[s] = best


clearance_kernel = _clearance_kernel
"""The clearance kernel of the roadmap's checks, public for checkers that must agree with
them exactly (the motion bench's :class:`services.bench.motion.ExactChecker`)."""


# --------------------------------------------------------------------------- collision context


class _Collision:
    """Capsule selections, clearances and segment checks for one robot (internal).

    The *clearance* of a configuration for a capsule selection and margin ``m`` is
    ``C = min(D_static - m, D_self / 2)`` (``D_self``: minimum distance over the
    self-collision pairs). Both terms change by at most the point displacement bound, so
    ``C`` is 1-Lipschitz in it and the interval certificate of :meth:`certify` applies.
    """

    def __init__(
        self,
        robot: RobotModel,
        grid: VoxelGrid,
        obstacles: StaticObstacles,
        step: float,
        self_pairs: NDArray[np.int64],
    ) -> None:
        self.robot = robot
        self.grid = grid
        self.obstacles = obstacles
        self.step = float(step)
        self.lever = np.ascontiguousarray(robot.max_point_speed_bound(), dtype=np.float64)
        self.n_caps = int(robot.n_capsules)
        self.sweeper = Sweeper(grid, robot, step)
        self.ras = self.sweeper.ras
        self.fk_evals = 0
        self.self_pairs = np.ascontiguousarray(
            np.asarray(self_pairs, dtype=np.int64).reshape(-1, 2)
        )
        self._no_pairs = np.zeros((0, 2), dtype=np.int64)
        self._d11 = np.empty((1, 1))
        self._pa11 = np.empty((1, 1, 3))
        self._pb11 = np.empty((1, 1, 3))
        fixed = np.asarray(robot.fixed_capsules, dtype=bool)
        active = np.asarray(robot.capsule_active, dtype=bool)
        self.fixed = fixed
        # build-time selections
        # the held-part slot is "optional": its clearance is stored separately, so a roadmap
        # serves the robot with and without a part (independent of the holding state now)
        held = int(getattr(robot, "held_capsule_index", -1))
        if 0 <= held < self.n_caps:
            optional = np.zeros(self.n_caps, dtype=bool)
            optional[held] = True
        else:
            optional = ~active
        self.build_optional = optional & ~fixed
        self.build_active = active & ~fixed & ~optional  # must clear the statics
        self.vox_sel = ~fixed  # voxel maps: every moving capsule, held part at max radius
        radii = np.asarray(robot.capsule_radius, dtype=np.float64)
        self.r_all = radii  # a live view: set_holding() updates it in place
        self.max_radii = np.array(
            [
                _held_part_radius(robot, i) if self.build_optional[i] else radii[i]
                for i in range(self.n_caps)
            ]
        )
        self.vox_radii = self.max_radii[self.vox_sel]

    # ---- kinematics
    def fk(self, Q: NDArray[np.float64]) -> NDArray[np.float64]:
        """(S, n_caps, 2, 3) capsules for configurations (S, nq)."""
        self.fk_evals += Q.shape[0]
        return self.sweeper.fk(Q)

    # ---- clearance
    def clearance(
        self,
        caps: NDArray[np.float64],
        sel: NDArray[np.bool_],
        margin: float,
        radii: NDArray[np.float64] | None = None,
        with_self: bool = True,
        exact: bool = False,
    ) -> NDArray[np.float64]:
        """(S,) clearance ``min(D_static - margin, D_self / 2)`` of the selected capsules.

        Values at or above ``step`` may be lower bounds (enough for the certificate) unless
        ``exact``.
        """
        S = caps.shape[0]
        sel_idx = np.flatnonzero(sel).astype(np.int64)
        r = self.r_all[sel_idx] if radii is None else np.ascontiguousarray(radii, dtype=np.float64)
        out = np.empty(S)
        o = self.obstacles
        _clearance_kernel(
            np.ascontiguousarray(caps), sel_idx, r, float(margin),
            o.capsule_a, o.capsule_b, o.capsule_r, o.box_center, o.box_rot, o.box_half,
            self.self_pairs if with_self else self._no_pairs, self.r_all,
            np.inf if exact else self.step, out, self._d11, self._pa11, self._pb11, _NO_N,
        )  # fmt: skip
        return out

    def certify(
        self,
        qa: NDArray[np.float64],
        qb: NDArray[np.float64],
        t: NDArray[np.float64],
        C: NDArray[np.float64],
        disp: float,
        clear: Callable[[NDArray[np.float64]], NDArray[np.float64]],
        max_refine: int,
    ) -> bool:
        """:func:`certify_segment` with ``clear`` applied to this robot's capsules.

        Args:
            qa, qb: segment ends; t: (S,) sorted sample parameters incl. 0 and 1; C: clearances.
            disp: displacement bound of the whole segment [m].
            clear: clearance of a batch of capsule sets (same selection as C).
            max_refine: bisection depth.
        """
        return certify_segment(qa, qb, t, C, disp, lambda Q: clear(self.fk(Q)), max_refine)

    # ---- online (current holding state)
    def online_sel(self) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        sel = np.asarray(self.robot.capsule_active, dtype=bool) & ~self.fixed
        return sel, np.asarray(self.robot.capsule_radius, dtype=np.float64)[sel]

    def config_check(
        self, q: NDArray[np.float64], margin: float, mask: OccupancyIndex | None
    ) -> str:
        """'' if q is free, else a reason."""
        sel, radii = self.online_sel()
        caps = self.fk(q[None])
        c_static = float(self.clearance(caps, sel, margin, with_self=False, exact=True)[0])
        if c_static <= 0.0:
            return f"is {c_static + margin:.4f} m from a static obstacle (needs > {margin:.4f} m)"
        if float(self.clearance(caps, sel, margin)[0]) <= 0.0:
            return "is in self-collision"
        if mask is not None and self.ras.hits(caps[0, sel], radii, mask):
            return "overlaps occupied voxels"
        return ""

    def segment_free(
        self,
        qa: NDArray[np.float64],
        qb: NDArray[np.float64],
        margin: float,
        mask: OccupancyIndex | None,
        max_refine: int,
    ) -> bool:
        """Straight joint segment free of statics and self-collision (certified) and of the
        occupied voxels (swept volume, early exit)."""
        sel, radii = self.online_sel()
        n, d = self.sweeper.segment_count(qa, qb, sel)
        disp = float(d[sel].max()) if sel.any() else 0.0
        t = np.arange(n + 1, dtype=np.float64) / n
        caps = self.fk(qa + t[:, None] * (qb - qa))
        if mask is not None:  # the occupancy test first: cheap, and what usually fails
            sc, sr = self.sweeper.segment_capsules(
                caps, d, sel, np.asarray(self.robot.capsule_radius)
            )
            if self.ras.hits(sc, sr, mask):
                return False
        C = self.clearance(caps, sel, margin)
        if np.any(C <= 0.0):
            return False
        return self.certify(
            qa, qb, t, C, disp, lambda cp: self.clearance(cp, sel, margin), max_refine
        )


def certify_segment(
    qa: NDArray[np.float64],
    qb: NDArray[np.float64],
    t: NDArray[np.float64],
    C: NDArray[np.float64],
    disp: float,
    clearance_of_q: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    max_refine: int,
) -> bool:
    """Certify ``C(t) > 0`` on the whole joint segment qa → qb from samples (t, C).

    The clearance is 1-Lipschitz in the point displacement (module docstring of
    :mod:`multiflex_core.roadmap`, step 3): between samples with displacement bound δ_i it
    stays above ``(C_i + C_{i+1} − δ_i) / 2``; an interval whose bound is not positive is
    bisected, every failing interval one level at a time (one batched clearance call each),
    up to ``max_refine`` levels. The roadmap build and the motion bench share this rule.

    Args:
        qa, qb: segment ends (nq,); t: (S,) sorted sample parameters incl. 0 and 1;
            C: (S,) clearances at them [m].
        disp: displacement bound of the whole segment [m].
        clearance_of_q: (K, nq) configurations → (K,) clearances [m].
        max_refine: bisection depth.
    """
    if np.any(C <= 0.0):
        return False
    c0 = C[:-1]
    c1 = C[1:]
    t0 = t[:-1]
    t1 = t[1:]
    bad = 0.5 * (c0 + c1 - disp * (t1 - t0)) <= 0.0
    if not bad.any():
        return True
    c0, c1, t0, t1 = c0[bad], c1[bad], t0[bad], t1[bad]
    dq = qb - qa
    for _ in range(max_refine):
        tm = 0.5 * (t0 + t1)
        cm = clearance_of_q(qa + tm[:, None] * dq)
        if np.any(cm <= 0.0):
            return False
        half = disp * (tm - t0)
        bl = 0.5 * (c0 + cm - half) <= 0.0
        br = 0.5 * (cm + c1 - half) <= 0.0
        if not (bl.any() or br.any()):
            return True
        c0, c1, t0, t1 = (
            np.concatenate([c0[bl], cm[br]]),
            np.concatenate([cm[bl], c1[br]]),
            np.concatenate([t0[bl], tm[br]]),
            np.concatenate([tm[bl], t1[br]]),
        )
    return False
