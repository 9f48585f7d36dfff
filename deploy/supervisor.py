"""The multiflex process supervisor (``multiflex up CELL.toml`` / ``multiflex down``).

It starts the processes of a manifest in order, waits for each to be *ready*,
watches exit codes and Zenoh liveliness, restarts with exponential backoff, and
stops everything in reverse order. It imports no service code: children are
command lines (``{python} -m services.planner …``). It imports only the core
(``multiflex_core``: errors, key expressions, cell files) and the shared
infrastructure floor below the services (``services.common``: the Zenoh bridge of its
hub session and liveliness watch); ``tests/test_architecture.py`` holds it to that.

Manifest (TOML; ``deploy/manifest.toml`` is the default)
--------------------------------------------------------
::

    [supervisor]
    startup_timeout_s = 120     # whole ordered start-up
    pdeathsig = "SIGTERM"       # sent to a child by the kernel if the supervisor dies ("none": off)

    [vars]                      # extra placeholders with defaults (flags may override)
    period_ms = "4"

    [defaults]                  # any [[process]] key, applied where a process omits it
    restart = "on-failure"

    [[process]]
    name = "emu_{robot}"        # unique; a key-safe name after expansion
    for_each = "robot"          # optional: one process per robot of the cell ({robot})
    when = "{record}"           # optional: start it only when this expands to a non-empty string
    argv = ["{python}", "-m", "controller_emu", "--cell", "{cell}", "--robot", "{robot}"]
    order = 10                  # start order (ties: manifest order); stop is the reverse
    ready = "delay"             # "liveliness" | "delay" | "exit" | "none"
    ready_delay_s = 0.5         # "delay": ready if still running after this
    ready_timeout_s = 30        # "liveliness"/"exit": not ready by then = a failed start
    restart = "on-failure"      # "always" | "on-failure" | "never"
    backoff_initial_s = 0.5     # delay before restart k (k = 0, 1, …): initial·factor^k, ≤ max
    backoff_factor = 2.0
    backoff_max_s = 30.0
    backoff_reset_s = 30.0      # a run at least this long resets k to 0
    max_restarts = 10           # more restarts than this within restart_window_s: give up
    restart_window_s = 300.0
    stop_timeout_s = 5.0        # SIGTERM → wait this long → SIGKILL (the whole process group)
    liveliness_grace_s = 0.0    # > 0: token gone this long while running = hung: kill, restart
    critical = true             # giving up on it (or failing start-up) stops the whole stack
    env = { KEY = "value" }     # added to the supervisor's environment
    cwd = "{run_dir}"           # default: the supervisor's working directory

Placeholders in ``name``, ``argv``, ``env`` values and ``cwd``: ``{python}`` (this
interpreter), ``{cell}`` (absolute cell file path), ``{cell_name}``, ``{robot}``
(with ``for_each``), ``{name}`` (the expanded process name), ``{zenoh_config}``
(the generated child Zenoh config), ``{port}`` (hub port), ``{run_dir}``, and every
``[vars]`` entry (``{period_ms}``). ``{{`` / ``}}`` are literal braces; an unknown
placeholder is a configuration error at load time.

Readiness ``"liveliness"``: the child declares the Zenoh liveliness token
``keys.alive(cell_name, name)`` = ``multiflex/<cell>/alive/<name>``; services get
their name as ``--name {name}``. ``"exit"``: a one-shot step (e.g. a roadmap
build) that is ready when it exits with status 0.

Zenoh
-----
The supervisor's own session is the *hub* of the loopback peer mesh (see
:mod:`services.common.bridge`): it listens on ``tcp/127.0.0.1:<port>`` (the base config's
connect port, 7447 by default, or ``--port``; 0 = a free port) and writes
``<run_dir>/zenoh.json5`` for children and clients (the base config plus "listen on an
ephemeral loopback port, connect to the hub"). A base config that is not in peer
mode (``router-client.json5``) is passed to children unchanged.

Run directory
-------------
``supervisor.json`` (pid, process start time, port, per-child state; rewritten on
every change), ``supervisor.pid``, ``events.jsonl`` (one JSON object per start /
ready / exit / restart / stop, with exit status), ``zenoh.json5``, ``logs/<name>.log``
(each child's stdout + stderr, appended across restarts) and ``supervisor.log``.

Orphans
-------
Each child runs in its own session and process group (``start_new_session``); the
supervisor signals the *group*, so grandchildren go too, and after a child's exit
kills what is left of its group. Children also get ``PR_SET_PDEATHSIG`` (Linux) so
the kernel signals them if the supervisor is killed: set by a tiny exec shim
(``python -S -c …`` → ``prctl`` → ``execvp``) rather than ``preexec_fn``, which is
unsafe in a process that runs Zenoh's threads.

Signals: SIGINT / SIGTERM start the ordered shutdown; a second SIGINT kills every
child group at once. ``multiflex down`` sends SIGTERM to the pid in the run dir
after checking, by its kernel start time, that it is still the same process.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import os
import re
import signal
import sys
import time
import tomllib
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from multiflex_core.errors import ConfigError, ProtocolError
from multiflex_core.protocol import keys

log = logging.getLogger("multiflex.supervisor")

__all__ = [
    "DEFAULT_MANIFEST",
    "DEFAULT_RUN_DIR",
    "Manifest",
    "ProcessSpec",
    "Supervisor",
    "SupervisorSettings",
    "load_manifest",
    "read_cell",
    "read_control",
    "stop_supervisor",
]

DEFAULT_MANIFEST = Path(__file__).resolve().parent / "manifest.toml"
DEFAULT_RUN_DIR = Path(".multiflex") / "run"

ReadyMode = Literal["liveliness", "delay", "exit", "none"]
RestartPolicy = Literal["always", "on-failure", "never"]

_READY_MODES = ("liveliness", "delay", "exit", "none")
_RESTART_POLICIES = ("always", "on-failure", "never")


# -------------------------------------------------------------------------- manifest


@dataclass(frozen=True, slots=True)
class ProcessSpec:
    """One child process, placeholders expanded. Fields: see the module docstring."""

    name: str
    argv: tuple[str, ...]
    order: int = 0
    ready: ReadyMode = "liveliness"
    ready_delay_s: float = 0.5
    ready_timeout_s: float = 30.0
    restart: RestartPolicy = "on-failure"
    backoff_initial_s: float = 0.5
    backoff_factor: float = 2.0
    backoff_max_s: float = 30.0
    backoff_reset_s: float = 30.0
    max_restarts: int = 10
    restart_window_s: float = 300.0
    stop_timeout_s: float = 5.0
    liveliness_grace_s: float = 0.0
    critical: bool = True
    env: Mapping[str, str] = field(default_factory=dict)
    cwd: str | None = None

    def backoff_s(self, k: int) -> float:
        """Delay before the restart after ``k`` consecutive quick failures (k ≥ 0) [s]."""
        return min(self.backoff_max_s, self.backoff_initial_s * self.backoff_factor ** max(0, k))


@dataclass(frozen=True, slots=True)
class SupervisorSettings:
    """The ``[supervisor]`` table."""

    startup_timeout_s: float = 120.0
    pdeathsig: str = "SIGTERM"


@dataclass(frozen=True, slots=True)
class Manifest:
    """A loaded manifest: processes in start order."""

    processes: tuple[ProcessSpec, ...]
    settings: SupervisorSettings = SupervisorSettings()
    source: str = ""


_PLACEHOLDER = re.compile(r"\{\{|\}\}|\{([A-Za-z_][A-Za-z0-9_]*)\}")
_PROCESS_KEYS = {f.name for f in dataclasses.fields(ProcessSpec)} | {"for_each", "when"}
_FLOAT_KEYS = {
    "ready_delay_s",
    "ready_timeout_s",
    "backoff_initial_s",
    "backoff_factor",
    "backoff_max_s",
    "backoff_reset_s",
    "restart_window_s",
    "stop_timeout_s",
    "liveliness_grace_s",
}


def expand(text: str, values: Mapping[str, str], where: str) -> str:
    """Replace ``{name}`` placeholders; ``{{`` / ``}}`` are literal braces.

    Raises:
        ConfigError: for an unknown placeholder.
    """

    def sub(mt: re.Match[str]) -> str:
        tok = mt.group(0)
        if tok == "{{":
            return "{"
        if tok == "}}":
            return "}"
        name = mt.group(1)
        if name not in values:
            raise ConfigError(
                where, f"unknown placeholder {{{name}}} (known: {', '.join(sorted(values))})"
            )
        return values[name]

    return _PLACEHOLDER.sub(sub, text)


def read_cell(path: str | Path) -> tuple[str, tuple[str, ...]]:
    """Cell name and robot names from a cell TOML (``[cell] name``, ``[[robots]] name``).

    Raises:
        ConfigError: if the file is missing, not TOML, or lacks the names.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(str(p), f"cannot read the cell file: {exc}") from exc
    name = data.get("cell", {}).get("name")
    if not keys.is_valid_name(name):
        raise ConfigError(f"{p}: [cell] name", f"missing or not a valid name: {name!r}")
    robots = []
    for i, r in enumerate(data.get("robots", [])):
        rn = r.get("name") if isinstance(r, dict) else None
        if not keys.is_valid_name(rn):
            raise ConfigError(f"{p}: robots[{i}].name", f"missing or not a valid name: {rn!r}")
        robots.append(rn)
    return name, tuple(robots)


