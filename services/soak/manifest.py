"""The soak's process manifest: ``deploy/manifest.toml`` with the soak's additions.

The base manifest is read (so a change there is followed), then, recognising each
process by the module it runs (``-m <module>``):

* every controller emulator (``controller_emu``, ``for_each = "robot"``) becomes one
  entry per robot running :mod:`services.soak.emu` (the same emulator plus the recording
  tap) with ``--watchdog-periods``, an optional ``--rt-priority``, snapshot / statistics
  files in the run directory, and per-robot extra flags (fault injection on one link);
* the RT local planner (``services.local_planner``) gets ``--stats-json`` and extra flags;
* the planner (``services.planner``) is dropped when the soak drives plans itself, else
  started *before* the local planner, followed by a one-shot step that waits until its
  roadmaps are loaded (:mod:`services.soak.wait_ready`);
* everything else (roadmap step, cell monitor) is kept as it is.

The result is written as TOML for ``multiflex up --manifest``.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from multiflex_core.errors import ConfigError

__all__ = ["ManifestOptions", "build_manifest", "dumps_toml", "module_of"]

DEFAULT_BASE = Path(__file__).resolve().parents[2] / "deploy" / "manifest.toml"


@dataclass(frozen=True, slots=True)
class ManifestOptions:
    """What the soak changes in the base manifest.

    Attributes:
        robots: the cell's robot names (emulators are expanded per robot).
        watchdog_periods: the emulators' ``--watchdog-periods``.
        emu_rt_priority: the emulators' SCHED_FIFO priority (None: normal scheduling).
        emu_extra: per robot, extra emulator flags (e.g. ``["--loss", "0.05"]``).
        emu_snapshot_interval_s: how often each emulator rewrites its snapshot [s].
        lp_extra: extra local-planner flags.
        planner_extra: extra planner flags.
        with_planner: keep the planner process (False: the soak publishes plans itself).
        restart_overrides: per process name, manifest keys to override (e.g.
            ``{"local_planner": {"backoff_initial_s": 0.2}}``).
        planner_first: start the planner before the RT local planner and wait for its
            roadmaps (:mod:`services.soak.wait_ready`), so the loop's and the controllers'
            figures cover the soak rather than the planner's start-up.
    """

    robots: Sequence[str]
    watchdog_periods: int = 3
    emu_rt_priority: int | None = None
    emu_extra: Mapping[str, Sequence[str]] = field(default_factory=dict)
    emu_snapshot_interval_s: float = 1.0
    lp_extra: Sequence[str] = ()
    planner_extra: Sequence[str] = ()
    with_planner: bool = True
    restart_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    planner_first: bool = True


def module_of(argv: Sequence[str]) -> str:
    """The ``-m`` module of a command line ('' when there is none)."""
    for i, a in enumerate(argv[:-1]):
        if a == "-m":
            return argv[i + 1]
    return ""


def _emu_argv(argv: list[str], robot: str, opt: ManifestOptions) -> list[str]:
    out = []
    for a in argv:
        out.append("services.soak.emu" if a == "controller_emu" else a.replace("{robot}", robot))
    out += ["--watchdog-periods", str(int(opt.watchdog_periods))]
    if opt.emu_rt_priority is not None:
        out += ["--rt-priority", str(int(opt.emu_rt_priority))]
    out += [
        "--snapshot-json", f"{{run_dir}}/emu_{robot}.snapshot.json",
        "--snapshot-interval-s", f"{opt.emu_snapshot_interval_s:g}",
        "--stats-json", f"{{run_dir}}/emu_{robot}.stats.json",
    ]  # fmt: skip
    out += list(opt.emu_extra.get(robot, ()))
    return out


def build_manifest(opt: ManifestOptions, base: Path = DEFAULT_BASE) -> dict[str, Any]:
    """The soak manifest as a TOML-ready dictionary.

    Raises:
        ConfigError: the base manifest is unreadable or has no emulator / local planner.
    """
    try:
        data = tomllib.loads(base.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(str(base), f"cannot read the base manifest: {exc}") from exc
    procs: list[dict[str, Any]] = []
    seen = set()
    planner: dict[str, Any] | None = None
    for raw in data.get("process", []):
        entry = dict(raw)
        mod = module_of(entry.get("argv", []))
        seen.add(mod)
        if mod == "controller_emu":
            entry.pop("for_each", None)
            name = str(entry.get("name", "emu_{robot}"))
            for robot in opt.robots:
                e = dict(entry)
                e["name"] = name.replace("{robot}", robot)
                e["argv"] = _emu_argv(list(entry["argv"]), robot, opt)
                procs.append(e)
            continue
        if mod == "services.local_planner":
            entry["argv"] = [
                *entry["argv"], "--stats-json", "{run_dir}/local_planner.stats.json", *opt.lp_extra,
            ]  # fmt: skip
        elif mod == "services.planner":
            if not opt.with_planner:
                continue
            entry["argv"] = [*entry["argv"], *opt.planner_extra]
            planner = entry
        procs.append(entry)
    for need in ("controller_emu", "services.local_planner"):
        if need not in seen:
            raise ConfigError(
                str(base), f"no process runs -m {need}: cannot build the soak manifest"
            )
    lp = next(e for e in procs if module_of(e["argv"]) == "services.local_planner")
    if planner is not None and opt.planner_first:
        # the planner (and its roadmap loading) before the RT loop and the watchdogs start
        lp_order = int(lp.get("order", 0))
        planner["order"] = lp_order - 2
        procs.append(
            {
                "name": "planner_ready",
                "argv": [
                    "{python}", "-m", "services.soak.wait_ready", "--zenoh-config",
                    "{zenoh_config}", "--cell-name", "{cell_name}", "--service",
                    str(planner.get("name", "planner")), "--timeout", "600",
                ],
                "order": lp_order - 1,
                "ready": "exit",
                "ready_timeout_s": 660,
                "restart": "never",
            }
        )  # fmt: skip
    for e in procs:
        over = opt.restart_overrides.get(str(e.get("name", "")))
        if over:
            e.update(over)
    out: dict[str, Any] = {k: v for k, v in data.items() if k != "process"}
    out["process"] = procs
    return out


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML cannot hold {v}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def dumps_toml(doc: Mapping[str, Any]) -> str:
    """TOML text of a manifest dictionary (tables of scalars, lists, inline tables, and
    the ``[[process]]`` array of tables)."""
    lines = [
        "# generated by `multiflex soak` (services/soak/manifest.py) from deploy/manifest.toml"
    ]
    for table, body in doc.items():
        if table == "process":
            continue
        lines.append(f"\n[{table}]")
        for k, v in body.items():
            lines.append(f"{k} = {_value(v)}")
    for proc in doc.get("process", []):
        lines.append("\n[[process]]")
        for k, v in proc.items():
            lines.append(f"{k} = {_value(v)}")
    return "\n".join(lines) + "\n"
