"""Where the encoder driver's raw counts come from: the seam to the hardware.

A source delivers ``(stamp_ns, EncoderCounts)`` pairs (the sample time in integer
nanoseconds) to a callback. ``topic`` (the
default) subscribes to raw counts on ``encoder/counts`` as the plant simulation,
or a micro-controller bridge, publishes them. A hardware source (a counter card,
a serial link) is a class with the same two methods, made available under a name
through the ``cip_ros.encoder_sources`` entry-point group of its own package, so
the driver, its topics and everything downstream stay unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Protocol

from rclpy.node import Node
from sensor_msgs.msg import JointState

from cip_ros.core.errors import ConfigError, MessageError
from cip_ros.core.records import EncoderCounts
from cip_ros.graph.topics import ENCODER_COUNTS
from cip_ros.ros import conversions as conv
from cip_ros.ros.qos import LOOP_SUBSCRIBER_QOS

CountsCallback = Callable[[int, EncoderCounts], None]
RejectCallback = Callable[[MessageError], None]


class EncoderSource(Protocol):
    """A provider of raw encoder samples for the encoder driver."""

    def __init__(self, node: Node, on_counts: CountsCallback,
                 on_reject: RejectCallback) -> None:
        """Start delivering samples to ``on_counts`` (invalid ones to ``on_reject``)."""

    def close(self) -> None:
        """Stop delivering samples and release the device."""


class TopicEncoderSource:
    """Raw counts from the ``encoder/counts`` topic (the simulation, or a bridge)."""

    def __init__(self, node: Node, on_counts: CountsCallback,
                 on_reject: RejectCallback) -> None:
        self._node = node
        self._on_counts = on_counts
        self._on_reject = on_reject
        self._counts_in = conv.CountsIn()
        subscribe = getattr(node, 'subscribe', None)  # a CipNode guards the callback
        if subscribe is not None:
            self._sub = subscribe(ENCODER_COUNTS, self._on_data, raw=True)
        else:
            self._sub = node.create_subscription(JointState, ENCODER_COUNTS.name, self._on_data,
                                                 LOOP_SUBSCRIBER_QOS, raw=True)

    def _on_data(self, data: bytes) -> None:
        try:
            stamp_ns, counts = self._counts_in.read(data)
        except MessageError as err:
            self._on_reject(err)
            return
        self._on_counts(stamp_ns, counts)

    def close(self) -> None:
        """Stop the subscription."""
        self._node.destroy_subscription(self._sub)


BUILTIN_SOURCES: dict[str, type[TopicEncoderSource]] = {'topic': TopicEncoderSource}


def open_source(name: str, node: Node, on_counts: CountsCallback,
                on_reject: RejectCallback) -> EncoderSource:
    """Open the source registered under ``name``."""
    if name in BUILTIN_SOURCES:
        return BUILTIN_SOURCES[name](node, on_counts, on_reject)
    plugins = {ep.name: ep for ep in entry_points(group='cip_ros.encoder_sources')}
    if name not in plugins:
        known = ', '.join([*BUILTIN_SOURCES, *plugins])
        raise ConfigError(f'encoder.source = {name!r} is not available; known: {known}')
    source: EncoderSource = plugins[name].load()(node, on_counts, on_reject)
    return source
