"""The cell monitor fed by the controllers' own state datagrams (services.monitor).

Two controller emulators (threads, real UDP on 127.0.0.1, free ports) hold poses that the
RT process does not report: a fake RT process opens their sessions (HELLO, so that they
stream STATE) and relays on Zenoh a wrong pose for ``r1`` and nothing for ``r2``. The
monitor's figures must be the distances at the controllers' poses. (The relayed-state
mode, for a monitor without a port, is ``test_planner_service.py::…monitor…``.)
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from controller_emu.controller import ControllerConfig
from controller_emu.description import load_plant_params
from controller_emu.emulator import ControllerEmulator
from multiflex_core.cell import CellConfig, load_cell, parse_cell
from multiflex_core.clock import MonotonicClock
from multiflex_core.errors import ConfigError
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m
from services.common import bridge as br
from services.monitor.service import LOOPBACK, CellMonitor, MonitorConfig
from services.stack import cell_with_free_ports

REPO = Path(__file__).resolve().parents[2]
CELL_FILE = REPO / "deploy" / "cells" / "deburr.toml"

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def cell(tmp_path: Path) -> CellConfig:
    c = load_cell(cell_with_free_ports(CELL_FILE, tmp_path / "cell.toml"))
    assert c.monitor_port and c.monitor_port not in {r.udp_port for r in c.robots}
    return c


def _poses(cell: CellConfig) -> np.ndarray:
    """Poses the controllers hold: away from home (what the fake RT process reports)."""
    home = np.array([r.home_q() for r in cell.robots])
    return home + np.radians([[25.0, 10.0, -15.0, 0, -10, 0], [-30.0, 12.0, -10.0, 0, -15, 0]])


@contextlib.contextmanager
def controllers(cell: CellConfig, q: np.ndarray) -> Iterator[list[ControllerEmulator]]:
    """The cell's emulators at ``q``, each with a session open (so that it streams STATE)."""
    emus, socks = [], []
    try:
        for i, spec in enumerate(cell.robots):
            emu = ControllerEmulator(
                ControllerConfig(robot=spec.name, period_s=0.004, watchdog_periods=1000),
                load_plant_params(spec.description),
                q[i],
                port=spec.udp_port,
                monitor_port=cell.monitor_port,
            )
            emus.append(emu.start())
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((LOOPBACK, 0))
            s.settimeout(2.0)
            socks.append(s)
            s.sendto(dg.encode_hello(1000 + i, spec.name), (LOOPBACK, spec.udp_port))
            welcome = dg.decode(s.recv(2048))
            assert isinstance(welcome, dg.Welcome) and welcome.session > 0
        yield emus
    finally:
        for e in emus:
            e.stop()
        for s in socks:
            s.close()


async def _relay_wrong_pose(hub: br.Bridge, cell: CellConfig, stop: asyncio.Event) -> None:
    """The RT process's relay, lying: r1 at home (r2: nothing at all)."""
    q_home = cell.robot("r1").home_q()
    for k in range(2000):  # 50 Hz, bounded
        if stop.is_set():
            return
        msg = m.RobotStateMsg("r1", float(k), q_home, np.zeros(6), 0, 0.0, m.RobotStatus.IDLE)
        hub.put(keys.robot_state(cell.name, "r1"), msg.encode())
        await asyncio.sleep(0.02)


async def test_monitor_measures_the_controllers_states_not_the_relayed_ones(
    cell: CellConfig,
) -> None:
    q = _poses(cell)
    session, port = br.open_hub()
    hub = br.Bridge(session)
    stop = asyncio.Event()
    got: list[m.MonitorMsg] = []
    try:
        with controllers(cell, q) as emus:
            assert all(e.stats()["monitor_port"] == cell.monitor_port for e in emus)
            sub = hub.subscribe(keys.monitor(cell.name))
            relay = asyncio.create_task(_relay_wrong_pose(hub, cell, stop))
            async with br.Bridge.open(None, br.peer_overrides(port)) as bridge:
                cfg = MonitorConfig.from_cell(cell)
                assert cfg.udp_port == cell.monitor_port
                mon = CellMonitor(cell, bridge, MonotonicClock(), cfg)
                task = asyncio.create_task(mon.run(stop))
                for _ in range(100):
                    item = await asyncio.wait_for(sub.get(), 30.0)  # a first run compiles kernels
                    msg = m.MonitorMsg.decode(item.payload)
                    if msg.separation_pair:
                        got.append(msg)
                    if len(got) >= 3:
                        break
                # a datagram from a port that is no controller's: counted, ignored
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    s.sendto(b"\x93\x01\x02\x03", (LOOPBACK, cell.monitor_port))
                    for _ in range(100):
                        if mon.counters["foreign_datagrams"]:
                            break
                        await asyncio.sleep(0.02)
                stop.set()
                await asyncio.wait_for(task, 10.0)
                await asyncio.wait_for(relay, 5.0)
            assert all(e.stats()["monitor_send_errors"] == 0 for e in emus)
    finally:
        stop.set()
        await hub.close()
    assert mon.udp_port == cell.monitor_port
    reactive = np.ones(2, bool)
    expected_sep, expected_clr = mon.monitor.distances(q, reactive)
    home = np.array([r.home_q() for r in cell.robots])
    relayed_sep, _ = mon.monitor.distances(home, reactive)
    assert abs(expected_sep - relayed_sep) > 0.01  # the two sources are told apart
    assert len(got) >= 3
    last = got[-1]
    assert last.min_separation_m == pytest.approx(expected_sep, abs=1e-9)
    assert last.min_clearance_m == pytest.approx(expected_clr, abs=1e-9)
    assert last.separation_pair.startswith("r1:") and "|r2:" in last.separation_pair
    np.testing.assert_allclose(mon.q, q, atol=1e-12)
    assert mon.counters["states"] > 0 and mon.counters["bad_messages"] == 0
    assert mon.counters["foreign_datagrams"] == 1


