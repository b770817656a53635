"""plant_sim: the simulated rig. Publishes encoder counts, consumes stepper pulses.

Two time modes:
- ``lockstep``: publishes /clock and advances one sample only when the stepper
  command for the current sample has come back (deterministic, faster than real
  time; the other nodes run with ``use_sim_time``). Without a command nothing moves:
  a sample is resent after ``resend_timeout_s``, and once the loop has run, a loop
  that gives no command for ``safety.stall_timeout_s`` (a tripped controller, a dead
  node) ends the run with an error (exit code 2).
- ``realtime``: steps on a 1 kHz steady-clock timer and, like the rig's pulse
  generator, runs each interval at the newest step rate received: the reply to the
  sample just ending (in its own cycle), else a late reply to an older sample (applied
  and counted as late), else nothing new (the previous rate is held and the cycle
  counted as missed; reported each diagnostics period). Like a pulse generator with a
  command timeout, once no stepper command has come for ``safety.pulse_timeout_s`` of
  simulated time (that many ticks in a row without one, so a pause of the plant's own
  process does not count as the stepper driver's silence) it ramps the rate down at the
  stepper's acceleration limit (0 keeps the last rate). A command the stepper driver
  issues on its own, its watchdog's stop ramp, carries a stamp that is no sample's; it
  is applied too, and counted as a missed cycle of the loop. The end-to-end latency of
  every reply (its arrival minus its sample's stamp) is kept and logged at the end.
  A tick more than a quarter period late (``overruns``) restarts the timer's period,
  so the next sample comes a full period later rather than a catch-up tick a fraction
  of a period after it, which no reply could meet; simulated time (one period per
  sample) then trails the wall clock by the overruns' delay.
  Real time starts only once the loop is connected end to end: until a stepper command
  answers one of its samples, the plant holds the pendulum at the initial state, as a
  hand holds it on the rig, and publishes only its encoder sample, every 0.1 s
  (``hold_until_reply``; ``held_samples`` on /diagnostics). Across processes discovery
  takes up to a second or so, and a plant that ran meanwhile would let the pendulum
  fall before the controller's first command.
Ground truth (the true state) goes out on its own topic for analysis. The rail's end
stops (``safety.end_stop_m``) are not simulated as a collision: reaching one is
counted and reported as an error, since the soft limits must stop the cart before.
``push`` (std_msgs/Float64) adds a change of theta_dot, a push on the pendulum.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
import math
import statistics
import time
from typing import Any

from builtin_interfaces.msg import Time
from rclpy.node import Node
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.safety import safety_specs
from cip_ros.core.scenarios import get_scenario
from cip_ros.core.sensors import Encoders
from cip_ros.core.stats import percentile
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    LOOP_SUBSCRIBER_QOS,
    NodeParameters,
    resettable_timer_clock,
    route_core_logging,
    spec,
    spin_nodes,
    STEADY_CLOCK,
    ThrottledLog,
)
from cip_ros.nodes.diagnostics import LoopMonitor, NodeDiagnostics, NodeStatus
from cip_ros.topics import ENCODER_COUNTS, PUSH, STEPPER_COMMAND, TRUE_STATE

LOCAL = [
    spec('mode', 'lockstep', '', 'lockstep: advance when the command is back; realtime: '
         '1 kHz wall timer', choices=('lockstep', 'realtime')),
    spec('scenario', 'stabilization', '', 'scenario of scenarios.yaml giving the initial '
         'state and the duration'),
    spec('scenario_file', '', '', 'scenarios file ("" = the packaged config/scenarios.yaml)'),
    spec('duration_s', 0.0, 's', 'samples to run; 0 = the scenario duration, < 0 = forever',
         low=-1.0),
    spec('wait_for_subscribers', 1, '', 'subscribers of encoder/counts to wait for before '
         'the first sample (the encoder driver, plus a recorder)', low=1),
    spec('resend_timeout_s', 0.25, 's', 'lockstep: resend a sample whose command has not '
         'come back after this long', low=0.001),
    spec('hold_until_reply', True, '', 'realtime: hold the pendulum at the initial state, '
         'publishing its encoder sample every 0.1 s, until a stepper command answers one '
         'of those samples (the loop is connected end to end); false starts at once'),
    *safety_specs('safety.end_stop_m', 'safety.stall_timeout_s', 'safety.pulse_timeout_s',
                  'diagnostics_period_s'),
]


HOLD_PERIOD_NS = 100_000_000
"""Real time, held: one encoder sample of the held pendulum this often (ns). Each one a
connected controller answers adds one sample's acceleration to the stepper driver's
velocity while the cart stands; at 10 per second that stays below a few cm/s even if
the stepper -> plant link is the last to connect."""

MISSED_WARN_FRACTION = 0.05
"""Real time: the status turns WARN (and a warning is logged) when at least this share of
a period's samples got no command in time; below it the count is only reported."""


