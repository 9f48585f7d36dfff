"""An independent clearance check with ``coal``, swept between samples.

The core's :class:`~multiflex_core.monitor.ClearanceMonitor` samples the measured joint
positions once per period with the core's own capsule kernels. This checker recomputes the
same figures with another implementation — the distances come from `coal
<https://github.com/coal-library/coal>`_ (the collision library under Pinocchio; its
capsule, sphere and box primitives) — and checks the motion *between* samples too, so a
pass-through that two samples straddle is found.

What is checked (the monitor's definition):

- robot–robot separation: the smallest distance between the active capsules of two robots
  (fixed base capsules included), always;
- robot–static clearance: the smallest distance from a robot's active capsules to the
  static objects, only while that robot's collision constraints are on (reactive);
  pairs whose distance cannot change (it is the same over the whole joint range: a base
  on its table) are left out — found here by sampling the joint range with coal.

Swept check. Between two samples the plant moves along a straight joint-space segment
(``q += q̇·T``), and any point of robot i's capsule solids moves at most
``L_i = Σ_j lever_ij·|Δq_ij|`` (:meth:`RobotModel.max_point_speed_bound`). Over a run of
samples ``a..b`` with path-length bound ``L`` (the sum over the robots of a pair), the
distance at any time is at least ``max(d_a − x, d_b − (L − x))`` for some ``x ∈ [0, L]``,
so ``d ≥ (d_a + d_b − L) / 2`` (``min(d_a, d_b)`` when ``|d_a − d_b| ≥ L``). A run whose
bound is at least the required clearance and within ``report_tol_m`` of the smallest
distance found so far is done; otherwise it is bisected at a sample, and a single period is
bisected along its joint segment (interpolated configurations) until its ``L`` is below
``tol_m``. The result: the smallest distance actually attained at an evaluated
configuration (``min_*_m``), a certified lower bound over the whole continuous motion
(``*_lower_bound_m``, within ``report_tol_m`` of it), and violation events — maximal runs
of periods in which an evaluated configuration is below ``d_eq − μ``.

A broad phase (bounding spheres of the capsules, point–box distances) picks the capsule
pairs that can hold the minimum; every reported distance is coal's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import coal
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import CellConfig
    from multiflex_core.robot import RobotModel

__all__ = ["CoalChecker", "CoalReport", "capsule_distance"]


def _frame_z(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """A rotation whose z axis is the unit vector ``u``."""
    z = u
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _shape_and_tf(p0: NDArray[np.float64], p1: NDArray[np.float64], r: float) -> tuple[Any, Any]:
    seg = p1 - p0
    ln = float(np.linalg.norm(seg))
    tf = coal.Transform3s()
    tf.setTranslation(0.5 * (p0 + p1))
    if ln < 1e-12:
        return coal.Sphere(r), tf
    tf.setRotation(_frame_z(seg / ln))
    return coal.Capsule(r, ln), tf


def capsule_distance(
    a0: NDArray[np.float64], a1: NDArray[np.float64], ra: float,
    b0: NDArray[np.float64], b1: NDArray[np.float64], rb: float,
) -> float:  # fmt: skip
    """coal's (signed) distance between two capsules given by their segments and radii."""
    sa, ta = _shape_and_tf(np.asarray(a0, float), np.asarray(a1, float), ra)
    sb, tb = _shape_and_tf(np.asarray(b0, float), np.asarray(b1, float), rb)
    return float(coal.distance(sa, ta, sb, tb, coal.DistanceRequest(), coal.DistanceResult()))