def load_manifest(
    path: str | Path,
    values: Mapping[str, str],
    robots: tuple[str, ...] = (),
    var_overrides: Mapping[str, str] | None = None,
) -> Manifest:
    """Load a manifest and expand it for one cell.

    Args:
        path: the manifest TOML.
        values: the built-in placeholders (``python``, ``cell``, ``cell_name``,
            ``zenoh_config``, ``port``, ``run_dir``).
        robots: the cell's robot names, for ``for_each = "robot"``.
        var_overrides: ``[vars]`` values given on the command line (win over the file).

    Raises:
        ConfigError: naming the process and field that is wrong.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(str(p), f"cannot read the manifest: {exc}") from exc
    unknown_top = set(data) - {"supervisor", "vars", "defaults", "process"}
    if unknown_top:
        raise ConfigError(str(p), f"unknown table(s) {', '.join(sorted(unknown_top))}")

    sup = dict(data.get("supervisor", {}))
    try:
        settings = SupervisorSettings(
            startup_timeout_s=float(sup.pop("startup_timeout_s", 120.0)),
            pdeathsig=str(sup.pop("pdeathsig", "SIGTERM")),
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{p}: [supervisor]", str(exc)) from exc
    if sup:
        raise ConfigError(f"{p}: [supervisor]", f"unknown key(s) {', '.join(sorted(sup))}")
    if settings.pdeathsig != "none" and not hasattr(signal, settings.pdeathsig):
        raise ConfigError(f"{p}: [supervisor] pdeathsig", f"unknown signal {settings.pdeathsig!r}")

    base_values = dict(values)
    for k, v in data.get("vars", {}).items():
        base_values.setdefault(k, str(v))
    for k, v in (var_overrides or {}).items():
        base_values[k] = str(v)

    defaults = dict(data.get("defaults", {}))
    bad = set(defaults) - _PROCESS_KEYS - {"name", "argv"}
    if bad:
        raise ConfigError(f"{p}: [defaults]", f"unknown key(s) {', '.join(sorted(bad))}")

    raw_procs = data.get("process", [])
    if not isinstance(raw_procs, list) or not raw_procs:
        raise ConfigError(str(p), "no [[process]] entries")
    specs: list[tuple[int, int, ProcessSpec]] = []
    names: set[str] = set()
    for idx, raw in enumerate(raw_procs):
        where = f"{p}: process[{idx}]"
        entry = {**defaults, **raw}
        unknown = set(entry) - _PROCESS_KEYS
        if unknown:
            raise ConfigError(where, f"unknown key(s) {', '.join(sorted(unknown))}")
        when = entry.pop("when", None)
        if when is not None:
            if not isinstance(when, str):
                raise ConfigError(f"{where}.when", "must be a string (a placeholder such as '{record}')")
            if not expand(when, dict(base_values), f"{where}.when").strip():
                continue  # switched off: the condition expands to an empty string
        for_each = entry.pop("for_each", None)
        if for_each not in (None, "robot"):
            raise ConfigError(f"{where}.for_each", f"{for_each!r} is not 'robot'")
        if for_each == "robot" and not robots:
            raise ConfigError(f"{where}.for_each", "the cell has no robots")
        for robot in robots if for_each == "robot" else (None,):
            vals = dict(base_values)
            if robot is not None:
                vals["robot"] = robot
            spec = _build_spec(entry, vals, where)
            if spec.name in names:
                raise ConfigError(f"{where}.name", f"duplicate process name '{spec.name}'")
            names.add(spec.name)
            specs.append((spec.order, len(specs), spec))
    specs.sort(key=lambda s: (s[0], s[1]))
    return Manifest(tuple(s[2] for s in specs), settings, str(p))


def _build_spec(entry: Mapping[str, Any], vals: dict[str, str], where: str) -> ProcessSpec:
    raw_name = entry.get("name")
    if not isinstance(raw_name, str):
        raise ConfigError(f"{where}.name", "missing (a string)")
    name = expand(raw_name, vals, f"{where}.name")
    if not keys.is_valid_name(name):
        raise ConfigError(f"{where}.name", f"'{name}' is not a valid name ([A-Za-z0-9_.-])")
    vals = {**vals, "name": name}
    where = f"{where} ('{name}')"
    argv = entry.get("argv")
    if not (isinstance(argv, list) and argv and all(isinstance(a, str) for a in argv)):
        raise ConfigError(f"{where}.argv", "must be a non-empty list of strings")
    kwargs: dict[str, Any] = {
        "name": name,
        "argv": tuple(expand(a, vals, f"{where}.argv") for a in argv),
    }
    for k, v in entry.items():
        if k in ("name", "argv"):
            continue
        key_where = f"{where}.{k}"
        if k in _FLOAT_KEYS:
            if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
                raise ConfigError(key_where, f"must be a number >= 0, got {v!r}")
            kwargs[k] = float(v)
        elif k in ("order", "max_restarts"):
            if isinstance(v, bool) or not isinstance(v, int) or (k == "max_restarts" and v < 0):
                raise ConfigError(key_where, f"must be an integer{' >= 0' if k != 'order' else ''}")
            kwargs[k] = v
        elif k == "ready":
            if v not in _READY_MODES:
                raise ConfigError(key_where, f"{v!r} is not one of {', '.join(_READY_MODES)}")
            kwargs[k] = v
        elif k == "restart":
            if v not in _RESTART_POLICIES:
                raise ConfigError(key_where, f"{v!r} is not one of {', '.join(_RESTART_POLICIES)}")
            kwargs[k] = v
        elif k == "critical":
            if not isinstance(v, bool):
                raise ConfigError(key_where, "must be true or false")
            kwargs[k] = v
        elif k == "env":
            if not isinstance(v, dict) or not all(isinstance(x, str) for x in v.values()):
                raise ConfigError(key_where, "must be a table of strings")
            kwargs[k] = {str(ek): expand(ev, vals, key_where) for ek, ev in v.items()}
        elif k == "cwd":
            if not isinstance(v, str):
                raise ConfigError(key_where, "must be a string")
            kwargs[k] = expand(v, vals, key_where)
    spec = ProcessSpec(**kwargs)
    if spec.backoff_factor < 1.0:
        raise ConfigError(f"{where}.backoff_factor", "must be >= 1")
    return spec


# ------------------------------------------------------------------- process helpers


_EXEC_SHIM = (
    "import ctypes,os,sys\n"
    "pp,sig=int(sys.argv[1]),int(sys.argv[2])\n"
    "try:\n"
    " ctypes.CDLL(None,use_errno=True).prctl(1,sig,0,0,0)\n"  # PR_SET_PDEATHSIG = 1
    "except Exception:\n"
    " pass\n"
    "if os.getppid()!=pp:\n"
    " os._exit(70)\n"  # the supervisor died before prctl took effect
    "os.execvp(sys.argv[4],sys.argv[4:])\n"
)


def _proc_start_ticks(pid: int) -> int | None:
    """Kernel start time of ``pid`` (field 22 of /proc/<pid>/stat), None if gone/zombie."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    rest = raw[raw.rfind(")") + 2 :].split()
    if not rest or rest[0] in ("Z", "X"):
        return None
    try:
        return int(rest[19])
    except (IndexError, ValueError):
        return None


