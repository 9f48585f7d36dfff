"""The sub-task semantics table (multiflex_core.subtasks): DESIGN.md's table as data, one
enum for the core, the coordinator and the wire."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from multiflex_core import coordinator, tasks
from multiflex_core.protocol import messages as m
from multiflex_core.subtasks import SEMANTICS, Reservation, SubtaskType, is_reactive


def test_table_is_designs_table() -> None:
    assert set(SEMANTICS) == set(SubtaskType)
    rows = {k: (s.moves, s.global_path, s.reactive, s.reservation) for k, s in SEMANTICS.items()}
    assert rows == {
        SubtaskType.IDLE: (False, False, True, Reservation.NONE),
        SubtaskType.RM: (True, True, True, Reservation.GOAL),
        SubtaskType.NRM: (True, False, False, Reservation.SWEPT),
        SubtaskType.NMA: (False, False, False, Reservation.POSE),
    }
    assert [k for k in SubtaskType if is_reactive(k)] == [SubtaskType.IDLE, SubtaskType.RM]
    assert SubtaskType.NRM.semantics is SEMANTICS[SubtaskType.NRM]
    with pytest.raises(TypeError):
        SEMANTICS[SubtaskType.RM] = SEMANTICS[SubtaskType.NRM]  # type: ignore[index]
    with pytest.raises(dataclasses.FrozenInstanceError):
        SEMANTICS[SubtaskType.RM].reactive = False  # type: ignore[misc]


def test_one_enum_everywhere_and_the_wire_values_unchanged() -> None:
    assert tasks.SubtaskType is SubtaskType is m.SubtaskType
    assert [k.value for k in SubtaskType] == ["Idle", "RM", "NRM", "NMA"]  # the wire strings
    assert [k.label for k in SubtaskType] == ["Idle", "RM", "NRM", "NMA"]
    assert coordinator.is_reactive is is_reactive
    for k in SubtaskType:
        assert m.PlanMsg.default_reactive(k) is k.reactive
        msg = m.PlanMsg("r1", 1, "", "t", 0, k, np.zeros((1, 6)))
        assert msgpack.unpackb(msg.encode())["subtask"] == k.value
        assert m.PlanMsg.decode(msg.encode()).subtask is k
