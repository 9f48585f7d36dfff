"""Soak orchestration: start the stack, keep the robots busy, sample everything, stop, collect.

One run (:meth:`SoakRunner.run`):

1. a copy of the cell with free UDP ports and the soak manifest
   (:mod:`services.soak.manifest`) go into ``<out>/run``; the supervisor is started as a
   child in its own process group (:class:`services.stack.Stack`, a free Zenoh hub
   port) and the soak waits for every process to be ready;
2. for ``duration_s`` the robots are kept moving:

   * ``drive = "jobs"``: the soak job (:mod:`services.soak.jobs`, or ``--job FILE``) is
     submitted over Zenoh (``jobs/submit``, as ``multiflex submit``) and followed to its
     end, then the next one, back to back;
   * ``drive = "plans"`` (no planner process in the manifest): the soak plays the planner
     and publishes RM :class:`PlanMsg` s between home and an offset pose for every robot,
     the next one on each ``subtask_done`` (as ``tests/soak/soak_local_planner.py``);
   * ``"auto"``: jobs if the planner reports ready within the start-up timeout, else plans;

3. meanwhile it records (memory bounded by the run's length in samples only, one per
   ``sample_interval_s``; percentiles always from fixed-size histograms):

   * the RT loop's telemetry windows (``telemetry/local_planner``: wake lateness, stage
     times, overruns — the loop's own histograms);
   * plan delivery latency: a plan seen on ``robots/<r>/plan`` → the local planner's
     ``plan_accepted`` event for it (both stamped with ``CLOCK_MONOTONIC``, which every
     process on the host shares). With ``drive = "plans"`` the soak stamps the ``put``
     itself; with jobs, the soak's own subscriber sees the planner's plan about when the
     local planner does (one Zenoh hop each), so the figure is the local planner's
     inbox → loop → event path plus the difference of the two hops;
   * the RSS and CPU time of every process of the stack (``/proc/<pid>``), the
     emulators' snapshots (counters, inter-arrival summaries), the cell monitor's
     clearance;

4. after the duration the running job is allowed to finish (``drain_timeout_s``), the
   stack is stopped (SIGTERM → ordered shutdown; every process writes its statistics
   file), and the statistics files, the supervisor's events and the samples are returned
   as one dictionary for :mod:`services.soak.report`.

Only processes this run started are signalled, by process group (the supervisor's).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from multiflex_core.histogram import Histogram

__all__ = ["SoakConfig", "SoakRunner", "SoakStartError", "read_proc"]

log = logging.getLogger(__name__)

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


class SoakStartError(RuntimeError):
    """The stack did not start (the message says why; logs are in the run directory)."""


@dataclass(frozen=True, slots=True)
class SoakConfig:
    """One soak run.

    Attributes:
        cell: the cell TOML.
        out_dir: where ``run/``, ``report.json`` and the plots go.
        duration_s: how long the robots are kept busy [s].
        period_ms: local-planner and controller period [ms].
        drive: ``"jobs"``, ``"plans"`` or ``"auto"`` (see the module docstring).
        job: a job TOML to submit instead of the built-in soak job.
        watchdog_periods: the emulators' watchdog [periods].
        emu_rt_priority: the emulators' SCHED_FIFO priority, below the RT loop's 80
            (None: normal scheduling). DESIGN.md: the emulators measure what the robot
            would see, so they need a steady clock too.
        emu_extra: per robot, extra emulator flags (fault injection).
        lp_extra: extra local-planner flags.
        sample_interval_s: RSS / snapshot sampling period [s].
        startup_timeout_s: wait this long for the stack (a first roadmap build is slow) [s].
        planner_ready_timeout_s: wait this long for the planner's roadmaps [s].
        drain_timeout_s: after the duration, wait this long for the running job [s].
        job_timeout_s: one job longer than this is given up (counted failed) [s].
        rss_warmup_s: RSS growth is measured from this time after the start [s].
        stop_timeout_s: SIGKILL the stack's group this long after SIGTERM [s].
        profile_cycles: after the stack stopped, profile the local planner's ``update``
            stages for this many periods (:mod:`services.soak.profile`; 0: skip).
    """

    cell: Path
    out_dir: Path
    duration_s: float = 120.0
    period_ms: float = 4.0
    drive: str = "auto"
    job: Path | None = None
    watchdog_periods: int = 3
    emu_rt_priority: int | None = 70
    emu_extra: dict[str, list[str]] = field(default_factory=dict)
    lp_extra: tuple[str, ...] = ()
    sample_interval_s: float = 1.0
    startup_timeout_s: float = 600.0
    planner_ready_timeout_s: float = 300.0
    drain_timeout_s: float = 90.0
    job_timeout_s: float = 600.0
    rss_warmup_s: float = 10.0
    stop_timeout_s: float = 90.0
    profile_cycles: int = 3000

    def __post_init__(self) -> None:
        if self.drive not in ("jobs", "plans", "auto"):
            raise ValueError(f"drive must be jobs, plans or auto, got {self.drive!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        if not (0.2 <= self.period_ms <= 1000.0):
            raise ValueError(f"period must be in [0.2, 1000] ms, got {self.period_ms}")
        if self.watchdog_periods < 1:
            raise ValueError("watchdog_periods must be >= 1")


# ----------------------------------------------------------------------------- /proc


def read_proc(pid: int) -> tuple[float, float] | None:
    """``(rss_mb, cpu_s)`` of a process from ``/proc`` (None when it is gone)."""
    try:
        with open(f"/proc/{pid}/statm") as fh:
            rss_pages = int(fh.read().split()[1])
        with open(f"/proc/{pid}/stat") as fh:
            stat = fh.read()
        fields = stat[stat.rindex(")") + 2 :].split()
        cpu = (int(fields[11]) + int(fields[12])) / _CLK_TCK
    except (OSError, ValueError, IndexError):
        return None
    return rss_pages * _PAGE / 2**20, cpu


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


# ----------------------------------------------------------------------------- the run


@dataclass
class _Observed:
    """Everything recorded while the stack runs (filled on the asyncio loop)."""

    t0: float = math.nan
    t_stop: float = math.nan
    drive: str = ""
    lp_windows: list[dict[str, Any]] = field(default_factory=list)
    samples: list[dict[str, Any]] = field(default_factory=list)
    jobs: list[dict[str, Any]] = field(default_factory=list)
    submit_errors: list[str] = field(default_factory=list)
    plans_done: int = 0
    plans_sent: int = 0
    events: dict[str, int] = field(default_factory=dict)
    faults: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=200))
    plan_latency: Histogram = field(default_factory=lambda: Histogram(8, 44))
    plan_latency_negative: int = 0
    plans_seen: int = 0
    monitor_min_sep: float = math.inf
    monitor_min_clear: float = math.inf
    monitor_violations_first: int | None = None
    monitor_violations_last: int = 0
    monitor_messages: int = 0
    bad_messages: int = 0
    telemetry_last: dict[str, dict[str, Any]] = field(default_factory=dict)
    load_avg_start: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    load_avg_end: tuple[float, float, float] = (math.nan, math.nan, math.nan)


class SoakRunner:
    """Runs one soak (see the module docstring).

    Args:
        cfg: the run's settings.
        say: where progress lines go (default: nowhere).
    """

    def __init__(self, cfg: SoakConfig, say: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.say = say or (lambda line: None)
        self.run_dir = (cfg.out_dir / "run").resolve()
        self.obs = _Observed()
        self.cell_path: Path | None = None
        self.cell_name = ""
        self.robots: tuple[str, ...] = ()
        self._seen_plans: dict[tuple[str, int], float] = {}
        self._sent_plans: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._proc_pids: dict[str, int] = {}

    # ------------------------------------------------------------------ the whole run

    def run(self) -> dict[str, Any]:
        """Start, drive, sample, stop, collect. Returns the collected data.

        Raises:
            SoakStartError: the stack did not start.
        """
        from multiflex_core.cell import load_cell
        from services.stack import Stack, cell_with_free_ports

        from .manifest import ManifestOptions, build_manifest, dumps_toml

        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.cell_path = cell_with_free_ports(cfg.cell, self.run_dir / "cell.toml")
        cell = load_cell(self.cell_path)
        self.cell_name, self.robots = cell.name, tuple(cell.robot_names)
        with_planner = cfg.drive != "plans"
        opts = ManifestOptions(
            robots=self.robots,
            watchdog_periods=cfg.watchdog_periods,
            emu_rt_priority=cfg.emu_rt_priority,
            emu_extra=cfg.emu_extra,
            emu_snapshot_interval_s=max(0.25, cfg.sample_interval_s),
            lp_extra=cfg.lp_extra,
            with_planner=with_planner,
        )
        manifest = self.run_dir / "manifest.toml"
        manifest.write_text(dumps_toml(build_manifest(opts)))
        stack = Stack(
            self.cell_path, self.run_dir, manifest=manifest, period_ms=cfg.period_ms, say=self.say
        )
        self.obs.load_avg_start = os.getloadavg()
        stack_status: int | None = None
        try:
            stack.start()
            ok, why = stack.wait_ready(cfg.startup_timeout_s)
            if not ok:
                tails = {
                    n: stack.log_tail(n, 15)
                    for n in (
                        "roadmap",
                        *(f"emu_{r}" for r in self.robots),
                        "local_planner",
                        "planner",
                    )
                }
                raise SoakStartError(
                    f"{why}\n" + "\n".join(f"--- {n}\n{t}" for n, t in tails.items() if t)
                )
            self.say("all processes ready")
            asyncio.run(self._observe(stack))
        finally:
            self.obs.load_avg_end = os.getloadavg()
            self.say("stopping the stack")
            stack_status = stack.stop(cfg.stop_timeout_s)
        collected = self._collect(stack, stack_status)
        if cfg.profile_cycles > 0:
            from .profile import stage_profile

            self.say(
                f"stage profile of the local planner ({cfg.profile_cycles} cycles, in-process)"
            )
            try:
                collected["stage_profile"] = stage_profile(
                    self.cell_path, cfg.period_ms * 1e-3, cfg.profile_cycles
                )
            except Exception as exc:  # a profile failure must not lose the soak's report
                collected["stage_profile"] = {"error": f"{type(exc).__name__}: {exc}"}
        return collected

    # ------------------------------------------------------------------ observing

    async def _observe(self, stack: Any) -> None:
        from services.common.bridge import Bridge

        loop = asyncio.get_running_loop()
        async with Bridge.open(self.run_dir / "zenoh.json5") as bridge:
            subs = self._subscribe(bridge, loop)
            try:
                await self._observe_with(bridge, stack)
            finally:
                for sub in subs:
                    with contextlib.suppress(Exception):
                        sub.undeclare()

    async def _observe_with(self, bridge: Any, stack: Any) -> None:
        from services.client import wait_for_service, wait_planner_ready

        cfg = self.cfg
        obs = self.obs
        cn = self.cell_name
        drive = cfg.drive
        if drive in ("jobs", "auto"):
            alive = await wait_for_service(bridge, cn, "planner", 30.0)
            ready = alive and await wait_planner_ready(
                bridge, cn, "planner", cfg.planner_ready_timeout_s
            )
            if not ready:
                if drive == "jobs":
                    raise SoakStartError("the planner did not report ready")
                self.say("the planner is not ready: the soak publishes plans itself")
                drive = "plans"
            else:
                drive = "jobs"
        obs.drive = drive
        if not await wait_for_service(bridge, cn, "local_planner", 30.0):
            raise SoakStartError("the local planner's liveliness token is not visible")
        obs.t0 = time.monotonic()
        t_end = obs.t0 + cfg.duration_s
        self.say(f"soak running for {cfg.duration_s:g} s at {cfg.period_ms:g} ms ({drive})")
        sampler = asyncio.create_task(self._sample_forever(stack))
        try:
            if drive == "jobs":
                await self._drive_jobs(bridge, t_end)
            else:
                await self._drive_plans(bridge, t_end)
        finally:
            obs.t_stop = time.monotonic()
            await asyncio.sleep(min(2.0, cfg.sample_interval_s * 2))  # a last window
            sampler.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sampler
            await self._sample_once(stack)

    def _subscribe(self, bridge: Any, loop: asyncio.AbstractEventLoop) -> list[Any]:
        """Raw subscribers whose callbacks stamp the arrival time, then hand over to the loop."""
        from multiflex_core.protocol import keys

        cn = self.cell_name
        session = bridge.session
        handlers: list[tuple[str, Callable[[bytes, float], None]]] = [
            (keys.telemetry_all(cn), self._on_telemetry),
            (keys.monitor(cn), self._on_monitor),
            (keys.robot_event_all(cn), self._on_event),
            (keys.robot_plan_all(cn), self._on_plan),
        ]
        subs: list[Any] = []
        for key, fn in handlers:

            def cb(sample: Any, fn: Callable[[bytes, float], None] = fn) -> None:
                t = time.monotonic()
                try:
                    payload = sample.payload.to_bytes()
                    loop.call_soon_threadsafe(fn, payload, t)
                except Exception:  # never raise into Zenoh (loop closed at the end)
                    pass

            subs.append(session.declare_subscriber(key, cb))
        return subs

    def _rel(self, t: float) -> float:
        return round(t - self.obs.t0, 3) if math.isfinite(self.obs.t0) else math.nan

    def _on_telemetry(self, payload: bytes, t: float) -> None:
        from multiflex_core.errors import ProtocolError
        from multiflex_core.protocol.messages import Telemetry

        try:
            tel = Telemetry.decode(payload)
        except ProtocolError:
            self.obs.bad_messages += 1
            return
        self.obs.telemetry_last[tel.service] = {
            "stats": dict(tel.stats),
            "counters": dict(tel.counters),
        }
        if tel.service == "local_planner" and math.isfinite(self.obs.t0):
            self.obs.lp_windows.append(
                {"t_s": self._rel(t), "stats": dict(tel.stats), "counters": dict(tel.counters)}
            )

    def _on_monitor(self, payload: bytes, t: float) -> None:
        from multiflex_core.errors import ProtocolError
        from multiflex_core.protocol.messages import MonitorMsg

        try:
            msg = MonitorMsg.decode(payload)
        except ProtocolError:
            self.obs.bad_messages += 1
            return
        obs = self.obs
        if not math.isfinite(obs.t0):
            return
        obs.monitor_messages += 1
        if obs.monitor_violations_first is None:
            obs.monitor_violations_first = msg.violations
        obs.monitor_violations_last = msg.violations
        if msg.min_separation_m is not None:
            obs.monitor_min_sep = min(obs.monitor_min_sep, msg.min_separation_m)
        if msg.min_clearance_m is not None:
            obs.monitor_min_clear = min(obs.monitor_min_clear, msg.min_clearance_m)

    def _on_plan(self, payload: bytes, t: float) -> None:
        from multiflex_core.errors import ProtocolError
        from multiflex_core.protocol.messages import PlanMsg

        try:
            msg = PlanMsg.decode(payload)
        except ProtocolError:
            self.obs.bad_messages += 1
            return
        self.obs.plans_seen += 1
        seen = self._seen_plans
        seen.setdefault((msg.robot, msg.seq), t)
        if len(seen) > 4096:  # bounded: forget the oldest half
            for k in list(seen)[:2048]:
                del seen[k]

    def _on_event(self, payload: bytes, t: float) -> None:
        from multiflex_core.errors import ProtocolError
        from multiflex_core.protocol.messages import EventKind, RobotEvent

        try:
            ev = RobotEvent.decode(payload)
        except ProtocolError:
            self.obs.bad_messages += 1
            return
        obs = self.obs
        obs.events[ev.kind.value] = obs.events.get(ev.kind.value, 0) + 1
        if ev.kind is EventKind.PLAN_ACCEPTED:
            key = (ev.robot, ev.plan_seq)
            t_put = self._sent_plans.pop(key, None)
            t_seen = self._seen_plans.pop(key, None)
            ref = t_put if t_put is not None else t_seen
            if ref is not None:
                lat = ev.t - ref  # both CLOCK_MONOTONIC of this host
                if lat < 0.0:
                    obs.plan_latency_negative += 1
                obs.plan_latency.add(max(lat, 0.0))
        elif ev.kind in (EventKind.FAULT, EventKind.CONTROLLER_LOST, EventKind.PLAN_REJECTED):
            obs.faults.append(
                {
                    "t_s": self._rel(t),
                    "robot": ev.robot,
                    "kind": ev.kind.value,
                    "detail": ev.detail[:300],
                }
            )
        if ev.kind is EventKind.SUBTASK_DONE:
            self._on_done(ev.robot, ev.plan_seq)

    # ------------------------------------------------------------------ sampling

    async def _sample_forever(self, stack: Any) -> None:
        dt = self.cfg.sample_interval_s
        nxt = time.monotonic()
        while True:
            await self._sample_once(stack)
            nxt += dt
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))

    async def _sample_once(self, stack: Any) -> None:
        obs = self.obs
        doc = stack.control() or {}
        pids = {n: c.get("pid") for n, c in doc.get("children", {}).items()}
        if isinstance(doc.get("pid"), int):
            pids["supervisor"] = doc["pid"]
        row: dict[str, Any] = {
            "t_s": self._rel(time.monotonic()),
            "rss_mb_by_process": {},
            "cpu_s_by_process": {},
            "pid_by_process": {},
        }
        for name, pid in pids.items():
            if not isinstance(pid, int):
                continue
            got = read_proc(pid)
            if got is None:
                continue
            row["rss_mb_by_process"][name] = round(got[0], 3)
            row["cpu_s_by_process"][name] = round(got[1], 3)
            row["pid_by_process"][name] = pid
        if "local_planner" in row["rss_mb_by_process"]:
            row["rss_mb"] = row["rss_mb_by_process"]["local_planner"]
        if obs.lp_windows:
            st = obs.lp_windows[-1]["stats"]
            for q in ("p50", "p99", "p999", "max"):
                v = st.get(f"wake_late_us_{q}")
                if v is not None:
                    row[f"late_us_{q}"] = v
        emu = {}
        for r in self.robots:
            snap = _read_json(self.run_dir / f"emu_{r}.snapshot.json")
            if snap is None:
                continue
            c = snap.get("counters", {})
            tap = snap.get("tap", {})
            emu[r] = {
                "status": snap.get("status"),
                **{
                    k: c.get(k)
                    for k in (
                        "accepted",
                        "seq_gaps",
                        "late",
                        "watchdog_trips",
                        "rejected_limit",
                        "foreign",
                        "malformed",
                    )
                },
                "interarrival_p999_us": tap.get("interarrival_us", {}).get("p999"),
                "interarrival_max_us": tap.get("interarrival_us", {}).get("max"),
            }
        row["emu"] = emu
        obs.samples.append(row)

    # ------------------------------------------------------------------ driving: jobs

    async def _drive_jobs(self, bridge: Any, t_end: float) -> None:
        from multiflex_core.protocol import keys
        from multiflex_core.protocol.messages import JobSubmit
        from services.client import follow_job, load_spec, submit_spec

        from .jobs import soak_job

        cfg = self.cfg
        obs = self.obs
        if cfg.job is not None:
            spec = load_spec(cfg.job)
        else:
            from multiflex_core.cell import load_cell

            assert self.cell_path is not None
            spec = soak_job(load_cell(self.cell_path))
        payload = JobSubmit(spec, "multiflex-soak").encode()
        sub = bridge.subscribe(keys.job_status_all(self.cell_name), maxsize=4096)
        try:
            max_jobs = int(cfg.duration_s) + 10  # a job lasts much more than 1 s: a hard bound
            for _ in range(max_jobs):
                now = time.monotonic()
                if now >= t_end:
                    break
                code, text = await submit_spec(bridge, self.cell_name, payload)
                if code != 0:
                    obs.submit_errors.append(text[:500])
                    self.say(f"submit failed: {text}")
                    if len(obs.submit_errors) >= 5:
                        break
                    await asyncio.sleep(1.0)
                    continue
                job_id = text
                t_sub = time.monotonic()
                remaining = max(t_end - t_sub, 0.0) + cfg.drain_timeout_s
                final = await follow_job(
                    bridge, self.cell_name, job_id, sub, min(cfg.job_timeout_s, remaining),
                    lambda line: None,
                )  # fmt: skip
                t_fin = time.monotonic()
                rec: dict[str, Any] = {
                    "job_id": job_id,
                    "t_submit_s": self._rel(t_sub),
                    "t_end_s": self._rel(t_fin),
                    "wall_s": round(t_fin - t_sub, 3),
                    "state": final.state.value if final is not None else "timeout",
                    "reason": final.reason if final is not None else "not finished in time",
                }
                s = (final.summary or {}) if final is not None else {}
                for k in (
                    "completed_tasks", "total_tasks", "cycle_time_s", "min_separation_m",
                    "min_clearance_m", "clearance_violations", "setpoint_latency_ms",
                    "plan_latency_ms", "waits", "deadlock", "qp_failures",
                ):  # fmt: skip
                    if k in s:
                        rec[k] = s[k]
                obs.jobs.append(rec)
                self.say(
                    f"[{rec['t_end_s']:7.1f} s] job {job_id} {rec['state']} "
                    f"({rec.get('cycle_time_s')} s){' — ' + rec['reason'] if rec['reason'] else ''}"
                )
                if final is None:
                    break  # a job that never ends: do not pile more on
        finally:
            sub.undeclare()

    # ------------------------------------------------------------------ driving: plans

    async def _drive_plans(self, bridge: Any, t_end: float) -> None:
        from multiflex_core.cell import load_cell
        from multiflex_core.protocol import keys
        from multiflex_core.protocol.messages import PlanMsg, SubtaskType

        assert self.cell_path is not None
        cell = load_cell(self.cell_path)
        offset = np.radians([25.0, 12.0, -18.0, 20.0, -15.0, 30.0])
        pubs = {
            r: bridge.publisher(keys.robot_plan(self.cell_name, r), must_arrive=True)
            for r in self.robots
        }
        seq = {r: 0 for r in self.robots}
        at_goal = {r: False for r in self.robots}
        t_sent = {r: 0.0 for r in self.robots}
        self._done_q: asyncio.Queue[tuple[str, int]] = asyncio.Queue()
        self._plan_seq = seq

        def send(r: str) -> None:
            home = cell.robot(r).home_q()
            goal = home + offset
            start, end = (goal, home) if at_goal[r] else (home, goal)
            at_goal[r] = not at_goal[r]
            seq[r] += 1
            msg = PlanMsg(r, seq[r], "", "soak", -1, SubtaskType.RM, np.vstack([start, end]))
            t = time.monotonic()
            self._sent_plans[(r, seq[r])] = t
            t_sent[r] = t
            pubs[r].put(msg.encode())
            self.obs.plans_sent += 1

        for r in self.robots:
            send(r)
        for _ in range(int(self.cfg.duration_s * 100) + 100):  # bounded
            now = time.monotonic()
            if now >= t_end:
                break
            try:
                r, s = await asyncio.wait_for(self._done_q.get(), timeout=min(0.5, t_end - now))
            except TimeoutError:
                r = ""
            if r and s == seq[r]:
                self.obs.plans_done += 1
                send(r)
            for rr in self.robots:  # a plan that produced no done in 10 s: send the next
                if time.monotonic() - t_sent[rr] > 10.0:
                    send(rr)
        await asyncio.sleep(3.0)  # let the last motions end

    def _on_done(self, robot: str, plan_seq: int) -> None:
        q = getattr(self, "_done_q", None)
        if q is not None:
            q.put_nowait((robot, plan_seq))

    # ------------------------------------------------------------------ collecting

    def _collect(self, stack: Any, stack_status: int | None) -> dict[str, Any]:
        from services.stack import read_events

        rd = self.run_dir
        events = read_events(rd / "events.jsonl")
        starts: dict[str, int] = {}
        for e in events:
            if e.get("event") == "start" and "name" in e:
                starts[e["name"]] = starts.get(e["name"], 0) + 1
        restarts = {n: k - 1 for n, k in starts.items() if k > 1}
        return {
            "config": {
                "cell": str(self.cfg.cell),
                "period_ms": self.cfg.period_ms,
                "duration_s": self.cfg.duration_s,
                "watchdog_periods": self.cfg.watchdog_periods,
                "emu_rt_priority": self.cfg.emu_rt_priority,
                "emu_extra": self.cfg.emu_extra,
                "lp_extra": list(self.cfg.lp_extra),
                "drive_requested": self.cfg.drive,
                "job": str(self.cfg.job) if self.cfg.job else None,
            },
            "run_dir": str(rd),
            "robots": list(self.robots),
            "cell_name": self.cell_name,
            "obs": self.obs,
            "lp_stats": _read_json(rd / "local_planner.stats.json"),
            "emu_stats": {r: _read_json(rd / f"emu_{r}.stats.json") for r in self.robots},
            "stack_exit_status": stack_status,
            "unclean_exits": stack.unclean_exits(),
            "restarts": restarts,
        }
