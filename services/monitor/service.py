"""The independent cell monitor: real clearance from what the controllers report.

``python -m services.monitor --cell CELL.toml --zenoh-config Z.json5 --name monitor``

It never sees a plan's geometry or a planner's model: it builds its *own* robot models
from the cell file and recomputes every robot's capsules from the **measured** joint
positions with :class:`multiflex_core.monitor.ClearanceMonitor`. The measured positions
come from the controllers themselves, so that the monitor audits the RT process instead
of trusting it: every controller sends a copy of each STATE datagram it sends to the RT
process to the monitor's UDP port on 127.0.0.1 (the cell's ``[monitor] port``, or
``--udp-port``; ``python -m controller_emu --monitor-port``); the monitor decodes them
(:mod:`multiflex_core.protocol.datagram`) and tells the robots apart by the sender's
port (each robot's controller port in the cell). What the RT process publishes on
``robots/<r>/state`` is not read then. Without a port (a monitor on another host, which
the datagrams do not reach) it falls back to those relayed states, ``RobotStateMsg.q``,
and says so in its log.

Figures:

* robot–robot separation: the smallest capsule–capsule distance between two robots
  (always; the paper's verification figure);
* robot–static clearance: the smallest distance of a robot's moving capsules to the
  static objects, while that robot's collision constraints are on. Whether they are on
  (``PlanMsg.reactive``) and whether it holds a part (``PlanMsg.holding``, which enables
  the held-part capsule) are read from the plans on ``robots/<r>/plan``;
* violations: samples below ``d_eq − μ`` (consecutive ones count once).

Every ``1 / publish_hz`` it publishes a :class:`MonitorMsg` on ``cell/monitor``:
``min_separation_m`` / ``min_clearance_m`` are the minima *of that window* (None when the
window had no sample), ``violations`` the running count since start. The planner takes
the minima over a job's windows and the difference of the counts for the job summary.
A sample is taken at most ``sample_hz`` times a second, only when every robot has a
state younger than ``stale_s`` and at least one is new (one sample costs ~2.5 ms for two
six-axis arms on the development VM: 50 Hz ≈ 12 % of a core).

Cell file (optional): ``[monitor] port``, ``sample_hz``, ``publish_hz``, ``stale_s``.
SIGTERM / SIGINT: clean stop, exit 0.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import signal
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from multiflex_core.clock import Clock, MonotonicClock
from multiflex_core.errors import ProtocolError
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import CellConfig
    from services.common.bridge import Bridge

log = logging.getLogger("services.monitor")

LOOPBACK = "127.0.0.1"

__all__ = ["CellMonitor", "MonitorConfig", "main"]


@dataclass(frozen=True, slots=True)
class MonitorConfig:
    """Cell-monitor settings.

    Attributes:
        name: process name (liveliness token, telemetry key).
        udp_port: UDP port on 127.0.0.1 where the controllers' state copies arrive (0 = any
            free port, read back from :attr:`CellMonitor.udp_port`); None: take the states
            the RT process relays on ``robots/<r>/state``.
        sample_hz: highest sampling rate [Hz].
        publish_hz: MonitorMsg rate [Hz].
        stale_s: a robot state older than this blocks sampling [s].
        telemetry_period_s: own Telemetry period [s].
    """

    name: str = "monitor"
    udp_port: int | None = None
    sample_hz: float = 50.0
    publish_hz: float = 10.0
    stale_s: float = 1.0
    telemetry_period_s: float = 1.0

    @classmethod
    def from_cell(cls, cell: CellConfig, name: str = "monitor") -> MonitorConfig:
        t = dict(getattr(cell, "monitor", {}) or {})
        d = cls()
        try:
            cfg = cls(
                name=name,
                udp_port=cell.monitor_port,
                sample_hz=float(t.get("sample_hz", d.sample_hz)),
                publish_hz=float(t.get("publish_hz", d.publish_hz)),
                stale_s=float(t.get("stale_s", d.stale_s)),
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"[monitor]: {exc}") from exc
        for k in ("sample_hz", "publish_hz", "stale_s"):
            v = getattr(cfg, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"[monitor] {k} must be > 0, got {v}")
        return cfg


class CellMonitor:
    """The monitor's service object.

    Args:
        cell: the cell (robots, statics, ``[local_planner] d_eq, mu, d_react``).
        bridge: an open :class:`services.common.bridge.Bridge`.
        clock: monotonic time source.
        config: settings.
    """

    def __init__(
        self,
        cell: CellConfig,
        bridge: Bridge,
        clock: Clock | None = None,
        config: MonitorConfig | None = None,
    ) -> None:
        from multiflex_core.local_planner import LocalPlannerConfig
        from multiflex_core.monitor import ClearanceMonitor

        self.cell = cell
        self.bridge = bridge
        self.clock: Clock = clock or MonotonicClock()
        self.cfg = config or MonitorConfig()
        self.names = tuple(cell.robot_names)
        self._index = {n: i for i, n in enumerate(self.names)}
        lp = LocalPlannerConfig.from_mapping(dict(cell.local_planner))
        self.monitor = ClearanceMonitor(
            [cell.build_robot(n) for n in self.names],
            cell.build_statics(),
            lp.d_eq,
            lp.mu,
            d_react=lp.d_react,
            decimate=1_000_000,
        )
        from multiflex_core.monitor import structural_static_pairs

        self.statics = cell.build_statics()
        rng = np.random.default_rng(self.monitor.seed)  # the same masks as the monitor's
        self._structural = [
            structural_static_pairs(r, self.statics, lp.d_react, rng) for r in self.monitor.robots
        ]
        n = len(self.names)
        # the controllers' state copies: a robot is known by its controller's port
        self._by_port = {cell.robot(r).udp_port: i for i, r in enumerate(self.names)}
        self._copies: list[tuple[bytes, float] | None] = [None] * n
        self._transport: asyncio.DatagramTransport | None = None
        self.udp_port: int | None = None
        """The bound port of the state copies (None: relayed states)."""
        self.nq = [r.nq for r in self.monitor.robots]
        self.q = np.zeros((n, max(self.nq)))
        """Measured joints [rad], robot ``i``'s in its first ``nq[i]`` columns."""
        self.reactive = np.ones(n, dtype=bool)
        self.holding = np.zeros(n, dtype=bool)
        self._t_state = np.full(n, -math.inf)
        self._seen = np.zeros(n, dtype=bool)
        self._fresh = False
        self._win_sep = math.inf
        self._win_clr = math.inf
        self._win_sep_at: tuple[np.ndarray, np.ndarray] | None = None
        self._win_clr_at: tuple[np.ndarray, np.ndarray] | None = None
        self._violations_seen = 0
        self._compute_ms: deque[float] = deque(maxlen=1000)
        self.counters = {
            "samples": 0,
            "states": 0,
            "plans": 0,
            "bad_messages": 0,
            "published": 0,
            "foreign_datagrams": 0,
        }

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until ``stop`` is set."""
        br = self.bridge
        cell = self.cell.name
        tasks = []
        if self.cfg.udp_port is not None:
            await self._open_copies(self.cfg.udp_port)
            source = f"the controllers' state copies on {LOOPBACK}:{self.udp_port}"
        else:
            states = br.subscribe(keys.robot_state_all(cell), maxsize=4096)
            tasks.append(asyncio.create_task(self._consume_states(states)))
            source = "the states the RT process relays (no [monitor] port: it is trusted)"
        plans = br.subscribe(keys.robot_plan_all(cell), maxsize=1024)
        pub = br.publisher(keys.monitor(cell))
        br.declare_token(keys.alive(cell, self.cfg.name))
        log.info(
            "monitor '%s' on cell '%s': %d robots, required clearance %.4f m; states from %s",
            self.cfg.name,
            cell,
            len(self.names),
            self.monitor.required,
            source,
        )
        tasks += [
            asyncio.create_task(self._consume_plans(plans)),
            asyncio.create_task(self._sample_loop(pub)),
            asyncio.create_task(self._telemetry_loop()),
        ]
        try:
            await stop.wait()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if self._transport is not None:
                self._transport.close()
                self._transport = None
        log.info(
            "monitor stopped: %d samples, min separation %s m, min clearance %s m, violations %d",
            self.monitor.samples,
            _fmt(self.monitor.min_separation),
            _fmt(self.monitor.min_clearance),
            self.monitor.violations,
        )

    async def _consume_states(self, sub: Any) -> None:
        async for item in sub:
            try:
                msg = m.RobotStateMsg.decode(item.payload)
            except ProtocolError as exc:
                self._bad(item.key, exc)
                continue
            i = self._index.get(msg.robot)
            if i is None:
                continue
            if len(msg.q) != self.nq[i]:
                self._bad(item.key, ValueError(f"{len(msg.q)} joints, robot has {self.nq[i]}"))
                continue
            self.q[i, : self.nq[i]] = msg.q
            self._t_state[i] = self.clock.now()
            self._seen[i] = True
            self._fresh = True
            self.counters["states"] += 1

    async def _open_copies(self, port: int) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _StateCopies(self), local_addr=(LOOPBACK, port)
        )
        self._transport = transport
        self.udp_port = int(transport.get_extra_info("sockname")[1])

    def on_datagram(self, data: bytes, addr: tuple[str, int], t: float) -> None:
        """One datagram on the monitor's port: keep it as its robot's newest state copy
        (decoded when the next sample is taken: only the newest one per robot is)."""
        i = self._by_port.get(addr[1]) if addr[0] == LOOPBACK else None
        if i is None:
            self.counters["foreign_datagrams"] += 1
            if self.counters["foreign_datagrams"] <= 5:
                log.warning("datagram from %s:%d, which is no controller of the cell", *addr)
            return
        self._copies[i] = (data, t)

    def _take_copies(self) -> None:
        """Decode the newest state copy of every robot that sent one since the last call."""
        for i, item in enumerate(self._copies):
            if item is None:
                continue
            self._copies[i] = None
            data, t = item
            try:
                st = dg.decode(data, nq=self.nq[i])
                if not isinstance(st, dg.State):
                    raise ProtocolError("State", f"a {type(st).__name__} datagram, not a STATE")
            except ProtocolError as exc:
                self._bad(f"udp:{self.udp_port} from robot {self.names[i]}", exc)
                continue
            self.q[i, : self.nq[i]] = st.q
            self._t_state[i] = t
            self._seen[i] = True
            self._fresh = True
            self.counters["states"] += 1

    async def _consume_plans(self, sub: Any) -> None:
        async for item in sub:
            try:
                msg = m.PlanMsg.decode(item.payload)
            except ProtocolError as exc:
                self._bad(item.key, exc)
                continue
            i = self._index.get(msg.robot)
            if i is None:
                continue
            self.counters["plans"] += 1
            self.reactive[i] = msg.reactive
            if bool(msg.holding) != bool(self.holding[i]):
                self.holding[i] = msg.holding
                self.monitor.set_holding(i, bool(msg.holding))

    def _bad(self, key: str, exc: Exception) -> None:
        self.counters["bad_messages"] += 1
        if self.counters["bad_messages"] <= 20:
            log.warning("dropped a bad message on %s: %s", key, exc)

    def sample(self, t: float) -> bool:
        """Take one sample if the data allow it; True if taken."""
        if self.cfg.udp_port is not None:
            self._take_copies()
        if not self._fresh or not self._seen.all():
            return False
        if np.any(t - self._t_state > self.cfg.stale_s):
            return False
        self._fresh = False
        a = self.clock.now()
        s = self.monitor.update(t, self.q, self.reactive)
        self._compute_ms.append((self.clock.now() - a) * 1000.0)
        self.monitor.series.clear()  # the window minima are what we keep
        if s.separation < self._win_sep:
            self._win_sep = s.separation
            self._win_sep_at = (self.q.copy(), self.reactive.copy())
        if s.clearance < self._win_clr:
            self._win_clr = s.clearance
            self._win_clr_at = (self.q.copy(), self.reactive.copy())
        self.counters["samples"] += 1
        if self.monitor.violations > self._violations_seen:
            self._violations_seen = self.monitor.violations
            sep_pair, d_sep = self.closest_robot_pair(self.q)
            clr_pair, d_clr = self.closest_static_pair(self.q, self.reactive)
            log.warning(
                "clearance violation #%d (required %.4f m): separation %.4f m (%s), clearance "
                "%.4f m (%s); q[deg] %s; reactive %s",
                self.monitor.violations,
                self.monitor.required,
                d_sep,
                sep_pair or "-",
                d_clr,
                clr_pair or "-",
                np.round(np.degrees(self.q), 1).tolist(),
                self.reactive.tolist(),
            )
        return True

    def closest_robot_pair(self, q: np.ndarray) -> tuple[str, float]:
        """``("r1:cap|r2:cap", distance)`` of the closest robot–robot capsule pair."""
        from multiflex_core.geometry import capsule_capsule

        robots = self.monitor.robots
        best, name = math.inf, ""
        for i in range(len(robots)):
            ai = np.flatnonzero(np.asarray(robots[i].capsule_active, dtype=bool))
            ci = robots[i].capsules(q[i][: robots[i].nq])
            for j in range(i + 1, len(robots)):
                aj = np.flatnonzero(np.asarray(robots[j].capsule_active, dtype=bool))
                cj = robots[j].capsules(q[j][: robots[j].nq])
                na, nb = ai.size, aj.size
                d, _, _ = capsule_capsule(
                    np.repeat(ci[ai, 0], nb, axis=0),
                    np.repeat(ci[ai, 1], nb, axis=0),
                    np.repeat(robots[i].capsule_radius[ai], nb),
                    np.tile(cj[aj, 0], (na, 1)),
                    np.tile(cj[aj, 1], (na, 1)),
                    np.tile(robots[j].capsule_radius[aj], na),
                )
                k = int(np.argmin(d))
                if d[k] < best:
                    best = float(d[k])
                    a, b = ai[k // nb], aj[k % nb]
                    name = (
                        f"{self.names[i]}:{robots[i].capsule_names[a]}|"
                        f"{self.names[j]}:{robots[j].capsule_names[b]}"
                    )
        return name, best

    def closest_static_pair(self, q: np.ndarray, reactive: np.ndarray) -> tuple[str, float]:
        """``("r1:cap|static", distance)`` of the closest counted robot–static pair."""
        from multiflex_core.geometry import capsule_box, capsule_capsule

        st = self.statics
        ns, nb = st.capsule_r.shape[0], st.box_half.shape[0]
        best, name = math.inf, ""
        for i, r in enumerate(self.monitor.robots):
            if not reactive[i] or ns + nb == 0:
                continue
            caps = r.capsules(q[i][: r.nq])
            rad = np.asarray(r.capsule_radius)
            nc = caps.shape[0]
            d = np.full((nc, ns + nb), math.inf)
            if ns:
                dd, _, _ = capsule_capsule(
                    np.repeat(caps[:, 0], ns, axis=0),
                    np.repeat(caps[:, 1], ns, axis=0),
                    np.repeat(rad, ns),
                    np.tile(st.capsule_a, (nc, 1)),
                    np.tile(st.capsule_b, (nc, 1)),
                    np.tile(st.capsule_r, nc),
                )
                d[:, :ns] = dd.reshape(nc, ns)
            if nb:
                dd, _, _ = capsule_box(
                    np.repeat(caps[:, 0], nb, axis=0),
                    np.repeat(caps[:, 1], nb, axis=0),
                    np.repeat(rad, nb),
                    np.tile(st.box_center, (nc, 1)),
                    np.tile(st.box_rot, (nc, 1, 1)),
                    np.tile(st.box_half, (nc, 1)),
                )
                d[:, ns:] = dd.reshape(nc, nb)
            ok = ~self._structural[i] & np.asarray(r.capsule_active, dtype=bool)[:, None]
            d[~ok] = math.inf
            k = int(np.argmin(d))
            if d.flat[k] < best:
                best = float(d.flat[k])
                c, o = divmod(k, ns + nb)
                name = f"{self.names[i]}:{r.capsule_names[c]}|{st.names[o]}"
        return name, best

    def window_message(self, t: float) -> m.MonitorMsg:
        """The MonitorMsg of the window that ends now (and start a new window)."""
        sep_pair = clr_pair = ""
        if self._win_sep_at is not None:
            sep_pair = self.closest_robot_pair(self._win_sep_at[0])[0]
        if self._win_clr_at is not None:
            clr_pair = self.closest_static_pair(*self._win_clr_at)[0]
        msg = m.MonitorMsg(
            t=t,
            min_separation_m=_opt(self._win_sep),
            min_clearance_m=_opt(self._win_clr),
            separation_pair=sep_pair[: m.MAX_ID_LEN],
            clearance_pair=clr_pair[: m.MAX_ID_LEN],
            violations=int(self.monitor.violations),
        )
        self._win_sep = math.inf
        self._win_clr = math.inf
        self._win_sep_at = self._win_clr_at = None
        return msg

    async def _sample_loop(self, pub: Any) -> None:
        dt = 1.0 / self.cfg.sample_hz
        pub_every = 1.0 / self.cfg.publish_hz
        t_next = self.clock.now()
        t_pub = t_next + pub_every
        while True:
            t_next += dt
            delay = t_next - self.clock.now()
            if delay < -dt:  # fell behind (a slow sample): skip, do not catch up
                t_next = self.clock.now()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))
            now = self.clock.now()
            try:
                self.sample(now)
            except Exception:  # a model error must not kill the monitor
                log.exception("monitor sample failed")
            if now >= t_pub:
                t_pub += pub_every
                if t_pub < now:
                    t_pub = now + pub_every
                try:
                    pub.put(self.window_message(now).encode())
                    self.counters["published"] += 1
                except Exception as exc:
                    log.warning("monitor publish: %s", exc)

    async def _telemetry_loop(self) -> None:
        key = keys.telemetry(self.cell.name, self.cfg.name)
        while True:
            await asyncio.sleep(self.cfg.telemetry_period_s)
            c = self._compute_ms
            stats = {
                "sample_ms_p50": round(float(np.median(np.fromiter(c, float))) if c else 0.0, 3),
                "sample_ms_max": round(max(c, default=0.0), 3),
                "sample_hz": self.cfg.sample_hz,
            }
            mon = self.monitor
            if math.isfinite(mon.min_separation):
                stats["min_separation_m"] = round(mon.min_separation, 5)
            if math.isfinite(mon.min_clearance):
                stats["min_clearance_m"] = round(mon.min_clearance, 5)
            counters = dict(self.counters)
            counters["violations"] = int(mon.violations)
            counters["separation_violations"] = int(mon.separation_violations)
            counters["clearance_violations"] = int(mon.clearance_violations)
            try:
                self.bridge.put(
                    key, m.Telemetry(self.cfg.name, self.clock.now(), stats, counters).encode()
                )
            except Exception as exc:
                log.warning("telemetry: %s", exc)


class _StateCopies(asyncio.DatagramProtocol):
    """The monitor's UDP endpoint: hands every datagram to the monitor, stamped on arrival."""

    def __init__(self, monitor: CellMonitor) -> None:
        self.monitor = monitor

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.monitor.on_datagram(data, addr, self.monitor.clock.now())

    def error_received(self, exc: Exception) -> None:  # pragma: no cover - ICMP on loopback
        log.debug("monitor socket: %s", exc)


