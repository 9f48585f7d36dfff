"""controller_emu: the controller logic in virtual time, and the emulator over real loopback UDP.

Every loop is bounded in count and time; every emulator / process started is stopped.
"""

from __future__ import annotations

import os
import re
import select
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from controller_emu.controller import ControllerConfig, ControllerLogic, FaultInjection
from controller_emu.description import DEFAULT_DESCRIPTION, load_plant_params
from controller_emu.emulator import ControllerEmulator
from controller_emu.link import ControllerLink
from multiflex_core.clock import MonotonicClock
from multiflex_core.errors import ConfigError
from multiflex_core.plant import PlantParams
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol.datagram import ControllerStatus, Fault

pytestmark = pytest.mark.timeout(60)  # a safety net; every loop below is bounded anyway

REPO = Path(__file__).resolve().parents[2]
Q_MIN = np.radians([-170.0, -190.0, -29.0, -190.0, -120.0, -360.0])
Q_MAX = np.radians([170.0, 45.0, 256.0, 190.0, 120.0, 360.0])
DQ_MAX = np.radians([328.0, 300.0, 375.0, 375.0, 375.0, 600.0])
DDQ_MAX = np.radians([500.0, 500.0, 600.0, 900.0, 900.0, 1200.0])
PARAMS = PlantParams(Q_MIN, Q_MAX, DQ_MAX, DDQ_MAX)
HOME = np.radians([0.0, -90.0, 180.0, 0.0, 0.0, 0.0])
PEER = ("127.0.0.1", 40001)
T = 0.004


def ramp(
    q0: np.ndarray, direction: np.ndarray, n: int, acc_frac: float = 0.5, v_frac: float = 0.3
) -> np.ndarray:
    """Setpoints (n, 6) from rest at q0, accelerating at acc_frac·ddq_max along ``direction``
    up to v_frac·dq_max (and cruising): a stream a real controller accepts."""
    out = np.empty((n, 6))
    q, v = q0.copy(), np.zeros(6)
    for k in range(n):
        v = np.clip(v + direction * acc_frac * DDQ_MAX * T, -v_frac * DQ_MAX, v_frac * DQ_MAX)
        q = q + v * T
        out[k] = q
    return out


def smooth(q0: np.ndarray, delta: np.ndarray, n: int) -> np.ndarray:
    """Setpoints (n, 6): a cosine move q0 -> q0 + delta, from rest to rest."""
    s = (1.0 - np.cos(np.pi * np.arange(1, n + 1) / n)) / 2.0
    return q0 + s[:, None] * delta


# ============================================================================ logic, virtual time


class Harness:
    """A ControllerLogic with a virtual time axis and a client session."""

    def __init__(self, injection: FaultInjection | None = None, **cfg: object) -> None:
        c = ControllerConfig(robot="r1", period_s=T, session_seed=1, **cfg)  # type: ignore[arg-type]
        self.logic = ControllerLogic(c, PARAMS, HOME, injection)
        self.t = 0.0
        self.seq = 0
        self.session = 0

    def send(
        self, data: bytes, addr: tuple[str, int] = PEER
    ) -> list[tuple[bytes, tuple[str, int]]]:
        return self.logic.on_datagram(data, addr, self.t)

    def hello(self, addr: tuple[str, int] = PEER, nonce: int = 7) -> dg.Welcome | None:
        out = self.send(dg.encode_hello(nonce, "r1"), addr)
        if not out:
            return None
        w = dg.decode(out[0][0])
        assert isinstance(w, dg.Welcome) and out[0][1] == addr
        self.session = w.session
        return w

    def setpoint(self, q: np.ndarray, seq: int | None = None, session: int | None = None) -> None:
        if seq is None:
            self.seq += 1
            seq = self.seq
        self.send(dg.encode_setpoint(self.session if session is None else session, seq, self.t, q))

    def tick(self) -> dg.State | None:
        self.t += T
        out = self.logic.tick(self.t)
        if out is None:
            return None
        assert out[1] == PEER
        s = dg.decode(out[0])
        assert isinstance(s, dg.State)
        return s


