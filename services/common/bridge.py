"""The one asyncio ↔ Zenoh bridge of multiflex (every service uses it).

Threads and hand-over
---------------------
Zenoh delivers samples, queries and liveliness changes on its own threads. The
callbacks declared here only *hand data over* and never block, never call Zenoh,
never raise:

* to the asyncio loop: ``loop.call_soon_threadsafe(offer, queue, item)`` into a
  bounded :class:`asyncio.Queue` (full → the oldest item is dropped and counted), see
  :meth:`Bridge.subscribe`, :meth:`Bridge.watch_liveliness`;
* to a real-time thread: :class:`LatestSlot`, a lock-free latest-value slot
  (``put`` on the Zenoh thread, ``take`` in the RT loop, no allocation in ``take``),
  see :meth:`Bridge.subscribe_latest`.

Queries are answered on the loop: :meth:`Bridge.queryable` turns an ``async``
handler into replies — an exception or a timeout becomes an error reply
(``reply_err``), the service keeps running.

Configuration
-------------
A session is opened from a JSON5 file (default :data:`DEFAULT_CONFIG_FILE`, peer
mode on loopback) plus ``insert_json5`` overrides (:func:`load_config`).
``scouting/multicast/enabled`` is always forced to ``false`` unless the caller
explicitly allows multicast. Processes on one host find each other without
multicast like this (the *hub* scheme, used by the supervisor and the tests):

* one process (the supervisor; in tests a fixture) listens on a known
  ``tcp/127.0.0.1:PORT`` — :func:`hub_overrides`;
* every other process listens on its own ephemeral ``tcp/127.0.0.1:0`` and connects
  to the hub, retrying every 0.1–1 s — :func:`peer_overrides`;
* Zenoh's gossip scouting (on by default in peer mode, one hop) tells each peer
  the locators of the others, which then connect directly: a full mesh forms
  within a second (measured with 4 peers), and keeps working if the hub goes.

Measured (2-core VM, zenoh-python 1.10, two processes on loopback, 1 kHz pacing)
----------------------------------------------------------------------------------
* raw Zenoh, 64-byte payload, express publisher, default Python callbacks, echo in
  the callback: round trip median ≈ 205 µs, p99 ≈ 280 µs, p99.9 ≈ 500 µs, 0 lost of
  3000; running the callback on the network thread (``Callback(indirect=False)``)
  was not better (median 239 µs, longer tail);
* through this bridge on both ends (asyncio queue hand-over, 205-byte
  ``RobotStateMsg``): median ≈ 460–490 µs, p99 0.7–2 ms, p99.9 4–7 ms, 0 lost of 2000
  — the asyncio hops cost ~130 µs each way; an RT thread reading a
  :class:`LatestSlot` skips them.

Signals in a process with Zenoh
-------------------------------
A process-directed signal (SIGTERM from the supervisor, PDEATHSIG) may be delivered
to one of Zenoh's threads; CPython then runs the Python handler only when the
*main* thread next executes bytecode. Use ``loop.add_signal_handler`` (its wakeup fd
works whichever thread got the signal), or never block the main thread for long
(``event.wait(0.1)`` in a loop, not ``event.wait()``).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import socket
from collections.abc import Awaitable, Callable, Mapping
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_CONFIG_FILE",
    "DEFAULT_PORT",
    "Bridge",
    "LatestSlot",
    "LivelinessChange",
    "Received",
    "ReplyData",
    "Subscription",
    "free_port",
    "hub_overrides",
    "load_config",
    "loopback_endpoint",
    "merge_overrides",
    "open_hub",
    "open_session",
    "peer_overrides",
    "write_config",
]

T = TypeVar("T")

DEFAULT_CONFIG_FILE = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "peer.json5"
"""Peer mode, loopback, multicast off (``deploy/zenoh/peer.json5``)."""
DEFAULT_PORT = 7447
"""The hub port of ``deploy/zenoh/peer.json5`` (Zenoh's customary port)."""
LOOPBACK = "127.0.0.1"


# ------------------------------------------------------------------ configuration


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"port {port} is outside [0, 65535]")
    return f"tcp/{LOOPBACK}:{int(port)}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it).

    There is a window between this call and the bind; :func:`open_session` retries
    with a new port when a listen fails, so use it through that.
    """
    with closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}


def hub_overrides(port: int) -> dict[str, Any]:
    """Overrides for the one process that listens on the known loopback ``port``."""
    return {
        "mode": "peer",
        "listen/endpoints": [loopback_endpoint(port)],
        "connect/endpoints": [],
    }


def peer_overrides(hub_port: int, *, listen_port: int = 0) -> dict[str, Any]:
    """Overrides for a process that joins the hub on ``hub_port``.

    It listens on ``listen_port`` (0: ephemeral) so that gossip can mesh it with the
    other peers, and connects to the hub, retrying in the background (0.1 s doubling
    to 1 s) — start order does not matter.
    """
    return {
        "mode": "peer",
        "listen/endpoints": [loopback_endpoint(listen_port)],
        "connect/endpoints": [loopback_endpoint(hub_port)],
        "connect/retry": dict(_RETRY),
        "connect/timeout_ms": 0,
    }


def load_config(
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    allow_multicast: bool = False,
) -> zenoh.Config:
    """Build a Zenoh config: a JSON5 file plus ``insert_json5`` overrides.

    Args:
        path: the JSON5 file (None: :data:`DEFAULT_CONFIG_FILE`).
        overrides: config path → Python value (JSON-encoded for ``insert_json5``),
            e.g. ``{"connect/endpoints": ["tcp/127.0.0.1:7447"]}``. A ``str`` value is
            passed as a JSON string; pre-encoded JSON5 is not accepted, to keep one
            meaning.
        allow_multicast: keep the file's multicast scouting setting (multi-host
            examples only); by default it is forced off.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: if the file or an override is rejected by Zenoh (the message
            names the key).
    """
    p = Path(path) if path is not None else DEFAULT_CONFIG_FILE
    if not p.is_file():
        raise FileNotFoundError(f"Zenoh config file {p} does not exist")
    try:
        config = zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise ValueError(f"Zenoh config {p}: {exc}") from exc
    items = dict(overrides or {})
    if not allow_multicast:
        items["scouting/multicast/enabled"] = False
    for key, value in items.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"Zenoh config {p}: cannot set {key} = {value!r}: {exc}") from exc
    return config


def write_config(config: zenoh.Config, path: str | Path) -> Path:
    """Write ``config`` as a complete JSON (valid JSON5) file that :func:`load_config` reads.

    The supervisor uses it to hand every child one file with the hub endpoint.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(
        "// generated by multiflex (services/common/bridge.py write_config) — do not edit\n"
        + json.dumps(json.loads(str(config)), indent=1)
        + "\n"
    )
    tmp.replace(p)
    return p


