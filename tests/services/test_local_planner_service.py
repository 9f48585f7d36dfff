"""The RT local-planner loop with real controller emulators (threads, loopback UDP, bind 0).

Plans come from a fake plan source (the :class:`PlanInbox`, as a Zenoh callback would use
it); the outbound ring is drained by the test. One test runs the whole service in-process
over a Zenoh hub on loopback. Every wait is bounded in count and time; every emulator,
loop and session started is stopped.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from controller_emu.controller import ControllerConfig
from controller_emu.emulator import ControllerEmulator
from controller_emu.link import ControllerLink
from multiflex_core.cell import CellConfig, load_cell
from multiflex_core.clock import MonotonicClock
from multiflex_core.local_planner import LocalPlanner, LocalPlannerConfig
from multiflex_core.plant import PlantParams
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol import keys
from multiflex_core.protocol.datagram import ControllerStatus
from multiflex_core.protocol.messages import (
    EventKind,
    PlanMsg,
    RobotEvent,
    RobotStateMsg,
    RobotStatus,
    SubtaskType,
    Telemetry,
)
from services.common import bridge as br
from services.local_planner.rt_loop import (
    OUT_EVENT,
    OUT_STATE,
    Detail,
    LatencyHistogram,
    LinkMode,
    RTLoop,
    RTLoopConfig,
)
from services.local_planner.service import LocalPlannerService, ServiceConfig

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[2]
CELL_FILE = REPO / "deploy" / "cells" / "deburr.toml"
T = 0.004


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(CELL_FILE)


# ------------------------------------------------------------------------- rig


class RecordingLink(ControllerLink):
    """A ControllerLink that remembers its first setpoints with the measured q at the time."""

    def __init__(self, port: int, robot: str) -> None:
        super().__init__(port, robot)
        self.sent: list[tuple[np.ndarray, np.ndarray | None]] = []
        self.dq_at_first = np.zeros(6)

    def send_setpoint(self, q: np.ndarray, t: float) -> bool:
        if len(self.sent) < 50:
            meas = np.array(self.state.q) if self.state is not None else None
            if not self.sent and self.state is not None:
                self.dq_at_first = np.array(self.state.dq)
            self.sent.append((np.array(q, dtype=float), meas))
        return super().send_setpoint(q, t)


class MutingLink(ControllerLink):
    """A ControllerLink whose receive path goes deaf while ``muted`` (datagrams read and
    dropped): what the loop sees when the controller's process stalls and its STATEs stop."""

    muted = False

    def poll(self, max_datagrams: int = 64) -> dg.State | None:
        if self.muted:
            while True:
                try:
                    self._sock.recv_into(self._buf)
                except OSError:
                    return None
        return super().poll(max_datagrams)


@dataclass
class Rig:
    cell: CellConfig
    loop: RTLoop
    emus: list[ControllerEmulator]
    links: list[ControllerLink]
    items: list[tuple[Any, ...]] = field(default_factory=list)
    seq: int = 0

    # --- plan source and outbound ring
    def plan(self, i: int, goal: np.ndarray, **kw: Any) -> int:
        self.seq += 1
        name = self.cell.robots[i].name
        q_now = np.array(self.emus[i].joint_state()[0])
        msg = PlanMsg(name, self.seq, "job1", "t1", 0, kw.pop("subtask", SubtaskType.RM),
                      np.vstack([q_now, goal]), **kw)  # fmt: skip
        ev = self.loop.inbox.offer(i, msg.encode())
        assert ev is None, ev
        return self.seq

    def pump(self) -> list[tuple[Any, ...]]:
        new = self.loop.drain()
        self.items.extend(new)
        return new

    def events(self, i: int | None = None, kind: EventKind | None = None) -> list[tuple[Any, ...]]:
        self.pump()
        return [
            it for it in self.items
            if it[0] == OUT_EVENT and (i is None or it[1] == i) and (kind is None or it[2] == kind)
        ]  # fmt: skip

    def states(self, i: int) -> list[tuple[Any, ...]]:
        self.pump()
        return [it for it in self.items if it[0] == OUT_STATE and it[1] == i]

    def wait_for(self, cond: Callable[[], Any], timeout_s: float = 5.0, what: str = "") -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:  # bounded in time (and so in count)
            v = cond()
            if v:
                return v
            time.sleep(0.01)
        pytest.fail(f"timed out after {timeout_s} s waiting for {what or cond}")


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return int(port)


