"""Recording multiflex traffic into MCAP files, and reading it back.

Who writes a recording
----------------------
* ``multiflex simulate … --record FILE.mcap``: :class:`SimRecorder`, a probe of
  :meth:`multiflex_core.sim.Simulation.run`, turns the lockstep simulation into the same
  messages the running stack publishes (plans, robot states, events, job status, planner
  and local-planner telemetry, cell-monitor samples), stamped with *virtual* time.
* The running stack: ``python -m services.recorder --cell CELL --zenoh-config CFG
  --name recorder --out FILE.mcap`` (a supervisor child, see ``deploy/manifest.toml``)
  subscribes to ``multiflex/<cell>/**`` and writes every sample as it arrives, stamped
  with the wall clock at arrival.

Either way :func:`iter_recording` reads it back and ``multiflex replay`` publishes it
again over Zenoh; ``multiflex report`` and ``multiflex view --replay`` work on it.

File layout (MCAP, https://mcap.dev — opens in Foxglove as is)
--------------------------------------------------------------
* one **channel per Zenoh key**: ``topic`` is the key expression the message was (or
  would have been) published on, e.g. ``multiflex/deburr/robots/r1/state``;
  ``message_encoding = "json"``; channel metadata ``multiflex.type`` (the message class
  of :mod:`multiflex_core.protocol.messages`) and ``multiflex.wire_version``;
* one **schema per message type**: name ``multiflex.<Type>`` (``multiflex.PlanMsg``),
  ``encoding = "jsonschema"``, data = a JSON Schema (draft 2020-12) generated from the
  message dataclass (:func:`json_schema`);
* **message data** = one UTF-8 JSON object with the message's fields (the wire map
  without ``_type`` / ``_v``): enums as their string values, arrays as nested lists
  (``path`` is ``[[q1..q6], …]`` [rad]). Floats are written with Python's shortest
  round-trip repr and every float of a message is finite, so
  :func:`message_from_json` rebuilds a message equal to the recorded one (bit-exact);
* ``log_time`` = ``publish_time`` [ns]: virtual time since the job started for a
  simulation (metadata ``time_base = "virtual"``), wall-clock epoch time at arrival for
  a live recording (``time_base = "wall"``);
* one metadata record ``multiflex`` (``source``, ``cell``, ``time_base``, and for a
  simulation ``cell_file``, ``job_file``, ``mode``, ``seed``), and on finish a metadata
  record ``multiflex.summary`` holding the run's summary JSON (``{"json": "…"}``) when
  the recorder knows it;
* a sample that does not decode as a multiflex message is kept on its key with the
  schema ``multiflex.Undecodable`` (``{"error", "payload_base64"}``).

Chunks are zstd-compressed, 256 KiB (a killed recorder loses at most the open chunk; a
file without its summary section is still read by :func:`iter_recording`).
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import json
import logging
import math
import types
import typing
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from multiflex_core.errors import ProtocolError
from multiflex_core.protocol import keys
from multiflex_core.protocol import messages as m

if TYPE_CHECKING:  # pragma: no cover
    from multiflex_core.sim import Simulation

log = logging.getLogger(__name__)

__all__ = [
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "McapRecorder",
    "RecordedMessage",
    "ReplayStats",
    "SimRecorder",
    "iter_recording",
    "json_schema",
    "message_from_json",
    "message_to_json",
    "read_metadata",
    "read_summary",
    "replay",
]

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
SCHEMA_PREFIX = "multiflex."
UNDECODABLE = "Undecodable"
META_NAME = "multiflex"
SUMMARY_META_NAME = "multiflex.summary"
CHUNK_SIZE = 256 * 1024


# ------------------------------------------------------------------ JSON <-> messages


def message_to_json(msg: m.Message) -> dict[str, Any]:
    """The message's fields as a JSON-able dict (enums as strings, arrays as lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        v = getattr(msg, f.name)
        out[f.name] = _jsonable(v)
    return out


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, StrEnum):
        return v.value
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, bytes):
        return base64.b64encode(v).decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def message_from_json(type_name: str, data: Mapping[str, Any]) -> m.Message:
    """Rebuild (and validate) a message from its JSON fields.

    Raises:
        ProtocolError: unknown type or invalid fields.
    """
    cls = m.MESSAGE_TYPES.get(type_name)
    if cls is None:
        raise ProtocolError("recording", f"unknown message type {type_name!r}")
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs = {k: v for k, v in data.items() if k in known}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ProtocolError(type_name, f"missing field(s): {exc}") from None


