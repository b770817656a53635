"""encoder_driver: raw encoder counts to joint positions in metres and radians.

Samples with non-finite or fractional counts, wrong names or lengths, stamps older
than the last sample, or (wall clock only) stamps older than
``safety.max_input_age_s`` are rejected and counted; nothing goes out for them.
"""

from __future__ import annotations

import time
from typing import Any

from builtin_interfaces.msg import Time
from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros import conversions as conv
from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import EncoderCounts
from cip_ros.core.safety import check_sample_age, check_stamp_order, safety_specs
from cip_ros.core.sensors import Encoders
from cip_ros.nodes.common import (
    LOOP_PUBLISHER_QOS,
    NodeParameters,
    route_core_logging,
    spec,
    spin_nodes,
    ThrottledLog,
    uses_sim_time,
)
from cip_ros.nodes.diagnostics import LoopMonitor, NodeDiagnostics, NodeStatus
from cip_ros.nodes.encoder_sources import open_source
from cip_ros.topics import JOINT_POSITIONS

LOCAL = [spec('source', 'topic', '', 'where the raw counts come from: topic (the '
              'simulation or a bridge), or a plugin of the cip_ros.encoder_sources group'),
         *safety_specs('safety.max_input_age_s', 'diagnostics_period_s')]
READ_ONLY = ('encoder.cart_counts_per_m', 'encoder.pendulum_counts_per_rev', 'source',
             'diagnostics_period_s')


class EncoderDriver(Node):
    """Converts each raw sample and republishes it with the sample's stamp."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('encoder_driver', namespace=kwargs.pop('namespace', '/cip'), **kwargs)
        route_core_logging(self)
        self.log = ThrottledLog(self)
        self.params = NodeParameters(self, ('encoder',), LOCAL, on_change=self._reconfigure,
                                     read_only=READ_ONLY)
        values = self.params.values
        self.encoders = Encoders(self.params.config.encoder)
        self.wall_clock = not uses_sim_time(self)
        self.monitor = LoopMonitor(self.wall_clock)
        self._last_stamp_ns = -1
        self._max_age_ns = int(round(values['safety.max_input_age_s'] * 1e9))
        self._msg: JointState | None = None
        self.pub = self.create_publisher(JointState, JOINT_POSITIONS.name, LOOP_PUBLISHER_QOS)
        self.diagnostics = NodeDiagnostics(self, values['diagnostics_period_s'], self.monitor,
                                           self._health)
        self.source = open_source(values['source'], self, self._on_counts, self._on_reject)

    def _reconfigure(self, config: Config, values: dict[str, Any]) -> None:
        self._max_age_ns = int(round(values['safety.max_input_age_s'] * 1e9))

    def _on_counts(self, stamp: Time, counts: EncoderCounts) -> None:
        stamp_ns = conv.stamp_to_ns(stamp)
        try:
            check_stamp_order(stamp_ns, self._last_stamp_ns)
            if self.wall_clock:
                check_sample_age(stamp_ns, time.time_ns(), self._max_age_ns)
            positions = self.encoders.to_positions(counts)
        except MessageError as err:
            self._on_reject(err)
            return
        self._last_stamp_ns = stamp_ns
        self._msg = conv.positions_to_msg(positions, stamp, self._msg)
        self.pub.publish(self._msg)
        self.monitor.output(stamp_ns)

    def _on_reject(self, err: MessageError) -> None:
        self.log.reject('encoder sample', err)

    def _health(self) -> NodeStatus:
        message = 'converting' if self._last_stamp_ns >= 0 else 'waiting for the first sample'
        return Health.OK, message, [('source', self.params.values['source']),
                                    ('rejected_messages', self.log.rejected),
                                    ('dropped_samples', 0)]


def main(args: list[str] | None = None) -> int:
    """Run the encoder driver."""
    return spin_nodes([EncoderDriver], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
