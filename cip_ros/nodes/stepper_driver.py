"""stepper_driver: commanded acceleration to stepper pulses within the motor's limits.

For the paper's disturbance experiments it adds the matched disturbance d_m(t) of the
``scenario`` to the command, where a stepper rig must inject it, and publishes the
injected value.

Safety, the last line before the motor (docs/safety.md):

- Only the loop's commands move the cart. A command must answer an encoder sample the
  driver has seen (its stamp is one of the recent ``joint_states`` stamps), the
  controller must be armed (``controller/armed``), and there must be a single publisher
  on ``command``: with a second one the driver refuses every command, reports ERROR and
  stops the cart, until one publisher is left and the controller re-arms.
- Rate and acceleration limits: the core StepperDriver clips and flags them.
- Rail soft limits: a command is refused, and the cart braked at the acceleration limit
  instead, when after one more sample the braking distance v^2 / (2 a_max) would no
  longer fit before +-``safety.soft_limit_m`` (cip_ros.core.safety.RailGuard). The
  position is the stepper's own (issued microsteps), referenced once to the cart encoder
  by the first ``joint_states`` sample.
- Watchdog (real time): a steady timer looks for silence every 5 ms; once no valid
  command has come for ``safety.command_timeout_s`` a sample-rate timer ramps the cart to
  a stop at the acceleration limit, one stop sample per elapsed period, and ends with one
  standing sample (applied acceleration 0) for the estimator. A late tick of the watchdog
  itself (this process did not run) is not taken for silence. In lock-step the plant
  waits for each command, so nothing moves without one and the watchdog is off.
"""

from __future__ import annotations

from collections import deque
import time
from typing import Any, NamedTuple

from builtin_interfaces.msg import Time
from geometry_msgs.msg import AccelStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.disturbance import DisturbanceProfile
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import StepperCommand
from cip_ros.core.safety import (
    check_sample_age,
    check_stamp_order,
    next_stepper_velocity,
    RailGuard,
    StopRamp,
    Watchdog,
)
from cip_ros.core.scenarios import get_scenario
from cip_ros.core.stepper import StepperDriver
from cip_ros.nodes.base import CipNode
from cip_ros.nodes.diagnostics import NodeStatus
from cip_ros.nodes.qos import LATCHED_QOS, LOOP_PUBLISHER_QOS, LOOP_SUBSCRIBER_QOS
from cip_ros.nodes.spin import spin_nodes
from cip_ros.topics import (
    APPLIED_ACCELERATION,
    ARMED,
    COMMAND,
    DISTURBANCE,
    JOINT_POSITIONS,
    STEPPER_COMMAND,
)

Messages = tuple[AccelStamped, AccelStamped, JointState]
WATCH_PERIOD_S = 0.005
"""How often the watchdog looks for missing commands (s); the ramp runs at the sample rate."""
COMMANDER_CHECK_PERIOD_S = 0.1
"""How often the publishers of ``command`` are counted (s)."""
SAMPLE_MEMORY_S = 0.5
"""How far back the encoder samples a command may answer are remembered (s)."""


class Setup(NamedTuple):
    """What a configuration of the stepper driver needs, built before it is accepted."""

    rail: RailGuard
    command_timeout_s: float
    max_age_ns: int


