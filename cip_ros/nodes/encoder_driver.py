"""encoder_driver: raw encoder counts to joint positions in metres and radians."""

from __future__ import annotations

from typing import Any

from builtin_interfaces.msg import Time
from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros import conversions as conv
from cip_ros.core.errors import MessageError
from cip_ros.core.records import EncoderCounts
from cip_ros.core.sensors import Encoders
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    NodeParameters,
    route_core_logging,
    spec,
    spin_nodes,
)
from cip_ros.nodes.encoder_sources import open_source
from cip_ros.topics import JOINT_POSITIONS

LOCAL = [spec('source', 'topic', '', 'where the raw counts come from: topic (the '
              'simulation or a bridge), or a plugin of the cip_ros.encoder_sources group')]


class EncoderDriver(Node):
    """Converts each raw sample and republishes it with the sample's stamp."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('encoder_driver', namespace=kwargs.pop('namespace', '/cip'), **kwargs)
        route_core_logging(self)
        self.params = NodeParameters(self, ('encoder',), LOCAL)
        self.encoders = Encoders(self.params.config.encoder)
        self.rejected_messages = 0
        self._msg: JointState | None = None
        self.pub = self.create_publisher(JointState, JOINT_POSITIONS.name, LOOP_PUBLISHER_QOS)
        self.source = open_source(self.params.values['source'], self, self._on_counts,
                                  self._on_reject)

    def _on_counts(self, stamp: Time, counts: EncoderCounts) -> None:
        self._msg = conv.positions_to_msg(self.encoders.to_positions(counts), stamp, self._msg)
        self.pub.publish(self._msg)

    def _on_reject(self, err: MessageError) -> None:
        self.rejected_messages += 1
        self.get_logger().warning(f'rejected encoder sample: {err}', throttle_duration_sec=1.0)


def main(args: list[str] | None = None) -> int:
    """Run the encoder driver."""
    return spin_nodes([EncoderDriver], args)


if __name__ == '__main__':
    raise SystemExit(main())