def _emulator(
    cell: CellConfig,
    i: int,
    models: list[Any],
    watchdog: int,
    port: int = 0,
    params: PlantParams | None = None,
) -> ControllerEmulator:
    spec = cell.robots[i]
    return ControllerEmulator(
        ControllerConfig(robot=spec.name, period_s=T, watchdog_periods=watchdog),
        params if params is not None else PlantParams.from_model(models[i]),
        spec.home_q(),
        port=port,
        clock=MonotonicClock(spin_s=50e-6),
    )


def _make_loop(
    cell: CellConfig,
    links: list[ControllerLink],
    rt: RTLoopConfig | None = None,
    hook: Callable[[int], None] | None = None,
    initial_q: np.ndarray | None = None,
) -> RTLoop:
    robots = cell.build_robots()
    clock = MonotonicClock(spin_s=100e-6)
    lp = LocalPlanner(
        robots,
        cell.build_statics(),
        replace(LocalPlannerConfig.from_mapping(dict(cell.local_planner)), period_s=T),
        clock=clock,  # as in the service: the planner times its stages
    )
    if initial_q is None:
        initial_q = np.array([r.home_q() for r in cell.robots])
    cfg = rt or RTLoopConfig(period_s=T)
    return RTLoop(lp, links, clock, cfg, initial_q=initial_q, hook=hook)


@contextmanager
def rig(
    cell: CellConfig,
    *,
    watchdog: int = 50,
    rt: RTLoopConfig | None = None,
    hook: Callable[[int], None] | None = None,
    link_cls: type[ControllerLink] = ControllerLink,
) -> Iterator[Rig]:
    models = cell.build_robots()
    emus = [_emulator(cell, i, models, watchdog).start() for i in range(len(cell.robots))]
    links: list[ControllerLink] = []
    loop: RTLoop | None = None
    try:
        links = [link_cls(e.port, r.name) for e, r in zip(emus, cell.robots, strict=True)]
        loop = _make_loop(cell, links, rt, hook)
        loop.start()
        r = Rig(cell, loop, emus, links)
        r.wait_for(lambda: all(m == LinkMode.ACTIVE for m in loop.mode), 5.0, "controller sync")
        yield r
    finally:
        if loop is not None:
            assert loop.stop(timeout_s=3.0)
            loop.close()
        for link in links:
            link.close()
        for e in emus:
            e.stop()


def _goal(cell: CellConfig, i: int, delta_deg: float = 15.0) -> np.ndarray:
    return cell.robots[i].home_q() + np.radians([delta_deg, 0.5 * delta_deg, -delta_deg, 0, 0, 0])


# ------------------------------------------------------------------------- histogram


def test_latency_histogram_quantiles_fixed_size_and_merge() -> None:
    rng = np.random.default_rng(1)
    x = rng.lognormal(mean=np.log(50e-6), sigma=0.8, size=20_000)
    h = LatencyHistogram()
    for v in x:
        h.add(float(v))
    assert len(h.counts) == LatencyHistogram.N_BUCKETS  # never grows
    for p in (0.5, 0.99, 0.999):
        exact = float(np.quantile(x, p))
        got = h.quantile_s(p)
        assert exact * 0.999 <= got <= exact * 1.07, (p, exact, got)  # upper bucket edge
    assert h.max_ns == int(x.max() * 1e9)
    h.add(-1.0)  # negative counts as 0
    h.add(1e6)  # beyond the range: last bucket, max exact
    assert h.counts[0] == 1 and h.counts[-1] == 1 and h.max_ns == int(1e15)
    h2 = LatencyHistogram()
    h2.add(1e-3)
    n = h.n
    h.merge(h2)
    assert h.n == n + 1
    s = h.summary_us()
    assert set(s) == {"n", "mean", "p50", "p99", "p999", "max"}
    h.reset()
    assert h.n == 0 and h.summary_us() == {"n": 0} and np.isnan(h.quantile_s(0.5))


# ------------------------------------------------------------------------- behaviour


