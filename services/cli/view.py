"""``multiflex view [--cell CELL.toml] [--replay FILE.mcap]``: the cell in the browser, live.

Serves one page on ``http://127.0.0.1:PORT/`` (stdlib HTTP server, server-sent events,
a canvas renderer of its own — nothing is downloaded) showing the static objects, each
robot's links moving, its current path, its reserved voxels and a label with its task,
sub-task type and Wait state (:mod:`services.report.view`).

Data: the running stack over Zenoh (the run directory's config, ``--zenoh-config``, or
the default loopback peer config), or with ``--replay FILE.mcap`` a recording played
in-process (looped; ``--speed``). The cell file defaults to the one named in the
recording, else ``deploy/cells/deburr.toml``.

Prints ``view: http://127.0.0.1:PORT/`` on stdout once it serves; runs until Ctrl-C /
SIGTERM (or ``--duration``).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

log = logging.getLogger("multiflex.view")

_DEFAULT_CELL = Path(__file__).resolve().parents[2] / "deploy" / "cells" / "deburr.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--cell",
        type=Path,
        default=None,
        help="cell TOML (default: the recording's, else deploy/cells/deburr.toml)",
    )
    parser.add_argument(
        "--replay",
        type=Path,
        default=None,
        metavar="FILE.mcap",
        help="show a recording instead of the live stack",
    )
    parser.add_argument("--speed", type=float, default=1.0, help="replay time scale (default 1)")
    parser.add_argument("--no-loop", action="store_true", help="play the recording once")
    parser.add_argument(
        "--start", type=float, default=0.0, help="replay from this far into the recording [s]"
    )
    parser.add_argument(
        "--end", type=float, default=math.inf, help="replay up to this far into the recording [s]"
    )
    parser.add_argument(
        "--http-port", type=int, default=8765, help="port on 127.0.0.1 (default 8765; 0 = any free)"
    )
    parser.add_argument("--rate", type=float, default=20.0, help="frames per second (default 20)")
    parser.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="run directory of `multiflex up` (its Zenoh config)",
    )
    parser.add_argument("--zenoh-config", type=Path, default=None, help="Zenoh JSON5")
    parser.add_argument(
        "--duration", type=float, default=0.0, help="stop after this long [s] (0: until Ctrl-C)"
    )


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from multiflex_core.cell import load_cell
    from multiflex_core.clock import MonotonicClock
    from multiflex_core.errors import MultiflexError
    from multiflex_core.protocol import keys
    from services.recorder import read_metadata, replay
    from services.report.view import ViewModel, ViewServer

    cell_path = args.cell
    if args.replay is not None:
        if not args.replay.is_file():
            print(f"error: {args.replay} does not exist", file=sys.stderr)
            return 2
        meta = read_metadata(args.replay).get("multiflex", {})
        if cell_path is None and meta.get("cell_file") and Path(meta["cell_file"]).is_file():
            cell_path = Path(meta["cell_file"])
    cell_path = cell_path or _DEFAULT_CELL
    try:
        cell = load_cell(cell_path)
    except MultiflexError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    source = f"replay of {args.replay.name}" if args.replay is not None else "live"
    model = ViewModel(cell, source)
    stop = threading.Event()

    def on_signal(*_: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        server = ViewServer(model, args.http_port, args.rate)
    except OSError as exc:
        print(f"error: cannot serve on 127.0.0.1:{args.http_port}: {exc}", file=sys.stderr)
        return 2
    session = None
    sub = None
    feeder: threading.Thread | None = None
    clock = MonotonicClock()
    try:
        if args.replay is not None:
            path = args.replay

            def play() -> None:
                replay(
                    path, model.offer, clock, speed=args.speed, loop=not args.no_loop,
                    start_s=args.start, end_s=args.end, should_stop=stop.is_set,
                )  # fmt: skip

            feeder = threading.Thread(target=play, name="view-replay", daemon=True)
        else:
            from services.client import resolve_zenoh_config
            from services.common import bridge as br

            session = br.open_session(resolve_zenoh_config(args.zenoh_config, args.run_dir))

            def on_sample(sample: object) -> None:  # Zenoh thread: hand over only
                try:
                    model.offer(str(sample.key_expr), sample.payload.to_bytes())  # type: ignore[attr-defined]
                except Exception:
                    pass

            sub = session.declare_subscriber(keys.cell_all(cell.name), on_sample)
        server.start()
        if feeder is not None:
            feeder.start()
        print(f"view: {server.url}", flush=True)
        t_end = clock.now() + args.duration if args.duration > 0 else math.inf
        while not stop.is_set() and clock.now() < t_end:
            stop.wait(0.1)  # short waits: a signal may land on a Zenoh thread
    finally:
        stop.set()
        if sub is not None:
            sub.undeclare()
        server.stop()
        if feeder is not None:
            feeder.join(2.0)
        if session is not None:
            session.close()
    return 0
