"""The graph's topic contract: names, message types, joint names (ROS-free).

Every loop message carries, in ``header.stamp``, the stamp of the encoder sample it
derives from, so per-hop and end-to-end latency can be computed from a bag. Names
are relative to the node namespace (default ``/cip``), except ``/clock`` and
``/diagnostics``. docs/topics.md is generated from this module.
"""

from __future__ import annotations

from typing import NamedTuple

NAMESPACE = '/cip'

JOINT_STATE = 'sensor_msgs/msg/JointState'
ACCEL_STAMPED = 'geometry_msgs/msg/AccelStamped'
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
    """One topic of the graph."""

    name: str
    msgtype: str
    producer: str
    consumers: str
    content: str
    rate: str = 'sample rate (1 kHz)'
    qos: str = 'loop'


ENCODER_COUNTS = Topic(
    'encoder/counts', JOINT_STATE, 'plant_sim (or the rig)', 'encoder_driver',
    'raw encoder counts: name [cart_encoder, pendulum_encoder], position in counts')
JOINT_POSITIONS = Topic(
    'joint_states', JOINT_STATE, 'encoder_driver', 'state_estimator',
    'measured positions: name [cart, pendulum], position [m, rad]')
STATE_ESTIMATE = Topic(
    'state_estimate', JOINT_STATE, 'state_estimator', 'controller',
    'estimated state: name [cart, pendulum], position [m, rad], velocity [m/s, rad/s]')
COMMAND = Topic(
    'command', ACCEL_STAMPED, 'controller', 'stepper_driver',
    'commanded cart acceleration u: accel.linear.x (m/s^2)')
STEPPER_COMMAND = Topic(
    'stepper/command', JOINT_STATE, 'stepper_driver', 'plant_sim (or the rig)',
    'pulses: name [cart_stepper], position = total microsteps issued, '
    'velocity = step rate (microsteps/s, sign = direction)')
APPLIED_ACCELERATION = Topic(
    'stepper/applied_acceleration', ACCEL_STAMPED, 'stepper_driver', 'state_estimator',
    'acceleration after the stepper limits, matched disturbance included: '
    'accel.linear.x (m/s^2)')
DISTURBANCE = Topic(
    'disturbance', ACCEL_STAMPED, 'stepper_driver', 'analysis',
    'matched disturbance d_m injected at the actuator: accel.linear.x (m/s^2)')
TRUE_STATE = Topic(
    'ground_truth/state', JOINT_STATE, 'plant_sim', 'analysis',
    'true state: name [cart, pendulum], position [m, rad], velocity [m/s, rad/s]')

ARMED = Topic(
    'controller/armed', BOOL, 'controller', 'stepper_driver, monitoring',
    'whether the controller commands: the stepper driver follows commands only while it is '
    'true', rate='on change', qos='latched')
CLOCK_TOPIC = Topic(
    '/clock', CLOCK, 'plant_sim (lock-step)', 'every loop node (use_sim_time)',
    'simulated time: the stamp of the current sample', rate='every 5 ms of simulated time',
    qos='clock')
DIAGNOSTICS = Topic(
    '/diagnostics', DIAGNOSTIC_ARRAY, 'every node', 'recorder, monitoring, '
    'diagnostic_aggregator',
    'one DiagnosticStatus per node, named "<node>: <task>": loop rate, latency, rejected and '
    'dropped counts, armed / tripped / watchdog state (docs/diagnostics.md)',
    rate='every diagnostics_period_s, and at once on a safety event', qos='diagnostics')
RECORDER_PROGRESS = Topic(
    'recorder/progress', INT64, 'recorder (lock-step)', 'plant_sim',
    'stamp (ns) of the newest encoder sample in the bag (-1 before the first), every 100 '
    'samples: a lock-step plant keeps at most 0.5 s of samples ahead of it, so a recorder '
    'in a process of its own loses nothing', rate='every 100 samples', qos='latched')
PUSH = Topic(
    'push', FLOAT64, 'a test or an operator', 'plant_sim',
    'simulation only: a push on the pendulum, data = change of theta_dot (rad/s), applied '
    'before the next sample', rate='on demand', qos='input')

LOOP_TOPICS = (ENCODER_COUNTS, JOINT_POSITIONS, STATE_ESTIMATE, COMMAND, STEPPER_COMMAND,
               APPLIED_ACCELERATION, DISTURBANCE, TRUE_STATE)
"""Every per-sample topic, in loop order (recorded at the sample rate)."""
ALL_TOPICS = (*LOOP_TOPICS, ARMED, CLOCK_TOPIC, DIAGNOSTICS, RECORDER_PROGRESS, PUSH)


class Service(NamedTuple):
    """One service of the graph (names relative to the node namespace)."""

    name: str
    srvtype: str
    server: str
    content: str


ARM = Service('controller/arm', TRIGGER, 'controller (~/arm)',
              'arm the controller; succeeds only from a safe state (upright, slow pendulum, '
              'slow cart inside the rail, fresh state estimate), otherwise says why not')
DISARM = Service('controller/disarm', TRIGGER, 'controller (~/disarm)',
                 'disarm the controller: it stops commanding and the stepper ramps to a stop')
ZERO_CART = Service('encoder_driver/zero_cart', TRIGGER, 'encoder_driver (~/zero_cart)',
                   'the cart stands at home now: encoder.cart_zero_counts becomes its count '
                   '(refused before 0.5 s of samples or while the cart moves)')
ZERO_PENDULUM_HANGING = Service(
    'encoder_driver/zero_pendulum_hanging', TRIGGER, 'encoder_driver (~/zero_pendulum_hanging)',
    'the pendulum hangs at rest now: encoder.pendulum_upright_counts becomes its count plus '
    'half a revolution (refused while it swings)')
BRIDGE_LIFECYCLE = Service(
    'rig_bridge/change_state', 'lifecycle_msgs/srv/ChangeState', 'rig_bridge (~/change_state)',
    'configure (open the port, identify and configure the device), activate (arm), '
    'deactivate (disarm), cleanup (close the port), shutdown; with ~/get_state, '
    '~/get_available_states, ~/get_available_transitions and ~/get_transition_graph as every '
    'lifecycle node has them (docs/rig.md)')
SERVICES = (ARM, DISARM, ZERO_CART, ZERO_PENDULUM_HANGING, BRIDGE_LIFECYCLE)
"""The graph's own services, besides the parameter services every node has."""


def resolve(topic: Topic | Service, namespace: str = NAMESPACE) -> str:
    """Absolute topic or service name in ``namespace`` (absolute names stay as they are)."""
    if topic.name.startswith('/'):
        return topic.name
    return f'{namespace.rstrip("/")}/{topic.name}'
