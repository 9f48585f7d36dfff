"""Fault injection on the real stack (supervisor, emulators with the recording tap, cell
monitor, RT local planner, planner) on loopback.

* kill -9 of the RT process mid-motion: every controller is in protective stop after
  exactly 3 missed periods (the watchdog), brakes monotonically to rest and accepts no
  setpoint meanwhile (none follows a stale setpoint); the supervisor restarts the
  process, which re-synchronizes from the measured state (after resetting the stopped
  controllers at rest: ``--auto-reset``) with no setpoint jump; the job is reported.
* kill -9 of the planner mid-job: the supervisor restarts it; the running job is
  reported failed with the reason, the job queued behind it resumes from the journal and
  succeeds — no accepted job is lost.
* 5 % UDP loss plus delay spikes on one controller link: no limit violation, clearance
  held, the losses counted (sequence gaps, late setpoints) on that link only.
* setpoints from a foreign address, without the session handshake or with a wrong
  session, and a HELLO trying to take over the live session: ignored and counted; the
  live session is unaffected.
* garbage on every Zenoh input and on the controllers' UDP ports: error replies /
  drops, counted; no process dies; the next valid job is served.

Watchdogs: the RT-kill stack uses the controllers' default, 3 periods (what is tested).
The other stacks use 1 s, as the CI soak (``tests/soak/test_soak_ci.py``): on this shared
2-core VM stalls of 0.1–0.2 s from other suites' RT stacks trip a 12 ms watchdog, and
those stacks test other things (a trip there would fail their job for an unrelated
reason); their local planner's controller-state timeout is 1 s as well (see
``tests/soak/test_soak_ci.py``). With 5 % independent loss a 1-s watchdog (250 periods)
is never reached by losses alone.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import signal
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from multiflex_core.cell import load_cell
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(240)]

REPO = Path(__file__).resolve().parents[2]
CELL_FILE = REPO / "deploy" / "cells" / "deburr.toml"
CELL = load_cell(CELL_FILE)
CN = CELL.name
ROBOTS = tuple(CELL.robot_names)
PERIOD_MS = 4.0
T = PERIOD_MS * 1e-3
REQUIRED_CLEARANCE = float(CELL.local_planner["d_eq"]) - float(CELL.local_planner["mu"])

LP_RELAXED = ("--auto-reset", "--state-timeout-ms", "1000")
"""The local planner's flags on the stacks with the 1-s watchdog (state timeout = watchdog)."""

R = TypeVar("R")


def wait_for(pred: Callable[[], R], timeout_s: float, dt: float = 0.05) -> R | None:
    """``pred()`` until truthy (returned) or ``timeout_s`` (None). Bounded."""
    t_end = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / dt) + 2):
        v = pred()
        if v:
            return v
        if time.monotonic() >= t_end:
            break
        time.sleep(dt)
    return None


