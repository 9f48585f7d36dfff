"""Episodes of the randomized safety / liveness campaign (``multiflex bench safety``).

Two kinds, each fully determined by ``(kind, cell, period, seed)`` (one
``np.random.Generator`` per episode, seeded from those), so any episode replays exactly:

*reference* episodes drive :class:`~multiflex_core.local_planner.LocalPlanner`, the
controller model (:mod:`multiflex_core.plant`) and the core
:class:`~multiflex_core.monitor.ClearanceMonitor` directly, with adversarial reactive
references at full speed (``speed_scale = 1``):

- ``fixture_line``: one robot, a straight joint-space line from near a fixture into it;
- ``head_on``: two robots aimed at the same point from either side;
- ``random_goals``: every robot a sequence of reachable goals — shared stations, crossing
  goals (another robot's stations), goals next to and into fixtures, random poses —
  each issued when the previous one ends or mid-motion.

*job* episodes generate a random valid job (random task DAG, allowed-robot sets, shared and
crossing stations, approach → NMA grasp → depart bundles, ``run_if`` branches, random RM
goals, part arrivals), run it in :class:`~multiflex_core.sim.Simulation` and classify it:
completed / failed with reasons / stalled (the time limit reached with tasks neither done nor
failed with a reason, or no task or sub-task changed state for ``STALL_S``). The time limit is
the planner's liveness bound (+ two planning cycles) or the episode's budget
(3 s + 1.5 x the serial estimate), whichever is longer: the liveness rule promises an end
within the planner's bound, and an episode cut before it would be classified before the
planner could fail a task with its reason; episodes that needed more than the budget are
counted as ``over_budget``.

Both kinds run under timing faults drawn from the episode's generator
(:class:`~multiflex_core.sim.FaultConfig`, plus the servo lag ``servo_tau_s``), and record
the measured joints, the reactive flags and the held-part flags of every period for the
independent :class:`~services.bench.coal_check.CoalChecker`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import CellConfig
    from multiflex_core.global_planner import GlobalPlanner
    from multiflex_core.robot import RobotModel

ROOT = Path(__file__).resolve().parents[2]
CELLS = ("deburr", "tri", "quad")
PERIODS_MS = (1.0, 4.0, 16.0)
KINDS = ("ref", "job")
REF_SCENARIOS = ("fixture_line", "head_on", "random_goals")

#: virtual duration of a reference episode per period [s] (1 ms episodes cost 4x per second)
REF_DURATION_S = {1.0: (0.2, 0.35), 4.0: (0.5, 0.9), 16.0: (1.5, 2.5)}
#: tasks of a generated job per period (a 1 ms job episode is one reactive-motion task:
#: 1 ms costs 16x the wall time of 16 ms per virtual second)
JOB_TASKS = {1.0: (1, 1), 4.0: (1, 2), 16.0: (1, 2)}
STALL_S = 10.0  #: no task or sub-task changed state for this long: stalled [s] (a Wait, a clearing
#: move and the re-entry into the same sub-task take several seconds; 4 s flagged such resolutions)


# --------------------------------------------------------------------------- identity


@dataclass(frozen=True, slots=True)
class EpisodeSpec:
    """One episode: ``ref-tri-4ms-123`` / ``job-quad-16ms-7``."""

    kind: str
    cell: str
    period_ms: float
    seed: int

    @property
    def id(self) -> str:
        return f"{self.kind}-{self.cell}-{self.period_ms:g}ms-{self.seed}"

    @classmethod
    def parse(cls, text: str) -> EpisodeSpec:
        kind, cell, per, seed = text.strip().split("-")
        if kind not in KINDS or not per.endswith("ms"):
            raise ValueError(f"not an episode id: {text!r} (e.g. ref-tri-4ms-12)")
        return cls(kind, cell, float(per[:-2]), int(seed))

    def rng(self) -> np.random.Generator:
        cell_code = sum((k + 1) * ord(c) for k, c in enumerate(self.cell))
        return np.random.default_rng(
            [int(self.seed), KINDS.index(self.kind), cell_code, int(round(self.period_ms * 1000))]
        )


#: liveness (job) episodes per cell cycle through these periods: 16 ms three times, 4 ms twice,
#: 1 ms once — a job needs seconds of virtual time and 1 ms costs 16x the wall time of 16 ms
#: per virtual second; the planner cycle (40 ms) is the same at every period
JOB_PERIOD_CYCLE_MS = (16.0, 4.0, 16.0, 1.0, 16.0, 4.0)


def campaign_specs(n_safety: int, n_liveness: int, seed0: int = 0) -> list[EpisodeSpec]:
    """The campaign's episodes: cells and periods cycled, seeds counted up.

    Safety (reference) episodes cycle every (cell, period) pair evenly; liveness (job)
    episodes cycle the cells evenly and the periods by :data:`JOB_PERIOD_CYCLE_MS`.
    """
    out = []
    combos = [(c, p) for p in PERIODS_MS for c in CELLS]
    for k in range(n_safety):
        c, p = combos[k % len(combos)]
        out.append(EpisodeSpec("ref", c, p, seed0 + k))
    jcombos = [(c, p) for p in JOB_PERIOD_CYCLE_MS for c in CELLS]
    for k in range(n_liveness):
        c, p = jcombos[k % len(jcombos)]
        out.append(EpisodeSpec("job", c, p, seed0 + k))
    return out


def cell_path(name: str) -> Path:
    return ROOT / "deploy" / "cells" / f"{name}.toml"


# --------------------------------------------------------------------------- faults


def draw_faults(rng: np.random.Generator, period_s: float) -> tuple[Any, float]:
    """A random timing-fault profile: (:class:`FaultConfig`, servo_tau_s)."""
    from multiflex_core.sim import FaultConfig

    if rng.random() < 0.15:
        return FaultConfig(), 0.0
    k_miss = max(1, int(round(0.012 / period_s)))  # a missed stretch of up to ~12 ms (>= 1 period)
    # rounded, so the printed replay command (--faults, --servo-tau-ms) gives the same floats
    cfg = FaultConfig(
        state_delay_prob=round(float(rng.uniform(0.0, 0.3)), 4),
        state_delay_max=int(rng.integers(1, 5)),
        state_drop_prob=round(float(rng.uniform(0.0, 0.1)), 4),
        miss_prob=round(float(rng.uniform(0.0, 0.03)), 4),
        miss_max=int(rng.integers(1, k_miss + 1)) if k_miss > 1 else 1,
        plan_latency_max=int(rng.integers(0, 4)),
    )
    tau_ms = round(float(rng.uniform(0.0, min(2000.0 * period_s, 20.0))), 3) if rng.random() < 0.5 else 0.0
    return cfg, tau_ms / 1000.0


# --------------------------------------------------------------------------- per-worker cell data


def _memo_structural_pairs() -> None:
    """Memoize :func:`multiflex_core.monitor.structural_static_pairs` in this process.

    The local planner and the monitor sample the joint range at construction (64 seeded
    configurations per robot, ~0.1 s each); the result is a pure function of the robot's
    placement and capsules, the statics, ``d_react`` and the generator's state, so it is
    cached on exactly those, and the generator is left in the state the call leaves it in.
    Results are bit-identical to a fresh process (``multiflex simulate`` replays match).
    """
    from multiflex_core import monitor

    if getattr(monitor.structural_static_pairs, "_memo", False):
        return
    orig = monitor.structural_static_pairs
    memo: dict[tuple[Any, ...], tuple[NDArray[np.bool_], Any]] = {}

    def cached(robot: Any, statics: Any, d_react: float, rng: np.random.Generator, samples: int = 64) -> NDArray[np.bool_]:
        key = (
            robot.description_path, robot.base_in_world.tobytes(), robot.capsule_radius.tobytes(),
            np.asarray(robot.fixed_capsules).tobytes(),
            statics.capsule_a.tobytes(), statics.capsule_b.tobytes(), statics.capsule_r.tobytes(),
            statics.box_center.tobytes(), statics.box_rot.tobytes(), statics.box_half.tobytes(),
            float(d_react), int(samples), repr(rng.bit_generator.state),
        )  # fmt: skip
        hit = memo.get(key)
        if hit is None:
            mask = orig(robot, statics, d_react, rng, samples)
            memo[key] = (mask.copy(), rng.bit_generator.state)
            return mask
        rng.bit_generator.state = hit[1]
        return hit[0].copy()

    cached._memo = True  # type: ignore[attr-defined]
    monitor.structural_static_pairs = cached  # type: ignore[assignment]


class CellContext:
    """What a worker keeps per cell: the cell, its roadmaps (loaded once), models for
    generation, the job-validation view and the coal checker."""

    def __init__(self, name: str, cache_dir: Path) -> None:
        from multiflex_core.cell import CellInfoView, load_cell
        from multiflex_core.local_planner import LocalPlannerConfig
        from multiflex_core.sim import build_global_planners

        from .coal_check import CoalChecker

        _memo_structural_pairs()
        self.name = name
        self.path = cell_path(name)
        self.cell: CellConfig = load_cell(self.path)
        self.names = self.cell.robot_names
        self.lp_cfg = LocalPlannerConfig.from_mapping(dict(self.cell.local_planner))
        self.statics = self.cell.build_statics()
        self.gen_models: dict[str, RobotModel] = {n: self.cell.build_robot(n) for n in self.names}
        self.homes = {n: self.cell.robot(n).home_q() for n in self.names}
        self.info = CellInfoView(self.cell)
        self._planners: dict[str, GlobalPlanner] | None = None
        self.cache_dir = cache_dir
        self.checker = CoalChecker(self.cell, self.names, self.lp_cfg.d_eq, self.lp_cfg.mu)
        self._models: dict[str, list[RobotModel]] = {}
        self._build = build_global_planners

    @property
    def planners(self) -> dict[str, GlobalPlanner]:
        if self._planners is None:
            models = {n: self.cell.build_robot(n) for n in self.names}
            self._planners = self._build(self.cell, models, self.cache_dir)
        for p in self._planners.values():
            p.robot.set_holding(False)
        return self._planners

    def models(self, role: str) -> list[RobotModel]:
        """Robot models for one role (``lp``, ``mon``), reused across episodes (held part off)."""
        if role not in self._models:
            self._models[role] = [self.cell.build_robot(n) for n in self.names]
        for m in self._models[role]:
            m.set_holding(False)
        return self._models[role]

    # ---- generation helpers
    def ik(self, robot: str, xyz: Any, rpy_deg: Any = (180.0, 0.0, 0.0), seed_q: Any = None) -> NDArray[np.float64] | None:
        from multiflex_core.cell import pose_from_xyz_rpy

        T = pose_from_xyz_rpy(np.asarray(xyz, float), np.radians(np.asarray(rpy_deg, float)))
        q0 = self.homes[robot] if seed_q is None else seed_q
        r = self.gen_models[robot].ik(T, q0)
        return np.asarray(r.q, dtype=float) if r.ok else None

    def tool_xyz(self, robot: str, q: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(self.gen_models[robot].tool_pose(q)[:3, 3], dtype=float)

    def stations_for(self, robot: str) -> list[str]:
        return [s.name for s in self.cell.stations.values() if s.robots is None or robot in s.robots]

    def static_points(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A point on top of / inside a random non-table fixture (or on the table)."""
        specs = [s for s in self.cell.statics if s.name != "table"] or list(self.cell.statics)
        s = specs[int(rng.integers(len(specs)))]
        if s.kind == "box":
            h = np.asarray(s.half_extents)
            p = np.asarray(s.center) + rng.uniform(-0.6, 0.6, 3) * h
            p[2] = s.center[2] + h[2] * rng.uniform(0.0, 1.0)
            if s.name == "table":
                p[2] = 0.0
            return p
        a = np.asarray(s.center if s.kind == "sphere" else s.a, float)
        b = np.asarray(s.center if s.kind == "sphere" else s.b, float)
        return a + rng.uniform(0.3, 1.0) * (b - a)


