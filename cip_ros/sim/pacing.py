"""When the simulated rig takes its next sample: real-time ticks, lock-step, holding.

- ``TickMeter``: real time. Each tick's interval, the longest one, the pauses of the
  simulation's own process (intervals over two periods, less one period each), and
  whether a tick came so late that the timer's period should restart.
- ``LockstepPacer``: lock-step. A sample whose command has not come back is resent
  after ``resend_timeout_s``; once the loop has run, no command for ``stall_timeout_s``
  is a stall (a tripped controller, a dead node) that ends the run.
- ``CLOCK_PERIOD_NS``: lock-step, how often /clock goes out.
- ``RecorderGate``: lock-step, with a recorder that reports its progress: the plant
  holds a sample while the recorder is more than ``RECORDER_LEAD_NS`` behind, and stops
  waiting for a recorder that reports nothing for ``RECORDER_STALL_NS``.
- ``HoldGate``: real time, before the start. Until a stepper command answers one of its
  samples the rig holds the pendulum at the initial state, as a hand holds it on the
  rig, and sends one encoder sample of it every ``HOLD_PERIOD_NS``.
"""

from __future__ import annotations

from cip_ros.core.errors import ConfigError

CLOCK_PERIOD_NS = 5_000_000
"""Lock-step: /clock is published when this much simulated time has passed since the last
one (and with every resent sample), as a simulator publishes its clock at a rate of its
own. A node's clock then lags the newest sample by less than this, which its check of
future stamps allows for (cip_ros.ros.base). Each /clock costs every node that follows
it a delivery; at every sample they made half the lock-step loop's cost."""

RECORDER_LEAD_NS = 500_000_000
"""Lock-step: how far (simulated time) the plant may run ahead of a recorder that reports
its progress (RecorderGate): half the loop publishers' history of 1000 samples, which a
recorder in another process must not fall behind or it loses messages."""

RECORDER_DRAIN_NS = 5_000_000_000
"""Lock-step, at the end: how long to wait for the recorder to report the last sample."""

RECORDER_STALL_NS = 10_000_000_000
"""Lock-step: how long a held sample waits (steady clock) for the recorder's next report
before the run goes on without the recorder: one that is stopped, or blocked in its
storage, never holds up the loop for longer. One that cannot write says so at once. A
recorder that keeps up reports every 100 samples; one in a process of its own on a
loaded machine may take seconds, and is waited for."""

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
        self._next_clock_ns = -1 << 62
        self.resent = 0

    def clock_due(self, stamp_ns: int, resend: bool) -> bool:
        """Whether /clock goes out with the sample stamped ``stamp_ns`` (CLOCK_PERIOD_NS)."""
        if resend or stamp_ns >= self._next_clock_ns:
            self._next_clock_ns = stamp_ns + CLOCK_PERIOD_NS
            return True
        return False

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


class RecorderGate:
    """Keeps a lock-step run within ``lead_ns`` of the recorder's progress.

    In one process the recorder takes every message before the next sample; in a process
    of its own it may fall behind, and once it is a publisher's history (1000 samples)
    behind, messages are lost. The recorder reports the stamp of the newest sample in its
    bag; while one is there (``present``) a sample more than the lead ahead of that, or
    any sample before its first report, is held (:meth:`hold`). At the end the run waits
    up to ``drain_ns`` for the report of its last sample (:meth:`behind_at_end`): the
    messages still in flight would be lost when the graph's process exits.
    """

    def __init__(self, lead_ns: int = RECORDER_LEAD_NS, drain_ns: int = RECORDER_DRAIN_NS,
                 stall_ns: int = RECORDER_STALL_NS) -> None:
        self.lead_ns = lead_ns
        self.drain_ns = drain_ns
        self.stall_ns = stall_ns
        self.abandoned: str | None = None
        """Why the run no longer waits for the recorder (it stalled)."""
        self._waiting_since: int | None = None
        self.present = False
        self.recorded_ns: int | None = None
        self.held = False
        """Whether the current sample waits for the recorder."""
        self.holds = 0
        """Samples held back so far."""
        self.last_sent_ns = -1
        self.timed_out = False
        """Whether the end gave up waiting for the recorder."""
        self._drain_since: int | None = None

    def report(self, recorded_ns: int) -> None:
        """The recorder's progress (its newest sample's stamp, ns; -1 before any)."""
        if self.recorded_ns is None or recorded_ns > self.recorded_ns:
            self.recorded_ns = recorded_ns
            self._waiting_since = None

    def must_hold(self, stamp_ns: int) -> bool:
        """Whether the sample stamped ``stamp_ns`` must wait for the recorder."""
        if not self.present or self.abandoned is not None:
            return False
        return self.recorded_ns is None or stamp_ns - self.recorded_ns > self.lead_ns

    def stalled(self, now_ns: int) -> bool:
        """While a sample is held: whether the recorder has kept it past ``stall_ns``.

        From then on (:attr:`abandoned`) the gate holds nothing.
        """
        if not self.held or self.abandoned is not None or self.recorded_ns is None:
            return False  # before its first report the recorder is still starting
        if self._waiting_since is None:
            self._waiting_since = now_ns
            return False
        waited = now_ns - self._waiting_since
        if waited < self.stall_ns:
            return False
        self.abandoned = (f'the recorder has reported no progress for {waited * 1e-9:.1f} s '
                          f'(it cannot write, or is blocked; its newest sample: '
                          f'{self.recorded_ns * 1e-9:.3f} s, the newest sent: '
                          f'{self.last_sent_ns * 1e-9:.3f} s)')
        return True

    def hold(self, stamp_ns: int) -> bool:
        """Whether to hold the sample about to go out (else it counts as sent)."""
        self.held = self.must_hold(stamp_ns)
        if self.held:
            self.holds += 1
        else:
            self.last_sent_ns = stamp_ns
        return self.held

    def behind_at_end(self, now_ns: int) -> bool:
        """At the end (steady clock ``now_ns``): whether to wait on for the recorder."""
        if not self.present or self.abandoned is not None or (
                self.recorded_ns is not None and self.recorded_ns >= self.last_sent_ns):
            return False
        if self._drain_since is None:
            self._drain_since = now_ns
        if now_ns - self._drain_since < self.drain_ns:
            return True
        self.timed_out = True
        return False
