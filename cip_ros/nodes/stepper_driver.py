"""stepper_driver: commanded acceleration to stepper pulses within the motor's limits.

For the paper's disturbance experiments it adds the matched disturbance d_m(t) of
a scenario to the command (``disturbance_scenario``), where a stepper rig must
inject it, and publishes the injected value.

Safety, the last line before the motor:

- Rate and acceleration limits: the core StepperDriver clips and flags them.
- Rail soft limits: a command is refused, and the cart braked at the acceleration
  limit instead, when after one more sample the braking distance v^2 / (2 a_max)
  would no longer fit before +-``safety.soft_limit_m`` (cip_ros.core.safety.RailGuard).
  The position is the stepper's own (issued microsteps), referenced once to the
  cart encoder by the first joint_states sample.
- Watchdog (wall clock only): a steady timer (every 5 ms) looks for silence; once no
  valid command has come for ``safety.command_timeout_s`` a sample-rate timer ramps
  the cart to a stop at the acceleration limit, one stop sample per elapsed period
  (a killed, starved or disarmed controller), and ends with one standing sample
  (applied acceleration 0) for the estimator. A late tick of the watchdog itself
  (this process was not running) is not taken for silence: the commands queued
  meanwhile are let in first. Commands that come back later are followed again.
  Under use_sim_time the plant waits for each command, so nothing moves without one
  and the watchdog is off.
"""

from __future__ import annotations

import time
from typing import Any

from builtin_interfaces.msg import Time
from geometry_msgs.msg import AccelStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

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
    safety_specs,
    StopRamp,
    Watchdog,
)
from cip_ros.core.scenarios import get_scenario
from cip_ros.core.stepper import StepperDriver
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
    uses_sim_time,
)
from cip_ros.nodes.diagnostics import LoopMonitor, NodeDiagnostics, NodeStatus
from cip_ros.topics import (
    APPLIED_ACCELERATION,
    COMMAND,
    DISTURBANCE,
    JOINT_POSITIONS,
    STEPPER_COMMAND,
)

LOCAL = [
    spec('disturbance_scenario', '', '', 'scenario whose matched disturbance d_m(t) is added '
         'to the command ("" = none)'),
    spec('scenario_file', '', '', 'scenarios file ("" = the packaged config/scenarios.yaml)'),
    *safety_specs('safety.command_timeout_s', 'safety.soft_limit_m', 'safety.max_input_age_s',
                  'diagnostics_period_s'),
]
READ_ONLY = ('sample_rate_hz', 'stepper.microsteps_per_m', 'stepper.max_velocity_m_s',
             'stepper.max_acceleration_m_s2', 'disturbance_scenario', 'scenario_file',
             'diagnostics_period_s')

Messages = tuple[AccelStamped, AccelStamped, JointState]
WATCH_PERIOD_S = 0.005
"""How often the watchdog looks for missing commands (s); the ramp runs at the sample rate."""


def _profile(values: dict[str, Any]) -> DisturbanceProfile:
    name = values['disturbance_scenario']
    if not name:
        return DisturbanceProfile()
    return get_scenario(name, values['scenario_file'] or None).disturbance


def _rail(config: Config, values: dict[str, Any]) -> RailGuard:
    return RailGuard(values['safety.soft_limit_m'], config.stepper.max_acceleration_m_s2,
                     config.dt_s)


