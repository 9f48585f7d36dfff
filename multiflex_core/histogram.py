"""Fixed-size log-linear histograms of durations (the HdrHistogram layout), in integer ns.

The one histogram of the project: the RT loop's stage timings, the controller emulator's
wake lateness and setpoint inter-arrival, and the soak's figures all use
:class:`Histogram`, with a resolution chosen per use.

Layout (with ``b = sub_bits``): a value ``v`` [ns] below ``2^b`` has its own bucket;
above, every power of two ``[2^k, 2^(k+1))`` is split into ``2^(b-1)`` equal
sub-buckets, so the relative resolution is ``2^-(b-1)`` everywhere (b = 5: 6.25 %,
b = 8: 0.78 %)::

    e = max(0, bit_length(v) - b)          bucket(v) = e · 2^(b-1) + (v >> e)
    n_buckets = (max_bits - b) · 2^(b-1) + 2^b

Values of ``2^max_bits`` ns and more land in the last bucket (the maximum stays exact).
The bucket count is fixed at construction, so memory never grows with a run's length:
the default ``b = 5``, ``max_bits = 45`` (the RT loop's) has 672 buckets up to 9.8 h;
``b = 8``, ``max_bits = 44`` (the soak's) 4,864 up to 4.9 h.

``add`` costs about 0.5 µs in CPython and allocates nothing but small ints (the
``hdrhistogram`` package's ``record_value`` costs about three times that:
``tests/bench/bench_histogram.py`` prints both). Counts are a list (``add`` on a list is
cheapest) or, with ``array=True``, an int64 array for run totals that only ever merge
windows.

Quantiles are the upper edge of the bucket that holds the ``p``-th value, clamped to the
observed maximum: never below the true quantile, at most one bucket above it.

Pure: no clock, no I/O; the caller measures and hands in durations.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["DEFAULT_FIELDS", "FULL_FIELDS", "Histogram", "MIN_FIELDS"]

DEFAULT_FIELDS: tuple[str, ...] = ("n", "mean", "p50", "p99", "p999", "max")
"""What :meth:`Histogram.summary_us` reports by default (the RT loop's telemetry)."""
MIN_FIELDS: tuple[str, ...] = ("n", "mean", "min", "p50", "p99", "p999", "max")
"""The default plus the minimum (the soak's figures)."""
FULL_FIELDS: tuple[str, ...] = ("n", "mean", "std", "min", "p50", "p99", "p999", "max")
"""Every figure (the controller emulator's statistics)."""

_QUANTILE_FIELDS = {"p50": 0.5, "p90": 0.9, "p99": 0.99, "p999": 0.999, "p9999": 0.9999}
_KNOWN_FIELDS = frozenset(("n", "mean", "std", "min", "max", *_QUANTILE_FIELDS))


class _Layout:
    """The tables of one ``(sub_bits, max_bits)`` layout, shared by its histograms."""

    __slots__ = ("n", "zeros", "upper_ns")

    def __init__(self, sub_bits: int, max_bits: int) -> None:
        half = 1 << (sub_bits - 1)
        self.n = (max_bits - sub_bits) * half + (1 << sub_bits)
        self.zeros = [0] * self.n
        self.upper_ns = [_bounds_ns(i, sub_bits, half)[1] for i in range(self.n)]


_LAYOUTS: dict[tuple[int, int], _Layout] = {}


def _layout(sub_bits: int, max_bits: int) -> _Layout:
    key = (sub_bits, max_bits)
    lay = _LAYOUTS.get(key)
    if lay is None:
        lay = _LAYOUTS[key] = _Layout(sub_bits, max_bits)
    return lay


def _bounds_ns(i: int, sub_bits: int, half: int) -> tuple[int, int]:
    if i < (1 << sub_bits):
        return i, i + 1
    e = i // half - 1
    m = i - e * half
    return m << e, (m + 1) << e


class Histogram:
    """Histogram of non-negative durations [s], recorded in integer nanoseconds.

    Args:
        sub_bits: ``b``: exact below ``2^b`` ns, relative resolution ``2^-(b-1)`` above.
        max_bits: values up to ``2^max_bits`` ns are resolved; larger ones are clamped
            into the last bucket.
        array: keep the counts in an int64 array (run totals that only merge) instead
            of a list (histograms filled by ``add``).

    Raises:
        ValueError: a layout outside ``2 <= sub_bits <= 16``, ``sub_bits < max_bits <= 62``.
    """

    __slots__ = (
        "sub_bits",
        "max_bits",
        "_half",
        "_last",
        "_layout",
        "counts",
        "n",
        "total_ns",
        "total_sq_ns",
        "min_ns",
        "max_ns",
    )

    N_BUCKETS = 672
    """Bucket count of the default layout (``sub_bits = 5``, ``max_bits = 45``)."""

    def __init__(self, sub_bits: int = 5, max_bits: int = 45, *, array: bool = False) -> None:
        if not (2 <= sub_bits <= 16 and sub_bits < max_bits <= 62):
            raise ValueError(
                f"need 2 <= sub_bits <= 16 and sub_bits < max_bits <= 62 ({sub_bits}, {max_bits})"
            )
        self.sub_bits = sub_bits
        self.max_bits = max_bits
        self._half = 1 << (sub_bits - 1)
        self._layout = _layout(sub_bits, max_bits)
        self._last = self._layout.n - 1
        self.counts: Any = np.zeros(self._layout.n, np.int64) if array else [0] * self._layout.n
        self.n = 0
        self.total_ns = 0
        self.total_sq_ns = 0
        self.min_ns = -1
        self.max_ns = 0

    @property
    def n_buckets(self) -> int:
        """Number of buckets (fixed at construction)."""
        return self._layout.n

    @property
    def upper_ns(self) -> list[int]:
        """Upper (exclusive) edge [ns] of every bucket (shared, do not modify); bucket ``i``
        spans ``[upper_ns[i-1], upper_ns[i])`` (the buckets are contiguous from 0)."""
        return self._layout.upper_ns

    # ------------------------------------------------------------------ recording

    def add(self, x_s: float) -> None:
        """Record one duration [s] (negative or NaN → 0)."""
        v = int(x_s * 1e9) if x_s > 0.0 else 0
        e = v.bit_length() - self.sub_bits
        if e < 0:
            e = 0
        i = e * self._half + (v >> e)
        if i > self._last:
            i = self._last
        self.counts[i] += 1
        self.n += 1
        self.total_ns += v
        self.total_sq_ns += v * v
        if v > self.max_ns:
            self.max_ns = v
        if v < self.min_ns or self.min_ns < 0:
            self.min_ns = v

    def add_ns(self, v: int) -> None:
        """Record one duration [ns] (an int; negative → 0)."""
        if v < 0:
            v = 0
        e = v.bit_length() - self.sub_bits
        if e < 0:
            e = 0
        i = e * self._half + (v >> e)
        if i > self._last:
            i = self._last
        self.counts[i] += 1
        self.n += 1
        self.total_ns += v
        self.total_sq_ns += v * v
        if v > self.max_ns:
            self.max_ns = v
        if v < self.min_ns or self.min_ns < 0:
            self.min_ns = v

    def reset(self) -> None:
        """Forget everything recorded (not while another thread adds)."""
        self.counts[:] = self._layout.zeros
        self.n = 0
        self.total_ns = 0
        self.total_sq_ns = 0
        self.min_ns = -1
        self.max_ns = 0

    def merge(self, other: Histogram) -> None:
        """Add ``other``'s counts (same layout) into this histogram (vectorised).

        Raises:
            ValueError: the layouts differ.
        """
        if (other.sub_bits, other.max_bits) != (self.sub_bits, self.max_bits):
            raise ValueError(
                f"cannot merge histograms of different layouts "
                f"({other.sub_bits}, {other.max_bits}) into ({self.sub_bits}, {self.max_bits})"
            )
        self._merge_array(np.asarray(other.counts, dtype=np.int64), other)

    def _merge_array(self, a: NDArray[np.int64], other: Histogram) -> None:
        if isinstance(self.counts, np.ndarray):
            self.counts += a
        else:
            self.counts[:] = (np.asarray(self.counts, dtype=np.int64) + a).tolist()
        self.n += other.n
        self.total_ns += other.total_ns
        self.total_sq_ns += other.total_sq_ns
        self.max_ns = max(self.max_ns, other.max_ns)
        if other.min_ns >= 0 and (self.min_ns < 0 or other.min_ns < self.min_ns):
            self.min_ns = other.min_ns

    def drain_into(
        self, total: Histogram, fields: Sequence[str] = DEFAULT_FIELDS
    ) -> dict[str, float]:
        """:meth:`summary_us`, then add the counts into ``total`` (same layout) and
        :meth:`reset` — with one list → array conversion (~40 µs for 672 buckets instead
        of ~110 µs for the three calls: a thread that publishes holds the GIL for it)."""
        if self.n == 0:
            return {"n": 0}
        a = np.array(self.counts, dtype=np.int64)
        out = self._summary(np.cumsum(a), fields, None)
        total._merge_array(a, self)
        self.reset()
        return out

    # ------------------------------------------------------------------ reading

    def bucket_bounds_ns(self, i: int) -> tuple[int, int]:
        """``[lower, upper)`` edges [ns] of bucket ``i``."""
        return _bounds_ns(i, self.sub_bits, self._half)

    def nonzero(self) -> Iterator[tuple[int, int, int]]:
        """``(lower_ns, upper_ns, count)`` of every non-empty bucket, ascending."""
        for i, c in enumerate(self.counts):
            if c:
                lo, hi = self.bucket_bounds_ns(i)
                yield lo, hi, int(c)

    def count_above_s(self, x_s: float) -> int:
        """How many recorded values exceed ``x_s`` [s] (buckets whose lower bound is at or
        above it count whole: exact to the bucket resolution)."""
        v = int(x_s * 1e9)
        return sum(c for lo, _hi, c in self.nonzero() if lo >= v)

    def quantile_s(self, p: float) -> float:
        """``p``-quantile [s] (0 ≤ p ≤ 1): the upper edge of the bucket holding it, clamped
        to the maximum (conservative); NaN when empty."""
        return self.quantiles_s((p,))[0]

    def quantiles_s(self, ps: Sequence[float]) -> list[float]:
        """Several quantiles [s] in one vectorised pass (NaN when empty)."""
        if self.n == 0:
            return [math.nan] * len(ps)
        cum = np.cumsum(np.asarray(self.counts, dtype=np.int64))
        return self._quantiles(cum, np.asarray(ps, dtype=float))

    def _quantiles(self, cum: NDArray[np.int64], ps: NDArray[np.float64]) -> list[float]:
        # the first bucket whose cumulative count reaches p·n (at least the first value)
        targets = np.maximum(np.clip(ps, 0.0, 1.0) * self.n, 0.5)
        idx = np.minimum(np.searchsorted(cum, targets, side="left"), self._last)
        upper = self._layout.upper_ns
        return [min(upper[int(i)], self.max_ns) * 1e-9 for i in idx]

    @property
    def mean_s(self) -> float:
        """Mean [s] (NaN when empty)."""
        return self.total_ns / self.n * 1e-9 if self.n else math.nan

    @property
    def std_s(self) -> float:
        """Standard deviation [s] of the recorded values (NaN when empty)."""
        if not self.n:
            return math.nan
        m = self.total_ns / self.n
        return math.sqrt(max(self.total_sq_ns / self.n - m * m, 0.0)) * 1e-9

    def summary_us(
        self, fields: Sequence[str] = DEFAULT_FIELDS, ndigits: int | None = None
    ) -> dict[str, float]:
        """The named figures [µs] (``n`` a count), in ``fields`` order: any of ``n``,
        ``mean``, ``std``, ``min``, ``p50``, ``p90``, ``p99``, ``p999``, ``p9999``,
        ``max``; rounded to ``ndigits`` decimals if given. Only ``{"n": 0}`` when empty.

        Raises:
            ValueError: an unknown field name.
        """
        bad = [f for f in fields if f not in _KNOWN_FIELDS]
        if bad:
            raise ValueError(f"unknown summary field(s) {bad} (known: {sorted(_KNOWN_FIELDS)})")
        if self.n == 0:
            return {"n": 0}
        return self._summary(np.cumsum(np.asarray(self.counts, dtype=np.int64)), fields, ndigits)

    def _summary(
        self, cum: NDArray[np.int64], fields: Sequence[str], ndigits: int | None
    ) -> dict[str, float]:
        qf = [f for f in fields if f in _QUANTILE_FIELDS]
        qs = dict(
            zip(qf, self._quantiles(cum, np.array([_QUANTILE_FIELDS[f] for f in qf])), strict=True)
        )
        out: dict[str, float] = {}
        for f in fields:
            if f == "n":
                out[f] = self.n
                continue
            if f == "mean":
                v = self.total_ns / self.n * 1e-3
            elif f == "std":
                v = self.std_s * 1e6
            elif f == "min":
                v = self.min_ns * 1e-3
            elif f == "max":
                v = self.max_ns * 1e-3
            else:
                v = qs[f] * 1e6
            out[f] = round(v, ndigits) if ndigits is not None else v
        return out

    def bins_us(self) -> list[list[float]]:
        """``[[lower_us, upper_us, count], …]`` of the non-empty buckets (for plots and
        offline percentiles; at most :attr:`n_buckets` rows)."""
        return [[lo * 1e-3, hi * 1e-3, c] for lo, hi, c in self.nonzero()]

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
            counts.append(int(self.counts[i]))
        return edges, counts

    # ------------------------------------------------------------------ serialization

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (sparse counts ``[[bucket, count], …]``)."""
        return {
            "sub_bits": self.sub_bits,
            "max_bits": self.max_bits,
            "n": self.n,
            "total_ns": self.total_ns,
            "total_sq_ns": self.total_sq_ns,
            "min_ns": self.min_ns,
            "max_ns": self.max_ns,
            "counts": [[i, int(c)] for i, c in enumerate(self.counts) if c],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Histogram:
        """Inverse of :meth:`to_dict` (``total_sq_ns`` optional: older files lack it).

        Raises:
            ValueError: a malformed dictionary.
        """
        try:
            h = cls(int(d["sub_bits"]), int(d["max_bits"]))
            for i, c in d["counts"]:
                h.counts[int(i)] += int(c)
            h.n = int(d["n"])
            h.total_ns = int(d["total_ns"])
            h.total_sq_ns = int(d.get("total_sq_ns", 0))
            h.min_ns = int(d["min_ns"])
            h.max_ns = int(d["max_ns"])
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"not a histogram dictionary: {exc}") from None
        return h
