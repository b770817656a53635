"""The one percentile definition (nearest rank) and the bounded histogram, against sorting."""

from __future__ import annotations

import math
import random

import pytest

from cip_ros.core.stats import LatencyHistogram, percentile

RNG = random.Random(11)


def _rank(values: list[int], q: float) -> int:
    ordered = sorted(values)
    return ordered[max(0, math.ceil(q / 100.0 * len(ordered)) - 1)]


def test_percentile_is_the_nearest_rank_sample() -> None:
    values = [RNG.randrange(10**6) for _ in range(999)]
    for q in (0.0, 1.0, 50.0, 99.0, 99.9, 100.0):
        assert percentile(values, q) == _rank(values, q)
    assert math.isnan(percentile([], 50.0))
    with pytest.raises(ValueError, match='within'):
        percentile(values, 101.0)


@pytest.mark.parametrize('octave_bins', [64, 1024])
def test_histogram_percentiles_are_the_sample_percentiles_to_a_bin(octave_bins: int) -> None:
    bin_ns, max_ns = 10_000, 20_000_000
    histogram = LatencyHistogram(bin_ns=bin_ns, max_ns=max_ns, octave_bins=octave_bins)
    values = [RNG.randrange(2_000_000) for _ in range(5000)]
    values += [RNG.randrange(max_ns, 50 * max_ns) for _ in range(100)]  # the octave bins
    for value in values:
        histogram.add(value)
    qs = (50.0, 90.0, 99.0, 99.9, 100.0)
    got = histogram.percentiles_ns(*qs)
    for q, edge in zip(qs, got, strict=True):
        want = _rank(values, q)
        width = bin_ns if want < max_ns else want / octave_bins
        assert edge <= want < edge + width + 1, (q, edge, want)
        assert histogram.percentile_ns(q) == edge
    assert histogram.largest_ns == max(values) and histogram.count == len(values)
    histogram.reset()
    assert all(math.isnan(p) for p in histogram.percentiles_ns(50.0, 99.0))
