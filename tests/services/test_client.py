"""services.client: where the stack is, and submit / follow / status against a fake planner
over a real Zenoh session on a free loopback port."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m
from services import client
from services.common import bridge as br

REPO = Path(__file__).resolve().parents[2]
CN = "clienttest"
JOB = "j000007"

pytestmark = pytest.mark.timeout(60)


def test_where_the_stack_is(tmp_path: Path) -> None:
    assert client.resolve_zenoh_config(Path("x.json5"), None) == Path("x.json5")
    assert client.resolve_zenoh_config(None, tmp_path) is None  # the bridge's default
    (tmp_path / "zenoh.json5").write_text("{}")
    assert client.resolve_zenoh_config(None, tmp_path) == tmp_path / "zenoh.json5"
    cell = REPO / "deploy" / "cells" / "deburr.toml"
    assert client.resolve_cell_name(cell, tmp_path) == "deburr"  # the file wins
    with pytest.raises(ValueError, match="no --cell given"):
        client.resolve_cell_name(None, tmp_path)
    (tmp_path / "supervisor.json").write_text(json.dumps({"cell": "tri"}))
    assert client.resolve_cell_name(None, tmp_path) == "tri"
    (tmp_path / "supervisor.json").write_text(json.dumps({"pid": 1}))
    with pytest.raises(ValueError, match="names no cell"):
        client.resolve_cell_name(None, tmp_path)
    (tmp_path / "bad.toml").write_text("[cell]\nname = 'x'\n")
    with pytest.raises(ValueError, match="bad.toml"):  # a cell error is a ValueError too
        client.resolve_cell_name(tmp_path / "bad.toml", None)
    (tmp_path / "job.toml").write_text("[job]\nname = 'j'\n")
    assert client.load_spec(tmp_path / "job.toml") == {"job": {"name": "j"}}
    (tmp_path / "bad_job.toml").write_text("[job\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        client.load_spec(tmp_path / "bad_job.toml")
    with pytest.raises(ValueError, match="cannot read"):
        client.load_spec(tmp_path / "missing.toml")


class FakePlanner:
    """Accepts a job with tasks (an error reply for one without), then runs it: RUNNING,
    SUCCEEDED."""

    def __init__(self, bridge: br.Bridge) -> None:
        self.bridge = bridge
        self.final = m.JobStatus(
            JOB, m.JobState.SUCCEEDED, {"a": m.TaskState.DONE}, 1.0, {"completed_tasks": 1}
        )
        self.status = m.JobStatus(JOB, m.JobState.QUEUED, {"a": m.TaskState.PENDING})

    async def submit(self, payload: bytes, _params: str) -> bytes:
        spec = m.JobSubmit.decode(payload).spec
        if not spec.get("tasks"):
            raise ValueError("the job has no tasks")  # an error reply, as the planner's
        asyncio.get_running_loop().call_later(0.3, self._run)
        return m.JobAccepted(JOB).encode()

    def _run(self) -> None:
        self.status = m.JobStatus(JOB, m.JobState.RUNNING, {"a": m.TaskState.RUNNING}, 0.5)
        self.bridge.put(keys.job_status(CN, JOB), self.status.encode())
        asyncio.get_running_loop().call_later(0.3, self._finish)

    def _finish(self) -> None:
        self.status = self.final
        self.bridge.put(keys.job_status(CN, JOB), self.status.encode())

    async def status_query(self, _payload: bytes, _params: str) -> bytes:
        return self.status.encode()

    async def telemetry(self, stop: asyncio.Event) -> None:
        for _ in range(200):  # bounded
            if stop.is_set():
                return
            tel = m.Telemetry("planner", 0.0, {}, {"ready": 1})
            self.bridge.put(keys.telemetry(CN, "planner"), tel.encode())
            await asyncio.sleep(0.1)


async def test_submit_follow_and_status_against_a_planner() -> None:
    session, port = br.open_hub()
    hub = br.Bridge(session)
    stop = asyncio.Event()
    try:
        fake = FakePlanner(hub)
        hub.queryable(
            keys.job_submit(CN),
            fake.submit,
            on_error=lambda exc: m.JobRejected(str(exc), field="tasks").encode(),
        )
        hub.queryable(keys.job_status(CN, JOB), fake.status_query)
        hub.declare_token(keys.alive(CN, "planner"))
        tel = asyncio.create_task(fake.telemetry(stop))
        async with br.Bridge.open(None, br.peer_overrides(port)) as bridge:
            assert await client.wait_for_service(bridge, CN, "planner", 10.0)
            assert not await client.wait_for_service(bridge, CN, "nobody", 0.5)
            assert await client.wait_planner_ready(bridge, CN, "planner", 10.0)
            bad = m.JobSubmit({"job": {"name": "x"}}).encode()
            code, text = await client.submit_spec(bridge, CN, bad)
            assert code == client.EXIT_REJECTED
            assert text == "job rejected: the job has no tasks [field 'tasks']"
            sub = bridge.subscribe(keys.job_status_all(CN))
            lines: list[str] = []
            ok = m.JobSubmit({"tasks": [{"id": "a"}]}).encode()
            assert await client.submit_spec(bridge, CN, ok) == (client.EXIT_OK, JOB)
            final = await client.follow_job(bridge, CN, JOB, sub, 20.0, lines.append)
            sub.undeclare()
            assert final is not None and final.state is m.JobState.SUCCEEDED
            assert final.summary == {"completed_tasks": 1}
            assert any("running" in ln for ln in lines) and "succeeded" in lines[-2] + lines[-1]
            st = await client.query_status(bridge, CN, JOB)
            assert st is not None and st.state is m.JobState.SUCCEEDED
            assert await client.query_status(bridge, CN, "j999999", timeout_s=0.5) is None
            code, text = await client.submit_spec(bridge, "othercell", ok, timeout_s=0.5)
            assert code == client.EXIT_UNREACHABLE and "no planner answered" in text
    finally:
        stop.set()
        await asyncio.wait_for(tel, 5.0)
        await hub.close()