def test_plan_followed_goal_reached_and_subtask_done_once(cell: CellConfig) -> None:
    with rig(cell) as r:
        goal = _goal(cell, 0)
        seq = r.plan(0, goal)
        r.wait_for(lambda: r.events(0, EventKind.SUBTASK_DONE), 6.0, "SUBTASK_DONE")
        time.sleep(0.1)  # a few more periods: the done event must not repeat
        done = r.events(0, EventKind.SUBTASK_DONE)
        assert [e[3] for e in done] == [seq]
        assert [e[3] for e in r.events(0, EventKind.PLAN_ACCEPTED)] == [seq]
        # the measured pose follows the commanded one with the servo's lag (longer when the
        # shared core is busy): it must settle at the goal within a second
        r.wait_for(lambda: np.max(np.abs(r.emus[0].joint_state()[0] - goal)) < 5e-3, 1.0, "measured q at goal")
        # the other robot held still
        q2, dq2 = r.emus[1].joint_state()
        assert np.max(np.abs(q2 - cell.robots[1].home_q())) < 1e-6
        # decimated states: executing, then idle with the plan's seq and full progress
        st = r.states(0)
        statuses = [s[7] for s in st]
        assert RobotStatus.EXECUTING in statuses and statuses[-1] == RobotStatus.IDLE
        assert st[-1][5] == seq and st[-1][6] == 1.0
        assert 0.005 <= (st[-1][2] - st[-2][2]) <= 0.02  # ~10 ms decimation
        c = r.loop.counters()
        assert c["plans_applied"] == 1 and c["controller_faults"] == 0
        assert c["cycles"] + c["missed_deadlines"] == c["deadlines"]
        for e in r.emus:
            assert e.counters.rejected_limit == 0 and e.status == ControllerStatus.OK
        assert not r.events(kind=EventKind.FAULT)
        # the planner's own stages are timed every cycle, and they are parts of `update`
        tok = r.loop.request_window()
        r.wait_for(lambda: r.loop.window_ready(tok), 1.0, "window")
        w = r.loop.take_window()
        for stage in ("kin_dist", "traj", "qp"):
            assert w[stage]["n"] == w["update"]["n"] > 0, stage
            assert 0.0 < w[stage]["p50"] <= w["update"]["max"], stage
        parts = sum(w[s]["mean"] for s in ("kin_dist", "traj", "qp"))
        assert parts <= w["update"]["mean"] * 1.01
        # the run totals as fixed-size histogram bins (for the soak's plots)
        bins = r.loop.totals_bins()
        for stage in ("wake_late", "compute"):
            rows = bins[stage]
            assert sum(c for _, _, c in rows) == r.loop.totals()[stage]["n"] > 0
            assert all(lo < hi for lo, hi, _ in rows)
            assert all(a[1] <= b[0] for a, b in zip(rows[:-1], rows[1:], strict=True))  # ascending
            assert rows[-1][1] >= r.loop.totals()[stage]["max"]


def test_bad_plans_are_rejected_before_the_loop(cell: CellConfig) -> None:
    with rig(cell) as r:
        inbox = r.loop.inbox
        home = cell.robots[0].home_q()
        good = PlanMsg("r1", 5, "", "", 0, SubtaskType.RM, np.vstack([home, home + 0.1]))
        wire = good.to_wire()
        nan_wire = dict(wire, path=[[2, 6], np.vstack([home, home * np.nan]).tobytes()])
        bad: list[tuple[bytes, str]] = [
            (b"\x00garbage", "MessagePack"),
            (msgpack.packb(nan_wire, use_bin_type=True), "NaN"),
            (
                msgpack.packb(dict(wire, path=[[2, 5], bytes(80)]), use_bin_type=True),
                "path has 5 joints per waypoint, robot 'r1' has 6",
            ),  # a valid message (any nq travels), refused for this robot
            (PlanMsg("r2", 5, "", "", 0, SubtaskType.RM, good.path).encode(), "robot 'r2'"),
            (
                PlanMsg(
                    "r1",
                    5,
                    "",
                    "",
                    0,
                    SubtaskType.RM,
                    np.vstack([home, home + np.radians([0, 0, 0, 0, 200, 0])]),
                ).encode(),
                "joint 5",
            ),  # fmt: skip
        ]
        for data, why in bad:
            ev = inbox.offer(0, data)
            assert isinstance(ev, RobotEvent) and ev.kind == EventKind.PLAN_REJECTED
            assert why in ev.detail, (why, ev.detail)
            assert ev.robot == "r1"
        assert inbox.slots[0].sequence == 0  # nothing reached the loop's slot
        assert inbox.offer(0, good.encode()) is None
        ev = inbox.offer(0, good.encode())  # same seq again: stale
        assert ev is not None and "not greater" in ev.detail and ev.plan_seq == 5
        assert inbox.counters.rejected == len(bad) + 1 and inbox.counters.undecodable == 2
        r.wait_for(lambda: r.events(0, EventKind.PLAN_ACCEPTED), 2.0, "the good plan")
        assert r.loop.counters()["plans_applied"] == 1