class StepperDriverNode(CipNode):
    """Runs the core stepper driver once per command; stops the cart when they stop."""

    NAME = 'stepper_driver'
    TASK = 'pulses'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.params = self.declare_config(self._prepare, self._apply)
        config = self.params.config
        self.driver = StepperDriver(config.stepper, config.dt_s)
        self.disturbance = _profile(config)
        self.dt_ns = int(round(1e9 / config.sample_rate_hz))
        self.limited_samples = 0
        self.rail_brake_samples = 0
        self.watchdog_stops = 0
        self.refused_commands = 0
        self.position_referenced = False
        self.controller_armed = False
        self.commanders = 0
        self.refusing: str | None = None
        """Why the driver follows no command (two commanders, a fault); None when it does."""
        self._m_per_microstep = 1.0 / config.stepper.microsteps_per_m
        self._offset_m = 0.0
        self._samples: deque[int] = deque(maxlen=int(SAMPLE_MEMORY_S * config.sample_rate_hz))
        self._sample_set: set[int] = set()
        self._first_stamp_ns: int | None = None
        self._last_stamp_ns = -1
        self._last_msgs: Messages | None = None
        self._watchdog = Watchdog(config.safety.command_timeout_s)
        self._ramp = StopRamp(config.dt_s)
        self._starved = False
        self._stopped = False
        self._max_gap_ns = 0
        self._apply(config, self.params.prepared)
        self.applied_pub = self.create_publisher(AccelStamped, APPLIED_ACCELERATION.name,
                                                 LOOP_PUBLISHER_QOS)
        self.disturbance_pub = self.create_publisher(AccelStamped, DISTURBANCE.name,
                                                     LOOP_PUBLISHER_QOS)
        self.pulses_pub = self.create_publisher(JointState, STEPPER_COMMAND.name,
                                                LOOP_PUBLISHER_QOS)
        self.subscribe(AccelStamped, COMMAND.name, self._on_command, LOOP_SUBSCRIBER_QOS)
        # Raw: only the stamp of each sample is read (the first one is decoded once for
        # the position reference), so remembering the samples costs no deserialisation.
        self.subscribe(JointState, JOINT_POSITIONS.name, self._on_sample, LOOP_SUBSCRIBER_QOS,
                       raw=True)
        self.subscribe(Bool, ARMED.name, self._on_armed, LATCHED_QOS)
        self.start_diagnostics(config.diagnostics_period_s)
        self.every(COMMANDER_CHECK_PERIOD_S, self._count_commanders)
        if self.realtime:
            # A slow timer looks for silence; a sample-rate one paces the ramp, and runs
            # only while it does (two 1 kHz timers on one executor cost the loop latency).
            watch_s = max(WATCH_PERIOD_S, config.dt_s)
            self._watch_period_ns = int(watch_s * 1e9)
            self._last_watch_ns = time.monotonic_ns()
            self.every(watch_s, self._watch)
            self._ramp_timer = self.every(config.dt_s, self._ramp_tick, resettable=True)
            self._ramp_timer.cancel()

    # Parameters ----------------------------------------------------------------------
    @staticmethod
    def _prepare(config: Config) -> Setup:
        _profile(config)
        Watchdog(config.safety.command_timeout_s)
        rail = RailGuard(config.safety.soft_limit_m, config.stepper.max_acceleration_m_s2,
                         config.dt_s)
        return Setup(rail, config.safety.command_timeout_s,
                     int(round(config.safety.max_input_age_s * 1e9)))

    def _apply(self, config: Config, setup: Setup) -> None:
        self.rail = setup.rail
        self._max_age_ns = setup.max_age_ns
        last = self._watchdog.last_ns
        self._watchdog = Watchdog(setup.command_timeout_s)
        self._watchdog.last_ns = last

    @property
    def position_m(self) -> float:
        """Cart position from the issued microsteps and the encoder reference (m)."""
        return self._offset_m + self.driver.total_microsteps * self._m_per_microstep

    # Inputs --------------------------------------------------------------------------
    def _on_sample(self, data: bytes) -> None:
        stamp_ns = conv.stamp_of_cdr(data)
        samples = self._samples
        if len(samples) == samples.maxlen:
            self._sample_set.discard(samples[0])
        samples.append(stamp_ns)
        self._sample_set.add(stamp_ns)
        if not self.position_referenced:
            self._reference(conv.joint_state_from_cdr(data))

    def _reference(self, msg: JointState) -> None:
        try:
            positions = conv.msg_to_positions(msg)
        except MessageError as err:
            self.log.reject('joint positions', err)
            return
        self._offset_m = (positions.cart_position_m
                          - self.driver.total_microsteps * self._m_per_microstep)
        self.position_referenced = True
        self.get_logger().info(f'cart position referenced to the encoder: x = '
                               f'{positions.cart_position_m:.4f} m')

    def _on_armed(self, msg: Bool) -> None:
        armed = conv.msg_to_armed(msg)
        if armed and not self.controller_armed and self.refusing is not None and \
                self.commanders <= 1 and self.fault is None:
            self.refusing = None
            self.get_logger().info('one commander and an armed controller: following again')
        self.controller_armed = armed

    def _on_command(self, msg: AccelStamped) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        try:
            accel = conv.msg_to_accel(msg)
            check_stamp_order(stamp_ns, self._last_stamp_ns)
            if stamp_ns not in self._sample_set:
                raise MessageError(f'stamp {stamp_ns} ns answers no encoder sample of the '
                                   f'last {SAMPLE_MEMORY_S:g} s')
            if self.realtime:
                check_sample_age(stamp_ns, time.time_ns(), self._max_age_ns)
            self._check_allowed()
        except MessageError as err:
            self.log.reject('command', err)
            return
        if stamp_ns == self._last_stamp_ns and self._last_msgs is not None:
            self._publish(self._last_msgs)  # a resent sample: repeat, do not re-integrate
            return
        if self.realtime:
            self._fed()
        self._follow(accel, stamp_ns, msg.header.stamp)

    def _check_allowed(self) -> None:
        if self.refusing is not None:
            self.refused_commands += 1
            raise MessageError(f'refused: {self.refusing}')
        if not self.controller_armed:
            self.refused_commands += 1
            raise MessageError('refused: the controller is not armed (controller/armed)')

    def _fed(self) -> None:
        now = time.monotonic_ns()
        last = self._watchdog.last_ns
        if last is not None and now - last > self._max_gap_ns:
            self._max_gap_ns = now - last
        self._watchdog.feed(now)
        if self._starved:
            self._resume()

    def _follow(self, accel: float, stamp_ns: int, stamp: Time) -> None:
        if self._first_stamp_ns is None:
            self._first_stamp_ns = stamp_ns
        driver = self.driver
        # Time from the sample index, as the plant counts it.
        t_s = round((stamp_ns - self._first_stamp_ns) / self.dt_ns) * driver.dt_s
        d = self.disturbance(t_s)
        wanted = next_stepper_velocity(driver.config, driver.velocity_m_s, accel + d,
                                       driver.dt_s)
        if self.rail.must_brake(self.position_m, wanted):
            out = driver.stop()
            self.rail_brake_samples += 1
            self.log.warning('rail', lambda: (
                f'rail soft limit: braking at x = {self.position_m:.3f} m, v = '
                f'{driver.velocity_m_s:.3f} m/s (safety.soft_limit_m = '
                f'+-{self.rail.soft_limit_m:g} m)'))
        else:
            out = driver.command(accel, d)
            if out.acceleration_limited or out.rate_limited:
                self.limited_samples += 1
                self.log.warning('limit', lambda: (
                    f'stepper limit reached: commanded {accel + d:.3f} m/s^2, applied '
                    f'{out.applied_acceleration_m_s2:.3f} m/s^2, speed '
                    f'{driver.velocity_m_s:.3f} m/s'))
        self._last_stamp_ns = stamp_ns
        reuse = self._last_msgs or (None, None, None)
        self._last_msgs = (conv.accel_to_msg(out.applied_acceleration_m_s2, stamp, reuse[0]),
                           conv.accel_to_msg(d, stamp, reuse[1]),
                           conv.stepper_to_msg(out, stamp, reuse[2]))
        self._publish(self._last_msgs)
        self.monitor.output(stamp_ns)

    def _publish(self, msgs: Messages) -> None:
        # The applied acceleration goes first: the estimator needs it before the plant's
        # next sample can reach it.
        self.applied_pub.publish(msgs[0])
        self.disturbance_pub.publish(msgs[1])
        self.pulses_pub.publish(msgs[2])

    # Refusal and the stop ramp -----------------------------------------------------------
    def _count_commanders(self) -> None:
        self.commanders = self.count_publishers(self.resolve_topic_name(COMMAND.name))
        if self.commanders > 1 and self.refusing is None:
            self._refuse(f'{self.commanders} publishers on {self.resolve_topic_name(COMMAND.name)}'
                         f': a second commander; one must be left and the controller re-armed')

    def _refuse(self, reason: str) -> None:
        self.refusing = reason
        self.get_logger().error(f'following no command: {reason}; stopping the cart')
        if self.realtime and not self._starved:
            self._start_ramp(time.monotonic_ns())
        if self.diagnostics is not None:
            self.diagnostics.publish()

    def enter_safe_state(self, reason: str) -> None:
        """A fault: refuse every command and ramp the cart to a stop."""
        self.refusing = reason
        if self.realtime and not self._starved:
            self._start_ramp(time.monotonic_ns())

    def _resume(self) -> None:
        self._ramp_timer.cancel()
        self._starved = False
        self._stopped = False
        self.get_logger().info('commands resumed')
        if self.diagnostics is not None:
            self.diagnostics.publish()

    def _watch(self) -> None:
        now = time.monotonic_ns()
        late = now - self._last_watch_ns > 2 * self._watch_period_ns
        self._last_watch_ns = now
        if late:
            # This process did not run for a while (a late tick): the commands that came
            # in meanwhile are queued behind this callback. Judge at the next tick.
            return
        if self._starved or not self._watchdog.expired(now):
            return
        self.watchdog_stops += 1
        self.get_logger().warning(
            f'no valid command for {self._watchdog.age_s(now):.3f} s > '
            f'safety.command_timeout_s: ramping the cart to a stop from '
            f'{self.driver.velocity_m_s:.3f} m/s at '
            f'{self.driver.config.max_acceleration_m_s2:g} m/s^2')
        self._start_ramp(now)

    def _start_ramp(self, now_ns: int) -> None:
        self._starved = True
        self._ramp.start(now_ns)
        if self.diagnostics is not None:
            self.diagnostics.publish()
        self._ramp_timer.reset()
        self._ramp_tick()

    def _ramp_tick(self) -> None:
        if not self._starved or self._stopped:
            self._ramp_timer.cancel()
            return
        driver = self.driver
        due = self._ramp.due(time.monotonic_ns())
        if due == 0:
            return
        out = driver.stop()
        for _ in range(due - 1):
            out = driver.stop()
        self._publish_stop(out, self.get_clock().now().to_msg())
        # Done once a standing sample (applied 0) is out: the estimator keeps using the
        # newest applied acceleration, which must not stay that of the ramp.
        if driver.velocity_m_s == 0.0 and out.applied_acceleration_m_s2 == 0.0:
            self._stopped = True
            self._ramp_timer.cancel()
            self.get_logger().warning(f'cart stopped at x = {self.position_m:.3f} m: no '
                                      f'command')
            if self.diagnostics is not None:
                self.diagnostics.publish()

    def _publish_stop(self, out: StepperCommand, stamp: Time) -> None:
        self._publish((conv.accel_to_msg(out.applied_acceleration_m_s2, stamp),
                       conv.accel_to_msg(0.0, stamp), conv.stepper_to_msg(out, stamp)))

    # Diagnostics -----------------------------------------------------------------------
    def _watchdog_state(self) -> str:
        if not self.realtime:
            return 'off (lockstep)'
        if not self._starved:
            return 'ok'
        return 'stopped' if self._stopped else 'ramping'

    def health(self) -> NodeStatus:
        """Following, ramping or stopped; ERROR while refusing commands."""
        watchdog = self._watchdog_state()
        if self.refusing is not None:
            level, message = Health.ERROR, f'following no command: {self.refusing}'
        elif watchdog == 'ramping':
            level, message = Health.WARN, 'no command: ramping the cart to a stop'
        elif watchdog == 'stopped':
            level, message = Health.WARN, 'no command: cart stopped'
        elif self._last_stamp_ns < 0:
            level, message = Health.OK, 'waiting for the first command'
        else:
            level, message = Health.OK, 'following commands'
        if level is Health.OK and not self.position_referenced and self._last_stamp_ns >= 0:
            level, message = Health.WARN, f'{message}; position not referenced to the encoder'
        now = time.monotonic_ns()
        age: Any = self._watchdog.age_s(now) * 1e3 if self.realtime else 'n/a'
        gap_ms: Any = self._max_gap_ns * 1e-6 if self.realtime else 'n/a'
        self._max_gap_ns = 0
        return level, message, [
            ('watchdog', watchdog), ('watchdog_stops', self.watchdog_stops),
            ('command_age_ms', age), ('command_gap_max_ms', gap_ms),
            ('position_m', self.position_m), ('velocity_m_s', self.driver.velocity_m_s),
            ('position_referenced', self.position_referenced),
            ('controller_armed', self.controller_armed), ('commanders', self.commanders),
            ('refused_commands', self.refused_commands),
            ('rail_brake_samples', self.rail_brake_samples),
            ('limited_samples', self.limited_samples), ('dropped_samples', 0)]


def _profile(config: Config) -> DisturbanceProfile:
    return get_scenario(config.scenario, config.scenario_file or None).disturbance


def main(args: list[str] | None = None) -> int:
    """Run the stepper driver."""
    return spin_nodes([StepperDriverNode], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
