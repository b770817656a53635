"""recorder: every loop topic and the ground truth into a rosbag2 bag (MCAP or sqlite3).

Raw subscriptions hand the CDR bytes straight to the BagWriter, so recording costs
no deserialisation. The bag is closed in ``finally`` (complete on SIGINT/SIGTERM);
chunks or transactions are closed every ``flush_period_s``, bounding the loss after
a SIGKILL (the ``repair`` command makes the rest readable).

The recorder subscribes to ``encoder/counts`` last, once its other subscriptions
have matched their publishers: a plant waiting for two subscribers of its counts
(the encoder driver and the recorder) therefore starts only when every recorded
topic is connected, and the first sample is in the bag. Matching is seen from the
recorder's side only; a publisher in another process may discover the recorder's
subscription some ms later. The loop publishers are therefore TRANSIENT_LOCAL with
1000 samples of history, and the recorder asks for that history: whatever it missed
while the match completed arrives then. A volatile publisher on a loop topic (e.g.
``ros2 topic pub`` without ``--qos-durability transient_local``) does not match such a
subscription (rclpy logs the incompatible QoS); ``durability:=volatile`` records it,
at the price of that start-up gap.
"""

from __future__ import annotations

from collections.abc import Mapping
import json
from pathlib import Path
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.subscription import Subscription
from sensor_msgs.msg import JointState

from cip_ros.bags import BagWriter, qos_profile_yaml
from cip_ros.core.config import Config
from cip_ros.core.errors import ConfigError
from cip_ros.nodes.common import (
    DIAGNOSTICS_RECORDER_QOS,
    LOOP_PUBLISHER_QOS,
    NodeParameters,
    RECORDER_QOS,
    route_core_logging,
    spec,
    spin_nodes,
    STEADY_CLOCK,
)
from cip_ros.topics import (
    ACCEL_STAMPED,
    DIAGNOSTIC_ARRAY,
    ENCODER_COUNTS,
    JOINT_STATE,
    LOOP_TOPICS,
)

MESSAGE_CLASSES: dict[str, type] = {JOINT_STATE: JointState, ACCEL_STAMPED: AccelStamped,
                                    DIAGNOSTIC_ARRAY: DiagnosticArray}

LOCAL = [
    spec('bag_path', '', '', 'bag folder to create ("" = bags/cip_<date>_<time>); it must '
         'not exist'),
    spec('storage', 'mcap', '', 'rosbag2 storage plugin', choices=('mcap', 'sqlite3')),
    spec('flush_period_s', 0.25, 's', 'close an MCAP chunk / commit a transaction this '
         'often; bounds the loss after a SIGKILL', low=0.01, high=10.0),
    spec('metadata_json', '{}', '', 'run description stored in the bag (JSON object: '
         'controller_type, alpha, scenario, mode, ...)'),
    spec('record_diagnostics', True, '', 'also record /diagnostics'),
    spec('durability', 'transient_local', '', 'durability of the loop-topic subscriptions: '
         'transient_local also gets the samples published before the match completed, '
         'but matches only transient-local publishers (all cip_ros nodes); volatile '
         'matches any publisher', choices=('transient_local', 'volatile')),
    spec('match_timeout_s', 10.0, 's', 'how long to wait for every recorded topic to have '
         'a publisher before recording encoder/counts anyway', low=0.0),
]


def _metadata(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f'metadata_json = {text!r} is not JSON: {err}') from err
    if not isinstance(value, Mapping):
        raise ConfigError(f'metadata_json = {text!r} must be a JSON object')
    return dict(value)


class Recorder(Node):
    """Records the graph's topics while it runs."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('recorder', namespace=kwargs.pop('namespace', '/cip'), **kwargs)
        route_core_logging(self)
        # Read once at start (the bag is open by then): none can change on a running recorder.
        self.params = NodeParameters(self, (), LOCAL, check=self._check, read_only=True)
        values = self.params.values
        path = values['bag_path'] or time.strftime('bags/cip_%Y%m%d_%H%M%S')
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.bag = BagWriter(path, storage=values['storage'],
                             flush_period_s=values['flush_period_s'])
        self.bag.open()
        self.bag.set_metadata(_metadata(values['metadata_json']))
        qos = qos_profile_yaml(
            reliability=LOOP_PUBLISHER_QOS.reliability.name.lower(),
            durability=LOOP_PUBLISHER_QOS.durability.name.lower(),
            depth=LOOP_PUBLISHER_QOS.depth)
        self._loop_qos = RECORDER_QOS if values['durability'] == 'transient_local' else (
            QoSProfile(reliability=RECORDER_QOS.reliability, history=RECORDER_QOS.history,
                       depth=RECORDER_QOS.depth, durability=DurabilityPolicy.VOLATILE))
        topics = [(self.resolve_topic_name(t.name), t.msgtype) for t in LOOP_TOPICS]
        if values['record_diagnostics']:
            topics.append(('/diagnostics', DIAGNOSTIC_ARRAY))
        gate = self.resolve_topic_name(ENCODER_COUNTS.name)
        self._subs: dict[str, Subscription[Any]] = {}
        diagnostics_qos = qos_profile_yaml(reliability='reliable', durability='volatile',
                                           depth=10)
        for name, msgtype in topics:
            self.bag.add_topic(name, msgtype,
                               diagnostics_qos if msgtype == DIAGNOSTIC_ARRAY else qos)
        self._pending = [(n, m) for n, m in topics if n == gate]
        for name, msgtype in topics:
            if name != gate:
                self._subscribe(name, msgtype)
        self._waited_since = STEADY_CLOCK.now().nanoseconds
        self._gate_timer = self.create_timer(0.005, self._open_gate, clock=STEADY_CLOCK)
        self.create_timer(0.1, self.bag.flush, clock=STEADY_CLOCK)
        self.get_logger().info(f'recording {len(topics)} topics into {path} '
                               f'({values["storage"]})')

    @staticmethod
    def _check(config: Config, values: dict[str, Any]) -> None:
        _metadata(values['metadata_json'])

    def _subscribe(self, name: str, msgtype: str) -> None:
        bag = self.bag

        def write(data: bytes) -> None:
            bag.write(name, time.time_ns(), data)

        # /diagnostics publishers are volatile: a transient-local reader would not match.
        qos = DIAGNOSTICS_RECORDER_QOS if msgtype == DIAGNOSTIC_ARRAY else self._loop_qos
        self._subs[name] = self.create_subscription(MESSAGE_CLASSES[msgtype], name, write,
                                                    qos, raw=True)

    def _open_gate(self) -> None:
        unmatched = [n for n, s in self._subs.items() if s.get_publisher_count() == 0
                     and n != '/diagnostics']
        waited = (STEADY_CLOCK.now().nanoseconds - self._waited_since) * 1e-9
        if unmatched and waited < self.params.values['match_timeout_s']:
            return
        if unmatched:
            self.get_logger().warning(f'no publisher yet on {", ".join(unmatched)}; '
                                      f'recording anyway')
        self._gate_timer.cancel()
        for name, msgtype in self._pending:
            self._subscribe(name, msgtype)
        self._pending = []

    def destroy_node(self) -> None:
        """Close the bag (metadata.yaml written) before the node goes."""
        try:
            self.bag.close()
            self.get_logger().info(f'bag {self.bag.path} closed: {self.bag.message_counts}')
        finally:
            super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM; the bag is complete on either."""
    return spin_nodes([Recorder], args, fresh_process=True)


if __name__ == '__main__':
    raise SystemExit(main())
