"""Wire messages and key expressions: round trips, validation, malformed input."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from multiflex_core.errors import JobSpecError, ProtocolError
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m


def _rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def examples() -> list[m.Message]:
    rng = _rng()
    return [
        m.JobSubmit(
            spec={
                "name": "deburr_6",
                "tasks": [
                    {
                        "id": "pick_1",
                        "robots": ["r1", "r2"],
                        "subtasks": [{"type": "RM", "goal": "feeder"}],
                    },
                    {"id": "brush_1", "depends_on": ["pick_1"], "duration_s": 2.5, "ok": True},
                ],
                "blob": b"\x00\x01",
                "none": None,
            },
            client_id="cli@host-1",
        ),
        m.JobAccepted("j000042"),
        m.JobRejected("task 'brush_3' depends on unknown task 'whel_3'", "brush_3", "depends_on"),
        m.JobStatus(
            "j1",
            m.JobState.RUNNING,
            {"pick_1": m.TaskState.DONE, "brush_1": m.TaskState.WAITING},
            progress=0.5,
        ),
        m.JobStatus(
            "j2",
            "succeeded",
            {"a": "done"},
            1.0,
            summary={
                "completed_tasks": 6,
                "total_tasks": 6,
                "cycle_time_s": 41.2,
                "deadlock": False,
            },
        ),
        m.PlanMsg(
            "r1",
            7,
            "j1",
            "brush_1",
            2,
            m.SubtaskType.RM,
            rng.uniform(-3, 3, (25, 6)),
            speed_scale=0.5,
            duration_s=0.0,
            holding=True,
            reactive=True,
            part_radius_m=0.03,
        ),
        m.PlanMsg("r2", 1, "", "", 0, "Idle", np.zeros((1, 6)), duration_s=1.5),
        m.RobotStateMsg(
            "r1",
            12.25,
            rng.normal(size=6),
            rng.normal(size=6),
            7,
            0.25,
            m.RobotStatus.EXECUTING,
            True,
        ),
        m.RobotEvent("r2", m.EventKind.GOAL_REACHED, 9, t=3.0, detail="within 1e-3 rad"),
        m.Telemetry(
            "local_planner", 99.0, {"period_ms_p50": 2.0, "late_us_p999": 48.5}, {"qp_fallbacks": 0}
        ),
        m.MonitorMsg(5.0, 0.12, 0.031, "r1:link5|r2:link4", "r1:finger_l|table", 0),
        m.MonitorMsg(6.0),
    ]


# ----------------------------------------------------------------------- round trip


@pytest.mark.parametrize("msg", examples(), ids=lambda x: type(x).__name__)
def test_round_trip_every_type(msg: m.Message) -> None:
    data = msg.encode()
    assert isinstance(data, bytes)
    back = m.decode(data)
    assert type(back) is type(msg)
    assert back == msg
    assert type(msg).decode(data) == msg
    assert m.encode(back) == data  # canonical: re-encoding gives the same bytes


def test_every_message_type_has_an_example() -> None:
    assert {type(x).__name__ for x in examples()} == set(m.MESSAGE_TYPES)


def test_arrays_are_exact_read_only_float64() -> None:
    path = _rng().uniform(-math.pi, math.pi, (100, 6))
    msg = m.PlanMsg("r1", 1, "j1", "t", 0, "NRM", path, reactive=False)
    back = m.PlanMsg.decode(msg.encode())
    assert back.path.dtype == np.float64 and back.path.shape == (100, 6)
    assert np.array_equal(back.path, path)  # bit exact
    assert not back.path.flags.writeable
    path[0, 0] = 99.0  # the message copied the caller's array
    assert msg.path[0, 0] != 99.0
    with pytest.raises(ValueError):
        back.path[0, 0] = 1.0


def test_array_wire_layout_is_shape_plus_little_endian_bytes() -> None:
    q = np.arange(6, dtype=np.float64)
    raw = msgpack.unpackb(m.RobotStateMsg("r1", 0.0, q, q).encode())
    shape, data = raw["q"]
    assert shape == [6] and data == q.astype("<f8").tobytes()
    assert raw["_type"] == "RobotStateMsg" and raw["_v"] == m.WIRE_VERSION


def test_frozen_and_enum_conversion() -> None:
    msg = m.RobotEvent("r1", "fault", 3)
    assert msg.kind is m.EventKind.FAULT
    with pytest.raises(AttributeError):
        msg.robot = "r2"  # type: ignore[misc]
    assert m.PlanMsg.default_reactive(m.SubtaskType.RM)
    assert not m.PlanMsg.default_reactive(m.SubtaskType.NMA)
    assert m.JobState.FAILED.finished and not m.JobState.RUNNING.finished


def test_job_rejected_from_error_keeps_task_and_field() -> None:
    rej = m.JobRejected.from_error(JobSpecError("brush_3", "depends_on", "unknown task 'whel_3'"))
    assert rej.task == "brush_3" and rej.field == "depends_on"
    assert "whel_3" in rej.error
    assert m.JobRejected.from_error(RuntimeError("boom")).error == "RuntimeError: boom"


# --------------------------------------------------------------- construct validation


@pytest.mark.parametrize(
    "build",
    [
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros((3, 13))),  # wider than MAX_NQ
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros((3, 0))),  # no joints
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros(6)),  # not (m, nq)
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros((0, 6))),  # no waypoint
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.full((2, 6), np.nan)),
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros((2, 6)), speed_scale=0.0),
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros((2, 6)), speed_scale=1.5),
        lambda: m.PlanMsg("r1", -1, "j", "t", 0, "RM", np.zeros((2, 6))),
        lambda: m.PlanMsg("r1", True, "j", "t", 0, "RM", np.zeros((2, 6))),  # bool is not an int
        lambda: m.PlanMsg("r/1", 1, "j", "t", 0, "RM", np.zeros((2, 6))),
        lambda: m.PlanMsg("r1", 1, "j*", "t", 0, "RM", np.zeros((2, 6))),
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "XX", np.zeros((2, 6))),
        lambda: m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros((2, 6)), duration_s=math.inf),
        lambda: m.RobotStateMsg("r1", 0.0, np.zeros(5), np.zeros(6)),  # q and dq disagree
        lambda: m.RobotStateMsg("r1", 0.0, np.zeros(7), np.zeros(6)),
        lambda: m.RobotStateMsg("r1", 0.0, np.zeros(13), np.zeros(13)),  # beyond MAX_NQ
        lambda: m.RobotStateMsg("r1", math.nan, np.zeros(6), np.zeros(6)),
        lambda: m.RobotStateMsg("r1", 0.0, np.zeros(6), [0, 0, 0, 0, 0, math.inf]),
        lambda: m.RobotStateMsg("r1", 0.0, np.zeros(6), "abcdef"),
        lambda: m.RobotStateMsg("r1", 0.0, np.zeros(6), np.zeros(6), progress=1.01),
        lambda: m.JobStatus("j1", "running", {"a": "bogus"}),
        lambda: m.JobStatus("j1", "running", summary={"x": math.nan}),
        lambda: m.JobSubmit(spec={1: "int key"}),  # type: ignore[dict-item]
        lambda: m.JobSubmit(spec={"x": object()}),
        lambda: m.JobSubmit(spec=[1, 2]),  # type: ignore[arg-type]
        lambda: m.JobAccepted(""),
        lambda: m.JobRejected("x" * (m.MAX_TEXT_LEN + 1)),
        lambda: m.Telemetry("svc", 0.0, {"a": math.inf}),
        lambda: m.Telemetry("svc", 0.0, {}, {"n": 1.5}),
        lambda: m.MonitorMsg(0.0, min_clearance_m=-math.inf),
        lambda: m.MonitorMsg(0.0, violations=-1),
    ],
)
def test_invalid_construction_raises_protocol_error(build) -> None:
    with pytest.raises(ProtocolError):
        build()


def test_error_names_message_and_field() -> None:
    with pytest.raises(ProtocolError) as info:
        m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros((3, 13)))
    assert info.value.message_type == "PlanMsg"
    assert "path" in str(info.value) and "13 joints" in str(info.value)
    with pytest.raises(ProtocolError) as info:
        m.PlanMsg("r1", 1, "j", "t", 0, "RM", np.zeros(6))
    assert "path" in str(info.value) and "shape (6,)" in str(info.value)


def test_free_map_nesting_is_capped() -> None:
    deep: dict = {}
    node = deep
    for _ in range(m.MAX_NESTING - 1):
        node["x"] = {}
        node = node["x"]
    m.JobSubmit(spec=deep)  # exactly at the limit
    node["x"] = {}
    with pytest.raises(ProtocolError, match="nested deeper"):
        m.JobSubmit(spec=deep)


def test_free_map_is_deep_copied() -> None:
    spec = {"tasks": [{"id": "a"}]}
    msg = m.JobSubmit(spec=spec)
    spec["tasks"][0]["id"] = "changed"
    assert msg.spec["tasks"][0]["id"] == "a"


# ------------------------------------------------------------------ malformed bytes


def _raw(msg: m.Message) -> dict:
    return msgpack.unpackb(msg.encode())


def _pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_unknown_field_policy() -> None:
    raw = _raw(m.JobAccepted("j1"))
    raw["extra"] = 1
    data = _pack(raw)
    with pytest.raises(ProtocolError, match="unknown field"):
        m.decode(data)
    assert m.decode(data, allow_unknown=True) == m.JobAccepted("j1")


def test_missing_defaulted_field_is_fine_missing_required_is_not() -> None:
    raw = _raw(m.RobotEvent("r1", "fault", 3, detail="x"))
    del raw["detail"]
    assert m.decode(_pack(raw)) == m.RobotEvent("r1", "fault", 3)
    del raw["plan_seq"]
    with pytest.raises(ProtocolError, match="missing"):
        m.decode(_pack(raw))


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\xc1",  # never-used msgpack byte
        _pack([1, 2, 3]),
        _pack({"_type": "Nope", "_v": 1}),
        _pack({"_type": "JobAccepted", "_v": 99, "job_id": "j"}),
        _pack({"_type": "JobAccepted", "job_id": "j"}),
        _pack({"_type": "JobAccepted", "_v": 1, "job_id": 5}),
        _pack({"_type": "JobAccepted", "_v": 1, "job_id": "j"}) + b"\x00",  # trailing bytes
        _pack({"_type": "JobAccepted", "_v": 1, b"job_id": "j"}),  # bytes key
        _pack(
            {
                "_type": "RobotStateMsg",
                "_v": 1,
                "robot": "r",
                "t": 0.0,
                "q": [[6], b"x" * 47],
                "dq": [[6], bytes(48)],
            }
        ),
        _pack(
            {
                "_type": "RobotStateMsg",
                "_v": 1,
                "robot": "r",
                "t": 0.0,
                "q": [[7], bytes(56)],
                "dq": [[6], bytes(48)],
            }
        ),
        _pack(
            {
                "_type": "RobotStateMsg",
                "_v": 1,
                "robot": "r",
                "t": 0.0,
                "q": [[-6], bytes(48)],
                "dq": [[6], bytes(48)],
            }
        ),
        _pack(
            {
                "_type": "RobotStateMsg",
                "_v": 1,
                "robot": "r",
                "t": 0.0,
                "q": [0.0] * 6,
                "dq": [[6], bytes(48)],
            }
        ),
        _pack(
            {
                "_type": "RobotStateMsg",
                "_v": 1,
                "robot": "r",
                "t": 0.0,
                "q": [[6], np.full(6, np.nan).tobytes()],
                "dq": [[6], bytes(48)],
            }
        ),
        _pack(
            {
                "_type": "RobotStateMsg",
                "_v": 1,
                "robot": "r",
                "t": float("inf"),
                "q": [[6], bytes(48)],
                "dq": [[6], bytes(48)],
            }
        ),
        msgpack.packb(msgpack.ExtType(5, b"abc")),
        msgpack.packb({"_type": "JobSubmit", "_v": 1, "spec": {"t": msgpack.ExtType(1, b"x")}}),
        b"\x91" * 5000 + b"\xc0",  # 5000 nested arrays
        _pack(
            {"_type": "JobSubmit", "_v": 1, "spec": {"a": [[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]]}}
        ),
        b"\xdd\xff\xff\xff\xff",  # array32 claiming 4 G elements
        b"\xdb\x7f\xff\xff\xff" + b"a" * 10,  # str32 claiming 2 GiB
        b"\xa3\xff\xfe\xfd",  # invalid UTF-8
    ],
)
def test_malformed_bytes_raise_protocol_error(data: bytes) -> None:
    with pytest.raises(ProtocolError):
        m.decode(data)


def test_oversized_message_is_rejected_before_unpacking() -> None:
    data = _pack({"_type": "JobSubmit", "_v": 1, "spec": {"x": b"\0" * (m.MAX_MESSAGE_BYTES + 1)}})
    with pytest.raises(ProtocolError, match="exceeds"):
        m.decode(data)
    huge = np.zeros((m.MAX_PATH_WAYPOINTS + 1, 6))
    with pytest.raises(ProtocolError):
        m.PlanMsg("r1", 1, "", "", 0, "RM", huge)


def test_wrong_expected_type() -> None:
    with pytest.raises(ProtocolError, match="instead"):
        m.JobAccepted.decode(m.JobRejected("no").encode())


def test_non_bytes_input() -> None:
    with pytest.raises(ProtocolError):
        m.decode("a string")  # type: ignore[arg-type]


_SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_SETTINGS
@given(st.binary(max_size=512))
def test_random_bytes_only_ever_raise_protocol_error(data: bytes) -> None:
    try:
        m.decode(data)
    except ProtocolError:
        pass


_ENCODED = [x.encode() for x in examples()]


@_SETTINGS
@given(st.sampled_from(_ENCODED), st.data())
def test_truncations_and_bit_flips_only_raise_protocol_error(data: bytes, draw) -> None:
    cut = draw.draw(st.integers(0, len(data) - 1))
    with pytest.raises(ProtocolError):
        m.decode(data[:cut])
    pos = draw.draw(st.integers(0, len(data) - 1))
    flip = draw.draw(st.integers(1, 255))
    mutated = data[:pos] + bytes([data[pos] ^ flip]) + data[pos + 1 :]
    try:
        back = m.decode(mutated)
    except ProtocolError:
        return
    assert isinstance(back, m.Message)  # a flip that still decodes is a valid message


_msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=4), children, max_size=4)
    ),
    max_leaves=20,
)


@_SETTINGS
@given(st.sampled_from(examples()), st.data())
def test_field_replaced_by_any_value_only_raises_protocol_error(msg: m.Message, draw) -> None:
    raw = _raw(msg)
    name = draw.draw(st.sampled_from(sorted(k for k in raw if not k.startswith("_"))))
    raw[name] = draw.draw(_msgpack_values)
    try:
        data = _pack(raw)
    except (OverflowError, ValueError):
        return  # not representable in MessagePack: cannot reach the wire
    try:
        back = m.decode(data)
    except ProtocolError:
        return
    assert type(back) is type(msg)


@_SETTINGS
@given(
    st.integers(1, 40).flatmap(
        lambda rows: st.lists(
            st.floats(-10, 10, allow_nan=False), min_size=rows * 6, max_size=rows * 6
        )
    ),
    st.integers(0, 2**64 - 1),
    st.sampled_from(list(m.SubtaskType)),
    st.floats(1e-6, 1.0),
)
def test_plan_round_trip_property(values, seq, subtask, speed) -> None:
    path = np.array(values).reshape(-1, 6)
    msg = m.PlanMsg("r1", seq, "j1", "t1", 3, subtask, path, speed_scale=speed)
    assert m.decode(msg.encode()) == msg


# ---------------------------------------------------------------------------- keys


def test_key_builders() -> None:
    assert keys.job_submit("deburr") == "multiflex/deburr/jobs/submit"
    assert keys.job_status("deburr", "j1") == "multiflex/deburr/jobs/j1/status"
    assert keys.robot_plan("deburr", "r1") == "multiflex/deburr/robots/r1/plan"
    assert keys.robot_state("deburr", "r1") == "multiflex/deburr/robots/r1/state"
    assert keys.robot_event("deburr", "r2") == "multiflex/deburr/robots/r2/event"
    assert keys.telemetry("deburr", "planner") == "multiflex/deburr/telemetry/planner"
    assert keys.alive("deburr", "emu_r1") == "multiflex/deburr/alive/emu_r1"
    assert keys.monitor("deburr") == "multiflex/deburr/cell/monitor"
    assert keys.robot_state_all("deburr") == "multiflex/deburr/robots/*/state"
    assert keys.alive_all("deburr") == "multiflex/deburr/alive/*"
    assert keys.cell_all("deburr") == "multiflex/deburr/**"


@pytest.mark.parametrize(
    "bad", ["", "a/b", "*", "a*", "$x", "a$", "a b", "@adm", "?", "#", "é", "x" * 65, 5, None]
)
def test_bad_names_are_rejected(bad) -> None:
    assert not keys.is_valid_name(bad)
    with pytest.raises(ProtocolError):
        keys.robot_plan("deburr", bad)
    with pytest.raises(ProtocolError):
        keys.job_submit(bad)


@pytest.mark.parametrize(
    ("key", "kind", "name"),
    [
        ("multiflex/c/jobs/submit", keys.KeyKind.JOB_SUBMIT, ""),
        ("multiflex/c/jobs/j9/status", keys.KeyKind.JOB_STATUS, "j9"),
        ("multiflex/c/robots/r1/plan", keys.KeyKind.ROBOT_PLAN, "r1"),
        ("multiflex/c/robots/r1/state", keys.KeyKind.ROBOT_STATE, "r1"),
        ("multiflex/c/robots/r2/event", keys.KeyKind.ROBOT_EVENT, "r2"),
        ("multiflex/c/telemetry/lp", keys.KeyKind.TELEMETRY, "lp"),
        ("multiflex/c/alive/emu_r1", keys.KeyKind.ALIVE, "emu_r1"),
        ("multiflex/c/cell/monitor", keys.KeyKind.MONITOR, ""),
    ],
)
def test_parse_key(key: str, kind: keys.KeyKind, name: str) -> None:
    parsed = keys.parse_key(key)
    assert parsed == keys.ParsedKey(kind, "c", name)


@pytest.mark.parametrize(
    "key",
    [
        "",
        "other/c/jobs/submit",
        "multiflex/c",
        "multiflex/c/robots/r1/foo",
        "multiflex/c/robots/*/state",
    ],
)
def test_parse_key_rejects_foreign_keys(key: str) -> None:
    with pytest.raises(ProtocolError):
        keys.parse_key(key)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=70))
def test_name_validation_never_lets_separators_through(name: str) -> None:
    if keys.is_valid_name(name):
        assert not any(c in name for c in "/*$?#@ \t\n")
        assert keys.parse_key(keys.robot_state("c", name)).name == name


def test_seven_joint_messages_round_trip() -> None:
    """A message carries its robot's joint count (a Panda: 7); the receiver checks it."""
    path = np.linspace(0.0, 1.0, 21).reshape(3, 7)
    plan = m.PlanMsg("panda", 3, "j", "t", 0, "RM", path)
    back = m.decode(plan.encode())
    assert isinstance(back, m.PlanMsg) and back.path.shape == (3, 7)
    np.testing.assert_array_equal(back.path, path)
    s = m.RobotStateMsg("panda", 1.0, np.arange(7.0), np.zeros(7))
    s2 = m.decode(s.encode())
    assert isinstance(s2, m.RobotStateMsg) and s2.q.shape == (7,)
    np.testing.assert_array_equal(s2.q, np.arange(7.0))


