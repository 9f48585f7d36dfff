"""Lockstep simulation: the whole cell in one process, in virtual time.

The *same* objects the services run — :class:`~multiflex_core.planner.CellPlanner` (Task
Planner, Motion Coordinator, Global Planners) and
:class:`~multiflex_core.local_planner.LocalPlanner` — plus the controller's servo model
(:mod:`multiflex_core.plant`) and the independent
:class:`~multiflex_core.monitor.ClearanceMonitor`, advanced by a
:class:`~multiflex_core.clock.VirtualClock`:

    every period T:   local planner update → plant step per robot → monitor sample
                      → sub-tasks the local planner finished go back to the planner
    every cycle:      planner cycle (also right after an event) → new plans to the local planner

Deterministic for a seed: the seed only varies the part arrival times (uniform jitter of
up to ``arrival_jitter_s`` on each timed event) and, when :class:`FaultConfig` turns them on,
the timing faults.

Timing faults (``SimConfig.faults``, all off by default; drawn from the seed's
``np.random.Generator`` after the arrival times, so a seed replays them exactly):

- *stale state*: per period and robot, the controller state delivered to the local planner
  and the planner is ``1..state_delay_max`` periods old (probability ``state_delay_prob``)
  or not delivered at all (``state_drop_prob``: the last delivered state is seen again);
- *missed periods*: with probability ``miss_prob`` per period the loop misses
  ``1..miss_max`` periods: the local planner does not run, the controllers hold their last
  setpoint (the plant keeps tracking it), plans and events wait for the next period it runs;
- *servo lag*: ``servo_tau_s`` > 0 in :class:`SimConfig` (first-order lag of the controller);
- *plan latency*: every plan reaches the local planner ``0..plan_latency_max`` periods
  after the planner cycle that made it (in order per robot).

The clearance monitor always samples the true plant state.

The summary (``SimResult.summary``) is a JSON-able dict with at least
``completed_tasks``, ``total_tasks``, ``skipped_tasks``, ``cycle_time_s``,
``min_separation_m``, ``min_clearance_m``, ``clearance_violations``, ``deadlock``,
``deadlocks_resolved``, ``waits``, ``qp_failures``, ``per_robot`` and ``timeline``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .clock import VirtualClock
from .local_planner import (
    LocalPlanner,
    LocalPlannerConfig,
    LocalPlannerInput,
    LocalPlannerOutput,
    RobotPhase,
)
from .monitor import ClearanceMonitor
from .planner import CellPlanner, interlock_zone_of
from .plant import PlantParams, PlantState, step

if TYPE_CHECKING:  # pragma: no cover
    from .cell import CellConfig
    from .global_planner import GlobalPlanner
    from .robot import RobotModel
    from .tasks import JobSpec

__all__ = [
    "FaultConfig",
    "SimConfig",
    "SimResult",
    "Simulation",
    "TimingFaults",
    "build_global_planners",
    "interlock_zone_of",
]

MODES = ("multiflex", "single", "interlock")


@dataclass(frozen=True, slots=True)
class FaultConfig:
    """Timing faults of the lockstep simulation (see the module docstring). All off by default.

    Attributes:
        state_delay_prob: per period and robot, probability that the delivered controller
            state is old.
        state_delay_max: how old, at most [periods] (uniform in 1..max).
        state_drop_prob: per period and robot, probability that no state is delivered (the
            last delivered one is seen again).
        miss_prob: per period, probability that the loop misses periods.
        miss_max: how many, at most [periods] (uniform in 1..max).
        plan_latency_max: plans reach the local planner 0..this many periods after the
            planner cycle (uniform, per plan; in order per robot).
    """

    state_delay_prob: float = 0.0
    state_delay_max: int = 0
    state_drop_prob: float = 0.0
    miss_prob: float = 0.0
    miss_max: int = 0
    plan_latency_max: int = 0

    @property
    def active(self) -> bool:
        return bool(
            (self.state_delay_prob > 0.0 and self.state_delay_max > 0)
            or self.state_drop_prob > 0.0
            or (self.miss_prob > 0.0 and self.miss_max > 0)
            or self.plan_latency_max > 0
        )

    def spec(self) -> str:
        """The ``--faults`` text of this config (``parse(spec())`` gives it back)."""
        parts = []
        if self.state_delay_prob > 0.0 and self.state_delay_max > 0:
            parts.append(f"delay={self.state_delay_prob:g}x{self.state_delay_max}")
        if self.state_drop_prob > 0.0:
            parts.append(f"drop={self.state_drop_prob:g}")
        if self.miss_prob > 0.0 and self.miss_max > 0:
            parts.append(f"miss={self.miss_prob:g}x{self.miss_max}")
        if self.plan_latency_max > 0:
            parts.append(f"latency={self.plan_latency_max}")
        return ",".join(parts) or "none"

    @classmethod
    def parse(cls, text: str) -> FaultConfig:
        """From ``"delay=P×N,drop=P,miss=P×N,latency=N"`` (any subset; ``x`` for ×; ``none``).

        Raises:
            ConfigError: an unknown key or a bad number.
        """
        from .errors import ConfigError

        kw: dict[str, Any] = {}
        text = text.strip()
        if text in ("", "none", "off"):
            return cls()
        for item in text.split(","):
            key, _, val = item.strip().partition("=")
            try:
                if key in ("delay", "miss"):
                    p, _, n = val.partition("x")
                    prob, count = float(p), int(n)
                    if key == "delay":
                        kw["state_delay_prob"], kw["state_delay_max"] = prob, count
                    else:
                        kw["miss_prob"], kw["miss_max"] = prob, count
                elif key == "drop":
                    kw["state_drop_prob"] = float(val)
                elif key == "latency":
                    kw["plan_latency_max"] = int(val)
                else:
                    raise ConfigError("--faults", f"unknown fault {key!r} (delay, drop, miss, latency)")
            except ValueError:
                raise ConfigError("--faults", f"bad value in {item!r} (e.g. delay=0.05x3)") from None
        cfg = cls(**kw)
        for name in ("state_delay_prob", "state_drop_prob", "miss_prob"):
            v = getattr(cfg, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError("--faults", f"{name} must lie in [0, 1], got {v}")
        for name in ("state_delay_max", "miss_max", "plan_latency_max"):
            if getattr(cfg, name) < 0:
                raise ConfigError("--faults", f"{name} must be >= 0")
        return cfg


class TimingFaults:
    """Draws the timing faults of :class:`FaultConfig` from a generator, period by period.

    Shared by :class:`Simulation` and the campaign's reference episodes
    (``services/bench/episodes.py``). Deterministic for a generator state.

    Args:
        cfg: the faults.
        rng: the generator (the simulation seed's).
        n_robots: robots.
        nq_max: width of the state arrays (the largest joint count of the cell).
    """

    def __init__(
        self, cfg: FaultConfig, rng: np.random.Generator, n_robots: int, nq_max: int = 6
    ) -> None:
        self.cfg = cfg
        self.rng = rng
        self.n = n_robots
        depth = max(1, int(cfg.state_delay_max)) + 1
        self._hist_q = np.zeros((depth, n_robots, nq_max))
        self._hist_dq = np.zeros((depth, n_robots, nq_max))
        self._k = 0  # states pushed so far
        self._seen_q = np.zeros((n_robots, nq_max))
        self._seen_dq = np.zeros((n_robots, nq_max))
        self._skip = 0
        self.missed_periods = 0
        self.stale_states = 0
        self.dropped_states = 0
        self.delayed_plans = 0

    def push_state(self, q: NDArray[np.float64], dq: NDArray[np.float64]) -> None:
        """The true controller states (R, nq_max) of this period."""
        d = self._hist_q.shape[0]
        self._hist_q[self._k % d] = q
        self._hist_dq[self._k % d] = dq
        if self._k == 0:
            self._seen_q[:] = q
            self._seen_dq[:] = dq
        self._k += 1

    def delivered(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The states (R, nq_max) the local planner and the planner see (stale or fresh)."""
        c = self.cfg
        d = self._hist_q.shape[0]
        for i in range(self.n):
            if c.state_drop_prob > 0.0 and self.rng.random() < c.state_drop_prob:
                self.dropped_states += 1
                continue  # keep the last delivered state
            age = 0
            if c.state_delay_max > 0 and c.state_delay_prob > 0.0 and self.rng.random() < c.state_delay_prob:
                age = int(self.rng.integers(1, c.state_delay_max + 1))
                age = min(age, self._k - 1)
                if age > 0:
                    self.stale_states += 1
            slot = (self._k - 1 - age) % d
            self._seen_q[i] = self._hist_q[slot, i]
            self._seen_dq[i] = self._hist_dq[slot, i]
        return self._seen_q, self._seen_dq

    def loop_runs(self) -> bool:
        """False while the loop misses periods (drawn when a run of misses starts)."""
        if self._skip > 0:
            self._skip -= 1
            self.missed_periods += 1
            return False
        c = self.cfg
        if c.miss_max > 0 and c.miss_prob > 0.0 and self.rng.random() < c.miss_prob:
            self._skip = int(self.rng.integers(1, c.miss_max + 1)) - 1
            self.missed_periods += 1
            return False
        return True

    def plan_delay(self) -> int:
        """Periods a new plan takes to reach the local planner."""
        m = self.cfg.plan_latency_max
        if m <= 0:
            return 0
        k = int(self.rng.integers(0, m + 1))
        if k:
            self.delayed_plans += 1
        return k

    def counters(self) -> dict[str, int]:
        return {
            "missed_periods": self.missed_periods,
            "stale_states": self.stale_states,
            "dropped_states": self.dropped_states,
            "delayed_plans": self.delayed_plans,
        }


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Simulation settings.

    Attributes:
        seed: varies the part arrival times.
        mode: ``multiflex`` | ``single`` | ``interlock``.
        robots: robots that run (default: all of the cell; ``single``: the first).
        period_s: local-planner period (default: the cell's).
        planner_cycle_s: planning cycle (default: the cell's).
        arrival_jitter_s: each timed event fires up to this much later [s].
        max_time_s: give up (``deadlock`` / incomplete) after this much virtual time.
        run_to_liveness_bound: run at least until the planner's liveness bound (+ two
            planning cycles) even if ``max_time_s`` is shorter, so that a job that does not
            end is failed by the planner with its reason rather than cut off (the campaign's
            classification relies on it).
        servo_tau_s: servo time constant of the controller model.
        cache_dir: roadmap cache directory.
        faults: timing faults (:class:`FaultConfig`; None or all-zero: none).
    """

    seed: int = 0
    mode: str = "multiflex"
    robots: tuple[str, ...] | None = None
    period_s: float | None = None
    planner_cycle_s: float | None = None
    arrival_jitter_s: float = 3.0
    max_time_s: float = 1200.0
    run_to_liveness_bound: bool = False
    servo_tau_s: float = 0.0
    cache_dir: Path | None = None
    faults: FaultConfig | None = None


@dataclass(slots=True)
class SimResult:
    summary: dict[str, Any]
    separation_series: list[tuple[float, float, float]] = field(default_factory=list)


def station_configs(
    cell: CellConfig,
    models: dict[str, RobotModel],
    offsets_z: tuple[float, ...] = (0.0, 0.08, 0.10),
) -> dict[str, NDArray[np.float64]]:
    """IK solutions of every station a robot may use (and a few approach heights above it).

    Added to the robots' roadmaps as extra vertices, so goals at the stations connect to the
    graph with short local edges.
    """
    out: dict[str, NDArray[np.float64]] = {}
    for name, m in models.items():
        home = cell.robot(name).home_q()
        qs = [home]
        for st in cell.stations.values():
            if st.robots is not None and name not in st.robots:
                continue
            for dz in offsets_z:
                T = st.pose()
                T[2, 3] += dz
                res = m.ik(T, home)
                if res.ok:
                    qs.append(np.asarray(res.q, dtype=float))
        out[name] = np.asarray(qs)
    return out


def build_global_planners(
    cell: CellConfig,
    models: dict[str, RobotModel],
    cache_dir: Path | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, GlobalPlanner]:
    """One Global Planner per robot, with its roadmap loaded from cache or built.

    The roadmaps include the station configurations (:func:`station_configs`).
    """
    from .global_planner import planners_for_cell

    ordered = [models[n] for n in cell.robot_names if n in models]
    return planners_for_cell(
        cell,
        ordered,
        cache_dir=cache_dir,
        extra_configs=station_configs(cell, models),
        progress=progress,
    )


class Simulation:
    """A job on a cell in lockstep virtual time (see the module docstring).

    Args:
        cell: the cell.
        job: the validated job.
        config: settings.
        planners: prebuilt Global Planners by robot (optional; built / loaded otherwise —
            pass them to run many seeds without reloading roadmaps).
    """

    def __init__(
        self,
        cell: CellConfig,
        job: JobSpec,
        config: SimConfig | None = None,
        planners: dict[str, GlobalPlanner] | None = None,
        progress: Callable[[str, int, int], None] | None = None,
    ) -> None:
        self.cell = cell
        self.job = job
        self.cfg = cfg = config or SimConfig()
        if cfg.mode not in MODES:
            raise ValueError(f"unknown mode {cfg.mode!r} (modes: {', '.join(MODES)})")
        names = list(cfg.robots or cell.robot_names)
        if cfg.mode == "single":
            names = names[:1]
        self.names = tuple(names)
        lp_cfg = LocalPlannerConfig.from_mapping(dict(cell.local_planner))
        if cfg.period_s is not None:
            lp_cfg = replace(lp_cfg, period_s=cfg.period_s)
        self.lp_cfg = lp_cfg
        self.T = lp_cfg.period_s
        cycle = cfg.planner_cycle_s or float(cell.planner.get("cycle_ms", 40.0)) / 1000.0
        self.cycle_s = max(cycle, self.T)

        statics = cell.build_statics()
        plan_models = {n: cell.build_robot(n) for n in self.names}
        lp_models = [cell.build_robot(n) for n in self.names]
        mon_models = [cell.build_robot(n) for n in self.names]
        if planners is None:
            planners = build_global_planners(cell, plan_models, cfg.cache_dir, progress)
        else:
            planners = {n: planners[n] for n in self.names}
            for n in self.names:  # share the planner's model so holding state is consistent
                plan_models[n] = planners[n].robot
        self.global_planners = planners
        park = {n: cell.robot(n).home_q() for n in self.names}
        rng = np.random.default_rng(cfg.seed)
        event_times = {
            e.name: float(e.at_s or 0.0)
            + (float(rng.uniform(0.0, cfg.arrival_jitter_s)) if (e.at_s or 0.0) > 0 else 0.0)
            for e in job.timed_events
        }
        self.planner = CellPlanner.for_cell(
            cell,
            job,
            planners,
            models=plan_models,
            cycle_s=self.cycle_s,
            mode=cfg.mode,
            event_times=event_times,
            d_eq=lp_cfg.d_eq,
        )
        self.local = LocalPlanner(lp_models, statics, lp_cfg)
        self.monitor = ClearanceMonitor(
            mon_models,
            statics,
            lp_cfg.d_eq,
            lp_cfg.mu,
            d_react=lp_cfg.d_react,
            decimate=max(1, int(0.02 / self.T)),
        )
        self.plants = [PlantState(park[n].copy()) for n in self.names]
        self.plant_params = [PlantParams.from_model(m, tau_s=cfg.servo_tau_s) for m in lp_models]
        self.clock = VirtualClock()
        self._holding_pending: dict[int, dict[int, bool]] = {i: {} for i in range(len(self.names))}
        # timing faults continue the seed's generator after the arrival times (none: no draws)
        self.faults: TimingFaults | None = None
        if cfg.faults is not None and cfg.faults.active:
            self.faults = TimingFaults(cfg.faults, rng, len(self.names), self.local.nq_max)

    def max_steps(self) -> int:
        """Periods :meth:`run` runs at most (``max_time_s``, or the liveness bound + two
        planning cycles with ``run_to_liveness_bound``; the goal check that sets the bound
        is the one the first planning cycle runs, done here at t = 0)."""
        t_max = self.cfg.max_time_s
        if self.cfg.run_to_liveness_bound:
            if not self.planner._checked:  # noqa: SLF001 - the first cycle's check, at t = 0
                self.planner.check_goals(0.0)
            b = self.planner.liveness_bound_s
            if b is not None:
                t_max = max(t_max, float(b) + 2.0 * self.cycle_s)
        return int(t_max / self.T) + 1

    def run(self, probe: Callable[[float, Simulation], None] | None = None) -> SimResult:
        """Run until every task ended, or ``max_time_s``.

        Args:
            probe: called after every period with (t, self) — for tests and recorders.
        """
        n = len(self.names)
        T = self.T
        nq = self.local.nq  # robot i's joints: the first nq[i] columns of the (R, nq_max) arrays
        inp = LocalPlannerInput.zeros(n, self.local.nq_max)
        out = LocalPlannerOutput.zeros(n, self.local.nq_max)
        for i in range(n):
            inp.q[i, : nq[i]] = self.plants[i].q
            self.local.resync(i, self.plants[i].q)
        reactive = np.ones(n, dtype=bool)
        next_plan = 0.0
        event_pending = True
        steps = 0
        qp_bad = 0
        overruns = 0
        max_steps = self.max_steps()
        t = 0.0
        faults = self.faults
        if faults is not None:
            return self._run_with_faults(probe, inp, out, reactive, max_steps)
        while steps < max_steps:
            t = self.clock.now()
            if event_pending or t >= next_plan - 1e-12:
                for i, name in enumerate(self.names):
                    moving = bool(np.max(np.abs(self.plants[i].dq)) > 1e-3)
                    self.planner.observe(name, self.plants[i].q, moving)
                for c in self.planner.cycle(t):
                    i = self.names.index(c.robot)
                    self.local.set_plan(
                        i,
                        c.seq,
                        c.path,
                        reactive=c.reactive,
                        speed_scale=c.speed_scale,
                        duration_s=c.duration_s,
                        hold_only=c.waiting,
                    )
                    reactive[i] = c.reactive
                    if c.holding is not None:
                        self._holding_pending[i][c.seq] = c.holding
                if not event_pending:
                    next_plan += self.cycle_s
                event_pending = False
                if self.planner.complete and self.planner.t_complete is not None:
                    break
            inp.t = t
            for i in range(n):
                inp.q[i, : nq[i]] = self.plants[i].q
                inp.dq[i, : nq[i]] = self.plants[i].dq
            st = self.local.update(inp, out)
            if st != 0:
                qp_bad += 1
            for i in range(n):
                step(self.plants[i], out.q_cmd[i, : nq[i]], T, self.plant_params[i])
                inp.q[i, : nq[i]] = self.plants[i].q
            self.monitor.update(t + T, inp.q, reactive)
            self.reactive = reactive
            t_next = self.clock.advance(T)
            if probe is not None:
                probe(t_next, self)
            steps += 1
            for i, name in enumerate(self.names):
                seq = int(out.done_seq[i])
                if seq:
                    h = self._holding_pending[i].pop(seq, None)
                    if h is not None:
                        self.local.set_holding(i, h)
                        self.monitor.set_holding(i, h)
                    self.planner.observe(name, self.plants[i].q, False)
                    self.planner.on_done(name, seq, t_next)
                    event_pending = True
                elif out.phase[i] == int(RobotPhase.FAULT):
                    self.planner.on_fault(name, "local planner fault", t_next)
        del overruns
        return self._result(steps)

    def _run_with_faults(
        self,
        probe: Callable[[float, Simulation], None] | None,
        inp: LocalPlannerInput,
        out: LocalPlannerOutput,
        reactive: NDArray[np.bool_],
        max_steps: int,
    ) -> SimResult:
        """:meth:`run` with timing faults (see the module docstring): the same period, with
        stale states delivered, missed periods (setpoint held), plans delivered late."""
        faults = self.faults
        assert faults is not None
        n = len(self.names)
        T = self.T
        nq = self.local.nq
        q_true = np.zeros((n, self.local.nq_max))
        dq_true = np.zeros((n, self.local.nq_max))
        pending: list[tuple[int, int, Any]] = []  # (due step, robot, command), in order
        last_due = [0] * n
        for i in range(n):  # a loop that misses its first period holds the start pose
            out.q_cmd[i, : nq[i]] = self.plants[i].q
        next_plan = 0.0
        event_pending = True
        steps = 0
        while steps < max_steps:
            t = self.clock.now()
            for i in range(n):
                q_true[i, : nq[i]] = self.plants[i].q
                dq_true[i, : nq[i]] = self.plants[i].dq
            faults.push_state(q_true, dq_true)
            q_seen, dq_seen = faults.delivered()
            runs = faults.loop_runs()
            if event_pending or t >= next_plan - 1e-12:
                for i, name in enumerate(self.names):
                    moving = bool(np.max(np.abs(dq_seen[i])) > 1e-3)
                    self.planner.observe(name, q_seen[i, : nq[i]].copy(), moving)
                for c in self.planner.cycle(t):
                    i = self.names.index(c.robot)
                    due = max(steps + faults.plan_delay(), last_due[i])
                    last_due[i] = due
                    pending.append((due, i, c))
                if not event_pending:
                    next_plan += self.cycle_s
                event_pending = False
                if self.planner.complete and self.planner.t_complete is not None:
                    break
            if runs and pending:
                keep = []
                for due, i, c in pending:
                    if due > steps:
                        keep.append((due, i, c))
                        continue
                    self.local.set_plan(
                        i,
                        c.seq,
                        c.path,
                        reactive=c.reactive,
                        speed_scale=c.speed_scale,
                        duration_s=c.duration_s,
                        hold_only=c.waiting,
                    )
                    reactive[i] = c.reactive
                    if c.holding is not None:
                        self._holding_pending[i][c.seq] = c.holding
                pending = keep
            if runs:
                inp.t = t
                inp.q[:] = q_seen
                inp.dq[:] = dq_seen
                self.local.update(inp, out)
            # a missed period: the controllers hold (track) the last setpoint
            for i in range(n):
                step(self.plants[i], out.q_cmd[i, : nq[i]], T, self.plant_params[i])
                q_true[i, : nq[i]] = self.plants[i].q
            self.monitor.update(t + T, q_true, reactive)
            self.reactive = reactive
            t_next = self.clock.advance(T)
            if probe is not None:
                probe(t_next, self)
            steps += 1
            if not runs:
                continue
            for i, name in enumerate(self.names):
                seq = int(out.done_seq[i])
                if seq:
                    out.done_seq[i] = 0
                    h = self._holding_pending[i].pop(seq, None)
                    if h is not None:
                        self.local.set_holding(i, h)
                        self.monitor.set_holding(i, h)
                    self.planner.observe(name, q_seen[i, : nq[i]].copy(), False)
                    self.planner.on_done(name, seq, t_next)
                    event_pending = True
                elif out.phase[i] == int(RobotPhase.FAULT):
                    self.planner.on_fault(name, "local planner fault", t_next)
        res = self._result(steps)
        res.summary["faults"] = {"spec": faults.cfg.spec(), **faults.counters()}
        return res

    def _result(self, steps: int) -> SimResult:
        t_end = self.clock.now()
        summary = self.planner.summary(t_end)
        incomplete = not self.planner.complete
        counters = self.local.counters()
        summary.update(
            {
                "mode": self.cfg.mode,
                "seed": self.cfg.seed,
                "robots": list(self.names),
                "period_ms": round(self.T * 1000.0, 3),
                "planner_cycle_ms": round(self.cycle_s * 1000.0, 3),
                "sim_time_s": round(t_end, 4),
                "min_separation_m": _finite(self.monitor.min_separation),
                "min_clearance_m": _finite(self.monitor.min_clearance),
                "required_clearance_m": round(self.monitor.required, 4),
                "clearance_violations": int(self.monitor.violations),
                "separation_violations": int(self.monitor.separation_violations),
                "static_clearance_violations": int(self.monitor.clearance_violations),
                "deadlock": bool(incomplete),
                "incomplete": bool(incomplete),
                "qp_failures": int(counters["qp_failures"]),
                "qp_fallbacks": int(counters["qp_fallbacks"]),
                "local_planner_faults": int(counters["faults"]),
                "relaxed_rows": int(counters["relaxed_rows"]),
                "oscillations": int(counters["oscillations"]),
                "slowed_lag_periods": int(counters["slowed_lag_periods"]),
                "slowed_closing_periods": int(counters["slowed_closing_periods"]),
                "periods": steps,
                "failures": self.planner.failures,
            }
        )
        series = [(s.t, s.separation, s.clearance) for s in self.monitor.series]
        return SimResult(summary=summary, separation_series=series)


def _finite(x: float) -> float | None:
    return round(float(x), 5) if np.isfinite(x) else None


def makespan_bound(
    cell: CellConfig,
    job: JobSpec,
    robots: tuple[str, ...] | None = None,
    shared_stations: tuple[str, ...] = ("wheel", "feeder"),
) -> dict[str, float]:
    """A lower bound on the makespan from the job's own durations.

    Every task is given its nominal duration on a free cell: each sub-task resolved from
    where the previous one ended (the part's chain starts at the robot's home), RM moves
    as rest-to-rest LSPB between configurations, NRM paths at their speed plus dwell,
    Idle / NMA durations. Motion interference is ignored; the wheel and the feeder are
    unit-capacity resources (a task whose bundle works at a shared station holds it for
    the bundle's duration). Returns the bound and its parts::

        work   = Σ task durations / number of robots
        <st>   = Σ bundle durations at shared station st        (for wheel, feeder)
        chain  = max over parts (arrival + Σ of the part's task durations)
        bound  = max(work, wheel, feeder, chain)

    The robot used for each task's nominal duration is the highest-priority one allowed.
    """
    from .resolver import Resolver
    from .tasks import GoalKind, SubtaskType
    from .trajectory import plan_lspb

    names = list(robots or cell.robot_names)
    models = {n: cell.build_robot(n) for n in names}
    resolver = Resolver(models, lambda s: cell.station(s).pose())
    order = sorted(names, key=lambda n: -cell.robot(n).priority)
    q_part: dict[int | None, Any] = {}
    dur: dict[str, float] = {}
    shared: dict[str, float] = {s: 0.0 for s in shared_stations}
    part_total: dict[int | None, float] = {}
    for task in job.tasks:  # declaration order follows each part's chain
        robot = next((r for r in order if r in task.robots), order[0])
        m = models[robot]
        q = q_part.get(task.part, cell.robot(robot).home_q())
        total = 0.0
        bundle_station = ""
        subs = task.resolved_subtasks(robot)
        for idx in range(len(subs)):
            req = resolver.resolve(robot, task, idx, q)
            d = 0.0
            if req.kind == SubtaskType.RM and req.q_goal is not None:
                d = plan_lspb(
                    np.vstack([q, req.q_goal]), m.dq_max, m.ddq_max, speed_scale=req.speed_scale
                ).duration
                q = req.q_goal
            elif req.kind == SubtaskType.NRM and req.path is not None:
                d = (
                    plan_lspb(req.path, m.dq_max, m.ddq_max, speed_scale=req.speed_scale).duration
                    + req.duration_s
                )
                q = req.path[-1]
            else:
                d = req.duration_s
            total += d
            span = next((sp for sp in task.bundles if idx in sp), None)
            if span is not None:
                # a bundle works at the station its first Cartesian goal names
                if idx == span.first:
                    bundle_station = ""
                    for k in range(span.first, span.last + 1):
                        p = subs[k].path
                        goals = p.goals() if p is not None else ()
                        if goals and goals[0].kind is GoalKind.STATION:
                            bundle_station = goals[0].station
                            break
                if bundle_station in shared:
                    shared[bundle_station] += d
        q_part[task.part] = q
        dur[task.id] = total
        part_total[task.part] = part_total.get(task.part, 0.0) + total
    arrivals: dict[int | None, float] = {}
    for e in job.timed_events:
        for part in job.parts:
            if e.name == f"part_{part.index}_arrived":
                arrivals[part.index] = float(e.at_s or 0.0)
    work = sum(dur.values()) / max(1, len(names))
    chain = max((arrivals.get(p, 0.0) + d for p, d in part_total.items()), default=0.0)
    out = {"work_s": work, "chain_s": chain}
    out.update({f"{k}_s": v for k, v in shared.items()})
    out["bound_s"] = max(out.values())
    return out
