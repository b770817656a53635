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
    """Counts of durations in fixed bins: bounded memory for hours of samples.

    Parameters
    ----------
    bin_ns : int
        Bin width (ns) below ``max_ns``: a percentile there is exact to within one bin.
    max_ns : int
        Beyond this, bins widen with the value: each doubling of the duration is split
        into ``octave_bins`` bins, so a percentile there is exact to ``1 / octave_bins``
        of its value (0.1 % by default), up to ``max_ns * 2**OCTAVES``.
    octave_bins : int

    A percentile is the lower edge of the bin of the nearest-rank sample; ``largest_ns``
    is exact. Negative values (clock steps) count in the first bin.
    """

    OCTAVES = 40

    def __init__(self, bin_ns: int = 1_000, max_ns: int = 100_000_000,
                 octave_bins: int = 1024) -> None:
        if bin_ns <= 0 or max_ns <= bin_ns or octave_bins < 1:
            raise ValueError(f'bin_ns = {bin_ns} must be > 0, max_ns = {max_ns} > bin_ns and '
                             f'octave_bins = {octave_bins} >= 1')
        self.bin_ns = int(bin_ns)
        self.max_ns = int(max_ns)
        self.octave_bins = int(octave_bins)
        self._linear = self.max_ns // self.bin_ns
        self.counts: NDArray[np.int64] = np.zeros(
            self._linear + self.OCTAVES * self.octave_bins, dtype=np.int64)
        self.count = 0
        self.largest_ns = 0

    def _indices(self, values_ns: NDArray[np.int64]) -> NDArray[np.intp]:
        values = np.maximum(values_ns, 0)
        index = (values // self.bin_ns).astype(np.intp)
        high = values >= self.max_ns
        if np.any(high):
            ratio = values[high] / self.max_ns  # >= 1
            octave = np.minimum(np.floor(np.log2(ratio)), self.OCTAVES - 1)
            sub = np.floor((ratio / 2.0**octave - 1.0) * self.octave_bins)
            index[high] = (self._linear + octave * self.octave_bins
                           + np.minimum(sub, self.octave_bins - 1)).astype(np.intp)
        return index

    def add(self, value_ns: int) -> None:
        """Count one duration (ns)."""
        if 0 <= value_ns < self.max_ns:
            self.counts[value_ns // self.bin_ns] += 1
        else:
            self.counts[self._indices(np.array([value_ns], dtype=np.int64))[0]] += 1
        self.count += 1
        if value_ns > self.largest_ns:
            self.largest_ns = value_ns

    def add_many(self, values_ns: ArrayLike) -> None:
        """Count every duration (ns) of an array."""
        values = np.asarray(values_ns, dtype=np.int64).ravel()
        if not values.size:
            return
        self.counts += np.bincount(self._indices(values), minlength=self.counts.size)
        self.count += int(values.size)
        self.largest_ns = max(self.largest_ns, int(values.max()))

    def _lower_edge(self, index: int) -> float:
        if index < self._linear:
            return float(index * self.bin_ns)
        octave, sub = divmod(index - self._linear, self.octave_bins)
        return self.max_ns * 2.0**octave * (1.0 + sub / self.octave_bins)

    def percentile_ns(self, q: float) -> float:
        """Nearest-rank q-th percentile (ns, the lower edge of its bin); NaN when empty."""
        return self.percentiles_ns(q)[0]

    def percentiles_ns(self, *qs: float) -> list[float]:
        """:meth:`percentile_ns` of each of ``qs``, from one pass over the bins."""
        if self.count == 0:
            return [math.nan] * len(qs)
        ranks = [nearest_rank(self.count, q) + 1 for q in qs]
        indices = np.searchsorted(np.cumsum(self.counts), ranks)
        return [self._lower_edge(int(i)) for i in indices]

    def reset(self) -> None:
        """Forget every value."""
        self.counts[:] = 0
        self.count = 0
        self.largest_ns = 0
