"""The floors of the house and which may import which (README "Architecture").

Every module under ``multiflex_core/``, ``services/``, ``controller_emu/`` and ``deploy/``
is parsed (``ast``; every ``import`` / ``from … import``, function-local and
``TYPE_CHECKING`` ones included, relative ones resolved) and each import is checked
against the rules below; a failure names the file, the line and the forbidden arrow.
Tests may import anything and are not scanned.

From the ground up:

========== ============================================ ======================================
floor      modules                                      may import (besides its own floor)
========== ============================================ ======================================
core       ``multiflex_core`` (but ``protocol``)         numpy, scipy, …; never asyncio,
                                                        zenoh, sockets, threads, wall time
protocol   ``multiflex_core.protocol``                  core
common     ``services.common`` (the Zenoh bridge)       core, protocol
services   ``services.*`` (processes, client, CLI, …)   core, protocol, common
emulator   ``controller_emu`` (datagrams only)          core, protocol; never Zenoh
deploy     ``deploy`` (supervisor, files)               everything; the supervisor only
                                                        core, protocol and common
========== ============================================ ======================================

Within the services floor: a process package (planner, local planner, monitor) imports no
other one (they talk over Zenoh); nothing but the command line imports
``services.cli`` (its libraries are ``services.client`` and ``services.stack``). Nowhere
is a private name (``_x``) imported from a module of another package.

Two arrows across floors are allowed on purpose (:data:`ALLOWED`); :data:`KNOWN` lists
violations another change of issue 12 removes — an entry that no longer matches fails
too, so the list only shrinks.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("multiflex_core", "services", "controller_emu", "deploy")

FLOORS = ("core", "protocol", "common", "services", "emulator", "deploy")
MAY_IMPORT: dict[str, frozenset[str]] = {
    "core": frozenset({"core"}),
    "protocol": frozenset({"core", "protocol"}),
    "common": frozenset({"core", "protocol", "common"}),
    "services": frozenset({"core", "protocol", "common", "services"}),
    "emulator": frozenset({"core", "protocol", "emulator"}),
    "deploy": frozenset(FLOORS),
}
NARROWER: dict[str, frozenset[str]] = {
    # "imports no service code": the core and the infrastructure floor only
    "deploy.supervisor": frozenset({"core", "protocol", "common"}),
}
BANNED_LIBS: dict[str, frozenset[str]] = {
    "core": frozenset(
        {"asyncio", "zenoh", "socket", "select", "threading", "uvloop", "subprocess"}
    ),
    "protocol": frozenset({"asyncio", "zenoh", "socket", "select", "threading", "uvloop"}),
    "emulator": frozenset({"zenoh", "uvloop"}),
}
WALL_CLOCK_OK = frozenset({"multiflex_core.clock"})
"""The only core module that may import ``time`` (the ``Clock`` implementations)."""
PROCESS_PACKAGES = ("services.planner", "services.local_planner", "services.monitor")

ALLOWED: dict[tuple[str, str], str] = {
    ("services.cli", "deploy.supervisor"): "the command line runs the supervisor (`multiflex "
    "up`), stops it (`down`) and reads its state file (`status`)",
    ("services.soak", "controller_emu"): "the soak runs the controller emulator with a "
    "recording tap (services.soak.emu), a measuring harness around it",
}
"""Arrows across floors allowed on purpose: (importer prefix, imported prefix) → why."""

KNOWN: dict[tuple[str, str], str] = {
    ("services/local_planner/__main__.py", "controller_emu.link"): "issue 12: the RT "
    "service's emu_udp driver replaces controller_emu.link (branch i12-drivers)",
}
"""Violations another part of issue 12 removes: (file, imported module) → by what."""


@dataclass(frozen=True)
class Import:
    file: str  # repo-relative path
    line: int
    importer: str  # dotted module name
    target: str  # dotted module name imported (for ``from m import n``: m, and m.n if a module)
    names: tuple[str, ...]  # the names of a ``from`` import


def _module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(dotted: str, root: Path) -> bool:
    p = root.joinpath(*dotted.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def scan(root: Path = REPO) -> list[Import]:
    """Every import of every module of :data:`PACKAGES` under ``root``."""
    out: list[Import] = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            if any(part.startswith(".") or part == "__pycache__" for part in path.parts):
                continue
            mod = _module_name(path, root)
            is_pkg = path.name == "__init__.py"
            rel = str(path.relative_to(root))
            tree = ast.parse(path.read_text(), filename=rel)
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    for a in node.names:
                        out.append(Import(rel, node.lineno, mod, a.name, ()))
                elif isinstance(node, ast.ImportFrom):
                    if node.level:
                        base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                        base = base[: len(base) - (node.level - 1)]
                        target = ".".join(base + ([node.module] if node.module else []))
                    else:
                        target = node.module or ""
                    names = tuple(a.name for a in node.names)
                    out.append(Import(rel, node.lineno, mod, target, names))
                    for n in names:  # ``from services import client``: the module too
                        sub = f"{target}.{n}"
                        if target.split(".")[0] in PACKAGES and _is_module(sub, root):
                            out.append(Import(rel, node.lineno, mod, sub, ()))
    return out


def floor_of(module: str) -> str | None:
    """The floor of one of our modules (None: a third-party or standard module)."""
    top = module.split(".")[0]
    if module == "multiflex_core.protocol" or module.startswith("multiflex_core.protocol."):
        return "protocol"
    if top == "multiflex_core":
        return "core"
    if module == "services.common" or module.startswith("services.common."):
        return "common"
    return {"services": "services", "controller_emu": "emulator", "deploy": "deploy"}.get(top)


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _package_of(imp: Import) -> str:
    return imp.importer if imp.file.endswith("__init__.py") else imp.importer.rpartition(".")[0]


def violations(imports: list[Import]) -> list[tuple[Import, str]]:
    """``(import, why)`` for every forbidden arrow."""
    bad: list[tuple[Import, str]] = []
    for imp in imports:
        src, dst = floor_of(imp.importer), floor_of(imp.target)
        assert src is not None, imp
        top = imp.target.split(".")[0]
        if dst is None:  # third-party / standard library
            if top in BANNED_LIBS.get(src, frozenset()):
                bad.append((imp, f"the {src} floor never imports {top}"))
            elif src == "core" and top == "time" and imp.importer not in WALL_CLOCK_OK:
                bad.append((imp, "the core reads no wall clock (only multiflex_core.clock)"))
            continue
        allowed = MAY_IMPORT[src]
        for prefix, narrow in NARROWER.items():
            if _within(imp.importer, prefix):
                allowed = narrow | {src}
        if dst not in allowed and not any(
            _within(imp.importer, a) and _within(imp.target, b) for a, b in ALLOWED
        ):
            bad.append((imp, f"the {src} floor may not import the {dst} floor"))
            continue
        if _within(imp.target, "services.cli") and not _within(imp.importer, "services.cli"):
            bad.append((imp, "only the command line imports services.cli"))
        for p in PROCESS_PACKAGES:
            if _within(imp.importer, p):
                for q in PROCESS_PACKAGES:
                    if q != p and _within(imp.target, q):
                        bad.append((imp, f"process package {p} imports process package {q}"))
        private = [n for n in imp.names if n.startswith("_") and not n.startswith("__")]
        if private and not _within(imp.target, _package_of(imp)):
            bad.append((imp, f"private name(s) {', '.join(private)} of another package"))
    return bad


def _known(imp: Import) -> bool:
    return (imp.file, imp.target) in KNOWN


def _fmt(imp: Import, why: str) -> str:
    return f"{imp.file}:{imp.line}: {imp.importer} → {imp.target} ({why})"


def test_no_forbidden_arrow() -> None:
    found = violations(scan())
    new = [_fmt(i, w) for i, w in found if not _known(i)]
    assert not new, "forbidden imports:\n" + "\n".join(new)


def test_known_violations_still_exist_so_the_list_only_shrinks() -> None:
    found = {(i.file, i.target) for i, _w in violations(scan())}
    stale = [f"{k} ({why})" for k, why in KNOWN.items() if k not in found]
    assert not stale, "fixed, remove from KNOWN in tests/test_architecture.py:\n" + "\n".join(stale)


def test_the_allowed_arrows_are_used() -> None:
    imports = scan()
    for a, b in ALLOWED:
        assert any(_within(i.importer, a) and _within(i.target, b) for i in imports), (a, b)


def test_the_checker_sees_function_local_relative_and_private_imports(tmp_path: Path) -> None:
    """The rules fire on the shapes they must catch (fed by hand, not from the tree)."""

    def imp(file: str, importer: str, target: str, *names: str) -> Import:
        return Import(file, 1, importer, target, names)

    cases = [
        (imp("multiflex_core/sim.py", "multiflex_core.sim", "multiflex_core.protocol.messages"), "core floor may not import the protocol"),
        (imp("multiflex_core/sim.py", "multiflex_core.sim", "asyncio"), "never imports asyncio"),
        (imp("multiflex_core/sim.py", "multiflex_core.sim", "time"), "wall clock"),
        (imp("controller_emu/x.py", "controller_emu.x", "services.common.bridge"), "emulator floor may not import the common"),
        (imp("controller_emu/x.py", "controller_emu.x", "zenoh"), "never imports zenoh"),
        (imp("services/common/b.py", "services.common.b", "services.planner.service"), "common floor may not import the services"),
        (imp("deploy/supervisor.py", "deploy.supervisor", "services.planner"), "deploy floor may not import the services"),
        (imp("services/soak/r.py", "services.soak.r", "services.cli.demo", "Stack"), "only the command line"),
        (imp("services/monitor/s.py", "services.monitor.s", "services.planner.service"), "process package"),
        (imp("services/soak/r.py", "services.soak.r", "services.stack", "_alive"), "private name"),
        (imp("services/planner/s.py", "services.planner.s", "deploy.supervisor"), "services floor may not import the deploy"),
    ]  # fmt: skip
    for case, why in cases:
        got = [w for _i, w in violations([case])]
        assert any(why in w for w in got), (case, got)
    ok = [
        imp("multiflex_core/protocol/m.py", "multiflex_core.protocol.m", "multiflex_core.errors"),
        imp("services/cli/up.py", "services.cli.up", "deploy.supervisor", "run_supervisor"),
        imp("services/local_planner/s.py", "services.local_planner.s", "services.local_planner.rt_loop", "_x"),
        imp("deploy/supervisor.py", "deploy.supervisor", "services.common.bridge"),
        imp("multiflex_core/clock.py", "multiflex_core.clock", "time"),
    ]  # fmt: skip
    assert violations(ok) == []
    # the scanner: function-local, relative and TYPE_CHECKING imports are found and resolved
    (tmp_path / "services" / "soak").mkdir(parents=True)
    (tmp_path / "services" / "cli").mkdir()
    for d in ("services", "services/soak", "services/cli"):
        (tmp_path / d / "__init__.py").write_text("")
    (tmp_path / "services" / "cli" / "demo.py").write_text("def _events():\n    pass\n")
    (tmp_path / "services" / "soak" / "runner.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from deploy import supervisor\n"
        "def collect():\n"
        "    from ..cli.demo import _events\n"
        "    from ..cli import demo\n"
    )
    got = sorted((i.line, i.target, w) for i, w in violations(scan(tmp_path)))
    assert [(line, t) for line, t, _w in got] == [
        (3, "deploy"),
        (5, "services.cli.demo"),
        (5, "services.cli.demo"),
        (6, "services.cli"),
        (6, "services.cli.demo"),
    ], got
    assert {w for *_, w in got} >= {
        "the services floor may not import the deploy floor",
        "only the command line imports services.cli",
        "private name(s) _events of another package",
    }
