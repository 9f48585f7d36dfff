"""The shipped manifest expands for the deburring cell; optional processes follow `when`."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from deploy.supervisor import load_manifest
from multiflex_core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
VALUES = {
    "python": sys.executable,
    "cell": str(ROOT / "deploy/cells/deburr.toml"),
    "cell_name": "deburr",
    "zenoh_config": "/tmp/z.json5",
    "port": "7447",
    "run_dir": "/tmp/run",
}


def test_default_manifest_starts_the_stack_without_a_recorder():
    m = load_manifest(ROOT / "deploy/manifest.toml", VALUES, ("r1", "r2"))
    names = [p.name for p in m.processes]
    assert names == ["roadmap", "emu_r1", "emu_r2", "monitor", "local_planner", "planner"]
    emu = next(p for p in m.processes if p.name == "emu_r1")
    assert "--watchdog-periods" in emu.argv and "--rt-priority" in emu.argv
    # the emulators keep off the RT loop's CPU (manifest var emu_cpus, default auto)
    assert emu.argv[emu.argv.index("--cpus") + 1] == "auto"


def test_record_var_adds_the_recorder_before_the_planners():
    m = load_manifest(ROOT / "deploy/manifest.toml", VALUES, ("r1", "r2"), {"record": "/tmp/run.mcap"})
    names = [p.name for p in m.processes]
    assert names.index("recorder") < names.index("local_planner")
    rec = next(p for p in m.processes if p.name == "recorder")
    assert rec.argv[-1] == "/tmp/run.mcap"


def test_when_must_be_a_string(tmp_path):
    bad = tmp_path / "m.toml"
    bad.write_text('[[process]]\nname = "x"\nargv = ["true"]\nwhen = 3\n')
    with pytest.raises(ConfigError, match="when"):
        load_manifest(bad, VALUES, ())
