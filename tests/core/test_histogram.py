"""multiflex_core.histogram: the one fixed-size duration histogram (RT loop, emulator, soak)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from multiflex_core.histogram import DEFAULT_FIELDS, FULL_FIELDS, MIN_FIELDS, Histogram

LAYOUTS = [(5, 45), (8, 44)]  # the RT loop's / emulator's, the soak's


def _filled(x: np.ndarray, sub_bits: int = 5, max_bits: int = 45) -> Histogram:
    h = Histogram(sub_bits, max_bits)
    for v in x:
        h.add(float(v))
    return h


@pytest.mark.parametrize(("sub_bits", "max_bits"), LAYOUTS)
def test_quantiles_are_within_one_bucket_above_the_exact_ones(sub_bits: int, max_bits: int) -> None:
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.lognormal(np.log(4e-3), 0.05, 30_000), rng.exponential(2e-4, 3_000)])
    h = _filled(x, sub_bits, max_bits)
    size = h.n_buckets
    assert len(h.counts) == size == (max_bits - sub_bits) * 2 ** (sub_bits - 1) + 2**sub_bits
    res = 2.0 ** -(sub_bits - 1)
    for p in (0.5, 0.9, 0.99, 0.999):
        ref = float(np.quantile(x, p))
        got = h.quantile_s(p)
        assert ref <= got * (1 + 1e-9) and got <= ref * (1 + res) + 1e-9, (p, ref, got)
    assert h.quantiles_s((0.5, 0.99)) == [h.quantile_s(0.5), h.quantile_s(0.99)]
    assert h.max_ns == int(x.max() * 1e9) and h.min_ns == int(x.min() * 1e9)
    assert h.quantile_s(1.0) == h.max_ns * 1e-9
    assert h.quantile_s(0.0) <= h.bucket_bounds_ns(int(np.flatnonzero(h.counts)[0]))[1] * 1e-9
    # values above a threshold (the soak's "would trip a 3-period watchdog" count)
    for thr in (4.2e-3, 4.5e-3, 1e-4):
        exact = int(np.sum(x > thr))
        got = h.count_above_s(thr)
        assert exact - int(np.sum((x > thr) & (x < thr * (1 + res)))) <= got
        assert got <= exact + int(np.sum((x > thr / (1 + res)) & (x <= thr)))
    assert h.count_above_s(x.max() * 2) == 0 and h.count_above_s(0.0) == h.n


def test_bucket_layout_is_the_rt_loops_and_the_soaks() -> None:
    """Bucket = e·2^(b−1) + (v >> e), e = max(0, bit_length(v) − b): the layout the RT loop's
    and the soak's former classes used, so their figures do not move."""
    rng = np.random.default_rng(2)
    for b, mb in LAYOUTS:
        h = Histogram(b, mb)
        half = 1 << (b - 1)
        for v in [0, 1, 2**b - 1, 2**b, 2**b + 1, *rng.integers(0, 2**40, 200).tolist()]:
            h.reset()
            h.add_ns(int(v))
            e = max(0, int(v).bit_length() - b)
            assert int(np.flatnonzero(h.counts)[0]) == e * half + (int(v) >> e)
            lo, hi = h.bucket_bounds_ns(e * half + (int(v) >> e))
            assert lo <= v < hi
        up = h.upper_ns
        assert up[0] == 1 and all(a < c for a, c in zip(up, up[1:], strict=False))
        assert all(h.bucket_bounds_ns(i)[0] == (up[i - 1] if i else 0) for i in range(len(up)))
    assert Histogram().n_buckets == Histogram.N_BUCKETS == 672


def test_out_of_range_values_and_add_ns() -> None:
    h = Histogram()
    h.add(-1.0)  # negative counts as 0
    h.add(float("nan"))  # so does NaN
    h.add(1e6)  # beyond 2^45 ns: the last bucket, the maximum exact
    assert h.counts[0] == 2 and h.counts[-1] == 1 and h.max_ns == int(1e15) and h.min_ns == 0
    g = Histogram()
    for v in (0, 7, 123_456, 4_000_000):
        g.add_ns(v)
        h2 = Histogram()
        h2.add(v * 1e-9 + 1e-13)
        assert np.flatnonzero(h2.counts).tolist() == [np.flatnonzero(_one_ns(v).counts)[0]]
    g.add_ns(-5)
    assert g.n == 5 and g.min_ns == 0 and g.max_ns == 4_000_000


