"""The one seam between ROS messages and core records.

No other module builds or reads loop messages field by field. The nodes move loop
messages as CDR bytes (raw subscriptions, ``publish(bytes)``): the ``*In`` readers and
``*Out`` writers wrap ``cip_ros.graph.wire``, which reads and patches the bytes at the
offsets of each topic's fixed layout, several times cheaper than rclpy's message
objects at 1 kHz on every hop. Readers validate what they receive (joint names, array
lengths, finite values, whole counts) and raise MessageError with the reason, so a
node can reject and count a bad sample. The ``*_to_msg`` builders make the same
messages as objects, for tests, tools and the writers' templates.

Besides the loop messages it builds the /diagnostics array from the nodes' health
reports, reads the simulated pendulum push, and fills std_srvs/Trigger responses.
"""

from __future__ import annotations

from collections.abc import Sequence
import math
import struct

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped, Vector3Stamped
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import Trigger

from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health, HealthReport
from cip_ros.core.records import (
    ControlCommand,
    EncoderCounts,
    JointPositions,
    PlantState,
    StepperCommand,
)
from cip_ros.graph import wire
from cip_ros.graph.topics import (
    CART_ENCODER,
    CART_JOINT,
    PENDULUM_ENCODER,
    PENDULUM_JOINT,
    RAIL_FRAME,
    STEPPER_JOINT,
)

JOINTS = [CART_JOINT, PENDULUM_JOINT]
_DOUBLE_LE = struct.Struct('<d')
_DOUBLE_BE = struct.Struct('>d')
ENCODERS = [CART_ENCODER, PENDULUM_ENCODER]


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time to integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds to builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def stamp_of_cdr(data: bytes) -> int:
    """``header.stamp`` (ns) of a serialised stamped message, without deserialising it."""
    return wire.leading_stamp_ns(data)


# Loop messages as objects (tests, tools and the rare publisher build them) -----------
def _joint_state(stamp: Time, names: list[str], position: Sequence[float],
                 velocity: Sequence[float] = ()) -> JointState:
    msg = JointState(name=names)
    msg.header.stamp = stamp
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    return msg


def counts_to_msg(counts: EncoderCounts, stamp: Time) -> JointState:
    """Raw encoder counts as JointState (position in counts)."""
    return _joint_state(stamp, ENCODERS, counts)


def positions_to_msg(positions: JointPositions, stamp: Time) -> JointState:
    """Measured joint positions (m, rad) as JointState."""
    return _joint_state(stamp, JOINTS, positions)


def state_to_msg(state: PlantState, stamp: Time) -> JointState:
    """Full state as JointState: positions (m, rad) and velocities (m/s, rad/s)."""
    return _joint_state(stamp, JOINTS, (state[0], state[2]), (state[1], state[3]))


def accel_to_msg(acceleration_m_s2: float, stamp: Time) -> AccelStamped:
    """A cart acceleration (m/s^2) as AccelStamped (accel.linear.x, in the rail's frame)."""
    msg = AccelStamped()
    msg.header.frame_id = RAIL_FRAME
    msg.header.stamp = stamp
    msg.accel.linear.x = float(acceleration_m_s2)
    return msg


def stepper_to_msg(command: StepperCommand, stamp: Time) -> JointState:
    """Stepper pulses as JointState: total microsteps, step rate (microsteps/s)."""
    return _joint_state(stamp, [STEPPER_JOINT], (float(command.total_microsteps),),
                        (command.step_rate_hz,))


# Loop messages on the wire (what the nodes publish and read) -------------------------
class CountsIn:
    """Reads raw encoder counts (``encoder/counts``); counts must be whole numbers."""

    def __init__(self) -> None:
        self._wire = wire.LayoutReader(wire.JOINT_STATE, ('position',), 'encoder counts',
                                       tuple(ENCODERS))

    def read(self, data: bytes) -> tuple[int, EncoderCounts]:
        """Stamp (ns) and counts; MessageError for a malformed or impossible message."""
        stamp_ns, (cart, pendulum) = self._wire.read(data)
        if cart != round(cart) or pendulum != round(pendulum):
            raise MessageError(f'encoder counts {[cart, pendulum]} are not whole numbers')
        return stamp_ns, EncoderCounts(int(cart), int(pendulum))