def open_session(
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    allow_multicast: bool = False,
) -> zenoh.Session:
    """Open a Zenoh session (blocking): :func:`load_config` then ``zenoh.open``.

    Raises:
        ValueError: bad config. ``zenoh.ZError``: the session could not be opened
            (e.g. the listen port is taken — it fails at once).
    """
    return zenoh.open(load_config(path, overrides, allow_multicast=allow_multicast))


def open_hub(
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    port: int | None = None,
    attempts: int = 8,
) -> tuple[zenoh.Session, int]:
    """Open the hub session: listen on ``port``, or on a free port (retried on a race).

    Returns:
        ``(session, port)``.

    Raises:
        zenoh.ZError: a given ``port`` is taken, or no free port bound in ``attempts``.
    """
    last: zenoh.ZError | None = None
    for _ in range(1 if port is not None else max(1, attempts)):
        p = port if port is not None else free_port()
        try:
            return open_session(path, merge_overrides(overrides, hub_overrides(p))), p
        except zenoh.ZError as exc:
            last = exc
            log.debug("hub port %d not usable: %s", p, exc)
    assert last is not None
    raise last


def merge_overrides(*parts: Mapping[str, Any] | None) -> dict[str, Any]:
    """Merge override maps left to right (later wins)."""
    out: dict[str, Any] = {}
    for part in parts:
        if part:
            out.update(part)
    return out


# ---------------------------------------------------------------- hand-over types