def test_handshake_follow_and_state_report() -> None:
    h = Harness()
    assert h.logic.status is ControllerStatus.NOT_CONNECTED
    assert h.tick() is None  # no session: nothing sent
    w = h.hello()
    assert w is not None and w.session != 0 and w.robot == "r1" and w.period_s == T
    np.testing.assert_allclose(w.q, HOME)
    path = ramp(HOME, np.ones(6), 60)
    for q in path:
        h.setpoint(q)
        s = h.tick()
        assert s is not None and s.status is ControllerStatus.OK and s.faults == Fault.NONE
        np.testing.assert_allclose(s.q, q, atol=1e-12)  # dead-beat: reached within its period
    assert s.seq_ack == 60 and s.counters.accepted == 60 and s.counters.rejected_limit == 0
    assert h.logic.arrival.n == 59


def test_retransmitted_hello_keeps_the_session_and_new_nonce_renews_it() -> None:
    h = Harness()
    s1 = h.hello(nonce=5).session
    assert h.hello(nonce=5).session == s1
    assert h.hello(nonce=6).session != s1


def test_watchdog_protective_stop_decelerates_within_limits_and_holds_until_reset() -> None:
    h = Harness()
    h.hello()
    path = ramp(HOME, np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0]), 100, acc_frac=0.9)
    for q in path:
        h.setpoint(q)
        h.tick()
    moving = h.logic.plant.dq.copy()
    assert np.all(np.abs(moving) > 0.2 * DQ_MAX)
    # the client goes silent: two periods are tolerated, the third trips the watchdog
    states = [h.tick() for _ in range(3)]
    assert [s.status for s in states[:2]] == [ControllerStatus.OK] * 2
    assert states[2].status is ControllerStatus.PROTECTIVE_STOP
    assert Fault.WATCHDOG in states[2].faults and states[2].counters.watchdog_trips == 1
    assert states[2].counters.missed_periods == 3
    # braking: within ddq_max every period, until rest
    prev = np.array(states[2].dq)
    assert np.all(np.abs(prev - np.array(states[1].dq)) <= DDQ_MAX * T * (1 + 1e-9))
    n_max = int(np.ceil(np.max(np.abs(moving) / (DDQ_MAX * T)))) + 2
    for _ in range(n_max):
        s = h.tick()
        dq = np.array(s.dq)
        assert np.all(np.abs(dq - prev) <= DDQ_MAX * T * (1 + 1e-9))
        assert np.all(np.abs(dq) <= np.abs(prev) + 1e-15)
        prev = dq
    assert np.all(prev == 0.0)
    held = np.array(s.q)
    # setpoints while stopped are ignored; a reset from a stranger is ignored
    h.setpoint(held + 0.001)
    h.send(dg.encode_reset(h.session), ("127.0.0.1", 40002))
    for _ in range(20):
        s = h.tick()
        assert s.status is ControllerStatus.PROTECTIVE_STOP
        np.testing.assert_array_equal(s.q, held)
    assert s.counters.accepted == 100 and s.counters.foreign == 1
    # reset clears the stop and the faults; streaming resumes from the held position
    h.send(dg.encode_reset(h.session))
    s = h.tick()
    assert s.status is ControllerStatus.OK and s.faults == Fault.NONE
    for _ in range(10):  # the watchdog is not armed again until the next setpoint
        assert h.tick().status is ControllerStatus.OK
    h.setpoint(held)
    assert h.tick().counters.accepted == 101


def test_reset_is_refused_while_still_moving() -> None:
    h = Harness()
    h.hello()
    for q in ramp(HOME, np.ones(6), 80):
        h.setpoint(q)
        h.tick()
    for _ in range(3):
        h.tick()
    assert h.logic.status is ControllerStatus.PROTECTIVE_STOP and not h.logic.plant.is_at_rest()
    h.send(dg.encode_reset(h.session))
    assert h.logic.status is ControllerStatus.PROTECTIVE_STOP