class StepperDriverNode(Node):
    """Runs the core stepper driver once per command; stops the cart when they stop."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('stepper_driver', namespace=kwargs.pop('namespace', '/cip'),
                         **kwargs)
        route_core_logging(self)
        self.log = ThrottledLog(self)
        self.params = NodeParameters(self, ('top', 'stepper'), LOCAL, check=self._check,
                                     on_change=self._reconfigure, read_only=READ_ONLY)
        config, values = self.params.config, self.params.values
        self.driver = StepperDriver(config.stepper, config.dt_s)
        self.disturbance = _profile(values)
        self.dt_ns = int(round(1e9 / config.sample_rate_hz))
        self.wall_clock = not uses_sim_time(self)
        self.monitor = LoopMonitor(self.wall_clock)
        self.dropped_samples = 0
        self.limited_samples = 0
        self.rail_brake_samples = 0
        self.watchdog_stops = 0
        self.position_referenced = False
        self._m_per_microstep = 1.0 / config.stepper.microsteps_per_m
        self._offset_m = 0.0
        self._first_stamp_ns: int | None = None
        self._last_stamp_ns = -1
        self._last_msgs: Messages | None = None
        self._watchdog = Watchdog(values['safety.command_timeout_s'])
        self._ramp = StopRamp(config.dt_s)
        self._starved = False
        self._stopped = False
        self._max_gap_ns = 0  # longest gap between two valid commands, this period
        self._reconfigure(config, values)
        self.applied_pub = self.create_publisher(AccelStamped, APPLIED_ACCELERATION.name,
                                                 LOOP_PUBLISHER_QOS)
        self.disturbance_pub = self.create_publisher(AccelStamped, DISTURBANCE.name,
                                                     LOOP_PUBLISHER_QOS)
        self.pulses_pub = self.create_publisher(JointState, STEPPER_COMMAND.name,
                                                LOOP_PUBLISHER_QOS)
        self.create_subscription(AccelStamped, COMMAND.name, self._on_command,
                                 LOOP_SUBSCRIBER_QOS)
        # One measured position references the stepper's count to the rail; the
        # subscription goes once it has (no per-sample cost).
        self._position_sub = self.create_subscription(JointState, JOINT_POSITIONS.name,
                                                      self._on_position, LOOP_SUBSCRIBER_QOS)
        self.diagnostics = NodeDiagnostics(self, values['diagnostics_period_s'], self.monitor,
                                           self._health)
        if self.wall_clock:
            # A slow timer looks for silence; a sample-rate one paces the ramp, and runs
            # only while it does (two 1 kHz timers on one executor cost the loop latency).
            watch_s = max(WATCH_PERIOD_S, config.dt_s)
            self._watch_period_ns = int(watch_s * 1e9)
            self._last_watch_ns = time.monotonic_ns()
            self.create_timer(watch_s, self._watch, clock=STEADY_CLOCK)
            self._ramp_timer = self.create_timer(config.dt_s, self._ramp_tick,
                                                 clock=resettable_timer_clock())
            self._ramp_timer.cancel()

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        _profile(values)
        _rail(config, values)
        Watchdog(values['safety.command_timeout_s'])

    def _reconfigure(self, config: Config, values: dict[str, Any]) -> None:
        self.rail = _rail(config, values)
        self._max_age_ns = int(round(values['safety.max_input_age_s'] * 1e9))
        last = self._watchdog.last_ns
        self._watchdog = Watchdog(values['safety.command_timeout_s'])
        self._watchdog.last_ns = last

    @property
    def position_m(self) -> float:
        """Cart position from the issued microsteps and the encoder reference (m)."""
        return self._offset_m + self.driver.total_microsteps * self._m_per_microstep

    def _publish(self, msgs: Messages) -> None:
        # The applied acceleration goes first: the estimator needs it before the
        # plant's next sample can reach it.
        self.applied_pub.publish(msgs[0])
        self.disturbance_pub.publish(msgs[1])
        self.pulses_pub.publish(msgs[2])

    def _on_position(self, msg: JointState) -> None:
        try:
            positions = conv.msg_to_positions(msg)
        except MessageError as err:
            self.log.reject('joint positions', err)
            return
        self._offset_m = (positions.cart_position_m
                          - self.driver.total_microsteps * self._m_per_microstep)
        self.position_referenced = True
        self.destroy_subscription(self._position_sub)
        self.get_logger().info(f'cart position referenced to the encoder: x = '
                               f'{positions.cart_position_m:.4f} m')

    def _on_command(self, msg: AccelStamped) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        try:
            accel = conv.msg_to_accel(msg)
            check_stamp_order(stamp_ns, self._last_stamp_ns)
            if self.wall_clock:
                check_sample_age(stamp_ns, time.time_ns(), self._max_age_ns)
        except MessageError as err:
            self.log.reject('command', err)
            return
        if stamp_ns == self._last_stamp_ns and self._last_msgs is not None:
            self._publish(self._last_msgs)  # a resent sample: repeat, do not re-integrate
            return
        if self.wall_clock:
            now = time.monotonic_ns()
            last = self._watchdog.last_ns
            if last is not None and now - last > self._max_gap_ns:
                self._max_gap_ns = now - last
            self._watchdog.feed(now)
            if self._starved:
                self._resume()
        if self._first_stamp_ns is None:
            self._first_stamp_ns = stamp_ns
        # Time from the sample index, as the plant counts it.
        driver = self.driver
        t_s = round((stamp_ns - self._first_stamp_ns) / self.dt_ns) * driver.dt_s
        d = self.disturbance(t_s)
        wanted = next_stepper_velocity(driver.config, driver.velocity_m_s, accel + d,
                                       driver.dt_s)
        if self.rail.must_brake(self.position_m, wanted):
            out = driver.stop()
            self.rail_brake_samples += 1
            self.log.warning('rail', lambda: (
                f'rail soft limit: braking at x = {self.position_m:.3f} m, '
                f'v = {driver.velocity_m_s:.3f} m/s (safety.soft_limit_m = '
                f'+-{self.rail.soft_limit_m:g} m)'))
        else:
            out = driver.command(accel, d)
            if out.acceleration_limited or out.rate_limited:
                self.limited_samples += 1
                self.log.warning('limit', lambda: (
                    f'stepper limit reached: commanded {accel + d:.3f} m/s^2, applied '
                    f'{out.applied_acceleration_m_s2:.3f} m/s^2, speed '
                    f'{driver.velocity_m_s:.3f} m/s'))
        stamp = msg.header.stamp
        self._last_stamp_ns = stamp_ns
        reuse = self._last_msgs or (None, None, None)
        self._last_msgs = (conv.accel_to_msg(out.applied_acceleration_m_s2, stamp, reuse[0]),
                           conv.accel_to_msg(d, stamp, reuse[1]),
                           conv.stepper_to_msg(out, stamp, reuse[2]))
        self._publish(self._last_msgs)
        self.monitor.output(stamp_ns)

    # Watchdog (wall clock only) --------------------------------------------------------
    def _resume(self) -> None:
        self._ramp_timer.cancel()
        self._starved = False
        self._stopped = False
        self.get_logger().info('commands resumed')
        self.diagnostics.publish()

    def _watch(self) -> None:
        now = time.monotonic_ns()
        stalled = now - self._last_watch_ns > 2 * self._watch_period_ns
        self._last_watch_ns = now
        if stalled:
            # This process did not run for a while (a late tick): the commands that came
            # in meanwhile are queued behind this callback. Judge at the next tick.
            return
        if self._starved or not self._watchdog.expired(now):
            return
        driver = self.driver
        self._starved = True
        self.watchdog_stops += 1
        self._ramp.start(now)
        self.get_logger().warning(
            f'no valid command for {self._watchdog.age_s(now):.3f} s > '
            f'safety.command_timeout_s: ramping the cart to a stop from '
            f'{driver.velocity_m_s:.3f} m/s at {driver.config.max_acceleration_m_s2:g} m/s^2')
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
            self.diagnostics.publish()

    def _publish_stop(self, out: StepperCommand, stamp: Time) -> None:
        self._publish((conv.accel_to_msg(out.applied_acceleration_m_s2, stamp),
                       conv.accel_to_msg(0.0, stamp), conv.stepper_to_msg(out, stamp)))

    # Diagnostics -----------------------------------------------------------------------
    def _watchdog_state(self) -> str:
        if not self.wall_clock:
            return 'off (use_sim_time)'
        if not self._starved:
            return 'ok'
        return 'stopped' if self._stopped else 'ramping'

    def _health(self) -> NodeStatus:
        watchdog = self._watchdog_state()
        now = time.monotonic_ns()
        if watchdog == 'ramping':
            level, message = Health.WARN, 'no command: ramping the cart to a stop'
        elif watchdog == 'stopped':
            level, message = Health.WARN, 'no command: cart stopped'
        elif self._last_stamp_ns < 0:
            level, message = Health.OK, 'waiting for the first command'
        else:
            level, message = Health.OK, 'following commands'
        if not self.position_referenced and self._last_stamp_ns >= 0:
            level, message = Health.WARN, f'{message}; position not referenced to the encoder'
        age = self._watchdog.age_s(now) if self.wall_clock else 'n/a'
        gap_ms: Any = self._max_gap_ns * 1e-6 if self.wall_clock else 'n/a'
        self._max_gap_ns = 0
        return level, message, [
            ('watchdog', watchdog), ('watchdog_stops', self.watchdog_stops),
            ('command_age_ms', age * 1e3 if isinstance(age, float) else age),
            ('command_gap_max_ms', gap_ms),
            ('position_m', self.position_m), ('velocity_m_s', self.driver.velocity_m_s),
            ('position_referenced', self.position_referenced),
            ('rail_brake_samples', self.rail_brake_samples),
            ('limited_samples', self.limited_samples),
            ('rejected_messages', self.log.rejected),
            ('dropped_samples', self.dropped_samples)]


def main(args: list[str] | None = None) -> int:
    """Run the stepper driver."""
    return spin_nodes([StepperDriverNode], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