# --------------------------------------------------------------------------- recording


class Recorder:
    """Measured joints, reactive and held-part flags per sample (sample 0 = the start)."""

    def __init__(self, q0: NDArray[np.float64], n_max: int) -> None:
        R = q0.shape[0]
        self.Q = np.zeros((n_max + 2, R, 6))
        self.reactive = np.ones((n_max + 2, R), dtype=bool)
        self.holding = np.zeros((n_max + 2, R), dtype=bool)
        self.Q[0] = q0
        self.k = 1

    def add(self, q: NDArray[np.float64], reactive: NDArray[np.bool_], holding: NDArray[np.bool_]) -> None:
        if self.k < self.Q.shape[0]:
            self.Q[self.k] = q
            self.reactive[self.k] = reactive
            self.holding[self.k] = holding
            self.k += 1

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        return self.Q[: self.k], self.reactive[: self.k], self.holding[: self.k]


# --------------------------------------------------------------------------- reference episodes


@dataclass(slots=True)
class _Goal:
    t: float  # issue time [s]
    robot: int
    q: NDArray[np.float64]
    after_done: bool  # issue when the robot's previous goal is done (else at t)
    what: str


def _start_clear(ctx: CellContext, q0: NDArray[np.float64], margin: float = 0.02) -> bool:
    """Whether a start (R, 6) keeps every robot–robot and robot–static distance above d_eq + margin."""
    ch = ctx.checker
    R = q0.shape[0]
    caps = [g.model.capsules(q0[i]) for i, g in enumerate(ch.geoms)]
    act = [g.active(False) for g in ch.geoms]
    need = ctx.lp_cfg.d_eq + margin
    for i in range(R):
        if ch.robot_static(i, caps[i], act[i]) < need:
            return False
        for j in range(i + 1, R):
            if ch.robot_robot(i, caps[i], act[i], j, caps[j], act[j]) < need:
                return False
    return True