def _one_ns(v: int) -> Histogram:
    h = Histogram()
    h.add_ns(v)
    return h


def test_summaries_name_their_figures() -> None:
    rng = np.random.default_rng(1)
    x = rng.lognormal(np.log(50e-6), 0.8, 20_000)
    h = _filled(x)
    s = h.summary_us()
    assert tuple(s) == DEFAULT_FIELDS  # the RT loop's telemetry keys
    assert tuple(h.summary_us(MIN_FIELDS)) == MIN_FIELDS  # the soak's
    full = h.summary_us(FULL_FIELDS)  # the emulator's
    assert tuple(full) == FULL_FIELDS
    assert full["n"] == 20_000
    assert full["mean"] == pytest.approx(x.mean() * 1e6, abs=1e-3)  # integer ns
    assert full["std"] == pytest.approx(x.std() * 1e6, rel=1e-4)
    assert full["min"] == pytest.approx(x.min() * 1e6, abs=1e-3)
    assert full["max"] == pytest.approx(x.max() * 1e6, abs=1e-3)
    assert full["p50"] == pytest.approx(h.quantile_s(0.5) * 1e6)
    r = h.summary_us(MIN_FIELDS, ndigits=3)
    assert all(r[k] == round(r[k], 3) for k in r)
    assert r["p99"] == pytest.approx(s["p99"], abs=5e-4)
    with pytest.raises(ValueError, match="unknown summary field"):
        h.summary_us(("n", "p42"))
    h.reset()
    assert h.n == 0 and h.summary_us(FULL_FIELDS) == {"n": 0}
    assert math.isnan(h.quantile_s(0.5)) and math.isnan(h.mean_s) and math.isnan(h.std_s)


@pytest.mark.parametrize("array", [False, True])
def test_merge_and_drain_into_the_run_total(array: bool) -> None:
    rng = np.random.default_rng(3)
    a, b = rng.exponential(1e-4, 5_000), rng.exponential(3e-4, 7_000)
    ha, hb, both = _filled(a), _filled(b), _filled(np.concatenate([a, b]))
    total = Histogram(array=array)
    assert ha.drain_into(total) == _filled(a).summary_us()
    assert ha.n == 0 and not any(ha.counts)  # drained
    total.merge(hb)
    assert list(total.counts) == list(both.counts)
    assert (total.n, total.total_ns, total.total_sq_ns) == (both.n, both.total_ns, both.total_sq_ns)
    assert (total.min_ns, total.max_ns) == (both.min_ns, both.max_ns)
    assert total.summary_us(FULL_FIELDS) == both.summary_us(FULL_FIELDS)
    assert Histogram().drain_into(total) == {"n": 0}
    with pytest.raises(ValueError, match="different layouts"):
        total.merge(Histogram(8, 44))


def test_dict_round_trip_and_plot_forms() -> None:
    rng = np.random.default_rng(4)
    h = _filled(rng.lognormal(np.log(4e-3), 0.1, 5_000), 8, 44)
    g = Histogram.from_dict(json.loads(json.dumps(h.to_dict())))
    assert g.counts == h.counts and g.summary_us(FULL_FIELDS) == h.summary_us(FULL_FIELDS)
    old = {k: v for k, v in h.to_dict().items() if k != "total_sq_ns"}  # files of before
    assert Histogram.from_dict(old).quantiles_s((0.5, 0.999)) == h.quantiles_s((0.5, 0.999))
    for bad in ({}, {"sub_bits": 8}, {**h.to_dict(), "counts": [[10**9, 1]]}):
        with pytest.raises(ValueError):
            Histogram.from_dict(bad)
    edges, counts = h.edges_counts_us()
    assert len(edges) == len(counts) + 1 and sum(counts) == h.n
    assert all(a < b for a, b in zip(edges, edges[1:], strict=False))
    bins = h.bins_us()
    assert sum(c for _lo, _hi, c in bins) == h.n and all(lo < hi for lo, hi, _c in bins)
    assert Histogram().edges_counts_us() == ([], []) and Histogram().bins_us() == []


def test_bad_layouts_are_refused() -> None:
    for b, mb in ((1, 40), (17, 40), (8, 8), (8, 63)):
        with pytest.raises(ValueError, match="sub_bits"):
            Histogram(b, mb)