class Client:
    """A Zenoh client of the stack on its own asyncio loop thread (for sync tests)."""

    def __init__(self, zenoh_config: Path) -> None:
        from services.common.bridge import Bridge

        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.bridge: Any = self.call(Bridge.open(zenoh_config).__aenter__(), 60)
        self.events: deque[tuple[float, m.RobotEvent]] = deque(maxlen=20_000)
        self.telemetry: dict[str, m.Telemetry] = {}

        def on_event(sample: Any) -> None:
            with contextlib.suppress(Exception):
                self.events.append(
                    (time.monotonic(), m.RobotEvent.decode(sample.payload.to_bytes()))
                )

        def on_tel(sample: Any) -> None:
            with contextlib.suppress(Exception):
                tel = m.Telemetry.decode(sample.payload.to_bytes())
                self.telemetry[tel.service] = tel

        s = self.bridge.session
        self.bridge._declared.append(s.declare_subscriber(keys.robot_event_all(CN), on_event))
        self.bridge._declared.append(s.declare_subscriber(keys.telemetry_all(CN), on_tel))

    def call(self, coro: Any, timeout_s: float = 60.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def wait_planner_ready(self, timeout_s: float) -> bool:
        from services.client import wait_for_service, wait_planner_ready

        return bool(
            self.call(wait_for_service(self.bridge, CN, "planner", timeout_s), timeout_s + 10)
            and self.call(wait_planner_ready(self.bridge, CN, "planner", timeout_s), timeout_s + 10)
        )

    def submit(self, spec: dict[str, Any]) -> str:
        from services.client import submit_spec

        code, text = self.call(
            submit_spec(self.bridge, CN, m.JobSubmit(spec, "test_faults").encode())
        )
        assert code == 0, text
        return str(text)

    def submit_raw(self, payload: bytes) -> list[Any]:
        return list(self.call(self.bridge.get(keys.job_submit(CN), payload, timeout_s=20.0), 40))

    def status(self, job_id: str) -> m.JobStatus | None:
        from services.client import query_status

        return self.call(query_status(self.bridge, CN, job_id), 30)  # type: ignore[no-any-return]

    def wait_job(self, job_id: str, timeout_s: float) -> m.JobStatus | None:
        def done() -> m.JobStatus | None:
            st = self.status(job_id)
            return st if st is not None and st.state.finished else None

        return wait_for(done, timeout_s, 0.5)

    def put(self, key: str, payload: bytes) -> None:
        self.bridge.put(key, payload)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.call(self.bridge.close(), 20)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


class FaultStack:
    """The stack under the supervisor with the soak manifest (emulators with the tap)."""

    def __init__(self, base: Path, **manifest_kw: Any) -> None:
        from services.soak.manifest import ManifestOptions, build_manifest, dumps_toml
        from services.stack import Stack, cell_with_free_ports

        self.run_dir = (base / "run").resolve()
        cell = cell_with_free_ports(CELL_FILE, self.run_dir / "cell.toml")
        self.ports = {r.name: r.udp_port for r in load_cell(cell).robots}
        opts = ManifestOptions(
            robots=ROBOTS, emu_rt_priority=70, emu_snapshot_interval_s=0.1, **manifest_kw
        )
        manifest = self.run_dir / "manifest.toml"
        manifest.write_text(dumps_toml(build_manifest(opts)))
        self.stack = Stack(cell, self.run_dir, manifest=manifest, period_ms=PERIOD_MS)
        self.client: Client | None = None
        self.stack.start()
        ok, why = self.stack.wait_ready(240.0)
        if not ok:
            logs = "\n".join(
                f"--- {n}\n{self.stack.log_tail(n, 20)}"
                for n in ("emu_r1", "local_planner", "planner")
            )
            self.stop()
            pytest.fail(f"stack did not start: {why}\n{logs}")
        self.client = Client(self.run_dir / "zenoh.json5")
        assert self.client.wait_planner_ready(120.0), "planner not ready"

    def snapshot(self, robot: str) -> dict[str, Any]:
        for _ in range(50):  # the file is replaced atomically; a read may still race a rename
            try:
                return json.loads((self.run_dir / f"emu_{robot}.snapshot.json").read_text())
            except (OSError, ValueError):
                time.sleep(0.02)
        raise AssertionError(f"no snapshot of emu_{robot}")

    def counters(self, robot: str) -> dict[str, int]:
        return self.snapshot(robot)["counters"]

    def pid(self, name: str) -> int:
        doc = self.stack.control() or {}
        return int(doc["children"][name]["pid"])

    def events(self, kind: str, name: str) -> list[dict[str, Any]]:
        from services.stack import read_events as _events

        return [
            e
            for e in _events(self.run_dir / "events.jsonl")
            if e.get("event") == kind and e.get("name") == name
        ]

    def child_state(self, name: str) -> str:
        return str((self.stack.control() or {}).get("children", {}).get(name, {}).get("state"))

    def stop(self) -> int | None:
        if self.client is not None:
            self.client.close()
            self.client = None
        return self.stack.stop(60.0)


def moving(fs: FaultStack, robot: str, dq_min: float = 0.2) -> bool:
    snap = fs.snapshot(robot)
    return snap["status"] == "OK" and max(abs(x) for x in snap["dq"]) > dq_min


def soak_spec() -> dict[str, Any]:
    from services.soak.jobs import soak_job

    return soak_job(CELL)


# ============================================================================ RT process kill


@pytest.fixture(scope="module")
def rt_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultStack]:
    fs = FaultStack(
        tmp_path_factory.mktemp("rtkill"), watchdog_periods=3, lp_extra=("--auto-reset",)
    )
    try:
        yield fs
    finally:
        fs.stop()