def test_plan_msg_carries_every_command_field() -> None:
    from multiflex_core.coordinator import PlanCommand

    path = np.array([np.zeros(6), np.full(6, 0.2)])
    park = PlanCommand(
        "r1", 9, m.SubtaskType.RM, path, True, 1.7, -1.0, "", -1, holding=None, park=True
    )
    msg = m.plan_msg(park, seq=42, job_id="j000001", holding=True, nq=6)
    assert (msg.seq, msg.job_id, msg.task_id, msg.subtask_index) == (42, "j000001", "", -1)
    assert msg.park and not msg.waiting and msg.holding and msg.reactive
    assert msg.speed_scale == 1.0 and msg.duration_s == 0.0  # clamped into range
    np.testing.assert_array_equal(msg.path, path)
    hold = PlanCommand(
        "r2", 3, m.SubtaskType.IDLE, np.zeros(6), True, 1.0, 0.5, "t" * 300, 2, waiting=True
    )
    msg = m.plan_msg(hold, seq=1, job_id="", holding=False)
    assert msg.waiting and not msg.park and msg.subtask is m.SubtaskType.IDLE
    assert msg.path.shape == (1, 6) and len(msg.task_id) == m.MAX_ID_LEN
    assert m.PlanMsg.decode(msg.encode()).waiting
    bad = dataclasses.replace(hold, path=np.full((2, 6), np.nan))
    with pytest.raises(ProtocolError):
        m.plan_msg(bad, seq=2, job_id="", holding=False)
