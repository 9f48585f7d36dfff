"""Bench: the RT loop's controller I/O through the ``emu_udp`` driver next to the bare UDP
client calls the loop made before the driver seam (``poll`` / ``send_setpoint``).

No emulator, no other Python thread: a peer socket on loopback stands in for the
controller. Per call [ns] (min / median of the repetitions):

* ``read_empty``: an ACTIVE robot's read with nothing pending (the common case);
* ``read_state``: one STATE pending (decode + the state machine);
* ``write``: one setpoint sent.

Measured (2-vCPU VM, loaded by other suites), against the loop's own ``_read`` + the
client's ``send_setpoint`` on the commit before the seam: read_empty 2.9 vs 3.0 µs,
read_state 18.6–19.4 vs 19.3–20.6 µs, write 5.8–6.0 vs 5.9–6.2 µs. Never fails on time.

Run: .venv/bin/python tests/bench/bench_drivers.py [--reps N]
"""

from __future__ import annotations

import argparse
import gc
import socket
import statistics
import time
from collections.abc import Callable

import numpy as np

from multiflex_core.protocol import datagram as dg
from services.local_planner.drivers import HardwareMode
from services.local_planner.drivers.emu_udp import EmuUdpClient, EmuUdpDriver

_SESSION = 7


def _bench(
    read: Callable[[float], object], write: Callable[[np.ndarray, float], bool], port: int,
    peer: socket.socket, reps: int, seq0: int,
) -> dict[str, list[float]]:  # fmt: skip
    q = np.full(6, 0.1)
    counters = [0] * len(dg.COUNTER_NAMES)
    ok = int(dg.ControllerStatus.OK)
    addr = ("127.0.0.1", port)
    mono = time.monotonic
    pc = time.perf_counter_ns
    res: dict[str, list[float]] = {"read_empty": [], "read_state": [], "write": []}
    for rep in range(reps):
        t0 = pc()
        for _ in range(20_000):
            read(mono())
        res["read_empty"].append((pc() - t0) / 20_000)
        ts = 0
        for k in range(2_000):
            seq = seq0 + rep * 10_000 + k + 1
            peer.sendto(dg.encode_state(_SESSION, seq, 0, 0, 1.0, q, q * 0, ok, 0, counters), addr)
            t1 = pc()
            read(mono())
            ts += pc() - t1
        res["read_state"].append(ts / 2_000)
        ts = 0
        for _ in range(10):
            t1 = pc()
            for _ in range(100):
                write(q, 1.0)
            ts += pc() - t1
            while True:  # the peer drains what was sent (the socket buffer never fills)
                try:
                    peer.recv(2048)
                except BlockingIOError:
                    break
        res["write"].append(ts / 1_000)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args()
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.setblocking(False)
    port = peer.getsockname()[1]
    # the bare client, as the loop called it before the seam (poll + the caller's checks)
    raw = EmuUdpClient(port, "r1")
    raw.session = _SESSION
    # the driver, ACTIVE, its state timeout far away
    cl = EmuUdpClient(port, "r1")
    drv = EmuUdpDriver(cl, 0.004)
    cl.session = _SESSION
    drv.mode = HardwareMode.ACTIVE
    drv._last_state_t = time.monotonic() + 1e6
    gc.disable()
    try:
        rows = {
            "client poll/send_setpoint": _bench(
                lambda t: raw.poll(), raw.send_setpoint, raw.local_port, peer, args.reps, 0
            ),
            "driver read/write": _bench(drv.read, drv.write, cl.local_port, peer, args.reps, 10**9),
        }
    finally:
        gc.enable()
        raw.close()
        drv.deactivate()
        peer.close()
    for name, res in rows.items():
        cells = "  ".join(f"{k} {min(v):6.0f}/{statistics.median(v):6.0f}" for k, v in res.items())
        print(f"{name:28s} {cells}  ns/call (min/median of {args.reps})")


if __name__ == "__main__":
    main()
