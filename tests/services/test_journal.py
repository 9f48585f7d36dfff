"""Durable job journal: transitions, reload of unfinished jobs, survival of kill -9."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from services.journal import AsyncJobJournal, JobJournal, JournalError

REPO = Path(__file__).resolve().parents[2]


def test_append_transitions_complete_fail(tmp_path: Path) -> None:
    db = tmp_path / "j.sqlite"
    with JobJournal(db) as j:
        assert j.append_job("j1", b"spec-1", 10.0, "cli") == 1
        a = j.accept(b"spec-2", 11.0)
        assert a == "j000002"
        j.record_task("j1", "pick_1", "running", 12.0, robot="r1")
        j.record_task("j1", "pick_1", "done", 13.0, robot="r1")
        j.record_task("j1", "brush_1", "waiting", 13.5, robot="r2", detail="goal overlap")
        rec = j.get("j1", with_history=True)
        assert rec is not None
        assert rec.state == "running" and not rec.finished
        assert rec.task_states == {"pick_1": "done", "brush_1": "waiting"}
        assert [t.state for t in rec.transitions] == ["running", "done", "waiting"]
        assert rec.transitions[2].detail == "goal overlap"
        j.complete("j1", 20.0, summary=b"\x81\xa1k\x01")
        j.fail(a, 21.0, "robot r2 faulted: tracking error")
        assert [r.job_id for r in j.unfinished()] == []
        done = j.get("j1")
        assert done is not None and done.state == "succeeded" and done.summary == b"\x81\xa1k\x01"
        failed = j.get(a)
        assert failed is not None and failed.state == "failed" and "tracking" in failed.reason
        assert [r.job_id for r in j.jobs()] == [a, "j1"]


def test_refusals(tmp_path: Path) -> None:
    with JobJournal(tmp_path / "j.sqlite") as j:
        j.append_job("j1", b"s", 0.0)
        with pytest.raises(JournalError, match="already in the journal"):
            j.append_job("j1", b"s", 0.0)
        with pytest.raises(JournalError, match="not in the journal"):
            j.record_task("nope", "t", "done", 0.0)
        j.cancel("j1", 1.0)
        with pytest.raises(JournalError, match="already finished"):
            j.complete("j1", 2.0)
        assert j.get("missing") is None
    with pytest.raises(ValueError):
        JobJournal(tmp_path / "x.sqlite", synchronous="OFF")  # type: ignore[arg-type]


def test_not_a_journal(tmp_path: Path) -> None:
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(JournalError):
        JobJournal(bad)


def test_reload_unfinished_in_order_and_ids_survive_restart(tmp_path: Path) -> None:
    db = tmp_path / "j.sqlite"
    with JobJournal(db, synchronous="NORMAL") as j:
        ids = [j.accept(f"spec{i}".encode(), float(i)) for i in range(5)]
        j.complete(ids[1], 9.0)
        j.record_task(ids[3], "a", "running", 9.5)
    with JobJournal(db) as j:
        again = j.unfinished()
        assert [r.job_id for r in again] == [ids[0], ids[2], ids[3], ids[4]]
        assert [r.spec for r in again] == [b"spec0", b"spec2", b"spec3", b"spec4"]
        assert again[2].task_states == {"a": "running"}
        assert j.accept(b"new", 10.0) == "j000006"  # never reuses an id


def test_wal_mode_and_synchronous(tmp_path: Path) -> None:
    db = tmp_path / "j.sqlite"
    with JobJournal(db) as j:
        assert j._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert j._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    with JobJournal(db, synchronous="NORMAL") as j:
        assert j._db.execute("PRAGMA synchronous").fetchone()[0] == 1


_WRITER = textwrap.dedent(
    """
    import sys, os
    from services.journal import JobJournal
    j = JobJournal(sys.argv[1], synchronous=sys.argv[2])
    i = 0
    while True:  # until killed
        job = j.accept(b"spec-%d" % i, float(i), "writer")
        j.record_task(job, "t", "running", float(i))
        print(job, flush=True)  # printed only after the commit returned
        i += 1
    """
)


@pytest.mark.parametrize("sync", ["FULL", "NORMAL"])
def test_accepted_jobs_survive_kill_9(tmp_path: Path, sync: str) -> None:
    db = tmp_path / "j.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(db), sync],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    acknowledged: list[str] = []
    try:
        deadline = time.monotonic() + 20
        assert proc.stdout is not None
        while len(acknowledged) < 40 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            acknowledged.append(line.strip())
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # mid-write, no clean close
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    assert len(acknowledged) >= 40, proc.stderr.read() if proc.stderr else ""
    assert Path(str(db) + "-wal").exists()  # the WAL was not checkpointed away
    with JobJournal(db) as j:
        found = {r.job_id for r in j.unfinished()}
        assert set(acknowledged) <= found  # every acknowledged job is there
        assert j._db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        for job in acknowledged:
            rec = j.get(job)
            assert rec is not None and rec.task_states == {"t": "running"}


def test_readers_see_commits_from_another_connection(tmp_path: Path) -> None:
    db = tmp_path / "j.sqlite"
    with JobJournal(db) as j:
        j.append_job("j1", b"s", 0.0)
        other = sqlite3.connect(str(db))
        try:
            assert other.execute("SELECT job_id FROM jobs").fetchall() == [("j1",)]
        finally:
            other.close()


async def test_async_journal_keeps_order(tmp_path: Path) -> None:
    async with await AsyncJobJournal.open(tmp_path / "a.sqlite") as j:
        job = await j.accept(b"spec", 1.0, "cli")
        for i in range(20):
            await j.record_task(job, f"t{i % 3}", f"s{i}", float(i))
        rec = await j.get(job, with_history=True)
        assert rec is not None
        assert [t.state for t in rec.transitions] == [f"s{i}" for i in range(20)]
        assert rec.task_states == {"t0": "s18", "t1": "s19", "t2": "s17"}
        await j.complete(job, 30.0)
        assert await j.unfinished() == []


def test_commit_timing_figure(tmp_path: Path) -> None:
    """Prints the per-call cost for both synchronous modes (no assertion on time)."""
    out = []
    for sync in ("FULL", "NORMAL"):
        with JobJournal(tmp_path / f"t-{sync}.sqlite", synchronous=sync) as j:  # type: ignore[arg-type]
            job = j.accept(b"s", 0.0)
            n = 200
            t0 = time.perf_counter()
            for i in range(n):
                j.record_task(job, "t", "running", float(i))
            out.append(f"{sync} {1e3 * (time.perf_counter() - t0) / n:.3f} ms")
    print("\njournal record_task per call:", ", ".join(out))