def test_protective_stop_holds_reports_fault_and_recovers_after_reset(cell: CellConfig) -> None:
    stall = {"at": -1}

    def hook(cycle: int) -> None:
        if cycle == stall["at"]:
            time.sleep(12 * T)  # the loop stalls: the controllers' watchdogs trip (3 periods)

    with rig(cell, watchdog=3, hook=hook) as r:
        seq = r.plan(0, _goal(cell, 0, 40.0))
        r.wait_for(lambda: r.events(0, EventKind.PLAN_ACCEPTED), 2.0, "accepted")
        time.sleep(0.15)  # moving
        stall["at"] = r.loop.cycles + 2
        faults = r.wait_for(lambda: r.events(0, EventKind.FAULT), 3.0, "FAULT event")
        f = faults[0]
        assert f[3] == seq and f[5] == Detail.CONTROLLER_STOPPED
        assert f[6] == int(ControllerStatus.PROTECTIVE_STOP)
        assert r.loop.mode[0] == LinkMode.STOPPED
        assert r.loop.lp.active_seq(0) == 0  # plan dropped
        # the robot holds: the controller brakes to rest, the loop sends nothing to it
        r.wait_for(lambda: np.max(np.abs(r.emus[0].joint_state()[1])) == 0.0, 2.0, "at rest")
        sent = r.loop.links[0].counters.sent
        q_hold = r.emus[0].joint_state()[0]
        time.sleep(0.1)
        assert r.loop.links[0].counters.sent == sent
        assert np.array_equal(r.emus[0].joint_state()[0], q_hold)
        assert not r.events(0, EventKind.SUBTASK_DONE)
        # a plan for a stopped robot is refused, with an event
        r.plan(0, _goal(cell, 0, 5.0))
        rej = r.wait_for(lambda: r.events(0, EventKind.PLAN_REJECTED), 2.0, "refusal")
        assert rej[0][5] == Detail.NOT_READY
        # operator reset -> resync at the measured state -> RECOVERED, setpoints again
        assert r.emus[0].reset()
        r.wait_for(lambda: r.events(0, EventKind.RECOVERED), 2.0, "RECOVERED")
        assert r.loop.mode[0] == LinkMode.ACTIVE
        rejected = r.emus[0].counters.rejected_limit
        time.sleep(0.1)
        assert r.loop.links[0].counters.sent > sent
        assert r.emus[0].counters.rejected_limit == rejected == 0
        assert r.emus[0].status == ControllerStatus.OK
        assert np.max(np.abs(r.emus[0].joint_state()[0] - q_hold)) < 1e-9  # no jump
        # and it moves again on a new plan
        seq2 = r.plan(0, cell.robots[0].home_q())
        r.wait_for(
            lambda: [e for e in r.events(0, EventKind.SUBTASK_DONE) if e[3] == seq2], 8.0, "done"
        )
        c = r.loop.counters()
        assert c["overruns"] >= 1 and c["controller_faults"] >= 1


def test_rejected_setpoint_stops_commanding_and_auto_reset_recovers(cell: CellConfig) -> None:
    """The controller's joint limit is tighter than the planner's: it rejects a setpoint."""
    models = cell.build_robots()
    p = PlantParams.from_model(models[0])
    home = cell.robots[0].home_q()
    q_max = p.q_max.copy()
    q_max[0] = home[0] + np.radians(5.0)
    emus = [
        _emulator(cell, 0, models, watchdog=3, params=replace(p, q_max=q_max)).start(),
        _emulator(cell, 1, models, watchdog=50).start(),
    ]
    loop: RTLoop | None = None
    try:
        links = [ControllerLink(e.port, r.name) for e, r in zip(emus, cell.robots, strict=True)]
        loop = _make_loop(cell, links, RTLoopConfig(period_s=T, auto_reset=True))
        loop.start()
        r = Rig(cell, loop, emus, links)
        r.wait_for(lambda: all(m == LinkMode.ACTIVE for m in loop.mode), 5.0, "sync")
        seq = r.plan(0, _goal(cell, 0, 15.0))  # joint 1 +15 deg: beyond the controller's +5
        f = r.wait_for(lambda: r.events(0, EventKind.FAULT), 5.0, "FAULT")[0]
        assert f[3] == seq and f[5] == Detail.SETPOINT_REJECTED and f[7] & 1  # JOINT_LIMIT
        assert loop.mode[0] == LinkMode.STOPPED and loop.lp.active_seq(0) == 0
        sent = links[0].counters.sent
        # the rejected setpoint, and at most the one already in flight: the emulator's
        # fault report and the loop's next period race across threads (a CI run on the
        # 2-core machine saw the report land after the next send); none once it landed
        rejected = emus[0].counters.rejected_limit
        assert 1 <= rejected <= 2
        # the watchdog brings the robot to rest, auto_reset clears the controller, resync
        r.wait_for(lambda: r.events(0, EventKind.RECOVERED), 5.0, "RECOVERED")
        assert emus[0].status == ControllerStatus.OK and not emus[0].faults
        assert emus[0].counters.watchdog_trips == 1
        time.sleep(0.1)
        assert links[0].counters.sent > sent and emus[0].counters.rejected_limit == rejected
        assert loop.mode[1] == LinkMode.ACTIVE and emus[1].counters.rejected_limit == 0
    finally:
        if loop is not None:
            loop.stop()
            loop.close()
        for e in emus:
            e.stop()


