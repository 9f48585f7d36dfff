"""The independent clearance monitor: real distances from what the controllers report.

It holds its own robot models (never the planners'), recomputes every robot's capsules
from the *measured* joint positions and records, every sample:

- robot–robot separation: the smallest capsule–capsule distance between two robots
  (always; the paper's verification figure);
- robot–static clearance: the smallest distance from a robot's moving capsules to the
  static objects, counted only while that robot's collision constraints are on
  (Idle / RM / park) — during NRM and NMA a robot is meant to touch its work.

A violation is a sample below the required clearance ``d_eq − μ``; consecutive
violating samples of the same pair kind count as one violation event.

Structural pairs are ignored: a (capsule, static object) pair that stays within
``d_react`` over the whole joint range (e.g. the turret on the table it stands on)
is not something any planner could change; they are found once, at construction, by
sampling the joint range with a seeded generator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .geometry import (
    all_pairs_capsule_capsule,
    all_pairs_capsule_static,
    capsule_box,
    capsule_capsule,
)

if TYPE_CHECKING:  # pragma: no cover
    from .geometry import StaticObstacles
    from .robot import RobotModel

__all__ = ["ClearanceMonitor", "MonitorSample", "structural_static_pairs"]


def _static_distances(caps: NDArray[np.float64], radius: NDArray[np.float64], st: StaticObstacles) -> NDArray[np.float64]:
    """(n_caps, n_static) distances of capsules to every static object (capsules first, then boxes)."""
    nc = caps.shape[0]
    ns = st.capsule_r.shape[0]
    nb = st.box_half.shape[0]
    out = np.empty((nc, ns + nb))
    if ns:
        a0 = np.repeat(caps[:, 0], ns, axis=0)
        a1 = np.repeat(caps[:, 1], ns, axis=0)
        ra = np.repeat(radius, ns)
        d, _, _ = capsule_capsule(
            a0, a1, ra, np.tile(st.capsule_a, (nc, 1)), np.tile(st.capsule_b, (nc, 1)), np.tile(st.capsule_r, nc)
        )
        out[:, :ns] = d.reshape(nc, ns)
    if nb:
        a0 = np.repeat(caps[:, 0], nb, axis=0)
        a1 = np.repeat(caps[:, 1], nb, axis=0)
        ra = np.repeat(radius, nb)
        d, _, _ = capsule_box(
            a0, a1, ra, np.tile(st.box_center, (nc, 1)), np.tile(st.box_rot, (nc, 1, 1)), np.tile(st.box_half, (nc, 1))
        )
        out[:, ns:] = d.reshape(nc, nb)
    return out


def structural_static_pairs(
    robot: RobotModel, statics: StaticObstacles, d_react: float, rng: np.random.Generator, samples: int = 64
) -> NDArray[np.bool_]:
    """(n_caps, n_static) mask of pairs within ``d_react`` in every sampled configuration.

    Fixed capsules (base) are always structural.
    """
    n_static = statics.capsule_r.shape[0] + statics.box_half.shape[0]
    mask = np.ones((robot.n_capsules, n_static), dtype=bool)
    for _ in range(samples):
        q = rng.uniform(robot.q_min, robot.q_max)
        d = _static_distances(robot.capsules(q), robot.capsule_radius, statics)
        mask &= d < d_react
    mask[np.asarray(robot.fixed_capsules, dtype=bool), :] = True
    return mask


@dataclass(slots=True)
class MonitorSample:
    t: float
    separation: float  # smallest robot–robot distance [m]
    clearance: float  # smallest robot–static distance of reactive robots [m] (inf if none)


@dataclass(slots=True)
class ClearanceMonitor:
    """Records separation / clearance from measured joint positions.

    Args:
        robots: the monitor's own robot models (placed in the cell).
        statics: the cell's static objects.
        d_eq, mu: the required clearance is ``d_eq − mu`` [m].
        d_react: pairs within this over the whole joint range are structural (ignored).
        decimate: keep one sample in ``decimate`` in the stored time series.
        seed: seeds the structural-pair sampling.
    """

    robots: list[RobotModel]
    statics: StaticObstacles
    d_eq: float
    mu: float
    d_react: float = 0.12
    decimate: int = 10
    seed: int = 0
    min_separation: float = float("inf")
    min_clearance: float = float("inf")
    violations: int = 0
    separation_violations: int = 0
    clearance_violations: int = 0
    samples: int = 0
    series: list[MonitorSample] = field(default_factory=list)
    _structural: list[NDArray[np.bool_]] = field(default_factory=list)
    _in_sep_violation: bool = False
    _in_clr_violation: bool = False
    _buf: dict[tuple[int, int], tuple[NDArray[np.float64], ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        self._structural = [structural_static_pairs(r, self.statics, self.d_react, rng) for r in self.robots]
        ns = self.statics.capsule_r.shape[0] + self.statics.box_half.shape[0]
        for i, ri in enumerate(self.robots):
            for j, rj in enumerate(self.robots):
                if j > i:
                    na, nb = ri.n_capsules, rj.n_capsules
                    self._buf[(i, j)] = (np.zeros((na, nb)), np.zeros((na, nb, 3)), np.zeros((na, nb, 3)))
            if ns:
                na = ri.n_capsules
                self._buf[(i, -1)] = (np.zeros((na, ns)), np.zeros((na, ns, 3)), np.zeros((na, ns, 3)))

    @property
    def required(self) -> float:
        return self.d_eq - self.mu

    def set_holding(self, i: int, holding: bool) -> None:
        self.robots[i].set_holding(holding)

    def distances(
        self, q: NDArray[np.float64] | Sequence[NDArray[np.float64]], reactive: NDArray[np.bool_]
    ) -> tuple[float, float]:
        """(separation, clearance) for measured joints ``q`` (R, nq_max), or one (nq_i,) row per
        robot, and reactive flags (R,).

        Row ``i`` holds robot ``i``'s joints in its first ``nq_i`` columns.

        Exact capsule distances (the numba kernels of :mod:`multiflex_core.geometry`), inactive
        capsules (an empty held-part slot) and structural static pairs left out.
        """
        caps = [r.capsules(q[i][: r.nq]) for i, r in enumerate(self.robots)]
        sep = float("inf")
        n = len(self.robots)
        for i in range(n):
            ai = np.asarray(self.robots[i].capsule_active, dtype=bool)
            for j in range(i + 1, n):
                aj = np.asarray(self.robots[j].capsule_active, dtype=bool)
                D, PA, PB = self._buf[(i, j)]
                all_pairs_capsule_capsule(
                    caps[i], np.ascontiguousarray(self.robots[i].capsule_radius),
                    caps[j], np.ascontiguousarray(self.robots[j].capsule_radius), D, PA, PB,
                )  # fmt: skip
                sel = D[np.ix_(ai, aj)]
                if sel.size:
                    sep = min(sep, float(sel.min()))
        clr = float("inf")
        for i, r in enumerate(self.robots):
            if not reactive[i] or (i, -1) not in self._buf:
                continue
            D, PA, PB = self._buf[(i, -1)]
            all_pairs_capsule_static(caps[i], np.ascontiguousarray(r.capsule_radius), self.statics, D, PA, PB)
            ok = ~self._structural[i] & np.asarray(r.capsule_active, dtype=bool)[:, None]
            if ok.any():
                clr = min(clr, float(D[ok].min()))
        return sep, clr

    def update(self, t: float, q: NDArray[np.float64], reactive: NDArray[np.bool_]) -> MonitorSample:
        """Record one sample; returns it."""
        sep, clr = self.distances(q, reactive)
        self.samples += 1
        self.min_separation = min(self.min_separation, sep)
        self.min_clearance = min(self.min_clearance, clr)
        req = self.required
        bad_sep = sep < req
        if bad_sep and not self._in_sep_violation:
            self.separation_violations += 1
            self.violations += 1
        self._in_sep_violation = bad_sep
        bad_clr = clr < req
        if bad_clr and not self._in_clr_violation:
            self.clearance_violations += 1
            self.violations += 1
        self._in_clr_violation = bad_clr
        s = MonitorSample(t, sep, clr)
        if self.samples % self.decimate == 1 or self.decimate <= 1 or bad_sep or bad_clr:
            self.series.append(s)
        return s