@pytest.mark.parametrize(
    ("make_bad", "fault"),
    [
        (lambda q: np.where(np.arange(6) == 1, Q_MAX[1] + 1e-6, q), Fault.JOINT_LIMIT),
        (lambda q: q + np.where(np.arange(6) == 0, 1.2 * DQ_MAX[0] * T, 0.0),
         Fault.VELOCITY_LIMIT | Fault.ACCELERATION_LIMIT),
        (lambda q: q + np.where(np.arange(6) == 2, 3.0 * DDQ_MAX[2] * T * T, 0.0), Fault.ACCELERATION_LIMIT),
    ],
)  # fmt: skip
def test_out_of_limit_setpoint_is_rejected_and_not_followed(
    make_bad: Callable[[np.ndarray], np.ndarray], fault: Fault
) -> None:
    q0 = HOME.copy()
    q0[1] = Q_MAX[1] - 1e-6  # joint 2 at its upper limit
    h = Harness()
    h.logic = ControllerLogic(h.logic.cfg, PARAMS, q0)
    h.hello()
    for _ in range(5):
        h.setpoint(q0)
        h.tick()
    bad = make_bad(q0)
    h.setpoint(bad)  # seq 6
    s = h.tick()
    assert s.counters.rejected_limit == 1 and s.rejected_seq == 6 and s.seq_ack == 5
    assert s.faults == fault
    np.testing.assert_array_equal(s.q, q0)
    # the stream continues from the last accepted setpoint; the robot follows it again
    h.setpoint(q0)
    s = h.tick()
    assert s.seq_ack == 7 and s.status is ControllerStatus.OK
    np.testing.assert_array_equal(s.q, q0)
    assert s.faults == fault  # latched until a reset
    h.send(dg.encode_reset(h.session))
    assert h.tick().faults == Fault.NONE


def test_first_setpoint_must_start_at_the_measured_position() -> None:
    h = Harness()
    h.hello()
    h.setpoint(HOME + 0.05)  # 0.05 rad in one period from rest
    s = h.tick()
    assert s.counters.rejected_limit == 1 and Fault.VELOCITY_LIMIT in s.faults
    np.testing.assert_array_equal(s.q, HOME)


def test_lost_setpoints_scale_the_implied_velocity_by_the_seq_distance() -> None:
    h = Harness()
    h.hello()
    path = ramp(HOME, np.ones(6), 40)
    for k, q in enumerate(path):
        if k % 3 != 1:  # one in three lost
            h.setpoint(q, seq=k + 1)
        h.tick()
    c = h.logic.counters
    assert c.rejected_limit == 0 and c.seq_gaps == 13 and c.accepted == 27
    assert h.logic.status is ControllerStatus.OK


def test_sequence_gaps_duplicates_and_late_are_counted() -> None:
    h = Harness()
    h.hello()
    for seq in (1, 2, 2, 5, 3, 3, 4, 1, 6, 6):
        h.setpoint(HOME, seq=seq)
    c = h.logic.counters
    # 1 2 [2 dup] 5 (gap 3,4 = 2) [3 late] [3 dup] [4 late] [1 dup] 6 [6 dup]
    assert (c.seq_gaps, c.duplicates, c.late, c.accepted) == (2, 4, 2, 4)
    h.setpoint(HOME, seq=10**6)  # a huge jump is a gap, and starts a fresh reference
    assert c.seq_gaps == 2 + 10**6 - 7 and c.accepted == 5


def test_foreign_senders_and_wrong_sessions_are_ignored() -> None:
    h = Harness()
    h.hello()
    h.setpoint(HOME)
    stranger = ("127.0.0.1", 40999)
    h.send(dg.encode_setpoint(h.session, 2, 0.0, HOME + 0.001), stranger)  # right token, wrong port
    h.send(dg.encode_setpoint(h.session + 1, 2, 0.0, HOME + 0.001))  # right port, wrong token
    h.send(dg.encode_setpoint(h.session, 2, 0.0, HOME + 0.001), ("127.0.0.2", PEER[1]))  # other host
    assert h.hello(addr=stranger) is None  # cannot take over an active session
    h.send(dg.encode_bye(h.session), stranger)
    assert h.send(dg.encode_hello(1, "r2")) == []  # another robot's name
    h.send(b"\x00garbage")
    h.send(dg.encode_state(1, 1, 1, 0, 0.0, HOME, HOME, 1, 0, [0] * 10))  # wrong direction
    c = h.logic.counters
    assert (c.foreign, c.malformed, c.accepted) == (6, 2, 1)
    np.testing.assert_array_equal(h.logic.target, HOME)
    # once the session has been silent long enough, another port may take over
    for _ in range(int(0.6 / T)):
        h.t += T
    assert h.hello(addr=stranger) is not None and h.logic.peer == stranger


def test_bye_ends_the_session() -> None:
    h = Harness()
    h.hello()
    h.setpoint(HOME)
    h.tick()
    h.send(dg.encode_bye(h.session))
    assert h.logic.status is ControllerStatus.NOT_CONNECTED and h.tick() is None
    for _ in range(10):  # the watchdog does not trip without a session
        h.tick()
    assert h.logic.status is ControllerStatus.NOT_CONNECTED


