"""The hardware-driver seam of the RT service: the cell's ``[robots.controller]`` table, the
driver registry, the ``emu_udp`` driver's connection state machine (a scripted client, no
sockets), and the pacing seam (a controller-paced emulator on loopback paces the loop; the
clock-paced loop is unchanged). Every wait is bounded; every emulator and loop is stopped.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller_emu.controller import ControllerConfig
from controller_emu.emulator import ControllerEmulator
from multiflex_core.cell import CellConfig, ControllerSpec, load_cell, parse_cell
from multiflex_core.clock import MonotonicClock
from multiflex_core.errors import ConfigError
from multiflex_core.local_planner import LocalPlanner, LocalPlannerConfig
from multiflex_core.plant import PlantParams
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol.datagram import ControllerStatus, Fault
from services.local_planner import drivers as hw
from services.local_planner.drivers.emu_udp import (
    EmuUdpClient,
    EmuUdpConfig,
    EmuUdpDriver,
    make_driver,
)
from services.local_planner.rt_loop import HardwareMode, RTLoop, RTLoopConfig

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[2]
CELL_FILE = REPO / "deploy" / "cells" / "deburr.toml"
DESC = str(REPO / "deploy" / "robots" / "viper650.toml")
T = 0.004


def _cell(robot_extra: str = "", controller: str | None = None) -> dict[str, Any]:
    import tomllib

    text = f'''
[cell]
name = "c"
[grid]
origin = [0, 0, 0]
size = [1, 1, 1]
resolution = 0.1
[[robots]]
name = "r1"
description = "{DESC}"
{robot_extra}
'''
    if controller is not None:
        text += "[robots.controller]\n" + controller
    return tomllib.loads(text)


# ------------------------------------------------------------------------- the cell table


def test_controller_table_defaults_and_fields() -> None:
    c = parse_cell(_cell()).robots[0].controller
    assert c == ControllerSpec("emu_udp", "127.0.0.1", 0, None, "loop", {})
    c = parse_cell(
        _cell(
            controller='driver = "emu_udp"\nhost = "10.0.0.5"\nport = 49152\n'
            'watchdog_periods = 5\npacing = "controller"\nstate_timeout_s = 0.2\n'
        )  # fmt: skip
    ).robots[0]
    assert c.controller == ControllerSpec(
        "emu_udp", "10.0.0.5", 49152, 5, "controller", {"state_timeout_s": 0.2}
    )
    assert c.udp_port == 49152  # the old attribute name reads the table's port
    for host in ("192.168.1.20", "::1", "fe80::1", "robot-1.cell.example", "localhost"):
        assert parse_cell(_cell(controller=f'host = "{host}"\n')).robots[0].controller.host == host


@pytest.mark.parametrize(
    ("controller", "field"),
    [
        ('host = "not a host"\n', "controller.host"),
        ('host = "-bad.example"\n', "controller.host"),
        ('host = "10.0.0.300"\n', "controller.host"),
        ("host = 5\n", "controller.host"),
        ("port = 70000\n", "controller.port"),
        ('pacing = "sometimes"\n', "controller.pacing"),
        ("watchdog_periods = 0\n", "controller.watchdog_periods"),
        ('driver = "bad name"\n', "controller.driver"),
    ],
)
def test_controller_table_rejects_bad_values(controller: str, field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_cell(_cell(controller=controller))
    assert field in str(exc.value)


def test_udp_port_is_a_deprecated_shorthand() -> None:
    with pytest.warns(FutureWarning, match=r"udp_port is deprecated.*\[robots.controller\] port"):
        spec = parse_cell(_cell("udp_port = 47111")).robots[0]
    assert spec.controller.port == 47111 and spec.udp_port == 47111
    with pytest.raises(ConfigError, match="give the port once"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parse_cell(_cell("udp_port = 47111", "port = 47112\n"))


def test_two_robots_may_not_share_one_endpoint() -> None:
    data = _cell(controller="port = 47111\n")
    data["robots"].append(dict(data["robots"][0], name="r2"))
    with pytest.raises(ConfigError, match="used by another robot"):
        parse_cell(data)
    data["robots"][1] = dict(data["robots"][1], controller={"port": 47111, "host": "10.0.0.6"})
    assert len(parse_cell(data).robots) == 2  # same port on another host


def test_shipped_cells_use_the_controller_table_on_loopback() -> None:
    for f in sorted((REPO / "deploy" / "cells").glob("*.toml")):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no deprecated key in a shipped cell
            cell = load_cell(f)
        for r in cell.robots:
            assert r.controller.driver == "emu_udp" and r.controller.host == "127.0.0.1", f
            assert r.controller.port > 0 and r.controller.pacing == "loop", f


def test_supervisor_reads_the_cell_through_the_core() -> None:
    from deploy import supervisor as sv

    assert sv.read_cell(CELL_FILE) == ("deburr", ("r1", "r2"))
    with pytest.raises(ConfigError, match="not valid TOML"):  # the core's reader
        sv.read_cell(Path(__file__))


# ------------------------------------------------------------------------- registry


def test_registry_builds_the_emu_udp_driver_and_checks_options() -> None:
    assert "emu_udp" in hw.driver_names()
    spec = ControllerSpec(
        "emu_udp", "localhost", 47999, None, "controller", {"sync_timeout_s": 0.3}
    )
    d = hw.create(spec, "r1", T, auto_reset=True, state_timeout_s=None)
    try:
        assert isinstance(d, EmuUdpDriver) and d.pacing == hw.Pacing.CONTROLLER
        assert d.cfg.sync_timeout_s == 0.3 and d.cfg.auto_reset  # cell option, override
        assert d.cfg.state_timeout_s == EmuUdpConfig().state_timeout_s  # None: not overridden
        assert d.health().endpoint == "udp://localhost:47999"
        assert d.health().mode == hw.HardwareMode.CONNECTING
    finally:
        d.deactivate()
    with pytest.raises(ConfigError, match="unknown driver 'kuka_rsi'"):
        hw.create(replace(spec, driver="kuka_rsi"), "r1", T)
    with pytest.raises(ConfigError, match="unknown option.*bogus"):
        make_driver(replace(spec, options={"bogus": 1}), "r1", T)
    with pytest.raises(ConfigError, match="port"):
        make_driver(replace(spec, port=0), "r1", T)
    with pytest.raises(ConfigError, match="state_timeout_s"):
        make_driver(spec, "r1", 0.5)  # 0.1 s timeout for a 0.5 s period
    with pytest.raises(ConfigError, match="cannot resolve"):
        make_driver(replace(spec, host="no-such-host.invalid"), "r1", T)


def test_only_one_driver_may_pace_the_loop() -> None:
    cell = load_cell(CELL_FILE)
    lp = LocalPlanner(cell.build_robots(), cell.build_statics(), replace(
        LocalPlannerConfig.from_mapping(dict(cell.local_planner)), period_s=T))  # fmt: skip
    drivers = [_Scripted.driver(EmuUdpConfig(pacing="controller")) for _ in range(2)]
    with pytest.raises(ConfigError, match="at most one"):
        RTLoop(lp, drivers, MonotonicClock(), RTLoopConfig(period_s=T))


# ------------------------------------------------------------------------- state machine


class _Scripted:
    """A client without a controller (virtual time, no socket): HELLO → session at once
    (with a WELCOME), ``poll`` returns the scripted STATE unless silent."""

    def __init__(self) -> None:
        self.host, self.port, self.robot = "scripted", 1, "r1"
        self.session = 0
        self.welcome: dg.Welcome | None = None
        self.state: dg.State | None = None
        self.silent = False
        self.status = ControllerStatus.OK
        self.faults = Fault.NONE
        self.dq = (0.0,) * 6
        self.period_s = T
        self.hellos = self.forgets = self.resets = 0
        self.sent: list[tuple[float, ...]] = []
        self.stamps: list[float] = []
        self._seq = 0

    @classmethod
    def driver(cls, cfg: EmuUdpConfig | None = None) -> EmuUdpDriver:
        return EmuUdpDriver(cls(), T, cfg)  # type: ignore[arg-type]

    def send_hello(self) -> int:
        self.hellos += 1
        self.session = 100 + self.hellos
        self.welcome = dg.Welcome(self.hellos, self.session, "r1", self.period_s, (0.0,) * 6)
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
            self.session, self._seq, 0, 0, 100.0 + self._seq, (0.1,) * 6, self.dq, self.status,
            self.faults, dg.ControllerCounters._make([0] * len(dg.COUNTER_NAMES)),
        )  # fmt: skip
        return self.state

    def send_setpoint(self, q: np.ndarray, t: float) -> bool:
        self.sent.append(tuple(q))
        self.stamps.append(t)
        return True

    def send_reset(self) -> bool:
        self.resets += 1
        self.faults = Fault.NONE
        self.status = ControllerStatus.OK
        return True

    def close(self) -> None:
        self.session = 0


def _run(d: EmuUdpDriver, t0: float, t1: float) -> tuple[float, list[Any]]:
    """Read every period from t0 to t1 (virtual time); the events reported."""
    events: list[Any] = []
    t = t0
    while t < t1 - 1e-12:
        d.read(t)
        events += [e[0] for e in d.events]
        d.events.clear()
        t += T
    return t, events


def test_state_machine_sync_stop_reset_loss_and_new_session() -> None:
    E = hw.DriverEvent
    d = _Scripted.driver(EmuUdpConfig(auto_reset=True, state_timeout_s=0.05))
    c: Any = d.client
    d.activate(0.0)
    t, ev = _run(d, 0.0, 0.02)
    assert ev == [E.SYNCED] and d.mode == HardwareMode.ACTIVE and c.hellos == 1
    assert d.write(np.zeros(6), 7.0) and c.stamps == [7.0]  # loop pacing: the loop's stamp
    c.status, c.faults = ControllerStatus.PROTECTIVE_STOP, Fault.WATCHDOG
    t, ev = _run(d, t, t + 0.02)
    assert ev[0] == E.STOPPED and ev[1] == E.RESET_SENT  # at rest: auto reset at once
    assert E.RESET_SENT in ev and E.SYNCED in ev and c.resets == 1  # at rest: auto reset
    assert d.mode == HardwareMode.ACTIVE
    c.faults = Fault.JOINT_LIMIT  # a rejected setpoint, status OK
    t, ev = _run(d, t, t + 0.008)
    assert ev[0] == E.REJECTED and d.mode == HardwareMode.STOPPED
    c.faults = Fault.NONE
    t, ev = _run(d, t, t + 0.008)
    assert ev == [E.SYNCED]
    session = c.session
    c.silent = True
    t, ev = _run(d, t, t + 0.1)
    assert ev == [E.LOST] and d.mode == HardwareMode.CONNECTING and c.forgets == 1
    c.silent = False
    t, ev = _run(d, t, t + 0.02)
    assert ev == [E.SYNCED] and c.session not in (0, session)  # a new session


def test_state_machine_waits_for_rest_and_reports_sync_timeout_once() -> None:
    E = hw.DriverEvent
    d = _Scripted.driver(EmuUdpConfig(sync_timeout_s=0.1, state_timeout_s=0.05))
    c: Any = d.client
    c.dq = (0.5,) + (0.0,) * 5
    c.period_s = 0.008
    d.activate(0.0)
    t, ev = _run(d, 0.0, 0.3)
    assert ev == [E.WAIT_REST, E.SYNC_TIMEOUT] and d.mode == HardwareMode.CONNECTING
    assert d.sync_rest_waits == 1
    c.dq = (0.0,) * 6
    t, ev = _run(d, t, t + 0.02)
    assert ev == [E.PERIOD_MISMATCH, E.SYNCED]


def test_controller_paced_write_echoes_the_state_stamp() -> None:
    d = _Scripted.driver(EmuUdpConfig(pacing="controller"))
    c: Any = d.client
    d.activate(0.0)
    _run(d, 0.0, 0.02)
    st = d.read(0.03)
    assert st is not None
    d.write(np.zeros(6), 0.03)
    assert c.stamps[-1] == st.t != 0.03


# ------------------------------------------------------------------------- pacing


def _emulators(cell: CellConfig, pacing: list[str]) -> list[ControllerEmulator]:
    models = cell.build_robots()
    return [
        ControllerEmulator(
            ControllerConfig(robot=r.name, period_s=T, watchdog_periods=50),
            PlantParams.from_model(models[i]),
            r.home_q(),
            clock=MonotonicClock(spin_s=50e-6),
            rt_priority=50,  # as in the stack (below the loop's); a warning if not permitted
            pacing=pacing[i],
        ).start()
        for i, r in enumerate(cell.robots)
    ]


def _loop(cell: CellConfig, drivers: list[EmuUdpDriver]) -> RTLoop:
    clock = MonotonicClock(spin_s=100e-6)
    lp = LocalPlanner(cell.build_robots(), cell.build_statics(), replace(
        LocalPlannerConfig.from_mapping(dict(cell.local_planner)), period_s=T), clock=clock)  # fmt: skip
    # SCHED_FIFO where permitted (as the service runs it): the figures are about the seam,
    # not about how long other processes on a shared test machine keep the CPU
    return RTLoop(lp, drivers, clock, RTLoopConfig(period_s=T, rt_priority=60),
                  initial_q=np.array([r.home_q() for r in cell.robots]))  # fmt: skip


def _wait(cond: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


@pytest.mark.parametrize("paced", [True, False], ids=["controller-paced", "clock-paced"])
def test_loop_paced_by_its_controller_answers_within_each_cycle(paced: bool) -> None:
    cell = load_cell(CELL_FILE)
    emus = _emulators(cell, ["controller" if paced else "loop", "loop"])
    drivers = [
        EmuUdpDriver(EmuUdpClient(emus[0].port, "r1"), T,
                     EmuUdpConfig(pacing="controller" if paced else "loop")),
        EmuUdpDriver(EmuUdpClient(emus[1].port, "r2"), T),
    ]  # fmt: skip
    loop = _loop(cell, drivers)
    try:
        assert (loop.pacer is drivers[0]) is paced
        loop.start()
        _wait(lambda: all(m == HardwareMode.ACTIVE for m in loop.mode), 5.0, "sync")
        c0, p0, k0 = loop.cycles, loop.paced_cycles, loop.deadlines
        s0 = emus[0].pacing_counters.as_dict()
        time.sleep(2.0)  # bounded run: 500 controller periods
        c1, p1, k1 = loop.cycles, loop.paced_cycles, loop.deadlines
        s1 = emus[0].pacing_counters.as_dict()
        d = {k: s1[k] - s0[k] for k in s1}
        counters = loop.counters()
        assert all(m == HardwareMode.ACTIVE for m in loop.mode)
        for e in emus:
            assert e.counters.rejected_limit == 0 and e.counters.watchdog_trips == 0
            assert e.status == ControllerStatus.OK
        if paced:
            # the cycles start on the controller's states, and answer each within its cycle
            # (a state later than half a period lets the loop run one cycle on its own clock:
            # its setpoint is an extra answer to the previous state, ``unmatched``)
            info = (c1 - c0, p1 - p0, d)
            assert d["states"] >= 400 and p1 - p0 >= 0.95 * d["states"], info
            assert d["late"] == 0 and d["missing"] == 0, info
            assert d["on_time"] >= d["states"] - 1, info
            assert d["unmatched"] <= (c1 - c0) - (p1 - p0), info
            lat = emus[0].stats()["pacing"]["answer_latency_us"]
            assert lat["max"] < T * 1e6, lat
        else:
            # the clock-paced loop: unchanged, nothing counted by the (clock-paced) emulator
            assert p1 == 0 and counters["paced_cycles"] == 0 and "pacing" not in emus[0].stats()
            assert k1 - k0 >= 450 and c1 - c0 >= 0.9 * (k1 - k0), (c1 - c0, k1 - k0)
            assert counters["cycles"] + counters["missed_deadlines"] == counters["deadlines"]
    finally:
        loop.stop()
        loop.close()
        for e in emus:
            e.stop()


def test_emulator_counts_missing_and_late_answers() -> None:
    """The emulator's accounting itself: a client that answers some STATEs late (echoing an
    older stamp) and skips others."""
    cell = load_cell(CELL_FILE)
    emu = _emulators(cell, ["controller", "loop"])[:1]
    try:
        with EmuUdpClient(emu[0].port, "r1") as cl:
            cl.handshake(timeout_s=2.0)
            q = np.array(cell.robots[0].home_q())
            stamps: list[float] = []
            deadline = time.monotonic() + 3.0
            n = 0
            while n < 60 and time.monotonic() < deadline:  # bounded in count and time
                st = cl.poll()
                if st is None:
                    time.sleep(2e-4)
                    continue
                stamps.append(st.t)
                n += 1
                if n <= 20 or n % 10:  # answer in time
                    cl.send_setpoint(q, st.t)
                elif n % 20 == 0:  # late: the previous STATE's stamp, after this one came
                    cl.send_setpoint(q, stamps[-2])
                # else (n = 30, 50): no answer: missing
            time.sleep(3 * T)
        c = emu[0].pacing_counters
        # 2 late answers (each also leaves its own STATE unanswered), 2 skipped; a loaded host
        # may delay more answers past the next STATE (late) or skip one (missing)
        assert c.late >= 2 and c.missing >= 4, c.as_dict()
        assert c.on_time >= 40 and c.unmatched == 0, c.as_dict()
    finally:
        for e in emu:
            e.stop()


def test_emulator_command_line_takes_pacing_and_watchdog_from_the_cell(tmp_path: Path) -> None:
    from controller_emu.__main__ import build_parser, make_emulator

    text = CELL_FILE.read_text().replace("../robots/", str(REPO / "deploy" / "robots") + "/")
    text = text.replace("port = 47101", 'port = 0\nwatchdog_periods = 7\npacing = "controller"', 1)
    text = text.replace("port = 47102", "port = 0", 1)  # free ports: never a shipped one
    cell = tmp_path / "cell.toml"
    cell.write_text(text)
    for argv, want in (
        ([], ("controller", 7)),
        (["--pacing", "loop", "--watchdog-periods", "4"], ("loop", 4)),
    ):
        emu = make_emulator(
            build_parser().parse_args(["--cell", str(cell), "--robot", "r1", *argv])
        )
        try:
            assert (emu.pacing, emu.cfg.watchdog_periods) == want
        finally:
            emu.stop()
    emu = make_emulator(build_parser().parse_args(["--cell", str(cell), "--robot", "r2"]))
    try:
        assert (emu.pacing, emu.cfg.watchdog_periods) == ("loop", 3) and emu.port > 0
    finally:
        emu.stop()