def test_restart_resyncs_without_a_setpoint_jump(cell: CellConfig) -> None:
    models = cell.build_robots()
    emus = [_emulator(cell, i, models, watchdog=50).start() for i in range(2)]
    loops: list[RTLoop] = []
    try:
        links = [ControllerLink(e.port, r.name) for e, r in zip(emus, cell.robots, strict=True)]
        a = _make_loop(cell, links, RTLoopConfig(period_s=T, stop_decel_s=0.0))
        loops.append(a)
        a.start()
        ra = Rig(cell, a, emus, links)
        ra.wait_for(lambda: all(m == LinkMode.ACTIVE for m in a.mode), 5.0, "sync A")
        # the next process, built beforehand so that it starts while the robot still brakes:
        # new links, new planner (assuming home until the controller answers)
        links_b = [RecordingLink(e.port, r.name) for e, r in zip(emus, cell.robots, strict=True)]
        b = _make_loop(cell, links_b, RTLoopConfig(period_s=T, warmup_cycles=2))
        loops.append(b)
        ra.plan(0, _goal(cell, 0, 60.0))
        ra.wait_for(lambda: np.max(np.abs(emus[0].joint_state()[1])) > 1.0, 3.0, "moving fast")
        assert a.stop()  # mid-motion, no deceleration by the loop
        a.close_links()  # BYE: the controller brakes and holds
        b.start()
        rb = Rig(cell, b, emus, links_b)
        rb.wait_for(lambda: all(m == LinkMode.ACTIVE for m in b.mode), 5.0, "sync B")
        rb.wait_for(lambda: len(links_b[0].sent) >= 5, 2.0, "setpoints")
        # the controller answered while the robot still braked: B waited for it to come to
        # rest before taking over (a moving robot would be anchored behind its measured state)
        assert b.counters()["sync_rest_waits"] >= 1
        assert np.max(np.abs(links_b[0].dq_at_first)) <= b.cfg.sync_rest_dq
        q_sp, q_meas = links_b[0].sent[0]
        assert q_meas is not None
        dq_max = models[0].dq_max
        # within one period's motion of the measured position (not the assumed home)
        assert np.all(np.abs(q_sp - q_meas) <= dq_max * T * 1.0001)
        assert np.max(np.abs(q_meas - cell.robots[0].home_q())) > 0.01
        for e in emus:
            assert e.counters.rejected_limit == 0
            assert e.status == ControllerStatus.OK
        rb.wait_for(lambda: np.max(np.abs(emus[0].joint_state()[1])) < 1e-6, 2.0, "held")
        assert emus[0].counters.rejected_limit == 0  # the whole decelerating stream accepted
    finally:
        for lp_loop in loops:
            lp_loop.stop()
            lp_loop.close()
        for e in emus:
            e.stop()


