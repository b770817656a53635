"""state_estimator: joint positions plus the applied acceleration to the full state.

The estimator fuses sample k's positions with the acceleration the stepper applied
at sample k-1. With ``input_sync: wait`` (the default under ``use_sim_time``) it
holds sample k until that acceleration has arrived, so a lock-step run is
deterministic; with ``latest`` (real time) it uses the newest acceleration it has.

Inputs with non-finite values, wrong joint names or lengths, stamps older than the
last sample, or (wall clock only) stamps older than ``safety.max_input_age_s`` are
rejected and counted; no estimate goes out for them, so the controller, starved,
stops commanding.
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
from cip_ros.core.errors import MessageError
from cip_ros.core.estimation import make_estimator
from cip_ros.core.health import Health
from cip_ros.core.records import JointPositions
from cip_ros.core.safety import check_sample_age, check_stamp_order, safety_specs
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    LOOP_SUBSCRIBER_QOS,
    NodeParameters,
    route_core_logging,
    spec,
    spin_nodes,
    ThrottledLog,
    uses_sim_time,
)
from cip_ros.nodes.diagnostics import LoopMonitor, NodeDiagnostics, NodeStatus
from cip_ros.topics import APPLIED_ACCELERATION, JOINT_POSITIONS, STATE_ESTIMATE

LOCAL = [spec('input_sync', 'auto', '', 'wait: hold a sample until the previous applied '
              'acceleration is in; latest: use the newest; auto: wait under use_sim_time',
              choices=('auto', 'wait', 'latest')),
         *safety_specs('safety.max_input_age_s', 'diagnostics_period_s')]
READ_ONLY = ('sample_rate_hz', 'diagnostics_period_s')


class StateEstimator(Node):
    """Runs the core estimator once per encoder sample."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('state_estimator', namespace=kwargs.pop('namespace', '/cip'),
                         **kwargs)
        route_core_logging(self)
        self.log = ThrottledLog(self)
        self.params = NodeParameters(self, ('top', 'model', 'estimator', 'encoder'), LOCAL,
                                     check=self._check, on_change=self._rebuild,
                                     read_only=READ_ONLY)
        self.wall_clock = not uses_sim_time(self)
        self._build(self.params.config)
        self.monitor = LoopMonitor(self.wall_clock)
        self.dropped_samples = 0
        self._last_stamp_ns = -1
        self._last_msg: JointState | None = None
        self._applied = (-1, 0.0)  # stamp of the sample it was applied at, value
        self._pending: tuple[Time, JointPositions] | None = None
        self.pub = self.create_publisher(JointState, STATE_ESTIMATE.name, LOOP_PUBLISHER_QOS)
        self.create_subscription(JointState, JOINT_POSITIONS.name, self._on_positions,
                                 LOOP_SUBSCRIBER_QOS)
        self.create_subscription(AccelStamped, APPLIED_ACCELERATION.name, self._on_applied,
                                 LOOP_SUBSCRIBER_QOS)
        self.diagnostics = NodeDiagnostics(self, self.params.values['diagnostics_period_s'],
                                           self.monitor, self._health)

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        make_estimator(config.model, config.estimator, config.encoder, config.dt_s)

    def _build(self, config: Config) -> None:
        self._design = (config.model, config.estimator, config.encoder, config.dt_s)
        self.estimator = make_estimator(*self._design)
        self._apply_settings()

    def _apply_settings(self) -> None:
        """The node settings, which leave the estimate running: input sync, input age."""
        self.waits_for_input = self._waits_for_input()
        self._max_age_ns = int(round(self.params.values['safety.max_input_age_s'] * 1e9))

    def _rebuild(self, config: Config, values: dict[str, Any]) -> None:
        if (config.model, config.estimator, config.encoder, config.dt_s) == self._design:
            self._apply_settings()  # only a node setting changed: the estimate runs on
            return
        self._build(config)
        self.get_logger().info('estimator redesigned; it re-initialises on the next sample')

    def _waits_for_input(self) -> bool:
        sync = str(self.params.values['input_sync'])
        if sync == 'auto':
            return not self.wall_clock
        return sync == 'wait'

    def _on_applied(self, msg: AccelStamped) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        try:
            value = conv.msg_to_accel(msg)
            check_stamp_order(stamp_ns, self._applied[0])
        except MessageError as err:
            self.log.reject('applied acceleration', err)
            return
        self._applied = (stamp_ns, value)
        pending = self._pending
        if pending is not None and stamp_ns == self._last_stamp_ns:
            self._pending = None
            self._estimate(*pending)

    def _on_positions(self, msg: JointState) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        try:
            positions = conv.msg_to_positions(msg)
            check_stamp_order(stamp_ns, self._last_stamp_ns)
            if self.wall_clock:
                check_sample_age(stamp_ns, time.time_ns(), self._max_age_ns)
        except MessageError as err:
            self.log.reject('joint positions', err)
            return
        if stamp_ns == self._last_stamp_ns and self._last_msg is not None:
            self.pub.publish(self._last_msg)  # a resent sample: repeat, do not re-filter
            return
        first = self._last_stamp_ns < 0
        if not first and self.waits_for_input and self._applied[0] != self._last_stamp_ns:
            if self._pending is not None:
                self.dropped_samples += 1  # superseded before its input came
            self._pending = (msg.header.stamp, positions)
            return
        self._estimate(msg.header.stamp, positions)

    def _estimate(self, stamp: Time, positions: JointPositions) -> None:
        first = self._last_stamp_ns < 0
        state = self.estimator.update(positions, 0.0 if first else self._applied[1])
        stamp_ns = conv.stamp_to_ns(stamp)
        self._last_stamp_ns = stamp_ns
        self._last_msg = conv.state_to_msg(state, stamp, self._last_msg)
        self.pub.publish(self._last_msg)
        self.monitor.output(stamp_ns)

    def _health(self) -> NodeStatus:
        waiting = self._pending is not None
        level = Health.OK
        message = 'waiting for the applied acceleration' if waiting else 'estimating'
        if self._last_stamp_ns < 0:
            message = 'waiting for the first sample'
        return level, message, [
            ('estimator_type', self.params.config.estimator.estimator_type),
            ('waits_for_input', self.waits_for_input),
            ('rejected_messages', self.log.rejected),
            ('dropped_samples', self.dropped_samples)]


def main(args: list[str] | None = None) -> int:
    """Run the state estimator."""
    return spin_nodes([StateEstimator], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
