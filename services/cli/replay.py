"""``multiflex replay FILE.mcap``: publish a recording again over Zenoh.

Every recorded message goes out on its recorded key, at the recorded pace scaled by
``--speed`` (``--speed 0``: as fast as possible), so ``multiflex view`` and any other
subscriber see the past run as if it were live. ``--loop`` plays it again and again
until Ctrl-C / SIGTERM.

Safety: plans and events of a recording would drive a live stack of the same cell, so
the replay refuses to start while a planner or local planner of that cell is alive
(liveliness), unless ``--force``.

Zenoh: the run directory's config (``multiflex up``), ``--zenoh-config``, or the default
peer config (connects to ``tcp/127.0.0.1:7447``); ``--listen-port P`` makes the replay
the hub itself (listen on ``tcp/127.0.0.1:P``) when no stack is running.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

log = logging.getLogger("multiflex.replay")

EXIT_REFUSED = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recording",
        type=Path,
        metavar="FILE.mcap",
        help="an MCAP recording (multiflex simulate/up --record)",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="time scale (2 = twice as fast; 0 = as fast as possible)",
    )
    parser.add_argument(
        "--loop", action="store_true", help="play again at the end, until interrupted"
    )
    parser.add_argument(
        "--start", type=float, default=0.0, help="start this far into the recording [s]"
    )
    parser.add_argument(
        "--end", type=float, default=math.inf, help="stop this far into the recording [s]"
    )
    parser.add_argument("--topic", action="append", default=None, help="only this key (repeatable)")
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="run directory of `multiflex up` (its Zenoh config)",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="Zenoh JSON5 (default: the run dir's, else peer on loopback)",
    )
    parser.add_argument(
        "--listen-port",
        type=int,
        default=None,
        help="be the Zenoh hub: listen on tcp/127.0.0.1:PORT",
    )
    parser.add_argument(
        "--wait-peers",
        type=float,
        default=3.0,
        help="wait up to this long for a Zenoh peer before publishing [s] (default 3)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replay even if a planner / local planner of the cell is alive",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line")


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from multiflex_core.clock import MonotonicClock
    from multiflex_core.protocol import keys
    from services.client import resolve_zenoh_config
    from services.common import bridge as br
    from services.recorder import read_metadata, replay

    if not args.recording.is_file():
        print(f"error: {args.recording} does not exist", file=sys.stderr)
        return 2
    meta = read_metadata(args.recording).get("multiflex", {})
    cell = meta.get("cell", "")
    stop = threading.Event()

    def on_signal(*_: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    overrides = br.hub_overrides(args.listen_port) if args.listen_port is not None else None
    try:
        session = br.open_session(resolve_zenoh_config(args.zenoh_config, args.run_dir), overrides)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        clock = MonotonicClock()
        t_give_up = clock.now() + max(0.0, args.wait_peers)
        while not stop.is_set() and clock.now() < t_give_up:
            if list(session.info.peers_zid()) or list(session.info.routers_zid()):
                stop.wait(0.3)  # let the peers' subscriber declarations arrive
                break
            stop.wait(0.05)
        if keys.is_valid_name(cell) and not args.force:
            alive = set()
            for reply in session.liveliness().get(keys.alive_all(cell), timeout=1.0):
                if reply.ok is not None:
                    alive.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
            busy = sorted(a for a in alive if a.startswith(("planner", "local_planner")))
            if busy:
                print(
                    f"error: {', '.join(busy)} of cell {cell!r} are running; a replay would drive "
                    "them (pass --force to replay anyway)",
                    file=sys.stderr,
                )
                return EXIT_REFUSED
        pubs: dict[str, object] = {}

        def publish(key: str, payload: bytes) -> None:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(key)
            pub.put(payload)  # type: ignore[attr-defined]

        if not args.quiet:
            print(
                f"replaying {args.recording} (cell {cell or '?'}) at ×{args.speed:g}",
                file=sys.stderr,
            )
        stats = replay(
            args.recording,
            publish,
            clock,
            speed=args.speed,
            loop=args.loop,
            start_s=args.start,
            end_s=args.end,
            topics=args.topic,
            should_stop=stop.is_set,
        )
        if not args.quiet:
            print(
                f"published {stats.published} messages over {stats.span_s:.1f} s of recording, "
                f"{stats.passes} pass(es), {stats.skipped} skipped, {stats.errors} errors",
                file=sys.stderr,
            )
        for pub in pubs.values():
            pub.undeclare()  # type: ignore[attr-defined]
    finally:
        session.close()
    return 0