def _reference_script(ctx: CellContext, rng: np.random.Generator, duration: float) -> tuple[str, NDArray[np.float64], list[_Goal]]:
    """(scenario, start joints (R, 6), goals); the start is clear of everything by > d_eq."""
    for _ in range(20):
        scenario, q0, goals = _draw_script(ctx, rng, duration)
        if _start_clear(ctx, q0):
            return scenario, q0, goals
    names = ctx.names
    return "none", np.array([ctx.homes[n] for n in names]), []


def _draw_script(ctx: CellContext, rng: np.random.Generator, duration: float) -> tuple[str, NDArray[np.float64], list[_Goal]]:
    names = ctx.names
    R = len(names)
    q_start = np.array([ctx.homes[n] for n in names])
    scenario = REF_SCENARIOS[int(rng.integers(len(REF_SCENARIOS)))]
    goals: list[_Goal] = []
    if scenario == "fixture_line":
        i = int(rng.integers(R))
        n = names[i]
        for _ in range(30):
            p = ctx.static_points(rng)
            p_t = p + np.array([0.0, 0.0, rng.uniform(-0.05, 0.02)])
            q_t = ctx.ik(n, p_t, (180.0 + rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-180, 180)))
            if q_t is None:
                continue
            # start 10-35 cm back from the fixture (up and towards the base), at rest
            base = np.asarray(ctx.cell.robot(n).base_xyz)
            back = base - p
            back[2] = 0.0
            back = back / (np.linalg.norm(back) + 1e-9)
            d = rng.uniform(0.08, 0.12 + 0.2 * min(1.0, duration))
            p_s = p + d * (0.6 * back + np.array([0.0, 0.0, 0.8]))
            q_s = ctx.ik(n, p_s, (180.0, 0.0, 0.0), seed_q=q_t)
            if q_s is None:
                continue
            q_start[i] = q_s
            goals.append(_Goal(0.0, i, q_t, False, f"{n}: line into the fixture at {np.round(p_t, 3).tolist()}"))
            break
    elif scenario == "head_on":
        i, j = (int(x) for x in rng.choice(R, size=2, replace=False))
        ni, nj = names[i], names[j]
        bi = np.asarray(ctx.cell.robot(ni).base_xyz)
        bj = np.asarray(ctx.cell.robot(nj).base_xyz)
        for _ in range(30):
            mid = 0.5 * (bi + bj) + np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), rng.uniform(0.15, 0.45)])
            u = (bj - bi) / np.linalg.norm(bj - bi)
            gap = rng.uniform(0.08, 0.12 + 0.15 * min(1.0, duration))
            p_i = mid - gap * u
            p_j = mid + gap * u
            rpy_i = (180.0, 0.0, 0.0) if rng.random() < 0.5 else (rng.uniform(120, 240), rng.uniform(-40, 40), 0.0)
            qi_s = ctx.ik(ni, p_i, (180.0, 0.0, 0.0))
            qj_s = ctx.ik(nj, p_j, (180.0, 0.0, 0.0))
            # each aims through the other's start (crossing head-on)
            qi_t = ctx.ik(ni, mid + rng.uniform(0.05, 0.25) * u, rpy_i, seed_q=qi_s)
            qj_t = ctx.ik(nj, mid - rng.uniform(0.05, 0.25) * u, (180.0, 0.0, 0.0), seed_q=qj_s)
            if qi_s is None or qj_s is None or qi_t is None or qj_t is None:
                continue
            q_start[i], q_start[j] = qi_s, qj_s
            goals.append(_Goal(0.0, i, qi_t, False, f"{ni}: head-on towards {nj}"))
            goals.append(_Goal(float(rng.uniform(0.0, 0.05)), j, qj_t, False, f"{nj}: head-on towards {ni}"))
            break
    else:  # random_goals
        for i, n in enumerate(names):
            t = float(rng.uniform(0.0, 0.2 * duration))
            for _g in range(int(rng.integers(1, 4))):
                q_t, what = _random_goal(ctx, rng, n)
                if q_t is None:
                    continue
                after = bool(rng.random() < 0.5)
                goals.append(_Goal(t, i, q_t, after, f"{n}: {what}"))
                t += float(rng.uniform(0.1, 0.5) * duration)
    return scenario, q_start, goals