def _opt(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _fmt(x: float) -> str:
    return f"{x:.4f}" if math.isfinite(x) else "n/a"


# ----------------------------------------------------------------------------- process


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.monitor",
        description="independent cell monitor: clearance from the controllers' measured states",
    )
    p.add_argument("--cell", type=Path, required=True, help="cell TOML")
    p.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="Zenoh JSON5 (default: deploy/zenoh/peer.json5)",
    )
    p.add_argument("--name", default="monitor", help="process name (liveliness token)")
    p.add_argument(
        "--udp-port",
        type=int,
        default=None,
        help="UDP port on 127.0.0.1 for the controllers' state copies (default: the cell's "
        "[monitor] port; -1: none, take the states the RT process relays)",
    )
    p.add_argument(
        "--sample-hz",
        type=float,
        default=None,
        help="sampling rate (default: cell [monitor] or 50)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=5,
        help="raise the process's nice value (the monitor yields the shared core to the "
        "controllers and the RT process's I/O threads; 0: unchanged)",
    )
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p


async def _main(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from multiflex_core.cell import load_cell
    from services.common.bridge import Bridge

    cell = load_cell(args.cell)
    cfg = MonitorConfig.from_cell(cell, args.name)
    if args.sample_hz is not None:
        if not args.sample_hz > 0:
            raise ValueError(f"--sample-hz must be > 0, got {args.sample_hz}")
        cfg = replace(cfg, sample_hz=args.sample_hz)
    if args.udp_port is not None:
        if not -1 <= args.udp_port <= 65535:
            raise ValueError(f"--udp-port must be a port number (or -1), got {args.udp_port}")
        cfg = replace(cfg, udp_port=None if args.udp_port < 0 else args.udp_port)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGINT, stop.set)
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    async with Bridge.open(args.zenoh_config) as bridge:
        mon = CellMonitor(cell, bridge, MonotonicClock(), cfg)
        await mon.run(stop)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose == 0 else logging.DEBUG,
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    from multiflex_core.errors import MultiflexError

    if args.nice > 0:
        try:
            os.nice(args.nice)
        except OSError as exc:
            log.warning("cannot change the nice value: %s", exc)
    try:
        return asyncio.run(_main(args))
    except (MultiflexError, FileNotFoundError, ValueError) as exc:
        log.error("configuration error: %s", exc)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
