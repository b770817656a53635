"""Quality of service of the graph's topics (docs/transport.md).

Loop subscribers keep only the newest sample, so a consumer that falls behind acts on
the latest one. Loop publishers are volatile, so a tool that joins late gets live data
only, and keep 1000 samples (1 s at 1 kHz) for reliable retransmission, so a recorder
that falls behind for a while still gets every message.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

LOOP_PUBLISHER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                history=HistoryPolicy.KEEP_LAST, depth=1000,
                                durability=DurabilityPolicy.VOLATILE)
LOOP_SUBSCRIBER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                 history=HistoryPolicy.KEEP_LAST, depth=1,
                                 durability=DurabilityPolicy.VOLATILE)
RECORDER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                          history=HistoryPolicy.KEEP_LAST, depth=2000,
                          durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_RECORDER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                                      history=HistoryPolicy.KEEP_LAST, depth=100,
                                      durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST, depth=1,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""A state topic (the controller's arm state): late joiners get the newest value."""
INPUT_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST, depth=10,
                       durability=DurabilityPolicy.VOLATILE)
"""Operator inputs (a push): a short queue, so a flood cannot pile up."""