def _random_goal(ctx: CellContext, rng: np.random.Generator, robot: str) -> tuple[NDArray[np.float64] | None, str]:
    """A reachable goal: a (shared / crossing) station, a pose next to / into a fixture, a random pose."""
    kind = rng.random()
    for _ in range(20):
        if kind < 0.45:
            # any station the robot can reach (its own, shared, or another robot's: crossing)
            st = list(ctx.cell.stations.values())[int(rng.integers(len(ctx.cell.stations)))]
            dz = float(rng.choice([0.0, 0.08, 0.10, rng.uniform(-0.06, 0.2)]))
            p = np.asarray(st.xyz) + np.array([0.0, 0.0, dz])
            q = ctx.ik(robot, p, st.rpy_deg)
            if q is not None:
                return q, f"station {st.name} {dz:+.3f} m"
        elif kind < 0.75:
            p = ctx.static_points(rng) + np.array([0.0, 0.0, rng.uniform(-0.03, 0.06)])
            q = ctx.ik(robot, p, (180.0, 0.0, rng.uniform(-180, 180)))
            if q is not None:
                return q, f"next to a fixture at {np.round(p, 3).tolist()}"
        else:
            b = np.asarray(ctx.cell.robot(robot).base_xyz)
            p = b + np.array([*rng.uniform(-0.6, 0.6, 2), rng.uniform(0.05, 0.6)])
            q = ctx.ik(robot, p, (rng.uniform(90, 270), rng.uniform(-60, 60), rng.uniform(-180, 180)))
            if q is not None:
                return q, f"random pose at {np.round(p, 3).tolist()}"
    return None, ""


