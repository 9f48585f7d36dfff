"""Fixtures shared by several test modules."""

from __future__ import annotations

import fcntl
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
JOB = REPO / "deploy" / "jobs" / "deburr_2.toml"


def shared_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One real deburr_2 simulation (``--out``, ``--record``) and one bench per session."""
    base = tmp_path_factory.getbasetemp() / "multiflex_deburr2_run"
    base.mkdir(exist_ok=True)
    out = {"summary": base / "s.json", "recording": base / "run.mcap", "bench": base / "bench.json"}
    with (base / "lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        procs = []
        cli = [sys.executable, "-m", "services.cli"]
        if not (base / "sim.done").exists():
            cmd = [
                *cli,
                "simulate",
                str(CELL),
                str(JOB),
                "--out",
                str(out["summary"]),
                "--record",
                str(out["recording"]),
            ]
            procs.append(
                (
                    "sim",
                    subprocess.Popen(
                        cmd,
                        cwd=REPO,
                        stdout=subprocess.DEVNULL,
                        stderr=(base / "sim.log").open("wb"),
                    ),
                )
            )
        if not (base / "bench.done").exists():
            cmd = [*cli, "bench", "deburr", "--job", str(JOB), "--seeds", "1", "--json"]
            procs.append(
                (
                    "bench",
                    subprocess.Popen(
                        cmd,
                        cwd=REPO,
                        stdout=out["bench"].open("wb"),
                        stderr=(base / "bench.log").open("wb"),
                    ),
                )
            )
        for name, p in procs:
            try:
                rc = p.wait(timeout=600)
            except subprocess.TimeoutExpired:
                p.kill()
                raise
            assert rc == 0, f"{name} failed: {(base / f'{name}.log').read_text()[-2000:]}"
            (base / f"{name}.done").touch()
    return out


@pytest.fixture(scope="session")
def deburr2_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A real deburr_2 simulation (summary + MCAP recording) and a one-seed deburr bench."""
    return shared_run(tmp_path_factory)