def test_kill9_rt_process_mid_motion(rt_stack: FaultStack) -> None:
    fs = rt_stack
    assert fs.client is not None
    job = fs.client.submit(soak_spec())
    assert wait_for(lambda: all(moving(fs, r) for r in ROBOTS), 20.0, 0.02), "robots never moved"
    before = {r: fs.snapshot(r) for r in ROBOTS}
    lp_pid = fs.pid("local_planner")
    t_kill = time.monotonic()
    os.kill(lp_pid, signal.SIGKILL)

    # ---- every controller in protective stop, within 3 periods of the missing setpoints
    def stopped() -> dict[str, dict[str, Any]] | None:
        snaps = {r: fs.snapshot(r) for r in ROBOTS}
        return snaps if all(s["status"] == "PROTECTIVE_STOP" for s in snaps.values()) else None

    snaps = wait_for(stopped, 5.0, 0.02)
    assert snaps is not None, "controllers not in protective stop"
    report = []
    for r in ROBOTS:
        tl = snaps[r]["tap"]["timeline"]
        trips = [
            e
            for e in tl
            if e["kind"] == "status" and e["to"] == "PROTECTIVE_STOP" and e["t"] > t_kill - 1.0
        ]
        assert len(trips) == 1, tl[-10:]
        trip = trips[0]
        assert trip["watchdog"] is True and trip["missed"] == 3, trip  # 3 missed periods
        # last setpoint in period k → fresh at tick k, missed at k+1..k+3: trip ≤ 4 T after it
        # (plus the emulator's tick lateness on this shared VM)
        assert 2.5 * T <= trip["since_last_setpoint_s"] <= 4 * T + 0.05, trip
        assert trip["t"] - t_kill <= 4 * T + 0.1, (trip["t"] - t_kill, trip)
        report.append(f"{r}: stop {1e3 * trip['since_last_setpoint_s']:.1f} ms after its last setpoint "
                      f"({1e3 * (trip['t'] - t_kill):.1f} ms after the kill), at {trip['dq_max_abs']:.2f} rad/s")  # fmt: skip
        assert before[r]["counters"]["watchdog_trips"] + 1 == snaps[r]["counters"]["watchdog_trips"]

    # ---- braking to rest, monotonically, following no stale setpoint
    def at_rest() -> dict[str, dict[str, Any]] | None:
        snaps = {r: fs.snapshot(r) for r in ROBOTS}
        ok = all(
            any(e["kind"] == "rest" and e["t"] > t_kill for e in s["tap"]["timeline"])
            for s in snaps.values()
        )
        return snaps if ok else None

    rest = wait_for(at_rest, 5.0)
    assert rest is not None, "robots did not come to rest"
    for r in ROBOTS:
        tap = rest[r]["tap"]
        assert tap["stop_speedups"] == 0 and tap["accepted_while_stopped"] == 0
        firsts = [e for e in tap["timeline"] if e["kind"] == "first_setpoint" and e["t"] > t_kill]
        sessions = [e for e in tap["timeline"] if e["kind"] == "session" and e["t"] > t_kill]
        assert not firsts or (
            sessions and firsts[0]["t"] > sessions[0]["t"]
        )  # only a new session's
    # ---- the supervisor restarts it; it re-synchronizes from the measured state
    assert wait_for(lambda: len(fs.events("start", "local_planner")) >= 2, 30.0), "not restarted"
    exits = fs.events("exit", "local_planner")
    assert exits and exits[0]["status"] == -signal.SIGKILL

    def resynced() -> dict[str, dict[str, Any]] | None:
        snaps = {r: fs.snapshot(r) for r in ROBOTS}
        for s in snaps.values():
            tl = s["tap"]["timeline"]
            if not any(e["kind"] == "first_setpoint" and e["t"] > t_kill for e in tl):
                return None
        return snaps

    snaps = wait_for(resynced, 40.0, 0.1)
    assert snaps is not None, "the restarted RT process did not resume streaming"
    for r in ROBOTS:
        tl = snaps[r]["tap"]["timeline"]
        sess = next(e for e in tl if e["kind"] == "session" and e["t"] > t_kill)
        reset = next(e for e in tl if e["kind"] == "reset" and e["t"] > t_kill and e["ok"])
        first = next(e for e in tl if e["kind"] == "first_setpoint" and e["t"] > t_kill)
        assert sess["t"] <= reset["t"] <= first["t"]
        old_sessions = [e for e in tl if e["kind"] == "session" and e["t"] < t_kill]
        assert (
            not old_sessions or old_sessions[-1]["peer_port"] != sess["peer_port"]
        )  # a new client
        # no setpoint jump: the first setpoint is the measured (resting) position
        assert first["jump_rad"] <= 1e-3 and first["step_ratio"] <= 1.0, first
        assert snaps[r]["counters"]["rejected_limit"] == 0
        assert snaps[r]["status"] == "OK"
        report.append(f"{r}: resynced {first['t'] - t_kill:.1f} s after the kill, first setpoint "
                      f"{first['jump_rad']:.2e} rad from the measured position")  # fmt: skip
    # streaming continues
    acc0 = {r: fs.counters(r)["accepted"] for r in ROBOTS}
    time.sleep(0.5)
    assert all(fs.counters(r)["accepted"] > acc0[r] + 50 for r in ROBOTS)
    # ---- the job continues or is reported
    st = fs.client.wait_job(job, 60.0)
    assert st is not None, "the job was neither finished nor reported"
    if st.state is not m.JobState.SUCCEEDED:
        assert st.reason, st
    print("\n" + "\n".join(report) + f"\njob {job}: {st.state.value} {st.reason[:200]}")


