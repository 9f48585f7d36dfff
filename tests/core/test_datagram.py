"""multiflex_core.protocol.datagram: round trips and malformed input (only ProtocolError)."""

from __future__ import annotations

import math
import timeit

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from multiflex_core.errors import ProtocolError
from multiflex_core.protocol import datagram as dg
from multiflex_core.protocol.datagram import (
    COUNTER_NAMES,
    MAGIC,
    MAX_DATAGRAM_BYTES,
    VERSION,
    ControllerCounters,
    ControllerStatus,
    Fault,
)

u32 = st.integers(0, dg.U32_MAX)
u63 = st.integers(0, dg.U63_MAX)
fin = st.floats(allow_nan=False, allow_infinity=False)
nqs = st.integers(1, dg.MAX_NQ)  # joint counts (6: Viper 650, 7: Panda)


def vec(n: int) -> st.SearchStrategy[tuple[float, ...]]:
    return st.lists(fin, min_size=n, max_size=n).map(tuple)


name = st.text(max_size=dg.MAX_ROBOT_NAME)

setpoints = nqs.flatmap(lambda n: st.builds(dg.Setpoint, u32, u63, fin, vec(n)))
hellos = st.builds(dg.Hello, u32, name)
welcomes = nqs.flatmap(
    lambda n: st.builds(
        dg.Welcome, u32, st.integers(1, dg.U32_MAX), name, st.floats(1e-6, 10.0), vec(n)
    )
)
resets = st.builds(dg.Reset, u32)
byes = st.builds(dg.Bye, u32)
states = nqs.flatmap(
    lambda n: st.builds(
        dg.State,
        u32,
        u63,
        u63,
        u63,
        fin,
        vec(n),
        vec(n),
        st.sampled_from(list(ControllerStatus)),
        st.integers(0, 31).map(Fault),
        st.lists(u63, min_size=len(COUNTER_NAMES), max_size=len(COUNTER_NAMES)).map(
            ControllerCounters._make
        ),
    )
)
any_message = st.one_of(setpoints, hellos, welcomes, resets, byes, states)


def expect_protocol_error(data: object) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        dg.decode(data)  # type: ignore[arg-type]
    assert str(info.value).startswith("bad ")
    return info.value


# ----------------------------------------------------------------------------- round trips


@settings(max_examples=300, deadline=None)
@given(any_message)
def test_round_trip_every_type(msg: dg.Datagram) -> None:
    data = dg.encode(msg)
    assert len(data) <= MAX_DATAGRAM_BYTES
    assert dg.decode(data) == msg


def test_setpoint_from_numpy_and_typed_fields() -> None:
    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    sp = dg.decode(dg.encode_setpoint(7, 42, 1.25, q))
    assert isinstance(sp, dg.Setpoint)
    assert sp == dg.Setpoint(7, 42, 1.25, tuple(q.tolist()))
    assert all(type(x) is float for x in sp.q)
    # integers in a joint vector are accepted and become floats (a foreign encoder may send them)
    sp2 = dg.decode(msgpack.packb([MAGIC, VERSION, 3, 6, 1, 2, 3, [0, 1, 2, 3, 4, 5]]))
    assert sp2.q == (0.0, 1.0, 2.0, 3.0, 4.0, 5.0) and sp2.t == 3.0


def test_joint_count_is_carried_and_checked() -> None:
    """A 7-axis setpoint round-trips; a receiver of another joint count refuses it clearly."""
    q7 = np.linspace(-0.3, 0.3, 7)
    data = dg.encode_setpoint(3, 11, 0.5, q7)
    assert msgpack.unpackb(data)[3] == 7  # n right after the type
    sp = dg.decode(data, nq=7)
    assert isinstance(sp, dg.Setpoint) and sp.q == tuple(q7.tolist())
    assert dg.decode(data) == sp  # no expectation: any valid n
    with pytest.raises(ProtocolError, match="carries 7 joints, this robot has 6"):
        dg.decode(data, nq=6)
    st6 = dg.encode_state(1, 2, 2, 0, 1.0, np.zeros(6), np.zeros(6), 1, 0, [0] * 10)
    with pytest.raises(ProtocolError, match="carries 6 joints, this robot has 7"):
        dg.decode(st6, nq=7)
    w = dg.encode_welcome(5, 9, "panda", 0.004, q7)
    assert dg.decode(w, nq=7).q == tuple(q7.tolist())  # type: ignore[union-attr]
    with pytest.raises(ProtocolError, match="carries 7 joints"):
        dg.decode(w, nq=6)
    # the largest joint count fits the size cap
    qmax = np.full(dg.MAX_NQ, 1.0e300)
    big = dg.encode_state(1, 2, 2, 0, 1.0, qmax, qmax, 1, 0, [dg.U63_MAX] * 10)
    assert len(big) <= MAX_DATAGRAM_BYTES and dg.decode(big, nq=dg.MAX_NQ).q == tuple(qmax)


