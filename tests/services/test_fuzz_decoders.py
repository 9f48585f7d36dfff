"""Bad input on every decoder: property-based (hypothesis) plus a seeded mutation sweep.

Decoders: controller datagrams (:func:`multiflex_core.protocol.datagram.decode`), every
Zenoh message type (:func:`multiflex_core.protocol.messages.decode` and each
``Message.decode``), job files (:func:`multiflex_core.tasks.load_job`) and job messages
(``JobSubmit`` → :func:`~multiflex_core.tasks.parse_job` → the planner's error reply).
Inputs: random bytes, truncations, bit flips, insertions, splices, wrong types, huge
declared sizes, oversized payloads, NaN / ±inf, out-of-range integers, deep nesting,
unknown fields (generators: :mod:`services.soak.fuzz`).

Every case decodes to a valid value (which then round-trips) or raises the decoder's one
error type with a message — nothing else escapes. At the service boundaries the case is
dropped and counted, and the next valid input is served: the controller logic
(``ControllerLogic.on_datagram``), the RT local planner's plan inbox (``PlanInbox``), the
RT side's controller link (``ControllerLink.poll``), the planner's submit path (an error
reply). CI runs ~150 hypothesis examples and 300 sweep cases per decoder;
``tests/bench/bench_fuzz.py`` runs ≥ 10,000 per decoder.
"""

from __future__ import annotations

import math
import socket
import tempfile
import tomllib
from collections import Counter
from collections.abc import Callable
from contextlib import closing
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from multiflex_core.cell import CellInfoView, load_cell
from multiflex_core.errors import JobSpecError, MultiflexError, ProtocolError
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol import messages as m
from multiflex_core.tasks import JobSpec, load_job, parse_job
from services.soak.fuzz import (
    HUGE_HEADERS,
    SPECIAL_VALUES,
    CaseGenerator,
    classify,
    deep_nesting,
    message_pool,
    small_job,
    valid_datagrams,
    valid_messages,
)

pytestmark = pytest.mark.timeout(300)

REPO = Path(__file__).resolve().parents[2]
CELL = load_cell(REPO / "deploy" / "cells" / "deburr.toml")
CELL_INFO = CellInfoView(CELL)
JOB_FILE = REPO / "deploy" / "jobs" / "deburr_2.toml"
HOME = [float(x) for x in CELL.robots[0].home_deg]
SMALL_JOB = small_job(HOME)
JOB_MAPS = [SMALL_JOB, tomllib.loads(JOB_FILE.read_text())]
JOB_TEXTS = [JOB_FILE.read_text(), (REPO / "deploy" / "jobs" / "deburr_6.toml").read_text()]
DATAGRAMS = valid_datagrams()
MESSAGES = valid_messages()
MESSAGE_BYTES = [*MESSAGES.values(), m.JobSubmit(SMALL_JOB, "fuzz").encode()]

FUZZ = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
    ],
)

# ----------------------------------------------------------------------------- strategies

leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=40),
    st.binary(max_size=40),
    st.sampled_from(SPECIAL_VALUES),
)
values = st.recursive(
    leaf,
    lambda ch: st.lists(ch, max_size=8) | st.dictionaries(st.text(max_size=12), ch, max_size=6),
    max_leaves=30,
)


def _flip(b: bytes, flips: list[tuple[int, int]]) -> bytes:
    out = bytearray(b)
    if not out:
        return b
    for i, bit in flips:
        out[i % len(out)] ^= 1 << bit
    return bytes(out)


def _nodes(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [path]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _nodes(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _nodes(v, (*path, i))
    return out


def _replace_node(obj: Any, index: int, value: Any, delete: bool) -> Any:
    import copy

    obj = copy.deepcopy(obj)
    nodes = _nodes(obj)[1:]
    if not nodes:
        return value
    path = nodes[index % len(nodes)]
    parent = obj
    for k in path[:-1]:
        parent = parent[k]
    if delete:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return obj


def _packable(obj: Any) -> bytes | None:
    try:
        return bytes(msgpack.packb(obj, use_bin_type=True))
    except (TypeError, ValueError, OverflowError):
        return None


def malformed_bytes(valid: list[bytes]) -> st.SearchStrategy[bytes]:
    """Bytes strategies around valid encodings."""
    objs = [msgpack.unpackb(b, raw=False) for b in valid]
    structured = st.builds(
        _replace_node, st.sampled_from(objs), st.integers(0, 10**6), values, st.booleans()
    ).map(_packable)
    return st.one_of(
        st.binary(max_size=700),
        st.sampled_from(valid).flatmap(lambda b: st.integers(0, len(b)).map(lambda i: b[:i])),
        st.builds(
            _flip,
            st.sampled_from(valid),
            st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), min_size=1, max_size=4),
        ),
        st.builds(lambda h, tail: h + tail, st.sampled_from(HUGE_HEADERS), st.binary(max_size=30)),
        st.builds(deep_nesting, st.integers(100, 30_000), st.sampled_from(["array", "map"])),
        values.map(_packable),
        structured,
    ).filter(lambda b: b is not None)  # type: ignore[return-value]