@dataclass(slots=True)
class CoalReport:
    """The checker's figures for one episode."""

    min_separation_m: float = math.inf
    min_clearance_m: float = math.inf
    separation_lower_bound_m: float = math.inf
    clearance_lower_bound_m: float = math.inf
    separation_violations: int = 0
    clearance_violations: int = 0
    evaluations: int = 0
    interpolated: int = 0
    worst: dict[str, Any] = field(default_factory=dict)

    @property
    def violations(self) -> int:
        return self.separation_violations + self.clearance_violations

    def to_dict(self) -> dict[str, Any]:
        def f(x: float) -> float | None:
            return round(x, 5) if math.isfinite(x) else None

        return {
            "min_separation_m": f(self.min_separation_m),
            "min_clearance_m": f(self.min_clearance_m),
            "separation_lower_bound_m": f(self.separation_lower_bound_m),
            "clearance_lower_bound_m": f(self.clearance_lower_bound_m),
            "separation_violations": self.separation_violations,
            "clearance_violations": self.clearance_violations,
            "violations": self.violations,
            "evaluations": self.evaluations,
            "interpolated": self.interpolated,
            "worst": self.worst,
        }


class _RobotGeom:
    """One robot's capsules as coal shapes (one transform object per capsule, reused)."""

    def __init__(self, model: RobotModel) -> None:
        self.model = model
        q0 = 0.5 * (np.asarray(model.q_min) + np.asarray(model.q_max))
        caps = model.capsules(q0)
        self.n = int(model.n_capsules)
        self.length = np.linalg.norm(caps[:, 1] - caps[:, 0], axis=1)
        self.radius = np.asarray(model.capsule_radius, dtype=float).copy()
        h = int(model.held_capsule_index)
        if h >= 0:  # the held part at the radius the simulation uses (the default)
            self.radius[h] = float(model.held_radius_default)
        self.shapes = [
            coal.Sphere(float(self.radius[c])) if self.length[c] < 1e-12 else coal.Capsule(float(self.radius[c]), float(self.length[c]))
            for c in range(self.n)
        ]
        self.tfs = [coal.Transform3s() for _ in range(self.n)]
        self.ext = 0.5 * self.length + self.radius  # bounding-sphere radius about the midpoint
        self.lever = np.asarray(model.max_point_speed_bound(), dtype=float).copy()
        self.held = h
        self.fixed = np.asarray(model.fixed_capsules, dtype=bool).copy()

    def active(self, holding: bool) -> NDArray[np.bool_]:
        a = np.ones(self.n, dtype=bool)
        if self.held >= 0:
            a[self.held] = bool(holding)
        return a

    def place(self, c: int, caps: NDArray[np.float64]) -> None:
        """Set capsule c's coal transform from its world end points ``caps[c]`` (2, 3)."""
        p0, p1 = caps[c, 0], caps[c, 1]
        tf = self.tfs[c]
        tf.setTranslation(0.5 * (p0 + p1))
        if self.length[c] >= 1e-12:
            tf.setRotation(_rot_z(float(p1[0] - p0[0]), float(p1[1] - p0[1]), float(p1[2] - p0[2])))


def _rot_z(ux: float, uy: float, uz: float) -> NDArray[np.float64]:
    """A rotation (3, 3) whose z axis is the direction (ux, uy, uz) (scalar math: small and fast)."""
    n = math.sqrt(ux * ux + uy * uy + uz * uz)
    zx, zy, zz = ux / n, uy / n, uz / n
    ax, ay, az = (1.0, 0.0, 0.0) if abs(zx) < 0.9 else (0.0, 1.0, 0.0)
    xx, xy, xz = ay * zz - az * zy, az * zx - ax * zz, ax * zy - ay * zx
    m = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / m, xy / m, xz / m
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])