def run_reference(ctx: CellContext, spec: EpisodeSpec, check: bool = True) -> dict[str, Any]:
    """One reference episode (see the module docstring)."""
    from multiflex_core.local_planner import (
        LocalPlanner,
        LocalPlannerInput,
        LocalPlannerOutput,
        RobotPhase,
    )
    from multiflex_core.monitor import ClearanceMonitor
    from multiflex_core.plant import PlantParams, PlantState, step
    from multiflex_core.sim import TimingFaults

    rng = spec.rng()
    T = spec.period_ms / 1000.0
    lo, hi = REF_DURATION_S[spec.period_ms]
    duration = float(rng.uniform(lo, hi))
    scenario, q0, goals = _reference_script(ctx, rng, duration)
    fcfg, tau = draw_faults(rng, T)
    from dataclasses import replace

    lp_cfg = replace(ctx.lp_cfg, period_s=T)
    R = len(ctx.names)
    lp_models = ctx.models("lp")
    mon_models = ctx.models("mon")
    local = LocalPlanner(lp_models, ctx.statics, lp_cfg)
    monitor = ClearanceMonitor(
        mon_models, ctx.statics, lp_cfg.d_eq, lp_cfg.mu, d_react=lp_cfg.d_react, decimate=10**9
    )
    plants = [PlantState(q0[i].copy()) for i in range(R)]
    params = [PlantParams.from_model(m, tau_s=tau) for m in lp_models]
    faults = TimingFaults(fcfg, rng, R)
    inp = LocalPlannerInput.zeros(R)
    out = LocalPlannerOutput.zeros(R)
    for i in range(R):
        local.resync(i, plants[i].q)
        out.q_cmd[i] = plants[i].q
    n_steps = int(round(duration / T))
    rec = Recorder(q0, n_steps)
    reactive = np.ones(R, dtype=bool)
    holding = np.zeros(R, dtype=bool)
    q_true = np.zeros((R, 6))
    dq_true = np.zeros((R, 6))
    pending: list[tuple[int, int, int, NDArray[np.float64]]] = []  # (due step, robot, seq, q goal)
    todo = sorted(goals, key=lambda g: g.t)
    last_due = [0] * R
    busy = [False] * R  # a goal issued and not done
    seq = 0
    for k in range(n_steps):
        t = k * T
        for i in range(R):
            q_true[i] = plants[i].q
            dq_true[i] = plants[i].dq
        faults.push_state(q_true, dq_true)
        q_seen, dq_seen = faults.delivered()
        runs = faults.loop_runs()
        # the reference source (a planner) issues goals on time, or when the previous is done
        rest = []
        for g in todo:
            if g.t <= t + 1e-12 and not (g.after_done and busy[g.robot]):
                seq += 1
                due = max(k + faults.plan_delay(), last_due[g.robot])
                last_due[g.robot] = due
                pending.append((due, g.robot, seq, g.q))
                busy[g.robot] = True
            else:
                rest.append(g)
        todo = rest
        if runs and pending:
            keep = []
            for due, i, s, qg in pending:
                if due > k:
                    keep.append((due, i, s, qg))
                    continue
                local.set_plan(i, s, np.vstack([plants[i].q, qg]), reactive=True, speed_scale=1.0)
            pending = keep
        if runs:
            inp.t = t
            inp.q[:] = q_seen
            inp.dq[:] = dq_seen
            local.update(inp, out)
            for i in range(R):
                if out.done_seq[i] or out.phase[i] == int(RobotPhase.DONE):
                    busy[i] = any(p[1] == i for p in pending)
        for i in range(R):
            step(plants[i], out.q_cmd[i], T, params[i])
            q_true[i] = plants[i].q
        monitor.update(t + T, q_true, reactive)
        rec.add(q_true, reactive, holding)
        if not todo and not pending and not any(busy) and all(p.is_at_rest(1e-3) for p in plants) and k * T > 0.2:
            break
    counters = local.counters()
    res: dict[str, Any] = {
        "id": spec.id,
        "kind": "ref",
        "cell": spec.cell,
        "period_ms": spec.period_ms,
        "seed": spec.seed,
        "scenario": scenario,
        "goals": [g.what for g in goals],
        "faults": fcfg.spec(),
        "servo_tau_s": tau,
        "sim_time_s": round(rec.k * T, 4),
        "periods": rec.k - 1,
        "monitor": {
            "violations": int(monitor.violations),
            "separation_violations": int(monitor.separation_violations),
            "clearance_violations": int(monitor.clearance_violations),
            "min_separation_m": _fin(monitor.min_separation),
            "min_clearance_m": _fin(monitor.min_clearance),
        },
        "qp_fallbacks": int(counters["qp_fallbacks"]),
        "qp_failures": int(counters["qp_failures"]),
        "local_planner_faults": int(counters["faults"]),
        "fault_counters": faults.counters(),
        "outcome": "n/a",
        "replay": f"multiflex bench safety --replay {spec.id}",
    }
    if check:
        res["coal"] = ctx.checker.check(*rec.arrays()).to_dict()
    return res