def test_injected_loss_duplication_and_delay_are_counted_deterministically() -> None:
    def run(seed: int) -> dict[str, int]:
        inj = FaultInjection(loss_p=0.1, dup_p=0.1, delay_p=0.1, delay_s=3 * T, seed=seed)
        h = Harness(injection=inj, watchdog_periods=50)
        while h.hello(nonce=seed) is None:  # the HELLO itself may be lost or delayed
            h.logic.release_delayed(h.t + 1.0)
        for q in ramp(HOME, np.ones(6), 300, v_frac=0.1):
            h.setpoint(q)
            h.tick()
            h.logic.release_delayed(h.t)
        return h.logic.counters.as_dict()

    c = run(3)
    assert c == run(3)  # seeded
    assert c["injected_loss"] > 10 and c["injected_dup"] > 10 and c["injected_delay"] > 10
    assert c["duplicates"] >= c["injected_dup"] - 3  # a duplicate of a lost/late one is not counted
    assert c["late"] > 0  # a delayed setpoint arrives after newer ones
    assert c["rejected_limit"] == 0  # the seq distance keeps the checks honest under loss
    assert c["seq_gaps"] >= c["injected_loss"] - 2
    assert c != run(4)


def test_internal_fault_brakes_and_needs_reset() -> None:
    h = Harness()
    h.hello()
    for q in ramp(HOME, np.ones(6), 50):
        h.setpoint(q)
        h.tick()
    h.logic.fault()
    for _ in range(200):
        s = h.tick()
    assert s.status is ControllerStatus.FAULT and Fault.INTERNAL in s.faults
    assert np.all(np.array(s.dq) == 0.0)
    assert h.logic.reset() and h.logic.status is ControllerStatus.OK


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="127.0.0.1"):
        ControllerConfig(peer_host="0.0.0.0")
    with pytest.raises(ConfigError):
        ControllerConfig(watchdog_periods=0)
    with pytest.raises(ConfigError):
        FaultInjection(loss_p=1.5)
    with pytest.raises(ConfigError, match="outside the joint limits"):
        ControllerLogic(ControllerConfig(), PARAMS, Q_MAX + 0.1)


def test_description_loader_reads_the_repo_viper650() -> None:
    p = load_plant_params(DEFAULT_DESCRIPTION)
    np.testing.assert_allclose(p.q_max, Q_MAX)
    assert np.all(p.ddq_max > 0)
    p2 = load_plant_params(DEFAULT_DESCRIPTION, overrides_deg={"dq_max_deg_s": [10.0] * 6})
    np.testing.assert_allclose(p2.dq_max, np.radians(10.0))
    with pytest.raises(ConfigError, match="cannot read"):
        load_plant_params(REPO / "no_such.toml")


# ============================================================================ real loopback UDP


@pytest.fixture
def emulator() -> Iterator[Callable[..., ControllerEmulator]]:
    started: list[ControllerEmulator] = []

    def make(injection: FaultInjection | None = None, **cfg: object) -> ControllerEmulator:
        c = ControllerConfig(robot="r1", period_s=T, **cfg)  # type: ignore[arg-type]
        emu = ControllerEmulator(c, PARAMS, HOME, port=0, injection=injection)
        started.append(emu)
        return emu.start()

    yield make
    for emu in started:
        emu.stop()
        assert not emu.running


def stream(link: ControllerLink, path: np.ndarray, clock: MonotonicClock) -> list[dg.State]:
    """Send one setpoint per period on absolute deadlines; collect the STATEs (bounded)."""
    states: list[dg.State] = []
    t0 = clock.now()
    for k, q in enumerate(path):
        clock.sleep_until(t0 + k * T)
        s = link.poll()
        if s is not None:
            states.append(s)
        link.send_setpoint(q, clock.now())
    return states


def wait_for(
    pred: Callable[[], bool], link: ControllerLink | None = None, timeout_s: float = 2.0
) -> bool:
    clock = MonotonicClock()
    end = clock.now() + timeout_s
    while clock.now() < end:
        if link is not None:
            link.poll()
        if pred():
            return True
        clock.sleep_until(clock.now() + 0.002)
    return False