class _Statics:
    def __init__(self, cell: CellConfig) -> None:
        from multiflex_core.geometry import rpy_to_matrix

        self.names: list[str] = []
        self.shapes: list[Any] = []
        self.tfs: list[Any] = []
        # broad phase: boxes (center, R, half) and segments (a, b, r)
        self.kind: list[str] = []
        self.box_c: list[NDArray[np.float64]] = []
        self.box_R: list[NDArray[np.float64]] = []
        self.box_h: list[NDArray[np.float64]] = []
        self.seg_a: list[NDArray[np.float64]] = []
        self.seg_b: list[NDArray[np.float64]] = []
        self.seg_r: list[float] = []
        for s in cell.statics:
            self.names.append(s.name)
            if s.kind == "box":
                R = rpy_to_matrix(*np.radians(s.rpy_deg))
                tf = coal.Transform3s()
                tf.setRotation(R)
                tf.setTranslation(np.asarray(s.center, float))
                self.shapes.append(coal.Box(*(2.0 * np.asarray(s.half_extents, float))))
                self.tfs.append(tf)
                self.kind.append("box")
                self.box_c.append(np.asarray(s.center, float))
                self.box_R.append(R)
                self.box_h.append(np.asarray(s.half_extents, float))
                self.seg_a.append(np.zeros(3))
                self.seg_b.append(np.zeros(3))
                self.seg_r.append(0.0)
            else:
                a = np.asarray(s.center if s.kind == "sphere" else s.a, float)
                b = np.asarray(s.center if s.kind == "sphere" else s.b, float)
                shape, tf = _shape_and_tf(a, b, float(s.radius))
                self.shapes.append(shape)
                self.tfs.append(tf)
                self.kind.append("seg")
                self.box_c.append(np.zeros(3))
                self.box_R.append(np.eye(3))
                self.box_h.append(np.zeros(3))
                self.seg_a.append(a)
                self.seg_b.append(b)
                self.seg_r.append(float(s.radius))
        self.n = len(self.names)
        self.is_box = np.array([k == "box" for k in self.kind], dtype=bool)
        self.bc = np.array(self.box_c).reshape(-1, 3)
        self.bR = np.array(self.box_R).reshape(-1, 3, 3)
        self.bh = np.array(self.box_h).reshape(-1, 3)
        self.sa = np.array(self.seg_a).reshape(-1, 3)
        self.sb = np.array(self.seg_b).reshape(-1, 3)
        self.sr = np.array(self.seg_r).reshape(-1)

    def point_distance(self, m: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n_points, n_static) distance of points to each static's core (box / segment)."""
        out = np.empty((m.shape[0], self.n))
        if self.is_box.any():
            idx = np.nonzero(self.is_box)[0]
            # p' = R^T (m - c); excess beyond the half extents
            rel = m[:, None, :] - self.bc[idx][None]
            loc = np.einsum("sji,psj->psi", self.bR[idx], rel)
            ex = np.maximum(np.abs(loc) - self.bh[idx][None], 0.0)
            out[:, idx] = np.linalg.norm(ex, axis=2)
        if (~self.is_box).any():
            idx = np.nonzero(~self.is_box)[0]
            a = self.sa[idx][None]
            ab = (self.sb[idx] - self.sa[idx])[None]
            den = np.maximum(np.einsum("psi,psi->ps", ab, ab), 1e-18)
            t = np.clip(np.einsum("psi,psi->ps", m[:, None, :] - a, ab) / den, 0.0, 1.0)
            cp = a + t[..., None] * ab
            out[:, idx] = np.linalg.norm(m[:, None, :] - cp, axis=2) - self.sr[idx][None]
        return out


