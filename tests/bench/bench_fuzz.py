"""Benchmark: ≥ 10,000 malformed inputs per decoder, and what they cost next to valid ones.

Decoders (as ``tests/services/test_fuzz_decoders.py``, which runs a few hundred in CI):
controller datagrams, the generic Zenoh message decoder and every message type, job
messages (``parse_job`` of a mutated job map), job files (``load_job`` of a damaged TOML
file), and the service boundaries that drop and count (``ControllerLogic.on_datagram``,
``PlanInbox.check``). Cases come from :class:`services.soak.fuzz.CaseGenerator` (seeded):
random bytes, truncations, bit flips, insertions, splices, huge declared sizes,
oversized payloads, deep nesting, wrong types, NaN / ±inf, out-of-range integers,
unknown / missing fields.

Per decoder it prints: cases, how many decoded (still valid after the mutation) and how
many got a clear error, failures (any other exception, or an error without a message —
the count that must be 0), and the time per case [µs] median / p99 / max next to the
time of decoding the valid input (a hostile input must not cost much more than a valid
one). Never fails on time; exits 1 if any case failed.

Run: ``python tests/bench/bench_fuzz.py [--cases 10000] [--seed 1] [--only NAME] [--json]``
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tomllib
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from multiflex_core.cell import CellInfoView, load_cell  # noqa: E402
from multiflex_core.errors import JobSpecError, MultiflexError, ProtocolError  # noqa: E402
from multiflex_core.protocol import datagram as dg  # noqa: E402
from multiflex_core.protocol import messages as m  # noqa: E402
from multiflex_core.tasks import load_job, parse_job  # noqa: E402
from services.soak.fuzz import (  # noqa: E402
    CaseGenerator,
    classify,
    message_pool,
    small_job,
    valid_datagrams,
)


def _bench(
    name: str,
    n: int,
    make: Callable[[], tuple[str, Any]],
    run: Callable[[Any], str],
    valid: Any,
) -> dict[str, Any]:
    counts: Counter[str] = Counter()
    kinds: Counter[str] = Counter()
    times = np.empty(n)
    failures: list[str] = []
    for i in range(n):
        kind, case = make()
        kinds[kind] += 1
        t = time.perf_counter()
        try:
            outcome = run(case)
        except Exception as exc:  # a fuzz failure: an unexpected exception type
            outcome = "FAILED"
            if len(failures) < 5:
                failures.append(
                    f"{kind}: {type(exc).__name__}: {exc!s:.200} for {case!r:.120}\n{traceback.format_exc(limit=3)}"
                )
        times[i] = time.perf_counter() - t
        counts[outcome] += 1
    tv = []
    for _ in range(200):
        t = time.perf_counter()
        run(valid)
        tv.append(time.perf_counter() - t)
    res = {
        "decoder": name,
        "cases": n,
        "decoded": counts["ok"],
        "errors": counts["error"],
        "failed": counts["FAILED"],
        "us_p50": float(np.median(times) * 1e6),
        "us_p99": float(np.percentile(times, 99) * 1e6),
        "us_max": float(times.max() * 1e6),
        "valid_us_p50": float(np.median(tv) * 1e6),
        "kinds": dict(kinds.most_common()),
        "failures": failures,
    }
    print(
        f"{name:<22} {n:>7} {res['decoded']:>7} {res['errors']:>7} {res['failed']:>6} | "
        f"{res['us_p50']:8.1f} {res['us_p99']:9.1f} {res['us_max']:10.1f} | {res['valid_us_p50']:8.1f}",
        flush=True,
    )
    for f in failures:
        print("   FAILED", f)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10_000, help="cases per decoder")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", default="", help="run only decoders whose name contains this")
    ap.add_argument("--json", action="store_true", help="print the results as JSON at the end")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    n = args.cases
    cell = load_cell(REPO / "deploy" / "cells" / "deburr.toml")
    info = CellInfoView(cell)
    home = list(cell.robots[0].home_deg)
    small = small_job(home)
    job_file = REPO / "deploy" / "jobs" / "deburr_2.toml"
    jobs = [small, tomllib.loads(job_file.read_text())]
    texts = [job_file.read_text(), (REPO / "deploy" / "jobs" / "deburr_6.toml").read_text()]

    def ok_or_error(
        fn: Callable[[Any], Any], errors: tuple[type[BaseException], ...]
    ) -> Callable[[Any], str]:
        return lambda case: classify(fn, case, errors)[0]

    def job_map(case: Any) -> str:
        kind, got = classify(lambda o: parse_job(o, info), case, (MultiflexError,))
        if kind == "error":
            if not isinstance(got, JobSpecError):
                raise TypeError(f"not a JobSpecError: {type(got).__name__}")
            m.JobRejected.decode(m.JobRejected.from_error(got).encode())
        return kind

    tmp = Path(tempfile.mkdtemp(prefix="bench_fuzz_"))

    def job_file_case(data: bytes) -> str:
        p = tmp / "job.toml"
        p.write_bytes(data)
        return classify(lambda path: load_job(path, info), p, (JobSpecError,))[0]

    # service boundaries
    from controller_emu.controller import ControllerConfig, ControllerLogic
    from controller_emu.description import DEFAULT_DESCRIPTION, load_plant_params
    from multiflex_core.clock import VirtualClock
    from services.local_planner.rt_loop import PlanInbox, PlanRejected

    logic = ControllerLogic(
        ControllerConfig(robot="r1"), load_plant_params(DEFAULT_DESCRIPTION), np.radians(home)
    )
    t_ctl = [100.0]

    def controller(data: bytes) -> str:
        t_ctl[0] += 0.004
        logic.on_datagram(data, ("127.0.0.1", 40000), t_ctl[0])  # never raises
        logic.tick(t_ctl[0])
        return "ok"

    lim = np.full(6, 2 * np.pi)
    inbox = PlanInbox(["r1"], [-lim], [lim], VirtualClock())

    def plan_inbox(data: bytes) -> str:
        try:
            inbox.check(0, data)
        except PlanRejected as rej:
            if not rej.event.detail:
                raise AssertionError("PLAN_REJECTED without a reason") from None
            inbox.last_seq[0] = 0
            return "error"
        inbox.last_seq[0] = 0
        return "ok"

    dgs = valid_datagrams()
    print(f"fuzz bench: {n} cases per decoder, seed {args.seed}")
    print(f"{'decoder':<22} {'cases':>7} {'decoded':>7} {'errors':>7} {'FAILED':>6} | "
          f"{'µs p50':>8} {'µs p99':>9} {'µs max':>10} | {'valid µs':>8}")  # fmt: skip
    plan = []
    g = CaseGenerator(rng, dgs, max_random_len=600, huge_len=1000)
    plan.append(("datagram", g.bytes_case, ok_or_error(dg.decode, (ProtocolError,)), dgs[2]))
    for name in [None, *m.MESSAGE_TYPES]:
        pool = message_pool(name, jobs)
        g = CaseGenerator(rng, pool, max_random_len=800, huge_len=m.MAX_MESSAGE_BYTES)
        fn = m.decode if name is None else m.MESSAGE_TYPES[name].decode
        plan.append(
            (f"message:{name or 'any'}", g.bytes_case, ok_or_error(fn, (ProtocolError,)), pool[0])
        )
    g = CaseGenerator(rng, valid_objects=jobs)
    plan.append(("job_message", g.object_case, job_map, small))
    g2 = CaseGenerator(rng)
    plan.append(("job_file", lambda: g2.text_case(texts), job_file_case, job_file.read_bytes()))
    g3 = CaseGenerator(rng, dgs, max_random_len=600)
    plan.append(("controller_logic", g3.bytes_case, controller, dgs[2]))
    pm = message_pool("PlanMsg")
    g4 = CaseGenerator(rng, pm, max_random_len=800)
    plan.append(("plan_inbox", g4.bytes_case, plan_inbox, pm[0]))
    results = []
    for name, make, run, valid in plan:
        if args.only and args.only not in name:
            continue
        results.append(_bench(name, n, make, run, valid))
    c = logic.counters
    print(f"controller counters after {n} cases: received {c.received}, malformed {c.malformed}, "
          f"foreign {c.foreign}, accepted {c.accepted}; plan inbox: offered {inbox.counters.offered}, "
          f"rejected {inbox.counters.rejected} (undecodable {inbox.counters.undecodable})")  # fmt: skip
    failed = sum(r["failed"] for r in results)
    print(f"total: {sum(r['cases'] for r in results)} cases, {failed} failed")
    if args.json:
        print(json.dumps(results, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