def test_udp_handshake_following_and_round_trip(
    emulator: Callable[..., ControllerEmulator],
) -> None:
    emu = emulator(watchdog_periods=50)  # generous: the test host may be loaded
    clock = MonotonicClock()
    with ControllerLink(emu.port, robot="r1") as link:
        w = link.handshake(timeout_s=2.0)
        np.testing.assert_allclose(w.q, HOME)
        path = smooth(HOME, np.array([0.3, -0.3, 0.3, -0.4, 0.4, -0.5]), 150)
        hold = np.repeat(path[-1:], 30, axis=0)
        states = stream(link, np.vstack([path, hold]), clock)
        assert wait_for(lambda: link.state is not None and link.state.seq_ack == 180, link)
        assert len(states) > 50 and all(s.status is ControllerStatus.OK for s in states)
        seq = [s.seq for s in states]
        assert seq == sorted(seq)
        q, dq = emu.joint_state()
        np.testing.assert_allclose(q, path[-1], atol=1e-9)
        c = emu.counters
        assert c.accepted == 180 and c.rejected_limit == 0 and c.foreign == 0
        assert emu.stats()["arrival_interval_us"]["n"] >= 150
        # figures: UDP round trip through the emulator's receive path (HELLO -> WELCOME),
        # and setpoint -> first STATE acknowledging it (bounded by one period)
        session = link.session
        rtts = [link.rtt(timeout_s=0.1) for _ in range(200)]
        assert link.session == session  # the re-sent HELLO keeps the session
        rtt = np.array([r for r in rtts if r is not None]) * 1e6
        assert len(rtt) >= 190
        rng = np.random.default_rng(0)
        acks = []
        for _ in range(40):
            clock.sleep_until(clock.now() + rng.uniform(0.0, T))
            t_send = clock.now()
            link.send_setpoint(path[-1], t_send)
            target = link.seq
            end = t_send + 0.1
            while clock.now() < end:
                r, _, _ = select.select([link], [], [], 0.01)
                if r and link.poll() is not None and link.state.seq_ack >= target:
                    acks.append(clock.now() - t_send)
                    break
        assert len(acks) >= 30
        ack = np.array(acks) * 1e6
        print(
            f"\nUDP round trip via the emulator: median {np.median(rtt):.0f} us, "
            f"p99 {np.percentile(rtt, 99):.0f} us, max {rtt.max():.0f} us; "
            f"setpoint->ack at T={T * 1e3:.0f} ms: median {np.median(ack):.0f} us, max {ack.max():.0f} us; "
            f"emulator wake lateness [us] {emu.stats()['wake_late_us']}"
        )


def test_udp_rejected_setpoint_is_reported_and_not_followed(
    emulator: Callable[..., ControllerEmulator],
) -> None:
    emu = emulator(watchdog_periods=1000)
    with ControllerLink(emu.port) as link:
        link.handshake(timeout_s=2.0)
        link.send_setpoint(HOME, 0.0)
        bad = HOME.copy()
        bad[4] = Q_MAX[4] + 0.2  # beyond the joint-5 limit
        link.send_setpoint(bad, 0.0)
        assert wait_for(lambda: link.state is not None and link.state.rejected_seq == 2, link)
        s = link.state
        assert Fault.JOINT_LIMIT in s.faults and s.counters.rejected_limit == 1 and s.seq_ack == 1
        q, _ = emu.joint_state()
        np.testing.assert_allclose(q, HOME, atol=1e-12)
        link.send_reset()
        assert wait_for(lambda: link.state.faults == Fault.NONE, link)


def test_udp_foreign_sender_is_ignored_and_counted(
    emulator: Callable[..., ControllerEmulator],
) -> None:
    emu = emulator(watchdog_periods=1000)
    with (
        ControllerLink(emu.port) as link,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue,
    ):
        link.handshake(timeout_s=2.0)
        rogue.bind(("127.0.0.1", 0))
        moved = HOME + 0.001
        rogue.sendto(dg.encode_setpoint(link.session, 1, 0.0, moved), ("127.0.0.1", emu.port))
        rogue.sendto(dg.encode_hello(99, "r1"), ("127.0.0.1", emu.port))  # no takeover while active
        link.send_setpoint(HOME, 0.0)  # keeps the session active
        assert wait_for(lambda: emu.counters.foreign == 2)
        rogue.setblocking(False)
        with pytest.raises(BlockingIOError):
            rogue.recv(2048)  # no WELCOME, no STATE for the stranger
        q, _ = emu.joint_state()
        np.testing.assert_allclose(q, HOME, atol=1e-12)
        # the peer's own setpoint may be processed after the stranger's datagrams
        assert wait_for(lambda: emu.counters.accepted == 1)
        assert emu.counters.foreign == 2