_SCHEMA_CACHE: dict[str, dict[str, Any]] = {}


def _type_schema(tp: Any, name: str, array_fields: frozenset[str]) -> dict[str, Any]:
    if name in array_fields:
        if name == "path":
            return {
                "type": "array",
                "description": "waypoints (m, 6) [rad]",
                "items": {
                    "type": "array",
                    "items": {"type": "number"},
                    "minItems": 6,
                    "maxItems": 6,
                },
            }
        return {"type": "array", "items": {"type": "number"}, "minItems": 6, "maxItems": 6}
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        subs = [_type_schema(a, name, array_fields) for a in args]
        return {"anyOf": subs}
    if tp is type(None):
        return {"type": "null"}
    if isinstance(tp, type) and issubclass(tp, StrEnum):
        return {"type": "string", "enum": [e.value for e in tp]}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if tp is str:
        return {"type": "string"}
    if origin is dict:
        vs = _type_schema(args[1], name, array_fields) if len(args) == 2 else {}
        if args and len(args) == 2 and args[1] is Any:
            vs = {}
        return {"type": "object", "additionalProperties": vs or True}
    return {}


def json_schema(type_name: str) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of one message type's JSON form."""
    if type_name in _SCHEMA_CACHE:
        return _SCHEMA_CACHE[type_name]
    if type_name == UNDECODABLE:
        schema: dict[str, Any] = {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": SCHEMA_PREFIX + UNDECODABLE,
            "type": "object",
            "properties": {"error": {"type": "string"}, "payload_base64": {"type": "string"}},
        }
        _SCHEMA_CACHE[type_name] = schema
        return schema
    cls = m.MESSAGE_TYPES[type_name]
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    required: list[str] = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        props[f.name] = _type_schema(hints.get(f.name, Any), f.name, cls._ARRAY_FIELDS)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    doc = (cls.__doc__ or "").strip().splitlines()
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": SCHEMA_PREFIX + type_name,
        "description": doc[0] if doc else type_name,
        "type": "object",
        "properties": props,
        "required": required,
    }
    _SCHEMA_CACHE[type_name] = schema
    return schema


# ------------------------------------------------------------------------ writing


