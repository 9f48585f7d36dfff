"""The RT local planner as a real process with two real controller-emulator processes.

``python -m controller_emu`` ×2 on free UDP ports and ``python -m services.local_planner``
joining a Zenoh hub that this test opens on ``tcp/127.0.0.1:<free port>`` (multicast
scouting off). The test plays the planner: it publishes a PlanMsg and a malformed plan
and observes RobotStateMsg / RobotEvent / Telemetry. Everything is stopped by process
group (SIGTERM, bounded wait, then SIGKILL); every wait is bounded.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from multiflex_core.cell import load_cell
from multiflex_core.protocol import keys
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

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

REPO = Path(__file__).resolve().parents[2]
CELL_FILE = REPO / "deploy" / "cells" / "deburr.toml"


def _free_udp_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def _stop(p: subprocess.Popen[bytes], timeout_s: float = 8.0) -> int | None:
    """SIGTERM the process group, wait (bounded), then SIGKILL it."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(5.0)
    return p.returncode


@pytest.fixture
def procs() -> Iterator[list[subprocess.Popen[bytes]]]:
    started: list[subprocess.Popen[bytes]] = []
    yield started
    for p in reversed(started):
        _stop(p)


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    fh = log.open("wb")
    try:
        return subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # own process group: stopped as a group
        )
    finally:
        fh.close()