def _fin(x: float) -> float | None:
    return round(float(x), 5) if math.isfinite(x) else None


# --------------------------------------------------------------------------- job episodes


def _bundle(station: str, action: str, dur: float, bid: str, outcomes: list[str] | None = None, outcome: str | None = None) -> list[dict[str, Any]]:
    nma: dict[str, Any] = {"type": "NMA", "label": action, "bundle": bid, "action": action, "duration_s": dur}
    if outcomes:
        nma["outcomes"] = outcomes
        nma["simulated_outcome"] = outcome
    return [
        {"type": "RM", "label": f"above {station}", "goal": {"station": station, "offset_z": 0.08}},
        {"type": "NRM", "label": "down", "bundle": bid, "to": {"station": station}, "speed": 0.3, "speed_mps": 0.25},
        nma,
        {"type": "NRM", "label": "up", "bundle": bid, "to": {"station": station, "offset_z": 0.08}, "speed": 0.3, "speed_mps": 0.25},
    ]


def random_job(ctx: CellContext, rng: np.random.Generator, period_ms: float) -> tuple[dict[str, Any], float]:
    """A random valid job mapping (see the module docstring) and its nominal serial duration [s]."""
    names = list(ctx.names)
    stations = list(ctx.cell.stations.values())
    shared = [s for s in stations if s.robots is None or len(s.robots) > 1]
    lo, hi = JOB_TASKS[period_ms]
    n_tasks = int(rng.integers(lo, hi + 1))
    tasks: list[dict[str, Any]] = []
    robots_of: dict[str, list[str]] = {}
    events: list[dict[str, Any]] = []
    serial = 0.0
    k = 0
    while len(tasks) < n_tasks:
        k += 1
        tid = f"t{k}"
        pattern = "rm" if period_ms < 2.0 else rng.choice(["bundle", "rm", "inspect"], p=[0.45, 0.35, 0.2])
        # a station: shared ones more often (several robots may take the task)
        pool = shared if (shared and rng.random() < 0.7) else stations
        st = pool[int(rng.integers(len(pool)))]
        allowed = [r for r in names if st.robots is None or r in st.robots]
        task: dict[str, Any] = {"id": tid}
        subs: list[dict[str, Any]]
        if pattern == "bundle":
            subs = _bundle(st.name, "grasp", round(float(rng.uniform(0.2, 0.6)), 3), "b")
            serial += 2.0 + 1.0 + 1.0 + subs[2]["duration_s"]
        elif pattern == "inspect":
            outcome = str(rng.choice(["pass", "reject"]))
            subs = _bundle(st.name, "inspect", round(float(rng.uniform(0.2, 0.5)), 3), "i", ["pass", "reject"], outcome)
            serial += 4.0 + subs[2]["duration_s"]
        else:
            subs = []
            for _ in range(1 if period_ms < 2.0 else int(rng.integers(1, 3))):
                g, cand = _random_rm_goal(ctx, rng, allowed)
                if g is None:
                    continue
                allowed = cand
                subs.append({"type": "RM", "label": "goal", "goal": g})
                serial += 2.0
            if rng.random() < 0.3:
                d = round(float(rng.uniform(0.1, 0.6)), 3)
                subs.append({"type": "Idle", "duration_s": d})
                serial += d
            if not subs:
                continue
        # allowed robots: a random non-empty subset of those that can
        if len(allowed) > 1 and rng.random() < 0.4:
            m = int(rng.integers(1, len(allowed) + 1))
            allowed = sorted(rng.choice(allowed, size=m, replace=False).tolist(), key=names.index)
        deps = [t["id"] for t in tasks if rng.random() < 0.35 and "run_if" not in t]
        # pin to the robot of a dependency that may only use robots this task allows
        pin = [d for d in deps if set(robots_of[d]) <= set(allowed) and rng.random() < 0.5]
        if pin:
            task["same_robot_as"] = pin[0]
            allowed = list(robots_of[pin[0]])
        task["robots"] = allowed
        if deps:
            task["depends_on"] = deps
        if rng.random() < 0.4:
            ev = f"part_{len(events) + 1}_arrived"
            events.append({"name": ev, "at_s": round(float(rng.uniform(0.0, 1.5)), 3)})
            task["wait_event"] = ev
        task["subtasks"] = subs
        tasks.append(task)
        robots_of[tid] = allowed
        if pattern == "inspect" and period_ms >= 2.0:
            # branches: one task per outcome, each an RM to a station the inspecting robots reach
            for outc in ("pass", "reject"):
                if rng.random() < 0.3:
                    continue
                ok = [s for s in stations if all(s.robots is None or r in s.robots for r in allowed)]
                if not ok:
                    continue
                s2 = ok[int(rng.integers(len(ok)))]
                k += 1
                bid = f"t{k}"
                tasks.append({
                    "id": bid, "robots": list(allowed), "same_robot_as": tid,
                    "run_if": {"task": tid, "outcome": outc}, "depends_on": [tid],
                    "subtasks": [{"type": "RM", "label": f"{outc} -> {s2.name}", "goal": {"station": s2.name, "offset_z": 0.10}}],
                })  # fmt: skip
                robots_of[bid] = list(allowed)
                serial += 2.0
    job: dict[str, Any] = {
        "job": {"name": "campaign", "description": "generated by multiflex bench safety"},
        "tasks": tasks,
    }
    if events:
        job["events"] = events
    return job, serial


