"""stepper_driver: commanded acceleration to stepper pulses within the motor's limits.

For the paper's disturbance experiments it adds the matched disturbance d_m(t) of
a scenario to the command (``disturbance_scenario``), where a stepper rig must
inject it, and publishes the injected value.
"""

from __future__ import annotations

from typing import Any

from geometry_msgs.msg import AccelStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.disturbance import DisturbanceProfile
from cip_ros.core.errors import MessageError
from cip_ros.core.scenarios import get_scenario
from cip_ros.core.stepper import StepperDriver
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    LOOP_SUBSCRIBER_QOS,
    NodeParameters,
    route_core_logging,
    spec,
    spin_nodes,
)
from cip_ros.topics import APPLIED_ACCELERATION, COMMAND, DISTURBANCE, STEPPER_COMMAND

LOCAL = [
    spec('disturbance_scenario', '', '', 'scenario whose matched disturbance d_m(t) is added '
         'to the command ("" = none)'),
    spec('scenario_file', '', '', 'scenarios file ("" = the packaged config/scenarios.yaml)'),
]


def _profile(values: dict[str, Any]) -> DisturbanceProfile:
    name = values['disturbance_scenario']
    if not name:
        return DisturbanceProfile()
    return get_scenario(name, values['scenario_file'] or None).disturbance


class StepperDriverNode(Node):
    """Runs the core stepper driver once per command."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('stepper_driver', namespace=kwargs.pop('namespace', '/cip'),
                         **kwargs)
        route_core_logging(self)
        self.params = NodeParameters(self, ('top', 'stepper'), LOCAL, check=self._check)
        config = self.params.config
        self.driver = StepperDriver(config.stepper, config.dt_s)
        self.disturbance = _profile(self.params.values)
        self.dt_ns = int(round(1e9 / config.sample_rate_hz))
        self.rejected_messages = 0
        self.limited_samples = 0
        self._first_stamp_ns: int | None = None
        self._last_stamp_ns = -1
        self._last_msgs: tuple[AccelStamped, AccelStamped, JointState] | None = None
        self.applied_pub = self.create_publisher(AccelStamped, APPLIED_ACCELERATION.name,
                                                 LOOP_PUBLISHER_QOS)
        self.disturbance_pub = self.create_publisher(AccelStamped, DISTURBANCE.name,
                                                     LOOP_PUBLISHER_QOS)
        self.pulses_pub = self.create_publisher(JointState, STEPPER_COMMAND.name,
                                                LOOP_PUBLISHER_QOS)
        self.create_subscription(AccelStamped, COMMAND.name, self._on_command,
                                 LOOP_SUBSCRIBER_QOS)

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        _profile(values)

    def _publish(self, msgs: tuple[AccelStamped, AccelStamped, JointState]) -> None:
        # The applied acceleration goes first: the estimator needs it before the
        # plant's next sample can reach it.
        self.applied_pub.publish(msgs[0])
        self.disturbance_pub.publish(msgs[1])
        self.pulses_pub.publish(msgs[2])

    def _on_command(self, msg: AccelStamped) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        if stamp_ns == self._last_stamp_ns and self._last_msgs is not None:
            self._publish(self._last_msgs)  # a resent sample: repeat, do not re-integrate
            return
        try:
            if stamp_ns < self._last_stamp_ns:
                raise MessageError(f'stamp {stamp_ns} ns is older than the last sample '
                                   f'{self._last_stamp_ns} ns')
            accel = conv.msg_to_accel(msg)
            if self._first_stamp_ns is None:
                self._first_stamp_ns = stamp_ns
            # Time from the sample index, as the plant counts it.
            t_s = round((stamp_ns - self._first_stamp_ns) / self.dt_ns) * self.driver.dt_s
            d = self.disturbance(t_s)
            out = self.driver.command(accel, d)
        except MessageError as err:
            self.rejected_messages += 1
            self.get_logger().warning(f'rejected command: {err}', throttle_duration_sec=1.0)
            return
        if out.acceleration_limited or out.rate_limited:
            self.limited_samples += 1
            self.get_logger().warning(
                f'stepper limit reached: commanded {accel + d:.3f} m/s^2, applied '
                f'{out.applied_acceleration_m_s2:.3f} m/s^2, speed '
                f'{self.driver.velocity_m_s:.3f} m/s', throttle_duration_sec=1.0)
        stamp = msg.header.stamp
        self._last_stamp_ns = stamp_ns
        reuse = self._last_msgs or (None, None, None)
        self._last_msgs = (conv.accel_to_msg(out.applied_acceleration_m_s2, stamp, reuse[0]),
                           conv.accel_to_msg(d, stamp, reuse[1]),
                           conv.stepper_to_msg(out, stamp, reuse[2]))
        self._publish(self._last_msgs)


def main(args: list[str] | None = None) -> int:
    """Run the stepper driver."""
    return spin_nodes([StepperDriverNode], args)


if __name__ == '__main__':
    raise SystemExit(main())
