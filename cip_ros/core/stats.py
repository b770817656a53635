"""Order statistics used everywhere in cip_ros: one percentile definition.

Every median and p99 that cip_ros reports (node diagnostics, the plant's end-to-end
latency, the bag analysis, the benchmarks) is the **nearest-rank** percentile: the
smallest sample value such that at least q % of the samples are less than or equal to
it, i.e. the value of rank ``ceil(q / 100 * n)`` (1-based) in sorted order. It is
always one of the samples, never an interpolation between two.

Long-running statistics keep bounded memory with :class:`LatencyHistogram`, which
applies the same definition to values quantised to its bin width.
"""

from __future__ import annotations

from collections.abc import Sequence
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def nearest_rank(n: int, q: float) -> int:
    """0-based index of the q-th percentile in ``n`` sorted samples (nearest rank)."""
    if not 0.0 <= q <= 100.0:
        raise ValueError(f'percentile q = {q!r} must be within [0, 100]')
    return min(n - 1, max(0, int(math.ceil(q / 100.0 * n)) - 1))


def percentile(values: Sequence[float] | ArrayLike, q: float) -> float:
    """Nearest-rank q-th percentile of a sample; NaN when it is empty."""
    data = np.asarray(values, dtype=float).ravel()
    if data.size == 0:
        return math.nan
    k = nearest_rank(int(data.size), q)
    return float(np.partition(data, k)[k])


class LatencyHistogram:
    """Counts of non-negative durations in fixed bins: bounded memory for hours of samples.

    Parameters
    ----------
    bin_ns : int
        Bin width (ns); a percentile is exact to within one bin.
    max_ns : int
        Values at or above this go into one overflow bin (reported as ``max_ns``).

    Negative values (clock steps) count in the first bin.
    """

    def __init__(self, bin_ns: int = 1_000, max_ns: int = 100_000_000) -> None:
        if bin_ns <= 0 or max_ns <= bin_ns:
            raise ValueError(f'bin_ns = {bin_ns} must be > 0 and max_ns = {max_ns} > bin_ns')
        self.bin_ns = int(bin_ns)
        self.max_ns = int(max_ns)
        self._bins = max_ns // bin_ns
        self.counts: NDArray[np.int64] = np.zeros(self._bins + 1, dtype=np.int64)
        self.count = 0
        self.largest_ns = 0

    def add(self, value_ns: int) -> None:
        """Count one duration (ns)."""
        index = value_ns // self.bin_ns
        if index < 0:
            index = 0
        elif index > self._bins:
            index = self._bins
        self.counts[index] += 1
        self.count += 1
        if value_ns > self.largest_ns:
            self.largest_ns = value_ns

    def percentile_ns(self, q: float) -> float:
        """Nearest-rank q-th percentile (ns, the bin's lower edge); NaN when empty."""
        if self.count == 0:
            return math.nan
        k = nearest_rank(self.count, q)
        index = int(np.searchsorted(np.cumsum(self.counts), k + 1))
        return float(min(index * self.bin_ns, self.max_ns))

    def reset(self) -> None:
        """Forget every value."""
        self.counts[:] = 0
        self.count = 0
        self.largest_ns = 0