class McapRecorder:
    """Writes multiflex messages into an MCAP file (layout: module docstring).

    Args:
        path: the output file (parent directories are created).
        metadata: string values for the ``multiflex`` metadata record.
    """

    def __init__(self, path: str | Path, metadata: Mapping[str, Any] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="multiflex-recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.count = 0
        self.undecodable = 0
        self.closed = False
        meta = {"source": "unknown", "wire_version": str(m.WIRE_VERSION)}
        meta.update({k: str(v) for k, v in (metadata or {}).items()})
        self._writer.add_metadata(META_NAME, meta)

    def _channel(self, key: str, type_name: str) -> int:
        ch_key = key + "\0" + type_name
        cid = self._channels.get(ch_key)
        if cid is not None:
            return cid
        sid = self._schemas.get(type_name)
        if sid is None:
            data = json.dumps(json_schema(type_name), separators=(",", ":")).encode()
            sid = self._writer.register_schema(SCHEMA_PREFIX + type_name, SCHEMA_ENCODING, data)
            self._schemas[type_name] = sid
        cid = self._writer.register_channel(
            key,
            MESSAGE_ENCODING,
            sid,
            {"multiflex.type": type_name, "multiflex.wire_version": str(m.WIRE_VERSION)},
        )
        self._channels[ch_key] = cid
        return cid

    def _add(self, key: str, type_name: str, data: dict[str, Any], t_ns: int) -> None:
        cid = self._channel(key, type_name)
        seq = self._seq.get(cid, 0) + 1
        self._seq[cid] = seq
        payload = json.dumps(data, separators=(",", ":"), allow_nan=False).encode()
        t = max(0, int(t_ns))
        self._writer.add_message(cid, log_time=t, data=payload, publish_time=t, sequence=seq)
        self.count += 1

    def write(self, key: str, msg: m.Message, t_ns: int) -> None:
        """Record one message published on ``key`` at ``t_ns`` [ns]."""
        if self.closed:
            return
        self._add(key, type(msg).__name__, message_to_json(msg), t_ns)

    def write_payload(self, key: str, payload: bytes, t_ns: int) -> None:
        """Record a wire payload (MessagePack); undecodable bytes are kept as such."""
        if self.closed:
            return
        try:
            msg = m.decode(payload, allow_unknown=True)
        except ProtocolError as exc:
            self.undecodable += 1
            self._add(
                key,
                UNDECODABLE,
                {"error": str(exc)[:1000], "payload_base64": base64.b64encode(payload).decode()},
                t_ns,
            )
            return
        self.write(key, msg, t_ns)

    def add_summary(self, summary: Mapping[str, Any]) -> None:
        """Store the run's summary (a metadata record ``multiflex.summary``)."""
        if not self.closed:
            self._writer.add_metadata(SUMMARY_META_NAME, {"json": json.dumps(summary)})

    def close(self) -> None:
        """Finish the file (summary section, index). Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._fh.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------ reading


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One recorded message.

    Attributes:
        key: the Zenoh key it was published on.
        type: message type name (``"PlanMsg"``; ``"Undecodable"`` for kept garbage).
        log_time_ns: the recording's timestamp [ns].
        data: the JSON fields.
    """

    key: str
    type: str
    log_time_ns: int
    data: dict[str, Any]

    def message(self) -> m.Message:
        """The validated message (raises ProtocolError for ``Undecodable``)."""
        return message_from_json(self.type, self.data)

    def payload(self) -> bytes:
        """The wire (MessagePack) bytes to publish again."""
        if self.type == UNDECODABLE:
            return base64.b64decode(self.data.get("payload_base64", ""))
        return self.message().encode()


def _reader(fh: IO[bytes]) -> Any:
    from mcap.reader import make_reader

    return make_reader(fh)


def iter_recording(path: str | Path, topics: list[str] | None = None) -> Iterator[RecordedMessage]:
    """The messages of a recording in log-time order.

    Works on a file whose recorder was killed (no summary section): then the records are
    read sequentially in file order.
    """
    with Path(path).open("rb") as fh:
        reader = _reader(fh)
        try:
            it = reader.iter_messages(topics=topics, log_time_order=True)
            first = next(it, None)
        except Exception:  # no summary / index: stream it
            fh.seek(0)
            it = _stream_messages(fh, topics)
            first = next(it, None)
        if first is None:
            return
        yield _to_recorded(*first)
        for schema, channel, message in it:
            yield _to_recorded(schema, channel, message)


def _stream_messages(fh: IO[bytes], topics: list[str] | None) -> Iterator[tuple[Any, Any, Any]]:
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    try:
        for rec in StreamReader(fh, skip_magic=False).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or (topics and ch.topic not in topics):
                    continue
                yield schemas.get(ch.schema_id), ch, rec
    except Exception as exc:  # truncated tail of a killed recorder
        log.warning("recording ends early: %s", exc)


def _to_recorded(schema: Any, channel: Any, message: Any) -> RecordedMessage:
    type_name = channel.metadata.get("multiflex.type") or (
        schema.name[len(SCHEMA_PREFIX) :] if schema is not None else UNDECODABLE
    )
    try:
        data = json.loads(message.data)
    except ValueError:
        data = {"error": "not JSON", "payload_base64": base64.b64encode(message.data).decode()}
        type_name = UNDECODABLE
    return RecordedMessage(channel.topic, type_name, int(message.log_time), data)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """All metadata records of a recording, by name (empty when unreadable)."""
    out: dict[str, dict[str, str]] = {}
    with Path(path).open("rb") as fh:
        try:
            for rec in _reader(fh).iter_metadata():
                out[rec.name] = dict(rec.metadata)
            return out
        except Exception:
            fh.seek(0)
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    with Path(path).open("rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
        except Exception:
            pass
    return out


def read_summary(path: str | Path) -> dict[str, Any] | None:
    """The run summary stored in a recording: the ``multiflex.summary`` metadata, else the
    last ``JobStatus`` with a summary; None if neither."""
    meta = read_metadata(path)
    if SUMMARY_META_NAME in meta:
        try:
            return json.loads(meta[SUMMARY_META_NAME]["json"])
        except (KeyError, ValueError):
            pass
    last: dict[str, Any] | None = None
    for rm in iter_recording(path):
        if rm.type == "JobStatus" and isinstance(rm.data.get("summary"), dict):
            last = rm.data["summary"]
    return last


# ------------------------------------------------------------------------- replay


@dataclass(slots=True)
class ReplayStats:
    """What :func:`replay` did."""

    published: int = 0
    skipped: int = 0
    errors: int = 0
    passes: int = 0
    span_s: float = 0.0


def replay(
    path: str | Path,
    publish: Callable[[str, bytes], None],
    clock: Any,
    *,
    speed: float = 1.0,
    loop: bool = False,
    start_s: float = 0.0,
    end_s: float = math.inf,
    topics: list[str] | None = None,
    should_stop: Callable[[], bool] | None = None,
    max_passes: int = 1_000_000,
) -> ReplayStats:
    """Publish a recording again, paced by ``clock`` at ``speed`` × recorded speed.

    Message ``k`` goes out at ``t_start + (t_k − t_first − start_s) / speed``;
    ``speed <= 0`` publishes as fast as possible. Undecodable samples are published
    as they were recorded. Sleeps are cut into ≤ 0.1 s pieces so ``should_stop`` is
    honoured promptly.

    Args:
        path: the recording.
        publish: ``(key, payload)`` → sends it (Zenoh put, or a view's ingest).
        clock: a :class:`~multiflex_core.clock.Clock`.
        speed: time scale (2: twice as fast).
        loop: start again at the end (until ``should_stop``, at most ``max_passes``).
        start_s, end_s: the window of the recording to play [s from its first message].
        topics: only these keys.
        should_stop: polled between messages.
    """
    stats = ReplayStats()
    stop = should_stop or (lambda: False)
    while stats.passes < max(1, max_passes) and not stop():
        t_first: int | None = None
        t0 = clock.now()
        for rm in iter_recording(path, topics):
            if stop():
                return stats
            if t_first is None:
                t_first = rm.log_time_ns
            rel = (rm.log_time_ns - t_first) * 1e-9
            if rel < start_s:
                continue
            if rel > end_s:
                break
            stats.span_s = max(stats.span_s, rel - start_s)
            if speed > 0:
                due = t0 + (rel - start_s) / speed
                while not stop():
                    now = clock.now()
                    if now >= due:
                        break
                    clock.sleep_until(min(due, now + 0.1))
            try:
                payload = rm.payload()
            except ProtocolError as exc:
                stats.skipped += 1
                log.debug("not replayable: %s", exc)
                continue
            try:
                publish(rm.key, payload)
                stats.published += 1
            except Exception as exc:
                stats.errors += 1
                if stats.errors <= 3:
                    log.warning("publish on %s failed: %r", rm.key, exc)
        stats.passes += 1
        if not loop or t_first is None:
            break
    return stats


# ------------------------------------------------------------------- simulation probe


def _bin_min(values: list[float], k: int) -> list[float]:
    return [min(values[i : i + k]) for i in range(0, len(values), k)]


def _num(x: float) -> float | None:
    return round(float(x), 5) if math.isfinite(x) else None


@dataclass(slots=True)
class _Intervals:
    """Intervals in which a per-robot flag was on (``[start, end, *extra]``)."""

    open_at: dict[str, tuple[float, list[float]]] = field(default_factory=dict)
    closed: dict[str, list[list[float]]] = field(default_factory=dict)

    def set(self, robot: str, on: bool, t: float, extra: list[float] | None = None) -> None:
        if on and robot not in self.open_at:
            self.open_at[robot] = (t, list(extra or ()))
        elif not on and robot in self.open_at:
            t0, ex = self.open_at.pop(robot)
            if t > t0:
                self.closed.setdefault(robot, []).append([t0, t, *ex])

    def finish(self, t: float) -> dict[str, list[list[float]]]:
        for r in list(self.open_at):
            self.set(r, False, t)
        return {r: [[round(v, 4) for v in iv] for iv in lst] for r, lst in self.closed.items()}


class SimRecorder:
    """Probe for :meth:`Simulation.run`: collects the report's series, optionally records MCAP.

    Always collected (for the summary's ``"series"`` key, see :meth:`series`): the
    monitor's separation / clearance samples, the intervals in which each robot's
    collision constraints were on (``reactive``) and the intervals in which it held a
    Motion Coordinator reservation (with the voxel count).

    With ``path``, every plan the planner sends, every sub-task done, the robots'
    measured states (every ``state_period_s``), the monitor samples, the job status
    (every second) and planner / local-planner telemetry (every ``telemetry_period_s``)
    are written as the stack would publish them (keys of :mod:`~multiflex_core.protocol.keys`).

    It watches the planner's commands by wrapping ``sim.planner.cycle`` and
    ``sim.planner.on_done`` on the instance (the simulation has no command hook).

    Args:
        sim: the simulation (before ``run``).
        path: MCAP output, or None to only collect the series.
        metadata: extra strings for the recording's metadata record.
        state_period_s: robot-state decimation of the recording [s].
        telemetry_period_s: telemetry period of the recording [s].
        max_points: the series is reduced to at most this many points (bin minima).
    """

    def __init__(
        self,
        sim: Simulation,
        path: str | Path | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        state_period_s: float = 0.04,
        telemetry_period_s: float = 0.2,
        max_points: int = 3000,
    ) -> None:
        self.sim = sim
        self.cell = sim.cell.name
        self.names = tuple(sim.names)
        self.max_points = int(max_points)
        self.state_period_s = float(state_period_s)
        self.telemetry_period_s = float(telemetry_period_s)
        self._t_s: list[float] = []
        self._sep: list[float] = []
        self._clr: list[float] = []
        self._n_series = 0
        self._min_sep = math.inf
        self._min_clr = math.inf
        self._reactive = _Intervals()
        self._reserved = _Intervals()
        # the reservation array last seen, kept alive: compared by identity (an id() of a
        # freed array can be reused by the next one, which then went unnoticed)
        self._res_obj: dict[str, Any] = {}
        self._t = 0.0
        self._next_state = 0.0
        self._next_tel = 0.0
        self._next_status = 0.0
        self._plan_seq = dict.fromkeys(self.names, 0)
        self._holding = dict.fromkeys(self.names, False)
        job_id = str(getattr(sim.job, "name", "") or "sim")
        self.job_id = job_id if keys.is_valid_name(job_id) else "sim"
        self.rec: McapRecorder | None = None
        if path is not None:
            meta = {
                "source": "simulate",
                "cell": self.cell,
                "time_base": "virtual",
                "mode": sim.cfg.mode,
                "seed": sim.cfg.seed,
                "robots": ",".join(self.names),
                "job_id": self.job_id,
            }
            meta.update(dict(metadata or {}))
            self.rec = McapRecorder(path, meta)
        planner = sim.planner
        self._orig_cycle = planner.cycle
        self._orig_on_done = planner.on_done
        planner.cycle = self._cycle  # type: ignore[method-assign]
        planner.on_done = self._on_done  # type: ignore[method-assign]

    # ---- hooks
    def _cycle(self, t: float) -> list[Any]:
        cmds = self._orig_cycle(t)
        coord = self.sim.planner.coordinator
        for r in self.names:
            res = coord.reservation(r)
            if res is None:
                self._reserved.set(r, False, t)
                self._res_obj.pop(r, None)
            elif self._res_obj.get(r) is not res:
                self._reserved.set(r, False, t)
                self._reserved.set(r, True, t, [float(np.count_nonzero(res))])
                self._res_obj[r] = res
        if self.rec is not None:
            for c in cmds:
                self._write_plan(c, t)
        return cmds

    def _on_done(self, robot: str, seq: int, t: float, outcome: str | None = None) -> None:
        if self.rec is not None:
            ev = m.RobotEvent(robot, m.EventKind.SUBTASK_DONE, int(seq), float(t))
            self.rec.write(keys.robot_event(self.cell, robot), ev, _ns(t))
        if outcome is None:
            self._orig_on_done(robot, seq, t)
        else:
            self._orig_on_done(robot, seq, t, outcome)

    def _write_plan(self, c: Any, t: float) -> None:
        assert self.rec is not None
        r = c.robot
        self._plan_seq[r] = int(c.seq)
        try:
            msg = m.plan_msg(c, seq=int(c.seq), job_id=self.job_id, holding=self._holding[r])
        except ProtocolError as exc:
            log.warning("plan of %s not recordable: %s", r, exc)
            return
        if c.holding is not None:
            self._holding[r] = bool(c.holding)
        self.rec.write(keys.robot_plan(self.cell, r), msg, _ns(t))

    # ---- the probe
    def __call__(self, t: float, sim: Simulation) -> None:
        self._t = t
        series = sim.monitor.series
        if len(series) > self._n_series:
            reactive = sim.reactive
            for s in series[self._n_series :]:
                self._t_s.append(s.t)
                self._sep.append(s.separation)
                self._clr.append(s.clearance)
                for i, r in enumerate(self.names):
                    self._reactive.set(r, bool(reactive[i]), s.t)
                if self.rec is not None:
                    mm = m.MonitorMsg(
                        t=float(s.t),
                        min_separation_m=_num(s.separation),
                        min_clearance_m=_num(s.clearance),
                        violations=int(sim.monitor.violations),
                    )
                    self.rec.write(keys.monitor(self.cell), mm, _ns(s.t))
            self._n_series = len(series)
        mon = sim.monitor
        if mon.min_separation < self._min_sep or mon.min_clearance < self._min_clr:
            # the running minimum fell in this period: keep that exact sample (the
            # monitor's own series is decimated and could miss the minimum)
            self._min_sep, self._min_clr = mon.min_separation, mon.min_clearance
            if not self._t_s or self._t_s[-1] < t:
                q = [p.q for p in sim.plants]  # one (nq,) row per robot: nq may differ
                sep, clr = mon.distances(q, sim.reactive)
                self._t_s.append(t)
                self._sep.append(sep)
                self._clr.append(clr)
                if self.rec is not None:
                    mm = m.MonitorMsg(
                        t=float(t),
                        min_separation_m=_num(sep),
                        min_clearance_m=_num(clr),
                        violations=int(mon.violations),
                    )
                    self.rec.write(keys.monitor(self.cell), mm, _ns(t))
        if self.rec is None:
            return
        if t >= self._next_state:
            self._next_state = t + self.state_period_s
            self._write_states(t, sim)
        if t >= self._next_tel:
            self._next_tel = t + self.telemetry_period_s
            self._write_telemetry(t, sim)
        if t >= self._next_status:
            self._next_status = t + 1.0
            self._write_status(t, sim, None)

    def _write_states(self, t: float, sim: Simulation) -> None:
        assert self.rec is not None
        coord = sim.planner.coordinator
        for i, r in enumerate(self.names):
            p = sim.plants[i]
            moving = bool(np.max(np.abs(p.dq)) > 1e-3)
            msg = m.RobotStateMsg(
                robot=r,
                t=float(t),
                q=np.array(p.q, dtype=float),
                dq=np.array(p.dq, dtype=float),
                plan_seq=int(sim.local.active_seq(i)),
                status=m.RobotStatus.EXECUTING if moving else m.RobotStatus.IDLE,
                waiting=coord.waiting(r) is not None,
            )
            self.rec.write(keys.robot_state(self.cell, r), msg, _ns(t))

    def _write_telemetry(self, t: float, sim: Simulation) -> None:
        assert self.rec is not None
        st = sim.planner.status()
        counters: dict[str, int] = {"running_jobs": int(not st["complete"])}
        for r, info in st["robots"].items():
            counters[f"robot.{r}.waiting"] = int(bool(info.get("waiting")))
            counters[f"robot.{r}.subtask"] = int(info.get("subtask", -1))
            task = info.get("task") or ""
            if task and len(task) < 200:
                counters[f"robot.{r}.task.{task}"] = int(info.get("subtask", -1))
        tel = m.Telemetry("planner", float(t), {"cycle_period_ms": sim.cycle_s * 1000.0}, counters)
        self.rec.write(keys.telemetry(self.cell, "planner"), tel, _ns(t))
        lp = {k: int(v) for k, v in sim.local.counters().items()}
        tel2 = m.Telemetry("local_planner", float(t), {"period_ms": sim.T * 1000.0}, lp)
        self.rec.write(keys.telemetry(self.cell, "local_planner"), tel2, _ns(t))

    def _write_status(self, t: float, sim: Simulation, summary: dict[str, Any] | None) -> None:
        assert self.rec is not None
        st = sim.planner.status()
        tasks: dict[str, m.TaskState] = {}
        for tid, name in st["tasks"].items():
            try:
                tasks[str(tid)[: m.MAX_ID_LEN]] = m.TaskState(str(name).lower())
            except ValueError:
                continue
        done = sum(
            1
            for s in tasks.values()
            if s in (m.TaskState.DONE, m.TaskState.SKIPPED, m.TaskState.FAILED)
        )
        if summary is None:
            state = m.JobState.RUNNING
        else:
            ok = not summary.get("deadlock") and summary.get("failed_tasks", 0) == 0
            state = m.JobState.SUCCEEDED if ok else m.JobState.FAILED
        msg = m.JobStatus(
            job_id=self.job_id,
            state=state,
            tasks=tasks,
            progress=done / len(tasks) if tasks else 0.0,
            summary=summary,
        )
        self.rec.write(keys.job_status(self.cell, self.job_id), msg, _ns(t))

    # ---- results
    def series(self) -> dict[str, Any]:
        """The summary's ``"series"``: separation / clearance over time and the intervals.

        ``t_s``, ``separation_m`` (robot–robot), ``clearance_m`` (robot–static of robots
        whose collision constraints are on; null when none) — reduced to at most
        ``max_points`` by keeping each bin's minimum (``binned`` samples per point);
        ``reactive`` and ``reservations``: robot → ``[[start_s, end_s], …]`` /
        ``[[start_s, end_s, voxels], …]``.
        """
        n = len(self._t_s)
        k = max(1, math.ceil(n / max(1, self.max_points)))
        ts = self._t_s[::k]
        sep = _bin_min(self._sep, k)
        clr = _bin_min(self._clr, k)
        t_end = self._t
        return {
            "t_s": [round(x, 4) for x in ts],
            "separation_m": [_num(x) for x in sep],
            "clearance_m": [_num(x) for x in clr],
            "binned": k,
            "reactive": self._reactive.finish(t_end),
            "reservations": self._reserved.finish(t_end),
        }

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Write the final job status (with the summary) and finish the file."""
        if self.rec is None:
            return
        if summary is not None:
            s = dict(summary)
            try:
                self._write_status(self._t, self.sim, s)
            except ProtocolError as exc:  # summary too large / odd: keep the file valid
                log.warning("final status not recordable: %s", exc)
            self.rec.add_summary(s)
        self.rec.close()


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


# ----------------------------------------------------------------- live recorder process


class LiveRecorder:
    """Records every sample under ``multiflex/<cell>/**`` of a running stack.

    The Zenoh callback only stamps the sample (wall clock, ns) and appends it to a
    bounded deque; the main loop drains it into the file.

    Args:
        session: an open Zenoh session.
        cell: the cell name.
        path: the MCAP output.
        max_backlog: samples buffered between drains (older ones are dropped, counted).
    """

    def __init__(
        self, session: Any, cell: str, path: str | Path, max_backlog: int = 200_000
    ) -> None:
        self.session = session
        self.cell = keys.validate_name(cell, "cell")
        self.rec = McapRecorder(path, {"source": "live", "cell": cell, "time_base": "wall"})
        self._buf: deque[tuple[int, str, bytes]] = deque()
        self._max = int(max_backlog)
        self.dropped = 0
        self._sub: Any = None

    def start(self) -> None:
        import time

        buf, limit = self._buf, self._max

        def on_sample(sample: Any) -> None:  # Zenoh thread: stamp and hand over only
            try:
                if len(buf) >= limit:
                    self.dropped += 1
                    return
                buf.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))
            except Exception:
                pass

        self._sub = self.session.declare_subscriber(keys.cell_all(self.cell), on_sample)

    def drain(self) -> int:
        """Write what arrived; returns the number of samples written."""
        n = 0
        buf = self._buf
        while buf:
            t_ns, key, payload = buf.popleft()
            self.rec.write_payload(key, payload, t_ns)
            n += 1
        return n

    def stop(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:
                pass
            self._sub = None
        self.drain()
        self.rec.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m services.recorder``: a recorder process for the supervisor."""
    import signal
    import threading

    from services.common import bridge as br

    p = argparse.ArgumentParser(prog="python -m services.recorder", description=main.__doc__)
    p.add_argument("--cell", type=Path, required=True, help="cell TOML (for its name)")
    p.add_argument("--zenoh-config", type=Path, default=None, help="Zenoh JSON5")
    p.add_argument("--name", default="recorder", help="process name (liveliness token)")
    p.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    p.add_argument(
        "--duration", type=float, default=0.0, help="stop after this long [s] (0: until SIGTERM)"
    )
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s"
    )
    from multiflex_core.cell import load_cell
    from multiflex_core.clock import MonotonicClock

    cell = load_cell(args.cell).name
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = br.open_session(args.zenoh_config)
    rec = LiveRecorder(session, cell, args.out)
    clock = MonotonicClock()
    try:
        rec.start()
        token = session.liveliness().declare_token(
            keys.alive(cell, keys.validate_name(args.name, "service"))
        )
        t_end = clock.now() + args.duration if args.duration > 0 else math.inf
        while not stop.is_set() and clock.now() < t_end:
            stop.wait(0.1)  # short waits: a signal may land on a Zenoh thread
            rec.drain()
        token.undeclare()
    finally:
        rec.stop()
        session.close()
    log.info("recorded %d messages (%d dropped) -> %s", rec.rec.count, rec.dropped, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