class PositionsIn:
    """Reads measured joint positions (``joint_states``)."""

    def __init__(self) -> None:
        self._wire = wire.LayoutReader(wire.JOINT_STATE, ('position',), 'joint positions',
                                       tuple(JOINTS))

    def read(self, data: bytes) -> tuple[int, JointPositions]:
        """Stamp (ns) and positions (m, rad)."""
        stamp_ns, numbers = self._wire.read(data)
        return stamp_ns, JointPositions(*numbers)


class StateIn:
    """Reads a full state (``state_estimate``, ``ground_truth/state``)."""

    def __init__(self) -> None:
        self._wire = wire.LayoutReader(wire.JOINT_STATE, ('position', 'velocity'), 'state',
                                       tuple(JOINTS))

    def read(self, data: bytes) -> tuple[int, PlantState]:
        """Stamp (ns) and state (m, m/s, rad, rad/s)."""
        stamp_ns, (x, theta, v, omega) = self._wire.read(data)
        return stamp_ns, PlantState(x, v, theta, omega)


class AccelIn:
    """Reads a cart acceleration (``command``, ``stepper/applied_acceleration``)."""

    def __init__(self, what: str = 'acceleration') -> None:
        self._wire = wire.LayoutReader(wire.ACCEL_STAMPED, ('linear',), what)

    def read(self, data: bytes) -> tuple[int, float]:
        """Stamp (ns) and accel.linear.x (m/s^2)."""
        stamp_ns, numbers = self._wire.read(data)
        return stamp_ns, numbers[0]


class StepperIn:
    """Reads stepper pulses (``stepper/command``); the total must be whole microsteps."""

    def __init__(self) -> None:
        self._wire = wire.LayoutReader(wire.JOINT_STATE, ('position', 'velocity'),
                                       'stepper command', (STEPPER_JOINT,))

    def read(self, data: bytes) -> tuple[int, float, int]:
        """Stamp (ns), step rate (microsteps/s) and total microsteps issued."""
        stamp_ns, (total, rate) = self._wire.read(data)
        if total != round(total):
            raise MessageError(f'stepper total {total} is not a whole number of microsteps')
        return stamp_ns, rate, int(total)


_ZERO = Time()


class CountsOut:
    """Serialised ``encoder/counts`` messages."""

    def __init__(self) -> None:
        self._template = wire.Template(serialize_message(counts_to_msg(
            EncoderCounts(0, 0), _ZERO)), wire.JOINT_STATE, ('position',))

    def write(self, counts: EncoderCounts, stamp_ns: int) -> bytes:
        """The message for ``counts`` stamped ``stamp_ns``."""
        return self._template.fill(stamp_ns, counts[0], counts[1])


class PositionsOut:
    """Serialised ``joint_states`` messages."""

    def __init__(self) -> None:
        self._template = wire.Template(serialize_message(positions_to_msg(
            JointPositions(0.0, 0.0), _ZERO)), wire.JOINT_STATE, ('position',))

    def write(self, positions: JointPositions, stamp_ns: int) -> bytes:
        """The message for ``positions`` stamped ``stamp_ns``."""
        return self._template.fill(stamp_ns, positions[0], positions[1])


class StateOut:
    """Serialised full-state messages (``state_estimate``, ``ground_truth/state``)."""

    def __init__(self) -> None:
        self._template = wire.Template(serialize_message(state_to_msg(
            PlantState(0.0, 0.0, 0.0, 0.0), _ZERO)), wire.JOINT_STATE,
            ('position', 'velocity'))

    def write(self, state: PlantState, stamp_ns: int) -> bytes:
        """The message for ``state`` stamped ``stamp_ns``."""
        return self._template.fill(stamp_ns, state[0], state[2], state[1], state[3])


