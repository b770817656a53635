"""controller: the swappable ILQR / integral SMC balancing controller.

``controller_type`` selects the law; ``alpha``, ``k_sw``, ``q_diag``, ``r`` and the
``model.*`` parameters are its design. Gains are designed at start and again on
every accepted change, and published as the parameters ``gains.k`` (ILQR, eq. 14)
and ``gains.c`` (sliding surface, eq. 13). A change on a running loop is bumpless:
the new controller's integral state is set so that its first command equals the
last one sent.
"""

from __future__ import annotations

from typing import Any

from geometry_msgs.msg import AccelStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.controllers import IntegralLqr, IntegralSlidingMode, make_controller
from cip_ros.core.design import design_sliding_surface
from cip_ros.core.errors import MessageError
from cip_ros.core.records import PlantState
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    LOOP_SUBSCRIBER_QOS,
    NodeParameters,
    route_core_logging,
    spin_nodes,
)
from cip_ros.topics import COMMAND, STATE_ESTIMATE

GAINS = (('gains.k', [0.0] * 5), ('gains.c', [0.0] * 5))


class ControllerNode(Node):
    """Runs the core controller once per state estimate."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('controller', namespace=kwargs.pop('namespace', '/cip'), **kwargs)
        route_core_logging(self)
        self.params = NodeParameters(self, ('top', 'controller', 'model'), check=self._check,
                                     on_change=self._redesign, computed=GAINS)
        self.controller = self._build(self.params.config)
        self.rejected_messages = 0
        self._last_state: PlantState | None = None
        self._last_command = 0.0
        self._last_stamp_ns = -1
        self._last_msg: AccelStamped | None = None
        self.pub = self.create_publisher(AccelStamped, COMMAND.name, LOOP_PUBLISHER_QOS)
        self.create_subscription(JointState, STATE_ESTIMATE.name, self._on_state,
                                 LOOP_SUBSCRIBER_QOS)

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        # Designs both: the sliding surface needs the LQR gain, and a switch of
        # controller_type must not meet an undesignable law.
        design_sliding_surface(config.model, config.controller)

    def _build(self, config: Config) -> IntegralLqr | IntegralSlidingMode:
        controller = make_controller(config.controller.controller_type, config.model,
                                     config.controller, config.dt_s)
        surface = design_sliding_surface(config.model, config.controller)
        self.params.publish_computed({'gains.k': [float(v) for v in surface.lqr.k],
                                      'gains.c': [float(v) for v in surface.c]})
        self.get_logger().info(
            f'{config.controller.controller_type} designed: k = '
            f'{[round(float(v), 4) for v in surface.lqr.k]}, c = '
            f'{[round(float(v), 4) for v in surface.c]}, alpha = {config.controller.alpha}')
        return controller

    def _redesign(self, config: Config, values: dict[str, Any]) -> None:
        controller = self._build(config)
        if self._last_state is not None:
            controller.align_integral(self._last_state, self._last_command)
        self.controller = controller

    def _on_state(self, msg: JointState) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        if stamp_ns == self._last_stamp_ns and self._last_msg is not None:
            self.pub.publish(self._last_msg)  # a resent sample: repeat, do not re-integrate
            return
        try:
            if stamp_ns < self._last_stamp_ns:
                raise MessageError(f'stamp {stamp_ns} ns is older than the last sample '
                                   f'{self._last_stamp_ns} ns')
            state = conv.msg_to_state(msg)
            command = self.controller.step(state)
        except MessageError as err:
            self.rejected_messages += 1
            self.get_logger().warning(f'rejected state estimate: {err}',
                                      throttle_duration_sec=1.0)
            return
        self._last_state = state
        self._last_command = command.acceleration_m_s2
        self._last_stamp_ns = stamp_ns
        self._last_msg = conv.accel_to_msg(command.acceleration_m_s2, msg.header.stamp,
                                           self._last_msg)
        self.pub.publish(self._last_msg)


def main(args: list[str] | None = None) -> int:
    """Run the controller."""
    return spin_nodes([ControllerNode], args)


if __name__ == '__main__':
    raise SystemExit(main())