class PlantSim(Node):
    """The plant simulation node (stands in for the rig's encoders and stepper)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('plant_sim', namespace=kwargs.pop('namespace', '/cip'), **kwargs)
        route_core_logging(self)
        self.log = ThrottledLog(self)
        # Nothing here can change on a running simulation.
        self.params = NodeParameters(self, ('top', 'plant', 'stepper', 'encoder'), LOCAL,
                                     check=self._check, read_only=True)
        config, values = self.params.config, self.params.values
        self.mode: str = values['mode']
        scenario = get_scenario(values['scenario'], values['scenario_file'] or None)
        duration = values['duration_s'] or scenario.duration_s
        self.dt_ns = int(round(1e9 / config.sample_rate_hz))
        self.samples = (-1 if duration < 0 else
                        int(round(duration * config.sample_rate_hz)) + 1)
        self.plant = CartPendulumPlant(config.plant, config.stepper, config.dt_s,
                                   scenario.initial_state)
        self.encoders = Encoders(config.encoder)
        self.finished: Future[bool] = Future()
        self.monitor = LoopMonitor(self.mode == 'realtime')
        self.applied_samples = 0  # cycles that ran at a new command of the loop
        self.in_time_samples = 0  # ... which answered the sample just ending
        self.missed_samples = 0
        self.late_commands = 0  # applied replies to an older sample
        self.superseded_commands = 0  # replies overtaken by a newer one before a tick
        self.unsolicited_commands = 0
        self.overruns = 0
        self.pulse_timeout_samples = 0  # real time: samples ramped down with no command
        # Real time: ticks in a row without a stepper command before the pulse generator
        # ramps down (0 = never); counted in ticks, one simulated sample each.
        timeout_s = float(values['safety.pulse_timeout_s'])
        self._pulse_timeout_ticks = math.ceil(timeout_s * config.sample_rate_hz - 1e-9)
        self._ramp_m_s = config.stepper.max_acceleration_m_s2 * config.dt_s  # per sample
        self._silent_ticks = 0  # real time: ticks since the newest stepper command
        self.longest_tick_interval_ns = 0  # real time, since the start
        self.paused_ns = 0  # real time: sum of tick intervals beyond two periods, less one
        self._period_tick_interval_ns = 0  # ... in the current diagnostics period
        self._last_tick_ns = 0
        self.resent_samples = 0
        self.end_stop_hits = 0
        self.stalled = False
        self.latencies_ns: list[int] = []  # real time: arrival - sample stamp, per reply
        self._end_stop_m = float(values['safety.end_stop_m'])
        self._last_command: tuple[int, float, int] | None = None  # stamp, rate, total
        self._received = 0  # commands received; realtime applies the newest
        self._applied_received = 0
        # Real time: stamps of the last 0.5 s of samples, to tell a reply to a sample (in
        # time or late) from a command the stepper driver issued on its own.
        self._recent: deque[int] = deque(maxlen=max(2, int(0.5 * config.sample_rate_hz)))
        self._recent_set: set[int] = set()
        self._window_missed = 0
        self._window_applied = 0
        self._rate_hz = 0.0
        self._stamp_ns = 0
        self._sent_at_ns = 0
        self._sample_since_ns = 0
        self._started = False
        self._reply_seen = False  # real time: a stepper command answered a held sample
        self.held_samples = 0
        self._truth_msg: JointState | None = None
        self._counts_msg: JointState | None = None

        self.counts_pub = self.create_publisher(JointState, ENCODER_COUNTS.name,
                                                LOOP_PUBLISHER_QOS)
        self.truth_pub = self.create_publisher(JointState, TRUE_STATE.name,
                                               LOOP_PUBLISHER_QOS)
        self.clock_pub = self.create_publisher(Clock, '/clock', 10)
        self.create_subscription(JointState, STEPPER_COMMAND.name, self._on_command,
                                 LOOP_SUBSCRIBER_QOS)
        self.create_subscription(Float64, PUSH.name, self._on_push, 10)
        self.diagnostics = NodeDiagnostics(self, values['diagnostics_period_s'], self.monitor,
                                           self._health)
        if self.mode == 'lockstep':
            self._timer = self.create_timer(0.01, self._lockstep_watch, clock=STEADY_CLOCK)
        else:
            self._timer = self.create_timer(config.dt_s, self._realtime_tick,
                                            clock=resettable_timer_clock())
        self.get_logger().info(
            f'{self.mode} plant, scenario {scenario.name}, '
            f'{"unbounded" if self.samples < 0 else self.samples} samples at '
            f'{config.sample_rate_hz:g} Hz')

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        get_scenario(values['scenario'], values['scenario_file'] or None)

    # Both modes -------------------------------------------------------------------
    def _ready(self) -> bool:
        return (self.counts_pub.get_subscription_count() >= self.params.values[
            'wait_for_subscribers'] and self.count_publishers(self.resolve_topic_name(
                STEPPER_COMMAND.name)) >= 1)

    def _publish_sample(self, resend: bool = False) -> None:
        stamp = conv.ns_to_stamp(self._stamp_ns)
        state = self.plant.state
        if self.mode == 'lockstep':
            self.clock_pub.publish(Clock(clock=stamp))
        self._publish_counts(stamp)  # the loop's input first, then the analysis topic
        self._truth_msg = conv.state_to_msg(state, stamp, self._truth_msg)
        self.truth_pub.publish(self._truth_msg)
        self._sent_at_ns = STEADY_CLOCK.now().nanoseconds
        if not resend:
            self._sample_since_ns = self._sent_at_ns
        end = self._end_stop_m
        if not -end < state[0] < end:
            self._at_end_stop(state[0])

    def _at_end_stop(self, x_m: float) -> None:
        self.end_stop_hits += 1
        if self.end_stop_hits == 1:
            self.diagnostics.publish()
        self.log.error('end stop', lambda: f'cart at the end stop: x = {x_m:.4f} m, |x| >= '
                                           f'safety.end_stop_m = {self._end_stop_m:g} m')

    def _done(self) -> bool:
        if self.samples >= 0 and self.plant.sample >= self.samples - 1:
            self._timer.cancel()
            if not self.finished.done():
                self.get_logger().info(self.summary())
                self.finished.set_result(True)
            return True
        return False

    def _on_push(self, msg: Float64) -> None:
        try:
            change = conv.msg_to_push(msg)
        except MessageError as err:
            self.log.reject('push', err)
            return
        self.plant.push(change)
        self.get_logger().info(f'pendulum pushed: theta_dot += {change:g} rad/s')

    def _on_command(self, msg: JointState) -> None:
        try:
            rate, total = conv.msg_to_stepper(msg)
        except MessageError as err:
            self.log.reject('stepper command', err)
            return
        stamp = conv.stamp_to_ns(msg.header.stamp)
        if self.mode == 'realtime':
            if stamp in self._recent_set:  # a reply to a sample (in time or late)
                self._reply_seen = True
                self.latencies_ns.append(time.time_ns() - stamp)
                self.monitor.output(stamp)
            self._last_command = (stamp, rate, total)
            self._received += 1
            return
        if not self._started or stamp != self._stamp_ns or self.finished.done():
            return  # a stale or repeated reply
        if self._done():
            return
        self.plant.advance(rate, total)
        self.applied_samples += 1
        self.in_time_samples += 1
        self.monitor.output(stamp)
        self._stamp_ns = self.plant.sample * self.dt_ns
        self._publish_sample()

    # Lock-step --------------------------------------------------------------------
    def _lockstep_watch(self) -> None:
        if not self._started:
            if self._ready():
                self._started = True
                self._publish_sample()
            return
        if self.finished.done():
            return
        now = STEADY_CLOCK.now().nanoseconds
        stalled_s = (now - self._sample_since_ns) * 1e-9
        stall = self.params.values['safety.stall_timeout_s']
        if self.applied_samples > 0 and stall > 0.0 and stalled_s > stall:
            self._stall(stalled_s)
            return
        waited = (now - self._sent_at_ns) * 1e-9
        if waited > self.params.values['resend_timeout_s']:
            self.resent_samples += 1
            self.log.warning('resend', lambda: f'no command for sample {self.plant.sample} '
                                               f'after {stalled_s:.3f} s: resending')
            self._publish_sample(resend=True)

    def _stall(self, waited_s: float) -> None:
        self.stalled = True
        self._timer.cancel()
        self.get_logger().error(
            f'loop stalled at sample {self.plant.sample}: no stepper command for '
            f'{waited_s:.3f} s > safety.stall_timeout_s (a tripped or disarmed controller, '
            f'or a node down); ending the run')
        self.diagnostics.publish()
        self.finished.set_result(False)

    # Real time ---------------------------------------------------------------------
    def _realtime_tick(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if self._started:
            interval = now_ns - self._last_tick_ns
            self._period_tick_interval_ns = max(self._period_tick_interval_ns, interval)
            self.longest_tick_interval_ns = max(self.longest_tick_interval_ns, interval)
            if interval > 2 * self.dt_ns:
                self.paused_ns += interval - self.dt_ns
        self._last_tick_ns = now_ns
        if not self._started:
            if not self._ready():
                return
            if self.params.values['hold_until_reply'] and not self._reply_seen:
                if now_ns - self._stamp_ns >= HOLD_PERIOD_NS:
                    self.held_samples += 1
                    self._stamp_ns = now_ns
                    self._remember(now_ns)
                    self._publish_counts(conv.ns_to_stamp(now_ns))
                return
            self._started = True
        else:
            if self._done():
                return
            command = self._last_command
            if command is not None and self._received != self._applied_received:
                # The newest command since the last tick sets the rate of this interval.
                stamp, self._rate_hz, total = command
                self.superseded_commands += self._received - self._applied_received - 1
                self._applied_received = self._received
                self._silent_ticks = 0
                if stamp == self._stamp_ns:
                    self.applied_samples += 1
                    self.in_time_samples += 1
                elif stamp in self._recent_set:
                    self.applied_samples += 1
                    self.late_commands += 1
                else:  # the stepper driver's own (watchdog stop ramp): the loop is silent
                    self.unsolicited_commands += 1
                    self.missed_samples += 1
            else:
                # Nothing new: the pulse generator keeps its previous rate, or after its
                # timeout ramps it down.
                self._silent_ticks += 1
                self._pulse_timeout()
                total = self.plant.total_microsteps + int(round(self._rate_hz
                                                                * self.plant.dt_s))
                self.missed_samples += 1
            self.plant.advance(self._rate_hz, total)
            if now_ns - self._stamp_ns > self.dt_ns + self.dt_ns // 4:
                # A late tick: the timer would catch up with a tick a fraction of a period
                # later, too soon for any reply. Restart the period from this one instead.
                self.overruns += 1
                self._timer.reset()
        self._stamp_ns = now_ns
        self._remember(now_ns)
        self._publish_sample()

    def _pulse_timeout(self) -> None:
        """From ``safety.pulse_timeout_s`` of silent ticks on, slow the rate by one ramp step.

        The ``ceil(timeout * rate)``-th tick in a row without a command is the first one
        at least the timeout after the tick that applied the last command.
        """
        limit = self._pulse_timeout_ticks
        if limit <= 0 or self._rate_hz == 0.0 or self._silent_ticks < limit:
            return
        m_per_step = self.plant.m_per_microstep
        if self._silent_ticks == limit:  # the ramp's first step (a command ends it)
            self.get_logger().warning(
                f'no stepper command for {self._silent_ticks} samples '
                f'({self._silent_ticks * self.dt_ns * 1e-9:.3f} s of simulated time) >= '
                f'safety.pulse_timeout_s: the pulse generator ramps the cart to a stop from '
                f'{self._rate_hz * m_per_step:.3f} m/s')
        speed = max(0.0, abs(self._rate_hz) * m_per_step - self._ramp_m_s)
        self.pulse_timeout_samples += 1
        self._rate_hz = math.copysign(speed / m_per_step, self._rate_hz)
        if speed == 0.0:
            self.get_logger().warning('pulse generator: cart stopped, no stepper command')
            self.diagnostics.publish()

    def _remember(self, stamp_ns: int) -> None:
        recent = self._recent
        if len(recent) == recent.maxlen:
            self._recent_set.discard(recent[0])
        recent.append(stamp_ns)
        self._recent_set.add(stamp_ns)

    def _publish_counts(self, stamp: Time) -> None:
        """The encoder sample of the current state (alone while the pendulum is held)."""
        self._counts_msg = conv.counts_to_msg(self.encoders.read(self.plant.state), stamp,
                                              self._counts_msg)
        self.counts_pub.publish(self._counts_msg)

    def cycle_statistics(self) -> dict[str, float]:
        """Cycles so far: applied (in time + late) and missed, with fractions.

        Lock-step applies every sample's own reply (all in time). The latencies (ms)
        are those of real time's replies, ``nan`` without any.
        """
        total = self.applied_samples + self.missed_samples
        latencies = [v * 1e-6 for v in self.latencies_ns]
        return {'cycles': total, 'applied': self.applied_samples,
                'in_time': self.in_time_samples, 'late': self.late_commands,
                'missed': self.missed_samples, 'superseded': self.superseded_commands,
                'applied_fraction': self.applied_samples / total if total else math.nan,
                'in_time_fraction': self.in_time_samples / total if total else math.nan,
                'latency_median_ms': statistics.median(latencies) if latencies else math.nan,
                'latency_p99_ms': percentile(latencies, 99.0) if latencies else math.nan}

    def summary(self) -> str:
        """The closing log line: samples, cycles applied / missed, end-to-end latency."""
        st = self.cycle_statistics()
        text = (f'finished {self.plant.sample + 1} samples: {st["applied"]} commands '
                f'applied, {st["missed"]} missed')
        if self.mode == 'realtime':
            text += (f' ({st["in_time"]} in their own cycle, {st["late"]} late, '
                     f'{st["superseded"]} superseded); end-to-end latency median '
                     f'{st["latency_median_ms"]:.3f} ms, p99 {st["latency_p99_ms"]:.3f} ms '
                     f'over {len(self.latencies_ns)} replies; held {self.held_samples} '
                     f'samples before the start')
        return text

    # Diagnostics ---------------------------------------------------------------------
    def _health(self) -> NodeStatus:
        missed = self.missed_samples - self._window_missed
        ticks = missed + self.applied_samples - self._window_applied
        self._window_missed, self._window_applied = self.missed_samples, self.applied_samples
        interval_ms = self._period_tick_interval_ns * 1e-6
        self._period_tick_interval_ns = 0
        level, message = Health.OK, f'{self.mode}: running'
        if not self._started:
            message = (f'{self.mode}: holding the pendulum until the loop answers'
                       if self.held_samples else f'{self.mode}: waiting for the graph')
        elif self.finished.done():
            message = f'{self.mode}: finished'
        if self.mode == 'realtime' and ticks and missed >= MISSED_WARN_FRACTION * ticks:
            level = Health.WARN
            message = (f'realtime: the loop missed {missed} of {ticks} samples in the last '
                       f'period')
            self.get_logger().warning(f'{message} (no stepper command in time)')
        if self.stalled:
            level = Health.ERROR
            message = f'lockstep: loop stalled at sample {self.plant.sample}'
        if self.end_stop_hits:
            level = Health.ERROR
            message = f'cart reached the end stop ({self.end_stop_hits} samples)'
        state = self.plant.state
        return level, message, [
            ('mode', self.mode), ('sample', self.plant.sample),
            ('applied_samples', self.applied_samples), ('missed_samples', self.missed_samples),
            ('missed_last_period', missed), ('samples_last_period', ticks),
            ('in_time_samples', self.in_time_samples),
            ('late_commands', self.late_commands),
            ('superseded_commands', self.superseded_commands),
            ('unsolicited_commands', self.unsolicited_commands),
            ('overruns', self.overruns),
            ('longest_tick_interval_last_period_ms', round(interval_ms, 3)),
            ('longest_tick_interval_ms', round(self.longest_tick_interval_ns * 1e-6, 3)),
            ('paused_ms', round(self.paused_ns * 1e-6, 3)),
            ('resent_samples', self.resent_samples),
            ('held_samples', self.held_samples),
            ('pulse_timeout_samples', self.pulse_timeout_samples),
            ('stalled', self.stalled), ('end_stop_hits', self.end_stop_hits),
            ('cart_position_m', state[0]), ('pendulum_angle_rad', state[2]),
            ('rejected_messages', self.log.rejected),
            ('dropped_samples', self.missed_samples)]


def main(args: list[str] | None = None) -> int:
    """Run plant_sim until its scenario ends (or forever with duration_s < 0)."""
    return spin_nodes([PlantSim], args, until=_finished, fresh_process=True)


def _finished(nodes: Sequence[Node]) -> Future[bool]:
    plant = nodes[0]
    assert isinstance(plant, PlantSim)
    return plant.finished


if __name__ == '__main__':
    raise SystemExit(main())
