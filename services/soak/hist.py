"""A fixed-size HdrHistogram-style histogram of durations (log-linear buckets, integer ns).

Layout (as HdrHistogram, with ``b = sub_bits``): a value ``v`` [ns] below ``2^b`` has its
own bucket; above, every power of two ``[2^k, 2^(k+1))`` is split into ``2^(b-1)`` equal
sub-buckets, so the relative resolution is ``2^-(b-1)`` everywhere (b = 8: 0.78 %)::

    e = max(0, bit_length(v) - b)          bucket(v) = e · 2^(b-1) + (v >> e)

The bucket count is fixed by ``sub_bits`` and ``max_bits`` (the largest representable
value is ``2^max_bits`` ns; larger values land in the last bucket), so memory does not
grow with the run's duration: b = 8 and 2^44 ns (4.9 h) give 4,864 buckets. ``add`` costs
about 0.5 µs in CPython and allocates nothing but small ints.

Quantiles are the upper edge of the bucket that holds the ``p``-th value, clamped to the
observed maximum (conservative: never below the true quantile by more than one bucket).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

__all__ = ["HdrHistogram"]


class HdrHistogram:
    """Histogram of non-negative durations [s], recorded in integer nanoseconds.

    Args:
        sub_bits: ``b``: exact below ``2^b`` ns, relative resolution ``2^-(b-1)`` above.
        max_bits: values up to ``2^max_bits`` ns are resolved; larger ones are clamped.
    """

    __slots__ = ("sub_bits", "max_bits", "_half", "counts", "n", "total_ns", "min_ns", "max_ns")

    def __init__(self, sub_bits: int = 8, max_bits: int = 44) -> None:
        if not (2 <= sub_bits <= 16 and sub_bits < max_bits <= 62):
            raise ValueError(
                f"need 2 <= sub_bits <= 16 and sub_bits < max_bits <= 62 ({sub_bits}, {max_bits})"
            )
        self.sub_bits = sub_bits
        self.max_bits = max_bits
        self._half = 1 << (sub_bits - 1)
        self.counts = [0] * self.n_buckets
        self.n = 0
        self.total_ns = 0
        self.min_ns = -1
        self.max_ns = 0

    @property
    def n_buckets(self) -> int:
        """Number of buckets (fixed at construction)."""
        return (self.max_bits - self.sub_bits) * self._half + (1 << self.sub_bits)

    # ------------------------------------------------------------------ recording

    def add(self, x_s: float) -> None:
        """Record one duration [s] (negative or NaN → 0)."""
        v = int(x_s * 1e9) if x_s > 0.0 else 0
        self.add_ns(v)

    def add_ns(self, v: int) -> None:
        """Record one duration [ns] (an int ≥ 0)."""
        if v < 0:
            v = 0
        e = v.bit_length() - self.sub_bits
        if e < 0:
            e = 0
        i = e * self._half + (v >> e)
        counts = self.counts
        if i >= len(counts):
            i = len(counts) - 1
        counts[i] += 1
        self.n += 1
        self.total_ns += v
        if v > self.max_ns:
            self.max_ns = v
        if v < self.min_ns or self.min_ns < 0:
            self.min_ns = v

    def reset(self) -> None:
        """Forget everything recorded."""
        for i in range(len(self.counts)):
            self.counts[i] = 0
        self.n = 0
        self.total_ns = 0
        self.min_ns = -1
        self.max_ns = 0

    def merge(self, other: HdrHistogram) -> None:
        """Add ``other``'s counts (same layout) into this histogram.

        Raises:
            ValueError: the layouts differ.
        """
        if (other.sub_bits, other.max_bits) != (self.sub_bits, self.max_bits):
            raise ValueError("cannot merge histograms of different layouts")
        for i, c in enumerate(other.counts):
            if c:
                self.counts[i] += c
        self.n += other.n
        self.total_ns += other.total_ns
        self.max_ns = max(self.max_ns, other.max_ns)
        if other.min_ns >= 0 and (self.min_ns < 0 or other.min_ns < self.min_ns):
            self.min_ns = other.min_ns

    # ------------------------------------------------------------------ reading

    def bucket_bounds_ns(self, i: int) -> tuple[int, int]:
        """``[lower, upper)`` edges [ns] of bucket ``i``."""
        if i < (1 << self.sub_bits):
            return i, i + 1
        e = i // self._half - 1
        m = i - e * self._half
        return m << e, (m + 1) << e

    def nonzero(self) -> Iterator[tuple[int, int, int]]:
        """``(lower_ns, upper_ns, count)`` of every non-empty bucket, ascending."""
        for i, c in enumerate(self.counts):
            if c:
                lo, hi = self.bucket_bounds_ns(i)
                yield lo, hi, c

    def count_above_s(self, x_s: float) -> int:
        """How many recorded values exceed ``x_s`` [s] (buckets whose lower bound is at or
        above it count whole: exact to the bucket resolution)."""
        v = int(x_s * 1e9)
        return sum(c for lo, _hi, c in self.nonzero() if lo >= v)

    def quantiles_s(self, ps: Sequence[float]) -> list[float]:
        """Quantiles [s] for the probabilities ``ps`` (NaN when empty)."""
        if self.n == 0:
            return [math.nan] * len(ps)
        targets = sorted((max(0.0, min(1.0, p)) * self.n, k) for k, p in enumerate(ps))
        out = [math.nan] * len(ps)
        acc = 0
        j = 0
        for i, c in enumerate(self.counts):
            if not c:
                continue
            acc += c
            while j < len(targets) and acc >= targets[j][0]:
                upper = self.bucket_bounds_ns(i)[1]
                out[targets[j][1]] = min(upper, self.max_ns) * 1e-9
                j += 1
            if j == len(targets):
                break
        for _t, k in targets[j:]:
            out[k] = self.max_ns * 1e-9
        return out

    def quantile_s(self, p: float) -> float:
        """One quantile [s]."""
        return self.quantiles_s((p,))[0]

    @property
    def mean_s(self) -> float:
        """Mean [s] (NaN when empty)."""
        return self.total_ns / self.n * 1e-9 if self.n else math.nan

    def summary_us(self) -> dict[str, float]:
        """``n``, ``mean``, ``min``, ``p50``, ``p99``, ``p999``, ``max`` [µs] (only ``n`` when empty)."""
        if self.n == 0:
            return {"n": 0}
        p50, p99, p999 = self.quantiles_s((0.5, 0.99, 0.999))
        return {
            "n": self.n,
            "mean": round(self.mean_s * 1e6, 3),
            "min": round(self.min_ns * 1e-3, 3),
            "p50": round(p50 * 1e6, 3),
            "p99": round(p99 * 1e6, 3),
            "p999": round(p999 * 1e6, 3),
            "max": round(self.max_ns * 1e-3, 3),
        }

    # ------------------------------------------------------------------ serialization

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (sparse counts ``[[bucket, count], …]``)."""
        return {
            "sub_bits": self.sub_bits,
            "max_bits": self.max_bits,
            "n": self.n,
            "total_ns": self.total_ns,
            "min_ns": self.min_ns,
            "max_ns": self.max_ns,
            "counts": [[i, c] for i, c in enumerate(self.counts) if c],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HdrHistogram:
        """Inverse of :meth:`to_dict`.

        Raises:
            ValueError: a malformed dictionary.
        """
        try:
            h = cls(int(d["sub_bits"]), int(d["max_bits"]))
            for i, c in d["counts"]:
                h.counts[int(i)] += int(c)
            h.n = int(d["n"])
            h.total_ns = int(d["total_ns"])
            h.min_ns = int(d["min_ns"])
            h.max_ns = int(d["max_ns"])
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"not a histogram dictionary: {exc}") from None
        return h

    def edges_counts_us(self) -> tuple[list[float], list[int]]:
        """Contiguous ``edges`` [µs] (len k+1) and ``counts`` (len k) spanning the non-empty
        range (empty buckets inside it included with count 0) — for step plots."""
        nz = [i for i, c in enumerate(self.counts) if c]
        if not nz:
            return [], []
        edges = [self.bucket_bounds_ns(nz[0])[0] * 1e-3]
        counts = []
        for i in range(nz[0], nz[-1] + 1):
            edges.append(self.bucket_bounds_ns(i)[1] * 1e-3)
            counts.append(self.counts[i])
        return edges, counts
