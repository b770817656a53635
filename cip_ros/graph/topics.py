"""The graph's topic contract: names, message types, joint names (ROS-free).

Every loop message carries, in ``header.stamp``, the stamp of the encoder sample it
derives from, so per-hop and end-to-end latency can be computed from a bag. Names
are relative to the node namespace (default ``/cip``), except ``/clock`` and
``/diagnostics``. docs/topics.md is generated from this module.
"""

from __future__ import annotations

from typing import NamedTuple

NAMESPACE = '/cip'
"""The default namespace of the graph's nodes: the one definition of it."""

JOINT_STATE = 'sensor_msgs/msg/JointState'
ACCEL_STAMPED = 'geometry_msgs/msg/AccelStamped'
VECTOR3_STAMPED = 'geometry_msgs/msg/Vector3Stamped'
CLOCK = 'rosgraph_msgs/msg/Clock'
DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'
FLOAT64 = 'std_msgs/msg/Float64'
INT64 = 'std_msgs/msg/Int64'
BOOL = 'std_msgs/msg/Bool'
TRIGGER = 'std_srvs/srv/Trigger'

CART_JOINT = 'cart'
PENDULUM_JOINT = 'pendulum'
CART_ENCODER = 'cart_encoder'
PENDULUM_ENCODER = 'pendulum_encoder'
STEPPER_JOINT = 'cart_stepper'


RAIL_FRAME = 'rail'
"""frame_id of the accelerations: the rail, the URDF's base link (urdf/cip_ros.urdf)."""


class Topic(NamedTuple):
    """One topic of the graph.

    Who publishes and subscribes, and with which QoS, is each node's declaration
    (cip_ros.graph.interfaces); ``others`` names users outside the graph.
    """

    name: str
    msgtype: str
    content: str
    rate: str = 'sample rate (1 kHz)'
    others: str = ''


ENCODER_COUNTS = Topic(
    'encoder/counts', JOINT_STATE,
    'raw encoder counts: name [cart_encoder, pendulum_encoder], position in counts')
JOINT_POSITIONS = Topic(
    'joint_states', JOINT_STATE,
    'measured positions: name [cart, pendulum], position [m, rad]',
    others='robot_state_publisher, RViz')
STATE_ESTIMATE = Topic(
    'state_estimate', JOINT_STATE,
    'estimated state: name [cart, pendulum], position [m, rad], velocity [m/s, rad/s]')
COMMAND = Topic(
    'command', ACCEL_STAMPED, 'commanded cart acceleration u: accel.linear.x (m/s^2)')
STEPPER_COMMAND = Topic(
    'stepper/command', JOINT_STATE,
    'pulses: name [cart_stepper], position = total microsteps issued, '
    'velocity = step rate (microsteps/s, sign = direction)')
APPLIED_ACCELERATION = Topic(
    'stepper/applied_acceleration', ACCEL_STAMPED,
    'acceleration after the stepper limits, matched disturbance included: '
    'accel.linear.x (m/s^2)')
DISTURBANCE = Topic(
    'disturbance', ACCEL_STAMPED,
    'matched disturbance d_m injected at the actuator: accel.linear.x (m/s^2)',
    others='analysis')
TRUE_STATE = Topic(
    'ground_truth/state', JOINT_STATE,
    'true state: name [cart, pendulum], position [m, rad], velocity [m/s, rad/s]',
    others='analysis')

SURFACE = Topic(
    'controller/surface', VECTOR3_STAMPED,
    "the controller's own variables per sample, stamped as the command: vector.x = the "
    'sliding variable s of eq. (13) (NaN under the ILQR), vector.y = the integral of the '
    'cart position (m s); published while subscribed',
    others='PlotJuggler, Foxglove (layouts/)')
ARMED = Topic(
    'controller/armed', BOOL,
    'whether the controller commands: the stepper driver follows commands only while it is '
    'true', rate='on change', others='monitoring')
DEVICE_ARMED = Topic(
    'device/armed', BOOL,
    'whether the device follows the stepper commands (rig_bridge; plant_sim for its pulse '
    'generator): false once it stopped the cart on its own (its command timeout) or was '
    'disarmed, true again once armed; while it is false the controller trips and the '
    'stepper driver holds', rate='on change', others='monitoring')
