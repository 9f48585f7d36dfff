"""MCAP recording and replay: schema/encoding, lossless round trip, the simulate recording,
the live recorder process and ``multiflex replay`` over Zenoh (loopback hub opened here)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from multiflex_core.errors import ProtocolError
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m
from services.common import bridge as br
from services.recorder import (
    McapRecorder,
    iter_recording,
    json_schema,
    message_from_json,
    message_to_json,
    read_metadata,
    read_summary,
)

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
JOB = REPO / "deploy" / "jobs" / "deburr_2.toml"




@pytest.fixture(scope="module")
def run(deburr2_run: dict[str, Path]) -> dict[str, Path]:
    return deburr2_run


def _samples() -> list[tuple[str, m.Message]]:
    rng = np.random.default_rng(7)
    path = rng.uniform(-2.0, 2.0, (17, 6))
    return [
        (keys.robot_plan("deburr", "r1"), m.PlanMsg("r1", 3, "job1", "pick_1", 2, m.SubtaskType.NRM, path, 0.3, 1.5, True, False, 0.02)),
        (keys.robot_state("deburr", "r2"), m.RobotStateMsg("r2", 12.25, rng.normal(size=6), rng.normal(size=6), 3, 0.5, m.RobotStatus.EXECUTING, True)),
        (keys.robot_event("deburr", "r1"), m.RobotEvent("r1", m.EventKind.SUBTASK_DONE, 3, 1.0 / 3.0, "outcome=pass")),
        (keys.telemetry("deburr", "planner"), m.Telemetry("planner", 5.0, {"cycle_ms_p50": 0.1 + 0.2}, {"robot.r1.waiting": 1})),
        (keys.monitor("deburr"), m.MonitorMsg(2.0, 0.12345678901234, None, "r1:a|r2:b", "", 4)),
        (keys.job_status("deburr", "job1"), m.JobStatus("job1", m.JobState.SUCCEEDED, {"pick_1": m.TaskState.DONE}, 1.0, {"cycle_time_s": 53.7, "timeline": [{"a": [1, 2.5]}]}, "")),
    ]  # fmt: skip


def test_round_trip_is_lossless_with_a_schema_per_channel(tmp_path: Path) -> None:
    f = tmp_path / "r.mcap"
    samples = _samples()
    with McapRecorder(f, {"source": "test", "cell": "deburr"}) as rec:
        for k, (key, msg) in enumerate(samples):
            rec.write(key, msg, 1_000_000 * (k + 1))
        rec.write_payload(keys.robot_state("deburr", "r1"), b"\x93garbage", 10_000_000)
        rec.write_payload(samples[0][0], samples[0][1].encode(), 11_000_000)
    got = list(iter_recording(f))
    assert [g.key for g in got] == [k for k, _ in samples] + [
        keys.robot_state("deburr", "r1"),
        samples[0][0],
    ]
    for g, (_, msg) in zip(got, samples, strict=False):
        back = g.message()
        assert back == msg  # bit-exact arrays, enums, maps
        assert g.payload() == msg.encode()
    assert got[-2].type == "Undecodable" and got[-2].payload() == b"\x93garbage"
    assert got[-1].message() == samples[0][1]
    assert read_metadata(f)["multiflex"]["cell"] == "deburr"
    # what Foxglove needs: json messages, jsonschema schemas naming every field
    from mcap.reader import make_reader

    with f.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    by_name = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    plan = by_name["multiflex.PlanMsg"]
    assert set(plan["properties"]) == set(message_to_json(samples[0][1]))
    assert plan["properties"]["subtask"]["enum"] == ["Idle", "RM", "NRM", "NMA"]
    assert "path" in plan["required"]
    for c in summary.channels.values():
        assert (
            c.metadata["multiflex.type"] in m.MESSAGE_TYPES
            or c.metadata["multiflex.type"] == "Undecodable"
        )


def test_json_form_validates_on_the_way_back() -> None:
    d = message_to_json(_samples()[1][1])
    d["q"] = [0.0] * 5
    with pytest.raises(ProtocolError):
        message_from_json("RobotStateMsg", d)
    with pytest.raises(ProtocolError):
        message_from_json("NoSuchMsg", {})
    assert json_schema("MonitorMsg")["properties"]["min_clearance_m"] == {
        "anyOf": [{"type": "number"}, {"type": "null"}]
    }


def test_a_killed_recorder_leaves_a_readable_file(tmp_path: Path) -> None:
    f = tmp_path / "killed.mcap"
    rec = McapRecorder(f)
    msg = _samples()[1][1]
    for k in range(4000):  # several 256 KiB chunks
        rec.write(keys.robot_state("deburr", "r2"), msg, k * 1000)
    rec._fh.flush()  # no finish(): as if the process died
    got = list(iter_recording(f))
    assert 1000 < len(got) < 4000
    assert all(g.message() == msg for g in got[:50])


def test_simulation_recording_holds_every_stream(run: dict[str, Path]) -> None:
    s = json.loads(run["summary"].read_text())
    msgs = list(iter_recording(run["recording"]))
    kinds: dict[tuple[str, str], int] = {}
    for g in msgs:
        pk = keys.parse_key(g.key)
        kinds[(pk.kind.value, pk.name)] = kinds.get((pk.kind.value, pk.name), 0) + 1
    for r in ("r1", "r2"):
        for kind in ("robot_plan", "robot_state", "robot_event"):
            assert kinds.get((kind, r), 0) > 0, (kind, r)
    assert kinds[("job_status", "deburr_2")] > 10
    assert kinds[("telemetry", "planner")] > 10 and kinds[("telemetry", "local_planner")] > 10
    assert kinds[("monitor", "")] > 100
    times = [g.log_time_ns for g in msgs]
    assert times == sorted(times)
    assert times[-1] == pytest.approx(s["cycle_time_s"] * 1e9, abs=0.1e9)
    # every plan of a task of the timeline, with the timeline's sub-task types
    plans = [g.message() for g in msgs if g.type == "PlanMsg"]
    tl_types = {
        (e["robot"], e["task"], e["subtask"]): e["type"]
        for e in s["timeline"]
        if e["type"] != "Wait"
    }
    seen = {(p.robot, p.task_id, p.subtask_index): p.subtask.value for p in plans if p.task_id}
    for k, typ in tl_types.items():
        if k[1]:
            assert seen.get(k) == typ, k
    # the minimum separation of the summary is one of the recorded monitor samples
    mins = [
        g.data["min_separation_m"]
        for g in msgs
        if g.type == "MonitorMsg" and g.data["min_separation_m"] is not None
    ]
    assert min(mins) == pytest.approx(s["min_separation_m"], abs=1e-5)
    final = read_summary(run["recording"])
    assert final is not None and final["cycle_time_s"] == s["cycle_time_s"]
    last_status = [g.message() for g in msgs if g.type == "JobStatus"][-1]
    assert last_status.state is m.JobState.SUCCEEDED and last_status.summary is not None
    meta = read_metadata(run["recording"])["multiflex"]
    assert (
        meta["source"] == "simulate" and meta["time_base"] == "virtual" and meta["cell"] == "deburr"
    )


# ----------------------------------------------------------------- over Zenoh


@pytest.fixture
def hub(tmp_path: Path):
    session, port = br.open_hub()
    cfg = br.write_config(br.load_config(None, br.peer_overrides(port)), tmp_path / "peer.json5")
    try:
        yield session, cfg
    finally:
        session.close()


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    with log.open("wb") as fh:
        return subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def _stop(p: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            return p.wait(5.0)
    return int(p.returncode)


def _collector(session, cell: str):
    got: list[tuple[float, str, bytes]] = []
    lock = threading.Lock()

    def cb(sample) -> None:
        with lock:
            got.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.cell_all(cell), cb)
    return got, lock, sub


def test_replay_publishes_the_recording_at_scaled_speed(
    run: dict[str, Path], hub, tmp_path: Path
) -> None:
    session, cfg = hub
    got, lock, sub = _collector(session, "deburr")
    end_s, speed = 6.0, 3.0
    want = [g for g in iter_recording(run["recording"]) if g.log_time_ns <= end_s * 1e9]
    p = _spawn(
        [
            "-m",
            "services.cli",
            "replay",
            str(run["recording"]),
            "--zenoh-config",
            str(cfg),
            "--speed",
            str(speed),
            "--end",
            str(end_s),
        ],
        tmp_path / "replay.log",
    )
    try:
        rc = p.wait(60)
    finally:
        _stop(p)
    assert rc == 0, (tmp_path / "replay.log").read_text()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        with lock:
            if len(got) >= len(want):
                break
        time.sleep(0.05)
    sub.undeclare()
    with lock:
        received = list(got)
    assert len(received) == len(want)
    assert [k for _, k, _ in received] == [g.key for g in want]
    for (_, _, payload), g in zip(received[:200], want[:200], strict=True):
        assert m.decode(payload) == g.message()
    span = (want[-1].log_time_ns - want[0].log_time_ns) * 1e-9 / speed
    assert received[-1][0] - received[0][0] >= 0.9 * span  # paced, not dumped


def test_replay_refuses_while_the_cells_planner_is_alive(
    run: dict[str, Path], hub, tmp_path: Path
) -> None:
    session, cfg = hub
    token = session.liveliness().declare_token(keys.alive("deburr", "planner"))
    try:
        p = _spawn(
            [
                "-m",
                "services.cli",
                "replay",
                str(run["recording"]),
                "--zenoh-config",
                str(cfg),
                "--speed",
                "0",
            ],
            tmp_path / "replay.log",
        )
        try:
            rc = p.wait(60)
        finally:
            _stop(p)
    finally:
        token.undeclare()
    assert rc == 3
    assert "planner" in (tmp_path / "replay.log").read_text()


def test_live_recorder_process_records_what_the_stack_publishes(hub, tmp_path: Path) -> None:
    session, cfg = hub
    out = tmp_path / "live.mcap"
    alive = threading.Event()

    def on_alive(sample) -> None:
        if str(sample.key_expr).endswith("/alive/recorder"):
            alive.set()

    watch = session.liveliness().declare_subscriber(
        keys.alive_all("deburr"), on_alive, history=True
    )
    p = _spawn(
        [
            "-m",
            "services.recorder",
            "--cell",
            str(CELL),
            "--zenoh-config",
            str(cfg),
            "--name",
            "recorder",
            "--out",
            str(out),
        ],
        tmp_path / "rec.log",
    )
    try:
        assert alive.wait(30.0), (tmp_path / "rec.log").read_text()
        time.sleep(0.3)
        samples = _samples()
        t0 = time.time_ns()
        for key, msg in samples:
            session.put(key, msg.encode())
        session.put(keys.robot_state("deburr", "r1"), b"not msgpack")
        time.sleep(0.8)
        rc = _stop(p)
    finally:
        _stop(p)
        watch.undeclare()
    assert rc == 0, (tmp_path / "rec.log").read_text()
    got = list(iter_recording(out))
    assert [g.key for g in got] == [k for k, _ in samples] + [keys.robot_state("deburr", "r1")]
    for g, (_, msg) in zip(got, samples, strict=False):
        assert g.message() == msg
        assert g.log_time_ns >= t0 - 1_000_000_000
    assert got[-1].type == "Undecodable"
    assert read_metadata(out)["multiflex"]["time_base"] == "wall"