def _killpg(pgid: int, sig: int) -> bool:
    try:
        os.killpg(pgid, sig)
        return True
    except (ProcessLookupError, PermissionError):
        return False


def _describe_status(rc: int | None) -> str:
    if rc is None:
        return "running"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit status {rc}"


# ------------------------------------------------------------------------ supervisor


@dataclass(slots=True)
class _Child:
    spec: ProcessSpec
    proc: asyncio.subprocess.Process | None = None
    state: str = "stopped"
    """stopped | starting | ready | backoff | exited | failed | stopping"""
    starts: int = 0
    restart_times: deque[float] = field(default_factory=deque)
    consecutive_failures: int = 0
    started_at: float = 0.0
    last_status: int | None = None
    recorded_pid: int = 0
    alive: bool = False
    alive_event: asyncio.Event = field(default_factory=asyncio.Event)
    gone_event: asyncio.Event = field(default_factory=asyncio.Event)
    outcome: asyncio.Future[bool] | None = None
    task: asyncio.Task[None] | None = None
    log_file: Any = None
    pids: list[int] = field(default_factory=list)


class Supervisor:
    """Runs one manifest for one cell. ``asyncio.run(Supervisor(...).run())``.

    Args:
        manifest: the expanded manifest, or a function that expands it from the
            placeholder values once the hub port and the child Zenoh config are known
            (``{port}``, ``{zenoh_config}``).
        cell_name: the cell (for liveliness keys).
        run_dir: the run directory (created).
        zenoh_base: the base Zenoh config file (None: ``deploy/zenoh/peer.json5``).
        port: hub port (None: the base config's connect port; 0: a free port).
        values: placeholder values passed to a manifest factory.
    """

    def __init__(
        self,
        manifest: Manifest | Callable[[Mapping[str, str]], Manifest],
        *,
        cell_name: str,
        run_dir: str | Path,
        zenoh_base: str | Path | None = None,
        port: int | None = None,
        values: Mapping[str, str] | None = None,
    ) -> None:
        self._factory = None if isinstance(manifest, Manifest) else manifest
        self.manifest = manifest if isinstance(manifest, Manifest) else Manifest(())
        self._values = dict(values or {})
        self.cell_name = cell_name
        self.run_dir = Path(run_dir)
        self.zenoh_base = zenoh_base
        self.port = port
        self._set_children()
        self._stop = asyncio.Event()
        self._force = False
        self._fatal: str | None = None
        self._bridge: Any = None
        self._events_file: Any = None
        self._sigints = 0
        self._started_wall = time.time()
        self._ticks = _proc_start_ticks(os.getpid())

    def _set_children(self) -> None:
        self.children = [_Child(s) for s in self.manifest.processes]
        self._by_name = {c.spec.name: c for c in self.children}

    # ------------------------------------------------------------------ zenoh

    @staticmethod
    def prepare_zenoh(
        run_dir: Path, zenoh_base: str | Path | None, port: int | None
    ) -> tuple[Any, int | None, Path]:
        """Open the hub session and write the children's config.

        Returns:
            ``(session, hub_port or None, child_config_path)``.
        """
        from services.common import bridge as br  # the infrastructure floor, not a service

        base_cfg = br.load_config(zenoh_base)
        mode = json.loads(base_cfg.get_json("mode") or '"peer"')
        base_path = Path(zenoh_base) if zenoh_base is not None else br.DEFAULT_CONFIG_FILE
        if mode != "peer":
            return br.open_session(zenoh_base), None, base_path.resolve()
        if port is None:
            port = br.DEFAULT_PORT
            connect = json.loads(base_cfg.get_json("connect/endpoints") or "[]")
            loop_eps = [e for e in connect if str(e).startswith("tcp/127.0.0.1:")]
            if len(loop_eps) == 1:
                port = int(str(loop_eps[0]).rsplit(":", 1)[1])
        session, hub_port = br.open_hub(zenoh_base, port=None if port == 0 else port)
        child_cfg = br.load_config(zenoh_base, br.peer_overrides(hub_port))
        path = br.write_config(child_cfg, run_dir / "zenoh.json5")
        return session, hub_port, path.resolve()

    # ------------------------------------------------------------------- run

    async def run(self) -> int:
        """Start, supervise, stop. Returns the exit status (0 clean, 1 failed start-up /
        critical failure, 130 forced)."""
        from services.common import bridge as br

        loop = asyncio.get_running_loop()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        self._claim_run_dir()
        self._events_file = open(self.run_dir / "events.jsonl", "a", buffering=1)  # noqa: SIM115
        self._install_signals(loop)
        status = 0
        watcher: asyncio.Task[None] | None = None
        try:
            session, self.port, child_cfg = await loop.run_in_executor(
                None, self.prepare_zenoh, self.run_dir, self.zenoh_base, self.port
            )
            self._bridge = br.Bridge(session, loop)
            if self._factory is not None:
                self._values.update(
                    port=str(self.port if self.port is not None else ""),
                    zenoh_config=str(child_cfg),
                )
                self.manifest = self._factory(self._values)
                self._set_children()
            self._write_control()
            self._event(
                "supervisor_start", port=self.port, processes=[c.spec.name for c in self.children]
            )
            watch = self._bridge.watch_liveliness(keys.alive_all(self.cell_name))
            watcher = loop.create_task(self._watch_liveliness(watch))
            if await self._startup():
                log.info("all %d processes ready", len(self.children))
                self._event("all_ready")
                await self._stop.wait()
            if self._fatal:
                status = 1
        except Exception as exc:
            log.exception("supervisor failed: %s", exc)
            self._event("supervisor_error", error=repr(exc))
            status = 1
        finally:
            await self._shutdown()
            if self._force:
                status = 130
            if watcher is not None:
                watcher.cancel()
                with contextlib.suppress(BaseException):
                    await watcher
            if self._bridge is not None:
                await self._bridge.close()
            self._event("supervisor_exit", status=status, reason=self._fatal or "")
            self._release_run_dir()
            self._events_file.close()
        return status

    def request_stop(self, reason: str = "requested") -> None:
        """Begin the ordered shutdown (idempotent; safe from signal handlers)."""
        if not self._stop.is_set():
            log.info("stopping: %s", reason)
            self._event("stop_requested", reason=reason)
        self._stop.set()

    def _install_signals(self, loop: asyncio.AbstractEventLoop) -> None:
        def on_sigint() -> None:
            self._sigints += 1
            if self._sigints >= 2:
                self._force_kill("second SIGINT")
            else:
                self.request_stop("SIGINT")

        loop.add_signal_handler(signal.SIGINT, on_sigint)
        loop.add_signal_handler(signal.SIGTERM, lambda: self.request_stop("SIGTERM"))

    def _force_kill(self, why: str) -> None:
        self._force = True
        log.warning("forced stop (%s): killing every child group", why)
        self._event("force_kill", reason=why)
        for c in self.children:
            if c.proc is not None and c.proc.returncode is None:
                _killpg(c.proc.pid, signal.SIGKILL)
        self._stop.set()

    # ---------------------------------------------------------------- startup

    async def _startup(self) -> bool:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.manifest.settings.startup_timeout_s
        for child in self.children:
            if self._stop.is_set():
                return False
            child.outcome = loop.create_future()
            child.task = loop.create_task(
                self._supervise(child), name=f"supervise:{child.spec.name}"
            )
            stop_wait = loop.create_task(self._stop.wait())
            try:
                done, _ = await asyncio.wait(
                    {child.outcome, stop_wait},
                    timeout=max(0.0, deadline - loop.time()),
                    return_when=asyncio.FIRST_COMPLETED,
                )
            finally:
                stop_wait.cancel()
            if child.outcome in done and child.outcome.result():
                continue
            if self._stop.is_set() and child.outcome not in done:
                return False
            why = (
                f"'{child.spec.name}' did not become ready"
                if child.outcome in done
                else f"start-up timed out after {self.manifest.settings.startup_timeout_s} s "
                f"waiting for '{child.spec.name}'"
            )
            if child.spec.critical or child.outcome not in done:
                self._fatal = why
                log.error("start-up failed: %s", why)
                self._event("startup_failed", reason=why)
                self._stop.set()
                return False
            log.warning("%s (not critical; continuing)", why)
        return True

    # -------------------------------------------------------------- supervise

    async def _supervise(self, child: _Child) -> None:
        """One child's life: start, wait ready, wait exit, decide restart, back off."""
        loop = asyncio.get_running_loop()
        spec = child.spec
        try:
            while not self._stop.is_set():
                ready = await self._start_once(child)
                if ready is None:  # stop requested while starting
                    return
                if ready:
                    self._resolve(child, True)
                    if spec.ready == "exit":
                        child.state = "exited"
                        self._write_control()
                        return
                    rc = await self._wait_running(child)
                else:
                    rc = child.proc.returncode if child.proc else None
                if self._stop.is_set():
                    return
                ran_s = loop.time() - child.started_at
                failed = not ready or rc != 0
                if spec.restart == "never" or (spec.restart == "on-failure" and not failed):
                    child.state = "exited" if not failed else "failed"
                    self._event("not_restarted", name=spec.name, status=rc, policy=spec.restart)
                    self._on_final(child, failed, f"'{spec.name}' {_describe_status(rc)}")
                    return
                now = loop.time()
                child.restart_times.append(now)
                while child.restart_times and now - child.restart_times[0] > spec.restart_window_s:
                    child.restart_times.popleft()
                if len(child.restart_times) > spec.max_restarts:
                    child.state = "failed"
                    why = (
                        f"'{spec.name}' gave up after {spec.max_restarts} restarts within "
                        f"{spec.restart_window_s:g} s (last: {_describe_status(rc)})"
                    )
                    log.error(why)
                    self._event("give_up", name=spec.name, status=rc, restarts=child.starts - 1)
                    self._on_final(child, True, why)
                    return
                if ran_s >= spec.backoff_reset_s and ready:
                    child.consecutive_failures = 0
                delay = spec.backoff_s(child.consecutive_failures)
                child.consecutive_failures += 1
                child.state = "backoff"
                self._write_control()
                log.warning(
                    "%s %s after %.2f s; restart in %.2f s",
                    spec.name,
                    _describe_status(rc),
                    ran_s,
                    delay,
                )
                self._event(
                    "restart_scheduled", name=spec.name, status=rc, delay_s=delay, ran_s=ran_s
                )
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), delay)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a supervisor bug must not leave the stack half-managed
            log.exception("supervising %s failed", spec.name)
            self._fatal = f"internal error supervising '{spec.name}': {exc!r}"
            self._stop.set()
        finally:
            self._resolve(child, False)

    def _on_final(self, child: _Child, failed: bool, why: str) -> None:
        self._resolve(child, not failed and child.spec.ready == "exit")
        self._write_control()
        if failed and child.spec.critical and not self._stop.is_set():
            self._fatal = why
            self.request_stop(f"critical process failed: {why}")

    @staticmethod
    def _resolve(child: _Child, ok: bool) -> None:
        if child.outcome is not None and not child.outcome.done():
            child.outcome.set_result(ok)

    async def _start_once(self, child: _Child) -> bool | None:
        """Spawn and wait until ready. True ready, False failed start, None stopping."""
        loop = asyncio.get_running_loop()
        spec = child.spec
        if child.alive:  # the previous instance's token has not vanished yet
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(child.gone_event.wait(), 3.0)
        await self._spawn(child)
        assert child.proc is not None
        proc = child.proc
        exit_wait = loop.create_task(proc.wait())
        stop_wait = loop.create_task(self._stop.wait())
        waits: set[asyncio.Future[Any]] = {exit_wait, stop_wait}
        ready_wait: asyncio.Future[Any] | None = None
        try:
            if spec.ready == "liveliness":
                ready_wait = loop.create_task(child.alive_event.wait())
                timeout: float | None = spec.ready_timeout_s
            elif spec.ready == "delay":
                ready_wait = loop.create_task(asyncio.sleep(spec.ready_delay_s))
                timeout = None
            elif spec.ready == "exit":
                timeout = spec.ready_timeout_s
            else:
                ready_wait = loop.create_task(asyncio.sleep(0))
                timeout = None
            if ready_wait is not None:
                waits.add(ready_wait)
            done, _ = await asyncio.wait(
                waits, timeout=timeout, return_when=asyncio.FIRST_COMPLETED
            )
            if stop_wait in done and ready_wait not in done and exit_wait not in done:
                return None
            if spec.ready == "exit" and exit_wait in done:
                ok = proc.returncode == 0
                self._record_exit(child)
                if ok:
                    child.state = "ready"
                    self._event("ready", name=spec.name, pid=proc.pid, how="exit 0")
                return ok
            if ready_wait is not None and ready_wait in done and exit_wait not in done:
                child.state = "ready"
                log.info("%s ready (pid %d)", spec.name, proc.pid)
                self._event("ready", name=spec.name, pid=proc.pid, how=spec.ready)
                self._write_control()
                return True
            if exit_wait in done:
                self._record_exit(child)
                log.warning(
                    "%s exited before ready: %s", spec.name, _describe_status(proc.returncode)
                )
                return False
            why = f"not ready within {timeout:g} s"
            log.warning("%s %s: stopping it", spec.name, why)
            self._event("ready_timeout", name=spec.name, pid=proc.pid, timeout_s=timeout)
            await self._terminate(child, reason="ready timeout")
            return False
        finally:
            for w in waits:
                if not w.done():
                    w.cancel()

    async def _wait_running(self, child: _Child) -> int | None:
        """Wait until the (ready) child exits, is found hung, or stop is requested."""
        loop = asyncio.get_running_loop()
        spec = child.spec
        proc = child.proc
        assert proc is not None
        exit_wait = loop.create_task(proc.wait())
        stop_wait = loop.create_task(self._stop.wait())
        try:
            while True:
                waits: set[asyncio.Future[Any]] = {exit_wait, stop_wait}
                lost_wait = None
                if spec.ready == "liveliness" and spec.liveliness_grace_s > 0:
                    lost_wait = loop.create_task(child.gone_event.wait())
                    waits.add(lost_wait)
                done, _ = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
                if lost_wait is not None and not lost_wait.done():
                    lost_wait.cancel()
                if exit_wait in done:
                    self._record_exit(child)
                    return proc.returncode
                if stop_wait in done:
                    return None  # _shutdown stops it
                # token gone while running: give it the grace period to come back
                try:
                    await asyncio.wait_for(child.alive_event.wait(), spec.liveliness_grace_s)
                    continue
                except TimeoutError:
                    pass
                if exit_wait.done() or self._stop.is_set():
                    continue
                log.error(
                    "%s lost its liveliness token for %.1f s: treating as hung",
                    spec.name,
                    spec.liveliness_grace_s,
                )
                self._event(
                    "liveliness_lost", name=spec.name, pid=proc.pid, grace_s=spec.liveliness_grace_s
                )
                await self._terminate(child, reason="liveliness lost")
                return proc.returncode
        finally:
            for w in (exit_wait, stop_wait):
                if not w.done():
                    w.cancel()

    async def _spawn(self, child: _Child) -> None:
        spec = child.spec
        loop = asyncio.get_running_loop()
        if child.log_file is None:
            child.log_file = open(self.run_dir / "logs" / f"{spec.name}.log", "ab", buffering=0)  # noqa: SIM115
        child.starts += 1
        argv = list(spec.argv)
        sig_name = self.manifest.settings.pdeathsig
        if sig_name != "none" and sys.platform.startswith("linux"):
            sig = int(getattr(signal, sig_name))
            argv = [sys.executable, "-S", "-c", _EXEC_SHIM, str(os.getpid()), str(sig), "--", *argv]
        env = {**os.environ, **spec.env, "PYTHONUNBUFFERED": "1"}
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        child.log_file.write(
            f"=== {stamp} multiflex supervisor: start #{child.starts}: {' '.join(spec.argv)}\n".encode()
        )
        if child.alive:
            log.warning(
                "%s: a token %s is still alive before the start",
                spec.name,
                keys.alive(self.cell_name, spec.name),
            )
        else:
            child.alive_event.clear()
        child.state = "starting"
        try:
            child.proc = await asyncio.create_subprocess_exec(
                *argv,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=child.log_file,
                stderr=asyncio.subprocess.STDOUT,
                cwd=spec.cwd,
                env=env,
                start_new_session=True,
            )
        except OSError as exc:
            # not startable (bad argv / cwd): a failed start like an immediate exit 127
            log.error("%s: cannot start: %s", spec.name, exc)
            child.log_file.write(f"=== cannot start: {exc}\n".encode())
            child.proc = await asyncio.create_subprocess_exec(
                sys.executable, "-S", "-c", "raise SystemExit(127)", start_new_session=True
            )
        child.started_at = loop.time()
        child.pids.append(child.proc.pid)
        log.info("%s started (pid %d, start #%d)", spec.name, child.proc.pid, child.starts)
        self._event(
            "start", name=spec.name, pid=child.proc.pid, start=child.starts, argv=list(spec.argv)
        )
        self._write_control()

    def _record_exit(self, child: _Child) -> None:
        proc = child.proc
        if proc is None or proc.returncode is None or child.recorded_pid == proc.pid:
            return
        child.recorded_pid = proc.pid
        rc = proc.returncode
        child.last_status = rc
        # the leader is gone: take down whatever it left in its group (no orphans)
        leftovers = _killpg(proc.pid, signal.SIGKILL)
        msg = f"{child.spec.name} (pid {proc.pid}) {_describe_status(rc)}"
        (log.info if rc == 0 else log.warning)(msg)
        if child.log_file is not None:
            child.log_file.write(f"=== {msg}\n".encode())
        self._event(
            "exit",
            name=child.spec.name,
            pid=proc.pid,
            status=rc,
            description=_describe_status(rc),
            group_leftovers_killed=leftovers,
        )
        child.state = "exited" if rc == 0 else "failed"
        self._write_control()

    async def _terminate(self, child: _Child, reason: str) -> None:
        """SIGTERM the child's group, wait ``stop_timeout_s``, SIGKILL; log the status."""
        proc = child.proc
        if proc is None:
            return
        if proc.returncode is None:
            child.state = "stopping"
            self._event("sigterm", name=child.spec.name, pid=proc.pid, reason=reason)
            _killpg(proc.pid, signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.wait(), child.spec.stop_timeout_s)
            except TimeoutError:
                log.warning(
                    "%s did not exit %.1f s after SIGTERM: SIGKILL",
                    child.spec.name,
                    child.spec.stop_timeout_s,
                )
                self._event("sigkill", name=child.spec.name, pid=proc.pid)
                _killpg(proc.pid, signal.SIGKILL)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(proc.wait(), 10.0)
        self._record_exit(child)

    # --------------------------------------------------------------- shutdown

    async def _shutdown(self) -> None:
        """Stop every child in reverse start order (bounded per child)."""
        self._stop.set()
        # let every supervise task see the stop first (they return at once; one may be
        # finishing a spawn or a terminate), so that every spawned process is known
        tasks = [c.task for c in self.children if c.task is not None and not c.task.done()]
        if tasks:
            settle = max((c.spec.stop_timeout_s for c in self.children), default=0.0) + 12.0
            await asyncio.wait(tasks, timeout=settle)
        for child in reversed(self.children):
            if child.proc is not None and child.proc.returncode is None:
                log.info("stopping %s (pid %d)", child.spec.name, child.proc.pid)
                await self._terminate(child, reason="shutdown")
                self._event(
                    "stopped",
                    name=child.spec.name,
                    pid=child.proc.pid,
                    status=child.proc.returncode,
                    description=_describe_status(child.proc.returncode),
                )
            elif child.proc is not None:
                self._record_exit(child)
            child.state = "stopped" if child.state not in ("failed",) else child.state
        for child in self.children:
            if child.task is not None and not child.task.done():
                child.task.cancel()
                with contextlib.suppress(BaseException):
                    await child.task
            if child.log_file is not None:
                child.log_file.close()
                child.log_file = None
        self._write_control()

    # -------------------------------------------------------------- liveliness

    async def _watch_liveliness(self, sub: Any) -> None:
        async for change in sub:
            try:
                parsed = keys.parse_key(change.key)
            except ProtocolError:
                continue
            child = self._by_name.get(parsed.name)
            if child is None:
                continue
            child.alive = change.alive
            if change.alive:
                child.gone_event.clear()
                child.alive_event.set()
            else:
                child.alive_event.clear()
                child.gone_event.set()
            self._event("liveliness", name=parsed.name, alive=change.alive)
            self._write_control()

    # ------------------------------------------------------- run dir / control

    def _claim_run_dir(self) -> None:
        ctl = read_control(self.run_dir)
        if ctl is not None and ctl.get("running"):
            raise ConfigError(
                str(self.run_dir), f"a supervisor is already running here (pid {ctl['pid']})"
            )
        (self.run_dir / "supervisor.pid").write_text(f"{os.getpid()}\n")

    def _release_run_dir(self) -> None:
        with contextlib.suppress(OSError):
            (self.run_dir / "supervisor.pid").unlink()
        self._write_control(running=False)

    def _write_control(self, running: bool = True) -> None:
        doc = {
            "pid": os.getpid(),
            "start_ticks": self._ticks,
            "running": running,
            "cell": self.cell_name,
            "port": self.port,
            "zenoh_config": str((self.run_dir / "zenoh.json5").resolve()),
            "manifest": self.manifest.source,
            "started_at": self._started_wall,
            "updated_at": time.time(),
            "children": {
                c.spec.name: {
                    "pid": c.proc.pid if c.proc is not None else None,
                    "state": c.state,
                    "alive": c.alive,
                    "starts": c.starts,
                    "last_status": c.last_status,
                }
                for c in self.children
            },
        }
        path = self.run_dir / "supervisor.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(path)

    def _event(self, kind: str, **data: Any) -> None:
        if self._events_file is None:
            return
        rec = {"t": time.time(), "mono": time.monotonic(), "event": kind, **data}
        self._events_file.write(json.dumps(rec) + "\n")


