"""The asyncio <-> Zenoh bridge on loopback: config, pub/sub, queries, liveliness, slots."""

from __future__ import annotations

import asyncio
import json
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from multiflex_core.errors import ProtocolError
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m
from services.common import bridge as br

REPO = Path(__file__).resolve().parents[2]
CELL = "bt"


# ------------------------------------------------------------------------- config


def test_load_config_forces_multicast_off_and_applies_overrides(tmp_path: Path) -> None:
    f = tmp_path / "mc.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    cfg = br.load_config(f, {"connect/endpoints": ["tcp/127.0.0.1:1"]})
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(
        br.load_config(f, allow_multicast=True).get_json("scouting/multicast/enabled")
    )


def test_repo_configs_keep_multicast_off_and_default_is_loopback() -> None:
    for name in ("peer", "router", "router-client"):
        cfg = zenoh.Config.from_file(str(REPO / "deploy" / "zenoh" / f"{name}.json5"))
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, name
    cfg = br.load_config()
    for ep in json.loads(cfg.get_json("listen/endpoints")) + json.loads(
        cfg.get_json("connect/endpoints")
    ):
        assert ep.startswith("tcp/127.0.0.1:")


def test_load_config_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        br.load_config(tmp_path / "missing.json5")
    with pytest.raises(ValueError, match="no/such/key"):
        br.load_config(None, {"no/such/key": 1})


def test_write_config_round_trips(tmp_path: Path) -> None:
    cfg = br.load_config(None, br.peer_overrides(12345))
    out = br.write_config(cfg, tmp_path / "z.json5")
    again = br.load_config(out)
    assert json.loads(again.get_json("connect/endpoints")) == ["tcp/127.0.0.1:12345"]
    assert json.loads(again.get_json("scouting/multicast/enabled")) is False


def test_free_port_and_endpoint() -> None:
    p = br.free_port()
    assert 1024 <= p <= 65535
    assert br.loopback_endpoint(p) == f"tcp/127.0.0.1:{p}"
    with pytest.raises(ValueError):
        br.loopback_endpoint(70000)


# --------------------------------------------------------------------- LatestSlot


def test_latest_slot_semantics() -> None:
    slot: br.LatestSlot[int] = br.LatestSlot()
    assert slot.take() is None and slot.sequence == 0
    slot.put(1)
    slot.put(2)
    assert slot.take() == 2  # latest wins
    assert slot.take() is None  # taken once
    assert slot.peek() == 2
    slot.put(3)
    assert slot.sequence == 3 and slot.take() == 3


def test_latest_slot_threads_never_lose_the_newest_value() -> None:
    slot: br.LatestSlot[int] = br.LatestSlot()
    n = 50_000
    seen: list[int] = []
    done = threading.Event()

    def writer() -> None:
        for i in range(1, n + 1):
            slot.put(i)
        done.set()

    t = threading.Thread(target=writer)
    t.start()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        finished = done.is_set()  # read before take(): every put happened before it
        v = slot.take()
        if v is not None:
            seen.append(v)
        elif finished:
            break
    t.join(5)
    assert seen, "reader saw nothing"
    assert all(a < b for a, b in zip(seen, seen[1:], strict=False))  # monotonic, no repeats
    assert seen[-1] == n  # the newest value always arrives


# ------------------------------------------------------------- in-process sessions


@pytest.fixture
async def pair():
    """A hub bridge and a peer bridge connected over loopback (free port)."""
    loop = asyncio.get_running_loop()
    hub_session, port = await loop.run_in_executor(None, br.open_hub)
    hub = br.Bridge(hub_session, loop)
    async with br.Bridge.open(None, br.peer_overrides(port)) as peer:
        await _wait_connected(peer)
        yield hub, peer, port
    await hub.close()


