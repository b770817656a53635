"""One run of the simulated rig, ROS-free: when it samples, what it applies, when it ends.

``SimSession`` holds the rig and the rules of its time mode; the node ``plant_sim`` only
calls it from its timer and subscription and publishes what it says.

- Lock-step: a sample advances only when the stepper command for it (its stamp) has come
  back; ``lockstep_due`` tells when to resend the current sample or that the loop stalled.
- Real time: ``realtime_tick`` runs each period at the newest command since the last
  tick (its reply to the sample just ending, else a late one, else none: the pulse
  generator holds or, after its timeout, ramps), and says whether the tick came so late
  that the timer should restart its period. Until a command answers a held sample, the
  pendulum is held (``HoldGate``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.scenarios import Scenario
from cip_ros.sim.cycles import CycleCounter
from cip_ros.sim.pacing import HoldGate, LockstepPacer, RecorderGate, TickMeter
from cip_ros.sim.rig import SimulatedRig


class Tick(NamedTuple):
    """What a real-time tick did.

    ``kind``: ``wait`` (the graph is not connected), ``held`` (a held sample goes out),
    ``sample`` (a sample goes out), ``done`` (the run is over).
    """

    kind: str
    stamp_ns: int = 0
    events: tuple[str, ...] = ()
    rejected: MessageError | None = None
    restart_timer: bool = False


MISSED_WARN_FRACTION = 0.05
"""Real time: the status turns WARN when at least this share of a period's samples got no
command in time; below it the count is only reported."""


class SimSession:
    """A simulated run: the rig, its sample count, and its time mode's rules."""

    def __init__(self, config: Config, scenario: Scenario) -> None:
        self.lockstep = config.mode == 'lockstep'
        duration = config.sim.duration_s or scenario.duration_s
        self.samples = -1 if duration < 0 else int(round(duration * config.sample_rate_hz)) + 1
        """Samples of the run (-1: until stopped)."""
        self.dt_ns = int(round(1e9 / config.sample_rate_hz))
        self.rig = SimulatedRig(config, scenario)
        self.cycles = CycleCounter(int(0.5 * config.sample_rate_hz))
        self.ticks = TickMeter(self.dt_ns)
        self.pacer = LockstepPacer(config.sim.resend_timeout_s, config.safety.stall_timeout_s)
        self.gate = HoldGate(config.sim.hold_until_reply)
        self.recorder = RecorderGate()
        self.mode = config.mode
        self.started = False
        self.stalled = False
        self.stamp_ns = 0
        """Stamp of the current sample: simulated time in lock-step, the tick's in real time."""
        self._newest: tuple[int, float, int] | None = None  # stamp, rate, total
        self._received = 0
        self._taken = 0

    def done(self) -> bool:
        """Whether the run is over: its samples are out, or the rig has a fault."""
        return self.rig.fault is not None or (
            self.samples >= 0 and self.rig.plant.sample >= self.samples - 1)

    def health(self, finished: bool, dropped_pushes: int
               ) -> tuple[Health, str, list[tuple[str, Any]]]:
        """Running, holding or finished; WARN on missed cycles, ERROR on a stall or end stop."""
        cycles = self.cycles.values()
        missed, ticks = cycles[2][1], cycles[3][1]
        mode, rig = self.mode, self.rig
        level, message = Health.OK, f'{mode}: running'
        if not self.started:
            message = (f'{mode}: holding the pendulum until the loop answers'
                       if self.gate.held else f'{mode}: waiting for the graph')
        elif finished:
            message = f'{mode}: finished'
        if not self.lockstep and ticks and missed >= MISSED_WARN_FRACTION * ticks:
            level = Health.WARN
            message = f'realtime: the loop missed {missed} of {ticks} samples in the last period'
        if self.stalled:
            level, message = Health.ERROR, f'lockstep: loop stalled at sample {rig.plant.sample}'
        if not rig.pulses.armed:
            level, message = Health.ERROR, ('the pulse generator stopped the cart on its '
                                            'command timeout (safety.pulse_timeout_s); it '
                                            'follows commands again only from rest')
        if rig.end_stop_hits:
            level = Health.ERROR
            message = f'cart reached the end stop ({rig.end_stop_hits} samples)'
        if rig.fault is not None:
            level, message = Health.ERROR, f'simulation fault: {rig.fault}'
        return level, message, [
            ('mode', mode), ('sample', rig.plant.sample), *cycles, *self.ticks.values(),
            ('resent_samples', self.pacer.resent), ('held_for_recorder', self.recorder.holds),
            ('held_samples', self.gate.held), ('pulse_timeout_samples', rig.pulses.ramp_samples),
            ('pulses_armed', rig.pulses.armed), ('pulse_rearms', rig.pulses.rearms),
            ('stalled', self.stalled), ('end_stop_hits', rig.end_stop_hits),
            ('dropped_pushes', dropped_pushes), ('cart_position_m', rig.state[0]),
            ('pendulum_angle_rad', rig.state[2]), ('dropped_samples', self.cycles.missed)]

    # Lock-step ------------------------------------------------------------------------
    def lockstep_start(self) -> None:
        """The graph is connected: the first sample goes out."""
        self.started = True

    def lockstep_command(self, stamp_ns: int, rate_hz: float, total: int) -> bool:
        """The command for the current sample advances the rig; False for any other stamp.

        Raises MessageError (and changes nothing) for a command the cart cannot follow.
        """
        if not self.started or stamp_ns != self.stamp_ns or self.done():
            return False  # a stale or repeated reply
        self.rig.check_command(rate_hz, total)
        self.rig.apply(rate_hz, total)
        self.cycles.applied_in_lockstep()
        self.stamp_ns = self.rig.plant.sample * self.dt_ns
        return True

    def lockstep_due(self, now_ns: int) -> str | None:
        """``'stall'`` (the run ends), ``'resend'`` or None, on the steady clock."""
        due = self.pacer.due(now_ns, self.cycles.applied > 0)
        self.stalled = self.stalled or due == 'stall'
        return due

    # Real time ------------------------------------------------------------------------
    def realtime_command(self, stamp_ns: int, rate_hz: float, total: int,
                         now_wall_ns: int) -> bool:
        """A command arrived; True (its latency kept) if it answers a recent sample."""
        reply = self.cycles.reply_arrived(stamp_ns, now_wall_ns)
        if reply:
            self.gate.answered = True
        self._newest = (stamp_ns, rate_hz, total)
        self._received += 1
        return reply

    def realtime_tick(self, now_ns: int) -> Tick:
        """One period of the pulse generator, at ``now_ns`` (the sample's stamp)."""
        if not self.started:
            if not self.gate.open:
                if self.gate.due(now_ns):
                    self.stamp_ns = now_ns
                    self.cycles.sample(now_ns)
                    return Tick('held', now_ns)
                return Tick('wait')
            self.started = True
            return self._sent(now_ns)
        self.ticks.tick(now_ns)
        if self.done():
            return Tick('done')
        events, rejected = self._cycle()
        restart = self.ticks.overrun(now_ns, self.stamp_ns)
        return self._sent(now_ns)._replace(events=events, rejected=rejected,
                                           restart_timer=restart)

    def pulse_event_text(self, event: str) -> str:
        """The log line of a pulse-generator event (``ramp``, ``stopped``, ``rearmed``)."""
        pulses = self.rig.pulses
        if event == 'ramp':
            return (f'no stepper command for {pulses.silent_samples} samples '
                    f'({pulses.silent_samples * self.dt_ns * 1e-9:.3f} s of simulated time) '
                    f'>= safety.pulse_timeout_s: the pulse generator ramps the cart to a stop '
                    f'from {abs(pulses.velocity_m_s):.3f} m/s and follows commands again '
                    f'only from rest')
        if event == 'rearmed':
            return 'pulse generator: armed again by a command from rest'
        return 'pulse generator: cart stopped, no stepper command'

    def _sent(self, now_ns: int) -> Tick:
        self.stamp_ns = now_ns
        self.cycles.sample(now_ns)
        return Tick('sample', now_ns)

    def _cycle(self) -> tuple[tuple[str, ...], MessageError | None]:
        """Apply the newest command since the last tick, or go on without one."""
        newest, received = self._newest, self._received - self._taken
        self._taken = self._received
        rejected = None
        if received and newest is not None:
            try:
                self.rig.check_command(newest[1], newest[2])
            except MessageError as err:
                rejected = err
            else:
                self.cycles.cycle(newest[0], self.stamp_ns, received)
                rearmed = self.rig.apply(newest[1], newest[2])
                return ('rearmed',) if rearmed else (), None
        self.cycles.cycle(None, self.stamp_ns, 0)
        return self.rig.coast(), rejected
