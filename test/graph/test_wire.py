"""The loop's wire codec against rclpy's own serialiser, and against hostile bytes.

Every reader result is compared with what ``rclpy.serialization.deserialize_message``
makes of the same bytes; every writer's bytes must deserialise to the message the
``*_to_msg`` builder makes (for the DiagnosticArray, one built here field by field) and
be the bytes rosbags' serialiser makes of it: no trailing bytes, padding zeroed.
Malformed input must raise MessageError and nothing else. test/bags/test_bag_readers.py
reads the writers' messages with rosbags, mcap-ros2 and rclpy.
"""

from __future__ import annotations

import math
import random
import struct
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from cip_ros.bags.writer import ros_typestore
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health, HealthReport
from cip_ros.core.records import EncoderCounts, JointPositions, PlantState, StepperCommand
from cip_ros.graph import wire
from cip_ros.ros import conversions as conv

RNG = random.Random(20261215)


def _stamp(ns: int) -> Time:
    return conv.ns_to_stamp(ns)


def _joint_state(names: list[str], position: list[float],
                 velocity: tuple[float, ...] | list[float] = (),
                 stamp_ns: int = 0, frame_id: str = '') -> bytes:
    msg = JointState(name=names, position=position, velocity=list(velocity))
    msg.header.stamp = conv.ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    return bytes(serialize_message(msg))


def _accel(x: float, stamp_ns: int = 0, frame_id: str = 'rail') -> bytes:
    msg = AccelStamped()
    msg.header.stamp = conv.ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.accel.linear.x = x
    msg.accel.angular.z = 7.0
    return bytes(serialize_message(msg))


def _values() -> list[float]:
    return [RNG.uniform(-1e3, 1e3) for _ in range(4)]


def _rosbags_round_trip(data: bytes, msgtype: str) -> bytes:
    store = ros_typestore()
    return bytes(store.serialize_cdr(store.deserialize_cdr(data, msgtype), msgtype))


def test_writers_make_what_rclpy_reads_and_rosbags_makes() -> None:
    for _ in range(50):
        stamp = RNG.randrange(0, 2**31 * 10**9)
        x, v, theta, omega = _values()
        cases = [
            (conv.StateOut().write(PlantState(x, v, theta, omega), stamp),
             conv.state_to_msg(PlantState(x, v, theta, omega), _stamp(stamp)), JointState),
            (conv.PositionsOut().write(JointPositions(x, theta), stamp),
             conv.positions_to_msg(JointPositions(x, theta), _stamp(stamp)), JointState),
            (conv.CountsOut().write(EncoderCounts(int(x), int(v)), stamp),
             conv.counts_to_msg(EncoderCounts(int(x), int(v)), _stamp(stamp)), JointState),
            (conv.AccelOut().write(x, stamp), conv.accel_to_msg(x, _stamp(stamp)), AccelStamped),
            (conv.StepperOut().write(StepperCommand(v, int(x), 0.0, False, False), stamp),
             conv.stepper_to_msg(StepperCommand(v, int(x), 0.0, False, False), _stamp(stamp)),
             JointState),
        ]
        for data, msg, msgtype in cases:
            assert deserialize_message(data, msgtype) == msg
            name = f'{msgtype.__module__.split(".")[0]}/msg/{msgtype.__name__}'
            assert data == wire.canonical_cdr(serialize_message(msg), name)
            assert data == _rosbags_round_trip(data, name)
    clock = conv.ClockOut().write(1_234_567_890_123)
    assert deserialize_message(clock, Clock).clock == conv.ns_to_stamp(1_234_567_890_123)
    assert clock == _rosbags_round_trip(clock, 'rosgraph_msgs/msg/Clock')


def test_canonical_bytes_drop_rclpys_tail_and_zero_the_padding() -> None:
    # position only: rclpy's serialize_message adds 8 bytes (rmw_fastrtps counts the
    # alignment of the empty velocity's and effort's elements) and leaves its buffer's
    # garbage in the padding after frame_id and the names.
    rclpy_bytes = bytearray(_joint_state(['cart', 'pendulum'], [0.25, -0.5], stamp_ns=9))
    rclpy_bytes[17:20] = b'\xaa\xbb\xcc'  # frame_id '' is byte 16: padding to 20
    rclpy_bytes[-3:] = b'\xdd\xee\xff'
    parsed = wire.parse_message(bytes(rclpy_bytes), wire.JOINT_STATE)
    assert (len(rclpy_bytes), parsed.size) == (92, 84)
    assert (17, 20) in parsed.padding
    exact = wire.canonical_cdr(bytes(rclpy_bytes), wire.JOINT_STATE)
    assert len(exact) == 84 and all(exact[a:b] == bytes(b - a) for a, b in parsed.padding)
    assert exact == _rosbags_round_trip(exact, wire.JOINT_STATE)
    assert deserialize_message(exact, JointState) == deserialize_message(bytes(rclpy_bytes),
                                                                          JointState)
    assert conv.PositionsIn().read(exact) == conv.PositionsIn().read(bytes(rclpy_bytes))
    accel = _accel(1.5, 3)
    assert wire.parse_message(accel, wire.ACCEL_STAMPED).padding == ((21, 28),)
    assert wire.canonical_cdr(accel, wire.ACCEL_STAMPED) == _rosbags_round_trip(
        accel, wire.ACCEL_STAMPED)
    with pytest.raises(MessageError, match='not a CDR message'):
        wire.canonical_cdr(b'\x07' + accel[1:], wire.ACCEL_STAMPED)