def _random_rm_goal(ctx: CellContext, rng: np.random.Generator, allowed: list[str]) -> tuple[dict[str, Any] | None, list[str]]:
    """A random RM goal and the allowed robots that can reach it."""
    u = rng.random()
    if u < 0.5:
        st = list(ctx.cell.stations.values())[int(rng.integers(len(ctx.cell.stations)))]
        cand = [r for r in allowed if st.robots is None or r in st.robots]
        if not cand:
            return None, allowed
        dz = round(float(rng.choice([0.08, 0.10, rng.uniform(0.03, 0.2)])), 3)
        return {"station": st.name, "offset_z": dz}, cand
    # a random pose: next to a fixture or anywhere; robots whose IK reaches it
    if u < 0.75:
        p = ctx.static_points(rng) + np.array([0.0, 0.0, rng.uniform(0.06, 0.15)])
    else:
        r0 = allowed[int(rng.integers(len(allowed)))]
        p = np.asarray(ctx.cell.robot(r0).base_xyz) + np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(0.1, 0.5)])
    rpy = [180.0, 0.0, round(float(rng.uniform(-180, 180)), 2)]
    cand = [r for r in allowed if ctx.ik(r, p, rpy) is not None]
    if not cand:
        return None, allowed
    return {"xyz": [round(float(x), 4) for x in p], "rpy_deg": rpy}, cand


def generate_job(ctx: CellContext, spec: EpisodeSpec) -> tuple[dict[str, Any], Any, float, dict[str, Any]]:
    """(job mapping, validated JobSpec, serial estimate [s], sim settings) of a job episode."""
    from multiflex_core.errors import MultiflexError
    from multiflex_core.job_file import parse_job

    rng = spec.rng()
    last: Exception | None = None
    for _ in range(20):
        mapping, serial = random_job(ctx, rng, spec.period_ms)
        try:
            job = parse_job(mapping, ctx.info)
            break
        except MultiflexError as exc:  # e.g. a pose one of the allowed robots cannot reach
            last = exc
    else:  # pragma: no cover - generator bug
        raise RuntimeError(f"{spec.id}: no valid job in 20 draws: {last}")
    T = spec.period_ms / 1000.0
    fcfg, tau = draw_faults(rng, T)
    settings = {
        "period_s": T,
        "arrival_jitter_s": round(float(rng.uniform(0.0, 1.0)), 3),
        "max_time_s": round(3.0 + 1.5 * serial, 2),
        "servo_tau_s": tau,
        "servo_tau_ms": round(tau * 1000.0, 3),
        "faults": fcfg,
    }
    return mapping, job, serial, settings


class _Stalled(Exception):
    pass