def test_state_enums_and_counters() -> None:
    counters = list(range(len(COUNTER_NAMES)))
    data = dg.encode_state(
        9, 100, 98, 97, 5.5, np.zeros(6), np.ones(6), ControllerStatus.PROTECTIVE_STOP,
        Fault.WATCHDOG | Fault.VELOCITY_LIMIT, counters,
    )  # fmt: skip
    s = dg.decode(data)
    assert isinstance(s, dg.State)
    assert s.status is ControllerStatus.PROTECTIVE_STOP
    assert Fault.WATCHDOG in s.faults and Fault.JOINT_LIMIT not in s.faults
    assert s.counters.watchdog_trips == COUNTER_NAMES.index("watchdog_trips")
    assert s.counters._asdict()["received"] == 0
    assert len(data) < 200


def test_encode_rejects_non_messages() -> None:
    with pytest.raises(TypeError):
        dg.encode("hello")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- malformed input


@settings(max_examples=1000, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_decode_or_raise_protocol_error(data: bytes) -> None:
    try:
        msg = dg.decode(data)
    except ProtocolError:
        return
    assert dg.decode(dg.encode(msg)) == msg  # whatever decodes is a valid message


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=40)
    | st.binary(max_size=20),
    lambda children: (
        st.lists(children, max_size=8) | st.dictionaries(st.text(max_size=5), children, max_size=4)
    ),
    max_leaves=30,
)


@settings(max_examples=250, deadline=None)
@given(msgpack_values)
def test_arbitrary_msgpack_values_raise_protocol_error(value: object) -> None:
    data = msgpack.packb(value)
    try:
        dg.decode(data)
    except ProtocolError:
        return
    pytest.fail(f"decoded a non-datagram: {value!r}")


@settings(max_examples=100, deadline=None)
@given(any_message, st.data())
def test_every_truncation_is_rejected(msg: dg.Datagram, data: st.DataObject) -> None:
    full = dg.encode(msg)
    cut = data.draw(st.integers(0, len(full) - 1))
    expect_protocol_error(full[:cut])


