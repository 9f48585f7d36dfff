"""The process supervisor with tiny dummy children on loopback.

Start order and readiness via Zenoh liveliness, crash → restart with exponential
backoff → give up, liveliness loss → restart, ordered shutdown (SIGTERM → SIGKILL)
with every exit status logged, ``multiflex down``, and no orphans (checked by PID,
including a grandchild and after ``kill -9`` of the supervisor).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from deploy import supervisor as sv
from multiflex_core.errors import ConfigError

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]

GOOD = textwrap.dedent(
    """
    import signal, sys, threading
    from services.common import bridge as br
    from multiflex_core.protocol import keys
    cfg, cell, name = sys.argv[1:4]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    s = br.open_session(cfg)
    tok = s.liveliness().declare_token(keys.alive(cell, name))
    print(name, "up", flush=True)
    # short waits: a process-directed signal may land on a Zenoh thread, and the
    # Python handler only runs when the main thread wakes up
    for _ in range(1200):
        if stop.wait(0.1):
            break
    print(name, "bye", flush=True)
    # bounded shutdown, as the services do: a session close that waits on peers which
    # vanished with the supervisor must not keep the process alive
    closer = threading.Thread(target=s.close, daemon=True)
    closer.start()
    closer.join(5.0)
    """
)

STUBBORN = textwrap.dedent(
    """
    import signal, subprocess, sys, time
    from services.common import bridge as br
    from multiflex_core.protocol import keys
    cfg, cell, name, pidfile = sys.argv[1:5]
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # must be SIGKILLed
    gc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    open(pidfile, "w").write(str(gc.pid))
    s = br.open_session(cfg)
    tok = s.liveliness().declare_token(keys.alive(cell, name))
    time.sleep(120)
    """
)

HANG = textwrap.dedent(
    """
    import sys, time
    from services.common import bridge as br
    from multiflex_core.protocol import keys
    cfg, cell, name = sys.argv[1:4]
    s = br.open_session(cfg)
    tok = s.liveliness().declare_token(keys.alive(cell, name))
    time.sleep(0.8)
    tok.undeclare()          # still running, but no longer alive: looks hung
    time.sleep(120)
    """
)

CELL = textwrap.dedent(
    """
    [cell]
    name = "svt"
    [[robots]]
    name = "r1"
    [[robots]]
    name = "r2"
    """
)


@pytest.fixture
def scripts(tmp_path: Path) -> Path:
    for name, text in (("good.py", GOOD), ("stubborn.py", STUBBORN), ("hang.py", HANG)):
        (tmp_path / name).write_text(text)
    (tmp_path / "cell.toml").write_text(CELL)
    return tmp_path


def _zproc(script: str, extra: str = "") -> str:
    return (
        f'argv = ["{{python}}", "{script}", "{{zenoh_config}}", "{{cell_name}}", "{{name}}"{extra}]'
    )


def _start(d: Path, manifest: str) -> subprocess.Popen[bytes]:
    (d / "m.toml").write_text(manifest)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            str(d / "cell.toml"),
            "--manifest",
            str(d / "m.toml"),
            "--run-dir",
            str(d / "run"),
            "--port",
            "0",
        ],
        cwd=REPO,
        env=env,
        stdout=open(d / "up.out", "wb"),  # noqa: SIM115
        stderr=subprocess.STDOUT,
    )


def _events(d: Path) -> list[dict]:
    try:
        lines = (d / "run" / "events.jsonl").read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            pass  # a line being written
    return out


def _wait_for(d: Path, pred, timeout_s: float, sup: subprocess.Popen | None = None) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ev = _events(d)
        if pred(ev):
            return ev
        if sup is not None and sup.poll() is not None:
            break
        time.sleep(0.05)
    out = (d / "up.out").read_text() if (d / "up.out").exists() else ""
    raise AssertionError(f"condition not reached; supervisor output:\n{out[-4000:]}")


def _has(ev: list[dict], kind: str, **match) -> bool:
    return any(e["event"] == kind and all(e.get(k) == v for k, v in match.items()) for e in ev)


def _first(ev: list[dict], kind: str, **match) -> dict:
    for e in ev:
        if e["event"] == kind and all(e.get(k) == v for k, v in match.items()):
            return e
    raise AssertionError(f"no {kind} {match} event")


def _alive(pid: int) -> bool:
    """True if ``pid`` runs (a zombie counts as dead)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rfind(")") + 2] not in "ZX"


