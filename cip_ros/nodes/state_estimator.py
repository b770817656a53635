"""state_estimator: joint positions plus the applied acceleration to the full state.

The estimator fuses sample k's positions with the acceleration the stepper applied
at sample k-1. With ``input_sync: wait`` (the default under ``use_sim_time``) it
holds sample k until that acceleration has arrived, so a lock-step run is
deterministic; with ``latest`` (real time) it uses the newest acceleration it has.
"""

from __future__ import annotations

from typing import Any

from builtin_interfaces.msg import Time
from geometry_msgs.msg import AccelStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.estimation import make_estimator
from cip_ros.core.records import JointPositions
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    LOOP_SUBSCRIBER_QOS,
    NodeParameters,
    route_core_logging,
    spec,
    spin_nodes,
)
from cip_ros.topics import APPLIED_ACCELERATION, JOINT_POSITIONS, STATE_ESTIMATE

LOCAL = [spec('input_sync', 'auto', '', 'wait: hold a sample until the previous applied '
              'acceleration is in; latest: use the newest; auto: wait under use_sim_time',
              choices=('auto', 'wait', 'latest'))]


class StateEstimator(Node):
    """Runs the core estimator once per encoder sample."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('state_estimator', namespace=kwargs.pop('namespace', '/cip'),
                         **kwargs)
        route_core_logging(self)
        self.params = NodeParameters(self, ('top', 'model', 'estimator', 'encoder'), LOCAL,
                                     check=self._check, on_change=self._rebuild)
        self._build(self.params.config)
        self.rejected_messages = 0
        self._last_stamp_ns = -1
        self._last_msg: JointState | None = None
        self._applied = (-1, 0.0)  # stamp of the sample it was applied at, value
        self._pending: tuple[Time, JointPositions] | None = None
        self.pub = self.create_publisher(JointState, STATE_ESTIMATE.name, LOOP_PUBLISHER_QOS)
        self.create_subscription(JointState, JOINT_POSITIONS.name, self._on_positions,
                                 LOOP_SUBSCRIBER_QOS)
        self.create_subscription(AccelStamped, APPLIED_ACCELERATION.name, self._on_applied,
                                 LOOP_SUBSCRIBER_QOS)

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        make_estimator(config.model, config.estimator, config.encoder, config.dt_s)

    def _build(self, config: Config) -> None:
        self.estimator = make_estimator(config.model, config.estimator, config.encoder,
                                        config.dt_s)
        self.waits_for_input = self._waits_for_input()

    def _rebuild(self, config: Config, values: dict[str, Any]) -> None:
        self._build(config)
        self.get_logger().info('estimator redesigned; it re-initialises on the next sample')

    def _waits_for_input(self) -> bool:
        sync = str(self.params.values['input_sync'])
        if sync == 'auto':
            return self.get_parameter('use_sim_time').value is True
        return sync == 'wait'

    def _reject(self, what: str, err: Exception) -> None:
        self.rejected_messages += 1
        self.get_logger().warning(f'rejected {what}: {err}', throttle_duration_sec=1.0)

    def _on_applied(self, msg: AccelStamped) -> None:
        try:
            value = conv.msg_to_accel(msg)
        except MessageError as err:
            self._reject('applied acceleration', err)
            return
        self._applied = (conv.stamp_to_ns(msg.header.stamp), value)
        pending = self._pending
        if pending is not None and self._applied[0] == self._last_stamp_ns:
            self._pending = None
            self._estimate(*pending)

    def _on_positions(self, msg: JointState) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        if stamp_ns == self._last_stamp_ns and self._last_msg is not None:
            self.pub.publish(self._last_msg)  # a resent sample: repeat, do not re-filter
            return
        if stamp_ns < self._last_stamp_ns:
            self._reject('joint positions', MessageError(
                f'stamp {stamp_ns} ns is older than the last sample {self._last_stamp_ns} ns'))
            return
        try:
            positions = conv.msg_to_positions(msg)
        except MessageError as err:
            self._reject('joint positions', err)
            return
        first = self._last_stamp_ns < 0
        if not first and self.waits_for_input and self._applied[0] != self._last_stamp_ns:
            self._pending = (msg.header.stamp, positions)
            return
        self._estimate(msg.header.stamp, positions)

    def _estimate(self, stamp: Time, positions: JointPositions) -> None:
        first = self._last_stamp_ns < 0
        state = self.estimator.update(positions, 0.0 if first else self._applied[1])
        self._last_stamp_ns = conv.stamp_to_ns(stamp)
        self._last_msg = conv.state_to_msg(state, stamp, self._last_msg)
        self.pub.publish(self._last_msg)


def main(args: list[str] | None = None) -> int:
    """Run the state estimator."""
    return spin_nodes([StateEstimator], args)


if __name__ == '__main__':
    raise SystemExit(main())