def test_a_bad_copy_is_counted_and_the_last_good_state_kept(cell: CellConfig) -> None:
    cfg = MonitorConfig(udp_port=0)  # copies (the socket is not needed: fed by hand)
    mon = CellMonitor(cell, bridge=None, clock=MonotonicClock(), config=cfg)  # type: ignore[arg-type]
    q = _poses(cell)
    addr = [(LOOPBACK, r.udp_port) for r in cell.robots]
    for i in range(2):
        st = dg.encode_state(7, 1, 0, 0, 0.0, q[i], np.zeros(6), 0, 0, [0] * len(dg.COUNTER_NAMES))
        mon.on_datagram(st, addr[i], 1.0)
    assert mon.sample(1.0)
    np.testing.assert_allclose(mon.q, q)
    mon.on_datagram(b"not a datagram", addr[0], 1.1)
    mon.on_datagram(dg.encode_hello(1, "r2"), addr[1], 1.1)  # a datagram, but no STATE
    assert not mon.sample(1.1)  # nothing new that decodes
    assert mon.counters["bad_messages"] == 2 and mon.counters["states"] == 2
    np.testing.assert_allclose(mon.q, q)
    mon.on_datagram(b"x", ("127.0.0.2", addr[0][1]), 1.2)  # right port, not loopback
    assert mon.counters["foreign_datagrams"] == 1


def test_monitor_port_in_the_cell(cell: CellConfig) -> None:
    base = {
        "cell": {"name": "c"},
        "grid": {"origin": [-1.0, -1.0, 0.0], "size": [2.0, 2.0, 1.0], "resolution": 0.05},
        "robots": [
            {
                "name": "r1",
                "description": str(cell.robot("r1").description),
                "udp_port": 47001,
            }
        ],
    }
    assert parse_cell(base).monitor_port is None
    assert MonitorConfig.from_cell(parse_cell(base)).udp_port is None  # relayed states
    assert parse_cell({**base, "monitor": {"port": 47000}}).monitor_port == 47000
    for bad, match in ((47001, "udp_port"), ("x", "port number"), (70000, "port number")):
        with pytest.raises(ConfigError, match=match):
            parse_cell({**base, "monitor": {"port": bad}})


def test_emulator_flag_and_cell_wire_the_copies(tmp_path: Path, cell: CellConfig) -> None:
    from controller_emu.__main__ import build_parser, make_emulator

    path = tmp_path / "cell.toml"
    for argv, want in (
        ([], (LOOPBACK, cell.monitor_port)),  # from the cell's [monitor] port
        (["--monitor-port", "40123"], (LOOPBACK, 40123)),
        (["--monitor-port", "0"], None),  # none
    ):
        args = build_parser().parse_args(
            ["--cell", str(path), "--robot", "r1", "--port", "0", *argv]
        )
        emu = make_emulator(args)
        try:
            assert emu.monitor_addr == want
        finally:
            emu.stop()
    with pytest.raises(ConfigError, match="--monitor-port"):
        make_emulator(
            build_parser().parse_args(["--robot", "r1", "--port", "0", "--monitor-port", "70000"])
        )


def test_a_six_and_a_seven_axis_arm(tmp_path: Path) -> None:
    """The mixed cell (Viper 650 + Panda): each robot's copy is decoded with its own joint
    count; a copy with the other count is refused."""
    mixed = load_cell(
        cell_with_free_ports(REPO / "deploy" / "cells" / "mixed.toml", tmp_path / "c.toml")
    )
    mon = CellMonitor(mixed, bridge=None, clock=MonotonicClock(), config=MonitorConfig(udp_port=0))  # type: ignore[arg-type]
    nq = [r.nq for r in mon.monitor.robots]
    assert sorted(nq) == [6, 7] and mon.q.shape == (2, 7)
    q = [r.home_q() for r in mixed.robots]
    addr = [(LOOPBACK, r.udp_port) for r in mixed.robots]
    counters = [0] * len(dg.COUNTER_NAMES)
    for i in range(2):
        mon.on_datagram(
            dg.encode_state(1, 1, 0, 0, 0.0, q[i], np.zeros(nq[i]), 0, 0, counters), addr[i], 1.0
        )
    assert mon.sample(1.0)
    for i in range(2):
        np.testing.assert_allclose(mon.q[i, : nq[i]], q[i])
    assert mon.monitor.samples == 1 and mon.counters["bad_messages"] == 0
    wrong = dg.encode_state(1, 2, 0, 0, 0.0, q[1 - nq.index(7)], np.zeros(6), 0, 0, counters)
    mon.on_datagram(wrong, addr[nq.index(7)], 1.1)  # six joints from the seven-axis arm
    assert not mon.sample(1.1) and mon.counters["bad_messages"] == 1
