"""stepper_driver: commanded acceleration to stepper pulses within the motor's limits.

It adds the matched disturbance d_m(t) of the ``scenario`` to the command, where a stepper
rig must inject it, and publishes the injected value. The safety rules it applies, the
last line before the motor (docs/safety.md), are ROS-free: ``CommandGate`` (a command must
answer an encoder sample it has seen, from a single commander, while the controller is
armed, and not after the device stopped the cart on its own, ``device/armed`` false,
until the controller arms again), ``CartDrive`` (rate, acceleration and rail limits; it
holds at the device's standstill) and, in real time,
``CommandWatchdog`` (no valid command for ``safety.command_timeout_s``: a ramp to a stop
at the acceleration limit, one stop sample per elapsed period, ending with one standing
sample for the estimator). In lock-step the plant waits for each command, so nothing
moves without one and the watchdog is off.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

from std_msgs.msg import Bool

from cip_ros.core.config import Config
from cip_ros.core.disturbance import DisturbanceProfile
from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.records import StepperCommand
from cip_ros.core.safety import (
    check_sample_age,
    CommandGate,
    CommandWatchdog,
    RailGuard,
    Watchdog,
)
from cip_ros.core.scenarios import get_scenario
from cip_ros.core.stepper import CartDrive, driver_status
from cip_ros.graph.topics import (
    APPLIED_ACCELERATION,
    ARMED,
    COMMAND,
    DEVICE_ARMED,
    DISTURBANCE,
    JOINT_POSITIONS,
    STEPPER_COMMAND,
)
from cip_ros.ros import conversions as conv
from cip_ros.ros.base import CipNode
from cip_ros.ros.diagnostics import NodeStatus
from cip_ros.ros.replies import SampleReplies
from cip_ros.ros.spin import spin_nodes

Messages = tuple[bytes, bytes, bytes]
"""Serialised applied acceleration, disturbance and pulses of one sample."""
WATCH_PERIOD_S = 0.005
"""How often the watchdog looks for missing commands (s); the ramp runs at the sample rate."""
TRACK_EVERY = 10
"""Every how many encoder samples the cart position is compared with the issued steps."""
SAMPLE_MEMORY_S = 0.5
"""How far back the encoder samples a command may answer are remembered (s)."""


class Setup(NamedTuple):
    """What a configuration of the stepper driver needs, built before it is accepted."""

    rail: RailGuard
    command_timeout_s: float
    max_age_ns: int
    rereference_m: float


class StepperDriverNode(CipNode):
    """Runs the core stepper driver once per command; stops the cart when they stop."""

    NAME = 'stepper_driver'
    CHAIN_PLACE = 4
    TASK = 'pulses'

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.params = self.declare_config(self._prepare, self._apply)
        config = self.params.config
        setup = self.params.prepared
        self.drive = CartDrive(config.stepper, config.dt_s, setup.rail, _profile(config))
        self.driver = self.drive.driver
        self.gate = CommandGate(int(SAMPLE_MEMORY_S * config.sample_rate_hz))
        self.dt_ns = int(round(1e9 / config.sample_rate_hz))
        self.watchdog = CommandWatchdog(config.safety.command_timeout_s, config.dt_s,
                                        max(WATCH_PERIOD_S, config.dt_s))
        self._first_stamp_ns: int | None = None
        self._samples_seen = 0
        self._rereference_m = 0.0
        self.replies = SampleReplies(self._publish, self.sample_done)
        self._command_in = conv.AccelIn('command')
        self._positions_in = conv.PositionsIn()
        self._accel_out = conv.AccelOut()
        self._pulses_out = conv.StepperOut()
        self._apply(config, setup)
        self.applied_pub = self.publisher(APPLIED_ACCELERATION)
        self.disturbance_pub = self.publisher(DISTURBANCE)
        self.pulses_pub = self.publisher(STEPPER_COMMAND)
        self.subscribe(COMMAND, self._on_command, raw=True)
        # Raw: only the stamp of each sample is read (the first one is decoded once for
        # the position reference), so remembering the samples costs no deserialisation.
        self.subscribe(JOINT_POSITIONS, self._on_sample, raw=True)
        self.subscribe(ARMED, self._on_armed)
        self.subscribe(DEVICE_ARMED, self._on_device_armed)
        self.start_diagnostics(config.diagnostics_period_s)
        if self.realtime:
            # A slow timer looks for silence; a sample-rate one paces the ramp, and runs
            # only while it does (two 1 kHz timers on one executor cost the loop latency).
            self.every(max(WATCH_PERIOD_S, config.dt_s), self._watch)
            self._ramp_timer = self.every(config.dt_s, self._ramp_tick, resettable=True)
            self._ramp_timer.cancel()

    # Parameters ----------------------------------------------------------------------
    def _prepare(self, config: Config) -> Setup:
        _profile(config)
        Watchdog(config.safety.command_timeout_s)
        rail = RailGuard(config.safety.soft_limit_m, config.stepper.max_acceleration_m_s2,
                         config.dt_s)
        drive = getattr(self, 'drive', None)  # None while the node starts
        if drive is not None and self.gate.controller_armed:
            x, v = drive.position_m, drive.driver.velocity_m_s
            stop = rail.stopping_point_m(x, v)
            if abs(stop) > rail.soft_limit_m:
                raise ConfigError(f'refused while the controller is armed: the cart (x = '
                                  f'{x:.3f} m, v = {v:.3f} m/s) would stop at x = {stop:.3f} m, '
                                  f'beyond safety.soft_limit_m = +-{rail.soft_limit_m:g} m; '
                                  f'disarm first')
        return Setup(rail, config.safety.command_timeout_s,
                     int(round(config.safety.max_input_age_s * 1e9)),
                     config.safety.rereference_m)

    def _apply(self, config: Config, setup: Setup) -> None:
        self.drive.rail = setup.rail
        self._max_age_ns = setup.max_age_ns
        self._rereference_m = setup.rereference_m
        self.watchdog.retime(setup.command_timeout_s)

    # Inputs --------------------------------------------------------------------------
    def _on_sample(self, data: bytes) -> None:
        self._samples_seen += 1
        drive = self.drive
        try:
            # The stamp of every sample; the position only every TRACK_EVERY samples.
            if drive.referenced and self._samples_seen % TRACK_EVERY:
                self.gate.sample(conv.stamp_of_cdr(data))
                return
            stamp_ns, positions = self._positions_in.read(data)
        except MessageError as err:
            self.log.reject('joint positions', err)
            return
        self.gate.sample(stamp_ns)
        x = positions.cart_position_m
        if not drive.referenced:
            drive.reference(x)
            self.get_logger().info(f'cart position referenced to the encoder: x = {x:.4f} m')
            return
        error = drive.track(x, self._rereference_m)
        if error is not None:
            self.log.warning('rereference', lambda: (
                f'cart encoder at x = {x:.4f} m, {error * 1e3:+.1f} mm from the issued '
                f'microsteps (> safety.rereference_m = {self._rereference_m:g} m: lost '
                f'steps?); the rail limits now judge by the encoder'))

    def _on_armed(self, msg: Bool) -> None:
        if self.gate.armed(conv.msg_to_armed(msg)) and self.fault is None:
            self.get_logger().info('the controller armed again: following commands again')

    def _on_device_armed(self, msg: Bool) -> None:
        if conv.msg_to_armed(msg) or self.drive.holding:
            return
        self.drive.hold()  # the device ramps the cart itself: no ramp of ours to follow it
        self.gate.refuse('the device stopped following the stepper commands (device/armed '
                         'false); holding at its standstill until the controller arms again')
        self.get_logger().error(f'following no command: {self.gate.refusing}')
        self.publish_status()

    def _on_command(self, data: bytes) -> None:
        try:
            stamp_ns, accel = self._command_in.read(data)
            self.replies.check(stamp_ns)
            if self.realtime:
                check_sample_age(stamp_ns, time.time_ns(), self._max_age_ns)
            self.gate.check(stamp_ns)
        except MessageError as err:
            self.log.reject('command', err)
            return
        if self.replies.repeat(stamp_ns):
            return
        if self.realtime and self.watchdog.fed(time.monotonic_ns()):
            self._ramp_timer.cancel()
            self.get_logger().info('commands resumed')
            self.publish_status()
        self._follow(accel, stamp_ns)

    def _follow(self, accel: float, stamp_ns: int) -> None:
        if self._first_stamp_ns is None:
            self._first_stamp_ns = stamp_ns
        # Time from the sample index, as the plant counts it.
        t_s = round((stamp_ns - self._first_stamp_ns) / self.dt_ns) * self.driver.dt_s
        out, d, braked = self.drive.follow(accel, t_s)
        if braked:
            self.log.warning('rail', lambda: (
                f'rail soft limit: braking at x = {self.drive.position_m:.3f} m, v = '
                f'{self.driver.velocity_m_s:.3f} m/s (safety.soft_limit_m = '
                f'+-{self.drive.rail.soft_limit_m:g} m)'))
        elif out.acceleration_limited or out.rate_limited:
            self.log.warning('limit', lambda: (
                f'stepper limit reached: commanded {accel + d:.3f} m/s^2, applied '
                f'{out.applied_acceleration_m_s2:.3f} m/s^2, speed '
                f'{self.driver.velocity_m_s:.3f} m/s'))
        self.replies.answer(stamp_ns, *self._outputs(out, d, stamp_ns))

    def _outputs(self, out: StepperCommand, disturbance_m_s2: float, stamp_ns: int
                 ) -> Messages:
        return (self._accel_out.write(out.applied_acceleration_m_s2, stamp_ns),
                self._accel_out.write(disturbance_m_s2, stamp_ns),
                self._pulses_out.write(out, stamp_ns))

    def _publish(self, msgs: tuple[bytes, ...]) -> None:
        # The pulse command goes first: it is what the plant or the device waits for, and
        # in one process the executor runs callbacks in the order their messages came.
        # The estimator needs the applied acceleration only at the next sample, which
        # comes after the plant has answered this command (in lock-step it waits for it).
        self.pulses_pub.publish(msgs[2])
        self.applied_pub.publish(msgs[0])
        self.disturbance_pub.publish(msgs[1])

    # Refusal and the stop ramp -----------------------------------------------------------
    def enter_safe_state(self, reason: str) -> None:
        """A fault: refuse every command and ramp the cart to a stop."""
        self.gate.refuse(reason)
        self._refused(reason)

    def _refused(self, reason: str) -> None:
        self.get_logger().error(f'following no command: {reason}; stopping the cart')
        if self.realtime and self.watchdog.state == 'ok':
            self.watchdog.start(time.monotonic_ns())
            self._start_ramp()
        self.publish_status()

    def _watch(self) -> None:
        now = time.monotonic_ns()
        if self.watchdog.look(now):
            self.get_logger().warning(
                f'no valid command for {self.watchdog.age_s(now):.3f} s > '
                f'safety.command_timeout_s: ramping the cart to a stop from '
                f'{self.driver.velocity_m_s:.3f} m/s at '
                f'{self.driver.config.max_acceleration_m_s2:g} m/s^2')
            self._start_ramp()

    def _start_ramp(self) -> None:
        self.publish_status()
        self._ramp_timer.reset()
        self._ramp_tick()

    def _ramp_tick(self) -> None:
        due = self.watchdog.due(time.monotonic_ns())
        if self.watchdog.state != 'ramping':
            self._ramp_timer.cancel()
            return
        if due == 0:
            return
        driver = self.driver
        for _ in range(due):
            out = driver.stop()
        msgs = self._outputs(out, 0.0, self.get_clock().now().nanoseconds)
        if self.drive.holding:  # the standstill for the estimator; no pulses to re-arm
            self.applied_pub.publish(msgs[0])
        else:
            self._publish(msgs)
        # Done once a standing sample (applied 0) is out: the estimator keeps using the
        # newest applied acceleration, which must not stay that of the ramp.
        if driver.velocity_m_s == 0.0 and out.applied_acceleration_m_s2 == 0.0:
            self.watchdog.stopped()
            self._ramp_timer.cancel()
            self.get_logger().warning(f'cart stopped at x = {self.drive.position_m:.3f} m: '
                                      f'no command')
            self.publish_status()

    # Diagnostics -----------------------------------------------------------------------
    def health(self) -> NodeStatus:
        """Following, ramping or stopped; ERROR while refusing commands."""
        return driver_status(self.gate, self.drive, self.watchdog if self.realtime else None,
                             time.monotonic_ns(), self.replies.answered_ns >= 0)

def _profile(config: Config) -> DisturbanceProfile:
    return get_scenario(config.scenario, config.scenario_file or None).disturbance


def main(args: list[str] | None = None) -> int:
    """Run the stepper driver."""
    return spin_nodes([StepperDriverNode], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
