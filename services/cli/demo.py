"""``multiflex demo CELL.toml JOB.toml``: the whole stack end to end, then a clean stop.

1. writes a copy of the cell with free UDP ports for the controllers (``--free-ports``,
   the default; the roadmap cache does not depend on ports) into a fresh run directory;
2. starts the supervisor (``multiflex up … --port 0``: a free Zenoh hub port) as a
   child in its own process group;
3. waits until the supervisor reports every process ready and the planner's liveliness
   token is visible;
4. submits the job over Zenoh and follows it (task transitions on stderr);
5. prints the summary (JSON on stdout, as ``multiflex submit --wait``);
6. stops the stack: SIGTERM to the supervisor's process group → its ordered shutdown →
   wait; SIGKILL to that group (and to any child group it left) only after
   ``--stop-timeout``. Only processes this command started are signalled, by PID /
   process group.

Exit status: 0 the job succeeded and every process stopped cleanly; 1 the job failed or
the shutdown was not clean; 2 bad arguments; 3 the stack did not start / timeout; 130
interrupted.
"""

from __future__ import annotations

import argparse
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

REPO = Path(__file__).resolve().parents[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cell", type=Path, help="cell TOML (deploy/cells/deburr.toml)")
    parser.add_argument("job", type=Path, help="job TOML (deploy/jobs/deburr_6.toml)")
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="run directory (default: a new .multiflex/demo-<time>)",
    )
    parser.add_argument(
        "--manifest",
        type=Path,
        default=None,
        help="process manifest (default: deploy/manifest.toml)",
    )
    parser.add_argument("--period-ms", type=float, default=None, help="local-planner period [ms]")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="VAR=VALUE",
        help="override a manifest [vars] entry (passed to `multiflex up`; repeatable)",
    )
    parser.add_argument(
        "--no-free-ports",
        dest="free_ports",
        action="store_false",
        help="use the cell's UDP ports as they are",
    )
    parser.add_argument(
        "--startup-timeout",
        type=float,
        default=1200.0,
        help="wait this long for the stack [s] (a first roadmap build is slow)",
    )
    parser.add_argument(
        "--timeout", type=float, default=1800.0, help="wait this long for the job [s]"
    )
    parser.add_argument(
        "--stop-timeout", type=float, default=90.0, help="SIGKILL after this long [s]"
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the summary JSON here")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


# ----------------------------------------------------------------------------- helpers


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cell_with_free_ports(src: Path, dst: Path) -> Path:
    """Copy a cell file with free UDP ports and absolute description paths.

    The copy describes the same cell (same name, robots, statics, stations; the roadmap
    cache key depends on geometry only), it only moves the controllers to free ports.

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

    text = re.sub(r"(?m)^(\s*(?:udp_)?port\s*=\s*)\d+", port, text)  # [robots.controller] port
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


def _events(path: Path) -> list[dict[str, Any]]:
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
            evs = _events(self.run_dir / "events.jsonl")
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
        for e in _events(self.run_dir / "events.jsonl"):
            if e.get("event") in ("exit", "stopped") and "name" in e:
                final[e["name"]] = e.get("status")
        return [f"{n}: {s}" for n, s in sorted(final.items()) if s not in (0, None)]

    def log_tail(self, name: str, lines: int = 15) -> str:
        p = self.run_dir / "logs" / f"{name}.log"
        try:
            return "\n".join(p.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def _diagnose(stack: Stack) -> None:
    doc = stack.control() or {}
    for name, c in sorted(doc.get("children", {}).items()):
        if c.get("state") not in ("ready", "exited"):
            print(f"--- {name} ({c.get('state')}), last lines of its log:", file=sys.stderr)
            print(stack.log_tail(name), file=sys.stderr)
    tail = ""
    try:
        tail = "\n".join(
            (stack.run_dir / "demo-supervisor.out").read_text(errors="replace").splitlines()[-10:]
        )
    except OSError:
        pass
    if tail:
        print(f"--- supervisor output:\n{tail}", file=sys.stderr)


# ----------------------------------------------------------------------------- command


def run(args: argparse.Namespace) -> int:
    import asyncio

    from services.cli.submit import (
        EXIT_OK,
        EXIT_REJECTED,
        EXIT_UNREACHABLE,
        load_spec,
        submit_and_follow,
        wait_for_service,
        wait_planner_ready,
    )

    def say(line: str) -> None:
        if not args.quiet:
            print(f"demo: {line}", file=sys.stderr, flush=True)

    try:
        spec = load_spec(args.job)
        from deploy.supervisor import read_cell

        cell_name, _ = read_cell(args.cell)
    except Exception as exc:
        print(f"multiflex demo: {exc}", file=sys.stderr)
        return EXIT_REJECTED
    run_dir = args.run_dir or (
        Path(".multiflex") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    )
    run_dir = run_dir.resolve()
    cell = args.cell
    if args.free_ports:
        try:
            cell = cell_with_free_ports(args.cell, run_dir / "cell.toml")
        except Exception as exc:
            print(f"multiflex demo: {exc}", file=sys.stderr)
            return EXIT_REJECTED
    stack = Stack(
        cell,
        run_dir,
        manifest=args.manifest,
        period_ms=args.period_ms,
        say=say,
        var_overrides=args.set,
    )
    code = EXIT_UNREACHABLE
    try:
        stack.start()
        ok, why = stack.wait_ready(args.startup_timeout)
        if not ok:
            print(f"multiflex demo: {why}", file=sys.stderr)
            _diagnose(stack)
            return EXIT_UNREACHABLE
        say("all processes ready; submitting the job")

        async def go() -> int:
            from services.common.bridge import Bridge

            async with Bridge.open(run_dir / "zenoh.json5") as bridge:
                if not await wait_for_service(bridge, cell_name, "planner", 30.0):
                    print(
                        "multiflex demo: the planner's liveliness token is not visible",
                        file=sys.stderr,
                    )
                    return EXIT_UNREACHABLE
                # submit once the roadmaps are loaded, so the latency figure is the planner's,
                # not the start-up's (a job submitted earlier is queued, not refused)
                if not await wait_planner_ready(bridge, cell_name, "planner", args.startup_timeout):
                    say("the planner did not report ready; submitting anyway (the job queues)")
                return await submit_and_follow(
                    bridge,
                    cell_name,
                    spec,
                    client_id="multiflex-demo",
                    wait=True,
                    timeout_s=args.timeout,
                    quiet=args.quiet,
                    out=args.out,
                )

        code = asyncio.run(go())
    except KeyboardInterrupt:
        code = 130
    finally:
        say("stopping the stack")
        status = stack.stop(args.stop_timeout)
        bad = stack.unclean_exits()
        say(
            f"supervisor exit status {status}"
            + (f"; unclean exits: {', '.join(bad)}" if bad else "; all processes exited cleanly")
        )
        if code == EXIT_OK and (status != 0 or bad):
            code = 1
    return code