def test_a_writer_reused_leaves_no_trace_of_the_last_sample() -> None:
    out = conv.StateOut()
    first = out.write(PlantState(1.0, 2.0, 3.0, 4.0), 5)
    out.write(PlantState(9.0, 9.0, 9.0, 9.0), 99)
    assert out.write(PlantState(1.0, 2.0, 3.0, 4.0), 5) == first


def test_readers_read_what_rclpy_reads() -> None:
    state_in, positions_in, counts_in = conv.StateIn(), conv.PositionsIn(), conv.CountsIn()
    accel_in, stepper_in = conv.AccelIn(), conv.StepperIn()
    for _ in range(50):
        stamp = RNG.randrange(0, 2**31 * 10**9)
        x, v, theta, omega = _values()
        data = _joint_state(['cart', 'pendulum'], [x, theta], [v, omega], stamp)
        msg = deserialize_message(data, JointState)
        assert state_in.read(data) == (stamp, PlantState(msg.position[0], msg.velocity[0],
                                                         msg.position[1], msg.velocity[1]))
        data = _joint_state(['cart', 'pendulum'], [x, theta], stamp_ns=stamp)
        assert positions_in.read(data) == (stamp, JointPositions(x, theta))
        data = _joint_state(['cart_encoder', 'pendulum_encoder'], [round(x), round(v)],
                            stamp_ns=stamp)
        assert counts_in.read(data) == (stamp, EncoderCounts(round(x), round(v)))
        assert accel_in.read(_accel(x, stamp)) == (stamp, x)
        data = _joint_state(['cart_stepper'], [float(round(x))], [v], stamp)
        assert stepper_in.read(data) == (stamp, v, round(x))
    # One layout per topic: parsed in full once, then read at the remembered offsets.
    assert state_in._wire.layouts_learned == 1 and accel_in._wire.layouts_learned == 1


def test_a_changed_layout_is_parsed_again_and_read_right() -> None:
    reader = conv.AccelIn()
    assert reader.read(_accel(1.5, 10)) == (10, 1.5)
    assert reader.read(_accel(-2.5, 11, frame_id='a_much_longer_frame_name')) == (11, -2.5)
    assert reader.read(_accel(3.5, 12, frame_id='rail')) == (12, 3.5)
    assert reader._wire.layouts_learned == 3
    # Same length, other names: the structural bytes differ, so the names are checked.
    positions = conv.PositionsIn()
    positions.read(_joint_state(['cart', 'pendulum'], [0.1, 0.2]))
    with pytest.raises(MessageError, match=r"joint names \['cart', 'pendulux'\]"):
        positions.read(_joint_state(['cart', 'pendulux'], [0.1, 0.2]))
    assert positions.read(_joint_state(['cart', 'pendulum'], [0.3, 0.4], stamp_ns=3)) == \
        (3, JointPositions(0.3, 0.4))


def test_garbage_in_padding_keeps_the_fast_path() -> None:
    data = bytearray(_joint_state(['cart', 'pendulum'], [0.1, 0.2], [0.3, 0.4], 77))
    reader = conv.StateIn()
    reader.read(bytes(data))
    data[17:20] = b'\xaa\xbb\xcc'  # after frame_id '' (1 byte at 16): alignment padding
    assert reader.read(bytes(data)) == (77, PlantState(0.1, 0.3, 0.2, 0.4))
    assert reader._wire.layouts_learned == 1


def test_big_endian_messages_are_read() -> None:
    stamp_ns = 3 * 10**9 + 5
    body = struct.pack('>iI', 3, 5) + struct.pack('>I', 5) + b'rail\x00' + b'\x00' * 7
    body += struct.pack('>6d', 2.25, 0, 0, 0, 0, 0)
    assert conv.AccelIn().read(b'\x00\x00\x00\x00' + body) == (stamp_ns, 2.25)


