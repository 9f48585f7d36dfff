"""Soak / jitter figures of the RT local-planner process (a script; not collected by pytest).

Starts, per run, two ``python -m controller_emu`` processes (pinned to CPU 0, SCHED_FIFO
below the loop where permitted) and ``python -m services.local_planner`` (loop thread on
CPU 1, SCHED_FIFO 80, everything else on CPU 0) joined to a Zenoh hub opened here. This
script plays the planner: it keeps both robots moving back and forth with RM plans (a new
one on every SUBTASK_DONE), so the loop computes collision rows and publishes state and
events the whole time. At the end it reads the local planner's and the emulators'
statistics files and prints one table row per run.

    .venv/bin/python tests/soak/soak_local_planner.py                       # 16/4/1 ms, 30 s
    .venv/bin/python tests/soak/soak_local_planner.py --periods 1 --duration 20 \\
        --switch-intervals 5000,1000,200,50 --stress                         # GIL / switch interval

``--stress`` adds a CPU-bound process pinned to CPU 0 (the "other core busy" case). The
emulators' watchdog is 50 ms here (not 3 periods), so that a stall of an emulator process
does not cascade into protective stops and the loop is measured under motion throughout.
Figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from multiflex_core.cell import load_cell  # noqa: E402
from multiflex_core.protocol import keys  # noqa: E402
from multiflex_core.protocol.messages import (  # noqa: E402
    EventKind,
    PlanMsg,
    RobotEvent,
    SubtaskType,
)
from services.common import bridge as br  # noqa: E402

CELL_FILE = REPO / "deploy" / "cells" / "deburr.toml"
STRESS = "import os\nos.sched_setaffinity(0, {0})\nwhile True:\n    pass\n"


def _udp_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [int(s.getsockname()[1]) for s in socks]
    for s in socks:
        s.close()
    return ports


def _spawn(args: list[str], log: Path, cpus: set[int] | None = None) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    pre = (lambda: os.sched_setaffinity(0, cpus)) if cpus else None
    with log.open("wb") as fh:
        return subprocess.Popen(
            [sys.executable, *args], cwd=REPO, env=env, stdout=fh, stderr=subprocess.STDOUT,
            start_new_session=True, preexec_fn=pre,
        )  # fmt: skip


def _stop(p: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(5.0)


class PlanDriver:
    """Keeps each robot moving between home and an offset pose (RM plans)."""

    def __init__(self, hub: Any, cell: Any) -> None:
        self.cell = cell
        self.hub = hub
        self.lock = threading.Lock()
        self.seq = {r.name: 0 for r in cell.robots}
        self.at_goal = {r.name: False for r in cell.robots}
        self.sent_t = {r.name: 0.0 for r in cell.robots}
        self.done = 0
        self.faults: list[str] = []
        self.pubs = {
            r.name: hub.declare_publisher(keys.robot_plan(cell.name, r.name)) for r in cell.robots
        }
        self.sub = hub.declare_subscriber(keys.robot_event_all(cell.name), self._on_event)

    def _target(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        spec = self.cell.robot(name)
        home = spec.home_q()
        goal = home + np.radians([25.0, 12.0, -18.0, 20.0, -15.0, 30.0])
        return (home, goal) if self.at_goal[name] else (goal, home)

    def send(self, name: str) -> None:
        with self.lock:
            self.seq[name] += 1
            goal, start = self._target(name)
            self.at_goal[name] = not self.at_goal[name]
            msg = PlanMsg(
                name, self.seq[name], "soak", "move", 0, SubtaskType.RM, np.vstack([start, goal])
            )
            self.sent_t[name] = time.monotonic()
            seq = self.seq[name]
        self.pubs[name].put(msg.encode())
        del seq

    def _on_event(self, sample: Any) -> None:
        try:
            ev = RobotEvent.decode(sample.payload.to_bytes())
        except Exception:
            return
        if ev.kind == EventKind.SUBTASK_DONE and ev.plan_seq == self.seq.get(ev.robot):
            self.done += 1
            threading.Thread(target=self.send, args=(ev.robot,), daemon=True).start()
        elif ev.kind in (EventKind.FAULT, EventKind.CONTROLLER_LOST):
            self.faults.append(f"{ev.robot}: {ev.detail}")

    def kick_stale(self, timeout_s: float = 8.0) -> None:
        now = time.monotonic()
        for name in self.seq:
            if now - self.sent_t[name] > timeout_s:
                self.send(name)

    def close(self) -> None:
        self.sub.undeclare()
        for p in self.pubs.values():
            p.undeclare()


def run_one(
    period_ms: float, duration_s: float, switch_us: float, stress: bool, extra: list[str]
) -> dict[str, Any]:
    cell = load_cell(CELL_FILE)
    d = Path(tempfile.mkdtemp(prefix="lp_soak_"))
    hub, hub_port = br.open_hub()
    procs: list[subprocess.Popen[bytes]] = []
    driver: PlanDriver | None = None
    try:
        if stress:
            procs.append(_spawn(["-c", STRESS], d / "stress.log", {0}))
        ports = _udp_ports(len(cell.robots))
        for r, port in zip(cell.robots, ports, strict=True):
            procs.append(_spawn(
                ["-m", "controller_emu", "--cell", str(CELL_FILE), "--robot", r.name, "--port", str(port),
                 "--period-ms", str(period_ms), "--rt-priority", "70", "--watchdog-periods",
                 str(max(3, int(round(50.0 / period_ms)))), "--stats-json", str(d / f"emu_{r.name}.json")],
                d / f"emu_{r.name}.log", {0},
            ))  # fmt: skip
        lp = _spawn(
            ["-m", "services.local_planner", "--cell", str(CELL_FILE),
             "--connect", br.loopback_endpoint(hub_port), "--listen", "tcp/127.0.0.1:0",
             "--port", ",".join(f"{r.name}={p}" for r, p in zip(cell.robots, ports, strict=True)),
             "--period-ms", str(period_ms), "--cpu", "1",
             *(["--switch-interval-us", str(switch_us)] if switch_us > 0 else []),
             "--stats-json", str(d / "lp.json"), *extra],
            d / "lp.log",
        )  # fmt: skip
        procs.append(lp)
        # wait for the loop (liveliness), then drive plans
        alive = threading.Event()
        tok_sub = hub.liveliness().declare_subscriber(
            keys.alive(cell.name, "local_planner"), lambda s: alive.set(), history=True
        )
        if not alive.wait(90.0):
            raise RuntimeError(f"local planner did not come up; see {d / 'lp.log'}")
        tok_sub.undeclare()
        time.sleep(0.5)
        driver = PlanDriver(hub, cell)
        for r in cell.robots:
            driver.send(r.name)
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            time.sleep(0.5)
            driver.kick_stale()
            if lp.poll() is not None:
                raise RuntimeError(f"local planner exited: {lp.returncode}; see {d / 'lp.log'}")
        _stop(lp, 15.0)
        for p in procs:
            _stop(p)
        lp_stats = json.loads((d / "lp.json").read_text())
        emu = [json.loads((d / f"emu_{r.name}.json").read_text()) for r in cell.robots]
        return {
            "period_ms": period_ms, "switch_us": switch_us, "stress": stress, "dir": str(d),
            "lp": lp_stats, "emu": emu, "plans_done": driver.done, "faults": driver.faults[:10],
            "load": os.getloadavg(),
        }  # fmt: skip
    finally:
        if driver is not None:
            driver.close()
        for p in procs:
            _stop(p)
        hub.close()


def row(r: dict[str, Any]) -> str:
    t = r["lp"]["timing_us"]
    c = r["lp"]["counters"]
    w, comp, upd, rd = t["wake_late"], t["compute"], t["update"], t["read"]
    io = t.get("io_step", {})
    arr = [e.get("arrival_interval_us", {}) for e in r["emu"]]
    arr_p999 = max(a.get("p999", float("nan")) for a in arr)
    arr_max = max(a.get("max", float("nan")) for a in arr)
    return (
        f"{r['period_ms']:>5g} {r['switch_us']:>7g} {'y' if r['stress'] else 'n':>3} "
        f"{c['cycles']:>7d} | {w['p50']:6.1f} {w['p99']:7.1f} {w['p999']:7.1f} {w['max']:8.1f} | "
        f"{comp['p50']:6.0f} {comp['p99']:6.0f} {comp['p999']:7.0f} | {rd['p50']:5.0f} {upd['p50']:5.0f} "
        f"{upd['p99']:5.0f} | {c['overruns']:>4d} {c['missed_deadlines']:>5d} {c['qp_fallbacks']:>4d} "
        f"{c['faults']:>3d} {c['controller_faults']:>3d} | {arr_p999:7.0f} {arr_max:7.0f} | {r['plans_done']:>4d} "
        f"| {io.get('p50', 0):4.0f} {io.get('p99', 0):5.0f} {io.get('max', 0):6.0f}"
    )


HEADER = (
    "T[ms] swi[us] cpu0busy cycles | wake late p50 p99 p99.9 max [us] | compute p50 p99 p99.9 | "
    "read upd50 upd99 | ovr missed qpfb flt ctlflt | emu arrival p99.9 max [us] | plans | io step p50 p99 max"
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", default="16,4,1", help="periods [ms], comma-separated")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per run")
    ap.add_argument(
        "--switch-intervals", default="0", help="sys.setswitchinterval values [µs] (0: default)"
    )
    ap.add_argument("--stress", action="store_true", help="a CPU-bound process on CPU 0")
    ap.add_argument("--json", type=Path, help="write all results here")
    ap.add_argument("extra", nargs="*", help="extra flags for services.local_planner (after --)")
    args = ap.parse_args()
    results = []
    print(HEADER, flush=True)
    for period in [float(x) for x in args.periods.split(",")]:
        for sw in [float(x) for x in args.switch_intervals.split(",")]:
            r = run_one(period, args.duration, sw, args.stress, args.extra)
            results.append(r)
            print(row(r), flush=True)
            if r["faults"]:
                print("   faults:", r["faults"], flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