def run_job(ctx: CellContext, spec: EpisodeSpec, check: bool = True) -> dict[str, Any]:
    """One job episode (see the module docstring)."""
    from multiflex_core.sim import SimConfig, Simulation

    mapping, job, serial, st = generate_job(ctx, spec)
    cfg = SimConfig(
        seed=spec.seed,
        period_s=st["period_s"],
        arrival_jitter_s=st["arrival_jitter_s"],
        max_time_s=st["max_time_s"],
        run_to_liveness_bound=True,
        servo_tau_s=st["servo_tau_s"],
        faults=st["faults"] if st["faults"].active else None,
        cache_dir=ctx.cache_dir,
    )
    sim = Simulation(ctx.cell, job, cfg, planners=ctx.planners)
    R = len(sim.names)
    q0 = np.array([p.q for p in sim.plants])
    # the episode runs to the planner's liveness bound at least (DESIGN.md "Safety and
    # liveness": a job completes or fails tasks with reasons *within that bound*); the
    # campaign's own budget (3 s + 1.5 x the serial estimate) is reported as ``over_budget``
    n_max = sim.max_steps()
    t_limit = round((n_max - 1) * sim.T, 6)
    rec = Recorder(q0, n_max + 2)
    hold = np.zeros(R, dtype=bool)
    prog: dict[str, Any] = {"key": None, "t": 0.0, "next": 0.5}

    def probe(t: float, s: Simulation) -> None:
        for i in range(R):
            hold[i] = s.monitor.robots[i].holding
        rec.add(np.array([p.q for p in s.plants]), s.reactive, hold)
        if t >= prog["next"]:
            # progress: a task changed state, or a robot moved on to another sub-task (a Wait,
            # a park or a re-entry into the same sub-task is not progress)
            prog["next"] = t + 0.5
            st = s.planner.status()
            key = (
                tuple(sorted(st["tasks"].items())),
                tuple((r, v["task"], v["subtask"]) for r, v in sorted(st["robots"].items())),
            )
            if key != prog["key"]:
                prog["key"], prog["t"] = key, t
            elif t - prog["t"] > STALL_S:
                raise _Stalled

    stalled_early = False
    try:
        summary = sim.run(probe=probe).summary
    except _Stalled:
        stalled_early = True
        summary = sim._result(rec.k - 1).summary  # noqa: SLF001 - the same summary, cut short
    total = int(summary["total_tasks"])
    ended = int(summary["completed_tasks"]) + int(summary["skipped_tasks"]) + int(summary.get("failed_tasks", 0))
    failed = summary.get("failed", [])
    if stalled_early:
        outcome, why = "stalled", f"no task or sub-task changed state for {STALL_S:g} s (at {rec.k * sim.T:.1f} s)"
    elif ended < total or summary.get("incomplete"):
        outcome, why = "stalled", f"time limit {t_limit:g} s reached with {total - ended} of {total} tasks open"
    elif failed and all(f.get("reason") for f in failed):
        outcome, why = "failed_with_reason", "; ".join(f"{f['task']}: {f['reason']}" for f in failed)[:300]
    elif failed:
        outcome, why = "stalled", "tasks failed without a reason"
    else:
        outcome, why = "completed", ""
    fspec = st["faults"].spec()
    sim_args = (
        f"--seed {spec.seed} --period-ms {spec.period_ms:g} --max-time {t_limit!r} "
        f"--arrival-jitter {cfg.arrival_jitter_s!r} --servo-tau-ms {st['servo_tau_ms']!r} --faults {fspec}"
    )
    res: dict[str, Any] = {
        "id": spec.id,
        "kind": "job",
        "cell": spec.cell,
        "period_ms": spec.period_ms,
        "seed": spec.seed,
        "tasks": total,
        "serial_estimate_s": round(serial, 2),
        "faults": fspec,
        "servo_tau_s": cfg.servo_tau_s,
        "sim_time_s": summary.get("sim_time_s"),
        "periods": summary.get("periods"),
        "budget_s": cfg.max_time_s,
        "liveness_bound_s": sim.planner.liveness_bound_s,
        "over_budget": bool(float(summary.get("sim_time_s") or 0.0) > cfg.max_time_s),
        "outcome": outcome,
        "why": why,
        "monitor": {
            "violations": int(summary["clearance_violations"]),
            "separation_violations": int(summary["separation_violations"]),
            "clearance_violations": int(summary["static_clearance_violations"]),
            "min_separation_m": summary["min_separation_m"],
            "min_clearance_m": summary["min_clearance_m"],
        },
        "qp_fallbacks": int(summary.get("qp_fallbacks", 0)),
        "qp_failures": int(summary.get("qp_failures", 0)),
        "local_planner_faults": int(summary.get("local_planner_faults", 0)),
        "standoffs_detected": int(summary.get("standoffs_detected", 0)),
        "standoffs_resolved": int(summary.get("standoffs_resolved", 0)),
        "standoffs_unresolved": int(summary.get("standoffs_unresolved", 0)),
        "fault_counters": summary.get("faults", {}),
        "job": mapping,
        "simulate_args": sim_args,
        "replay": f"multiflex bench safety --replay {spec.id}",
    }
    if check:
        res["coal"] = ctx.checker.check(*rec.arrays()).to_dict()
    return res


def run_episode(ctx: CellContext, spec: EpisodeSpec, check: bool = True) -> dict[str, Any]:
    return run_reference(ctx, spec, check) if spec.kind == "ref" else run_job(ctx, spec, check)


# --------------------------------------------------------------------------- TOML out


def to_toml(mapping: dict[str, Any]) -> str:
    """A generated job mapping as TOML (tables, arrays of tables, inline values)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(float(v)) if isinstance(v, float) else str(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    lines: list[str] = []
    for key, v in mapping.items():
        if isinstance(v, dict):
            lines.append(f"[{key}]")
            lines += [f"{k} = {val(x)}" for k, x in v.items()]
            lines.append("")
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines.append(f"[[{key}]]")
                for k, x in item.items():
                    if k == "subtasks":
                        lines.append("subtasks = [")
                        lines += [f"  {val(s)}," for s in x]
                        lines.append("]")
                    else:
                        lines.append(f"{k} = {val(x)}")
                lines.append("")
        else:
            lines.append(f"{key} = {val(v)}")
    return "\n".join(lines) + "\n"
