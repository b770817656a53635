"""Cycle accounting of a real-time loop, seen from the pulse generator.

Each sample period of the pulse generator is one *cycle*. A cycle is *applied* when a
new command of the loop came in during it: *in time* if it answers the sample just
ending, *late* if it answers an older one. Older commands that a newer one overtook
before a tick are *superseded*. A cycle without a new command of the loop is *missed*
(the previous rate is held, or a command the stepper driver issued on its own, its
watchdog's stop ramp, whose stamp is no sample's, is applied: *unsolicited*). Missed
cycles in a row are a *gap*: the loop paused for that long, as the device saw it; gaps
of at least GAP_COUNTS cycles are counted. The end-to-end latency of every reply (its
arrival minus its sample's stamp) goes into a histogram, so hours of samples cost the
same memory as one.
"""

from __future__ import annotations

from collections import deque
import math
from typing import Any

from cip_ros.core.stats import LatencyHistogram

GAP_COUNTS = (5, 20)
"""Gaps (missed cycles in a row) of at least these many cycles are counted (5 and 20 ms
at 1 kHz)."""


class CycleCounter:
    """Counts a real-time loop's cycles and the latency of its replies.

    Parameters
    ----------
    memory : int
        How many recent sample stamps are remembered, to tell a late reply to one of
        them from a command that answers no sample.
    """

    def __init__(self, memory: int) -> None:
        self._recent: deque[int] = deque(maxlen=max(2, memory))
        self._recent_set: set[int] = set()
        self.applied = 0
        self.in_time = 0
        self.late = 0
        self.missed = 0
        self.superseded = 0
        self.unsolicited = 0
        self.latency = LatencyHistogram()
        self._window_applied = 0
        self._window_missed = 0
        self._gap = 0
        self.longest_gap = 0
        """The most cycles missed in a row."""
        self.gaps = dict.fromkeys(GAP_COUNTS, 0)
        """Gaps of at least each of GAP_COUNTS cycles."""

    def sample(self, stamp_ns: int) -> None:
        """A sample went out stamped ``stamp_ns``."""
        recent = self._recent
        if len(recent) == recent.maxlen:
            self._recent_set.discard(recent[0])
        recent.append(stamp_ns)
        self._recent_set.add(stamp_ns)

    def is_reply(self, stamp_ns: int) -> bool:
        """Whether a command stamped ``stamp_ns`` answers a recent sample."""
        return stamp_ns in self._recent_set

    def reply_arrived(self, stamp_ns: int, now_ns: int) -> bool:
        """Whether a command that arrived at ``now_ns`` (wall clock) answers a recent sample.

        If it does, its latency is kept.
        """
        if stamp_ns not in self._recent_set:
            return False
        self.latency.add(now_ns - stamp_ns)
        return True

    def cycle(self, command_stamp_ns: int | None, current_ns: int, received: int) -> None:
        """Classify one cycle.

        ``command_stamp_ns``: the newest command since the last cycle (None: none came);
        ``current_ns``: the stamp of the sample that just ended; ``received``: how many
        commands came since the last cycle (all but the newest are superseded).
        """
        if command_stamp_ns is None:
            self._missed()
            return
        self.superseded += max(0, received - 1)
        if command_stamp_ns == current_ns:
            self.applied += 1
            self.in_time += 1
        elif command_stamp_ns in self._recent_set:
            self.applied += 1
            self.late += 1
        else:
            self.unsolicited += 1
            self._missed()
            return
        self._gap = 0

    def _missed(self) -> None:
        self.missed += 1
        self._gap += 1
        if self._gap > self.longest_gap:
            self.longest_gap = self._gap
        for length in GAP_COUNTS:
            if self._gap == length:  # counted once, when the gap reaches the length
                self.gaps[length] += 1

    def applied_in_lockstep(self) -> None:
        """A lock-step cycle: its own sample's command, always in time."""
        self.applied += 1
        self.in_time += 1

    @property
    def cycles(self) -> int:
        """Cycles so far."""
        return self.applied + self.missed

    def window(self) -> tuple[int, int]:
        """(missed, cycles) since the last call."""
        missed = self.missed - self._window_missed
        cycles = missed + self.applied - self._window_applied
        self._window_missed, self._window_applied = self.missed, self.applied
        return missed, cycles

    def values(self) -> list[tuple[str, Any]]:
        """The counts for /diagnostics, with those of the window since the last call."""
        missed, cycles = self.window()
        return [('applied_samples', self.applied), ('missed_samples', self.missed),
                ('missed_last_period', missed), ('samples_last_period', cycles),
                ('in_time_samples', self.in_time), ('late_commands', self.late),
                ('superseded_commands', self.superseded),
                ('unsolicited_commands', self.unsolicited)]

    def statistics(self) -> dict[str, Any]:
        """Cycles so far: applied (in time + late) and missed, with fractions and latency.

        The latencies (ms, nearest rank to 1 us) are those of real-time replies; NaN when
        there were none.
        """
        total = self.cycles
        return {'cycles': total, 'applied': self.applied, 'in_time': self.in_time,
                'late': self.late, 'missed': self.missed, 'superseded': self.superseded,
                'unsolicited': self.unsolicited, 'replies': self.latency.count,
                'applied_fraction': self.applied / total if total else math.nan,
                'in_time_fraction': self.in_time / total if total else math.nan,
                'latency_median_ms': self.latency.percentile_ns(50.0) * 1e-6,
                'latency_p99_ms': self.latency.percentile_ns(99.0) * 1e-6,
                'latency_max_ms': self.latency.largest_ns * 1e-6 if self.latency.count
                else math.nan,
                'longest_gap': self.longest_gap,
                **{f'gaps_{n}': count for n, count in self.gaps.items()}}

    def summary(self, samples: int, realtime: bool, held: int) -> str:
        """The closing log line of a run: cycles applied and missed, end-to-end latency."""
        st = self.statistics()
        text = (f'finished {samples} samples: {st["applied"]} commands applied, '
                f'{st["missed"]} missed')
        if realtime:
            text += (f' ({st["in_time"]} in their own cycle, {st["late"]} late, '
                     f'{st["superseded"]} superseded); end-to-end latency median '
                     f'{st["latency_median_ms"]:.3f} ms, p99 {st["latency_p99_ms"]:.3f} ms, '
                     f'max {st["latency_max_ms"]:.3f} ms over {st["replies"]} replies; '
                     f'longest gap {st["longest_gap"]} cycles, '
                     + ', '.join(f'{st[f"gaps_{n}"]} of >= {n}' for n in GAP_COUNTS)
                     + f'; held {held} samples before the start')
        return text