@settings(max_examples=200, deadline=None)
@given(
    any_message,
    st.data(),
    st.one_of(
        st.none(),
        st.booleans(),
        st.text(max_size=3),
        st.binary(max_size=3),
        # integers msgpack can carry (a wire never holds a larger one)
        st.lists(st.integers(-(2**63), 2**64 - 1), max_size=3),
        st.just(math.nan),
        st.just(math.inf),
        st.just(-math.inf),
        st.just(-1),
        st.just(2**64 - 1),
        st.just(-(2**63)),
        st.just({"a": 1}),
    ),
)
def test_wrong_field_types_and_values_are_rejected(
    msg: dg.Datagram, data: st.DataObject, bad: object
) -> None:
    arr = msgpack.unpackb(dg.encode(msg))
    i = data.draw(st.integers(0, len(arr) - 1))
    original = arr[i]
    if type(original) is list and data.draw(st.booleans()):
        j = data.draw(st.integers(0, len(original) - 1))
        original[j] = bad
        if isinstance(msg, dg.State) and i == 13 and type(bad) is int and 0 <= bad <= dg.U63_MAX:
            return  # still a valid counter
    else:
        arr[i] = bad
    try:
        out = dg.decode(msgpack.packb(arr))
    except ProtocolError:
        return
    # the substitution happened to be valid (e.g. a float for a float field): must re-encode
    assert dg.decode(dg.encode(out)) == out


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_rejected(value: float) -> None:
    q = [0.0] * 6
    q[3] = value
    err = expect_protocol_error(msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1, 0.0, q]))
    assert "q[3]" in str(err) and "finite" in str(err)
    q7 = [0.0] * 7
    q7[6] = value
    err = expect_protocol_error(msgpack.packb([MAGIC, VERSION, 3, 7, 1, 1, 0.0, q7]))
    assert "q[6]" in str(err) and "finite" in str(err)
    err = expect_protocol_error(msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1, value, [0.0] * 6]))
    assert "'t'" in str(err)
    s = msgpack.unpackb(dg.encode_state(1, 1, 1, 0, 0.0, [0.0] * 6, q, 1, 0, [0] * 10))
    expect_protocol_error(msgpack.packb(s))


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        (b"", "empty"),
        (b"\x00" * (MAX_DATAGRAM_BYTES + 1), "cap"),
        (b"\x91" * 400 + b"\x00", "controller datagram"),  # deep nesting
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1, 0.0, [[[[[[[0.0]]]]]]] * 6]), "q[0]"),
        (msgpack.packb(list(range(100))), "MessagePack"),  # array too long
        (msgpack.packb({"seq": 1}), "MessagePack"),  # maps are not part of the layout
        (msgpack.packb("x" * 300), "MessagePack"),  # string too long
        (msgpack.packb(b"\x00" * 10), "MessagePack"),  # bin not allowed
        (msgpack.packb(msgpack.ExtType(1, b"ab")), "MessagePack"),
        (msgpack.packb(3), "top level"),
        (msgpack.packb([MAGIC, VERSION]), "too short"),
        (msgpack.packb([1234, VERSION, 3, 6, 1, 1, 0.0, [0.0] * 6]), "magic"),
        (msgpack.packb([float(MAGIC), VERSION, 3, 6, 1, 1, 0.0, [0.0] * 6]), "magic"),
        (msgpack.packb([MAGIC, 1, 3, 1, 1, 0.0, [0.0] * 6]), "version"),  # version 1: no n
        (msgpack.packb([MAGIC, 3, 3, 6, 1, 1, 0.0, [0.0] * 6]), "version"),
        (msgpack.packb([MAGIC, VERSION, 9, 1]), "unknown datagram type"),
        (msgpack.packb([MAGIC, VERSION, True, 1, "r1"]), "unknown datagram type"),
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1, 0.0, [0.0] * 6, 7]), "8"),
        (msgpack.packb([MAGIC, VERSION, 3, 1, 1, 0.0, [0.0] * 6]), "8"),  # the v1 layout
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1, 0.0, [0.0] * 5]), "6 elements"),
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1, 0.0, [0.0] * 7]), "6 elements"),
        (msgpack.packb([MAGIC, VERSION, 3, 7, 1, 1, 0.0, [0.0] * 6]), "7 elements"),
        (msgpack.packb([MAGIC, VERSION, 3, 0, 1, 1, 0.0, []]), "joint count"),
        (msgpack.packb([MAGIC, VERSION, 3, 13, 1, 1, 0.0, [0.0] * 13]), "joint count"),
        (msgpack.packb([MAGIC, VERSION, 3, 6.0, 1, 1, 0.0, [0.0] * 6]), "joint count"),
        (msgpack.packb([MAGIC, VERSION, 3, True, 1, 1, 0.0, [0.0]]), "joint count"),
        (msgpack.packb([MAGIC, VERSION, 3, 6, 2**32, 1, 0.0, [0.0] * 6]), "session"),
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, -1, 0.0, [0.0] * 6]), "seq"),
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, True, 0.0, [0.0] * 6]), "seq"),
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1.0, 0.0, [0.0] * 6]), "seq"),
        (msgpack.packb([MAGIC, VERSION, 3, 6, 1, 1, "now", [0.0] * 6]), "'t'"),
        (msgpack.packb([MAGIC, VERSION, 1, 1, "r" * 33]), "longer"),
        (msgpack.packb([MAGIC, VERSION, 1, 1, 5]), "string"),
        (msgpack.packb([MAGIC, VERSION, 2, 6, 1, 0, "r1", 0.004, [0.0] * 6]), "session"),
        (msgpack.packb([MAGIC, VERSION, 2, 6, 1, 1, "r1", 0.0, [0.0] * 6]), "period_s"),
        (msgpack.packb([MAGIC, VERSION, 2, 7, 1, 1, "r1", 0.004, [0.0] * 6]), "7 elements"),
        (msgpack.packb([MAGIC, VERSION, 6, 6] + [1] * 4 + [0.0] + [[0.0] * 6] * 2 + [7, 0, [0] * 10]), "status"),
        (msgpack.packb([MAGIC, VERSION, 6, 6] + [1] * 4 + [0.0] + [[0.0] * 6] * 2 + [1, 64, [0] * 10]), "faults"),
        (msgpack.packb([MAGIC, VERSION, 6, 6] + [1] * 4 + [0.0] + [[0.0] * 6] * 2 + [1, 0, [0] * 9]), "counters"),
        (msgpack.packb([MAGIC, VERSION, 6, 6] + [1] * 4 + [0.0] + [[0.0] * 6] * 2 + [1, 0, [-1] * 10]), "counters.received"),
        (msgpack.packb([MAGIC, VERSION, 6, 7] + [1] * 4 + [0.0] + [[0.0] * 7, [0.0] * 6] + [1, 0, [0] * 10]), "'dq' must have 7"),
    ],
)  # fmt: skip
def test_specific_malformed_inputs(data: bytes, fragment: str) -> None:
    err = expect_protocol_error(data)
    assert fragment in str(err), str(err)


@pytest.mark.parametrize("value", [None, "text", 12, [1, 2], bytearray(b"")])
def test_non_bytes_or_empty_input(value: object) -> None:
    expect_protocol_error(value)


def test_bytearray_and_memoryview_are_accepted() -> None:
    data = dg.encode_reset(5)
    assert dg.decode(bytearray(data)) == dg.Reset(5)
    assert dg.decode(memoryview(data)) == dg.Reset(5)


def test_codec_cost() -> None:
    """Prints encode/decode costs (figures, not assertions on absolute time)."""
    q = np.linspace(-1.0, 1.0, 6)
    sp = dg.encode_setpoint(1, 2, 3.0, q)
    state = dg.encode_state(1, 2, 3, 0, 4.0, q, q, 1, 0, [0] * len(COUNTER_NAMES))
    n = 5000
    f = {
        "encode_setpoint": lambda: dg.encode_setpoint(1, 2, 3.0, q),
        "decode setpoint": lambda: dg.decode(sp),
        "decode state": lambda: dg.decode(state),
    }
    line = ", ".join(f"{k} {timeit.timeit(v, number=n) / n * 1e6:.1f} us" for k, v in f.items())
    print(f"\n{line}; setpoint {len(sp)} B, state {len(state)} B")