# --------------------------------------------------------------------------- control


def read_control(run_dir: str | Path) -> dict[str, Any] | None:
    """The run dir's control document, ``running`` corrected to the truth.

    ``running`` is True only if the recorded pid is alive *and* is the same process
    (same kernel start time) — a reused pid is never mistaken for the supervisor.
    """
    path = Path(run_dir) / "supervisor.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    pid = doc.get("pid")
    ticks = _proc_start_ticks(pid) if isinstance(pid, int) else None
    doc["running"] = (
        bool(doc.get("running")) and ticks is not None and ticks == doc.get("start_ticks")
    )
    return doc


def stop_supervisor(
    run_dir: str | Path, *, timeout_s: float = 60.0, force: bool = False
) -> tuple[int, str]:
    """``multiflex down``: SIGTERM the supervisor of ``run_dir`` and wait for it to exit.

    Args:
        run_dir: the run directory of ``multiflex up``.
        timeout_s: how long to wait for the ordered shutdown.
        force: after the timeout, SIGKILL the supervisor (its children then get
            their PDEATHSIG).

    Returns:
        ``(exit status, message)``: 0 stopped or was not running; 1 still running.
    """
    doc = read_control(run_dir)
    if doc is None:
        return 0, f"no supervisor state in {run_dir}: nothing to stop"
    pid = int(doc["pid"])
    if not doc["running"]:
        return 0, f"supervisor (pid {pid}) of {run_dir} is not running"
    ticks = doc["start_ticks"]
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _proc_start_ticks(pid) != ticks:
            return 0, f"supervisor (pid {pid}) stopped"
        time.sleep(0.05)
    if force and _proc_start_ticks(pid) == ticks:
        os.kill(pid, signal.SIGKILL)
        return 1, f"supervisor (pid {pid}) did not stop within {timeout_s:g} s: killed"
    return 1, f"supervisor (pid {pid}) still running after {timeout_s:g} s"


