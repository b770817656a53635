"""Indices accumulated slice by slice, equal to the whole-array computations (ROS-free).

The analysis sees a run as a sequence of stamp-ordered slices
(:mod:`cip_ros.analysis.stamp_order`). Each accumulator here keeps what its result needs
and no more: running sums for the trapezoid integrals of eqs. (22)-(24) (the same terms
``dt * (y[i] + y[i+1]) / 2`` as :func:`scipy.integrate.trapezoid`, carried across slice
boundaries), maxima, the sample after the last one outside a settling band, the last
``steady_window_s`` of samples, per-second command counts, and a histogram of 1 us
bins per latency (percentiles to the microsecond in bounded memory).

The time window follows :func:`cip_ros.core.metrics.compute_metrics`: state samples with
``start - 1e-9 <= t <= end + 1e-9``; its first and last sample (``lo``, ``hi``) bound
the encoder statistics, completeness and latencies as in the whole-array analysis.
Samples beyond the newest state sample wait in a :class:`WindowGate` until ``hi`` is
known.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import DTypeLike, NDArray

from cip_ros.core.errors import ConfigError
from cip_ros.core.metrics import Metrics
from cip_ros.core.stats import LatencyHistogram, percentile

TOLERANCE_S = 1e-9
"""Window edges are widened by this much (as in ``compute_metrics``)."""


SUM_BLOCK = 4096
"""Trapezoid terms summed at a time (numpy's pairwise sum) before they join the total."""


class GrowableArray:
    """An append-only numpy array (capacity doubles)."""

    def __init__(self, dtype: DTypeLike, capacity: int = 1024) -> None:
        self._data = np.empty(capacity, dtype=dtype)
        self.size = 0

    def extend(self, values: NDArray[Any]) -> None:
        """Append ``values`` (cast to the array's dtype)."""
        need = self.size + values.size
        if need > self._data.size:
            grown = np.empty(max(need, 2 * self._data.size), dtype=self._data.dtype)
            grown[:self.size] = self._data[:self.size]
            self._data = grown
        self._data[self.size:need] = values
        self.size = need

    def view(self) -> NDArray[Any]:
        """The values so far (a view)."""
        return self._data[:self.size]


class WindowClock:
    """The analysis window as the state samples reveal it.

    Attributes
    ----------
    origin_ns : int or None
        Stamp of t = 0 (set by the caller before the first slice is processed).
    start_s, end_s : float or None
        The requested window (None: the first / last state sample).
    lo, hi : float or None
        Times of the first and the last state sample in the window (``hi`` is final once
        :attr:`closed`).
    newest_ns : int or None
        Stamp of the newest state sample in the window so far.
    closed : bool
        No further state sample can be in the window.
    """

    def __init__(self, start_s: float | None, end_s: float | None) -> None:
        self.origin_ns: int | None = None
        self.start_s = start_s
        self.end_s = end_s
        self.first_s: float | None = None
        self.lo: float | None = None
        self.hi: float | None = None
        self.newest_ns: int | None = None
        self.closed = False

    def seconds(self, stamp_ns: NDArray[np.int64]) -> NDArray[np.float64]:
        """Stamps on the run's time axis (s)."""
        assert self.origin_ns is not None
        return ((stamp_ns - self.origin_ns) * 1e-9).astype(np.float64)


class WindowGate:
    """Holds stamp-ordered items until the window says whether they are in it.

    An item at or before the newest windowed state sample is in the window if it is not
    before ``lo``; later ones wait until the window closes, then ``t <= hi + 1e-9``
    decides.
    """

    def __init__(self, clock: WindowClock, columns: int = 0,
                 dtype: DTypeLike = np.float64) -> None:
        self.clock = clock
        self._stamps: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._payload = np.zeros((0, columns), dtype=dtype)

    def push(self, stamps: NDArray[np.int64], payload: NDArray[np.generic] | None = None
             ) -> tuple[NDArray[np.int64], NDArray[np.generic]]:
        """Add stamp-ordered items; return those now known to be in the window."""
        if payload is None:
            payload = np.zeros((stamps.size, self._payload.shape[1]), self._payload.dtype)
        clock = self.clock
        if not self._stamps.size and clock.lo is not None and not clock.closed and stamps.size \
                and clock.seconds(stamps[:1])[0] >= clock.lo - TOLERANCE_S:
            # Nothing waits and the items start inside the window: no copy needed.
            assert clock.newest_ns is not None
            count = int(np.searchsorted(stamps, clock.newest_ns, side='right'))
            self._stamps, self._payload = stamps[count:], payload[count:]
            return stamps[:count], payload[:count]
        if self.clock.lo is None and self.clock.start_s is not None and stamps.size:
            # lo >= start - 1e-9: what lies before start - 2e-9 is out of the window.
            early = self.clock.seconds(stamps) < self.clock.start_s - 2 * TOLERANCE_S
            stamps, payload = stamps[~early], payload[~early]
        self._stamps = np.concatenate([self._stamps, stamps])
        self._payload = np.concatenate([self._payload, payload])
        return self._settle()

    def _settle(self) -> tuple[NDArray[np.int64], NDArray[np.generic]]:
        clock = self.clock
        if clock.lo is None:
            if not clock.closed:
                return self._take(0)
            self._stamps, self._payload = self._stamps[:0], self._payload[:0]
            return self._take(0)
        t = clock.seconds(self._stamps)
        keep = t >= clock.lo - TOLERANCE_S
        self._stamps, self._payload, t = self._stamps[keep], self._payload[keep], t[keep]
        if clock.closed:
            assert clock.hi is not None
            inside = int(np.count_nonzero(t <= clock.hi + TOLERANCE_S))
            stamps, payload = self._take(inside)
            self._stamps, self._payload = self._stamps[:0], self._payload[:0]
            return stamps, payload
        assert clock.newest_ns is not None
        return self._take(int(np.searchsorted(self._stamps, clock.newest_ns, side='right')))

    def _take(self, count: int) -> tuple[NDArray[np.int64], NDArray[np.generic]]:
        stamps, payload = self._stamps[:count], self._payload[:count]
        self._stamps, self._payload = self._stamps[count:], self._payload[count:]
        return stamps, payload

    def flush(self) -> tuple[NDArray[np.int64], NDArray[np.generic]]:
        """After the window closed: the waiting items inside it."""
        return self._settle()


class _Settling:
    """Time after which |error| stays within a band (``cip_ros.core.metrics``)."""

    def __init__(self, band: float) -> None:
        self.band = band
        self.ever_outside = False
        self.after_last_outside: float | None = None

    def add(self, t: NDArray[np.float64], error: NDArray[np.float64]) -> None:
        if not t.size:
            return
        if self.ever_outside and self.after_last_outside is None:
            self.after_last_outside = float(t[0])
        outside = np.flatnonzero(np.abs(error) > self.band)
        if outside.size:
            self.ever_outside = True
            last = int(outside[-1])
            self.after_last_outside = float(t[last + 1]) if last + 1 < t.size else None

    def result(self, t0: float) -> float:
        if not self.ever_outside:
            return 0.0
        if self.after_last_outside is None:
            return math.inf
        return float(self.after_last_outside - t0)


class MetricsAccumulator:
    """IAE_x, IAE_theta, IAC (eqs. 22-24) and the response figures, slice by slice.

    The commanded acceleration is held between commands: a state sample at ``t`` takes
    the last command (in stamp order) with stamp time <= ``t + 1e-9``, and 0 before the
    first command.
    """

    def __init__(self, clock: WindowClock, *, x_ref_m: float, x_band_m: float,
                 theta_band_rad: float, steady_window_s: float) -> None:
        self.clock = clock
        self.x_ref_m = x_ref_m
        self.steady_window_s = steady_window_s
        self._carry_stamps = np.zeros(0, dtype=np.int64)
        self._carry_values = np.zeros((0, 2))
        self._cmd_t = np.zeros(0)
        self._cmd_u = np.zeros(0)
        self._held_u = 0.0
        self._count = 0
        self._previous: NDArray[np.float64] | None = None  # t, |ex|, |eth|, |u| of the last
        self._sums = np.zeros(3)
        self._pending = np.zeros((0, 3))  # trapezoid terms not yet in a full block
        self._peaks = np.zeros(2)
        self._finite = [True, True, True]
        self._settling = (_Settling(x_band_m), _Settling(theta_band_rad))
        self._tail = np.zeros((0, 3))
        self._last_s: float | None = None  # the newest state sample, in the window or not
        self.t0: float | None = None

    def add(self, state_stamps: NDArray[np.int64], state_values: NDArray[np.float64],
            cmd_stamps: NDArray[np.int64], cmd_u: NDArray[np.float64],
            frontier_ns: int | None) -> None:
        """One slice: state stamps and (x, theta), command stamps and u."""
        clock = self.clock
        if clock.closed:
            return
        self._cmd_t = np.concatenate([self._cmd_t, clock.seconds(cmd_stamps)])
        self._cmd_u = np.concatenate([self._cmd_u, cmd_u])
        stamps = np.concatenate([self._carry_stamps, state_stamps])
        values = np.concatenate([self._carry_values, state_values])
        # A command up to ~1 ns after a state sample counts for it (t + 1e-9): samples
        # that close to the frontier wait for the next slice's commands.
        ready = stamps.size if frontier_ns is None else int(
            np.searchsorted(stamps, frontier_ns - 2, side='left'))
        self._carry_stamps, self._carry_values = stamps[ready:], values[ready:]
        if not ready:
            return
        t = clock.seconds(stamps[:ready])
        u = self._held(t)
        if clock.first_s is None:
            clock.first_s = float(t[0])
        self._last_s = float(t[-1])
        start = clock.first_s if clock.start_s is None else clock.start_s
        mask = t >= start - TOLERANCE_S
        if clock.end_s is not None:
            beyond = t > clock.end_s + TOLERANCE_S
            clock.closed = bool(beyond.any())
            mask &= ~beyond
        self._window(t[mask], values[:ready][mask], u[mask], stamps[:ready][mask])

    def _held(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        if not self._cmd_t.size:
            return np.full(t.size, self._held_u)
        held = np.searchsorted(self._cmd_t, t + 1e-9, side='right') - 1
        u = np.where(held >= 0, self._cmd_u[np.clip(held, 0, None)], self._held_u)
        used = int(held.max()) if held.size else -1
        if used >= 0:
            self._held_u = float(self._cmd_u[used])
            self._cmd_t, self._cmd_u = self._cmd_t[used + 1:], self._cmd_u[used + 1:]
        return np.asarray(u, dtype=np.float64)

    def _window(self, t: NDArray[np.float64], values: NDArray[np.float64],
                u: NDArray[np.float64], stamps: NDArray[np.int64]) -> None:
        if not t.size:
            return
        clock = self.clock
        if clock.lo is None:
            clock.lo = float(t[0])
            self.t0 = float(t[0])
        clock.hi, clock.newest_ns = float(t[-1]), int(stamps[-1])
        ex, eth = values[:, 0] - self.x_ref_m, values[:, 1]
        for i, signal in enumerate((ex, eth, u)):
            self._finite[i] = self._finite[i] and bool(np.all(np.isfinite(signal)))
        self._count += t.size
        current = np.column_stack([t, np.abs(ex), np.abs(eth), np.abs(u)])
        rows = current if self._previous is None else np.vstack([self._previous, current])
        if rows.shape[0] > 1:
            d = rows[1:, 0] - rows[:-1, 0]
            terms = d[:, None] * (rows[1:, 1:] + rows[:-1, 1:]) / 2.0
            pending = np.vstack([self._pending, terms])
            # Summed in blocks of SUM_BLOCK terms counted from the window's start, so the
            # floats do not depend on where the bag's slices begin and end.
            full = pending.shape[0] - pending.shape[0] % SUM_BLOCK
            for start in range(0, full, SUM_BLOCK):
                self._sums += pending[start:start + SUM_BLOCK].sum(axis=0)
            self._pending = pending[full:]
        self._previous = current[-1:]
        self._peaks = np.maximum(self._peaks, [current[:, 1].max(), current[:, 2].max()])
        self._settling[0].add(t, ex)
        self._settling[1].add(t, eth)
        tail = np.vstack([self._tail, np.column_stack([t, ex, eth])])
        self._tail = tail[tail[:, 0] >= t[-1] - self.steady_window_s]

    def finish(self) -> None:
        """Process the samples held back at the end."""
        self.add(np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0, dtype=np.int64),
                 np.zeros(0), None)
        self.clock.closed = True

    def metrics(self) -> Metrics:
        """The indices over the window.

        Raises
        ------
        ConfigError
            If the window holds fewer than two samples or a signal is not finite.
        """
        clock = self.clock
        if self._count < 2:
            lo = clock.first_s if clock.start_s is None else clock.start_s
            hi = self._last_s if clock.end_s is None else clock.end_s
            msg = (f'metrics window [{lo}, {hi}] s holds {self._count} samples; it needs '
                   f'at least 2')
            raise ConfigError(msg)
        for name, finite in zip(('x', 'theta', 'u'), self._finite, strict=True):
            if not finite:
                msg = f'signal {name} holds non-finite values in the window'
                raise ConfigError(msg)
        assert clock.lo is not None and clock.hi is not None and self.t0 is not None
        steady = self._tail[self._tail[:, 0] >= clock.hi - self.steady_window_s]
        sums = self._sums + self._pending.sum(axis=0)
        return Metrics(
            start_s=clock.lo, end_s=clock.hi, iae_x=float(sums[0]),
            iae_theta=float(sums[1]), iac=float(sums[2]),
            peak_cart_m=float(self._peaks[0]), peak_angle_rad=float(self._peaks[1]),
            settling_time_x_s=self._settling[0].result(self.t0),
            settling_time_theta_s=self._settling[1].result(self.t0),
            steady_x_min_m=float(steady[:, 1].min()), steady_x_max_m=float(steady[:, 1].max()),
            steady_theta_min_rad=float(steady[:, 2].min()),
            steady_theta_max_rad=float(steady[:, 2].max()))


def _contains(sorted_stamps: NDArray[np.int64], wanted: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Which of ``wanted`` occur in the sorted ``sorted_stamps``."""
    if not sorted_stamps.size:
        return np.zeros(wanted.size, dtype=np.bool_)
    index = np.searchsorted(sorted_stamps, wanted)
    found = sorted_stamps[np.minimum(index, sorted_stamps.size - 1)] == wanted
    return np.asarray(found & (index < sorted_stamps.size), dtype=np.bool_)


class EncoderAccounting:
    """Encoder samples in the window, their gaps and dropped samples, per-topic completeness.

    Parameters
    ----------
    clock : WindowClock
    period_s : float or None
        Nominal sample period; None: the median gap (then the gaps are kept, 8 bytes each).
    topics : sequence of str
        Downstream topics whose completeness is counted.
    """

    def __init__(self, clock: WindowClock, period_s: float | None,
                 topics: list[str]) -> None:
        self.clock = clock
        self.period_s = period_s
        self.topics = topics
        self._gate = WindowGate(clock, len(topics), np.bool_)
        self._received = {t: WindowGate(clock) for t in topics}
        self.samples = 0
        self.missing = dict.fromkeys(topics, 0)
        self.received = dict.fromkeys(topics, 0)
        self._last_t: float | None = None
        self._gaps = GrowableArray(np.float64) if period_s is None else None
        self._dropped = 0
        self.largest_gap_s = 0.0
        self._any_gap = False

    def add(self, encoder_stamps: NDArray[np.int64],
            topic_stamps: dict[str, NDArray[np.int64]]) -> None:
        """One slice: the encoder's stamps and each downstream topic's."""
        unique = encoder_stamps
        if unique.size > 1:
            unique = unique[np.concatenate([[True], unique[1:] != unique[:-1]])]
        present = np.column_stack([_contains(topic_stamps[t], unique) for t in self.topics]) \
            if self.topics else np.zeros((unique.size, 0), dtype=np.bool_)
        self._count(*self._gate.push(unique, present))
        for topic in self.topics:
            stamps, _ = self._received[topic].push(topic_stamps[topic])
            self.received[topic] += int(stamps.size)

    def finish(self) -> None:
        """Count what waited for the window to close."""
        self._count(*self._gate.flush())
        for topic in self.topics:
            stamps, _ = self._received[topic].flush()
            self.received[topic] += int(stamps.size)

    def _count(self, stamps: NDArray[np.int64], present: NDArray[np.generic]) -> None:
        if not stamps.size:
            return
        t = self.clock.seconds(stamps)
        self.samples += int(t.size)
        for i, topic in enumerate(self.topics):
            self.missing[topic] += int(np.count_nonzero(~present[:, i].astype(bool)))
        with_last = t if self._last_t is None else np.concatenate([[self._last_t], t])
        gaps = np.diff(with_last)
        self._last_t = float(t[-1])
        if not gaps.size:
            return
        self._any_gap = True
        self.largest_gap_s = max(self.largest_gap_s, float(gaps.max()))
        if self._gaps is not None:
            self._gaps.extend(gaps)
        elif self.period_s is not None and self.period_s > 0.0:
            self._dropped += int(np.clip(np.rint(gaps / self.period_s) - 1, 0, None).sum())

    def period(self) -> float:
        """The nominal period, else the median (nearest rank) gap; NaN without gaps."""
        if self.period_s is not None:
            return self.period_s
        assert self._gaps is not None
        return percentile(self._gaps.view(), 50.0) if self._gaps.size else math.nan

    def dropped(self) -> int:
        """Samples missing from the stamp sequence against the period."""
        if not self._any_gap:
            return 0
        if self._gaps is None:
            return self._dropped
        period = self.period()
        if not period > 0.0:
            return 0
        gaps = self._gaps.view()
        return int(np.clip(np.rint(gaps / period) - 1, 0, None).sum())


class LatencyAccumulator:
    """Log time - stamp of one topic over the window, in a histogram of 1 us bins.

    Memory stays at about 1 MB however long the run: the percentiles are the nearest-rank
    ones of the values rounded down to the microsecond (below 100 ms; to 0.1 % above),
    the maximum is exact (core.stats.LatencyHistogram).
    """

    def __init__(self, clock: WindowClock) -> None:
        self._gate = WindowGate(clock, 1, np.int64)
        self._histogram = LatencyHistogram(bin_ns=1_000)

    def add(self, stamps: NDArray[np.int64], log_ns: NDArray[np.int64]) -> None:
        """One slice of the topic."""
        _, ages = self._gate.push(stamps, (log_ns - stamps)[:, None])
        self._histogram.add_many(ages[:, 0])

    def finish(self) -> None:
        """Take what waited for the window to close."""
        _, ages = self._gate.flush()
        self._histogram.add_many(ages[:, 0])

    def stats(self) -> tuple[int, float, float, float] | None:
        """(samples, median, p99, max) in ms; None without samples."""
        histogram = self._histogram
        if not histogram.count:
            return None
        return (histogram.count, histogram.percentile_ns(50.0) * 1e-6,
                histogram.percentile_ns(99.0) * 1e-6, histogram.largest_ns * 1e-6)


class CommandRates:
    """Commands per whole second of stamp time over the window; and per second of log time.

    Commands well before the newest state sample are counted into per-second bins at
    once; the last two seconds wait until the window's end says which whole seconds it
    holds.
    """

    _TAIL_S = 2.0

    def __init__(self, clock: WindowClock) -> None:
        self.clock = clock
        self._early: list[NDArray[np.float64]] = []
        self._tail = np.zeros(0)
        self._bins = GrowableArray(np.int64)
        self.messages = 0
        self.log_min: int | None = None
        self.log_max: int | None = None

    def add(self, stamps: NDArray[np.int64], log_ns: NDArray[np.int64]) -> None:
        """One slice of commands."""
        if not stamps.size:
            return
        self.messages += int(stamps.size)
        low, high = int(log_ns.min()), int(log_ns.max())
        self.log_min = low if self.log_min is None else min(self.log_min, low)
        self.log_max = high if self.log_max is None else max(self.log_max, high)
        t = self.clock.seconds(stamps)
        if self.clock.lo is None:
            if self.clock.start_s is not None:
                t = t[t >= self.clock.start_s - TOLERANCE_S]  # lo >= start - 1e-9
            self._early.append(t)
            return
        self._bin(np.concatenate([*self._early, self._tail, t]))
        self._early = []

    def _bin(self, t: NDArray[np.float64]) -> None:
        clock = self.clock
        assert clock.lo is not None and clock.hi is not None
        t = t[t >= clock.lo]
        settled = t < clock.hi - self._TAIL_S
        self._tail = t[~settled]
        index = np.floor(t[settled] - clock.lo).astype(np.intp)
        if index.size:
            counts = np.bincount(index)
            grown = max(self._bins.size, counts.size)
            self._bins.extend(np.zeros(grown - self._bins.size, dtype=np.int64))
            self._bins.view()[:counts.size] += counts

    def rates(self) -> tuple[float, float]:
        """(median, minimum) commands per whole second of the window (nearest rank)."""
        clock = self.clock
        if clock.lo is None or clock.hi is None:
            return math.nan, math.nan
        lo, hi = clock.lo, clock.hi
        tail = np.concatenate([*self._early, self._tail])
        tail = tail[tail >= lo]
        span = hi - lo
        if span <= 0.0:
            return math.nan, math.nan
        whole = int(math.floor(span + 1e-9))
        if whole < 1:
            rate = int(((tail >= lo) & (tail <= hi)).sum()) / span
            return rate, rate
        inside = tail[tail < lo + whole]
        counts = np.zeros(max(whole, self._bins.size), dtype=np.int64)
        counts[:self._bins.size] = self._bins.view()
        extra = np.bincount(np.floor(inside - lo).astype(np.intp), minlength=whole)
        counts[:extra.size] += extra
        counts = counts[:whole]
        return float(percentile(counts, 50.0)), float(counts.min())

    def wall_rate(self) -> float:
        """Commands per second of log time (NaN for fewer than two)."""
        if self.messages < 2 or self.log_min is None or self.log_max is None:
            return math.nan
        span_s = (self.log_max - self.log_min) * 1e-9
        return (self.messages - 1) / span_s if span_s > 0 else math.nan