# ============================================================================ planner kill etc.


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultStack]:
    fs = FaultStack(tmp_path_factory.mktemp("faults"), watchdog_periods=250, lp_extra=LP_RELAXED)
    try:
        yield fs
    finally:
        fs.stop()


def test_kill9_planner_mid_job(stack: FaultStack) -> None:
    fs = stack
    assert fs.client is not None
    a = fs.client.submit(soak_spec())
    b = fs.client.submit(soak_spec())  # queued behind a (journaled before the reply)

    def running() -> bool:
        st = fs.client.status(a) if fs.client else None
        return st is not None and st.state is m.JobState.RUNNING

    assert wait_for(running, 20.0, 0.1)
    assert wait_for(lambda: all(moving(fs, r, 0.05) for r in ROBOTS), 10.0, 0.02)
    st_b = fs.client.status(b)
    assert st_b is not None and st_b.state is m.JobState.QUEUED
    os.kill(fs.pid("planner"), signal.SIGKILL)
    t_kill = time.monotonic()
    assert wait_for(lambda: len(fs.events("start", "planner")) >= 2, 20.0), "planner not restarted"
    assert fs.events("exit", "planner")[0]["status"] == -signal.SIGKILL
    assert fs.client.wait_planner_ready(60.0)
    # the running job: reported failed, with the reason
    st_a = wait_for(
        lambda: (s := fs.client.status(a)) is not None and s.state.finished and s, 20.0, 0.5
    )
    assert st_a is not None and st_a.state is m.JobState.FAILED
    assert "restarted" in st_a.reason, st_a.reason
    # the queued job: resumed from the journal, runs to the end
    st_b = fs.client.wait_job(b, 60.0)
    assert st_b is not None, "the queued job was lost"
    assert st_b.state is m.JobState.SUCCEEDED, st_b.reason
    assert st_b.summary and st_b.summary["completed_tasks"] == st_b.summary["total_tasks"]
    print(f"\nplanner restarted; job {a}: {st_a.state.value} ({st_a.reason[:120]}…); "
          f"job {b}: {st_b.state.value} {time.monotonic() - t_kill:.1f} s after the kill")  # fmt: skip


def _udp_from(host: str) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    return s


