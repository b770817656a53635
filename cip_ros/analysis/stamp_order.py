"""Messages of several topics, from storage order into stamp order, in bounded memory.

A bag stores messages by log time; the analysis wants each topic by stamp, and the
topics side by side (a state sample with the command held at its stamp, an encoder
sample with the messages that carry its stamp). :class:`StampMerger` buffers what
arrives and releases :class:`Slice` objects: every sample of every topic with a stamp
below a *frontier*, each topic sorted by (stamp, log time, storage order), the next
slice starting where the last one ended.

The frontier trails the newest stamp of the slowest *live* topic (one that had a
message within ``idle_ns`` of log time of the newest message) by ``holdback_ns``. A
message whose stamp falls below a frontier already released would be out of place:
:class:`StampOrderError` tells the caller to start over with ``holdback_ns=None``,
which keeps everything until :meth:`StampMerger.finish` (the exact order, in memory
proportional to the bag).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

DEFAULT_HOLDBACK_NS = 2_000_000_000
"""How far behind the slowest live topic's newest stamp the frontier stays (ns)."""
DEFAULT_IDLE_NS = 5_000_000_000
"""A topic without a message for this much log time no longer holds the frontier (ns)."""


class StampOrderError(Exception):
    """A message's stamp lies before samples already released."""


@dataclass(frozen=True)
class Samples:
    """Samples of one topic sorted by stamp.

    Attributes
    ----------
    stamp_ns, log_ns : (n,) int64
    values : (n, m) float64
        The requested value columns.
    """

    stamp_ns: NDArray[np.int64]
    log_ns: NDArray[np.int64]
    values: NDArray[np.float64]

    @property
    def count(self) -> int:
        """Number of samples."""
        return int(self.stamp_ns.size)


@dataclass(frozen=True)
class Slice:
    """Every buffered sample with a stamp below ``frontier_ns`` (None: all that remained)."""

    frontier_ns: int | None
    samples: Mapping[str, Samples]


class _Pending:
    """Buffered samples of one topic, as arrays in arrival order."""

    def __init__(self, columns: int) -> None:
        self.columns = columns
        self.parts: list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64],
                               NDArray[np.float64]]] = []
        self.newest_stamp: int | None = None
        self.newest_log: int | None = None

    def take(self, frontier: int | None) -> Samples:
        """Remove and return the samples below ``frontier`` (all for None), sorted."""
        if not self.parts:
            empty = np.zeros(0, dtype=np.int64)
            return Samples(empty, empty, np.zeros((0, self.columns)))
        stamp, log, seq, values = (np.concatenate([p[i] for p in self.parts])
                                   for i in range(4))
        if stamp.size > 1 and not bool(np.all(stamp[1:] > stamp[:-1])):
            order = np.lexsort((seq, log, stamp))
            stamp, log, seq, values = stamp[order], log[order], seq[order], values[order]
        cut = stamp.size if frontier is None else int(np.searchsorted(stamp, frontier))
        self.parts = [(stamp[cut:], log[cut:], seq[cut:], values[cut:])] if cut < stamp.size \
            else []
        return Samples(stamp[:cut], log[:cut], values[:cut])


class StampMerger:
    """Release the samples of several topics in stamp order.

    Parameters
    ----------
    columns : mapping of str to int
        Topics and the number of value columns each carries.
    holdback_ns : int or None
        See the module notes; None keeps everything until :meth:`finish`.
    idle_ns : int
        Log time after which a silent topic no longer holds the frontier back.
    """

    def __init__(self, columns: Mapping[str, int], holdback_ns: int | None = DEFAULT_HOLDBACK_NS,
                 idle_ns: int = DEFAULT_IDLE_NS) -> None:
        self._pending = {topic: _Pending(n) for topic, n in columns.items()}
        self.holdback_ns = holdback_ns
        self.idle_ns = idle_ns
        self.released_ns: int | None = None
        """Frontier of the last slice: every later stamp is at least this."""
        self._newest_log: int | None = None

    def add(self, topic: str, stamp_ns: NDArray[np.int64], log_ns: NDArray[np.int64],
            seq: NDArray[np.int64], values: NDArray[np.float64]) -> None:
        """Buffer samples of one topic (any order).

        Raises
        ------
        StampOrderError
            If a stamp lies below the frontier already released.
        """
        if not stamp_ns.size:
            return
        low = int(stamp_ns.min())
        if self.released_ns is not None and low < self.released_ns:
            msg = (f'{topic}: stamp {low} ns arrives after samples up to '
                   f'{self.released_ns} ns were released')
            raise StampOrderError(msg)
        pending = self._pending[topic]
        pending.parts.append((stamp_ns, log_ns, seq, values))
        high, newest = int(stamp_ns.max()), int(log_ns.max())
        pending.newest_stamp = high if pending.newest_stamp is None else max(
            pending.newest_stamp, high)
        pending.newest_log = newest if pending.newest_log is None else max(
            pending.newest_log, newest)
        self._newest_log = newest if self._newest_log is None else max(self._newest_log,
                                                                       newest)

    def frontier(self) -> int | None:
        """The frontier the buffered samples allow now (None: no release yet)."""
        if self.holdback_ns is None or self._newest_log is None:
            return None
        live = [p.newest_stamp for p in self._pending.values()
                if p.newest_stamp is not None and p.newest_log is not None
                and p.newest_log >= self._newest_log - self.idle_ns]
        if not live:
            return None
        frontier = min(live) - self.holdback_ns
        if self.released_ns is not None and frontier <= self.released_ns:
            return None
        return frontier

    def release(self) -> Slice | None:
        """The next slice, or None when the frontier has not moved."""
        frontier = self.frontier()
        if frontier is None:
            return None
        self.released_ns = frontier
        return Slice(frontier, {t: p.take(frontier) for t, p in self._pending.items()})

    def finish(self) -> Slice:
        """Every sample still buffered."""
        return Slice(None, {t: p.take(None) for t, p in self._pending.items()})
