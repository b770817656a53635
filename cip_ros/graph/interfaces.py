"""Each node's interfaces, declared once (ROS-free).

For every node of the graph: the topics it publishes and subscribes to, each with its
quality of service, the services it serves, and whether it takes parameter changes while
it runs (the parameters themselves are declared with the configuration:
``cip_ros.core.config.node_specs``). Everything that needs to know is made from this:

- the nodes create their publishers, subscriptions and services from their declaration
  (cip_ros.ros.base); one they do not declare cannot be created;
- the ROS QoS profiles (cip_ros.ros.qos) from :data:`QOS`;
- docs/topics.md and docs/parameters.md (``reference``), the SROS2 policy
  (cip_ros.graph.security);
- the tests that compose the sim and rig graphs and compare what each node created with
  its declaration, and that every input of a composed graph has its publisher.

Names are relative to the node's namespace (``~/`` to the node's own name) as in
cip_ros.graph.topics. rclpy's own endpoints (/rosout, /parameter_events, the parameter
services, /clock under use_sim_time) are every node's and are not listed, but /clock,
which a loop node follows in lock-step, is (``when='lockstep'``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from cip_ros.core.config import node_specs, ParameterSpec
from cip_ros.graph.topics import (
    APPLIED_ACCELERATION,
    ARM,
    ARMED,
    BRIDGE_LIFECYCLE,
    CLOCK_TOPIC,
    COMMAND,
    DEVICE_ARMED,
    DIAGNOSTICS,
    DISARM,
    DISTURBANCE,
    ENCODER_COUNTS,
    JOINT_POSITIONS,
    LOOP_TOPICS,
    PUSH,
    RECORDER_PROGRESS,
    Service,
    STATE_ESTIMATE,
    STEPPER_COMMAND,
    SURFACE,
    Topic,
    TRANSITION_EVENT,
    TRUE_STATE,
    ZERO_CART,
    ZERO_PENDULUM_HANGING,
)


@dataclass(frozen=True)
class QosSpec:
    """A quality of service: rosbag2's words for reliability and durability, keep last."""

    reliability: str
    durability: str
    depth: int
    why: str

    def text(self) -> str:
        """As docs/topics.md says it: ``reliable, keep last 1000, volatile``."""
        return f'{self.reliability}, keep last {self.depth}, {self.durability.replace("_", " ")}'


QOS = {
    'loop_publisher': QosSpec('reliable', 'volatile', 1000,
                              'a tool that joins late gets live data only; 1 s of samples kept '
                              'for retransmission to a recorder that falls behind'),
    'loop_subscriber': QosSpec('reliable', 'volatile', 1,
                               'a consumer that falls behind acts on the newest sample'),
    'recorder': QosSpec('reliable', 'volatile', 2000, 'the recorder keeps 2 s of each topic'),
    'recorder_status': QosSpec('reliable', 'volatile', 100,
                               'the recorder: /diagnostics and /clock, a short queue each'),
    'latched': QosSpec('reliable', 'transient_local', 1,
                       'a state: a late joiner gets the newest value'),
    'input': QosSpec('reliable', 'volatile', 10,
                     'operator input: a short queue, so a flood cannot pile up'),
    'status': QosSpec('reliable', 'volatile', 10, '/diagnostics and /clock as ROS tools use them'),
}
"""Every QoS profile of the graph, by name (cip_ros.ros.qos makes the rclpy profiles)."""


class Pub(NamedTuple):
    """A topic a node publishes, its QoS, and when (``''`` always, or a condition).

    ``when='active'``: a lifecycle node's publisher, which publishes only while the node
    is active.
    """

    topic: Topic
    qos: str
    when: str = ''


class Sub(NamedTuple):
    """A topic a node subscribes to.

    ``owner_only``: a loop input only its owner may publish (a second publisher makes
    the node stop using it and enter its safe state, docs/safety.md).
    """

    topic: Topic
    qos: str
    owner_only: bool = False
    when: str = ''


@dataclass(frozen=True)
class NodeInterfaces:
    """What one node publishes, subscribes to and serves."""

    publishes: tuple[Pub, ...]
    subscribes: tuple[Sub, ...] = ()
    serves: tuple[Service, ...] = ()
    runtime_changes: bool = True
    """Whether the running node takes parameter changes (each within its spec's rule)."""

    def publication(self, topic: Topic) -> Pub | None:
        """The declared publication of ``topic`` (None: not declared)."""
        return next((p for p in self.publishes if p.topic == topic), None)

    def subscription(self, topic: Topic) -> Sub | None:
        """The declared subscription of ``topic`` (None: not declared)."""
        return next((s for s in self.subscribes if s.topic == topic), None)


