"""A fixed-size, log-spaced histogram for timing figures (jitter, lateness).

Memory does not grow with run time: ``bins_per_decade`` bins per decade between
``lo`` and ``hi`` (plus an underflow and an overflow bin), and running count, sum,
sum of squares, min and max. Quantiles are read from the bins (resolution
``10**(1/bins_per_decade)``, i.e. about ±6 % with the default 20 bins per decade).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["LogHistogram"]


class LogHistogram:
    """Histogram of non-negative values [s] in log-spaced bins.

    Args:
        lo: lower edge of the first regular bin (> 0); smaller values go to bin 0.
        hi: upper edge of the last regular bin; larger values go to the last bin.
        bins_per_decade: resolution.
    """

    __slots__ = (
        "lo",
        "hi",
        "bpd",
        "_log_lo",
        "n_regular",
        "counts",
        "n",
        "total",
        "total_sq",
        "min",
        "max",
    )

    def __init__(self, lo: float = 1e-6, hi: float = 10.0, bins_per_decade: int = 20) -> None:
        if not (0.0 < lo < hi) or bins_per_decade < 1:
            raise ValueError(f"need 0 < lo < hi and bins_per_decade >= 1 (lo={lo}, hi={hi})")
        self.lo = lo
        self.hi = hi
        self.bpd = int(bins_per_decade)
        self._log_lo = math.log10(lo)
        self.n_regular = int(math.ceil((math.log10(hi) - self._log_lo) * self.bpd - 1e-9))
        self.counts = [0] * (self.n_regular + 2)
        self.n = 0
        self.total = 0.0
        self.total_sq = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, x: float) -> None:
        """Record one value (negative values count as 0)."""
        if x < 0.0:
            x = 0.0
        if x < self.lo:
            i = 0
        else:
            i = 1 + int((math.log10(x) - self._log_lo) * self.bpd)
            if i > self.n_regular:
                i = self.n_regular + 1
        self.counts[i] += 1
        self.n += 1
        self.total += x
        self.total_sq += x * x
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x

    def reset(self) -> None:
        """Forget everything recorded."""
        for i in range(len(self.counts)):
            self.counts[i] = 0
        self.n = 0
        self.total = self.total_sq = 0.0
        self.min = math.inf
        self.max = -math.inf

    def edges(self, i: int) -> tuple[float, float]:
        """Lower and upper edge of bin ``i``."""
        if i <= 0:
            return 0.0, self.lo
        if i > self.n_regular:
            return self.hi, math.inf
        return (10.0 ** (self._log_lo + (i - 1) / self.bpd), 10.0 ** (self._log_lo + i / self.bpd))

    def quantile(self, p: float) -> float:
        """Approximate ``p``-quantile (0..1): the upper edge of the bin holding it,
        clamped to the observed ``[min, max]``; NaN when empty."""
        if self.n == 0:
            return math.nan
        target = p * self.n
        acc = 0
        for i, c in enumerate(self.counts):
            acc += c
            if c and acc >= target:
                return min(max(self.edges(i)[1], self.min), self.max)
        return self.max

    @property
    def mean(self) -> float:
        """Mean of the recorded values (NaN when empty)."""
        return self.total / self.n if self.n else math.nan

    @property
    def std(self) -> float:
        """Standard deviation of the recorded values (NaN when empty)."""
        if not self.n:
            return math.nan
        m = self.total / self.n
        return math.sqrt(max(self.total_sq / self.n - m * m, 0.0))

    def summary(self, scale: float = 1e6) -> dict[str, Any]:
        """Count, mean, std, min, p50, p99, p99.9 and max, multiplied by ``scale``
        (default: seconds → µs)."""
        if self.n == 0:
            return {"n": 0}
        return {
            "n": self.n,
            "mean": self.mean * scale,
            "std": self.std * scale,
            "min": self.min * scale,
            "p50": self.quantile(0.5) * scale,
            "p99": self.quantile(0.99) * scale,
            "p999": self.quantile(0.999) * scale,
            "max": self.max * scale,
        }
