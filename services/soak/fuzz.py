"""Bad-input generators for the decoder fuzz tests (``tests/services/test_fuzz_decoders.py``)
and the fuzz bench (``tests/bench/bench_fuzz.py``).

Every generator draws from an ``np.random.Generator`` it is handed (reproducible for a
seed) and starts from *valid* inputs, so that the cases reach deep into each decoder:

* **bytes cases** (:meth:`CaseGenerator.bytes_case`): random bytes; truncations,
  bit flips, byte insertions / deletions and splices of valid encodings; MessagePack
  headers declaring huge sizes (a 4 GiB string, a 4-billion-element array); deep
  nesting (thousands of nested arrays / maps); wrong top-level types; valid MessagePack
  with one field replaced by a wrong type, NaN / ±inf, an out-of-range integer, a huge
  string, a nested structure, or removed, or an unknown field added;
* **object cases** (:meth:`CaseGenerator.object_case`): a valid map (a job) with one node
  anywhere replaced, removed or duplicated the same ways, or nested deeply;
* **text cases** (:meth:`CaseGenerator.text_case`): a valid TOML file truncated,
  with characters inserted / deleted, or lines shuffled, or random bytes.

:func:`classify` runs one decoder on one case and says whether it decoded or raised one
of the expected errors; any other exception propagates (a fuzz failure).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "HUGE_HEADERS",
    "SPECIAL_VALUES",
    "CaseGenerator",
    "classify",
    "deep_nesting",
    "message_pool",
    "small_job",
    "valid_datagrams",
    "valid_messages",
]

SPECIAL_VALUES: tuple[Any, ...] = (
    None, True, False, 0, -1, 1, 2**31, 2**32, 2**63 - 1, -(2**63), 2**64 - 1, 0.0, -0.0, 1e308,
    -1e308, 5e-324, math.nan, math.inf, -math.inf, "", "x" * 300, "é" * 5000, "\x00", b"",
    b"\xff" * 64, [], [1, 2, 3], [[[[]]]], {}, {"a": 1}, {"": None}, [math.nan] * 6,
    [0.0] * 5, [0.0] * 7, [[0.0] * 6] * 3, "nan", "1e999",
)  # fmt: skip
"""Values of every wrong type and edge: the replacements of the structured cases."""

HUGE_HEADERS: tuple[bytes, ...] = (
    b"\xdb\xff\xff\xff\xff",  # str 32: 4 GiB
    b"\xc6\xff\xff\xff\xff",  # bin 32
    b"\xdd\xff\xff\xff\xff",  # array 32: 4 G elements
    b"\xdf\xff\xff\xff\xff",  # map 32
    b"\xc9\xff\xff\xff\xff\x01",  # ext 32
    b"\x81\xa5_type\xdb\x7f\xff\xff\xff",  # {"_type": <2 GiB string>}
    b"\x93\xcd\x4d\x46\x01\xdd\x00\x10\x00\x00",  # datagram header then a 1M-element array
)
"""MessagePack headers that declare sizes far beyond the data (no allocation may follow)."""


def deep_nesting(depth: int, kind: str = "array") -> bytes:
    """MessagePack of ``depth`` nested one-element arrays (or maps ``{"a": …}``) around nil."""
    unit = b"\x91" if kind == "array" else b"\x81\xa1a"
    return unit * depth + b"\xc0"


def valid_datagrams() -> list[bytes]:
    """One valid controller datagram of every type."""
    from multiflex_core.protocol import datagram as dg

    q = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6]
    return [
        dg.encode_hello(7, "r1"),
        dg.encode_welcome(7, 123, "r1", 0.004, q),
        dg.encode_setpoint(123, 42, 1.25, q),
        dg.encode_reset(123),
        dg.encode_bye(123),
        dg.encode_state(123, 9, 42, 0, 1.5, q, [0.0] * 6, 0, 0, [0] * len(dg.COUNTER_NAMES)),
    ]


def valid_messages() -> dict[str, bytes]:
    """One valid encoding of every Zenoh message type (by type name)."""
    from multiflex_core.protocol import messages as m

    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    msgs: list[m.Message] = [
        m.JobSubmit(
            {"tasks": [{"id": "a", "subtasks": [{"type": "Idle", "duration_s": 1.0}]}]}, "fuzz"
        ),
        m.JobAccepted("j000001"),
        m.JobRejected("task 'a': bad", "a", "subtasks"),
        m.JobStatus("j000001", m.JobState.RUNNING, {"a": m.TaskState.RUNNING}, 0.5, None, ""),
        m.PlanMsg("r1", 3, "j000001", "a", 0, m.SubtaskType.RM, np.vstack([q, q + 0.1])),
        m.RobotStateMsg("r1", 12.5, q, q * 0, 3, 0.4, m.RobotStatus.EXECUTING, False),
        m.RobotEvent("r1", m.EventKind.SUBTASK_DONE, 3, 12.5, "outcome=pass"),
        m.Telemetry("local_planner", 12.5, {"wake_late_us_p50": 1.5}, {"cycles": 100}),
        m.MonitorMsg(12.5, 0.21, 0.08, "r1:l5|r2:l4", "r1:finger|wheel", 0),
    ]
    return {type(x).__name__: x.encode() for x in msgs}


def small_job(home_deg: Sequence[float]) -> dict[str, Any]:
    """A small valid job using most features (joint goals: no IK in the parser)."""
    home = [float(x) for x in home_deg]
    return {
        "job": {"name": "small"},
        "parameters": {"hold": 0.5},
        "events": [{"name": "go", "at_s": 1.0}],
        "tasks": [
            {
                "id": "a",
                "robots": ["r1"],
                "subtasks": [
                    {
                        "type": "RM",
                        "goal": {"joints_deg": [h + 10.0 for h in home]},
                        "label": "out",
                    },
                    {"type": "Idle", "duration_s": "{hold}"},
                    {"type": "NRM", "waypoints_deg": [home], "speed": 0.5, "bundle": "b"},
                    {
                        "type": "NMA",
                        "action": "inspect",
                        "duration_s": 1.0,
                        "outcomes": ["pass", "reject"],
                        "bundle": "b",
                    },
                ],
            },
            {
                "id": "b",
                "depends_on": ["a"],
                "wait_event": "go",
                "run_if": {"task": "a", "outcome": "pass"},
                "subtasks": [{"type": "RM", "goal": {"joints_deg": home}}],
            },
        ],
    }


def message_pool(name: str | None, jobs: Sequence[dict[str, Any]] = ()) -> list[bytes]:
    """Valid encodings a case for decoder ``name`` starts from (None: every type, for the
    generic decoder); ``jobs`` add JobSubmit encodings of those job maps."""
    from multiflex_core.protocol import messages as m

    msgs = valid_messages()
    subs = [m.JobSubmit(j, "fuzz").encode() for j in jobs]
    if name is None:
        return [*msgs.values(), *subs]
    if name == "JobSubmit":
        return [msgs[name], *subs]
    return [msgs[name]]


def classify(
    fn: Callable[[Any], Any], case: Any, errors: tuple[type[BaseException], ...]
) -> tuple[str, Any]:
    """Run ``fn(case)``: ``("ok", result)`` or ``("error", exc)`` for an expected error.

    Any other exception propagates. An expected error must carry a message.
    """
    try:
        return "ok", fn(case)
    except errors as exc:
        if not str(exc).strip():
            raise AssertionError(
                f"{type(exc).__name__} without a message for {case!r:.200}"
            ) from exc
        return "error", exc


class CaseGenerator:
    """Malformed variants of valid inputs (see the module docstring).

    Args:
        rng: the random generator (seeded by the caller).
        valid_bytes: valid encodings (for the bytes cases).
        valid_objects: valid maps / lists (for the object cases and structured bytes
            cases); defaults to the decoded ``valid_bytes``.
        max_random_len: longest random payload [bytes].
        huge_len: length of the occasional oversized payload [bytes] (0: none).
    """

    def __init__(
        self,
        rng: np.random.Generator,
        valid_bytes: Sequence[bytes] = (),
        valid_objects: Sequence[Any] | None = None,
        max_random_len: int = 600,
        huge_len: int = 0,
    ) -> None:
        self.rng = rng
        self.valid_bytes = list(valid_bytes)
        if valid_objects is None:
            valid_objects = [msgpack.unpackb(b, raw=False) for b in self.valid_bytes]
        self.valid_objects = list(valid_objects)
        self.max_random_len = max_random_len
        self.huge_len = huge_len

    # ------------------------------------------------------------------ helpers

    def _pick(self, seq: Sequence[Any]) -> Any:
        return seq[int(self.rng.integers(len(seq)))]

    def _random_bytes(self, n: int | None = None) -> bytes:
        if n is None:
            n = int(self.rng.integers(0, self.max_random_len + 1))
        return self.rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()

    def random_value(self, depth: int = 0) -> Any:
        """A random MessagePack-able value (nested up to 3 levels)."""
        k = int(self.rng.integers(9 if depth < 3 else 6))
        if k == 0:
            return self._pick(SPECIAL_VALUES)
        if k == 1:
            return int(self.rng.integers(-(2**62), 2**62))
        if k == 2:
            return float(self.rng.normal() * 10 ** int(self.rng.integers(-5, 300)))
        if k == 3:
            return "".join(
                chr(int(c))
                for c in self.rng.integers(32, 0x2FF, size=int(self.rng.integers(0, 40)))
            )
        if k == 4:
            return self._random_bytes(int(self.rng.integers(0, 64)))
        if k == 5:
            return bool(self.rng.integers(2))
        if k in (6, 7):
            return [self.random_value(depth + 1) for _ in range(int(self.rng.integers(0, 8)))]
        return {
            f"k{int(self.rng.integers(100))}": self.random_value(depth + 1)
            for _ in range(int(self.rng.integers(0, 5)))
        }

    def _replacement(self) -> Any:
        return self._pick(SPECIAL_VALUES) if self.rng.random() < 0.6 else self.random_value()

    def _nodes(
        self,
        obj: Any,
        path: tuple[Any, ...] = (),
        out: list[tuple[Any, ...]] | None = None,
        depth: int = 0,
    ) -> list[tuple[Any, ...]]:
        out = [] if out is None else out
        out.append(path)
        if depth > 12 or len(out) > 5000:
            return out
        if isinstance(obj, dict):
            for k, v in obj.items():
                self._nodes(v, (*path, k), out, depth + 1)
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                self._nodes(v, (*path, i), out, depth + 1)
        return out

    def mutate_object(self, obj: Any) -> tuple[str, Any]:
        """One structural mutation of a deep copy of ``obj``: ``(kind, mutated)``."""
        obj = copy.deepcopy(obj)
        nodes = [p for p in self._nodes(obj) if p]
        if not nodes:
            return "replace_root", self._replacement()
        path = self._pick(nodes)
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        r = self.rng.random()
        if r < 0.5:
            parent[key] = self._replacement()
            return "replace", obj
        if r < 0.65:
            if isinstance(parent, dict):
                del parent[key]
            else:
                parent.pop(key)
            return "remove", obj
        if r < 0.75 and isinstance(parent, dict):
            parent[f"unknown_{int(self.rng.integers(1000))}"] = self._replacement()
            return "unknown_field", obj
        if r < 0.85:
            deep: Any = None
            for _ in range(int(self.rng.integers(20, 200))):
                deep = [deep] if self.rng.random() < 0.5 else {"a": deep}
            parent[key] = deep
            return "deep", obj
        if r < 0.93 and isinstance(parent, list):
            parent.extend([copy.deepcopy(parent[key])] * int(self.rng.integers(1, 50)))
            return "duplicate", obj
        if isinstance(parent[key], str):
            parent[key] = parent[key] * int(self.rng.integers(50, 400))
            return "long_string", obj
        parent[key] = self._replacement()
        return "replace", obj

    # ------------------------------------------------------------------ cases

    def bytes_case(self) -> tuple[str, bytes]:
        """One malformed (or occasionally still valid) payload: ``(kind, bytes)``."""
        rng = self.rng
        r = rng.random()
        if r < 0.12 or not self.valid_bytes:
            return "random", self._random_bytes()
        base = self._pick(self.valid_bytes)
        if r < 0.24:
            return "truncated", base[: int(rng.integers(0, max(1, len(base))))]
        if r < 0.36:
            b = bytearray(base)
            for _ in range(int(rng.integers(1, 4))):
                i = int(rng.integers(len(b)))
                b[i] ^= 1 << int(rng.integers(8))
            return "bit_flip", bytes(b)
        if r < 0.44:
            b = bytearray(base)
            i = int(rng.integers(len(b) + 1))
            if rng.random() < 0.5 and len(b) > 1:
                del b[i : i + int(rng.integers(1, 8))]
                return "deleted", bytes(b)
            b[i:i] = self._random_bytes(int(rng.integers(1, 16)))
            return "inserted", bytes(b)
        if r < 0.50:
            other = self._pick(self.valid_bytes)
            return "splice", base[: int(rng.integers(len(base) + 1))] + other[
                int(rng.integers(len(other) + 1)) :
            ]
        if r < 0.56:
            return "huge_header", self._pick(HUGE_HEADERS) + self._random_bytes(
                int(rng.integers(0, 32))
            )
        if r < 0.62:
            return "deep", deep_nesting(
                int(rng.integers(100, 20_000)), "array" if rng.random() < 0.5 else "map"
            )
        if r < 0.66:
            return "top_type", msgpack.packb(
                self._pick([None, 1, 1.5, "text", b"bin", [], [1, 2], True])
            )
        if r < 0.68 and self.huge_len:
            return "oversized", base + b"\x00" * self.huge_len
        # structured: valid MessagePack of a mutated valid object
        for _ in range(10):
            kind, obj = self.mutate_object(self._pick(self.valid_objects))
            try:
                return kind, msgpack.packb(obj, use_bin_type=True)
            except (TypeError, ValueError, OverflowError):  # msgpack cannot hold it
                continue
        return "random", self._random_bytes()

    def object_case(self) -> tuple[str, Any]:
        """A mutated valid object (e.g. a job map): ``(kind, object)``."""
        r = self.rng.random()
        if r < 0.05:
            return "random_value", self.random_value()
        if r < 0.10:
            return "wrong_top", self._pick([None, 1, "job", [], [{}], b"x", math.nan])
        obj = self._pick(self.valid_objects)
        n = 1 if r < 0.8 else int(self.rng.integers(2, 6))
        kind = ""
        for _ in range(n):
            kind, obj = self.mutate_object(obj)
        return kind if n == 1 else f"multi_{kind}", obj

    def text_case(self, valid_texts: Sequence[str]) -> tuple[str, bytes]:
        """A damaged text file (a job TOML): ``(kind, file bytes)``."""
        rng = self.rng
        text = self._pick(valid_texts)
        r = rng.random()
        if r < 0.15:
            return "random", self._random_bytes()
        if r < 0.35:
            return "truncated", text[: int(rng.integers(len(text) + 1))].encode()
        if r < 0.55:
            chars = list(text)
            for _ in range(int(rng.integers(1, 6))):
                i = int(rng.integers(len(chars) + 1))
                chars.insert(
                    i,
                    self._pick(
                        [
                            '"',
                            "[",
                            "]",
                            "{",
                            "}",
                            "=",
                            "\n",
                            ",",
                            "nan",
                            "inf",
                            "1e999",
                            "\x00",
                            "é",
                            "#",
                        ]
                    ),
                )
            return "inserted", "".join(chars).encode("utf-8", "surrogatepass")
        if r < 0.70:
            lines = text.splitlines()
            i, j = int(rng.integers(len(lines))), int(rng.integers(len(lines)))
            lines[i], lines[j] = lines[j], lines[i]
            return "swapped_lines", "\n".join(lines).encode()
        if r < 0.80:
            b = bytearray(text.encode())
            b[int(rng.integers(len(b)))] = int(rng.integers(128, 256))
            return "bad_utf8", bytes(b)
        if r < 0.90:
            lines = text.splitlines()
            i = int(rng.integers(len(lines)))
            for v in ("= nan", "= inf", "= -1e400", '= "x"', "= []", "= {}", "= true", "= 1e308"):
                if "=" in lines[i] and rng.random() < 0.3:
                    lines[i] = lines[i].split("=", 1)[0] + v
                    break
            return "wrong_value", "\n".join(lines).encode()
        return "deep", ("a = " + "[" * int(rng.integers(100, 5000)) + "]" * 3).encode()
