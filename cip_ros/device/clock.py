"""Device time (us, 32-bit, wrapping) to host time (ns), with offset and drift tracked.

Method (``docs/device_protocol.md``, "Clock mapping"): every STATE gives an *upper*
sample of the offset, ``host_rx_ns - 1000 * device_us``, which is the true offset plus
that frame's transport latency (>= 0). The least-delayed frames lie on the lower
envelope of these samples; it is found with a minimum over blocks of ``block_us`` of
device time, and each time a block completes a straight line is fitted through the
minima of the last ``window_blocks`` completed blocks: a Theil-Sen line first (the
median of the pairwise slopes, robust to blocks that a stall delayed as a whole),
then least squares over the blocks at most ``3 x 1.4826 x MAD`` (at least
``OUTLIER_FLOOR_NS``) above its median residual, and a slope beyond
``MAX_DRIFT_PPM`` is bounded (:func:`_bounded_fit`). The slope is the drift of the
device's crystal against the host clock, the line's value at a device time the
offset then. A block's minimum is final when the block ends, so the fit is refreshed
once per block and costs nothing between.

The minimum latency itself cannot be told apart from the offset by listening alone.
Frames the other way bound it: a COMMAND or request sent at ``host_tx_ns`` that the
device reports as arriving at ``device_us`` gives a *lower* sample,
``host_tx_ns - 1000 * device_us``, at most the true offset. With both kinds the true
offset lies between the two envelopes; the mapping then takes the midpoint, whose
error is at most half the gap (``uncertainty_ns``), plus the fit's error. (A lower
sample above the upper envelope, possible only through stamping errors, moves the
midpoint up by half the overlap.) With upper samples only the mapping is the upper
envelope, which is late by the minimum latency.
"""

from __future__ import annotations

from collections import deque
import math
from typing import NamedTuple

from cip_ros.device.sequence import Unwrapper

OUTLIER_FLOOR_NS = 20_000.0
"""Blocks within this of the line's median residual always count in the fit (ns)."""

MAX_DRIFT_PPM = 20_000.0
"""The largest drift a fit may give (ppm): 2 %, beyond a crystal (100 ppm) and an MCU's
internal RC oscillator (1 %). Two or three blocks at start-up, one of them delayed as a
whole (a backlog read late), would otherwise give a line of any slope."""

DELAYED_BLOCK_NS = 1_000_000.0
"""A block this far above the lowest under a bounded slope was delayed as a whole (ns)."""


class ClockEstimate(NamedTuple):
    """The current mapping, for diagnostics."""

    offset_ns: float
    """Host time minus 1000 x device time at the newest sample (ns)."""
    drift_ppm: float
    """Rate of the host clock against the device's, minus one (ppm)."""
    uncertainty_ns: float
    """Half the gap between the envelopes (ns); NaN without host-to-device samples."""
    blocks: int
    """Blocks in the fit."""


class _Block:
    __slots__ = ('start_us', 'upper_x', 'upper_y', 'lower_x', 'lower_y')

    def __init__(self, start_us: int) -> None:
        self.start_us = start_us
        self.upper_x = 0
        self.upper_y = math.inf
        self.lower_x = 0
        self.lower_y = -math.inf