def test_lost_controller_is_reconnected_in_a_new_session(cell: CellConfig) -> None:
    """Soak defect: STATEs stopped for > state_timeout while the robot moved (the
    controller's process stalled); the loop declared the controller lost, then took the old
    session's STATEs that came back as a reconnect and resumed the stream from the measured
    (held) state — checked by the controller against the setpoints before the gap, it was
    rejected (VELOCITY|ACCELERATION). The loop must open a new session and take over only
    once the robot is at rest."""
    rt = RTLoopConfig(period_s=T, state_timeout_s=0.06)
    with rig(cell, watchdog=1000, rt=rt, link_cls=MutingLink) as r:
        link = r.loop.links[0]
        assert isinstance(link, MutingLink)
        old_session = link.session
        r.plan(0, _goal(cell, 0, 80.0))
        r.wait_for(lambda: np.max(np.abs(r.emus[0].joint_state()[1])) > 1.0, 3.0, "moving fast")
        link.muted = True
        r.wait_for(lambda: r.events(0, EventKind.CONTROLLER_LOST), 2.0, "controller lost")
        link.muted = False
        r.wait_for(lambda: r.events(0, EventKind.RECOVERED), 3.0, "RECOVERED")
        assert link.session not in (0, old_session)
        time.sleep(0.1)  # setpoints flow again
        assert r.loop.mode[0] == LinkMode.ACTIVE
        assert r.emus[0].counters.rejected_limit == 0
        assert r.emus[0].status == ControllerStatus.OK and not r.emus[0].faults
        assert not r.events(0, EventKind.FAULT)
        q_meas = r.emus[0].joint_state()[0]
        assert np.all(np.abs(link.state.q - q_meas) < 1e-3)  # following, no jump
        # a plan after the reconnect is executed
        seq = r.plan(0, _goal(cell, 0, 10.0))
        r.wait_for(
            lambda: [e for e in r.events(0, EventKind.SUBTASK_DONE) if e[3] == seq], 6.0, "done"
        )
        assert r.emus[0].counters.rejected_limit == 0


class ScriptedLink:
    """A controller link without a controller: HELLO opens a session at once, and ``poll``
    returns a fresh STATE with the scripted velocity unless ``silent``."""

    def __init__(self, port: int, q0: np.ndarray) -> None:
        self.port = port
        self.session = 0
        self.welcome: dg.Welcome | None = None
        self.state: dg.State | None = None
        self.q = tuple(float(x) for x in q0)
        self.dq = (0.0,) * 6
        self.silent = False
        self.hellos = 0
        self.forgets = 0
        self.setpoints = 0
        self._seq = 0
        self._next_session = 100

    def send_hello(self) -> int:
        self.hellos += 1
        self._next_session += 1
        self.session = self._next_session
        return self.hellos

    def forget_session(self) -> None:
        self.forgets += 1
        self.session = 0
        self.state = None

    def poll(self, max_datagrams: int = 64) -> dg.State | None:
        if self.silent or self.session == 0:
            return None
        self._seq += 1
        self.state = dg.State(
            self.session, self._seq, 0, 0, 0.0, self.q, self.dq, ControllerStatus.OK,
            dg.Fault.NONE, dg.ControllerCounters._make([0] * len(dg.ControllerCounters._fields)),
        )  # fmt: skip
        return self.state

    def send_setpoint(self, q: np.ndarray, t: float) -> bool:
        self.setpoints += 1
        return True

    def send_reset(self) -> bool:
        return True

    def close(self) -> None:
        pass


def test_controller_silent_while_waiting_for_rest_gets_a_new_session(cell: CellConfig) -> None:
    """A controller that answers while its robot still moves, then goes silent: the loop must
    not wait on that session for ever — it starts a new one and syncs once the robot rests."""
    q0 = np.array([r.home_q() for r in cell.robots])
    links = [ScriptedLink(1, q0[0]), ScriptedLink(2, q0[1])]
    links[0].dq = (0.5, 0, 0, 0, 0, 0)  # r1 still moving when its controller answers
    rt = RTLoopConfig(period_s=T, state_timeout_s=0.05)
    loop = _make_loop(cell, links, rt)  # type: ignore[arg-type]
    loop.start()
    try:
        r = Rig(cell, loop, [], [])  # type: ignore[arg-type]
        r.wait_for(lambda: loop.mode[1] == LinkMode.ACTIVE, 3.0, "r2 synced")
        r.wait_for(lambda: loop.counters()["sync_rest_waits"] == 1, 3.0, "r1 waits for rest")
        assert loop.mode[0] == LinkMode.CONNECTING and links[0].setpoints == 0
        hellos = links[0].hellos
        links[0].silent = True
        r.wait_for(lambda: links[0].forgets >= 1, 2.0, "silent session given up")
        r.wait_for(lambda: links[0].hellos > hellos, 2.0, "a new HELLO")
        links[0].dq = (0.0,) * 6
        links[0].silent = False
        r.wait_for(lambda: loop.mode[0] == LinkMode.ACTIVE, 3.0, "r1 synced at rest")
        time.sleep(0.05)
        assert links[0].setpoints > 0
    finally:
        loop.stop()