CLOCK_TOPIC = Topic(
    '/clock', CLOCK, 'simulated time (lock-step): the stamp of the current sample',
    rate='every 5 ms of simulated time')
DIAGNOSTICS = Topic(
    '/diagnostics', DIAGNOSTIC_ARRAY,
    'one DiagnosticStatus per node, named "<node>: <task>": loop rate, latency, rejected and '
    'dropped counts, armed / tripped / watchdog state (docs/diagnostics.md)',
    rate='every diagnostics_period_s, and at once on a safety event',
    others='monitoring, diagnostic_aggregator')
RECORDER_PROGRESS = Topic(
    'recorder/progress', INT64,
    'stamp (ns) of the newest encoder sample in the bag (-1 before the first), every 100 '
    'samples: a lock-step plant keeps at most 0.5 s of samples ahead of it, so a recorder '
    'in a process of its own loses nothing', rate='every 100 samples')
PUSH = Topic(
    'push', FLOAT64,
    'simulation only: a push on the pendulum, data = change of theta_dot (rad/s), applied '
    'before the next sample', rate='on demand', others='a test or an operator')
TRANSITION_EVENT = Topic(
    'rig_bridge/transition_event', 'lifecycle_msgs/msg/TransitionEvent',
    "the bridge's lifecycle transitions (every lifecycle node publishes them)",
    rate='on a transition', others='launch, monitoring')

LOOP_TOPICS = (ENCODER_COUNTS, JOINT_POSITIONS, STATE_ESTIMATE, COMMAND, STEPPER_COMMAND,
               APPLIED_ACCELERATION, DISTURBANCE, TRUE_STATE)
"""Every per-sample topic, in loop order (recorded at the sample rate)."""
ALL_TOPICS = (*LOOP_TOPICS, SURFACE, ARMED, DEVICE_ARMED, CLOCK_TOPIC, DIAGNOSTICS,
              RECORDER_PROGRESS, PUSH, TRANSITION_EVENT)


class Service(NamedTuple):
    """One service of the graph: its name relative to the namespace, ``<node>/<service>``."""

    name: str
    srvtype: str
    content: str

    @property
    def local_name(self) -> str:
        """The name its node serves it under (``~/arm`` for ``controller/arm``)."""
        return '~/' + self.name.split('/', 1)[1]


ARM = Service('controller/arm', TRIGGER,
              'arm the controller; succeeds only from a safe state (upright, slow pendulum, '
              'slow cart inside the rail, fresh state estimate), otherwise says why not')
DISARM = Service('controller/disarm', TRIGGER,
                 'disarm the controller: it stops commanding and the stepper ramps to a stop')
ZERO_CART = Service('encoder_driver/zero_cart', TRIGGER,
                   'the cart stands at home now: encoder.cart_zero_counts becomes its count '
                   '(refused before 0.5 s of samples or while the cart moves)')
ZERO_PENDULUM_HANGING = Service(
    'encoder_driver/zero_pendulum_hanging', TRIGGER,
    'the pendulum hangs at rest now: encoder.pendulum_upright_counts becomes its count plus '
    'half a revolution (refused while it swings)')
BRIDGE_LIFECYCLE = Service(
    'rig_bridge/change_state', 'lifecycle_msgs/srv/ChangeState',
    'configure (open the port, identify and configure the device), activate (arm), '
    'deactivate (disarm), cleanup (close the port), shutdown; with ~/get_state, '
    '~/get_available_states, ~/get_available_transitions and ~/get_transition_graph as every '
    'lifecycle node has them (docs/rig.md)')
LIFECYCLE_SERVICES = ('change_state', 'get_state', 'get_available_states',
                      'get_available_transitions', 'get_transition_graph')
"""The services every lifecycle node serves (``BRIDGE_LIFECYCLE`` stands for them)."""
SERVICES = (ARM, DISARM, ZERO_CART, ZERO_PENDULUM_HANGING, BRIDGE_LIFECYCLE)
"""The graph's own services, besides the parameter services every node has."""


def resolve(topic: Topic | Service, namespace: str = NAMESPACE) -> str:
    """Absolute topic or service name in ``namespace`` (absolute names stay as they are)."""
    if topic.name.startswith('/'):
        return topic.name
    return f'{namespace.rstrip("/")}/{topic.name}'