class DeviceClock:
    """Maps the device's microsecond clock to the host's nanosecond clock.

    Parameters
    ----------
    block_us : int
        Device time per block of the minimum filter (us).
    window_blocks : int
        Blocks in the fit; the window is ``block_us * window_blocks`` of device time.
    """

    def __init__(self, block_us: int = 200_000, window_blocks: int = 25) -> None:
        if block_us <= 0 or window_blocks < 2:
            raise ValueError(f'block_us = {block_us} must be > 0 and window_blocks = '
                             f'{window_blocks} >= 2')
        self.block_us = int(block_us)
        self._blocks: deque[_Block] = deque(maxlen=int(window_blocks) + 1)  # + the open one
        self._device = Unwrapper()
        self._fit: tuple[float, float, float, float] | None = None  # x0, y0, slope, low
        self._dirty = False
        self.samples = 0

    def reset(self) -> None:
        """Forget every sample (the device restarted)."""
        self._blocks.clear()
        self._device.reset()
        self._fit = None
        self._dirty = False
        self.samples = 0

    @property
    def ready(self) -> bool:
        """At least one STATE has been seen."""
        return bool(self._blocks)

    def unwrap(self, device_us: int) -> int:
        """Device time as an unbounded integer (us), relative to the newest STATE's."""
        return self._device.nearest(device_us)

    def _block_for(self, x_us: int) -> _Block | None:
        blocks = self._blocks
        if not blocks or x_us >= blocks[-1].start_us + self.block_us:
            start = x_us - x_us % self.block_us
            blocks.append(_Block(start))
            self._dirty = True  # a block completed: refit
            return blocks[-1]
        for block in reversed(blocks):
            if block.start_us <= x_us:
                return block
        return None

    def add_device_to_host(self, device_us: int, host_rx_ns: int) -> None:
        """A frame stamped ``device_us`` by the device arrived at ``host_rx_ns``."""
        x = self._device.update(device_us)
        self.samples += 1
        y = host_rx_ns - 1000 * x
        block = self._block_for(x)
        if block is not None and y < block.upper_y:
            block.upper_x, block.upper_y = x, y
            self._dirty = self._dirty or len(self._blocks) <= 2

    def add_host_to_device(self, host_tx_ns: int, device_us: int) -> None:
        """A frame sent at ``host_tx_ns`` arrived at the device at ``device_us``."""
        if not self._device.started:
            return
        x = self._device.nearest(device_us)
        y = host_tx_ns - 1000 * x
        block = self._block_for(x)
        if block is not None and y > block.lower_y:
            block.lower_x, block.lower_y = x, y
            self._dirty = self._dirty or len(self._blocks) <= 2

    def _refit(self) -> tuple[float, float, float, float]:
        # Completed blocks only (their minima are final), unless there are too few yet.
        blocks = list(self._blocks)
        if len(blocks) > 2:
            blocks.pop()
        points = [(b.upper_x, b.upper_y) for b in blocks if b.upper_y < math.inf]
        x0 = float(points[-1][0])
        y0 = float(points[-1][1])
        slope = 0.0
        if len(points) >= 2:
            xs = [float(x) - x0 for x, _ in points]
            ys = [float(y) - y0 for _, y in points]
            slope = _median([(ys[j] - ys[i]) / (xs[j] - xs[i])
                             for i in range(len(xs)) for j in range(i + 1, len(xs))
                             if xs[j] != xs[i]] or [0.0])
            residuals = [y - slope * x for x, y in zip(xs, ys, strict=True)]
            centre = _median(residuals)
            spread = _median([abs(r - centre) for r in residuals])
            limit = centre + max(3.0 * 1.4826 * spread, OUTLIER_FLOOR_NS)
            keep = [(x, y) for x, y, r in zip(xs, ys, residuals, strict=True) if r <= limit]
            icpt = centre
            if len(keep) >= 2:
                slope, icpt = _line([x for x, _ in keep], [y for _, y in keep])
            if abs(slope) > MAX_DRIFT_PPM / 1000.0:
                slope, icpt = _bounded_fit(xs, ys, slope)
            y0 += icpt
        low = -math.inf
        for b in blocks:
            if b.lower_y > -math.inf:
                gap = b.lower_y - (y0 + slope * (b.lower_x - x0))
                low = max(low, gap)
        return x0, y0, slope, low

    def _current(self) -> tuple[float, float, float, float]:
        if self._dirty or self._fit is None:
            if not self._blocks:
                raise ValueError('no device time sample yet: cannot map device time')
            self._fit = self._refit()
            self._dirty = False
        return self._fit

    def to_host_ns(self, device_us: int) -> int:
        """Host time (ns) of a device time (raw 32-bit us, unwrapped near the newest)."""
        x0, y0, slope, low = self._current()
        x = self._device.nearest(device_us)
        offset = y0 + slope * (x - x0)
        if low > -math.inf:
            offset += 0.5 * low
        return 1000 * x + round(offset)

    def estimate(self) -> ClockEstimate:
        """Offset, drift and uncertainty of the current mapping."""
        x0, y0, slope, low = self._current()
        x = float(self._device.value)
        offset = y0 + slope * (x - x0)
        half = math.nan
        if low > -math.inf:
            offset += 0.5 * low
            half = 0.5 * abs(low)
        # offset grows by `slope` ns per us of device time: slope / 1000 = ppm / 1e6
        fitted = len(self._blocks) - 1 if len(self._blocks) > 2 else len(self._blocks)
        return ClockEstimate(offset, slope * 1000.0, half, fitted)


def _bounded_fit(xs: list[float], ys: list[float], slope: float) -> tuple[float, float]:
    """A line of at most MAX_DRIFT_PPM through blocks that a slope beyond it came from.

    No clock drifts so: some block was delayed as a whole (a backlog read late), and with
    few blocks the robust fit cannot outvote it. Every block is an upper bound of the
    offset, so under the bounded slope the lowest residual is the least delayed block;
    blocks more than DELAYED_BLOCK_NS above it are left out and the line is fitted again.
    """
    bound = MAX_DRIFT_PPM / 1000.0  # ns per us
    slope = math.copysign(bound, slope)
    residuals = [y - slope * x for x, y in zip(xs, ys, strict=True)]
    lowest = min(residuals)
    keep = [(x, y) for x, y, r in zip(xs, ys, residuals, strict=True)
            if r <= lowest + DELAYED_BLOCK_NS]
    if len(keep) < 2:
        x, y = keep[0]
        return 0.0, y  # one block: no drift to be seen
    slope, icpt = _line([x for x, _ in keep], [y for _, y in keep])
    if abs(slope) > bound:
        slope = math.copysign(bound, slope)
        icpt = min(y - slope * x for x, y in keep)
    return slope, icpt


def _median(values: list[float]) -> float:
    ordered = sorted(values)
    n = len(ordered)
    return ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2])


def _line(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least-squares slope and intercept of y over x."""
    n = len(xs)
    mx = sum(xs) / n
    my = sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0.0:
        return 0.0, my
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
    return slope, my - slope * mx