async def _wait_connected(b: br.Bridge, n: int = 1, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(list(b.session.info.peers_zid())) < n:
        if time.monotonic() > deadline:
            raise TimeoutError("zenoh peers did not connect")
        await asyncio.sleep(0.02)


async def _until(pred, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not reached")
        await asyncio.sleep(0.01)


async def test_pub_sub_round_trip_and_latency(pair) -> None:
    hub, peer, _ = pair
    ping = hub.subscribe("bt/ping")
    pong = peer.subscribe("bt/pong")
    pub_ping = peer.publisher("bt/ping")
    pub_pong = hub.publisher("bt/pong")

    async def echo() -> None:
        async for item in ping:
            pub_pong.put(item.payload)

    task = asyncio.create_task(echo())
    await asyncio.sleep(0.3)  # declarations propagate
    rtts = []
    for i in range(300):
        t0 = time.perf_counter()
        pub_ping.put(i.to_bytes(4, "little"))
        got = await asyncio.wait_for(pong.get(), 2.0)
        rtts.append((time.perf_counter() - t0) * 1e6)
        assert int.from_bytes(got.payload, "little") == i
        assert got.key == "bt/pong"
    task.cancel()
    rtts.sort()
    print(
        f"\nzenoh+asyncio pub/sub round trip, same process, 2 sessions: median "
        f"{statistics.median(rtts):.0f} us, p99 {rtts[int(0.99 * len(rtts))]:.0f} us"
    )
    assert pong.dropped == 0


async def test_subscription_drops_oldest_when_full(pair) -> None:
    hub, peer, _ = pair
    sub = hub.subscribe("bt/flood", maxsize=2)
    pub = peer.publisher("bt/flood")
    await asyncio.sleep(0.3)
    for i in range(5):
        pub.put(bytes([i]))
    await _until(lambda: sub.received == 5)
    assert sub.dropped == 3
    assert [sub.get_nowait().payload, sub.get_nowait().payload] == [b"\x03", b"\x04"]
    assert sub.get_nowait() is None


async def test_queryable_replies_errors_and_survives(pair) -> None:
    hub, peer, _ = pair
    calls = []

    async def handler(payload: bytes, params: str) -> bytes:
        calls.append(payload)
        if payload == b"boom":
            raise RuntimeError("handler exploded")
        if payload == b"slow":
            await asyncio.sleep(10)
        req = m.JobSubmit.decode(payload)
        return m.JobAccepted(f"j{len(req.spec)}").encode()

    hub.queryable(keys.job_submit(CELL), handler, timeout_s=0.5)
    await asyncio.sleep(0.3)
    submit = m.JobSubmit({"a": 1, "b": 2}, "test").encode()
    replies = await peer.get(keys.job_submit(CELL), submit, timeout_s=3)
    assert len(replies) == 1 and replies[0].ok
    assert m.JobAccepted.decode(replies[0].payload).job_id == "j2"

    bad = await peer.get(keys.job_submit(CELL), b"boom", timeout_s=3)
    assert len(bad) == 1 and not bad[0].ok and b"handler exploded" in bad[0].payload

    garbage = await peer.get(keys.job_submit(CELL), b"\xc1garbage", timeout_s=3)
    assert not garbage[0].ok and b"ProtocolError" in garbage[0].payload

    slow = await peer.get(keys.job_submit(CELL), b"slow", timeout_s=3)
    assert not slow[0].ok and b"TimeoutError" in slow[0].payload

    again = await peer.get(keys.job_submit(CELL), submit, timeout_s=3)
    assert again[0].ok  # still serving
    assert hub.query_errors == 3
    assert await peer.get("bt/nobody/home", b"", timeout_s=0.3) == []


async def test_queryable_custom_error_encoder(pair) -> None:
    hub, peer, _ = pair

    async def handler(payload: bytes, params: str) -> bytes:
        raise ProtocolError("JobSubmit", "spec missing")

    hub.queryable("bt/custom", handler, on_error=lambda e: m.JobRejected.from_error(e).encode())
    await asyncio.sleep(0.3)
    (reply,) = await peer.get("bt/custom", b"x", timeout_s=3)
    assert not reply.ok
    assert "spec missing" in m.JobRejected.decode(reply.payload).error


async def test_liveliness_watch_and_query(pair) -> None:
    hub, peer, _ = pair
    watch = hub.watch_liveliness(keys.alive_all(CELL))
    token = peer.declare_token(keys.alive(CELL, "svc_a"))
    change = await asyncio.wait_for(watch.get(), 5)
    assert change == br.LivelinessChange(keys.alive(CELL, "svc_a"), True)
    assert await hub.alive_tokens(keys.alive_all(CELL), timeout_s=1) == {keys.alive(CELL, "svc_a")}
    token.undeclare()
    change = await asyncio.wait_for(watch.get(), 5)
    assert change == br.LivelinessChange(keys.alive(CELL, "svc_a"), False)


async def test_subscribe_latest_decodes_on_arrival(pair) -> None:
    hub, peer, _ = pair
    slot: br.LatestSlot[m.PlanMsg] = br.LatestSlot()
    errors: list[Exception] = []
    hub.subscribe_latest(keys.robot_plan(CELL, "r1"), slot, m.PlanMsg.decode, errors.append)
    pub = peer.publisher(keys.robot_plan(CELL, "r1"))
    await asyncio.sleep(0.3)
    plan = m.PlanMsg("r1", 5, "j1", "t", 0, "RM", np.zeros((3, 6)))
    pub.put(plan.encode())
    await _until(lambda: slot.sequence >= 1)
    assert slot.take() == plan
    pub.put(b"not a plan")
    await _until(lambda: hub.decode_errors == 1)
    assert isinstance(errors[0], ProtocolError)
    assert slot.take() is None and slot.peek() == plan  # the good value is kept


# -------------------------------------------------------------- many processes

_PEER_SCRIPT = textwrap.dedent(
    """
    import sys, time, zenoh
    from services.common import bridge as br
    port, name, n = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    s = br.open_session(None, br.peer_overrides(port))
    got = set()
    s.declare_subscriber("bt/mesh/*", lambda smp: got.add(str(smp.key_expr).rsplit("/", 1)[1]))
    s.liveliness().declare_token("bt/alive/" + name)
    deadline = time.monotonic() + float(sys.argv[4])
    while time.monotonic() < deadline and len(got) < n:
        s.put("bt/mesh/" + name, b"x")
        time.sleep(0.05)
    # keep publishing a little so the slower peers complete too
    for _ in range(20):
        s.put("bt/mesh/" + name, b"x")
        time.sleep(0.05)
    print(name, len(got), flush=True)
    s.close()
    """
)


def test_processes_on_loopback_find_each_other_without_multicast() -> None:
    """4 processes + hub: every one hears every other (gossip mesh over the hub)."""
    n = 4
    hub, port = br.open_hub()
    try:
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", _PEER_SCRIPT, str(port), f"p{i}", str(n), "15"],
                cwd=REPO,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for i in range(n)
        ]
        outs = []
        for p in procs:
            try:
                out, err = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                out, err = p.communicate()
            outs.append((p.returncode, out, err))
    finally:
        hub.close()
    for rc, out, err in outs:
        assert rc == 0, err
        name, count = out.split()
        assert int(count) == n, f"{name} heard only {count} of {n}"
