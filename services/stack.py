"""A supervised stack started by this process, and the cell copy it runs on.

:class:`Stack` starts ``multiflex up CELL --port 0`` (a free Zenoh hub port) as a child
in its own session / process group, waits until the supervisor reports every process
ready, and stops it (SIGTERM to the group → the supervisor's ordered shutdown → wait;
SIGKILL only after a timeout, and to any child group it left). Only processes this
object started are signalled, by PID / process group.
:func:`cell_with_free_ports` copies a cell onto free UDP ports (so a stack can run beside
another); :func:`read_events` reads the supervisor's ``events.jsonl``.

Used by ``multiflex demo``, the soak and the integration tests. It talks to the
supervisor only through its command line and run directory (``supervisor.json``,
``events.jsonl``, ``logs/``), never by importing it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path
from typing import Any

__all__ = ["Stack", "cell_with_free_ports", "free_udp_port", "read_events"]

REPO = Path(__file__).resolve().parents[1]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cell_with_free_ports(src: Path, dst: Path) -> Path:
    """Copy a cell file with free UDP ports and absolute description paths.

    The copy describes the same cell (same name, robots, statics, stations; the roadmap
    cache key depends on geometry only), it only moves the controllers and the cell
    monitor to free ports: every ``udp_port = N`` / ``port = N`` line gets a distinct
    free port (the cell's ports are all UDP ports on 127.0.0.1).

    Raises:
        ValueError: the copy does not load or differs in more than the ports.
    """
    from multiflex_core.cell import load_cell

    text = src.read_text()
    base = src.resolve().parent
    text = re.sub(
        r'(?m)^(\s*description\s*=\s*")([^"]+)(")',
        lambda mt: mt.group(1) + str((base / mt.group(2)).resolve()) + mt.group(3),
        text,
    )
    used: set[int] = set()

    def port(mt: re.Match[str]) -> str:
        p = free_udp_port()
        while p in used:
            p = free_udp_port()
        used.add(p)
        return mt.group(1) + str(p)

    text = re.sub(r"(?m)^(\s*(?:udp_port|port)\s*=\s*)\d+", port, text)
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(text)
    a, b = load_cell(src), load_cell(dst)
    if a.name != b.name or a.robot_names != b.robot_names or a.station_names != b.station_names:
        raise ValueError(f"the copy {dst} of {src} does not describe the same cell")
    return dst


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def read_events(path: Path) -> list[dict[str, Any]]:
    out = []
    try:
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
    except OSError:
        pass
    return out


class Stack:
    """A supervisor started by this process (its own session / process group)."""

    def __init__(
        self,
        cell: Path,
        run_dir: Path,
        *,
        manifest: Path | None = None,
        period_ms: float | None = None,
        say: Any = None,
        var_overrides: list[str] | None = None,
    ) -> None:
        self.cell = cell
        self.run_dir = run_dir
        self.manifest = manifest
        self.period_ms = period_ms
        self.var_overrides = list(var_overrides or [])
        self.say = say or (lambda line: None)
        self.proc: subprocess.Popen[bytes] | None = None
        self.child_pids: set[int] = set()
        self.exit_status: int | None = None

    def start(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        argv = [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            str(self.cell),
            "--run-dir",
            str(self.run_dir),
            "--port",
            "0",
        ]
        if self.manifest is not None:
            argv += ["--manifest", str(self.manifest)]
        if self.period_ms is not None:
            argv += ["--period-ms", f"{self.period_ms:g}"]
        for item in self.var_overrides:
            argv += ["--set", item]
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(
                p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p
            ),
        }
        out = open(self.run_dir / "demo-supervisor.out", "ab")  # noqa: SIM115 - handed to the child
        try:
            self.proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )
        finally:
            out.close()
        self.say(f"supervisor started (pid {self.proc.pid}), run dir {self.run_dir}")

    def control(self) -> dict[str, Any] | None:
        doc = _read_json(self.run_dir / "supervisor.json")
        if doc is not None:
            for c in doc.get("children", {}).values():
                if isinstance(c.get("pid"), int):
                    self.child_pids.add(c["pid"])
        return doc

    def wait_ready(self, timeout_s: float) -> tuple[bool, str]:
        """Until the supervisor logs ``all_ready`` (or fails / exits / times out)."""
        assert self.proc is not None
        t0 = time.monotonic()
        last_note = ""
        for _ in range(int(timeout_s / 0.2) + 2):
            if time.monotonic() - t0 > timeout_s:
                return False, f"the stack was not ready after {timeout_s:g} s"
            rc = self.proc.poll()
            evs = read_events(self.run_dir / "events.jsonl")
            self.control()
            for e in evs:
                if e.get("event") == "all_ready":
                    return True, ""
                if e.get("event") in ("startup_failed", "supervisor_error"):
                    return False, f"start-up failed: {e.get('reason') or e.get('error')}"
            if rc is not None:
                return False, f"the supervisor exited during start-up (status {rc})"
            ready = list(dict.fromkeys(e["name"] for e in evs if e.get("event") == "ready"))
            starting = list(
                dict.fromkeys(
                    e["name"] for e in evs if e.get("event") == "start" and e["name"] not in ready
                )
            )
            restarts = sum(1 for e in evs if e.get("event") == "start") - len(ready) - len(starting)
            note = f"ready: {', '.join(ready) or '-'}; starting: {', '.join(starting) or '-'}"
            if restarts > 0:
                note += f"; restarts: {restarts}"
            if note != last_note:
                self.say(f"[{time.monotonic() - t0:6.1f} s] {note}")
                last_note = note
            time.sleep(0.2)
        return False, "start-up loop bound reached"

    def stop(self, timeout_s: float) -> int | None:
        """SIGTERM the supervisor's group, wait, SIGKILL; returns its exit status."""
        if self.proc is None:
            return None
        self.control()
        if self.proc.poll() is None:
            _killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.say(f"supervisor still running {timeout_s:g} s after SIGTERM: SIGKILL")
                _killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10.0)
        self.exit_status = self.proc.returncode
        # anything the supervisor started and left behind (it should leave nothing)
        for pid in sorted(self.child_pids):
            if _alive(pid):
                self.say(f"process {pid} outlived the supervisor: SIGKILL to its group")
                _killpg(pid, signal.SIGKILL)
        return self.exit_status

    def unclean_exits(self) -> list[str]:
        """Children whose final exit status was not 0 (from the supervisor's event log)."""
        final: dict[str, Any] = {}
        for e in read_events(self.run_dir / "events.jsonl"):
            if e.get("event") in ("exit", "stopped") and "name" in e:
                final[e["name"]] = e.get("status")
        return [f"{n}: {s}" for n, s in sorted(final.items()) if s not in (0, None)]

    def log_tail(self, name: str, lines: int = 15) -> str:
        p = self.run_dir / "logs" / f"{name}.log"
        try:
            return "\n".join(p.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""
