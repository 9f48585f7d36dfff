"""Benchmark: the per-sample cost of recording a duration, ours vs the ``hdrhistogram`` package.

The RT loop records ~9 durations per period (wake lateness, the stage times) into
fixed-size histograms, so ``add`` is on the hot path. In one run, on the same values
(lognormal around 50 µs, as the loop's stage times), per call [ns], median of repeats:

* ``ours add(s)``: :meth:`multiflex_core.histogram.Histogram.add` (seconds in, the loop's
  call), default layout (6.25 %);
* ``ours add(s) b=8``: the soak's 0.78 % layout;
* ``ours add_ns``: integer nanoseconds in;
* ``the previous RT class``: the loop's former ``LatencyHistogram.add`` (a copy of it below,
  without the sum of squares our class keeps for ``std``);
* ``hdrh record_value``: ``hdrh.histogram.HdrHistogram.record_value`` (the ``hdrhistogram``
  package, pure Python over a ctypes counts array), integer ns, 1 ns – 1 h, 2 significant
  digits (1 %), given the same ``int(x * 1e9)`` conversion the loop would need.

Also the quantile agreement (p50 / p99 / p99.9 of both against numpy). Prints a table
(``--json``: one object); never fails on absolute time. ``hdrhistogram`` is not a
dependency: when it is not importable its rows say so.

Run: ``python tests/bench/bench_histogram.py [--n N] [--repeats R] [--json]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from multiflex_core.histogram import Histogram  # noqa: E402


class _PreviousLatencyHistogram:
    """The RT loop's former histogram's ``add`` (services/local_planner/rt_loop.py before
    issue 12), for the comparison only."""

    __slots__ = ("counts", "n", "total_ns", "max_ns", "min_ns")

    def __init__(self) -> None:
        self.counts = [0] * 672
        self.n = 0
        self.total_ns = 0
        self.max_ns = 0
        self.min_ns = -1

    def add(self, x_s: float) -> None:
        v = int(x_s * 1e9)
        if v < 0:
            v = 0
        e = v.bit_length() - 5
        if e < 0:
            e = 0
        i = (e << 4) + (v >> e)
        if i >= 672:
            i = 671
        self.counts[i] += 1
        self.n += 1
        self.total_ns += v
        if v > self.max_ns:
            self.max_ns = v
        if v < self.min_ns or self.min_ns < 0:
            self.min_ns = v


def _per_call_ns(fn: Any, values: list[Any], repeats: int) -> float:
    best = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for v in values:
            fn(v)
        best.append((time.perf_counter_ns() - t0) / len(values))
    return float(np.median(best))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="values per repeat")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    x = rng.lognormal(np.log(50e-6), 0.8, args.n)
    xs = [float(v) for v in x]
    xns = [int(v * 1e9) for v in x]
    rows: dict[str, Any] = {}

    ours = Histogram()
    rows["ours add(s)"] = _per_call_ns(ours.add, xs, args.repeats)
    rows["ours add(s) b=8"] = _per_call_ns(Histogram(8, 44).add, xs, args.repeats)
    rows["ours add_ns"] = _per_call_ns(Histogram().add_ns, xns, args.repeats)
    rows["the previous RT class add(s)"] = _per_call_ns(
        _PreviousLatencyHistogram().add, xs, args.repeats
    )
    ref = Histogram()
    for v in xs:
        ref.add(v)
    quant: dict[str, Any] = {
        "numpy": [float(np.quantile(x, p)) * 1e6 for p in (0.5, 0.99, 0.999)],
        "ours": [q * 1e6 for q in ref.quantiles_s((0.5, 0.99, 0.999))],
    }
    try:
        from hdrh.histogram import HdrHistogram as Hdrh
    except ImportError as exc:
        rows["hdrh record_value"] = f"not installed ({exc})"
    else:
        h = Hdrh(1, 3_600_000_000_000, 2)

        def rec(v: float) -> None:
            h.record_value(int(v * 1e9))

        rows["hdrh record_value"] = _per_call_ns(rec, xs, args.repeats)
        h = Hdrh(1, 3_600_000_000_000, 2)
        for v in xns:
            h.record_value(v)
        quant["hdrh"] = [h.get_value_at_percentile(p) * 1e-3 for p in (50.0, 99.0, 99.9)]
    out = {"per_call_ns": rows, "quantiles_us_p50_p99_p999": quant, "n": args.n}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"per-sample cost [ns per call], {args.n} values, median of {args.repeats} repeats")
    for k, v in rows.items():
        print(f"  {k:<32} {v:>8.1f}" if isinstance(v, float) else f"  {k:<32} {v}")
    print("quantiles p50 / p99 / p99.9 [µs]")
    for k, v in quant.items():
        print(f"  {k:<32} " + " / ".join(f"{q:.2f}" for q in v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