def test_foreign_and_unhandshaken_setpoints_are_ignored_and_counted(stack: FaultStack) -> None:
    fs = stack
    r = ROBOTS[0]
    port = fs.ports[r]
    c0 = fs.counters(r)
    snap0 = fs.snapshot(r)
    assert snap0["status"] == "OK" and snap0["session"] != 0
    far = [1.0, -1.0, 1.0, -1.0, 1.0, -1.0]
    n = 0
    with contextlib.ExitStack() as es:
        foreign_host = es.enter_context(_udp_from("127.0.0.2"))  # another address
        local = es.enter_context(_udp_from("127.0.0.1"))  # this host, no handshake
        live = snap0["session"]
        for seq in range(1, 21):
            foreign_host.sendto(
                dg.encode_setpoint(live, 10**9 + seq, 0.0, far), ("127.0.0.1", port)
            )
            local.sendto(dg.encode_setpoint(0, 10**9 + seq, 0.0, far), ("127.0.0.1", port))
            local.sendto(
                dg.encode_setpoint(live ^ 0x5A5A, 10**9 + seq, 0.0, far), ("127.0.0.1", port)
            )
            local.sendto(
                dg.encode_setpoint(live, 10**9 + seq, 0.0, far), ("127.0.0.1", port)
            )  # right token, wrong port
            n += 4
        local.sendto(dg.encode_hello(12345, r), ("127.0.0.1", port))  # take over a live session
        n += 1
        local.settimeout(0.3)
        with pytest.raises(TimeoutError):
            local.recvfrom(2048)  # no WELCOME for it

    def counted() -> dict[str, int] | None:
        c = fs.counters(r)
        return c if c["foreign"] >= c0["foreign"] + n else None

    c1 = wait_for(counted, 5.0)
    assert c1 is not None, (fs.counters(r), c0, n)
    time.sleep(0.3)
    c1 = fs.counters(r)
    snap1 = fs.snapshot(r)
    assert c1["foreign"] == c0["foreign"] + n  # every one ignored and counted
    assert c1["accepted"] > c0["accepted"]  # the live session streams on
    assert (
        c1["rejected_limit"] == c0["rejected_limit"]
        and c1["watchdog_trips"] == c0["watchdog_trips"]
    )
    assert snap1["status"] == "OK" and snap1["session"] == snap0["session"]
    assert max(abs(a - b) for a, b in zip(snap1["q"], far, strict=True)) > 0.3  # never followed
    print(f"\n{n} foreign / unhandshaken datagrams: foreign {c0['foreign']} → {c1['foreign']}")


def test_garbage_on_every_input_is_dropped_and_the_next_job_served(stack: FaultStack) -> None:
    fs = stack
    assert fs.client is not None
    rng = random.Random(20240611)
    alive_before = {
        n: fs.pid(n) for n in ("local_planner", "planner", "monitor", *(f"emu_{r}" for r in ROBOTS))
    }
    tel0 = wait_for(lambda: fs.client.telemetry.get("local_planner"), 5.0)
    assert tel0 is not None
    undecodable0 = tel0.counters.get("plans_undecodable", 0)
    rejected0 = sum(1 for _, e in fs.client.events if e.kind is m.EventKind.PLAN_REJECTED)
    mal0 = {r: fs.counters(r)["malformed"] for r in ROBOTS}
    payloads = [bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300))) for _ in range(40)]
    payloads += [b"", b"\xc1", b"\x92\x01", b"\xdd\xff\xff\xff\xff", b"\x91" * 5000]
    # Zenoh: every key a service consumes
    for r in ROBOTS:
        for p in payloads:
            fs.client.put(keys.robot_plan(CN, r), p)
            fs.client.put(keys.robot_state(CN, r), p)
            fs.client.put(keys.robot_event(CN, r), p)
            time.sleep(0.002)  # within the local planner's 64-deep plan queue per poll
    for p in payloads[:10]:
        fs.client.put(keys.monitor(CN), p)
        fs.client.put(keys.telemetry(CN, "intruder"), p)
    # jobs/submit: an error reply for each
    for p in payloads[:8]:
        reps = fs.client.submit_raw(p)
        assert len(reps) == 1 and not reps[0].ok
        assert m.JobRejected.decode(reps[0].payload).error
    # UDP: garbage to the controllers (from their client's host)
    with contextlib.closing(_udp_from("127.0.0.1")) as s:
        for r in ROBOTS:
            for p in payloads:
                if 0 < len(p) <= 512:
                    s.sendto(p, ("127.0.0.1", fs.ports[r]))
    time.sleep(2.5)
    # counted
    tel = fs.client.telemetry["local_planner"]
    assert tel.counters.get("plans_undecodable", 0) >= undecodable0 + len(ROBOTS) * len(payloads)
    assert sum(1 for _, e in fs.client.events if e.kind is m.EventKind.PLAN_REJECTED) > rejected0
    for r in ROBOTS:
        assert fs.counters(r)["malformed"] > mal0[r]
        assert fs.snapshot(r)["status"] == "OK"
    # nobody died, nobody restarted
    for n, pid in alive_before.items():
        assert fs.pid(n) == pid and fs.child_state(n) == "ready", n
        os.kill(pid, 0)
    # the next valid input is served
    job = fs.client.submit(soak_spec())
    st = fs.client.wait_job(job, 60.0)
    assert st is not None and st.state is m.JobState.SUCCEEDED, st


