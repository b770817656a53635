"""Wrapping 32-bit quantities on the host: sequence numbers, device time, counts.

Every one of them is unwrapped the same way: the signed 32-bit difference from the
previous value is added to a Python integer. That is exact as long as consecutive
values are less than 2^31 apart: 35 min of device time, 26 km of cart travel at
80000 counts/m, 2^31 frames.
"""

from __future__ import annotations

from cip_ros.device.protocol import diff_u32


class Unwrapper:
    """Unwraps a 32-bit counter into an unbounded integer.

    Parameters
    ----------
    signed : bool
        The raw values are signed (counts, steps) rather than unsigned (time, seq);
        the first value then unwraps to itself, negative or not.
    """

    def __init__(self, *, signed: bool = False) -> None:
        self._signed = signed
        self._last_raw: int | None = None
        self.value = 0

    @property
    def started(self) -> bool:
        """A value has been seen."""
        return self._last_raw is not None

    def update(self, raw: int) -> int:
        """The unwrapped value of the next raw sample."""
        if self._last_raw is None:
            self.value = raw
        else:
            self.value += diff_u32(raw, self._last_raw)
        self._last_raw = raw
        return self.value

    def nearest(self, raw: int) -> int:
        """Unwrap ``raw`` relative to the last value without taking it as the newest."""
        if self._last_raw is None:
            return raw
        return self.value + diff_u32(raw, self._last_raw)

    def reset(self) -> None:
        """Forget the history (a device restart)."""
        self._last_raw = None
        self.value = 0


REORDER_WINDOW = 16
"""A frame at most this far behind the newest is reordered, not a sequence started again."""


class SequenceTracker:
    """Counts gaps, duplicates and reordering in one direction's sequence numbers.

    The difference ``d = seq - last`` is taken modulo 2^32 as a signed number:
    ``d == 1`` is the next frame, ``d > 1`` a gap of ``d - 1`` lost frames, ``d == 0`` a
    duplicate, ``d < 0`` a frame older than the newest (reordered or replayed), which
    does not move the newest (spec 7.4). A device restart shows as a jump back to a small
    number: a sequence that goes back to below ``restart_below`` from more than
    REORDER_WINDOW (or ``restart_below``, if smaller) above is counted in ``restarts``.
    :attr:`kind` names what the last update was.
    """

    FIRST, NEXT, GAP, DUPLICATE, REORDERED, RESTART = (
        'first', 'next', 'gap', 'duplicate', 'reordered', 'restart')

    def __init__(self, restart_below: int = 16) -> None:
        self.restart_below = restart_below
        self.last: int | None = None
        self.received = 0
        self.gaps = 0
        self.lost = 0
        self.duplicates = 0
        self.reordered = 0
        self.restarts = 0
        self.kind = self.FIRST
        """What the last update was: one of the class's kinds."""

    def update(self, seq: int) -> int:
        """Take the next sequence number; return how many frames were lost before it."""
        self.received += 1
        last = self.last
        if last is None:
            self.last = seq
            self.kind = self.FIRST
            return 0
        d = diff_u32(seq, last)
        if d == 1:
            self.last = seq
            self.kind = self.NEXT
            return 0
        if d > 1:
            self.gaps += 1
            self.lost += d - 1
            self.last = seq
            self.kind = self.GAP
            return d - 1
        if d == 0:
            self.duplicates += 1
            self.kind = self.DUPLICATE
            return 0
        if seq < self.restart_below and diff_u32(last, seq) > min(self.restart_below,
                                                                   REORDER_WINDOW):
            self.restarts += 1
            self.last = seq
            self.kind = self.RESTART
            return 0
        self.reordered += 1
        self.kind = self.REORDERED
        return 0

    def reset(self) -> None:
        """Forget the newest sequence number (keeps the counters)."""
        self.last = None