def malformed_objects(valid: list[Any]) -> st.SearchStrategy[Any]:
    """Object strategies around valid maps."""
    return st.one_of(
        values,
        st.builds(
            _replace_node, st.sampled_from(valid), st.integers(0, 10**6), values, st.booleans()
        ),
        st.builds(
            _replace_node,
            st.sampled_from(valid),
            st.integers(0, 10**6),
            st.sampled_from(SPECIAL_VALUES),
            st.just(False),
        ),
    )


# ----------------------------------------------------------------------------- checks


def check_datagram(payload: bytes) -> str:
    kind, got = classify(dg.decode, payload, (ProtocolError,))
    if kind == "ok":
        assert dg.decode(dg.encode(got)) == got  # a decoded datagram is a valid one
    return kind


def check_message(payload: bytes, expect: str | None = None) -> str:
    fn = m.decode if expect is None else m.MESSAGE_TYPES[expect].decode
    kind, got = classify(fn, payload, (ProtocolError,))
    if kind == "ok":
        assert isinstance(got, m.Message)
        assert expect is None or type(got).__name__ == expect
        assert m.decode(got.encode()) == got  # valid values round-trip
    return kind


def check_job_map(obj: Any) -> str:
    kind, got = classify(lambda o: parse_job(o, CELL_INFO), obj, (MultiflexError,))
    if kind == "ok":
        assert isinstance(got, JobSpec)
    else:
        assert isinstance(got, JobSpecError), type(got)  # names task and field
        rep = m.JobRejected.decode(m.JobRejected.from_error(got).encode())
        assert rep.error
    return kind


def check_job_file(data: bytes) -> str:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "job.toml"
        p.write_bytes(data)
        kind, got = classify(lambda path: load_job(path, CELL_INFO), p, (JobSpecError,))
    if kind == "ok":
        assert isinstance(got, JobSpec)
    return kind


def submit_reply(payload: bytes) -> m.JobAccepted | m.JobRejected:
    """What the planner's ``jobs/submit`` queryable does with a payload (reply only)."""
    try:
        sub = m.JobSubmit.decode(payload)
        parse_job(sub.spec, CELL_INFO)
    except MultiflexError as exc:
        return m.JobRejected.decode(m.JobRejected.from_error(exc).encode())
    return m.JobAccepted("j000001")


# ----------------------------------------------------------------------------- hypothesis


@FUZZ
@given(malformed_bytes(DATAGRAMS))
def test_controller_datagram_decoder(payload: bytes) -> None:
    check_datagram(payload)


MESSAGE_STRATEGIES = {
    n: malformed_bytes(message_pool(n, [SMALL_JOB])) for n in [None, *m.MESSAGE_TYPES]
}


@pytest.mark.parametrize("expect", [None, *m.MESSAGE_TYPES])
@FUZZ
@given(data=st.data())
def test_every_zenoh_message_decoder(expect: str | None, data: st.DataObject) -> None:
    check_message(data.draw(MESSAGE_STRATEGIES[expect]), expect)


@FUZZ
@given(malformed_objects(JOB_MAPS))
def test_job_message_parser(obj: Any) -> None:
    check_job_map(obj)


@FUZZ
@given(malformed_bytes([m.JobSubmit(j, "fuzz").encode() for j in JOB_MAPS]))
def test_job_submit_path_always_replies(payload: bytes) -> None:
    rep = submit_reply(payload)
    assert isinstance(rep, m.JobAccepted) or rep.error


@FUZZ
@given(
    st.one_of(
        st.binary(max_size=2000),
        st.sampled_from(JOB_TEXTS).flatmap(
            lambda t: st.integers(0, len(t)).map(lambda i: t[:i].encode())
        ),
        st.builds(
            lambda t, i, s: (t[:i] + s + t[i:]).encode("utf-8", "surrogatepass"),
            st.sampled_from(JOB_TEXTS),
            st.integers(0, 12_000),
            st.text(max_size=12),
        ),  # fmt: skip
    )
)
def test_job_file_loader(data: bytes) -> None:
    check_job_file(data)


