"""When the simulated rig takes its next sample: real-time ticks, lock-step, holding.

- ``TickMeter``: real time. Each tick's interval, the longest one, the pauses of the
  simulation's own process (intervals over two periods, less one period each), and
  whether a tick came so late that the timer's period should restart.
- ``LockstepPacer``: lock-step. A sample whose command has not come back is resent
  after ``resend_timeout_s``; once the loop has run, no command for ``stall_timeout_s``
  is a stall (a tripped controller, a dead node) that ends the run.
- ``HoldGate``: real time, before the start. Until a stepper command answers one of its
  samples the rig holds the pendulum at the initial state, as a hand holds it on the
  rig, and sends one encoder sample of it every ``HOLD_PERIOD_NS``.
"""

from __future__ import annotations

from cip_ros.core.errors import ConfigError

HOLD_PERIOD_NS = 100_000_000
"""Held: one encoder sample of the held pendulum this often (ns). Each one a connected
controller answers adds one sample's acceleration to the stepper driver's velocity
while the cart stands; at 10 per second that stays below a few cm/s even if the
stepper -> plant link is the last to connect."""


class TickMeter:
    """Intervals between real-time ticks, on a steady clock in ns."""

    def __init__(self, period_ns: int) -> None:
        if period_ns <= 0:
            raise ConfigError(f'tick period = {period_ns} ns must be > 0')
        self.period_ns = period_ns
        self.longest_ns = 0
        self.longest_in_window_ns = 0
        self.paused_ns = 0
        self.overruns = 0
        self._last_ns: int | None = None

    def tick(self, now_ns: int) -> None:
        """A tick at ``now_ns``."""
        last = self._last_ns
        self._last_ns = now_ns
        if last is None:
            return
        interval = now_ns - last
        if interval > self.longest_in_window_ns:
            self.longest_in_window_ns = interval
        if interval > self.longest_ns:
            self.longest_ns = interval
        if interval > 2 * self.period_ns:
            self.paused_ns += interval - self.period_ns

    def overrun(self, now_ns: int, sample_ns: int) -> bool:
        """Whether this tick came more than a quarter period after the sample it ends.

        A timer would then catch up with a tick a fraction of a period later, too soon
        for any reply; the caller restarts the timer's period instead.
        """
        late = now_ns - sample_ns > self.period_ns + self.period_ns // 4
        self.overruns += late
        return late

    def window(self) -> float:
        """The longest interval since the last call (ms)."""
        longest, self.longest_in_window_ns = self.longest_in_window_ns, 0
        return longest * 1e-6

    def values(self) -> list[tuple[str, float | int]]:
        """Overruns, the longest intervals and the pauses, for /diagnostics (ms)."""
        return [('overruns', self.overruns),
                ('longest_tick_interval_last_period_ms', round(self.window(), 3)),
                ('longest_tick_interval_ms', round(self.longest_ns * 1e-6, 3)),
                ('paused_ms', round(self.paused_ns * 1e-6, 3))]


class LockstepPacer:
    """Resend and stall rules of a lock-step run (steady clock, ns)."""

    def __init__(self, resend_timeout_s: float, stall_timeout_s: float) -> None:
        self._resend_ns = int(resend_timeout_s * 1e9)
        self._stall_ns = int(stall_timeout_s * 1e9)
        self._sent_ns = 0
        self._since_ns = 0
        self.resent = 0

    def sent(self, now_ns: int, resend: bool = False) -> None:
        """A sample went out (``resend``: the same one again)."""
        self._sent_ns = now_ns
        if not resend:
            self._since_ns = now_ns

    def waited_s(self, now_ns: int) -> float:
        """How long the current sample has waited for its command (s)."""
        return (now_ns - self._since_ns) * 1e-9

    def due(self, now_ns: int, loop_has_run: bool) -> str | None:
        """``'stall'``, ``'resend'`` or None, at ``now_ns``."""
        if loop_has_run and self._stall_ns > 0 and now_ns - self._since_ns > self._stall_ns:
            return 'stall'
        if now_ns - self._sent_ns > self._resend_ns:
            self.resent += 1
            return 'resend'
        return None


class HoldGate:
    """Before a real-time start: a held sample every ``HOLD_PERIOD_NS`` until one is answered."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.held = 0
        self.answered = False
        self._last_ns: int | None = None

    def due(self, now_ns: int) -> bool:
        """Whether a held sample goes out now (and counts it)."""
        if self._last_ns is not None and now_ns - self._last_ns < HOLD_PERIOD_NS:
            return False
        self._last_ns = now_ns
        self.held += 1
        return True

    @property
    def open(self) -> bool:
        """Whether the rig may start: holding is off, or a held sample was answered."""
        return not self.enabled or self.answered
