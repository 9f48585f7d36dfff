"""Stage profile of the local planner's ``update``: kinematics, distances, trajectory, QP.

The RT loop times its stages as a whole (``read`` / ``plans`` / ``update`` / ``send``);
``update`` holds, per robot, the kinematics (``RobotModel.update``: FK and link
Jacobians), the distances and collision rows (capsule kernels, point Jacobians, row
assembly), the trajectory sample and the one-step QP. This profile runs the same
:class:`~multiflex_core.local_planner.LocalPlanner` of the cell in the soak's own process,
in lockstep (no sockets), on the soak's motion pattern — every robot back and forth
between home and an offset configuration, a new RM plan when the last one is done — and
times each of those calls with ``time.perf_counter`` through thin wrappers, into
:class:`~multiflex_core.histogram.Histogram` s. It runs after the stack has stopped (so it
does not disturb the soak), at normal priority: figures are comparable with each other
and with the same run's un-instrumented ``update``, not with the SCHED_FIFO loop's.
``set_plan`` (trajectory generation when a plan arrives) is timed too.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from multiflex_core.histogram import MIN_FIELDS, Histogram

__all__ = ["stage_profile"]


class _TimedRobot:
    """Forwards everything to a robot model; times ``update`` (kinematics)."""

    def __init__(self, robot: Any, hist: Histogram) -> None:
        object.__setattr__(self, "_r", robot)
        object.__setattr__(self, "_h", hist)

    def update(self, q: Any) -> None:
        t = time.perf_counter()
        self._r.update(q)
        self._h.add(time.perf_counter() - t)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._r, name)


class _TimedCall:
    """Forwards everything to an object; times one method."""

    def __init__(self, obj: Any, method: str, hist: Histogram) -> None:
        self._obj = obj
        self._fn = getattr(obj, method)
        self._h = hist
        setattr(self, method, self._timed)

    def _timed(self, *a: Any, **kw: Any) -> Any:
        t = time.perf_counter()
        out = self._fn(*a, **kw)
        self._h.add(time.perf_counter() - t)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._obj, name)


def stage_profile(cell_path: Path, period_s: float, cycles: int = 3000) -> dict[str, Any]:
    """Profile ``cycles`` periods of the cell's local planner (see the module docstring).

    Returns:
        ``{"cycles", "period_ms", "robots", "stages_us": {stage: summary}}`` with stages
        ``kinematics``, ``distances_rows``, ``trajectory``, ``qp`` (per robot and call),
        ``update_instrumented`` and ``update_plain`` (per cycle, all robots), ``set_plan``.
    """
    from multiflex_core.cell import load_cell
    from multiflex_core.local_planner import (
        LocalPlanner,
        LocalPlannerConfig,
        LocalPlannerInput,
        LocalPlannerOutput,
    )

    cell = load_cell(cell_path)
    cfg = dataclasses.replace(
        LocalPlannerConfig.from_mapping(dict(cell.local_planner)), period_s=period_s
    )
    h = {
        k: Histogram(8, 44)
        for k in (
            "kinematics",
            "distances_rows",
            "trajectory",
            "qp",
            "update_instrumented",
            "update_plain",
            "set_plan",
        )
    }

    def build(instrument: bool) -> tuple[Any, Any, Any]:
        robots = cell.build_robots()
        lp = LocalPlanner(robots, cell.build_statics(), cfg)
        if instrument:
            lp.robots = [_TimedRobot(r, h["kinematics"]) for r in lp.robots]
            for name in ("_rows", "_min_distance_only"):
                setattr(lp, name, _wrap(lp, name, h["distances_rows"]))
            for b in lp._buf:
                b.qp = _TimedCall(b.qp, "solve", h["qp"])
        inp = LocalPlannerInput.zeros(lp.n)
        out = LocalPlannerOutput.zeros(lp.n)
        for i, r in enumerate(cell.robots):
            inp.q[i] = r.home_q()
            lp.resync(i, inp.q[i], inp.dq[i])
        return lp, inp, out

    offset = np.radians([25.0, 12.0, -18.0, 20.0, -15.0, 30.0])
    result: dict[str, Any] = {
        "cycles": cycles,
        "period_ms": period_s * 1e3,
        "robots": list(cell.robot_names),
    }
    for instrument in (False, True):
        lp, inp, out = build(instrument)
        homes = [r.home_q() for r in cell.robots]
        at_goal = [False] * lp.n
        seq = [0] * lp.n

        for i in range(lp.n):
            _new_plan(lp, i, homes, offset, at_goal, seq, h, instrument)
        hist = h["update_instrumented"] if instrument else h["update_plain"]
        t_sim = 0.0
        for k in range(cycles + 50):
            inp.t = t_sim
            t = time.perf_counter()
            lp.update(inp, out)
            dt = time.perf_counter() - t
            inp.q[:] = out.q_cmd  # a dead-beat controller measures the command next period
            inp.dq[:] = out.dq_cmd
            if k == 49:  # end of the warm-up (caches, lazily loaded kernels)
                for key in ("kinematics", "distances_rows", "trajectory", "qp"):
                    h[key].reset()
            if k >= 50:
                hist.add(dt)
            t_sim += period_s
            for i in range(lp.n):
                if out.done_seq[i]:
                    _new_plan(lp, i, homes, offset, at_goal, seq, h, instrument)
    result["stages_us"] = {k: v.summary_us(MIN_FIELDS, ndigits=3) for k, v in h.items()}
    return result


def _new_plan(
    lp: Any,
    i: int,
    homes: list[Any],
    offset: Any,
    at_goal: list[bool],
    seq: list[int],
    h: dict[str, Histogram],
    instrument: bool,
) -> None:
    """Robot i's next RM plan: home ↔ home + offset, from its commanded state."""
    goal = homes[i] + offset if not at_goal[i] else homes[i]
    at_goal[i] = not at_goal[i]
    seq[i] += 1
    t = time.perf_counter()
    lp.set_plan(i, seq[i], np.vstack([lp.q[i], goal]), reactive=True)
    h["set_plan"].add(time.perf_counter() - t)
    if instrument:
        b = lp._buf[i]
        b.plan = dataclasses.replace(
            b.plan, trajectory=_TimedCall(b.plan.trajectory, "sample", h["trajectory"])
        )


def _wrap(obj: Any, name: str, hist: Histogram) -> Any:
    fn = getattr(obj, name)

    def timed(*a: Any, **kw: Any) -> Any:
        t = time.perf_counter()
        out = fn(*a, **kw)
        hist.add(time.perf_counter() - t)
        return out

    return timed
