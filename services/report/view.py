"""The live 3D view: a scene model fed by multiflex messages and a small loopback web server.

Data flow::

    Zenoh samples (or a recording being replayed)      ── offer(key, payload) ──►  inbox (deque)
    scene thread, every 1/rate_hz s:  drain inbox → decode → robot joints, plans, labels
                                      → frame JSON (capsules in world, path, label)  ──► SSE "frame"
    voxel thread, when a plan changed: reserved voxels of that robot          ──► SSE "voxels"
    HTTP (stdlib ThreadingHTTPServer on 127.0.0.1):  /  /scene.json  /frame.json  /events

The page (:mod:`.view_page`) draws everything itself on a ``<canvas>``; nothing is
downloaded at run time.

Reserved voxels are derived from each robot's current plan by the Motion Coordinator's
rule (DESIGN.md, "Sub-task semantics"), with the coordinator's rasterizer and inflation
(:func:`multiflex_core.global_planner.swept_fn`, ``inflate_m / 2``): RM — the goal-pose
occupancy; NRM — the swept volume of the path; NMA — the current-pose occupancy; Idle
and a robot in Wait — none. (The planner does not publish its reservations; a
reservation held across a bundle shows as the bundle's current sub-task's.)

Labels: ``<robot>: <task> · <sub-task type> [· Wait]``; task and type from the latest
plan, Wait from the robot's state (``RobotStateMsg.waiting``) or the planner's
telemetry (``robot.<r>.waiting``).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections import deque
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from multiflex_core.errors import ProtocolError
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m

from .plots import robot_colour
from .view_page import PAGE

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.cell import CellConfig

log = logging.getLogger(__name__)

__all__ = ["ViewModel", "ViewServer"]

MAX_PATH_POINTS = 120
MAX_VOXELS = 6000
MAX_CLIENTS = 16


def _dark(hex_colour: str, f: float) -> str:
    n = int(hex_colour[1:], 16)
    r, g, b = (n >> 16) & 255, (n >> 8) & 255, n & 255
    return f"#{int(r * f):02x}{int(g * f):02x}{int(b * f):02x}"


def _rgba(hex_colour: str, a: float) -> str:
    n = int(hex_colour[1:], 16)
    return f"rgba({(n >> 16) & 255},{(n >> 8) & 255},{n & 255},{a})"


@dataclass(slots=True)
class _Robot:
    name: str
    model: Any
    q: NDArray[np.float64]
    have_state: bool = False
    waiting_state: bool = False
    waiting_tel: bool = False
    status: str = ""
    plan_seq: int = 0
    task: str = ""
    subtask: str = ""
    holding: bool = False
    plan_path: NDArray[np.float64] | None = None
    tool_path: list[list[float]] = field(default_factory=list)
    voxels_dirty: bool = False
    voxels: list[list[float]] = field(default_factory=list)

    @property
    def waiting(self) -> bool:
        return self.waiting_state or self.waiting_tel


class ViewModel:
    """What the page shows, built from multiflex messages (thread-safe ``offer``).

    Args:
        cell: the cell (geometry, robots, grid).
        source: shown on the page (``"live"``, ``"replay of …"``).
    """

    def __init__(self, cell: CellConfig, source: str = "live") -> None:
        from multiflex_core.local_planner import LocalPlannerConfig

        self.cell = cell
        self.cell_name = cell.name
        self.source = source
        self.names = tuple(cell.robot_names)
        self.robots = {
            n: _Robot(
                n, cell.build_robot(n), np.asarray(cell.robot(n).home_q(), dtype=float).copy()
            )
            for n in self.names
        }
        self.statics = cell.build_statics()
        self.grid = cell.grid()
        lp = LocalPlannerConfig.from_mapping(dict(cell.local_planner))
        self.inflate_half = 0.5 * float(cell.planner.get("inflate_m", lp.d_eq + 0.01))
        self._inbox: deque[tuple[str, bytes]] = deque(maxlen=100_000)
        self.cond = threading.Condition()
        self.frame_json = b""
        self.frame_version = 0
        self.voxel_json = b"{}"
        self.voxel_version = 0
        self.t = 0.0
        self.job = ""
        self.job_state = ""
        self.progress = 0.0
        self.min_separation: float | None = None
        self.received = 0
        self.undecodable = 0
        self._swept: Any = None
        self._vox_lock = threading.Lock()
        self._scene_json = json.dumps(self._scene()).encode()

    # ---- input (any thread)
    def offer(self, key: str, payload: bytes) -> None:
        """Hand a sample over (Zenoh callback / replay thread): append only."""
        self._inbox.append((key, payload))

    # ---- static scene
    def _scene(self) -> dict[str, Any]:
        st = self.statics
        boxes = [
            {"name": st.names[len(st.capsule_r) + i], "center": st.box_center[i].tolist(),
             "rot": st.box_rot[i].tolist(), "half": st.box_half[i].tolist()}
            for i in range(st.box_half.shape[0])
        ]  # fmt: skip
        caps = [
            {
                "name": st.names[i],
                "a": st.capsule_a[i].tolist(),
                "b": st.capsule_b[i].tolist(),
                "r": float(st.capsule_r[i]),
            }
            for i in range(st.capsule_r.shape[0])
        ]
        g = self.grid
        lo = [float(v) for v in g.origin]
        hi = [float(o + s * g.resolution) for o, s in zip(g.origin, g.shape, strict=True)]
        robots = []
        for i, n in enumerate(self.names):
            c = robot_colour(i)
            robots.append({
                "name": n, "colour": c, "edge_colour": _dark(c, 0.55), "path_colour": _dark(c, 0.6),
                "voxel_colour": _rgba(c, 0.16),
            })  # fmt: skip
        return {
            "cell": self.cell_name,
            "source": self.source,
            "boxes": boxes,
            "capsules": caps,
            "robots": robots,
            "bounds": {"lo": lo, "hi": hi},
            "target": self._target(),
            "voxel_size": float(g.resolution),
        }

    def _target(self) -> list[float]:
        """Where the camera looks: the middle of the robot bases, 0.25 m up."""
        bases = np.array([self.cell.robot(n).base_xyz for n in self.names], dtype=float).reshape(
            -1, 3
        )
        c = bases.mean(axis=0) if bases.size else np.zeros(3)
        return [round(float(c[0]), 3), round(float(c[1]), 3), round(float(c[2]) + 0.25, 3)]

    def scene_json(self) -> bytes:
        return self._scene_json

    # ---- messages
    def _apply(self, key: str, payload: bytes) -> None:
        try:
            pk = keys.parse_key(key)
            msg = m.decode(payload, allow_unknown=True)
        except ProtocolError:
            self.undecodable += 1
            return
        if pk.cell != self.cell_name:
            return
        self.received += 1
        if isinstance(msg, m.RobotStateMsg):
            r = self.robots.get(msg.robot)
            if r is not None:
                r.q = np.array(msg.q, dtype=float)
                r.have_state = True
                r.waiting_state = bool(msg.waiting)
                r.status = msg.status.value
                self.t = float(msg.t)
        elif isinstance(msg, m.PlanMsg):
            r = self.robots.get(msg.robot)
            if r is not None:
                r.plan_seq = int(msg.seq)
                r.task = msg.task_id
                r.subtask = msg.subtask.value
                r.holding = bool(msg.holding)
                r.plan_path = np.array(msg.path, dtype=float)
                r.tool_path = self._tool_path(r, r.plan_path)
                r.voxels_dirty = True
        elif isinstance(msg, m.RobotEvent):
            r = self.robots.get(msg.robot)
            if (
                r is not None
                and msg.kind is m.EventKind.SUBTASK_DONE
                and msg.plan_seq == r.plan_seq
            ):
                r.tool_path = []
        elif isinstance(msg, m.Telemetry):
            if msg.service.startswith("planner"):
                for n, r in self.robots.items():
                    v = msg.counters.get(f"robot.{n}.waiting")
                    if v is not None:
                        was = r.waiting_tel
                        r.waiting_tel = bool(v)
                        if was != r.waiting_tel:
                            r.voxels_dirty = True
        elif isinstance(msg, m.JobStatus):
            self.job = msg.job_id
            self.job_state = msg.state.value
            self.progress = float(msg.progress)
        elif isinstance(msg, m.MonitorMsg):
            if msg.min_separation_m is not None:
                self.min_separation = float(msg.min_separation_m)

    def _tool_path(self, r: _Robot, path: NDArray[np.float64]) -> list[list[float]]:
        if path.shape[0] < 2:
            return []
        idx = np.unique(
            np.linspace(0, path.shape[0] - 1, min(MAX_PATH_POINTS, path.shape[0]))
            .round()
            .astype(int)
        )
        out = []
        for k in idx:
            T = r.model.tool_pose(path[k])
            out.append([round(float(v), 4) for v in T[:3, 3]])
        return out

    # ---- frames
    def step(self) -> bool:
        """Apply what arrived and publish a new frame; returns whether voxels need work."""
        n = 0
        inbox = self._inbox
        while inbox and n < 50_000:
            key, payload = inbox.popleft()
            self._apply(key, payload)
            n += 1
        frame = self._frame()
        with self.cond:
            self.frame_json = frame
            self.frame_version += 1
            self.cond.notify_all()
        return any(r.voxels_dirty for r in self.robots.values())

    def _frame(self) -> bytes:
        robots: dict[str, Any] = {}
        for r in self.robots.values():
            model = r.model
            if bool(getattr(model, "holding", False)) != r.holding:
                with self._vox_lock:  # the voxel thread uses the same model
                    try:
                        model.set_holding(r.holding)
                    except Exception:
                        pass
            caps = model.capsules(r.q)
            active = np.asarray(model.capsule_active, dtype=bool)
            rad = np.asarray(model.capsule_radius, dtype=float)
            rows = []
            top = -math.inf
            for i in range(caps.shape[0]):
                if not active[i]:
                    continue
                a, b = caps[i, 0], caps[i, 1]
                rows.append([round(float(v), 4) for v in (*a, *b)] + [round(float(rad[i]), 4)])
                top = max(top, float(a[2]), float(b[2]))
            ix = int(np.argmax(caps[:, :, 2].max(axis=1)))
            top_pt = caps[ix, 0] if caps[ix, 0, 2] >= caps[ix, 1, 2] else caps[ix, 1]
            label = f"{r.name}: {r.task or '—'} · {r.subtask or '—'}" + (
                " · Wait" if r.waiting else ""
            )
            robots[r.name] = {
                "caps": rows,
                "top": [
                    round(float(top_pt[0]), 4),
                    round(float(top_pt[1]), 4),
                    round(top + 0.06, 4),
                ],
                "path": r.tool_path,
                "label": label,
                "waiting": r.waiting,
                "task": r.task,
                "subtask": r.subtask,
                "have_state": r.have_state,
            }
        info = f"job {self.job or '—'} {self.job_state} {100.0 * self.progress:.0f} %"
        if self.min_separation is not None:
            info += f"   min separation {1000.0 * self.min_separation:.0f} mm"
        return json.dumps(
            {"t": round(self.t, 3), "robots": robots, "info": info, "received": self.received}
        ).encode()

    def update_voxels(self) -> None:
        """Recompute the reserved voxels of robots whose plan / wait state changed."""
        from multiflex_core.global_planner import swept_fn

        with self._vox_lock:
            if self._swept is None:
                self._swept = swept_fn(self.grid)
            changed = False
            for r in self.robots.values():
                if not r.voxels_dirty:
                    continue
                r.voxels_dirty = False
                path = r.plan_path
                vox: list[list[float]] = []
                if path is not None and not r.waiting and r.subtask in ("RM", "NRM", "NMA"):
                    if r.subtask == "RM":
                        p = path[-1:]
                    elif r.subtask == "NMA":
                        p = path[:1]
                    else:
                        p = path
                    try:
                        idx = np.asarray(self._swept(r.model, p, self.inflate_half), dtype=np.int64)
                        if idx.size > MAX_VOXELS:
                            idx = idx[:: int(math.ceil(idx.size / MAX_VOXELS))]
                        c = self.grid.centers(idx) if idx.size else np.zeros((0, 3))
                        vox = np.round(c, 3).tolist()
                    except Exception as exc:  # a bad path must not stop the view
                        log.warning("voxels of %s: %r", r.name, exc)
                r.voxels = vox
                changed = True
            if changed:
                data = json.dumps({r.name: r.voxels for r in self.robots.values()}).encode()
                with self.cond:
                    self.voxel_json = data
                    self.voxel_version += 1
                    self.cond.notify_all()


class ViewServer:
    """The scene threads and the HTTP server of one view (127.0.0.1 only).

    Args:
        model: the scene model.
        port: TCP port on 127.0.0.1 (0: any free one; see :attr:`port`).
        rate_hz: frames per second.
    """

    def __init__(self, model: ViewModel, port: int = 0, rate_hz: float = 20.0) -> None:
        self.model = model
        self.rate_hz = float(rate_hz)
        self.stopping = threading.Event()
        self._clients = threading.BoundedSemaphore(MAX_CLIENTS)
        self._vox_wake = threading.Event()
        handler = _make_handler(self)
        self.httpd = ThreadingHTTPServer(("127.0.0.1", int(port)), handler)
        self.httpd.daemon_threads = True
        self.port = int(self.httpd.server_address[1])
        self._threads: list[threading.Thread] = []

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    def start(self) -> None:
        for target, name in (
            (self._scene_loop, "view-scene"),
            (self._voxel_loop, "view-voxels"),
            (self.httpd.serve_forever, "view-http"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def _scene_loop(self) -> None:
        from multiflex_core.clock import MonotonicClock

        clock = MonotonicClock()
        period = 1.0 / max(1.0, self.rate_hz)
        t_next = clock.now()
        while not self.stopping.is_set():
            try:
                if self.model.step():
                    self._vox_wake.set()
            except Exception as exc:  # keep serving
                log.warning("view frame failed: %r", exc)
            t_next += period
            now = clock.now()
            if t_next < now:
                t_next = now
            self.stopping.wait(max(0.0, t_next - now))

    def _voxel_loop(self) -> None:
        while not self.stopping.is_set():
            if self._vox_wake.wait(0.5):
                self._vox_wake.clear()
                try:
                    self.model.update_voxels()
                except Exception as exc:
                    log.warning("view voxels failed: %r", exc)

    def stop(self, timeout_s: float = 3.0) -> None:
        self.stopping.set()
        with self.model.cond:
            self.model.cond.notify_all()
        self.httpd.shutdown()
        self.httpd.server_close()
        for t in self._threads:
            t.join(timeout_s)


def _make_handler(server: ViewServer) -> type[BaseHTTPRequestHandler]:
    model = server.model

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, fmt: str, *args: Any) -> None:
            log.debug("http: " + fmt, *args)

        def _send(self, code: int, ctype: str, body: bytes) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:  # noqa: N802 (http.server API)
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._send(200, "text/html; charset=utf-8", PAGE.encode())
            elif path == "/scene.json":
                self._send(200, "application/json", model.scene_json())
            elif path == "/frame.json":
                self._send(200, "application/json", model.frame_json or b"{}")
            elif path == "/voxels.json":
                self._send(200, "application/json", model.voxel_json)
            elif path == "/events":
                self._events()
            else:
                self._send(404, "text/plain", b"not found\n")

        def _events(self) -> None:
            if not server._clients.acquire(blocking=False):
                self._send(503, "text/plain", b"too many viewers\n")
                return
            try:
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.send_header("Connection", "close")
                self.end_headers()
                self.close_connection = True
                last_f, last_v = -1, -1
                while not server.stopping.is_set():

                    def changed(lf: int = last_f, lv: int = last_v) -> bool:
                        return (
                            model.frame_version != lf
                            or model.voxel_version != lv
                            or server.stopping.is_set()
                        )

                    with model.cond:
                        model.cond.wait_for(changed, timeout=1.0)
                        fv, frame = model.frame_version, model.frame_json
                        vv, vox = model.voxel_version, model.voxel_json
                    out = b""
                    if vv != last_v:
                        out += b"event: voxels\ndata: " + vox + b"\n\n"
                        last_v = vv
                    if fv != last_f and frame:
                        out += b"event: frame\ndata: " + frame + b"\n\n"
                        last_f = fv
                    if not out:
                        out = b": keepalive\n\n"
                    self.wfile.write(out)
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                pass
            finally:
                server._clients.release()

    return Handler