class CoalChecker:
    """Separation and clearance of recorded episodes, with coal, swept between samples.

    Args:
        cell: the cell (its statics are rebuilt as coal shapes).
        robots: robot names, in the order of the recorded joint arrays.
        d_eq, mu: the required clearance is ``d_eq − mu`` [m].
        tol_m: swept-bound resolution [m]: a period whose bound is below the requirement is
            subdivided until its path-length bound is below this.
        report_tol_m: the reported minimum is within this of the certified lower bound [m].
        seed: seeds the sampling that finds unchangeable (structural) static pairs.
    """

    def __init__(
        self,
        cell: CellConfig,
        robots: tuple[str, ...],
        d_eq: float,
        mu: float,
        tol_m: float = 5e-4,
        report_tol_m: float = 5e-3,
        seed: int = 0,
    ) -> None:
        self.names = tuple(robots)
        self.geoms = [_RobotGeom(cell.build_robot(n)) for n in self.names]
        self.statics = _Statics(cell)
        self.required = float(d_eq - mu)
        self.tol = float(tol_m)
        self.report_tol = float(report_tol_m)
        self._req = coal.DistanceRequest()
        self._res = coal.DistanceResult()
        rng = np.random.default_rng(seed)
        self.structural = [self._structural(g, rng) for g in self.geoms]

    # ------------------------------------------------------------------ primitives
    def _d(self, s1: Any, t1: Any, s2: Any, t2: Any) -> float:
        # a reused DistanceResult keeps the smallest distance of earlier queries: clear it
        self._res.clear()
        return float(coal.distance(s1, t1, s2, t2, self._req, self._res))

    def _structural(self, g: _RobotGeom, rng: np.random.Generator, samples: int = 48) -> NDArray[np.bool_]:
        """(n_caps, n_static): pairs whose coal distance does not change over the joint range."""
        ns = self.statics.n
        lo = np.full((g.n, ns), np.inf)
        hi = np.full((g.n, ns), -np.inf)
        m = g.model
        for _ in range(samples):
            q = rng.uniform(m.q_min, m.q_max)
            caps = m.capsules(q)
            for c in range(g.n):
                g.place(c, caps)
                for s in range(ns):
                    d = self._d(g.shapes[c], g.tfs[c], self.statics.shapes[s], self.statics.tfs[s])
                    lo[c, s] = min(lo[c, s], d)
                    hi[c, s] = max(hi[c, s], d)
        return (hi - lo) < 1e-3

    def robot_robot(
        self, i: int, ci: NDArray[np.float64], ai: NDArray[np.bool_],
        j: int, cj: NDArray[np.float64], aj: NDArray[np.bool_],
    ) -> float:  # fmt: skip
        """coal distance between robots i and j at capsule end points ci, cj (active masks)."""
        gi, gj = self.geoms[i], self.geoms[j]
        mi = 0.5 * (ci[:, 0] + ci[:, 1])
        mj = 0.5 * (cj[:, 0] + cj[:, 1])
        D = np.linalg.norm(mi[:, None, :] - mj[None, :, :], axis=2)
        ub = D - gi.radius[:, None] - gj.radius[None, :]
        lb = D - gi.ext[:, None] - gj.ext[None, :]
        mask = ai[:, None] & aj[None, :]
        if not mask.any():
            return math.inf
        ub_min = float(ub[mask].min())
        cand = np.argwhere(mask & (lb <= ub_min + 1e-9))
        order = np.argsort(lb[cand[:, 0], cand[:, 1]], kind="stable")
        placed_i: set[int] = set()
        placed_j: set[int] = set()
        best = math.inf
        for k in order:  # ascending lower bound: stop once no pair can beat the best
            a, b = int(cand[k, 0]), int(cand[k, 1])
            if lb[a, b] >= best:
                break
            if a not in placed_i:
                gi.place(a, ci)
                placed_i.add(a)
            if b not in placed_j:
                gj.place(b, cj)
                placed_j.add(b)
            d = self._d(gi.shapes[a], gi.tfs[a], gj.shapes[b], gj.tfs[b])
            if d < best:
                best = d
        return best

    def robot_static(self, i: int, ci: NDArray[np.float64], ai: NDArray[np.bool_]) -> float:
        """coal distance of robot i's active capsules to the statics (structural pairs out)."""
        st = self.statics
        if st.n == 0:
            return math.inf
        g = self.geoms[i]
        mi = 0.5 * (ci[:, 0] + ci[:, 1])
        P = st.point_distance(mi)
        ub = P - g.radius[:, None]
        lb = P - g.ext[:, None]
        mask = ai[:, None] & ~self.structural[i]
        if not mask.any():
            return math.inf
        ub_min = float(ub[mask].min())
        cand = np.argwhere(mask & (lb <= ub_min + 1e-9))
        order = np.argsort(lb[cand[:, 0], cand[:, 1]], kind="stable")
        placed: set[int] = set()
        best = math.inf
        for k in order:
            c, s = int(cand[k, 0]), int(cand[k, 1])
            if lb[c, s] >= best:
                break
            if c not in placed:
                g.place(c, ci)
                placed.add(c)
            d = self._d(g.shapes[c], g.tfs[c], st.shapes[s], st.tfs[s])
            if d < best:
                best = d
        return best

    # ------------------------------------------------------------------ episodes
    def check(
        self,
        Q: NDArray[np.float64],
        reactive: NDArray[np.bool_],
        holding: NDArray[np.bool_],
    ) -> CoalReport:
        """Check a recorded episode.

        Args:
            Q: (N+1, R, 6) measured joints at the samples (sample 0: the start) [rad].
            reactive: (N+1, R) collision constraints on (clearance is checked only then).
            holding: (N+1, R) held-part capsule active.
        """
        Q = np.asarray(Q, dtype=float)
        N1, R, _ = Q.shape
        rep = CoalReport()
        caps_cache: list[dict[int, NDArray[np.float64]]] = [{} for _ in range(R)]

        def caps_at(i: int, k: int) -> NDArray[np.float64]:
            c = caps_cache[i].get(k)
            if c is None:
                c = self.geoms[i].model.capsules(Q[k, i])
                caps_cache[i][k] = c
            return c

        # path-length bound of each robot's capsule solids per period [m]
        L = np.einsum("kij,ij->ki", np.abs(np.diff(Q, axis=0)), np.array([g.lever for g in self.geoms]))
        Lc = np.vstack([np.zeros((1, R)), np.cumsum(L, axis=0)])  # (N+1, R)
        viol_sep: set[int] = set()
        viol_clr: set[int] = set()
        groups: list[tuple[str, tuple[int, ...]]] = [
            ("sep", (i, j)) for i in range(R) for j in range(i + 1, R)
        ] + [("clr", (i,)) for i in range(R)]
        best = {"sep": math.inf, "clr": math.inf}
        lower = {"sep": math.inf, "clr": math.inf}

        ctx = []
        for kind, rob in groups:
            # root runs: samples with constant holding (and reactive, for clearance)
            key = holding[:, list(rob)]
            ok = np.ones(N1, dtype=bool) if kind == "sep" else reactive[:, rob[0]].astype(bool)
            # a new run starts where the flags change or a non-checked sample ends one
            change = np.ones(N1, dtype=bool)
            change[1:] = np.any(key[1:] != key[:-1], axis=1) | ~ok[:-1]
            runs: list[tuple[int, int]] = []
            starts = np.nonzero(change & ok)[0]
            for s in starts:
                e = int(s)
                while e + 1 < N1 and ok[e + 1] and not change[e + 1]:
                    e += 1
                runs.append((int(s), e))
            ctx.append((kind, rob, runs, Lc[:, list(rob)].sum(axis=1), {}))

        req = self.required
        tol = self.tol
        rtol = self.report_tol

        def dist(kind: str, rob: tuple[int, ...], caps: list[NDArray[np.float64]], hold: list[bool]) -> float:
            rep.evaluations += 1
            if kind == "sep":
                i, j = rob
                return self.robot_robot(
                    i, caps[0], self.geoms[i].active(hold[0]), j, caps[1], self.geoms[j].active(hold[1])
                )
            i = rob[0]
            return self.robot_static(i, caps[0], self.geoms[i].active(hold[0]))

        def dist_k(kind: str, rob: tuple[int, ...], cache: dict[int, float], k: int) -> float:
            d = cache.get(k)
            if d is None:
                d = dist(kind, rob, [caps_at(r, k) for r in rob], [bool(holding[k, r]) for r in rob])
                cache[k] = d
                note(kind, rob, d, k, "sample")
            return d

        def note(kind: str, rob: tuple[int, ...], d: float, k: int, where: str) -> None:
            if d < best[kind]:
                best[kind] = d
                if d < rep.worst.get("distance_m", math.inf):
                    rep.worst = {
                        "kind": "separation" if kind == "sep" else "clearance",
                        "robots": [self.names[r] for r in rob],
                        "sample": int(k),
                        "where": where,
                        "distance_m": round(d, 5),
                    }
            if d < req:
                (viol_sep if kind == "sep" else viol_clr).add(int(k))

        def bound(d0: float, d1: float, L: float) -> float:
            return min(d0, d1) if abs(d0 - d1) >= L else 0.5 * (d0 + d1 - L)

        def settled(kind: str, lb: float) -> bool:
            # nothing below the requirement, and nothing more than tol below the best so far
            return lb >= req and lb >= best[kind] - rtol

        # 1. a coarse grid per run seeds the best distance of each kind (and the partition)
        roots: list[tuple[int, list[int]]] = []
        for g, (kind, rob, runs, _lc, cache) in enumerate(ctx):
            for s, e in runs:
                n = e - s
                stride = max(1, n // 16)
                pts = list(range(s, e, stride)) + [e]
                for k in pts:
                    dist_k(kind, rob, cache, k)
                roots.append((g, pts))
        # 2. branch and bound between the grid points
        for g, pts in roots:
            kind, rob, _, lc, cache = ctx[g]
            if len(pts) == 1:
                lower[kind] = min(lower[kind], dist_k(kind, rob, cache, pts[0]))
                continue
            stack = [(pts[t], pts[t + 1]) for t in range(len(pts) - 1)]
            while stack:
                a, b = stack.pop()
                da = dist_k(kind, rob, cache, a)
                db = dist_k(kind, rob, cache, b)
                Lab = float(lc[b] - lc[a])
                lb = bound(da, db, Lab)
                if settled(kind, lb):
                    lower[kind] = min(lower[kind], lb)
                    continue
                if b - a > 1:
                    m = (a + b) // 2
                    stack.append((m, b))
                    stack.append((a, m))
                    continue
                # one period: bisect its joint segment (interpolated configurations)
                hold = [bool(holding[b, r]) for r in rob]
                q0 = [Q[a, r] for r in rob]
                dq = [Q[b, r] - Q[a, r] for r in rob]
                sub = [(0.0, 1.0, da, db)]
                while sub:
                    s0, s1, d0, d1 = sub.pop()
                    Ls = Lab * (s1 - s0)
                    lbs = bound(d0, d1, Ls)
                    if settled(kind, lbs) or Ls <= tol:
                        lower[kind] = min(lower[kind], lbs)
                        continue
                    sm = 0.5 * (s0 + s1)
                    rep.interpolated += 1
                    caps = [self.geoms[r].model.capsules(q0[t] + sm * dq[t]) for t, r in enumerate(rob)]
                    dm = dist(kind, rob, caps, hold)
                    note(kind, rob, dm, b, f"between samples {a} and {b} (s={sm:.4f})")
                    sub.append((sm, s1, dm, d1))
                    sub.append((s0, sm, d0, dm))

        rep.min_separation_m = best["sep"]
        rep.min_clearance_m = best["clr"]
        rep.separation_lower_bound_m = lower["sep"]
        rep.clearance_lower_bound_m = lower["clr"]
        rep.separation_violations = _runs(viol_sep)
        rep.clearance_violations = _runs(viol_clr)
        return rep


def _runs(ks: set[int]) -> int:
    """Number of maximal runs of consecutive integers."""
    if not ks:
        return 0
    s = sorted(ks)
    return 1 + sum(1 for a, b in zip(s, s[1:], strict=False) if b != a + 1)
