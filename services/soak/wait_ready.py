"""``python -m services.soak.wait_ready``: a one-shot start-up step — exit 0 once a service
reports ready.

The soak manifest runs it (``ready = "exit"``) between the planner and the RT local
planner, so that the planner's roadmap loading (seconds of CPU and memory traffic) is over
before the RT loop and the controllers' watchdogs start: the loop's whole-run histograms
and the controllers' counters then describe the soak, not the stack's start-up.

Ready = the service's telemetry (``telemetry/<name>``) carries ``counters["ready"] == 1``
(the planner sets it when its Global Planners are loaded). Exit status: 0 ready, 1 not
within ``--timeout``, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    p = argparse.ArgumentParser(
        prog="python -m services.soak.wait_ready", description=__doc__.splitlines()[0]
    )
    p.add_argument("--zenoh-config", type=Path, required=True)
    p.add_argument("--cell-name", required=True)
    p.add_argument("--service", default="planner")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this long [s]")
    args = p.parse_args(argv)

    async def go() -> bool:
        from services.client import wait_planner_ready
        from services.common.bridge import Bridge

        async with Bridge.open(args.zenoh_config) as bridge:
            return await wait_planner_ready(bridge, args.cell_name, args.service, args.timeout)

    ok = asyncio.run(go())
    state = "ready" if ok else f"not ready after {args.timeout:g} s"
    print(f"{args.service} {state}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