def test_udp_sequence_gap_and_duplicate_counted(
    emulator: Callable[..., ControllerEmulator],
) -> None:
    emu = emulator(watchdog_periods=1000)
    with ControllerLink(emu.port) as link:
        link.handshake(timeout_s=2.0)
        sock_send = link._send  # raw sends with chosen seq numbers
        for seq in (1, 2, 2, 6, 4):
            sock_send(dg.encode_setpoint(link.session, seq, 0.0, HOME))
        assert wait_for(lambda: emu.counters.late == 1)  # the last one
        c = emu.counters
        assert (c.seq_gaps, c.duplicates, c.late, c.accepted) == (3, 1, 1, 3)


def test_udp_injected_loss_is_counted(emulator: Callable[..., ControllerEmulator]) -> None:
    inj = FaultInjection(loss_p=0.2, seed=11)
    emu = emulator(injection=inj, watchdog_periods=1000)
    with ControllerLink(emu.port) as link:
        link.handshake(timeout_s=2.0, retry_s=0.01)
        path = ramp(HOME, np.ones(6), 153)
        stream(link, path, MonotonicClock())
        assert wait_for(lambda: emu.counters.received >= 153)
        clock = MonotonicClock()
        clock.sleep_until(clock.now() + 0.05)  # let the last ones in
        stats = emu.stats()["counters"]
        lost = stats["injected_loss"]
        assert 10 <= lost <= 70
        # every lost setpoint shows as a gap (a lost HELLO or a lost last setpoint does not)
        assert lost - 6 <= stats["seq_gaps"] <= lost
        assert stats["rejected_limit"] == 0 and stats["watchdog_trips"] == 0
        assert 153 - stats["seq_gaps"] - 3 <= stats["accepted"] <= 153 - stats["seq_gaps"]


def test_udp_watchdog_trips_when_the_client_stops(
    emulator: Callable[..., ControllerEmulator],
) -> None:
    emu = emulator(watchdog_periods=3)
    clock = MonotonicClock()
    with ControllerLink(emu.port) as link:
        link.handshake(timeout_s=2.0)
        link.send_setpoint(HOME, 0.0)  # arms the watchdog, then silence
        assert wait_for(
            lambda: (
                link.state is not None and link.state.status is ControllerStatus.PROTECTIVE_STOP
            ),
            link,
        )
        t_stop = clock.now()
        assert Fault.WATCHDOG in link.state.faults and emu.counters.watchdog_trips == 1
        link.send_setpoint(HOME, 0.0)  # ignored while stopped
        assert wait_for(lambda: clock.now() - t_stop > 0.05, link)
        assert link.state.status is ControllerStatus.PROTECTIVE_STOP
        link.send_reset()
        assert wait_for(lambda: link.state.status is ControllerStatus.OK, link)


def test_cli_runs_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    stats_file = tmp_path / "stats.json"
    cmd = [
        sys.executable, "-m", "controller_emu", "--robot", "r1", "--port", "0", "--period-ms", "4",
        "--description", str(DEFAULT_DESCRIPTION), "--home-deg", "0", "-90", "180", "0", "0", "0",
        "--stats-json", str(stats_file),
    ]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, env=env)
    try:
        port = None
        head = b""
        clock = MonotonicClock()
        end = clock.now() + 20.0
        fd = proc.stderr.fileno()
        while port is None and clock.now() < end:  # bounded in time
            r, _, _ = select.select([fd], [], [], 0.2)
            if r:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                head += chunk
                m = re.search(rb"listening on 127\.0\.0\.1:(\d+)", head)
                if m:
                    port = int(m.group(1))
            elif proc.poll() is not None:
                break
        lines = [head.decode(errors="replace")]
        assert port, "".join(lines)
        with ControllerLink(port, robot="r1") as link:
            w = link.handshake(timeout_s=5.0)
            np.testing.assert_allclose(w.q, HOME, atol=1e-12)
            link.send_setpoint(np.array(w.q), 0.0)
            assert wait_for(lambda: link.state is not None and link.state.seq_ack == 1, link, 5.0)
        proc.send_signal(signal.SIGTERM)
        _, err_b = proc.communicate(timeout=10)
        err = err_b.decode(errors="replace")
        assert proc.returncode == 0, err
        assert "final" in err and '"accepted": 1' in err
        assert '"accepted": 1' in stats_file.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_cli_bad_configuration_exits_2() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "controller_emu", "--port", "0", "--peer", "0.0.0.0"],  # not loopback
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2 and "127.0.0.1" in r.stderr