# ============================================================================ lossy link


@pytest.fixture(scope="module")
def lossy_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultStack]:
    lossy = ROBOTS[-1]
    fs = FaultStack(
        tmp_path_factory.mktemp("lossy"),
        watchdog_periods=250,
        lp_extra=LP_RELAXED,
        emu_extra={
            lossy: ["--loss", "0.05", "--delay-prob", "0.02", "--delay-ms", "25", "--seed", "7"]
        },
    )
    try:
        yield fs
    finally:
        fs.stop()


def test_udp_loss_and_delay_spikes_on_one_link(lossy_stack: FaultStack) -> None:
    fs = lossy_stack
    assert fs.client is not None
    lossy, clean = ROBOTS[-1], ROBOTS[0]
    c0 = {r: fs.counters(r) for r in ROBOTS}
    job = fs.client.submit(soak_spec())
    st = fs.client.wait_job(job, 60.0)
    assert st is not None, "job not finished"
    c1 = {r: fs.counters(r) for r in ROBOTS}
    d = {r: {k: c1[r][k] - c0[r][k] for k in c1[r]} for r in ROBOTS}
    s = st.summary or {}
    print(f"\nlossy link {lossy}: {d[lossy]}\nclean link {clean}: {d[clean]}\n"
          f"job {st.state.value}: min separation {s.get('min_separation_m')} m, min clearance "
          f"{s.get('min_clearance_m')} m, violations {s.get('clearance_violations')}")  # fmt: skip
    # no limit violation anywhere; the job ran through
    assert d[lossy]["rejected_limit"] == 0 and d[clean]["rejected_limit"] == 0
    assert st.state is m.JobState.SUCCEEDED, st.reason
    # clearance held (the independent monitor's figures in the job summary)
    assert s["clearance_violations"] == 0
    assert s["min_separation_m"] is not None and s["min_separation_m"] >= REQUIRED_CLEARANCE
    # losses counted: injected drops and delays show up as sequence gaps / late setpoints
    li = d[lossy]
    assert li["injected_loss"] > 0 and li["injected_delay"] > 0
    # (+3: a datagram delayed just before the window started may arrive late inside it)
    assert 0 < li["seq_gaps"] <= li["injected_loss"] + li["injected_delay"] + 3
    assert 0 < li["late"] <= li["injected_delay"] + 3
    assert li["seq_gaps"] >= 0.8 * (li["injected_loss"] + li["late"])  # each loss is a gap
    expected = li["received"] * 0.05
    assert 0.5 * expected <= li["injected_loss"] <= 1.6 * expected, (li, expected)
    # the other link saw none of it
    assert d[clean]["seq_gaps"] == 0 and d[clean]["late"] == 0 and d[clean]["injected_loss"] == 0
    assert math.isfinite(s["min_separation_m"])