def test_local_planner_process_follows_plans_over_zenoh(
    tmp_path: Path, procs: list[subprocess.Popen[bytes]]
) -> None:
    cell = load_cell(CELL_FILE)
    hub, hub_port = br.open_hub()
    got: dict[str, list[Any]] = {"event": [], "state": [], "telemetry": [], "alive": []}
    lock = threading.Lock()

    def collect(what: str, decode: Callable[[bytes], Any]) -> Callable[[Any], None]:
        def cb(sample: Any) -> None:
            try:
                msg = decode(sample.payload.to_bytes())
            except Exception as exc:  # a decode failure is a test failure, seen below
                msg = exc
            with lock:
                got[what].append(msg)

        return cb

    subs = [
        hub.declare_subscriber(keys.robot_event_all(cell.name), collect("event", RobotEvent.decode)),
        hub.declare_subscriber(keys.robot_state_all(cell.name), collect("state", RobotStateMsg.decode)),
        hub.declare_subscriber(keys.telemetry(cell.name, "local_planner"), collect("telemetry", Telemetry.decode)),
        hub.liveliness().declare_subscriber(
            keys.alive(cell.name, "local_planner"),
            lambda s: got["alive"].append(s.kind == __import__("zenoh").SampleKind.PUT),
            history=True,
        ),
    ]  # fmt: skip

    def wait(cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with lock:
                v = cond()
            if v:
                return v
            for p in procs:
                if p.poll() is not None:
                    pytest.fail(
                        f"a process exited early ({p.args}): {p.returncode}\n{_logs(tmp_path)}"
                    )
            time.sleep(0.05)
        pytest.fail(f"timed out after {timeout_s} s waiting for {what}\n{_logs(tmp_path)}")

    try:
        ports = _free_udp_ports(2)
        for r, port in zip(cell.robots, ports, strict=True):
            procs.append(
                _spawn(
                    # the emulators stand in for hardware: RT priority (below the loop's)
                    # where permitted, and a watchdog that tolerates this shared machine
                    [
                        "-m",
                        "controller_emu",
                        "--cell",
                        str(CELL_FILE),
                        "--robot",
                        r.name,
                        "--port",
                        str(port),
                        "--period-ms",
                        "4",
                        "--rt-priority",
                        "70",
                        "--watchdog-periods",
                        "10",
                    ],
                    tmp_path / f"emu_{r.name}.log",
                )  # fmt: skip
            )
        lp = _spawn(
            ["-m", "services.local_planner", "--cell", str(CELL_FILE),
             "--connect", br.loopback_endpoint(hub_port), "--listen", "tcp/127.0.0.1:0",
             "--port", ",".join(f"{r.name}={p}" for r, p in zip(cell.robots, ports, strict=True)),
             "--period-ms", "4", "--telemetry-interval-s", "0.5",
             "--stats-json", str(tmp_path / "lp_stats.json")],
            tmp_path / "lp.log",
        )  # fmt: skip
        procs.append(lp)
        wait(lambda: any(got["alive"]), 90.0, "the local planner's liveliness token")
        wait(
            lambda: {s.robot for s in got["state"] if s.status == RobotStatus.IDLE} == {"r1", "r2"},
            15.0,
            "both robots synced and idle",
        )
        pub = hub.declare_publisher(keys.robot_plan(cell.name, "r2"))
        pub.put(b"\x92\x01garbage")
        rej = wait(
            lambda: [
                e for e in got["event"] if getattr(e, "kind", None) == EventKind.PLAN_REJECTED
            ],
            10.0,
            "PLAN_REJECTED for the malformed plan",
        )
        assert rej[0].robot == "r2" and rej[0].plan_seq == 0
        home = cell.robots[1].home_q()
        goal = home + np.radians([-20.0, 10.0, -15.0, 0.0, -10.0, 0.0])  # well inside the limits
        pub.put(PlanMsg("r2", 1, "job", "t", 0, SubtaskType.RM, np.vstack([home, goal])).encode())
        wait(
            lambda: [
                e for e in got["event"] if getattr(e, "kind", None) == EventKind.PLAN_ACCEPTED
            ],
            10.0,
            "PLAN_ACCEPTED",
        )
        wait(
            lambda: [
                s for s in got["state"] if s.robot == "r2" and s.status == RobotStatus.EXECUTING
            ],
            10.0,
            "r2 executing",
        )
        done = wait(
            lambda: [e for e in got["event"] if getattr(e, "kind", None) == EventKind.SUBTASK_DONE],
            20.0,
            "SUBTASK_DONE",
        )
        assert done[0].robot == "r2" and done[0].plan_seq == 1
        wait(
            lambda: (lambda s: s and s[-1].status == RobotStatus.IDLE and s[-1].progress == 1.0)(
                [s for s in got["state"] if s.robot == "r2"]
            ),
            5.0,
            "r2 idle at the goal",
        )
        with lock:
            last = [s for s in got["state"] if s.robot == "r2"][-1]
            r1 = [s for s in got["state"] if s.robot == "r1"][-1]
            assert not [x for v in got.values() for x in v if isinstance(x, Exception)]
            assert not [e for e in got["event"] if e.kind == EventKind.FAULT]
        assert np.max(np.abs(last.q - goal)) < 0.02  # reactive hold at the goal (rows on)
        assert np.max(np.abs(r1.q - cell.robots[0].home_q())) < 1e-6  # the other one held
        tel = wait(lambda: got["telemetry"][-1:] if got["telemetry"] else None, 5.0, "telemetry")[0]
        assert tel.counters["cycles"] > 100 and "wake_late_us_p999" in tel.stats
        assert tel.counters["plans_rejected_inbox"] == 1
        # clean stop: SIGTERM -> robots decelerate, BYE, final stats, exit 0
        rc = _stop(lp, timeout_s=15.0)
        assert rc == 0, _logs(tmp_path)
        stats = json.loads((tmp_path / "lp_stats.json").read_text())
        assert stats["counters"]["cycles"] > 100
        assert stats["counters"]["plans_applied"] == 1
        assert "final" in (tmp_path / "lp.log").read_text()
        with lock:
            assert got["alive"][-1] is False  # token gone
    finally:
        for s in subs:
            s.undeclare()
        hub.close()


def _logs(d: Path) -> str:
    out = []
    for f in sorted(d.glob("*.log")):
        out.append(f"--- {f.name}\n" + "\n".join(f.read_text(errors="replace").splitlines()[-30:]))
    return "\n".join(out)