def _wait_dead(pids: list[int], timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        alive = [p for p in pids if _alive(p)]
        if not alive:
            return []
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


def _cleanup(sup: subprocess.Popen, d: Path) -> None:
    """Kill what this test started if an assertion left it running (by PID/group only)."""
    if sup.poll() is None:
        sup.kill()
        sup.wait(10)
    for e in _events(d):
        if e["event"] == "start" and _alive(e["pid"]):
            try:
                os.killpg(e["pid"], signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


# ------------------------------------------------------------------- manifest unit


VALUES = {
    "python": "/py",
    "cell": "/c.toml",
    "cell_name": "c",
    "zenoh_config": "/z.json5",
    "port": "7447",
    "run_dir": "/run",
}


def _manifest(tmp_path: Path, text: str, robots=("r1", "r2"), overrides=None) -> sv.Manifest:
    p = tmp_path / "m.toml"
    p.write_text(text)
    return sv.load_manifest(p, VALUES, robots, overrides)


def test_manifest_expansion_for_each_and_order(tmp_path: Path) -> None:
    m = _manifest(
        tmp_path,
        """
        [vars]
        period_ms = "4"
        [defaults]
        stop_timeout_s = 2
        [[process]]
        name = "planner"
        argv = ["{python}", "-m", "services.planner", "--name", "{name}", "--p", "{period_ms}", "{{lit}}"]
        order = 20
        [[process]]
        name = "emu_{robot}"
        for_each = "robot"
        argv = ["{python}", "-m", "controller_emu", "--robot", "{robot}", "--cell", "{cell}"]
        order = 10
        ready = "delay"
        env = { ZENOH = "{zenoh_config}" }
        """,
        overrides={"period_ms": "2"},
    )
    assert [p.name for p in m.processes] == ["emu_r1", "emu_r2", "planner"]
    assert m.processes[0].argv == (
        "/py",
        "-m",
        "controller_emu",
        "--robot",
        "r1",
        "--cell",
        "/c.toml",
    )
    assert m.processes[0].env == {"ZENOH": "/z.json5"}
    assert m.processes[2].argv[-3:] == ("--p", "2", "{lit}")
    assert m.processes[2].argv[4] == "planner"
    assert all(p.stop_timeout_s == 2.0 for p in m.processes)
    assert m.processes[2].ready == "liveliness"  # default


def test_backoff_is_exponential_and_capped() -> None:
    spec = sv.ProcessSpec(
        "x", ("true",), backoff_initial_s=0.5, backoff_factor=2.0, backoff_max_s=3.0
    )
    assert [spec.backoff_s(k) for k in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('[[process]]\nname = "a"\nargv = ["{nope}"]', "unknown placeholder"),
        (
            '[[process]]\nname = "a"\nargv = ["x"]\n[[process]]\nname = "a"\nargv = ["y"]',
            "duplicate",
        ),
        ('[[process]]\nname = "a/b"\nargv = ["x"]', "valid name"),
        ('[[process]]\nname = "a"\nargv = []', "non-empty"),
        ('[[process]]\nname = "a"\nargv = ["x"]\nready = "soon"', "not one of"),
        ('[[process]]\nname = "a"\nargv = ["x"]\nrestart = "sometimes"', "not one of"),
        ('[[process]]\nname = "a"\nargv = ["x"]\nstop_timeout_s = -1', ">= 0"),
        ('[[process]]\nname = "a"\nargv = ["x"]\nbogus = 1', "unknown key"),
        ('[[process]]\nname = "a_{robot}"\nargv = ["x"]\nfor_each = "tool"', "for_each"),
        ('[supervisor]\npdeathsig = "SIGNOPE"\n[[process]]\nname = "a"\nargv = ["x"]', "signal"),
        ("[vars]\nx = 1", "no \\[\\[process\\]\\]"),
        ("not toml [", "cannot read"),
    ],
)
def test_manifest_errors_name_the_problem(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _manifest(tmp_path, text)


def test_default_manifest_loads_for_the_deburr_cell() -> None:
    name, robots = sv.read_cell(REPO / "deploy" / "cells" / "deburr.toml")
    assert name == "deburr" and robots == ("r1", "r2")
    m = sv.load_manifest(sv.DEFAULT_MANIFEST, {**VALUES, "cell_name": name}, robots)
    names = [p.name for p in m.processes]
    assert names[0] == "roadmap" and names[-1] == "planner"
    assert {"emu_r1", "emu_r2", "local_planner"} <= set(names)


def test_down_with_nothing_running(tmp_path: Path) -> None:
    assert sv.stop_supervisor(tmp_path)[0] == 0
    (tmp_path / "supervisor.json").write_text(
        json.dumps({"pid": 2**22 + 7, "start_ticks": 1, "running": True})
    )
    status, msg = sv.stop_supervisor(tmp_path)
    assert status == 0 and "not running" in msg
    assert sv.read_control(tmp_path)["running"] is False


# --------------------------------------------------------------------- integration


def test_start_ready_restart_and_ordered_shutdown(scripts: Path) -> None:
    d = scripts
    gc_file = d / "grandchild.pid"
    manifest = f"""
[defaults]
stop_timeout_s = 3
ready_timeout_s = 15

[[process]]
name = "a"
{_zproc(d / "good.py")}
order = 1

[[process]]
name = "b_{{robot}}"
for_each = "robot"
{_zproc(d / "good.py")}
order = 2

[[process]]
name = "crash"
argv = ["{{python}}", "-c", "import time; time.sleep(0.2); raise SystemExit(3)"]
order = 3
ready = "delay"
ready_delay_s = 0.05
backoff_initial_s = 0.2
backoff_factor = 2.0
max_restarts = 3
critical = false

[[process]]
name = "stubborn"
{_zproc(d / "stubborn.py", f', "{gc_file}"')}
order = 4
stop_timeout_s = 0.5

[[process]]
name = "hang"
{_zproc(d / "hang.py")}
order = 5
liveliness_grace_s = 0.3
max_restarts = 1
backoff_initial_s = 0.1
critical = false
"""
    sup = _start(d, manifest)
    try:
        ev = _wait_for(
            d,
            lambda ev: (
                _has(ev, "all_ready")
                and _has(ev, "give_up", name="crash")
                and _has(ev, "give_up", name="hang")
            ),
            45,
            sup,
        )
        # ---- start order: each process starts only after the previous one is ready
        order = ["a", "b_r1", "b_r2", "crash", "stubborn", "hang"]
        for prev, nxt in zip(order, order[1:], strict=False):
            assert _first(ev, "start", name=nxt)["mono"] >= _first(ev, "ready", name=prev)["mono"]
        assert _first(ev, "ready", name="a")["how"] == "liveliness"

        # ---- crash: restarted with exponential backoff, then given up
        sched = [e for e in ev if e["event"] == "restart_scheduled" and e["name"] == "crash"]
        assert [e["delay_s"] for e in sched] == [0.2, 0.4, 0.8]
        starts = [e for e in ev if e["event"] == "start" and e["name"] == "crash"]
        exits = [e for e in ev if e["event"] == "exit" and e["name"] == "crash"]
        assert len(starts) == 4 and [e["status"] for e in exits] == [3, 3, 3, 3]
        gaps = [s["mono"] - x["mono"] for x, s in zip(exits, starts[1:], strict=False)]
        for gap, want in zip(gaps, [0.2, 0.4, 0.8], strict=True):
            assert want * 0.9 <= gap <= want + 2.0, gaps
        assert gaps[0] < gaps[1] < gaps[2]

        # ---- hang: liveliness lost while running -> killed and restarted
        assert _has(ev, "liveliness_lost", name="hang")
        assert len([e for e in ev if e["event"] == "start" and e["name"] == "hang"]) == 2

        ctl = sv.read_control(d / "run")
        assert ctl is not None and ctl["running"] and ctl["children"]["a"]["alive"]
        child_cfg = json.loads("\n".join((d / "run" / "zenoh.json5").read_text().splitlines()[1:]))
        assert child_cfg["scouting"]["multicast"]["enabled"] is False
        assert child_cfg["connect"]["endpoints"] == [f"tcp/127.0.0.1:{ctl['port']}"]
        grandchild = int(gc_file.read_text())
        assert _alive(grandchild)

        # ---- multiflex down: ordered shutdown
        from services.cli import down

        rc = down.run(argparse.Namespace(run_dir=d / "run", timeout=30.0, force=False))
        assert rc == 0
        assert sup.wait(10) == 0
    finally:
        _cleanup(sup, d)

    ev = _events(d)
    shutdown = [e["name"] for e in ev if e["event"] == "sigterm" and e.get("reason") == "shutdown"]
    assert shutdown == [
        "stubborn",
        "b_r2",
        "b_r1",
        "a",
    ]  # reverse start order (crash, hang gave up)
    assert _has(ev, "sigkill", name="stubborn")
    stopped = {e["name"]: e["status"] for e in ev if e["event"] == "stopped"}
    assert stopped == {"stubborn": -signal.SIGKILL, "b_r2": 0, "b_r1": 0, "a": 0}
    assert _first(ev, "supervisor_exit")["status"] == 0

    # ---- no orphans: every child and the grandchild are gone
    pids = [e["pid"] for e in ev if e["event"] == "start"] + [grandchild]
    assert _wait_dead(pids, 5) == []

    # ---- logs and control files
    log_a = (d / "run" / "logs" / "a.log").read_text()
    assert "a up" in log_a and "a bye" in log_a and "exit status 0" in log_a
    assert (d / "run" / "logs" / "crash.log").read_text().count("exit status 3") == 4
    assert not (d / "run" / "supervisor.pid").exists()
    assert sv.read_control(d / "run")["running"] is False
    assert sv.stop_supervisor(d / "run")[0] == 0  # down again: nothing to do


def test_kill_9_of_the_supervisor_leaves_no_orphans(scripts: Path) -> None:
    d = scripts
    manifest = f"""
[[process]]
name = "a"
{_zproc(d / "good.py")}
[[process]]
name = "b"
{_zproc(d / "good.py")}
"""
    sup = _start(d, manifest)
    try:
        ev = _wait_for(d, lambda ev: _has(ev, "all_ready"), 30, sup)
        pids = [e["pid"] for e in ev if e["event"] == "start"]
        assert all(_alive(e["pid"]) for e in ev if e["event"] == "ready"), ev
        os.kill(sup.pid, signal.SIGKILL)
        sup.wait(10)
        left = _wait_dead(pids, 20)  # PR_SET_PDEATHSIG -> SIGTERM -> clean exit
        logs = {n: (d / "run" / "logs" / f"{n}.log").read_text() for n in ("a", "b")}
        assert left == [], (logs, ev)
    finally:
        _cleanup(sup, d)
    # a stale control file is recognised as not running
    assert sv.read_control(d / "run")["running"] is False


def test_failed_critical_start_stops_what_was_started(scripts: Path) -> None:
    d = scripts
    manifest = f"""
[[process]]
name = "a"
{_zproc(d / "good.py")}
order = 1
[[process]]
name = "bad"
argv = ["{{python}}", "-c", "raise SystemExit(4)"]
order = 2
max_restarts = 1
backoff_initial_s = 0.1
"""
    sup = _start(d, manifest)
    try:
        assert sup.wait(30) == 1
    finally:
        _cleanup(sup, d)
    ev = _events(d)
    assert _has(ev, "startup_failed")
    assert [e["status"] for e in ev if e["event"] == "exit" and e["name"] == "bad"] == [4, 4]
    assert _first(ev, "stopped", name="a")["status"] == 0
    assert not _has(ev, "all_ready")
    assert _wait_dead([e["pid"] for e in ev if e["event"] == "start"], 5) == []


def test_second_sigint_forces_immediate_kill(scripts: Path) -> None:
    d = scripts
    manifest = f"""
[[process]]
name = "stubborn"
{_zproc(d / "stubborn.py", f', "{d / "gc.pid"}"')}
stop_timeout_s = 30
"""
    sup = _start(d, manifest)
    try:
        _wait_for(d, lambda ev: _has(ev, "all_ready"), 30, sup)
        os.kill(sup.pid, signal.SIGINT)
        _wait_for(d, lambda ev: _has(ev, "sigterm", name="stubborn"), 10, sup)
        t0 = time.monotonic()
        os.kill(sup.pid, signal.SIGINT)
        assert sup.wait(10) == 130
        assert time.monotonic() - t0 < 5  # did not sit out the 30 s stop timeout
    finally:
        _cleanup(sup, d)
    ev = _events(d)
    assert _has(ev, "force_kill")
    pids = [e["pid"] for e in ev if e["event"] == "start"] + [int((d / "gc.pid").read_text())]
    assert _wait_dead(pids, 5) == []


def test_run_dir_is_exclusive(scripts: Path) -> None:
    d = scripts
    manifest = f"""
[[process]]
name = "a"
{_zproc(d / "good.py")}
"""
    sup = _start(d, manifest)
    try:
        _wait_for(d, lambda ev: _has(ev, "all_ready"), 30, sup)
        with pytest.raises(ConfigError, match="already running"):
            sv.run_supervisor(d / "cell.toml", manifest=d / "m.toml", run_dir=d / "run", port=0)
        assert sv.stop_supervisor(d / "run", timeout_s=20)[0] == 0
        assert sup.wait(10) == 0
    finally:
        _cleanup(sup, d)