def run_supervisor(
    cell: str | Path,
    *,
    manifest: str | Path | None = None,
    run_dir: str | Path | None = None,
    zenoh_config: str | Path | None = None,
    port: int | None = None,
    var_overrides: Mapping[str, str] | None = None,
) -> int:
    """Load everything and run the supervisor in the foreground (``multiflex up``).

    The manifest is validated before anything starts (with ``{port}`` = 0), then
    expanded again with the real hub port.

    Returns:
        The supervisor's exit status.

    Raises:
        ConfigError: bad cell / manifest / run dir.
    """
    cell_path = Path(cell).resolve()
    cell_name, robots = read_cell(cell_path)
    rd = Path(run_dir) if run_dir is not None else DEFAULT_RUN_DIR
    rd.mkdir(parents=True, exist_ok=True)
    values = {
        "python": sys.executable,
        "cell": str(cell_path),
        "cell_name": cell_name,
        "zenoh_config": str((rd / "zenoh.json5").resolve()),
        "port": "0",
        "run_dir": str(rd.resolve()),
    }
    man_path = Path(manifest) if manifest is not None else DEFAULT_MANIFEST
    load_manifest(man_path, values, robots, var_overrides)  # fail fast on a bad manifest
    ctl = read_control(rd)
    if ctl is not None and ctl.get("running"):
        raise ConfigError(str(rd), f"a supervisor is already running here (pid {ctl['pid']})")
    sup = Supervisor(
        lambda vals: load_manifest(man_path, vals, robots, var_overrides),
        cell_name=cell_name,
        run_dir=rd,
        zenoh_base=zenoh_config,
        port=port,
        values=values,
    )
    return asyncio.run(sup.run())