class LatestSlot(Generic[T]):
    """Lock-free latest-value slot: many writers (Zenoh threads), one reader (RT loop).

    ``put`` publishes ``(sequence, value)`` with one reference assignment (atomic
    under the GIL); ``take`` returns the newest value not yet taken, or ``None``,
    allocating nothing. Intermediate values may be skipped (latest wins) but the
    newest value is never lost: the reader never clears the slot, it remembers the
    last sequence it saw.
    """

    __slots__ = ("_counter", "_item", "_seen", "puts")

    def __init__(self) -> None:
        self._counter = itertools.count(1)  # next() is atomic under the GIL
        self._item: tuple[int, T | None] = (0, None)
        self._seen = 0
        self.puts = 0
        """Values offered so far (approximate with concurrent writers)."""

    def put(self, value: T) -> None:
        """Offer a new value (any thread)."""
        self._item = (next(self._counter), value)
        self.puts += 1

    def take(self) -> T | None:
        """The newest value not yet taken, else ``None`` (the single reader only)."""
        seq, value = self._item
        if seq == self._seen:
            return None
        self._seen = seq
        return value

    def peek(self) -> T | None:
        """The newest value, taken or not (does not mark it taken)."""
        return self._item[1]

    @property
    def sequence(self) -> int:
        """Sequence number of the newest value (0: none yet)."""
        return self._item[0]


@dataclass(frozen=True, slots=True)
class Received:
    """One sample handed to the loop: the concrete key and the payload bytes."""

    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class LivelinessChange:
    """A liveliness token appeared (``alive``) or disappeared."""

    key: str
    alive: bool


@dataclass(frozen=True, slots=True)
class ReplyData:
    """One reply to :meth:`Bridge.get`: ``ok`` False for an error reply."""

    ok: bool
    key: str
    payload: bytes


class Subscription(Generic[T]):
    """A declared subscriber whose items arrive on a bounded asyncio queue.

    Iterate it (``async for item in sub``) or ``await sub.get()``. When the queue is
    full the oldest item is dropped (``dropped`` counts them): a slow consumer gets
    the newest data, and a Zenoh thread never waits.
    """

    def __init__(self, bridge: Bridge, maxsize: int) -> None:
        self._bridge = bridge
        self.queue: asyncio.Queue[T] = asyncio.Queue(maxsize)
        self.received = 0
        self.dropped = 0
        self.handle: Any = None  # the zenoh.Subscriber

    def _offer(self, item: T) -> None:  # on the loop
        self.received += 1
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(item)

    def _deliver(self, item: T) -> None:  # on a Zenoh thread
        try:
            self._bridge.loop.call_soon_threadsafe(self._offer, item)
        except RuntimeError:  # loop closed while Zenoh still delivers
            pass

    async def get(self) -> T:
        """The next item."""
        return await self.queue.get()

    def get_nowait(self) -> T | None:
        """The next item if one is waiting, else None."""
        try:
            return self.queue.get_nowait()
        except asyncio.QueueEmpty:
            return None

    def __aiter__(self) -> Subscription[T]:
        return self

    async def __anext__(self) -> T:
        return await self.queue.get()

    def undeclare(self) -> None:
        """Stop receiving."""
        if self.handle is not None:
            try:
                self.handle.undeclare()
            except zenoh.ZError:
                pass
            self.handle = None


QueryHandler = Callable[[bytes, str], Awaitable[bytes]]
"""``async handler(payload, parameters) -> reply payload``."""


def _text_error(exc: BaseException) -> bytes:
    return f"{type(exc).__name__}: {exc}".encode()


# ------------------------------------------------------------------------- bridge