# ----------------------------------------------------------------------------- explicit edges


def test_edge_cases_get_clear_errors() -> None:
    big = m.MAX_MESSAGE_BYTES + 1
    for payload in (
        b"",
        b"\x00" * big,
        b"\xc0",
        *HUGE_HEADERS,
        deep_nesting(100_000),
        deep_nesting(100_000, "map"),
    ):
        assert check_message(payload) == "error"
        assert check_datagram(payload[:4096]) == "error"
    assert check_datagram(DATAGRAMS[2] + b"\x00" * 600) == "error"  # > 512 bytes
    nan_sp = msgpack.packb([dg.MAGIC, dg.VERSION, 3, 6, 1, 1, 0.0, [math.nan, 0, 0, 0, 0, 0]])
    inf_st = msgpack.unpackb(DATAGRAMS[5])
    inf_st[9][2] = math.inf  # q (after the joint count n)
    for p in (nan_sp, msgpack.packb(inf_st)):
        with pytest.raises(ProtocolError, match="finite"):
            dg.decode(p)
    wire = m.PlanMsg.decode(MESSAGES["PlanMsg"]).to_wire()
    wire["speed_scale"] = math.nan
    with pytest.raises(ProtocolError, match="speed_scale"):
        m.decode(msgpack.packb(wire, use_bin_type=True))
    wire["speed_scale"] = 1.0
    wire["path"] = [[2**40, 6], b"\x00" * 48]  # a shape far beyond the data
    with pytest.raises(ProtocolError, match="path"):
        m.decode(msgpack.packb(wire, use_bin_type=True))
    # a job file larger than the limit, a job with NaN, a cycle, too deep a spec
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "big.toml"
        p.write_bytes(b"#" * (8 * 1024 * 1024 + 10))
        with pytest.raises(JobSpecError, match="larger"):
            load_job(p, CELL_INFO)
    bad = _replace_node(SMALL_JOB, 0, None, False)
    assert check_job_map(bad) == "error"
    nan_job = {"tasks": [{"id": "t", "subtasks": [{"type": "Idle", "duration_s": math.nan}]}]}
    with pytest.raises(JobSpecError, match="NaN"):
        parse_job(nan_job, CELL_INFO)
    deep: Any = 1
    for _ in range(5000):
        deep = {"a": deep}
    assert check_job_map({"tasks": [{"id": "t", "subtasks": [deep]}]}) == "error"
    rej = submit_reply(b"\x81\xa5_type\xa9JobSubmit")  # no version, no spec
    assert isinstance(rej, m.JobRejected) and rej.error


# ----------------------------------------------------------------------------- seeded sweep


def _sweep(
    name: str,
    n: int,
    case: Callable[[CaseGenerator], Any],
    check: Callable[[Any], str],
    gen: CaseGenerator,
) -> Counter[str]:
    counts: Counter[str] = Counter()
    for _ in range(n):
        kind, payload = case(gen)
        counts[f"{check(payload)}"] += 1
        counts[f"kind:{kind}"] += 1
    print(f"{name}: {n} cases, {counts['ok']} decoded, {counts['error']} clear errors")
    return counts


