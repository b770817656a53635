"""Every message the graph publishes and records reads with rosbags, mcap-ros2 and rclpy.

Three independent CDR readers: rosbags' ``AnyReader.deserialize`` (rejects more than 3
bytes after the content), ``mcap_ros2``'s decoder for the bag's own ``ros2msg`` schema,
and ``rclpy.serialization.deserialize_message`` (Fast-CDR). Each must accept every
message and decode the same values, and rosbags' ``serialize_cdr`` must give back the
very bytes: the writers leave no trailing bytes and zero their padding (docs/bags.md,
"Message bytes").
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator
import importlib
from pathlib import Path
import subprocess
import sys
import time
from typing import Any

from graph_tools import private_domain_id, ros_context, ros_env
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.serde import SerdeError
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64, Int64

from cip_ros.bags.writer import BagWriter, ros_typestore
from cip_ros.core.health import Health, HealthReport
from cip_ros.core.records import EncoderCounts, JointPositions, PlantState, StepperCommand
from cip_ros.graph import wire
from cip_ros.graph.topics import (
    ARMED,
    CART_ENCODER,
    CART_JOINT,
    DIAGNOSTIC_ARRAY,
    JOINT_STATE,
    LOOP_TOPICS,
    NAMESPACE,
    PENDULUM_ENCODER,
    PENDULUM_JOINT,
    PUSH,
    RECORDER_PROGRESS,
    resolve,
    STEPPER_JOINT,
)
from cip_ros.ros import conversions as conv
from cip_ros.ros.qos import INPUT_QOS, LATCHED_QOS

STORE = ros_typestore()
STAMP_NS = 1_234_567_891_234


def _ros_class(msgtype: str) -> Any:
    package, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), name)


def _mcap_decoder(msgtype: str) -> Callable[[bytes], Any]:
    text, _ = STORE.generate_msgdef(msgtype, ros_version=2)
    schema = Schema(id=1, name=msgtype, encoding='ros2msg', data=str(text).encode())
    decoder = DecoderFactory().decoder_for('cdr', schema)
    assert decoder is not None
    return decoder


def _plain(value: Any, shape: Any) -> Any:
    """``value`` (any reader's message) as nested tuples, following rosbags' ``shape``."""
    if hasattr(shape, '__msgtype__'):  # a rosbags message: its fields, not its constants
        return tuple(_plain(getattr(value, name), getattr(shape, name))
                     for name, _ in STORE.fielddefs[shape.__msgtype__][1])
    if isinstance(shape, (list, np.ndarray)):
        return len(value), tuple(_plain(v, s) for v, s in zip(value, shape, strict=False))
    if isinstance(value, bytes) and len(value) == 1:  # rclpy's ``byte`` (diagnostic level)
        return value[0]
    return value.item() if isinstance(value, np.generic) else value


def _problems(msgtype: str, data: bytes,
              mcap_decode: Callable[[bytes], Any] | None = None) -> list[str]:
    """What goes wrong when the three readers read ``data``, and in the round trip."""
    problems = []
    try:
        ours = STORE.deserialize_cdr(data, msgtype)
    except Exception as err:  # noqa: BLE001 - any failure is a finding
        return [f'rosbags rejects it: {err}']
    want = _plain(ours, ours)
    decode = mcap_decode or _mcap_decoder(msgtype)
    for reader, read in (('mcap_ros2', decode),
                         ('rclpy', lambda b: deserialize_message(b, _ros_class(msgtype)))):
        try:
            got = _plain(read(data), ours)
        except Exception as err:  # noqa: BLE001
            problems.append(f'{reader} rejects it: {err}')
            continue
        if got != want:
            problems.append(f'{reader} reads {got}, rosbags {want}')
    again = bytes(STORE.serialize_cdr(ours, msgtype))
    if again != data:
        problems.append(f'rosbags serialises it into {len(again)} bytes, not the same '
                        f'{len(data)}')
    return problems


# The graph's writers, one message each ----------------------------------------------
def _reports() -> list[HealthReport]:
    return [HealthReport('plant_sim: loop', Health.WARN, 'late ±1 ms', 'sim',
                         (('rate_hz', '999.5'), ('k', ''))),
            HealthReport('c: x', Health.OK, '', '', ())]


WRITERS: dict[str, tuple[str, Callable[[], bytes]]] = {
    'encoder/counts': (JOINT_STATE, lambda: conv.CountsOut().write(
        EncoderCounts(12_345, -678), STAMP_NS)),
    'joint_states': (JOINT_STATE, lambda: conv.PositionsOut().write(
        JointPositions(0.125, -0.5), STAMP_NS)),
    'state_estimate': (JOINT_STATE, lambda: conv.StateOut().write(
        PlantState(0.1, -0.2, 0.03, 0.4), STAMP_NS)),
    'ground_truth/state': (JOINT_STATE, lambda: conv.StateOut().write(
        PlantState(-0.1, 0.2, -0.03, -0.4), STAMP_NS)),
    'stepper/command': (JOINT_STATE, lambda: conv.StepperOut().write(
        StepperCommand(1600.0, -2_500, 0.0, False, False), STAMP_NS)),
    'command': ('geometry_msgs/msg/AccelStamped', lambda: conv.AccelOut().write(
        -1.25, STAMP_NS)),
    '/clock': ('rosgraph_msgs/msg/Clock', lambda: conv.ClockOut().write(STAMP_NS)),
    '/diagnostics': (DIAGNOSTIC_ARRAY, lambda: wire.diagnostic_array_cdr(STAMP_NS, _reports())),
    '/diagnostics (empty)': (DIAGNOSTIC_ARRAY, lambda: wire.diagnostic_array_cdr(STAMP_NS, [])),
}


@pytest.mark.parametrize('topic', list(WRITERS))
def test_each_writer_round_trips_through_every_reader(topic: str) -> None:
    msgtype, write = WRITERS[topic]
    data = write()
    assert _problems(msgtype, data) == []
    assert len(data) % 4 == 0  # every one ends on a 4-byte count or an 8-byte value


@pytest.mark.parametrize('msg', [Int64(data=-1), Int64(data=2**62 + 3), Bool(data=True),
                                 Bool(data=False), Float64(data=-0.375)],
                         ids=lambda m: f'{type(m).__name__}({m.data})')
def test_typed_messages_serialised_by_rclpy_round_trip(msg: Any) -> None:
    msgtype = f'std_msgs/msg/{type(msg).__name__}'
    data = bytes(serialize_message(msg))
    exact = bytes(STORE.serialize_cdr(STORE.deserialize_cdr(data, msgtype), msgtype))
    # rmw_fastrtps rounds a plain type's serialised size up to 4 bytes: a Bool is its
    # one octet and 3 bytes of final padding, which every reader ignores.
    assert data[:len(exact)] == exact and len(data) - len(exact) == (-len(exact)) % 4
    assert _problems(msgtype, exact) == []
    tail = [] if data == exact else [f'rosbags serialises it into {len(exact)} bytes, not '
                                     f'the same {len(data)}']
    assert _problems(msgtype, data) == tail


def _keeper(got: dict[str, bytes], name: str, cls: Any, msg: Any) -> Callable[[bytes], None]:
    """Keep the first message equal to ``msg`` (another graph may share the domain)."""
    def keep(data: bytes) -> None:
        if name not in got and deserialize_message(data, cls) == msg:
            got[name] = bytes(data)
    return keep


def test_typed_topics_as_the_wire_carries_them() -> None:
    """controller/armed, recorder/progress and push: typed publishers, raw subscribers."""
    cases = [(ARMED, Bool, Bool(data=True), LATCHED_QOS),
             (RECORDER_PROGRESS, Int64, Int64(data=1_999_000_000), LATCHED_QOS),
             (PUSH, Float64, Float64(data=0.25), INPUT_QOS)]
    got: dict[str, bytes] = {}
    with ros_context(private_domain_id()) as context:
        node = Node('bag_readers_probe', namespace=NAMESPACE, context=context)
        publishers = []
        for topic, cls, msg, qos in cases:
            node.create_subscription(cls, topic.name, _keeper(got, topic.name, cls, msg), qos,
                                     raw=True)
            publishers.append(node.create_publisher(cls, topic.name, qos))
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 20.0
        while len(got) < len(cases) and time.monotonic() < deadline:
            for publisher, (_, _, msg, _) in zip(publishers, cases, strict=True):
                publisher.publish(msg)
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        node.destroy_node()
    for topic, cls, _, _ in cases:
        data = got[topic.name]
        assert _problems(f'std_msgs/msg/{cls.__name__}', data) == [], topic.name


# Every combination of empty and filled JointState sequences -------------------------
NAME_SETS = [[CART_ENCODER, PENDULUM_ENCODER], [CART_JOINT, PENDULUM_JOINT], [STEPPER_JOINT],
             ['a']]


def _joint_state(names: list[str], counts: tuple[int, int, int]) -> JointState:
    p, v, e = counts
    msg = JointState(name=names, position=[0.5 + k for k in range(p)],
                     velocity=[-1.5 - k for k in range(v)], effort=[2.5 * k for k in range(e)])
    msg.header.stamp = conv.ns_to_stamp(STAMP_NS)
    return msg


def _rclpy_tail(names: list[str], counts: tuple[int, ...]) -> int:
    """Bytes rclpy's ``serialize_message`` adds after the content (see docs/bags.md).

    rmw_fastrtps' ``rmw_serialize`` returns as many bytes as rosidl_typesupport_fastrtps'
    ``get_serialized_size`` estimates, and that adds the 8-byte alignment of a float64
    sequence's elements even when there are none; Fast-CDR writes no such padding.
    Offsets count from the end of the encapsulation header.
    """
    content = 8 + 4 + 1  # stamp, frame_id '' (length, NUL)
    content += -content % 4 + 4  # name count
    for name in names:
        content += -content % 4 + 4 + len(name) + 1
    estimate = content
    for count in counts:
        content += -content % 4 + 4
        estimate += -estimate % 4 + 4
        content += (-content % 8 if count else 0) + 8 * count
        estimate += -estimate % 8 + 8 * count
    return estimate - content


def _rosbags_joint_state(msg: JointState) -> bytes:
    types = STORE.types
    header = types['std_msgs/msg/Header'](stamp=types['builtin_interfaces/msg/Time'](
        sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec), frame_id='')
    return bytes(STORE.serialize_cdr(types[JOINT_STATE](
        header=header, name=list(msg.name), position=np.array(msg.position, dtype=float),
        velocity=np.array(msg.velocity, dtype=float),
        effort=np.array(msg.effort, dtype=float)), JOINT_STATE))


def _rosbags_accepts(data: bytes) -> bool:
    try:
        STORE.deserialize_cdr(data, JOINT_STATE)
    except SerdeError as err:
        assert 'size mismatch' in str(err)
        return False
    return True


@pytest.mark.parametrize('names', NAME_SETS, ids=lambda n: '+'.join(n))
def test_joint_states_of_every_sequence_combination(names: list[str]) -> None:
    decode = _mcap_decoder(JOINT_STATE)
    for counts in np.ndindex(3, 3, 3):
        msg = _joint_state(names, counts)
        data = bytes(serialize_message(msg))
        exact = wire.canonical_cdr(data, JOINT_STATE)
        # rclpy's bytes are rosbags' (XCDR1's) with garbage in the padding and a tail.
        assert exact == _rosbags_joint_state(msg), counts
        assert len(data) - len(exact) == _rclpy_tail(names, counts), counts
        assert deserialize_message(exact, JointState) == msg
        # rosbags takes at most 3 bytes after the content (XCDR's final padding).
        assert _rosbags_accepts(data) == (_rclpy_tail(names, counts) <= 3), counts
        assert _problems(JOINT_STATE, exact, decode) == [], counts


# A bag the graph records --------------------------------------------------------------
@pytest.fixture(scope='module')
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s lock-step run of the composed graph with its recorder: the bag folder."""
    bag = tmp_path_factory.mktemp('graph') / 'bag'
    result = subprocess.run(
        [str(Path(sys.executable).parent / 'sim_graph'), '--record', '--ros-args',
         '-p', 'mode:=lockstep', '-p', 'sim.duration_s:=2.0', '-p', f'recorder.bag_path:={bag}'],
        env=ros_env(private_domain_id()), capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout + result.stderr
    return bag


def _mcap_messages(bag: Path) -> Iterator[tuple[str, str, int, bytes, Any]]:
    """(topic, type, log time, bytes, mcap_ros2's message or the error) of the MCAP file."""
    decoders = DecoderFactory()
    with next(bag.glob('*.mcap')).open('rb') as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            assert schema is not None
            decode = decoders.decoder_for(channel.message_encoding, schema)
            assert decode is not None
            try:
                decoded: Any = decode(message.data)
            except Exception as err:  # noqa: BLE001
                decoded = err
            yield channel.topic, schema.name, message.log_time, bytes(message.data), decoded


def test_every_recorded_message_reads_with_all_three_readers(recorded: Path) -> None:
    by_mcap = {(t, log, data): decoded for t, _, log, data, decoded in _mcap_messages(recorded)}
    problems: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    with AnyReader([recorded]) as reader:
        for conn, log, raw in reader.messages():
            data, msgtype = bytes(raw), conn.msgtype
            counts[conn.topic] += 1
            try:
                ours = reader.deserialize(data, msgtype)
            except Exception as err:  # noqa: BLE001
                problems[f'{conn.topic}: rosbags rejects it: {err}'] += 1
                continue
            want = _plain(ours, ours)
            mcap_msg = by_mcap[(conn.topic, log, data)]
            for name, got in (('mcap_ros2', mcap_msg),
                              ('rclpy', _or_error(deserialize_message, data, msgtype))):
                if isinstance(got, Exception):
                    problems[f'{conn.topic}: {name} rejects it: {got}'] += 1
                elif _plain(got, ours) != want:
                    problems[f'{conn.topic}: {name} reads other values'] += 1
            if bytes(reader.typestore.serialize_cdr(ours, msgtype)) != data:
                problems[f'{conn.topic}: other bytes after the round trip through rosbags'] += 1
    assert dict(problems) == {}
    assert sum(counts.values()) == len(by_mcap)
    for topic in LOOP_TOPICS:
        assert counts[resolve(topic)] >= 2001, topic.name
    assert counts['/clock'] > 0 and counts['/diagnostics'] > 0


def _or_error(deserialize: Callable[[bytes, Any], Any], data: bytes, msgtype: str) -> Any:
    try:
        return deserialize(data, _ros_class(msgtype))
    except Exception as err:  # noqa: BLE001
        return err


# Bags of rclpy's serialize_message bytes (docs/bags.md, "Older bags") ---------------
def test_the_documented_workaround_reads_older_bags(tmp_path: Path) -> None:
    """docs/bags.md: cut rclpy's tail off before rosbags' ``deserialize``."""
    state = PlantState(0.1, -0.2, 0.03, 0.4)
    old = {  # the graph's JointState topics as rclpy's serialize_message makes them
        '/cip/encoder/counts': conv.counts_to_msg(EncoderCounts(5, -6), conv.ns_to_stamp(7)),
        '/cip/joint_states': conv.positions_to_msg(JointPositions(0.1, 0.2), conv.ns_to_stamp(7)),
        '/cip/state_estimate': conv.state_to_msg(state, conv.ns_to_stamp(7)),
        '/cip/ground_truth/state': conv.state_to_msg(state, conv.ns_to_stamp(7)),
        '/cip/stepper/command': conv.stepper_to_msg(StepperCommand(9.0, 3, 0.0, False, False),
                                                    conv.ns_to_stamp(7)),
    }
    with BagWriter(tmp_path / 'old') as bag:
        for topic, msg in old.items():
            bag.add_topic(topic, JOINT_STATE)
            bag.write(topic, 7, bytes(serialize_message(msg)))
    read = {}
    with AnyReader([tmp_path / 'old']) as reader:
        for conn, _, raw in reader.messages():
            with pytest.raises(Exception, match='CDR message size mismatch'):
                reader.deserialize(raw, conn.msgtype)
            # The workaround, as docs/bags.md gives it:
            if conn.msgtype in wire.DECODABLE_TYPES:
                raw = wire.canonical_cdr(raw, conn.msgtype)
            read[conn.topic] = reader.deserialize(raw, conn.msgtype)
    for topic, msg in old.items():
        assert list(read[topic].position) == list(msg.position)  # type: ignore[attr-defined]
        assert list(read[topic].velocity) == list(msg.velocity)  # type: ignore[attr-defined]
        assert list(read[topic].name) == list(msg.name)  # type: ignore[attr-defined]



def test_every_series_of_the_plot_layouts_is_in_a_recorded_bag(recorded: Path) -> None:
    """Each series of both layouts is a declared topic with its field in a real run.

    The field, the joint of a JointState, the status and key of a /diagnostics value.
    """
    from cip_ros.graph.interfaces import publishers_of
    from cip_ros.graph.layouts import PLOTS

    found: dict[str, set[str]] = {}
    with AnyReader([recorded]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            fields = found.setdefault(conn.topic, set())
            if conn.msgtype == 'sensor_msgs/msg/JointState':
                fields |= {f'{n}/{f}' for f in ('position', 'velocity')
                           for n, _ in zip(msg.name, getattr(msg, f), strict=False)}
            elif conn.msgtype == 'diagnostic_msgs/msg/DiagnosticArray':
                fields |= {f'{s.name}/{kv.key}' for s in msg.status for kv in s.values}
            else:
                for part in ('accel.linear.x', 'vector.x'):
                    value = msg
                    try:
                        for name in part.split('.'):
                            value = getattr(value, name)
                    except AttributeError:
                        continue
                    fields.add(part)
    for plot in PLOTS:
        for series in plot.series:
            assert publishers_of(series.topic), series
            key = (f'{series.joint}/{series.field}' if series.joint else
                   f'{series.status}/{series.field}' if series.status else series.field)
            assert key in found.get(resolve(series.topic), set()), (plot.title, series)