class Bridge:
    """The asyncio side of one Zenoh session.

    Use ``async with Bridge.open(path, overrides) as bridge:`` inside a running loop;
    or construct from an open session with ``Bridge(session, loop)``. Everything
    declared through it is undeclared at :meth:`close` (``async with`` exit).
    """

    def __init__(
        self, session: zenoh.Session, loop: asyncio.AbstractEventLoop | None = None
    ) -> None:
        self.session = session
        self.loop = loop or asyncio.get_running_loop()
        self._declared: list[Any] = []
        self._tasks: set[asyncio.Task[Any]] = set()
        self.query_errors = 0
        self.decode_errors = 0
        self._closed = False

    # ---- lifecycle

    @classmethod
    def open(
        cls,
        path: str | Path | None = None,
        overrides: Mapping[str, Any] | None = None,
        *,
        allow_multicast: bool = False,
    ) -> _BridgeOpener:
        """Async context manager that opens the session off the loop thread."""
        return _BridgeOpener(cls, path, overrides, allow_multicast)

    async def close(self, timeout_s: float = 5.0) -> None:
        """Cancel query tasks, undeclare everything, close the session (bounded)."""
        if self._closed:
            return
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=timeout_s)
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception:  # already undeclared / session gone
                pass
        self._declared.clear()
        try:
            await asyncio.wait_for(self.loop.run_in_executor(None, self.session.close), timeout_s)
        except (TimeoutError, zenoh.ZError) as exc:
            log.warning("zenoh session close: %r", exc)

    async def __aenter__(self) -> Bridge:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ---- publishing

    def publisher(
        self,
        key: str,
        *,
        express: bool = True,
        priority: zenoh.Priority | None = None,
        must_arrive: bool = False,
    ) -> zenoh.Publisher:
        """Declare a publisher. ``express`` sends without batching (lower latency).

        Streams that the next sample supersedes (states, telemetry) keep Zenoh's default
        DROP congestion control: ``put(bytes)`` never blocks, and a sample is dropped when
        the transmission queue is full. ``must_arrive`` (plans, events: each one counts,
        none is repeated) uses BLOCK instead — ``put`` waits for room in the queue rather
        than dropping; call it off the RT thread (the services publish from asyncio).
        Measured: with DROP, a 70 s soak at 1 ms lost 7 SUBTASK_DONE events (the planner
        recovered each after its 2 s stall check)."""
        kwargs: dict[str, Any] = {"express": express}
        if priority is not None:
            kwargs["priority"] = priority
        if must_arrive:
            kwargs["congestion_control"] = zenoh.CongestionControl.BLOCK
        pub = self.session.declare_publisher(key, **kwargs)
        self._declared.append(pub)
        return pub

    def put(self, key: str, payload: bytes, *, must_arrive: bool = False) -> None:
        """One-off publication (prefer :meth:`publisher` for a stream); ``must_arrive``:
        BLOCK congestion control, as in :meth:`publisher`."""
        if must_arrive:
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        else:
            self.session.put(key, payload)

    # ---- subscribing

    def subscribe(self, key: str, *, maxsize: int = 1024) -> Subscription[Received]:
        """Subscribe; items are :class:`Received` on a bounded queue (drop-oldest)."""
        sub: Subscription[Received] = Subscription(self, maxsize)

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: hand over only
            try:
                sub._deliver(Received(str(sample.key_expr), sample.payload.to_bytes()))
            except Exception:  # never raise into Zenoh
                pass

        sub.handle = self.session.declare_subscriber(key, on_sample)
        self._declared.append(sub)
        return sub

    def subscribe_latest(
        self,
        key: str,
        slot: LatestSlot[T],
        decode: Callable[[bytes], T] | None = None,
        on_error: Callable[[Exception], None] | None = None,
    ) -> Any:
        """Subscribe straight into a :class:`LatestSlot` (for an RT loop thread).

        ``decode`` runs on the Zenoh thread (validation on arrival, outside the RT
        loop); a decode error is counted in ``decode_errors`` and passed to
        ``on_error`` (which must not block), and the slot keeps its last value.
        Without ``decode`` the slot receives the payload ``bytes``.
        """

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread
            try:
                data = sample.payload.to_bytes()
                slot.put(decode(data) if decode is not None else data)  # type: ignore[arg-type]
            except Exception as exc:
                self.decode_errors += 1
                if on_error is not None:
                    try:
                        on_error(exc)
                    except Exception:
                        pass

        handle = self.session.declare_subscriber(key, on_sample)
        self._declared.append(handle)
        return handle

    # ---- queries

    def queryable(
        self,
        key: str,
        handler: QueryHandler,
        *,
        timeout_s: float = 10.0,
        on_error: Callable[[BaseException], bytes] = _text_error,
        complete: bool = True,
    ) -> Any:
        """Answer queries on ``key`` with an async handler run on the loop.

        ``handler(payload, parameters)`` returns the reply payload. If it raises or
        exceeds ``timeout_s`` the query gets an error reply (``reply_err``) with
        ``on_error(exc)`` as payload (default: ``b"ExcType: message"``), the error is
        logged and counted in ``query_errors``; the queryable stays up. Replies use
        the declared (concrete) key.
        """

        def on_query(query: zenoh.Query) -> None:  # Zenoh thread: hand over only
            try:
                self.loop.call_soon_threadsafe(
                    self._start_query, key, query, handler, timeout_s, on_error
                )
            except RuntimeError:
                pass

        q = self.session.declare_queryable(key, on_query, complete=complete)
        self._declared.append(q)
        return q

    def _start_query(
        self,
        key: str,
        query: zenoh.Query,
        handler: QueryHandler,
        timeout_s: float,
        on_error: Callable[[BaseException], bytes],
    ) -> None:
        task = self.loop.create_task(self._answer(key, query, handler, timeout_s, on_error))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(
        self,
        key: str,
        query: zenoh.Query,
        handler: QueryHandler,
        timeout_s: float,
        on_error: Callable[[BaseException], bytes],
    ) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            params = str(query.parameters)
            try:
                reply = await asyncio.wait_for(handler(payload, params), timeout_s)
            except asyncio.CancelledError:
                query.reply_err(b"CancelledError: service is shutting down")
                raise
            except Exception as exc:
                self.query_errors += 1
                log.warning("query on %s failed: %r", key, exc)
                try:
                    err = on_error(exc)
                except Exception:
                    err = _text_error(exc)
                query.reply_err(err)
            else:
                query.reply(key, reply)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # reply itself failed (querier gone, session closed)
            log.warning("could not reply to query on %s: %r", key, exc)
        finally:
            try:
                query.drop()  # finalize: the querier learns no more replies come
            except Exception:
                pass

    async def get(
        self, selector: str, payload: bytes | None = None, *, timeout_s: float = 5.0
    ) -> list[ReplyData]:
        """Query and collect all replies (the blocking receive runs in a worker thread).

        Returns an empty list when nobody answered within ``timeout_s``.
        """

        def run() -> list[ReplyData]:
            kwargs: dict[str, Any] = {"timeout": timeout_s}
            if payload is not None:
                kwargs["payload"] = payload
            out: list[ReplyData] = []
            for reply in self.session.get(selector, **kwargs):
                ok = reply.ok
                if ok is not None:
                    out.append(ReplyData(True, str(ok.key_expr), ok.payload.to_bytes()))
                else:
                    err = reply.err
                    out.append(ReplyData(False, selector, err.payload.to_bytes() if err else b""))
            return out

        return await self.loop.run_in_executor(None, run)

    # ---- liveliness

    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token (``keys.alive(cell, name)``); gone at close / exit."""
        token = self.session.liveliness().declare_token(key)
        self._declared.append(token)
        return token

    def watch_liveliness(
        self, key: str, *, history: bool = True, maxsize: int = 1024
    ) -> Subscription[LivelinessChange]:
        """Liveliness changes under ``key`` (e.g. ``keys.alive_all(cell)``) on a queue.

        With ``history`` the tokens already alive are reported first.
        """
        sub: Subscription[LivelinessChange] = Subscription(self, maxsize)

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread
            try:
                alive = sample.kind == zenoh.SampleKind.PUT
                sub._deliver(LivelinessChange(str(sample.key_expr), alive))
            except Exception:
                pass

        sub.handle = self.session.liveliness().declare_subscriber(key, on_sample, history=history)
        self._declared.append(sub)
        return sub

    async def alive_tokens(self, key: str, *, timeout_s: float = 2.0) -> set[str]:
        """Keys of the liveliness tokens alive now under ``key`` (a liveliness query)."""

        def run() -> set[str]:
            found: set[str] = set()
            for reply in self.session.liveliness().get(key, timeout=timeout_s):
                if reply.ok is not None:
                    found.add(str(reply.ok.key_expr))
            return found

        return await self.loop.run_in_executor(None, run)


class _BridgeOpener:
    """``async with Bridge.open(...)``: opens the session in a worker thread."""

    def __init__(
        self,
        cls: type[Bridge],
        path: str | Path | None,
        overrides: Mapping[str, Any] | None,
        allow_multicast: bool,
    ) -> None:
        self._cls = cls
        self._args = (path, overrides, allow_multicast)
        self._bridge: Bridge | None = None

    async def __aenter__(self) -> Bridge:
        path, overrides, allow_multicast = self._args
        loop = asyncio.get_running_loop()
        session = await loop.run_in_executor(
            None, lambda: open_session(path, overrides, allow_multicast=allow_multicast)
        )
        self._bridge = self._cls(session, loop)
        return self._bridge

    async def __aexit__(self, *exc: object) -> None:
        if self._bridge is not None:
            await self._bridge.close()