def test_overruns_are_counted_never_absorbed(cell: CellConfig) -> None:
    slow = {50, 100}

    def hook(cycle: int) -> None:
        if cycle in slow:
            time.sleep(2.5 * T)

    with rig(cell, hook=hook) as r:
        r.wait_for(lambda: r.loop.cycles > 130, 5.0, "130 cycles")
        c = r.loop.counters()
        assert c["overruns"] >= 2
        assert c["missed_deadlines"] >= 4  # 2.5 T of extra work misses >= 2 deadlines each
        assert c["cycles"] + c["missed_deadlines"] == c["deadlines"]
        tok = r.loop.request_window()
        r.wait_for(lambda: r.loop.window_ready(tok), 1.0, "window")
        w = r.loop.take_window()
        assert w["compute"]["max"] >= 2.5 * T * 1e6
        assert w["wake_late"]["n"] == w["compute"]["n"] > 100
        for e in r.emus:
            assert e.counters.rejected_limit == 0


def test_controller_that_never_answers_gets_a_fault_and_syncs_later(cell: CellConfig) -> None:
    models = cell.build_robots()
    emu1 = _emulator(cell, 0, models, watchdog=50).start()
    port2 = _free_udp_port()
    emu2: ControllerEmulator | None = None
    loop: RTLoop | None = None
    links: list[ControllerLink] = []
    try:
        links = [ControllerLink(emu1.port, "r1"), ControllerLink(port2, "r2")]
        loop = _make_loop(cell, links, RTLoopConfig(period_s=T, sync_timeout_s=0.2))
        loop.start()
        r = Rig(cell, loop, [emu1], links)
        f = r.wait_for(lambda: r.events(1, EventKind.FAULT), 3.0, "sync timeout")
        assert f[0][5] == Detail.SYNC_TIMEOUT
        assert loop.mode == [LinkMode.ACTIVE, LinkMode.CONNECTING]
        assert links[1].counters.sent == 0  # no setpoints for an unsynced robot
        assert [s[7] for s in r.states(1)][-1] == RobotStatus.DISCONNECTED
        # the controller comes up later on its port: synced, RECOVERED
        emu2 = _emulator(cell, 1, models, watchdog=50, port=port2).start()
        r.wait_for(lambda: r.events(1, EventKind.RECOVERED), 3.0, "RECOVERED")
        assert loop.mode[1] == LinkMode.ACTIVE
        time.sleep(0.05)
        assert links[1].counters.sent > 0 and emu2.counters.rejected_limit == 0
    finally:
        if loop is not None:
            loop.stop()
            loop.close()
        emu1.stop()
        if emu2 is not None:
            emu2.stop()


