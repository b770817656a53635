"""The one seam between ROS messages and core records.

No other module builds or reads loop messages field by field. Writers take an
optional message to fill in place (a node reuses one per topic: building a message
costs several times more than filling one, at 1 kHz on every hop). Readers validate
what they receive (joint names, array lengths, finite values) and raise
MessageError with the reason, so a node can reject and count a bad sample.

Besides the loop messages it builds the /diagnostics array from the nodes' health
reports, reads the simulated pendulum push, and fills std_srvs/Trigger responses.
"""

from __future__ import annotations

from collections.abc import Sequence
import math
import struct

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import Trigger

from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health, HealthReport
from cip_ros.core.records import EncoderCounts, JointPositions, PlantState, StepperCommand
from cip_ros.topics import (
    CART_ENCODER,
    CART_JOINT,
    PENDULUM_ENCODER,
    PENDULUM_JOINT,
    RAIL_FRAME,
    STEPPER_JOINT,
)

JOINTS = [CART_JOINT, PENDULUM_JOINT]
_STAMP_LE = struct.Struct('<iI')
_STAMP_BE = struct.Struct('>iI')
_DOUBLE_LE = struct.Struct('<d')
_DOUBLE_BE = struct.Struct('>d')
ENCODERS = [CART_ENCODER, PENDULUM_ENCODER]


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time to integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_of_cdr(data: bytes) -> int:
    """``header.stamp`` (ns) of a serialised stamped message, without deserialising it.

    CDR starts with a 4-byte encapsulation header (byte 1 is 1 for little endian), then
    the header's stamp: int32 sec, uint32 nanosec.
    """
    sec, nanosec = _STAMP_LE.unpack_from(data, 4) if data[1] == 1 else \
        _STAMP_BE.unpack_from(data, 4)
    return int(sec) * 1_000_000_000 + int(nanosec)


def joint_state_from_cdr(data: bytes) -> JointState:
    """A serialised JointState (as a raw subscription hands it) as a message."""
    message: JointState = deserialize_message(data, JointState)
    return message


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds to builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def _joint_state(stamp: Time, names: list[str], position: Sequence[float],
                 velocity: Sequence[float] = (), msg: JointState | None = None) -> JointState:
    if msg is None:
        msg = JointState()
        msg.name = names
    msg.header.stamp = stamp
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    return msg


def _values(msg: JointState, names: list[str], field: str, what: str) -> list[float]:
    if list(msg.name) != names:
        raise MessageError(f'{what}: joint names {list(msg.name)} are not {names}')
    values = [float(v) for v in getattr(msg, field)]
    if len(values) != len(names):
        raise MessageError(f'{what}: {field} has {len(values)} entries, needs {len(names)}')
    if not all(math.isfinite(v) for v in values):
        raise MessageError(f'{what}: {field} {values} is not finite')
    return values


def counts_to_msg(counts: EncoderCounts, stamp: Time,
                  msg: JointState | None = None) -> JointState:
    """Raw encoder counts as JointState (position in counts)."""
    return _joint_state(stamp, ENCODERS, counts, msg=msg)


def msg_to_counts(msg: JointState) -> EncoderCounts:
    """JointState of raw counts to EncoderCounts; counts must be whole numbers."""
    values = _values(msg, ENCODERS, 'position', 'encoder counts')
    if any(v != round(v) for v in values):
        raise MessageError(f'encoder counts {values} are not whole numbers')
    return EncoderCounts(int(values[0]), int(values[1]))


def positions_to_msg(positions: JointPositions, stamp: Time,
                     msg: JointState | None = None) -> JointState:
    """Measured joint positions (m, rad) as JointState."""
    return _joint_state(stamp, JOINTS, positions, msg=msg)


def msg_to_positions(msg: JointState) -> JointPositions:
    """JointState of measured positions to JointPositions."""
    return JointPositions(*_values(msg, JOINTS, 'position', 'joint positions'))


def state_to_msg(state: PlantState, stamp: Time, msg: JointState | None = None) -> JointState:
    """Full state as JointState: positions (m, rad) and velocities (m/s, rad/s)."""
    return _joint_state(stamp, JOINTS, (state[0], state[2]), (state[1], state[3]), msg=msg)


def msg_to_state(msg: JointState) -> PlantState:
    """JointState with positions and velocities to PlantState."""
    p = _values(msg, JOINTS, 'position', 'state')
    v = _values(msg, JOINTS, 'velocity', 'state')
    return PlantState(p[0], v[0], p[1], v[1])


def accel_to_msg(acceleration_m_s2: float, stamp: Time,
                 msg: AccelStamped | None = None) -> AccelStamped:
    """A cart acceleration (m/s^2) as AccelStamped (accel.linear.x, in the rail's frame)."""
    if msg is None:
        msg = AccelStamped()
        msg.header.frame_id = RAIL_FRAME
    msg.header.stamp = stamp
    msg.accel.linear.x = float(acceleration_m_s2)
    return msg


def msg_to_accel(msg: AccelStamped) -> float:
    """AccelStamped to the cart acceleration (m/s^2); must be finite."""
    value = float(msg.accel.linear.x)
    if not math.isfinite(value):
        raise MessageError(f'acceleration {value!r} m/s^2 is not finite')
    return value


def stepper_to_msg(command: StepperCommand, stamp: Time,
                   msg: JointState | None = None) -> JointState:
    """Stepper pulses as JointState: total microsteps, step rate (microsteps/s)."""
    return _joint_state(stamp, [STEPPER_JOINT], (float(command.total_microsteps),),
                        (command.step_rate_hz,), msg=msg)


def msg_to_stepper(msg: JointState) -> tuple[float, int]:
    """JointState of stepper pulses to (step rate in Hz, total microsteps)."""
    position = _values(msg, [STEPPER_JOINT], 'position', 'stepper command')
    rate = _values(msg, [STEPPER_JOINT], 'velocity', 'stepper command')
    if position[0] != round(position[0]):
        raise MessageError(f'stepper total {position[0]} is not a whole number of microsteps')
    return rate[0], int(position[0])


def stepper_outputs(command: StepperCommand, disturbance_m_s2: float, stamp: Time,
                    reuse: tuple[AccelStamped, AccelStamped, JointState] | None = None
                    ) -> tuple[AccelStamped, AccelStamped, JointState]:
    """The stepper driver's three outputs for one sample.

    The applied acceleration, the injected disturbance and the pulses, filled into
    ``reuse`` when given.
    """
    applied, injected, pulses = reuse or (None, None, None)
    return (accel_to_msg(command.applied_acceleration_m_s2, stamp, applied),
            accel_to_msg(disturbance_m_s2, stamp, injected),
            stepper_to_msg(command, stamp, pulses))


def health_to_msg(reports: Sequence[HealthReport], stamp: Time) -> DiagnosticArray:
    """Health reports as one diagnostic_msgs/DiagnosticArray (values as strings)."""
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    for report in reports:
        status = DiagnosticStatus(name=report.name, message=report.message,
                                  hardware_id=report.hardware_id)
        status.level = bytes([int(report.level)])
        status.values = [KeyValue(key=k, value=v) for k, v in report.values]
        msg.status.append(status)
    return msg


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