def test_cpus_flag_keeps_the_emulator_off_the_loops_cpu() -> None:
    """``--cpus auto``: every CPU but the last (the RT loop's default); lists are checked."""
    import os
    import threading

    from controller_emu.__main__ import apply_cpus
    from multiflex_core.errors import ConfigError

    allowed = sorted(os.sched_getaffinity(0))
    got: dict[str, object] = {}

    def probe() -> None:  # affinity is per thread: try it in a thread of its own
        try:
            got["auto"] = apply_cpus("auto")
            got["after"] = sorted(os.sched_getaffinity(0))
            got["all"] = apply_cpus("all")
            got["list"] = apply_cpus(str(allowed[0]))
            for bad in ("x,1", "999999", ""):
                try:
                    apply_cpus(bad)
                    got[bad] = "accepted"
                except ConfigError as exc:
                    got[bad] = str(exc)
        except Exception as exc:  # pragma: no cover - reported below
            got["error"] = exc

    t = threading.Thread(target=probe)
    t.start()
    t.join(5.0)
    assert "error" not in got, got.get("error")
    if len(allowed) >= 2:
        assert got["auto"] == allowed[:-1] and got["after"] == allowed[:-1]
    else:
        assert got["auto"] is None
    assert got["all"] is None and got["list"] == [allowed[0]]
    for bad in ("x,1", "999999", ""):
        assert "--cpus" in str(got[bad]), got[bad]
    assert sorted(os.sched_getaffinity(0)) == allowed  # the test's own thread is untouched


# ============================================================================ a 7-axis arm


def test_seven_axis_controller_follows_and_refuses_other_joint_counts() -> None:
    """The Panda's limits through the emulator's reader: its controller speaks 7-joint
    datagrams, and a 6-joint setpoint (another robot's) is malformed, not applied."""
    params = load_plant_params(REPO / "deploy" / "robots" / "panda.toml")
    assert params.q_min.shape == (7,)
    home = np.radians([0.0, -45.0, 0.0, -135.0, 0.0, 90.0, 45.0])
    c = ControllerConfig(robot="panda", period_s=T, session_seed=1)
    logic = ControllerLogic(c, params, home)
    t = 0.0
    out = logic.on_datagram(dg.encode_hello(3, "panda"), PEER, t)
    w = dg.decode(out[0][0], nq=7)
    assert isinstance(w, dg.Welcome) and len(w.q) == 7
    np.testing.assert_allclose(w.q, home)
    target = home + np.radians([5.0, -5.0, 5.0, 5.0, -5.0, 5.0, -5.0])
    s = (1.0 - np.cos(np.pi * np.arange(1, 301) / 300)) / 2.0
    seq = 0
    for k in range(300):
        seq += 1
        logic.on_datagram(dg.encode_setpoint(w.session, seq, t, home + s[k] * (target - home)), PEER, t)
        t += T
        st = logic.tick(t)
        assert st is not None
        state = dg.decode(st[0], nq=7)
        assert isinstance(state, dg.State) and state.status is ControllerStatus.OK
        assert state.faults == Fault.NONE and len(state.dq) == 7
    for _ in range(20):  # settle on the last setpoint
        t += T
        st = logic.tick(t)
    assert st is not None
    state = dg.decode(st[0])
    np.testing.assert_allclose(state.q, target, atol=1e-6)  # type: ignore[union-attr]
    malformed = logic.counters.malformed
    seq += 1
    logic.on_datagram(dg.encode_setpoint(w.session, seq, t, np.zeros(6)), PEER, t)
    assert logic.counters.malformed == malformed + 1
    t += T
    st = logic.tick(t)
    assert st is not None
    s2 = dg.decode(st[0], nq=7)
    assert isinstance(s2, dg.State) and s2.seq_ack == seq - 1  # the 6-joint setpoint was not taken
    np.testing.assert_allclose(s2.q, target, atol=1e-6)
    with pytest.raises(ConfigError, match="7 finite joint values"):
        ControllerLogic(c, params, np.zeros(6))