def _loop_input(topic: Topic) -> Sub:
    return Sub(topic, 'loop_subscriber', owner_only=True)


_STATUS = Pub(DIAGNOSTICS, 'status')
_CLOCK = Sub(CLOCK_TOPIC, 'status', when='lockstep')

INTERFACES: dict[str, NodeInterfaces] = {
    'plant_sim': NodeInterfaces(
        publishes=(Pub(ENCODER_COUNTS, 'loop_publisher'), Pub(TRUE_STATE, 'loop_publisher'),
                   Pub(DEVICE_ARMED, 'latched'), Pub(CLOCK_TOPIC, 'status', when='lockstep'),
                   _STATUS),
        subscribes=(_loop_input(STEPPER_COMMAND), Sub(PUSH, 'input'),
                    Sub(RECORDER_PROGRESS, 'latched', when='lockstep')),
        runtime_changes=False),
    'rig_bridge': NodeInterfaces(
        publishes=(Pub(ENCODER_COUNTS, 'loop_publisher', when='active'),
                   Pub(DEVICE_ARMED, 'latched'),
                   Pub(TRANSITION_EVENT, 'status'), _STATUS),
        subscribes=(_loop_input(STEPPER_COMMAND), _loop_input(JOINT_POSITIONS)),
        serves=(BRIDGE_LIFECYCLE,)),
    'encoder_driver': NodeInterfaces(
        publishes=(Pub(JOINT_POSITIONS, 'loop_publisher'), _STATUS),
        subscribes=(_loop_input(ENCODER_COUNTS), _CLOCK),
        serves=(ZERO_CART, ZERO_PENDULUM_HANGING)),
    'state_estimator': NodeInterfaces(
        publishes=(Pub(STATE_ESTIMATE, 'loop_publisher'), _STATUS),
        subscribes=(_loop_input(JOINT_POSITIONS), _loop_input(APPLIED_ACCELERATION), _CLOCK)),
    'controller': NodeInterfaces(
        publishes=(Pub(COMMAND, 'loop_publisher'), Pub(SURFACE, 'loop_publisher'),
                   Pub(ARMED, 'latched'), _STATUS),
        subscribes=(_loop_input(STATE_ESTIMATE), Sub(DEVICE_ARMED, 'latched'),
                    Sub(DIAGNOSTICS, 'status', when='safety.stop_on_record_loss'), _CLOCK),
        serves=(ARM, DISARM)),
    'stepper_driver': NodeInterfaces(
        publishes=(Pub(STEPPER_COMMAND, 'loop_publisher'),
                   Pub(APPLIED_ACCELERATION, 'loop_publisher'),
                   Pub(DISTURBANCE, 'loop_publisher'), _STATUS),
        subscribes=(_loop_input(COMMAND), _loop_input(JOINT_POSITIONS),
                    Sub(ARMED, 'latched'), Sub(DEVICE_ARMED, 'latched'), _CLOCK)),
    'recorder': NodeInterfaces(
        publishes=(Pub(RECORDER_PROGRESS, 'latched', when='lockstep'), _STATUS),
        subscribes=(*(Sub(t, 'recorder') for t in (*LOOP_TOPICS, SURFACE)),
                    Sub(CLOCK_TOPIC, 'recorder_status', when='lockstep'),
                    Sub(DIAGNOSTICS, 'recorder_status', when='recorder.record_diagnostics')),
        runtime_changes=False),
}
"""Every node's interfaces (the recorder records what it subscribes to)."""


def read_only(spec: ParameterSpec, node: str) -> bool:
    """Whether the running ``node`` refuses changes of ``spec`` (its declaration decides)."""
    return not INTERFACES[node].runtime_changes or spec.fixed_in(node)


def parameters(node: str) -> list[ParameterSpec]:
    """The parameters ``node`` declares."""
    return node_specs(node)


def publishers_of(topic: Topic) -> list[str]:
    """The nodes that publish ``topic``."""
    return [n for n, i in INTERFACES.items() if i.publication(topic) is not None]


def subscribers_of(topic: Topic) -> list[str]:
    """The nodes that subscribe to ``topic``."""
    return [n for n, i in INTERFACES.items() if i.subscription(topic) is not None]


def servers_of(service: Service) -> list[str]:
    """The nodes that serve ``service``."""
    return [n for n, i in INTERFACES.items() if service in i.serves]