class AccelOut:
    """Serialised cart accelerations (AccelStamped in the rail's frame)."""

    def __init__(self) -> None:
        self._template = wire.Template(serialize_message(accel_to_msg(0.0, _ZERO)),
                                       wire.ACCEL_STAMPED, ('linear',))

    def write(self, acceleration_m_s2: float, stamp_ns: int) -> bytes:
        """The message for ``acceleration_m_s2`` stamped ``stamp_ns``."""
        return self._template.fill(stamp_ns, acceleration_m_s2)


class SurfaceOut:
    """``controller/surface`` messages (Vector3Stamped: the sliding variable, the integral)."""

    def __init__(self) -> None:
        self._msg = Vector3Stamped()
        self._msg.header.frame_id = RAIL_FRAME

    def write(self, command: ControlCommand, stamp_ns: int) -> Vector3Stamped:
        """The message of one controller output, stamped ``stamp_ns`` (reused)."""
        self._msg.header.stamp = ns_to_stamp(stamp_ns)
        self._msg.vector.x = float(command.sliding_variable)
        self._msg.vector.y = float(command.integral_state_m_s)
        return self._msg


class StepperOut:
    """Serialised ``stepper/command`` messages."""

    def __init__(self) -> None:
        self._template = wire.Template(serialize_message(stepper_to_msg(
            StepperCommand(0.0, 0, 0.0, False, False), _ZERO)), wire.JOINT_STATE,
            ('position', 'velocity'))

    def write(self, command: StepperCommand, stamp_ns: int) -> bytes:
        """The message for ``command`` stamped ``stamp_ns``."""
        return self._template.fill(stamp_ns, float(command.total_microsteps),
                                   command.step_rate_hz)


class ClockOut:
    """Serialised ``/clock`` messages."""

    def __init__(self) -> None:
        self._template = wire.StampTemplate(serialize_message(Clock()))

    def write(self, stamp_ns: int) -> bytes:
        """The clock at ``stamp_ns``."""
        return self._template.fill(stamp_ns)


def msg_to_health(msg: DiagnosticArray) -> list[HealthReport]:
    """DiagnosticArray to health reports; an unknown level is a MessageError."""
    reports = []
    for status in msg.status:
        raw = status.level
        level = raw[0] if isinstance(raw, (bytes, bytearray)) else int(raw)
        try:
            health = Health(level)
        except ValueError as err:
            raise MessageError(f'diagnostic status {status.name!r}: level {level} is not one '
                               f'of {[int(h) for h in Health]}') from err
        reports.append(HealthReport(str(status.name), health, str(status.message),
                                    str(status.hardware_id),
                                    tuple((str(kv.key), str(kv.value)) for kv in status.values)))
    return reports


def push_to_msg(rate_change_rad_s: float) -> Float64:
    """A simulated push on the pendulum: the change of theta_dot (rad/s)."""
    return Float64(data=float(rate_change_rad_s))


def msg_to_push(msg: Float64) -> float:
    """Float64 push to the change of theta_dot (rad/s); must be finite."""
    value = float(msg.data)
    if not math.isfinite(value):
        raise MessageError(f'push {value!r} rad/s is not finite')
    return value


def armed_to_msg(armed: bool) -> Bool:
    """The controller's arm state."""
    return Bool(data=bool(armed))


def msg_to_armed(msg: Bool) -> bool:
    """Bool to the controller's arm state."""
    return bool(msg.data)


def push_from_cdr(data: bytes) -> float:
    """A serialised std_msgs/Float64 push (as a raw subscription hands it); must be finite."""
    if len(data) < 12:
        raise MessageError(f'push of {len(data)} bytes is no std_msgs/Float64')
    (value,) = (_DOUBLE_LE if data[1] == 1 else _DOUBLE_BE).unpack_from(data, 4)
    if not math.isfinite(value):
        raise MessageError(f'push {value!r} rad/s is not finite')
    return float(value)


def fill_trigger(response: Trigger.Response, success: bool, message: str) -> Trigger.Response:
    """Fill a std_srvs/Trigger response."""
    response.success = bool(success)
    response.message = message
    return response