def test_seeded_mutation_sweep_of_every_decoder() -> None:
    rng = np.random.default_rng(12345)
    g_dg = CaseGenerator(rng, DATAGRAMS, max_random_len=600, huge_len=1000)
    g_job = CaseGenerator(rng, valid_objects=JOB_MAPS)
    n = 300
    c = _sweep("datagram", n, lambda g: g.bytes_case(), check_datagram, g_dg)
    assert c["error"] > 0.8 * n
    for name in [None, *m.MESSAGE_TYPES]:
        g_msg = CaseGenerator(
            rng, message_pool(name, [SMALL_JOB]), max_random_len=800, huge_len=m.MAX_MESSAGE_BYTES
        )
        c = _sweep(
            f"message {name or 'any'}",
            n,
            lambda g: g.bytes_case(),
            lambda p, e=name: check_message(p, e),
            g_msg,
        )
        assert c["error"] > 0.5 * n
    c = _sweep("job map", n, lambda g: g.object_case(), check_job_map, g_job)
    assert c["error"] > 0.3 * n and c["ok"] > 0  # some mutations stay valid jobs
    c = _sweep("job file", n // 3, lambda g: g.text_case(JOB_TEXTS), check_job_file, g_job)
    assert c["error"] > 0


# ----------------------------------------------------------------------------- services


class _Sink:
    def __init__(self) -> None:
        self.t = 100.0

    def tick(self) -> float:
        self.t += 0.004
        return self.t


@FUZZ
@given(st.lists(malformed_bytes(DATAGRAMS), max_size=30))
def test_controller_drops_counts_and_serves_the_next_valid_setpoint(payloads: list[bytes]) -> None:
    from controller_emu.controller import ControllerConfig, ControllerLogic
    from controller_emu.description import DEFAULT_DESCRIPTION, load_plant_params

    logic = ControllerLogic(
        ControllerConfig(robot="r1"), load_plant_params(DEFAULT_DESCRIPTION), np.radians(HOME)
    )
    clock = _Sink()
    addr = ("127.0.0.1", 40000)
    for p in payloads:
        logic.on_datagram(p, addr, clock.tick())  # never raises
        logic.tick(clock.tick())
    c = logic.counters
    assert c.received == len(payloads)
    assert c.malformed + c.foreign + c.accepted + c.late + c.duplicates <= len(payloads)
    # the next valid client is served
    out = logic.on_datagram(dg.encode_hello(99, "r1"), addr, clock.tick())
    assert len(out) == 1
    welcome = dg.decode(out[0][0])
    assert isinstance(welcome, dg.Welcome) and welcome.nonce == 99
    if logic.status is not dg.ControllerStatus.OK:  # a fuzzed RESET/BYE/limit fault: reset first
        logic.on_datagram(dg.encode_reset(welcome.session), addr, clock.tick())
    before = logic.counters.accepted
    logic.on_datagram(
        dg.encode_setpoint(welcome.session, 1, clock.t, logic.plant.q), addr, clock.tick()
    )
    assert logic.counters.accepted == before + 1


@FUZZ
@given(st.lists(malformed_bytes([MESSAGES["PlanMsg"]]), min_size=1, max_size=20))
def test_plan_inbox_rejects_counts_and_accepts_the_next_valid_plan(payloads: list[bytes]) -> None:
    from multiflex_core.clock import VirtualClock
    from services.local_planner.rt_loop import PlanInbox, PlanRejected

    lim = np.full(6, 2.0 * np.pi)
    inbox = PlanInbox(["r1", "r2"], [-lim, -lim], [lim, lim], VirtualClock())
    handed = 0
    for p in payloads:
        try:
            msg = inbox.check(0, p)
        except PlanRejected as rej:
            ev = m.RobotEvent.decode(rej.event.encode())  # a valid PLAN_REJECTED reply
            assert ev.kind is m.EventKind.PLAN_REJECTED and ev.detail
            continue
        assert isinstance(msg, m.PlanMsg) and msg.robot == "r1"
        handed += 1
    c = inbox.counters
    assert (
        c.offered == len(payloads) and c.accepted == handed and c.rejected == len(payloads) - handed
    )
    q = np.zeros(6)
    good = m.PlanMsg("r1", 2**62, "", "t", 0, m.SubtaskType.RM, np.vstack([q, q + 0.1]))
    assert inbox.offer(0, good.encode()) is None and inbox.slots[0].take() == good


def test_controller_link_drops_garbage_and_takes_the_next_state() -> None:
    from controller_emu.link import ControllerLink

    rng = np.random.default_rng(3)
    gen = CaseGenerator(rng, DATAGRAMS)
    with closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as ctl:
        ctl.bind(("127.0.0.1", 0))
        with ControllerLink(ctl.getsockname()[1], robot="r1") as link:
            nonce = link.send_hello()
            _, client = ctl.recvfrom(2048)
            sent = 0
            for _ in range(200):
                _, p = gen.bytes_case()
                if 0 < len(p) <= 2048:
                    ctl.sendto(p, client)
                    sent += 1
            for _ in range(20):
                link.poll(64)
            c = link.counters
            assert c.malformed + c.unexpected + c.states >= 0.9 * sent  # all dropped and counted
            q = [0.0] * 6
            ctl.sendto(dg.encode_welcome(nonce, 77, "r1", 0.004, q), client)
            ctl.sendto(
                dg.encode_state(77, 2**40, 0, 0, 1.0, q, q, 0, 0, [0] * len(dg.COUNTER_NAMES)),
                client,
            )
            st_ = None
            for _ in range(200):
                st_ = link.poll(64) or st_
                if st_ is not None:
                    break
            assert link.session == 77 and st_ is not None and st_.seq == 2**40
