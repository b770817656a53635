"""Quality of service of the graph's topics: the rclpy profiles of ``QOS``.

The profiles are declared, by name and with the reason for each, in
cip_ros.graph.interfaces (docs/topics.md and docs/transport.md are made from there): loop
subscribers keep only the newest sample, so a consumer that falls behind acts on the
latest one; loop publishers are volatile, so a tool that joins late gets live data only,
and keep 1000 samples (1 s at 1 kHz) for reliable retransmission, so a recorder that falls
behind for a while still gets every message.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cip_ros.graph.interfaces import QOS

_RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE,
                'best_effort': ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {'volatile': DurabilityPolicy.VOLATILE,
               'transient_local': DurabilityPolicy.TRANSIENT_LOCAL}


def profile(name: str) -> QoSProfile:
    """The rclpy profile of the QoS declared as ``name``."""
    spec = QOS[name]
    return QoSProfile(reliability=_RELIABILITY[spec.reliability],
                      history=HistoryPolicy.KEEP_LAST, depth=spec.depth,
                      durability=_DURABILITY[spec.durability])


PROFILES = {name: profile(name) for name in QOS}
LOOP_PUBLISHER_QOS = PROFILES['loop_publisher']
LOOP_SUBSCRIBER_QOS = PROFILES['loop_subscriber']
RECORDER_QOS = PROFILES['recorder']
LATCHED_QOS = PROFILES['latched']
"""A state topic (the controller's arm state): late joiners get the newest value."""
INPUT_QOS = PROFILES['input']
