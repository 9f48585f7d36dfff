r"""``multiflex bench motion`` — local-planner cycle, local QP vs a reference, replanning vs RRTConnect.

Three measurements, one run, one JSON object (``--json``) or a table:

1. **Local-planner cycle** (``cycle_compute_*``): the real
   :class:`~multiflex_core.local_planner.LocalPlanner` of the cell (two Viper 650s, the cell's
   ``[local_planner]`` settings) steps ``cycles`` periods. Both robots get reactive plans to
   contested goals (both to the wheel, both to the feeder, crossing, home) that change every
   ``_SEGMENT_CYCLES`` periods, so the arms move and hold close to each other and collision
   rows are active in most cycles (reported: ``cycle_rows_active_fraction``,
   ``cycle_min_robot_distance_m``). One ``update(inp, out)`` — kinematics of both arms, all
   capsule distances, collision rows, both trajectory samples and both QPs — is timed with
   ``perf_counter_ns``, GC disabled during the timed loop (as in the RT process), after
   ``_WARMUP_CYCLES`` untimed periods. Per-stage figures (``stage_*_us``) are re-timed
   afterwards on the recorded states: kinematics (``RobotModel.update`` ×2), distances
   (robot–robot both ways + robot–statics ×2, the same numba kernels with normals),
   trajectory sample (×2), QPs (×2, recorded problems); "rows + glue" is the rest.
2. **QP** (``qp_*``): the per-robot QPs of that run are recorded (a recording subclass of
   :class:`~multiflex_core.local_qp.LocalQP` in an identical second run: q, q̇, q_d, q̇_d,
   G, h, n_rows) and re-solved in order on a fresh ``LocalQP`` per robot (warm start as in
   the loop), one ``solve`` per sample. The reference is quadprog (Goldfarb–Idnani) on the
   paper's untransformed 12-variable problem ``u = [q̇[k+1], q̈[k+1]]`` with the equality as
   ``meq = 6`` (as ``tests/core/test_local_qp.py``). Error: max over problems and joints of
   ``|x − x_ref| / max(1, |x_ref|)`` for q̇[k+1] and q̈[k+1].
3. **Replanning** (``replan_*``) on robot r1's roadmap of ``vertices`` vertices (built once
   and cached in ``cache_dir``, progress on stderr). Per seeded query: robot r2 is put in a
   uniformly random valid pose (joint limits, clear of the statics and r1's base by the
   roadmap margin, no self-collision); its moving capsules are rasterized inflated by
   ``_INFLATE_M`` into the occupied voxels; r1's start and goal are uniformly random valid
   configurations free of that occupancy (and > ``_INFLATE_M`` from r2's capsules). Timed:
   ``Roadmap.invalidate(occupied)`` + ``Roadmap.plan(start, goal)`` (start / goal checks,
   direct segment, A* with lazily checked connections, shortcutting). Rasterizing r2 is
   timed apart (``occupancy_raster_*``; the Motion Coordinator does it once per cycle).
   The query-time ``endpoint_margin_m`` is set to the roadmap's ``margin_m`` (a query-only
   field, not part of the cache key) so that both planners use one static margin.
4. **RRTConnect** (``rrtconnect_*``), OMPL's Python bindings (PyPI ``ompl``, bench-only), on
   the same queries with the same collision model: a state is valid when it is in the joint
   limits and ``min(D_static − margin, D_self / 2, D_r2 − inflate) > 0`` — exact signed
   capsule distances from :mod:`multiflex_core.geometry`'s kernels, the roadmap's static
   obstacles (cell statics + r2's base), the roadmap's self-collision pairs and margin, r2's
   moving capsules at its pose with the occupancy inflation as margin. Motions are checked by
   a :class:`ompl.base.MotionValidator` subclass exactly like the roadmap's edges: samples so
   that no capsule point moves more than the roadmap's ``sweep_step`` (per-capsule lever
   arms), then the Lipschitz certificate with bisection (``max_refine`` levels). The voxel
   test the roadmap uses for r2 is conservative, so RRTConnect's problem is the same or
   slightly easier. Time limit ``rrt_time_s`` per query (default 1 s) for ``solve``; on
   success the path is simplified (``SimpleSetup.simplifySolution`` with the rest of the
   time budget) — ``rrtconnect_*`` include simplification (the roadmap's figure includes
   shortcutting), ``rrtconnect_solve_*`` are without. Success = an exact solution within the
   limit whose every segment passes the checker again. OMPL's RNG is seeded.

Times over all queries (failures included; a failed RRTConnect query costs its time limit);
``*_both_ok_*`` over the queries both planners solved. Nothing here fails on an absolute
time: targets (cycle p99 ≤ 400 µs, QP p99 ≤ 150 µs, replan p95 ≤ 2 ms and ≥ 10× faster than
RRTConnect at equal or better success) are printed next to the figures.

Runtime on a 2-core machine with the defaults (5000 cycles, 200 queries, 5000 vertices,
1 s RRTConnect limit): 20–70 s measured (the host shared with other jobs), bounded above by
about 30 s + ``queries × rrt_time_s`` (every RRTConnect query timing out); the one-time
roadmap build is about 25 s more. Wall-clock figures are the headline keys; ``*_cpu_*``
keys give the same in thread CPU time (what remains when the host preempts the process).
The QP reference: where LocalQP and quadprog differ by more than 1e-6, the objective and
feasibility of both answers on the paper's problem are compared
(``qp_disagreements_ours_optimal``).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

# the roadmap's own clearance kernel (static obstacles with a margin, self-collision pairs);
# the other robot's capsules go through it as static capsules with their own margin
from multiflex_core.roadmap_collision import certify_segment
from multiflex_core.roadmap_collision import clearance_kernel as _roadmap_clearance_kernel

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import CellConfig
    from multiflex_core.geometry import StaticObstacles
    from multiflex_core.robot import RobotModel

__all__ = ["ExactChecker", "format_table", "main", "run_bench"]

_INFLATE_M = 0.03  # [m] inflation of the other robot's occupancy (and RRTConnect's margin to it)
_WARMUP_CYCLES = 200
_SEGMENT_CYCLES = 400  # reactive plans change every 1.6 s at T = 4 ms
_DZ_GOAL = 0.10  # [m] goals above the stations
_MAX_DRAWS = 5000  # random valid configuration draws before giving up
_QP_TARGET_US = 150.0
_CYCLE_TARGET_US = 400.0
_REPLAN_TARGET_MS = 2.0
_SPEEDUP_TARGET = 10.0


# --------------------------------------------------------------------------- small helpers


def _pct(a: list[float] | NDArray[np.float64], q: float) -> float | None:
    x = np.asarray(a, dtype=np.float64)
    return float(np.quantile(x, q)) if x.size else None


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover - not on this platform
        return None


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


class _Progress:
    """Throttled one-line progress on stderr."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._last = 0.0

    def __call__(self, msg: str, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if force or now - self._last >= 0.5:
            self._last = now
            sys.stderr.write("\r\033[K" + msg)
            sys.stderr.flush()

    def done(self, msg: str) -> None:
        if self.enabled:
            sys.stderr.write("\r\033[K" + msg + "\n")
            sys.stderr.flush()


# --------------------------------------------------------------------------- exact collision model


class ExactChecker:
    r"""Validity of one robot's configurations and straight joint segments, exact distances.

    Clearance of a configuration: :math:`C = \min(D_{static} - m,\ D_{self}/2,\ D_{other} - m_o)`
    over the robot's active moving capsules (static obstacles with margin ``m``, the
    self-collision pairs, the other robot's capsules with margin ``m_o``), computed by the
    roadmap's clearance kernel (:mod:`multiflex_core.roadmap`): once for the statics and the
    self pairs, once for the other robot's capsules as static capsules at margin ``m_o``. Valid: within the
    joint limits and :math:`C > 0`. :math:`C` is 1-Lipschitz in the point displacement, so a
    segment sampled at most ``step`` of point displacement apart is certified like the
    roadmap's edges (:math:`C(t) \ge (C_i + C_{i+1} - \delta_i)/2`, failing intervals bisected
    up to ``max_refine`` levels).

    Args:
        robot: the robot model.
        obstacles: static obstacles (including other robots' fixed capsules).
        self_pairs: (P, 2) self-collision capsule pairs.
        margin: static margin [m].
        step: max point displacement between samples [m].
        max_refine: bisection levels of the certificate.
    """

    def __init__(
        self,
        robot: RobotModel,
        obstacles: StaticObstacles,
        self_pairs: NDArray[np.int64],
        margin: float,
        step: float,
        max_refine: int,
    ) -> None:
        from multiflex_core.voxels import BatchFK, capsule_levers

        self.robot = robot
        self.obstacles = obstacles
        self.margin = float(margin)
        self.step = float(step)
        self.max_refine = int(max_refine)
        self.pairs = np.ascontiguousarray(np.asarray(self_pairs, dtype=np.int64).reshape(-1, 2))
        self.fk = BatchFK(robot)
        self.levers = capsule_levers(robot)
        self.q_min = np.asarray(robot.q_min, dtype=np.float64)
        self.q_max = np.asarray(robot.q_max, dtype=np.float64)
        sel = np.asarray(robot.capsule_active, dtype=bool) & ~np.asarray(
            robot.fixed_capsules, dtype=bool
        )
        self.sel = sel
        self.sel_idx = np.flatnonzero(sel).astype(np.int64)
        self.r_all = np.ascontiguousarray(robot.capsule_radius, dtype=np.float64)
        self.radii = np.ascontiguousarray(self.r_all[self.sel_idx])
        self.other = np.zeros((0, 2, 3))
        self.other_r = np.zeros(0)
        self.other_margin = 0.0
        self._other_a = np.zeros((0, 3))
        self._other_b = np.zeros((0, 3))
        self._no_box_c = np.zeros((0, 3))
        self._no_box_R = np.zeros((0, 3, 3))
        self._no_box_h = np.zeros((0, 3))
        self._no_pairs = np.zeros((0, 2), dtype=np.int64)
        self._d11 = np.empty((1, 1))
        self._pa11 = np.empty((1, 1, 3))
        self._pb11 = np.empty((1, 1, 3))
        self._no_n = np.empty((0, 0, 3))
        self.state_checks = 0
        self.motion_checks = 0

    def set_other(
        self, caps: NDArray[np.float64], radii: NDArray[np.float64], margin: float
    ) -> None:
        """The other robot's capsules (m, 2, 3) and radii (m,) [m], kept at ``margin`` [m]."""
        self.other = np.ascontiguousarray(caps, dtype=np.float64).reshape(-1, 2, 3)
        self.other_r = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
        self.other_margin = float(margin)
        self._other_a = np.ascontiguousarray(self.other[:, 0])
        self._other_b = np.ascontiguousarray(self.other[:, 1])

    def clearance_of_caps(
        self, caps: NDArray[np.float64], exact: bool = False
    ) -> NDArray[np.float64]:
        """(S,) clearance of capsule sets (S, n_capsules, 2, 3); a lower bound above ``step``."""
        o = self.obstacles
        caps = np.ascontiguousarray(caps)
        cap = np.inf if exact else self.step
        out = np.empty(caps.shape[0])
        _roadmap_clearance_kernel(
            caps, self.sel_idx, self.radii, self.margin,
            o.capsule_a, o.capsule_b, o.capsule_r, o.box_center, o.box_rot, o.box_half,
            self.pairs, self.r_all, cap, out, self._d11, self._pa11, self._pb11, self._no_n,
        )  # fmt: skip
        if self.other_r.size:
            oth = np.empty(caps.shape[0])
            _roadmap_clearance_kernel(
                caps, self.sel_idx, self.radii, self.other_margin,
                self._other_a, self._other_b, self.other_r,
                self._no_box_c, self._no_box_R, self._no_box_h,
                self._no_pairs, self.r_all, cap, oth, self._d11, self._pa11, self._pb11, self._no_n,
            )  # fmt: skip
            np.minimum(out, oth, out=out)
        return out

    def clearance(self, Q: NDArray[np.float64], exact: bool = False) -> NDArray[np.float64]:
        """(S,) clearance of configurations (S, 6) [m]."""
        return self.clearance_of_caps(self.fk(np.atleast_2d(Q)), exact)

    def state_valid(self, q: NDArray[np.float64]) -> bool:
        """Within the joint limits and clearance > 0."""
        self.state_checks += 1
        if np.any(q < self.q_min) or np.any(q > self.q_max):
            return False
        return bool(self.clearance(q[None])[0] > 0.0)

    def segment_valid(self, qa: NDArray[np.float64], qb: NDArray[np.float64]) -> bool:
        """Straight joint segment certified collision free (the roadmap's edge rule)."""
        self.motion_checks += 1
        d = self.levers @ np.abs(qb - qa)
        disp = float(d[self.sel].max()) if self.sel.any() else 0.0
        n = max(1, int(math.ceil(disp / self.step - 1e-12)))
        t = np.arange(n + 1, dtype=np.float64) / n
        dq = qb - qa
        C = self.clearance(qa + t[:, None] * dq)
        return certify_segment(qa, qb, t, C, disp, self.clearance, self.max_refine)

    def path_valid(self, path: NDArray[np.float64]) -> bool:
        """Every waypoint valid and every segment certified."""
        P = np.asarray(path, dtype=np.float64)
        if P.ndim != 2 or P.shape[0] < 1:
            return False
        if not all(self.state_valid(q) for q in P):
            return False
        return all(self.segment_valid(P[i], P[i + 1]) for i in range(P.shape[0] - 1))

    def sample_valid(
        self, rng: np.random.Generator, extra: Callable[[NDArray[np.float64]], bool] | None = None
    ) -> NDArray[np.float64] | None:
        """A uniformly random valid configuration (None after ``_MAX_DRAWS`` draws)."""
        for _ in range(_MAX_DRAWS):
            q = rng.uniform(self.q_min, self.q_max)
            if self.state_valid(q) and (extra is None or extra(q)):
                return q
        return None


# --------------------------------------------------------------------------- 1+2: cycle and QP


def _ik_goal(
    robot: RobotModel, cell: CellConfig, station: str, q_seed: NDArray[np.float64]
) -> NDArray[np.float64]:
    from multiflex_core.errors import MultiflexError

    T = cell.station(station).pose()
    T[2, 3] += _DZ_GOAL
    res = robot.ik(T, q_seed)
    if not res.ok:
        raise MultiflexError(
            f"bench motion: no IK for robot {robot.name} at station {station!r} + {_DZ_GOAL} m"
        )
    return np.asarray(res.q, dtype=np.float64)


def _run_cycles(cell: CellConfig, cycles: int, record_qp: bool, timed: bool) -> dict[str, Any]:
    """One deterministic local-planner run; returns times and (optionally) recorded QPs/states."""
    import multiflex_core.local_planner as lpm
    from multiflex_core.local_planner import (
        LocalPlanner,
        LocalPlannerConfig,
        LocalPlannerInput,
        LocalPlannerOutput,
    )
    from multiflex_core.local_qp import LocalQP

    recorded: list[list[tuple[NDArray[np.float64], ...]]] = []

    class _RecordingQP(LocalQP):
        """LocalQP that keeps a copy of every problem it is handed."""

        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            self.log: list[tuple[NDArray[np.float64], ...]] = []
            recorded.append(self.log)

        def solve(self, q, dq, q_d, dq_d, G, h, n_rows, dq_out):  # type: ignore[no-untyped-def,override]
            n = int(n_rows)
            self.log.append(
                (q.copy(), dq.copy(), q_d.copy(), dq_d.copy(), G[:n].copy(), h[:n].copy())
            )
            return super().solve(q, dq, q_d, dq_d, G, h, n_rows, dq_out)

    robots = cell.build_robots()
    statics = cell.build_statics()
    cfg = LocalPlannerConfig.from_mapping(dict(cell.local_planner))
    if record_qp:
        saved = lpm.LocalQP
        lpm.LocalQP = _RecordingQP  # type: ignore[misc]
        try:
            lp = LocalPlanner(robots, statics, cfg)
        finally:
            lpm.LocalQP = saved  # type: ignore[misc]
    else:
        lp = LocalPlanner(robots, statics, cfg)
    homes = [cell.robot(r.name).home_q() for r in robots]
    goals = {
        name: [_ik_goal(r, cell, name, homes[i]) for i, r in enumerate(robots)]
        for name in ("wheel", "feeder")
    }
    goals["home"] = homes
    schedule = [("wheel", "wheel"), ("feeder", "feeder"), ("wheel", "feeder"), ("home", "home"),
                ("feeder", "wheel"), ("wheel", "wheel"), ("home", "feeder"), ("feeder", "home")]  # fmt: skip
    n = len(robots)
    for i in range(n):
        lp.resync(i, homes[i])
    inp = LocalPlannerInput.zeros(n)
    out = LocalPlannerOutput.zeros(n)
    for i in range(n):
        inp.q[i] = homes[i]
    total = _WARMUP_CYCLES + cycles
    times = np.zeros(total, dtype=np.int64)
    cpu = np.zeros(total, dtype=np.int64)
    rows = np.zeros((total, n), dtype=np.int64)
    dmin = np.zeros(total)
    states = np.zeros((total, n, 6))
    taus = np.zeros(total)
    seq = 0
    seg_start = 0
    t = 0.0
    T = cfg.period_s
    perf = time.perf_counter_ns
    tcpu = time.thread_time_ns
    gc.collect()
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for k in range(total):
            if k % _SEGMENT_CYCLES == 0:  # new plans (allocates: outside the timed call)
                a, b = schedule[(k // _SEGMENT_CYCLES) % len(schedule)]
                for i, name in enumerate((a, b)[:n]):
                    seq += 1
                    lp.set_plan(i, seq, np.vstack([lp.q[i], goals[name][i]]), reactive=True)
                seg_start = k
            inp.t = t
            states[k] = lp.q
            taus[k] = (k - seg_start) * T
            if timed:
                c0 = tcpu()
                t0 = perf()
                lp.update(inp, out)
                t1 = perf()
                cpu[k] = tcpu() - c0
                times[k] = t1 - t0
            else:
                lp.update(inp, out)
            rows[k] = out.n_rows
            dmin[k] = float(out.min_distance.min())
            # a dead-beat controller: next period's measured state is this period's command
            # (the local planner's following-error guard compares them)
            inp.q[:] = out.q_cmd
            inp.dq[:] = out.dq_cmd
            t += T
    finally:
        if gc_was:
            gc.enable()
    w = _WARMUP_CYCLES
    return {
        "times_ns": times[w:],
        "cpu_ns": cpu[w:],
        "rows": rows[w:],
        "dmin": dmin[w:],
        "states": states[w:],
        "taus": taus[w:],
        "qp_problems": [log[w:] for log in recorded],
        "robots": robots,
        "statics": statics,
        "cfg": cfg,
        "counters": lp.counters(),
        "goals": goals,
        "homes": homes,
    }


def _robot_robot_distances(
    robots: list[RobotModel], states: NDArray[np.float64]
) -> NDArray[np.float64]:
    from multiflex_core.geometry import capsule_capsule

    a, b = robots[0], robots[1]
    sa = np.asarray(a.capsule_active, dtype=bool)
    sb = np.asarray(b.capsule_active, dtype=bool)
    out = np.empty(states.shape[0])
    for k in range(states.shape[0]):
        ca = a.capsules(states[k, 0])[sa]
        cb = b.capsules(states[k, 1])[sb]
        ia, ib = np.meshgrid(np.arange(ca.shape[0]), np.arange(cb.shape[0]), indexing="ij")
        ia, ib = ia.ravel(), ib.ravel()
        d = capsule_capsule(ca[ia, 0], ca[ia, 1], np.asarray(a.capsule_radius)[sa][ia],
                            cb[ib, 0], cb[ib, 1], np.asarray(b.capsule_radius)[sb][ib])[0]  # fmt: skip
        out[k] = float(d.min())
    return out


def _stage_times(run: dict[str, Any]) -> dict[str, list[float]]:
    """Re-time the stages of one period on the recorded states [µs per period, both robots]."""
    from multiflex_core.geometry import all_pairs_capsule_capsule, all_pairs_capsule_static
    from multiflex_core.trajectory import plan_lspb

    robots: list[RobotModel] = run["robots"]
    statics: StaticObstacles = run["statics"]
    states: NDArray[np.float64] = run["states"]
    taus: NDArray[np.float64] = run["taus"]
    n = len(robots)
    perf = time.perf_counter_ns
    nc = [r.n_capsules for r in robots]
    ns = int(statics.capsule_r.shape[0] + statics.box_half.shape[0])
    rr = {
        (i, j): (np.zeros((nc[i], nc[j])), np.zeros((nc[i], nc[j], 3)), np.zeros((nc[i], nc[j], 3)), np.zeros((nc[i], nc[j], 3)))
        for i in range(n) for j in range(n) if i != j
    }  # fmt: skip
    st = [
        (
            np.zeros((nc[i], ns)),
            np.zeros((nc[i], ns, 3)),
            np.zeros((nc[i], ns, 3)),
            np.zeros((nc[i], ns, 3)),
        )
        for i in range(n)
    ]
    caps = [np.zeros((nc[i], 2, 3)) for i in range(n)]
    trajs = [
        plan_lspb(
            np.vstack([run["homes"][i], run["goals"]["wheel"][i]]),
            robots[i].dq_max,
            robots[i].ddq_max,
        )
        for i in range(n)
    ]
    qd, dqd = np.zeros(6), np.zeros(6)
    kin, dist, traj = [], [], []
    gc.collect()
    gc.disable()
    try:
        for k in range(states.shape[0]):
            t0 = perf()
            for i in range(n):
                robots[i].update(states[k, i])
            t1 = perf()
            for i in range(n):
                caps[i][:] = robots[i].capsules_cached()
            t2 = perf()
            for i in range(n):
                for j in range(n):
                    if i != j:
                        D, PA, PB, NN = rr[(i, j)]
                        all_pairs_capsule_capsule(
                            caps[i],
                            robots[i].capsule_radius,
                            caps[j],
                            robots[j].capsule_radius,
                            D,
                            PA,
                            PB,
                            NN,
                        )
                if ns:
                    D, PA, PB, NN = st[i]
                    all_pairs_capsule_static(
                        caps[i], robots[i].capsule_radius, statics, D, PA, PB, NN
                    )
            t3 = perf()
            tau = float(taus[k])
            for i in range(n):
                trajs[i].sample(tau, qd, dqd)
            t4 = perf()
            kin.append((t1 - t0) / 1e3)
            dist.append((t3 - t2) / 1e3)
            traj.append((t4 - t3) / 1e3)
    finally:
        gc.enable()
    return {"kinematics": kin, "distances": dist, "trajectory": traj}


def _paper_qp(
    p: tuple[NDArray[np.float64], ...],
    lim: tuple[NDArray[np.float64], ...],
    kp: float,
    kd: float,
    eps: float,
    T: float,
) -> NDArray[np.float64] | None:
    """The paper's QP in u = [q̇⁺, q̈⁺] with quadprog: min ½uᵀ(2H)u − [0; c]ᵀu, Cᵀu ≥ b, meq = 6."""
    import quadprog

    q, dq, q_d, dq_d, G, h = p
    q_min, q_max, dq_max, ddq_max = lim
    c = kp * (q_d - q) + kd * (dq_d - dq)
    H = np.diag(np.r_[np.full(6, eps), np.ones(6)])
    eye, Z = np.eye(6), np.zeros((6, 6))
    C = [np.hstack([eye, -T * eye]), np.hstack([eye, Z]), np.hstack([-eye, Z]), np.hstack([eye, Z]),
         np.hstack([-eye, Z]), np.hstack([Z, eye]), np.hstack([Z, -eye])]  # fmt: skip
    b = [dq, (q_min - q) / T, -(q_max - q) / T, -dq_max, -dq_max, -ddq_max, -ddq_max]
    if len(h):
        C.append(np.hstack([-G, np.zeros((len(h), 6))]))
        b.append(-h)
    try:
        return np.asarray(
            quadprog.solve_qp(2.0 * H, np.r_[np.zeros(6), c], np.vstack(C).T, np.concatenate(b), 6)[
                0
            ]
        )
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


def _paper_objective(
    p: tuple[NDArray[np.float64], ...],
    v: NDArray[np.float64],
    lim: tuple[NDArray[np.float64], ...],
    qcfg: Any,
    T: float,
) -> tuple[float, float]:
    """(objective, max constraint violation) of q̇[k+1] = v on the paper's 12-variable problem."""
    q, dq, q_d, dq_d, G, h = p
    q_min, q_max, dq_max, ddq_max = lim
    a = (v - dq) / T
    c = float(qcfg.kp) * (q_d - q) + float(qcfg.kd) * (dq_d - dq)
    f = float(qcfg.eps) * float(v @ v) + float(a @ a) - float(c @ a)
    viol = max(
        float(np.max(q_min - (q + v * T))) * 1.0 / T,
        float(np.max(q + v * T - q_max)) / T,
        float(np.max(np.abs(v) - dq_max)),
        float(np.max(np.abs(a) - ddq_max)) * T,
        float(np.max(G @ v - h)) if len(h) else -np.inf,
    )
    return f, viol


def _rel_err(x: NDArray[np.float64], ref: NDArray[np.float64]) -> float:
    return float(np.max(np.abs(x - ref) / np.maximum(1.0, np.abs(ref))))


def _bench_qp(run: dict[str, Any]) -> dict[str, Any]:
    """Re-solve the recorded problems (timed) and compare with quadprog on the paper's form."""
    import dataclasses

    from multiflex_core.local_qp import LocalQP, QPStatus

    cfg = run["cfg"]
    # the recorded problems are re-solved in the paper's exact form (the local planner adds a
    # braking-distance position bound, which quadprog's reference problem does not have)
    qcfg = dataclasses.replace(cfg.qp_config(), braking_bound=False)
    T = cfg.period_s
    mr = qcfg.max_rows
    us: list[float] = []
    us_cpu: list[float] = []
    us_rows: list[float] = []
    worst = 0.0
    errs: list[float] = []
    compared = infeasible_both = mismatch = with_rows = disagree = ours_optimal = 0
    statuses: dict[str, int] = {}
    perf = time.perf_counter_ns
    tcpu = time.thread_time_ns
    for robot, log in zip(run["robots"], run["qp_problems"], strict=True):
        qp = LocalQP(qcfg, robot.q_min, robot.q_max, robot.dq_max, robot.ddq_max)
        lim = tuple(
            np.asarray(a, dtype=np.float64)
            for a in (robot.q_min, robot.q_max, robot.dq_max, robot.ddq_max)
        )
        G = np.zeros((mr, 6))
        h = np.zeros(mr)
        out = np.zeros(6)
        results = []
        gc.collect()
        gc.disable()
        try:
            for q, dq, q_d, dq_d, Gr, hr in log:
                n = Gr.shape[0]
                G[:n] = Gr
                h[:n] = hr
                c0 = tcpu()
                t0 = perf()
                stt = qp.solve(q, dq, q_d, dq_d, G, h, n, out)
                t1 = perf()
                us_cpu.append((tcpu() - c0) / 1e3)
                dt = (t1 - t0) / 1e3
                us.append(dt)
                if n:
                    us_rows.append(dt)
                results.append((int(stt), out.copy()))
        finally:
            gc.enable()
        for (stt, x), p in zip(results, log, strict=True):
            name = QPStatus(stt).name
            statuses[name] = statuses.get(name, 0) + 1
            ref = _paper_qp(p, lim, float(qcfg.kp), float(qcfg.kd), float(qcfg.eps), T)  # type: ignore[arg-type]
            if ref is None:
                if stt < 0:
                    infeasible_both += 1
                else:
                    mismatch += 1
                continue
            if stt < 0:
                mismatch += 1
                continue
            compared += 1
            with_rows += p[4].shape[0] > 0
            e = max(_rel_err(x, ref[:6]), _rel_err((x - p[1]) / T, ref[6:]))
            errs.append(e)
            worst = max(worst, e)
            if e > 1e-6:  # who is right? compare objective and feasibility on the paper's form
                disagree += 1
                fo, vo = _paper_objective(p, x, lim, qcfg, T)
                fr, vr = _paper_objective(p, ref[:6], lim, qcfg, T)
                ours_optimal += vo <= 1e-9 and fo <= fr + 1e-12 * max(1.0, abs(fr))
    return {
        "qp_p50_us": _r(_pct(us, 0.5), 1),
        "qp_p99_us": _r(_pct(us, 0.99), 1),
        "qp_max_us": _r(max(us) if us else None, 1),
        "qp_cpu_p50_us": _r(_pct(us_cpu, 0.5), 1),
        "qp_cpu_p99_us": _r(_pct(us_cpu, 0.99), 1),
        "qp_with_rows_p50_us": _r(_pct(us_rows, 0.5), 1),
        "qp_with_rows_p99_us": _r(_pct(us_rows, 0.99), 1),
        "qp_max_rel_error": float(f"{worst:.3e}") if compared else None,
        "qp_rel_error_p99": float(f"{_pct(errs, 0.99):.3e}") if errs else None,
        "qp_disagreements_over_1e-6": disagree,
        "qp_disagreements_ours_optimal": ours_optimal,
        "qp_problems": len(us),
        "qp_problems_with_rows": len(us_rows),
        "qp_compared": compared,
        "qp_compared_with_rows": with_rows,
        "qp_infeasible_both": infeasible_both,
        "qp_status_mismatches": mismatch,
        "qp_status_counts": statuses,
    }


def _bench_cycle(cell: CellConfig, cycles: int, progress: _Progress) -> dict[str, Any]:
    progress("local planner: timed run ...", force=True)
    timed = _run_cycles(cell, cycles, record_qp=False, timed=True)
    progress("local planner: recording run ...", force=True)
    rec = _run_cycles(cell, cycles, record_qp=True, timed=False)
    progress("local planner: stage timing and QP reference ...", force=True)
    stages = _stage_times(rec)
    qp = _bench_qp(rec)
    us = timed["times_ns"] / 1e3
    us_cpu = timed["cpu_ns"] / 1e3
    rows = timed["rows"]
    d_rr = _robot_robot_distances(rec["robots"], rec["states"])
    cfg = timed["cfg"]
    res: dict[str, Any] = {
        "cycle_compute_p50_us": _r(_pct(us, 0.5), 1),
        "cycle_compute_p99_us": _r(_pct(us, 0.99), 1),
        "cycle_compute_p999_us": _r(_pct(us, 0.999), 1),
        "cycle_compute_max_us": _r(float(us.max()) if us.size else None, 1),
        "cycle_compute_cpu_p50_us": _r(_pct(us_cpu, 0.5), 1),
        "cycle_compute_cpu_p99_us": _r(_pct(us_cpu, 0.99), 1),
        "cycles": int(us.size),
        "period_ms": round(timed["cfg"].period_s * 1e3, 3),
        "cycle_rows_active_fraction": _r(
            float(np.mean(rows.sum(axis=1) > 0)) if rows.size else None, 3
        ),
        "cycle_rows_mean": _r(float(rows.sum(axis=1).mean()) if rows.size else None, 2),
        "cycle_rows_max": int(rows.max()) if rows.size else 0,
        "cycle_robot_distance_p50_m": _r(_pct(d_rr, 0.5), 3),
        "cycle_min_robot_distance_m": _r(float(d_rr.min()) if d_rr.size else None, 4),
        "cycle_clearance_violations": int(np.sum(d_rr < cfg.d_eq - cfg.mu)),
        "cycle_qp_fallbacks": int(timed["counters"]["qp_fallbacks"]),
        "cycle_faults": int(timed["counters"]["faults"]),
        "same_run_recorded": bool(np.array_equal(timed["states"], rec["states"])),
    }
    for name, vals in stages.items():
        res[f"stage_{name}_p50_us"] = _r(_pct(vals, 0.5), 1)
        res[f"stage_{name}_p99_us"] = _r(_pct(vals, 0.99), 1)
    known = sum(res[f"stage_{k}_p50_us"] or 0.0 for k in stages) + 2.0 * (qp["qp_p50_us"] or 0.0)
    res["stage_rows_and_glue_p50_us"] = _r((res["cycle_compute_p50_us"] or 0.0) - known, 1)
    res.update(qp)
    return res


# --------------------------------------------------------------------------- 3: replanning


def _roadmap(
    cell: CellConfig, models: list[RobotModel], vertices: int, cache_dir: Path, progress: _Progress
) -> tuple[Any, float, bool]:
    from multiflex_core.global_planner import planners_for_cell, roadmap_config_for

    base = roadmap_config_for(cell)  # the cell's roadmap, as the planner builds it
    t0 = time.perf_counter()

    def prog(name: str, done: int, total: int) -> None:
        progress(f"roadmap {name}: building {done}/{total} ({time.perf_counter() - t0:.0f} s)")

    planners = planners_for_cell(
        cell, models, cache_dir=cache_dir, only=[models[0].name],
        roadmap_overrides={"n_vertices": int(vertices), "endpoint_margin_m": base.margin_m},
        progress=prog,
    )  # fmt: skip
    rm = planners[models[0].name].roadmap
    dt = time.perf_counter() - t0
    progress.done(
        f"roadmap {models[0].name}: {rm.n_vertices} vertices, {rm.n_edges} edges "
        f"({'loaded from cache' if rm.from_cache else f'built in {dt:.1f} s'}, {cache_dir})"
    )
    return rm, dt, bool(rm.from_cache)


def _make_queries(
    cell: CellConfig,
    models: list[RobotModel],
    rm: Any,
    n: int,
    rng: np.random.Generator,
    inflate: float,
) -> tuple[list[dict[str, Any]], ExactChecker, list[float]]:
    """Seeded queries: other robot pose, its inflated occupancy, robot 1 start and goal."""
    from multiflex_core.roadmap import fixed_capsules_of, merge_obstacles, self_collision_pairs
    from multiflex_core.voxels import Rasterizer, occupancy

    r1, r2 = models[0], models[1]
    grid = rm.grid
    chk1 = ExactChecker(
        r1, rm.obstacles, rm.self_pairs, rm.config.margin_m, rm.step, rm.config.max_refine
    )
    caps_f, radii_f, names_f = fixed_capsules_of([r1])
    obs2 = merge_obstacles(cell.build_statics(), caps_f, radii_f, names_f)
    chk2 = ExactChecker(
        r2,
        obs2,
        self_collision_pairs(r2, rm.config.self_collision_gap),
        rm.config.margin_m,
        rm.step,
        0,
    )
    ras = Rasterizer(grid)
    sel1 = chk1.sel
    rad1 = np.asarray(r1.capsule_radius, dtype=np.float64)[sel1]
    sel2 = chk2.sel
    raster_ms: list[float] = []
    queries: list[dict[str, Any]] = []
    while len(queries) < n:
        q2 = chk2.sample_valid(rng)
        if q2 is None:
            continue
        t0 = time.perf_counter_ns()
        occ = occupancy(grid, r2, q2, moving_only=True, inflate=inflate)
        raster_ms.append((time.perf_counter_ns() - t0) / 1e6)
        mask = grid.mask(occ)
        caps2 = np.asarray(r2.capsules(q2))[sel2]
        chk1.set_other(caps2, np.asarray(r2.capsule_radius, dtype=np.float64)[sel2], inflate)

        def free_of_occ(q: NDArray[np.float64], m: NDArray[np.bool_] = mask) -> bool:
            return not ras.hits(np.asarray(r1.capsules(q))[sel1], rad1, m)

        qs = chk1.sample_valid(rng, free_of_occ)
        qg = chk1.sample_valid(rng, free_of_occ) if qs is not None else None
        if qs is None or qg is None:
            continue
        queries.append(
            {"q_other": q2, "occ": occ, "caps_other": caps2, "q_start": qs, "q_goal": qg}
        )
    return queries, chk1, raster_ms


def _bench_replan(
    rm: Any, queries: list[dict[str, Any]], chk: ExactChecker, progress: _Progress
) -> list[dict[str, Any]]:
    from multiflex_core.roadmap import PlanStatus

    r2_radii = chk.other_r.copy()
    # warm-up (numba kernels, first-call costs) on the first query, untimed
    q0 = queries[0]
    rm.invalidate(q0["occ"])
    rm.plan(q0["q_start"], q0["q_goal"])
    out = []
    perf = time.perf_counter_ns
    tcpu = time.thread_time_ns
    gc.collect()
    gc.freeze()  # the roadmap's many small objects: later collections stay cheap
    for k, q in enumerate(queries):
        progress(f"replanning: query {k + 1}/{len(queries)}")
        gc.collect()
        gc.disable()
        try:
            c0 = tcpu()
            t0 = perf()
            rm.invalidate(q["occ"])
            t1 = perf()
            res = rm.plan(q["q_start"], q["q_goal"])
            t2 = perf()
            c2 = tcpu()
        finally:
            gc.enable()
        ok = res.status == PlanStatus.OK
        chk.set_other(q["caps_other"], r2_radii, chk.other_margin)
        valid = chk.path_valid(res.path) if ok else False
        out.append({
            "ms": (t2 - t0) / 1e6, "invalidate_ms": (t1 - t0) / 1e6, "plan_ms": (t2 - t1) / 1e6,
            "cpu_ms": (c2 - c0) / 1e6, "ok": ok, "status": res.status.name, "exact_valid": valid, "direct": bool(res.stats.direct),
            "length": float(res.stats.path_length) if ok else None, "waypoints": int(res.path.shape[0]),
            "expanded": int(res.stats.expanded),
        })  # fmt: skip
    gc.unfreeze()
    progress.done(f"replanning: {len(queries)} queries done")
    return out


# --------------------------------------------------------------------------- 4: RRTConnect


def _ompl() -> tuple[Any, str]:
    """(modules, version) or (None, reason)."""
    try:
        import importlib.metadata

        from ompl import base as ob  # type: ignore[import-untyped]
        from ompl import geometric as og  # type: ignore[import-untyped]
        from ompl import util as ou  # type: ignore[import-untyped]

        try:
            ver = importlib.metadata.version("ompl")
        except importlib.metadata.PackageNotFoundError:
            ver = "unknown"
        return (ob, og, ou), ver
    except Exception as exc:  # ImportError, or a broken binary
        return None, f"{type(exc).__name__}: {exc}"


def _bench_rrt(
    queries: list[dict[str, Any]],
    chk: ExactChecker,
    weights: NDArray[np.float64],
    time_limit_s: float,
    seed: int,
    progress: _Progress,
) -> tuple[list[dict[str, Any]] | None, str, str]:
    mods, ver = _ompl()
    if mods is None:
        return (
            None,
            "",
            f"OMPL not available ({ver}); pip install ompl (bench extra) to compare with RRTConnect",
        )
    ob, og, ou = mods
    ou.setLogLevel(ou.LOG_ERROR)
    ou.RNG.setSeed(int(seed) + 1)
    robot = chk.robot
    nq = int(robot.nq)
    space = ob.RealVectorStateSpace(nq)
    bounds = ob.RealVectorBounds(nq)
    for j in range(nq):
        bounds.setLow(j, float(robot.q_min[j]))
        bounds.setHigh(j, float(robot.q_max[j]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    buf = np.zeros(nq)

    def to_np(s: Any) -> NDArray[np.float64]:
        for j in range(nq):
            buf[j] = s[j]
        return buf

    def valid(s: Any) -> bool:
        return chk.state_valid(to_np(s))

    try:  # ompl >= 2 (nanobind) takes a callable
        ss.setStateValidityChecker(valid)
    except TypeError:  # ompl 1.x (Py++) wants the functor wrapper
        ss.setStateValidityChecker(ob.StateValidityCheckerFn(valid))
    si = ss.getSpaceInformation()

    class _Motion(ob.MotionValidator):  # type: ignore[misc,name-defined]
        """The roadmap's edge rule: point-displacement sampling + certificate."""

        def checkMotion(self, s1: Any, s2: Any) -> bool:  # noqa: N802 - OMPL's name
            a = np.array([s1[j] for j in range(nq)])
            b = np.array([s2[j] for j in range(nq)])
            return chk.segment_valid(a, b)

    mv = _Motion(si)
    si.setMotionValidator(mv)
    planner = og.RRTConnect(si)
    ss.setPlanner(planner)
    ss.setup()
    r_other = chk.other_r.copy()
    margin_other = chk.other_margin
    out: list[dict[str, Any]] = []
    perf = time.perf_counter_ns
    tcpu = time.thread_time_ns
    gc.collect()
    gc.freeze()
    for k, q in enumerate(queries):
        progress(f"RRTConnect: query {k + 1}/{len(queries)}")
        chk.set_other(q["caps_other"], r_other, margin_other)
        ss.clear()
        start = si.allocState()
        goal = si.allocState()
        for j in range(nq):
            start[j] = float(q["q_start"][j])
            goal[j] = float(q["q_goal"][j])
        ss.setStartAndGoalStates(start, goal)
        sc0, mc0 = chk.state_checks, chk.motion_checks
        gc.collect()
        c0 = tcpu()
        t0 = perf()
        status = ss.solve(float(time_limit_s))
        t1 = perf()
        exact = bool(status) and bool(ss.haveExactSolutionPath())
        solve_s = (t1 - t0) / 1e9
        t2 = t1
        if exact:
            ss.simplifySolution(max(1e-3, float(time_limit_s) - solve_s))
            t2 = perf()
        c2 = tcpu()
        ok = False
        length = None
        n_wp = 0
        if exact:
            path = ss.getSolutionPath()
            n_wp = int(path.getStateCount())
            P = np.array([[path.getState(i)[j] for j in range(nq)] for i in range(n_wp)])
            ok = bool(
                np.allclose(P[0], q["q_start"])
                and np.allclose(P[-1], q["q_goal"])
                and chk.path_valid(P)
            )
            length = (
                float(np.linalg.norm(np.diff(P, axis=0) * weights, axis=1).sum()) if ok else None
            )
        out.append({
            "ms": (t2 - t0) / 1e6, "solve_ms": (t1 - t0) / 1e6, "simplify_ms": (t2 - t1) / 1e6,
            "cpu_ms": (c2 - c0) / 1e6, "ok": ok and solve_s <= time_limit_s * 1.05, "exact": exact, "status": status.asString(),
            "length": length, "waypoints": n_wp,
            "state_checks": chk.state_checks - sc0, "motion_checks": chk.motion_checks - mc0,
        })  # fmt: skip
    gc.unfreeze()
    progress.done(f"RRTConnect: {len(queries)} queries done")
    ss.clear()
    del ss, si, mv, planner, space, bounds
    gc.collect()
    return out, ver, ""


# --------------------------------------------------------------------------- driver


def run_bench(
    cell_path: Path,
    *,
    queries: int = 200,
    cycles: int = 5000,
    vertices: int = 5000,
    cache_dir: Path,
    seed: int = 0,
    rrt_time_s: float = 1.0,
    inflate_m: float = _INFLATE_M,
    rrt: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the whole benchmark; returns the JSON-able result dict."""
    from multiflex_core.cell import load_cell

    pr = _Progress(progress)
    wall0 = time.perf_counter()
    cell = load_cell(cell_path)
    res: dict[str, Any] = {"cell": cell.name, "seed": int(seed), "host_load_1min_start": _load()}
    t0 = time.perf_counter()
    res.update(_bench_cycle(cell, int(cycles), pr))
    pr.done(
        f"local planner: {cycles} cycles and QP reference done ({time.perf_counter() - t0:.1f} s)"
    )

    models = cell.build_robots()
    rm, build_s, cached = _roadmap(cell, models, int(vertices), Path(cache_dir), pr)
    res.update({
        "roadmap_vertices": int(rm.n_vertices), "roadmap_edges": int(rm.n_edges),
        "roadmap_from_cache": cached, "roadmap_build_s": None if cached else round(build_s, 1),
        "roadmap_margin_m": rm.config.margin_m, "occupancy_inflate_m": inflate_m,
        "sweep_step_m": rm.step, "queries": int(queries),
    })  # fmt: skip
    rng = np.random.default_rng(seed)
    pr("replanning: generating queries ...", force=True)
    qs, chk, raster_ms = _make_queries(cell, models, rm, int(queries), rng, inflate_m)
    t0 = time.perf_counter()
    rp = _bench_replan(rm, qs, chk, pr)
    replan_wall = time.perf_counter() - t0
    ms = [r["ms"] for r in rp]
    oks = [r for r in rp if r["ok"]]
    res.update({
        "replan_p50_ms": _r(_pct(ms, 0.5), 3),
        "replan_p95_ms": _r(_pct(ms, 0.95), 3),
        "replan_max_ms": _r(max(ms), 3),
        "replan_cpu_p50_ms": _r(_pct([r["cpu_ms"] for r in rp], 0.5), 3),
        "replan_cpu_p95_ms": _r(_pct([r["cpu_ms"] for r in rp], 0.95), 3),
        "replan_success": _r(len(oks) / len(rp), 4),
        "replan_invalidate_p50_ms": _r(_pct([r["invalidate_ms"] for r in rp], 0.5), 3),
        "replan_invalidate_p95_ms": _r(_pct([r["invalidate_ms"] for r in rp], 0.95), 3),
        "replan_plan_p50_ms": _r(_pct([r["plan_ms"] for r in rp], 0.5), 3),
        "replan_plan_p95_ms": _r(_pct([r["plan_ms"] for r in rp], 0.95), 3),
        "replan_direct_fraction": _r(sum(r["direct"] for r in rp) / len(rp), 3),
        "replan_paths_exact_valid": _r(sum(r["exact_valid"] for r in oks) / len(oks), 4) if oks else None,
        "replan_status_counts": {s: sum(r["status"] == s for r in rp) for s in sorted({r["status"] for r in rp})},
        "occupancy_raster_p50_ms": _r(_pct(raster_ms, 0.5), 3),
        "occupancy_raster_p95_ms": _r(_pct(raster_ms, 0.95), 3),
        "replan_wall_s": round(replan_wall, 1),
    })  # fmt: skip

    null_rrt = {k: None for k in ("rrtconnect_p50_ms", "rrtconnect_p95_ms", "rrtconnect_success")}
    if not rrt:
        res.update(null_rrt)
        res["rrtconnect_note"] = "RRTConnect comparison skipped (rrt=False)"
    else:
        t0 = time.perf_counter()
        rr, ver, note = _bench_rrt(
            qs, chk, np.asarray(rm.weights), float(rrt_time_s), int(seed), pr
        )
        if rr is None:
            res.update(null_rrt)
            res["rrtconnect_note"] = note
            pr.done(note)
        else:
            rms = [r["ms"] for r in rr]
            rok = [r for r in rr if r["ok"]]
            both = [(a, b) for a, b in zip(rp, rr, strict=True) if a["ok"] and b["ok"]]
            p50, p95 = _pct(ms, 0.5), _pct(ms, 0.95)
            q50, q95 = _pct(rms, 0.5), _pct(rms, 0.95)
            b_rm = [a["ms"] for a, _ in both]
            b_rr = [b["ms"] for _, b in both]
            hard = [(a, b) for a, b in zip(rp, rr, strict=True) if not a["direct"]]
            res.update({
                "rrtconnect_p50_ms": _r(q50, 2),
                "rrtconnect_p95_ms": _r(q95, 2),
                "rrtconnect_success": _r(len(rok) / len(rr), 4),
                "rrtconnect_cpu_p50_ms": _r(_pct([r["cpu_ms"] for r in rr], 0.5), 2),
                "rrtconnect_cpu_p95_ms": _r(_pct([r["cpu_ms"] for r in rr], 0.95), 2),
                "rrtconnect_solve_p50_ms": _r(_pct([r["solve_ms"] for r in rr], 0.5), 2),
                "rrtconnect_solve_p95_ms": _r(_pct([r["solve_ms"] for r in rr], 0.95), 2),
                "rrtconnect_simplify_p50_ms": _r(_pct([r["simplify_ms"] for r in rr if r["exact"]], 0.5), 2),
                "rrtconnect_time_limit_s": float(rrt_time_s),
                "rrtconnect_simplified": True,
                "rrtconnect_state_checks_p50": _r(_pct([r["state_checks"] for r in rr], 0.5), 0),
                "rrtconnect_motion_checks_p50": _r(_pct([r["motion_checks"] for r in rr], 0.5), 0),
                "ompl_version": ver,
                "speedup_p50": _r(q50 / p50, 1) if q50 and p50 else None,
                "speedup_p95": _r(q95 / p95, 1) if q95 and p95 else None,
                "both_ok": len(both),
                "replan_both_ok_p50_ms": _r(_pct(b_rm, 0.5), 3),
                "rrtconnect_both_ok_p50_ms": _r(_pct(b_rr, 0.5), 2),
                "speedup_both_ok_p50": _r(float(np.median(np.asarray(b_rr) / np.asarray(b_rm))), 1) if both else None,
                "path_length_ratio_both_ok_p50": _r(
                    float(np.median([b["length"] / a["length"] for a, b in both if a["length"]])), 3
                ) if both else None,
                "hard_queries": len(hard),
                "replan_hard_p50_ms": _r(_pct([a["ms"] for a, _ in hard], 0.5), 3),
                "replan_hard_p95_ms": _r(_pct([a["ms"] for a, _ in hard], 0.95), 3),
                "replan_hard_success": _r(sum(a["ok"] for a, _ in hard) / len(hard), 4) if hard else None,
                "rrtconnect_hard_p50_ms": _r(_pct([b["ms"] for _, b in hard], 0.5), 2),
                "rrtconnect_hard_p95_ms": _r(_pct([b["ms"] for _, b in hard], 0.95), 2),
                "rrtconnect_hard_success": _r(sum(b["ok"] for _, b in hard) / len(hard), 4) if hard else None,
                "rrtconnect_wall_s": round(time.perf_counter() - t0, 1),
                "rrtconnect_note": (
                    "OMPL RRTConnect (default range), same exact capsule model, motions certified like "
                    "roadmap edges, simplifySolution on (included in rrtconnect_*; rrtconnect_solve_* without)"
                ),
            })  # fmt: skip
    res["host_load_1min_end"] = _load()
    res["wall_s"] = round(time.perf_counter() - wall0, 1)
    return res


def _f(x: Any, fmt: str = "{:.1f}") -> str:
    return "—" if x is None else fmt.format(x)


def _pc(x: Any) -> str:
    return "—" if x is None else f"{100.0 * x:.1f} %"


def _ratio(a: Any, b: Any) -> str:
    return f"{b / a:.1f}×" if a and b else "—"


def format_table(r: dict[str, Any]) -> str:
    """The human-readable report (wall-clock figures; CPU-time figures in brackets)."""
    L: list[str] = []
    L.append(
        f"multiflex bench motion — cell {r['cell']}, seed {r['seed']}, wall {r['wall_s']} s, "
        f"host load {r['host_load_1min_start']} → {r['host_load_1min_end']}"
    )
    L.append("")
    L.append(
        f"Local-planner period, 2 robots, T = {r['period_ms']} ms, {r['cycles']} cycles: collision rows in "
        f"{_pc(r['cycle_rows_active_fraction'])} of cycles (mean {r['cycle_rows_mean']} per period, both robots);"
    )
    L.append(
        f"  robot–robot distance p50 {r['cycle_robot_distance_p50_m']} m, min {r['cycle_min_robot_distance_m']} m, "
        f"cycles below d_eq − mu: {r['cycle_clearance_violations']}; QP fallbacks {r['cycle_qp_fallbacks']}"
    )
    L.append(
        f"  {'stage':36s} {'p50 µs':>8s} {'p99 µs':>8s}  {'[cpu p50':>9s} {'p99]':>7s}  target"
    )
    L.append(
        f"  {'cycle compute (update(), both)':36s} {_f(r['cycle_compute_p50_us']):>8s} {_f(r['cycle_compute_p99_us']):>8s}"
        f"  {_f(r['cycle_compute_cpu_p50_us']):>9s} {_f(r['cycle_compute_cpu_p99_us']):>7s}  p99 ≤ {_CYCLE_TARGET_US:.0f}"
    )
    for key, label in (("kinematics", "kinematics ×2"), ("distances", "distances (r–r ×2, statics ×2)"),
                       ("trajectory", "trajectory sample ×2")):  # fmt: skip
        L.append(
            f"    {label:34s} {_f(r[f'stage_{key}_p50_us']):>8s} {_f(r[f'stage_{key}_p99_us']):>8s}"
        )
    L.append(
        f"    {'QP, one robot':34s} {_f(r['qp_p50_us']):>8s} {_f(r['qp_p99_us']):>8s}"
        f"  {_f(r['qp_cpu_p50_us']):>9s} {_f(r['qp_cpu_p99_us']):>7s}  p99 ≤ {_QP_TARGET_US:.0f}"
    )
    L.append(f"    {'rows + glue (rest of the p50)':34s} {_f(r['stage_rows_and_glue_p50_us']):>8s}")
    L.append(
        f"  QP vs quadprog on the paper's 12-variable form: max rel. error {r['qp_max_rel_error']} over "
        f"{r['qp_compared']} problems ({r['qp_compared_with_rows']} with rows), p99 {r['qp_rel_error_p99']}, "
        f"status mismatches {r['qp_status_mismatches']}"
    )
    if r["qp_disagreements_over_1e-6"]:
        L.append(
            f"    {r['qp_disagreements_over_1e-6']} problems differ by > 1e-6; in {r['qp_disagreements_ours_optimal']} "
            "of them ours is feasible with an objective ≤ quadprog's (the reference is the less accurate one)"
        )
    L.append("")
    L.append(
        f"Replanning r1, r2 in random poses: {r['queries']} queries, roadmap {r['roadmap_vertices']} vertices / "
        f"{r['roadmap_edges']} edges ({'cached' if r['roadmap_from_cache'] else 'built now'}), occupancy inflated "
        f"{r['occupancy_inflate_m']} m, static margin {r['roadmap_margin_m']} m"
    )
    has = r.get("rrtconnect_p50_ms") is not None
    L.append(f"  {'':26s} {'roadmap':>12s} {'RRTConnect':>12s} {'ratio':>7s}")
    L.append(f"  {'all queries  p50 [ms]':26s} {_f(r['replan_p50_ms'], '{:.3f}'):>12s} {_f(r.get('rrtconnect_p50_ms')):>12s} "
             f"{_ratio(r['replan_p50_ms'], r.get('rrtconnect_p50_ms')):>7s}")  # fmt: skip
    L.append(f"  {'             p95 [ms]':26s} {_f(r['replan_p95_ms'], '{:.3f}'):>12s} {_f(r.get('rrtconnect_p95_ms')):>12s} "
             f"{_ratio(r['replan_p95_ms'], r.get('rrtconnect_p95_ms')):>7s}")  # fmt: skip
    L.append(
        f"  {'             success':26s} {_pc(r['replan_success']):>12s} {_pc(r.get('rrtconnect_success')):>12s}"
    )
    L.append(f"  {'  [cpu p50 / p95 ms]':26s} {_f(r['replan_cpu_p50_ms'], '{:.2f}'):>6s}/{_f(r['replan_cpu_p95_ms'], '{:.2f}'):<5s} "
             f"{_f(r.get('rrtconnect_cpu_p50_ms')):>6s}/{_f(r.get('rrtconnect_cpu_p95_ms')):<5s}")  # fmt: skip
    if has:
        L.append(f"  {'RRTConnect solve only p50/p95':30s} {'':8s} {r['rrtconnect_solve_p50_ms']:>6.1f}/{r['rrtconnect_solve_p95_ms']:<6.1f}"
                 f" (simplify p50 {r['rrtconnect_simplify_p50_ms']} ms)")  # fmt: skip
        L.append(
            f"  {'not direct (' + str(r['hard_queries']) + ') p50 [ms]':26s} {_f(r['replan_hard_p50_ms'], '{:.3f}'):>12s} "
            f"{_f(r['rrtconnect_hard_p50_ms']):>12s} {_ratio(r['replan_hard_p50_ms'], r['rrtconnect_hard_p50_ms']):>7s}"
        )
        L.append(
            f"  {'             p95 [ms]':26s} {_f(r['replan_hard_p95_ms'], '{:.3f}'):>12s} "
            f"{_f(r['rrtconnect_hard_p95_ms']):>12s} {_ratio(r['replan_hard_p95_ms'], r['rrtconnect_hard_p95_ms']):>7s}"
        )
        L.append(
            f"  {'             success':26s} {_pc(r['replan_hard_success']):>12s} {_pc(r['rrtconnect_hard_success']):>12s}"
        )
        L.append(
            f"  both solved {r['both_ok']}: median per-query speed-up {r['speedup_both_ok_p50']}×, "
            f"path length RRTConnect / roadmap {r['path_length_ratio_both_ok_p50']}"
        )
    L.append(
        f"  roadmap: invalidate p50 {r['replan_invalidate_p50_ms']} ms, plan p50 {r['replan_plan_p50_ms']} ms, "
        f"direct {_pc(r['replan_direct_fraction'])}, paths valid under the exact model {_pc(r['replan_paths_exact_valid'])}, "
        f"statuses {r['replan_status_counts']}; r2 rasterization p50 {r['occupancy_raster_p50_ms']} ms (not included)"
    )
    L.append(
        "  " + str(r.get("rrtconnect_note", "")) + (f" [ompl {r['ompl_version']}]" if has else "")
    )
    L.append(
        f"  targets (figures, not assertions): replan p95 ≤ {_REPLAN_TARGET_MS} ms and ≥ {_SPEEDUP_TARGET:.0f}× faster "
        "than RRTConnect at equal or better success"
    )
    return "\n".join(L)


def main(args: argparse.Namespace) -> int:
    """Entry point of ``multiflex bench motion`` (args: cell, queries, cycles, vertices, cache_dir, json;
    optional: seed, rrt_time_s, inflate_m, no_rrt, quiet)."""
    from multiflex_core.errors import MultiflexError

    try:
        res = run_bench(
            Path(args.cell),
            queries=int(args.queries),
            cycles=int(args.cycles),
            vertices=int(args.vertices),
            cache_dir=Path(args.cache_dir),
            seed=int(getattr(args, "seed", 0) or 0),
            rrt_time_s=float(getattr(args, "rrt_time_s", 1.0) or 1.0),
            inflate_m=float(getattr(args, "inflate_m", _INFLATE_M) or _INFLATE_M),
            rrt=not bool(getattr(args, "no_rrt", False)),
            progress=not bool(getattr(args, "quiet", False)),
        )
    except MultiflexError as exc:
        sys.stderr.write(f"bench motion: {exc}\n")
        return 2
    if args.json:
        print(json.dumps(res))
    else:
        print(format_table(res))
    return 0