@pytest.mark.parametrize('reader, data, reason', [
    (conv.StateIn(), _joint_state(['cart', 'pendulum'], [0.1, 0.2]), 'velocity has 0 entries'),
    (conv.StateIn(), _joint_state(['cart', 'pendulum'], [0.1, math.nan], [0.0, 0.0]),
     'not finite'),
    (conv.PositionsIn(), _joint_state(['cart'], [0.1]), 'joint names'),
    (conv.CountsIn(), _joint_state(['cart_encoder', 'pendulum_encoder'], [1.5, 2.0]),
     'not whole numbers'),
    (conv.StepperIn(), _joint_state(['cart_stepper'], [1.5], [0.0]), 'not a whole number'),
    (conv.AccelIn(), _accel(math.inf), 'not finite'),
    (conv.AccelIn(), _joint_state(['cart', 'pendulum'], [0.0, 0.0]), 'bytes after the content'),
    (conv.AccelIn(), b'\x07\x07\x00\x00' + bytes(60), 'not a CDR message'),
    (conv.StateIn(), _joint_state(['cart', 'pendulum'], [0.1, 0.2], [0.0, 0.0])[:-20],
     'ends inside a field'),
])
def test_malformed_inputs_are_message_errors(reader: object, data: bytes, reason: str) -> None:
    with pytest.raises(MessageError, match=reason):
        reader.read(data)  # type: ignore[attr-defined]


def test_random_bytes_and_truncations_raise_only_message_errors() -> None:
    good = _joint_state(['cart', 'pendulum'], [0.1, 0.2], [0.3, 0.4], 5)
    readers: list[Any] = [conv.StateIn(), conv.PositionsIn(), conv.AccelIn(),
                          conv.StepperIn(), conv.CountsIn()]
    samples = [good[:n] for n in range(len(good))]
    samples += [bytes(RNG.getrandbits(8) for _ in range(RNG.randrange(0, 200)))
                for _ in range(300)]
    for _ in range(300):  # a good message with one byte changed
        changed = bytearray(good)
        changed[RNG.randrange(len(good))] = RNG.getrandbits(8)
        samples.append(bytes(changed))
    remembering = conv.StateIn()  # holds the good layout: the bad bytes meet the fast path
    for data in samples:
        remembering.read(good)
        for reader in (remembering, *readers):
            try:
                reader.read(data)
            except MessageError:
                pass


def test_stamps_of_raw_messages() -> None:
    assert conv.stamp_of_cdr(_accel(0.0, 12_345_678_901)) == 12_345_678_901
    with pytest.raises(MessageError, match='not a stamped CDR message'):
        conv.stamp_of_cdr(b'\x00\x01\x00\x00\x01')
    with pytest.raises(ValueError, match='no reader'):
        wire.LayoutReader('std_msgs/msg/Float64', ('data',), 'x')


def _diagnostic_array(reports: list[HealthReport], stamp_ns: int) -> DiagnosticArray:
    """The reports built as rclpy message objects, field by field."""
    msg = DiagnosticArray()
    msg.header.stamp = conv.ns_to_stamp(stamp_ns)
    for report in reports:
        status = DiagnosticStatus(name=report.name, message=report.message,
                                  hardware_id=report.hardware_id,
                                  level=bytes([int(report.level)]))
        status.values = [KeyValue(key=k, value=v) for k, v in report.values]
        msg.status.append(status)
    return msg


def _rosbags_diagnostic_array(reports: list[HealthReport], stamp_ns: int) -> bytes:
    """The reports serialised by rosbags (which zeroes its padding bytes)."""
    store = ros_typestore()
    t = store.types
    msg = t['diagnostic_msgs/msg/DiagnosticArray'](
        header=t['std_msgs/msg/Header'](stamp=t['builtin_interfaces/msg/Time'](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=''),
        status=[t['diagnostic_msgs/msg/DiagnosticStatus'](
            level=int(r.level), name=r.name, message=r.message, hardware_id=r.hardware_id,
            values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in r.values])
            for r in reports])
    return bytes(store.serialize_cdr(msg, 'diagnostic_msgs/msg/DiagnosticArray'))


def test_diagnostic_arrays_deserialise_to_what_the_message_builder_makes() -> None:
    values = tuple((f'key_{i}' + 'x' * (i % 5), 'v' * (i % 4)) for i in range(23))
    reports = [HealthReport('rig_bridge: device', Health.WARN, 'active, ±0.1 mm', 'dev 1',
                            values),
               HealthReport('c: balance', Health.OK, '', '', ()),
               HealthReport('odd', Health.STALE, 'abc', 'de', (('', ''), ('k', 'vvv')))]
    for count in range(len(reports) + 1):
        for stamp_ns in (0, 1_234_567_891_234):
            data = wire.diagnostic_array_cdr(stamp_ns, reports[:count])
            got = deserialize_message(data, DiagnosticArray)
            assert got == _diagnostic_array(reports[:count], stamp_ns)
            assert len(data) == len(serialize_message(got))  # no trailing bytes
            assert data == _rosbags_diagnostic_array(reports[:count], stamp_ns)