def test_rt_setup_applies_or_warns_and_restores_gc(
    cell: CellConfig, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    assert gc.isenabled()

    # refused: a warning, the loop runs anyway at normal priority
    def refuse(*a: Any) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    cfg = RTLoopConfig(period_s=T, rt_priority=50, cpu=0, switch_interval_s=0.001)
    with rig(cell, rt=cfg) as r:
        rep = r.loop.rt
        assert rep.fifo_priority is None
        assert any("SCHED_FIFO" in w and "not permitted" in w for w in rep.warnings)
        assert any("not permitted" in m for m in caplog.messages)
        assert rep.gc_frozen and not gc.isenabled()
        assert rep.switch_interval_s == pytest.approx(0.001)
        if rep.cpu is not None:
            assert os.sched_getaffinity(rep.tid) == {0}
        r.wait_for(lambda: r.loop.cycles > 20, 2.0, "cycles")
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert abs(__import__("sys").getswitchinterval() - 0.005) < 1e-9
    monkeypatch.undo()
    # permitted (e.g. as root): the loop thread really runs SCHED_FIFO
    cfg = RTLoopConfig(period_s=T, rt_priority=10)
    with rig(cell, rt=cfg) as r:
        rep = r.loop.rt
        if rep.fifo_priority is None:
            pytest.skip(f"SCHED_FIFO not permitted here: {rep.warnings}")
        assert os.sched_getscheduler(rep.tid) == os.SCHED_FIFO
        assert os.sched_getparam(rep.tid).sched_priority == 10


# ------------------------------------------------------------------------- the service


def test_service_over_zenoh_plans_events_state_telemetry(cell: CellConfig) -> None:
    """The whole shell in-process: a hub session plays the planner."""
    models = cell.build_robots()
    emus = [_emulator(cell, i, models, watchdog=50).start() for i in range(2)]
    links = [ControllerLink(e.port, r.name) for e, r in zip(emus, cell.robots, strict=True)]
    hub, hub_port = br.open_hub()
    got: dict[str, list[Any]] = {"event": [], "state": [], "telemetry": [], "alive": []}
    lock = threading.Lock()

    def collect(what: str, decode: Callable[[bytes], Any]) -> Callable[[Any], None]:
        def cb(sample: Any) -> None:
            with lock:
                got[what].append(decode(sample.payload.to_bytes()))

        return cb

    subs = [
        hub.declare_subscriber(keys.robot_event_all(cell.name), collect("event", RobotEvent.decode)),
        hub.declare_subscriber(keys.robot_state_all(cell.name), collect("state", RobotStateMsg.decode)),
        hub.declare_subscriber(keys.telemetry(cell.name, "lp_test"), collect("telemetry", Telemetry.decode)),
        hub.liveliness().declare_subscriber(
            keys.alive(cell.name, "lp_test"), lambda s: got["alive"].append(str(s.kind)), history=True
        ),
    ]  # fmt: skip
    loop = _make_loop(cell, links)
    svc = LocalPlannerService(
        loop,
        ServiceConfig(cell=cell.name, name="lp_test", telemetry_interval_s=0.3, log_interval_s=0),
        lambda: br.Bridge.open(None, br.peer_overrides(hub_port)),
        install_signals=False,
    )
    result: dict[str, Any] = {}

    def run() -> None:
        result["rc"] = asyncio.run(svc.run())

    th = threading.Thread(target=run, daemon=True)
    th.start()

    def wait(cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with lock:
                v = cond()
            if v:
                return v
            time.sleep(0.02)
        pytest.fail(f"timed out waiting for {what}")

    try:
        wait(lambda: got["alive"], 10.0, "liveliness token")
        wait(
            lambda: {s.robot for s in got["state"] if s.status == RobotStatus.IDLE} == {"r1", "r2"},
            10.0,
            "both robots synced and idle",
        )
        pub = hub.declare_publisher(keys.robot_plan(cell.name, "r1"))
        pub.put(b"not a plan")
        rej = wait(
            lambda: [e for e in got["event"] if e.kind == EventKind.PLAN_REJECTED], 5.0, "rejection"
        )
        assert rej[0].robot == "r1" and rej[0].plan_seq == 0 and "MessagePack" in rej[0].detail
        home = cell.robots[0].home_q()
        goal = _goal(cell, 0)
        pub.put(PlanMsg("r1", 1, "j", "t", 0, SubtaskType.RM, np.vstack([home, goal])).encode())
        wait(
            lambda: [
                e for e in got["event"] if e.kind == EventKind.SUBTASK_DONE and e.plan_seq == 1
            ],
            8.0,
            "SUBTASK_DONE",
        )
        wait(lambda: len(got["telemetry"]) >= 2, 5.0, "telemetry")
        with lock:
            tel = got["telemetry"][-1]
            last = [s for s in got["state"] if s.robot == "r1"][-1]
        for k in ("wake_late_us_p50", "wake_late_us_p99", "wake_late_us_p999", "wake_late_us_max",
                  "compute_us_p50", "compute_us_p99", "update_us_p99"):  # fmt: skip
            assert k in tel.stats, k
        for k in (
            "cycles",
            "overruns",
            "missed_deadlines",
            "qp_failures",
            "qp_fallbacks",
            "faults",
        ):
            assert k in tel.counters, k
        assert tel.counters["cycles"] > 0 and tel.counters["plans_rejected_inbox"] == 1
        assert last.plan_seq == 1
        # the measured pose settles at the goal (the servo lags the setpoints, more when the
        # in-process emulators are starved on a loaded machine: measured once in CI, 0.059 rad
        # past the goal right after SUBTASK_DONE, the plant still braking)
        wait(
            lambda: (
                (st := [s for s in got["state"] if s.robot == "r1"][-1]).progress == 1.0
                and np.max(np.abs(st.q - goal)) < 0.01
            ),
            3.0,
            "measured pose at the goal",
        )
    finally:
        svc.request_stop()
        th.join(10.0)
        for s in subs:
            s.undeclare()
        hub.close()
        for link in links:
            link.close()
        for e in emus:
            e.stop()
    assert not th.is_alive()
    assert result.get("rc") == 0
    assert svc.final_stats["counters"]["cycles"] > 0
    json.dumps(svc.final_stats, default=float)  # JSON-able
    assert loop.links[0].session == 0  # BYE sent at shutdown
