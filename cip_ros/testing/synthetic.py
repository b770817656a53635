"""Synthetic loop bags with known signals, for tests and benchmarks (ROS-free).

Messages are serialised by rosbags' typestore (``serialize_cdr``), one by one, or, with
``fast=True``, by patching stamps and values into a serialised template with numpy (for
the benchmarks' long runs; the tests check both give the same bytes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cip_ros.bags.writer import BagWriter, MetadataValue, ros_typestore
from cip_ros.graph.topics import (
    APPLIED_ACCELERATION,
    CART_ENCODER,
    CART_JOINT,
    COMMAND,
    DISTURBANCE,
    ENCODER_COUNTS,
    JOINT_POSITIONS,
    LOOP_TOPICS,
    NAMESPACE,
    PENDULUM_ENCODER,
    PENDULUM_JOINT,
    STATE_ESTIMATE,
    STEPPER_COMMAND,
    STEPPER_JOINT,
    TRUE_STATE,
)
from cip_ros.graph.wire import ACCEL_STAMPED, JOINT_STATE, parse_message

WALL_START_NS = 1_700_000_000_000_000_000
"""Default wall-clock start of a synthetic recording (ns since the epoch)."""

CART_COUNTS_PER_M = 80000.0
PENDULUM_COUNTS_PER_RAD = 1024.0 / (2.0 * math.pi)
MICROSTEPS_PER_M = 80000.0


def joint_state_cdr(stamp_ns: int, names: Sequence[str], position: ArrayLike = (),
                    velocity: ArrayLike = (), effort: ArrayLike = (),
                    frame_id: str = '') -> bytes:
    """A ``sensor_msgs/msg/JointState`` serialised by rosbags (CDR little-endian)."""
    store = ros_typestore()
    types = store.types
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=stamp_ns // 1_000_000_000,
                                                  nanosec=stamp_ns % 1_000_000_000),
        frame_id=frame_id)
    msg = types[JOINT_STATE](header=header, name=list(names),
                             position=np.asarray(position, dtype=np.float64),
                             velocity=np.asarray(velocity, dtype=np.float64),
                             effort=np.asarray(effort, dtype=np.float64))
    return bytes(store.serialize_cdr(msg, JOINT_STATE))


def accel_stamped_cdr(stamp_ns: int, linear: ArrayLike = (0.0, 0.0, 0.0),
                      angular: ArrayLike = (0.0, 0.0, 0.0), frame_id: str = '') -> bytes:
    """A ``geometry_msgs/msg/AccelStamped`` serialised by rosbags (CDR little-endian)."""
    linear = np.asarray(linear, dtype=np.float64)
    angular = np.asarray(angular, dtype=np.float64)
    store = ros_typestore()
    types = store.types
    vector = types['geometry_msgs/msg/Vector3']
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=stamp_ns // 1_000_000_000,
                                                  nanosec=stamp_ns % 1_000_000_000),
        frame_id=frame_id)
    msg = types[ACCEL_STAMPED](header=header, accel=types['geometry_msgs/msg/Accel'](
        linear=vector(x=float(linear[0]), y=float(linear[1]), z=float(linear[2])),
        angular=vector(x=float(angular[0]), y=float(angular[1]), z=float(angular[2]))))
    return bytes(store.serialize_cdr(msg, ACCEL_STAMPED))


@dataclass(frozen=True)
class TopicValues:
    """Values of one topic for every sample: ``fields`` maps a field to an (n, k) array."""

    msgtype: str
    names: tuple[str, ...]
    fields: dict[str, NDArray[np.float64]]


def serialize_topic(values: TopicValues, stamps_ns: NDArray[np.int64], *,
                    fast: bool = False) -> list[bytes]:
    """Every sample's message of one topic as CDR bytes.

    ``fast`` patches a template serialised by rosbags instead of serialising each
    message (equal bytes for these fixed layouts, and no Python object per message).
    """
    n = int(stamps_ns.size)
    for field, array in values.fields.items():
        if array.shape[0] != n:
            msg = f'{field} holds {array.shape[0]} samples for {n} stamps'
            raise ValueError(msg)

    def one(k: int) -> bytes:
        stamp = int(stamps_ns[k])
        if values.msgtype == JOINT_STATE:
            return joint_state_cdr(stamp, values.names,
                                   *(values.fields.get(f, np.zeros((n, 0)))[k]
                                     for f in ('position', 'velocity', 'effort')))
        return accel_stamped_cdr(stamp, values.fields['linear'][k],
                                 values.fields.get('angular', np.zeros((n, 3)))[k])

    if not fast or n == 0:
        return [one(k) for k in range(n)]
    template = one(0)
    layout = parse_message(template, values.msgtype)
    rows = np.tile(np.frombuffer(template, dtype=np.uint8), (n, 1))
    sec = (stamps_ns // 1_000_000_000).astype('<i4')
    nsec = (stamps_ns % 1_000_000_000).astype('<u4')
    rows[:, 4:8] = sec.view(np.uint8).reshape(n, 4)
    rows[:, 8:12] = nsec.view(np.uint8).reshape(n, 4)
    for field, (offset, count) in layout.offsets.items():
        source = values.fields.get(field, np.zeros((n, count)))
        data = np.ascontiguousarray(source[:, :count], dtype='<f8')
        rows[:, offset:offset + 8 * count] = data.view(np.uint8).reshape(n, 8 * count)
    return [row.tobytes() for row in rows]


@dataclass(frozen=True)
class LoopSignals:
    """Known signals of a synthetic run, one entry per sample.

    Attributes
    ----------
    time_s : (n,)
        Sample times from the run's start (s).
    cart_position_m, pendulum_angle_rad : (n,)
        True state (``ground_truth/state``).
    command_m_s2 : (n,)
        Controller output u (``command``).
    disturbance_m_s2 : (n,)
        Matched disturbance d_m (``disturbance``); applied = u + d_m.
    estimate_offset_m : float
        ``state_estimate`` cart position = truth + this (to tell the sources apart).
    """

    time_s: NDArray[np.float64]
    cart_position_m: NDArray[np.float64]
    pendulum_angle_rad: NDArray[np.float64]
    command_m_s2: NDArray[np.float64]
    disturbance_m_s2: NDArray[np.float64]
    estimate_offset_m: float = 0.0

    @classmethod
    def make(cls, time_s: ArrayLike, cart_position_m: ArrayLike, pendulum_angle_rad: ArrayLike,
             command_m_s2: ArrayLike, disturbance_m_s2: ArrayLike | None = None,
             estimate_offset_m: float = 0.0) -> LoopSignals:
        """Broadcast scalars to the length of ``time_s``."""
        t = np.asarray(time_s, dtype=np.float64)

        def full(v: ArrayLike) -> NDArray[np.float64]:
            return np.broadcast_to(np.asarray(v, dtype=np.float64), t.shape).copy()

        d = np.zeros_like(t) if disturbance_m_s2 is None else full(disturbance_m_s2)
        return cls(t, full(cart_position_m), full(pendulum_angle_rad), full(command_m_s2), d,
                   float(estimate_offset_m))


def loop_topic_values(signals: LoopSignals) -> dict[str, TopicValues]:
    """What each loop topic carries for ``signals`` (names relative to the namespace)."""
    x, th = signals.cart_position_m, signals.pendulum_angle_rad
    t = signals.time_s
    v = np.gradient(x, t) if t.size > 1 else np.zeros_like(x)
    w = np.gradient(th, t) if t.size > 1 else np.zeros_like(th)
    u, d = signals.command_m_s2, signals.disturbance_m_s2
    zeros = np.zeros_like(t)

    def cols(*arrays: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack(arrays, axis=1)

    joints = (CART_JOINT, PENDULUM_JOINT)
    return {
        ENCODER_COUNTS.name: TopicValues(JOINT_STATE, (CART_ENCODER, PENDULUM_ENCODER), {
            'position': cols(np.rint(x * CART_COUNTS_PER_M),
                             np.rint(th * PENDULUM_COUNTS_PER_RAD))}),
        JOINT_POSITIONS.name: TopicValues(JOINT_STATE, joints, {'position': cols(x, th)}),
        STATE_ESTIMATE.name: TopicValues(JOINT_STATE, joints, {
            'position': cols(x + signals.estimate_offset_m, th), 'velocity': cols(v, w)}),
        COMMAND.name: TopicValues(ACCEL_STAMPED, ('x', 'y', 'z'),
                                  {'linear': cols(u, zeros, zeros)}),
        STEPPER_COMMAND.name: TopicValues(JOINT_STATE, (STEPPER_JOINT,), {
            'position': cols(np.rint(x * MICROSTEPS_PER_M)),
            'velocity': cols(v * MICROSTEPS_PER_M)}),
        APPLIED_ACCELERATION.name: TopicValues(ACCEL_STAMPED, ('x', 'y', 'z'),
                                               {'linear': cols(u + d, zeros, zeros)}),
        DISTURBANCE.name: TopicValues(ACCEL_STAMPED, ('x', 'y', 'z'),
                                      {'linear': cols(d, zeros, zeros)}),
        TRUE_STATE.name: TopicValues(JOINT_STATE, joints, {'position': cols(x, th),
                                                           'velocity': cols(v, w)}),
    }


def default_latency_ms() -> dict[str, float]:
    """Age of each loop topic's message at the recorder: 0.1 ms more per hop."""
    return {topic.name: 0.1 * (i + 1) for i, topic in enumerate(LOOP_TOPICS)}


@dataclass(frozen=True)
class _Recording:
    """Stamps, log times and kept samples of every recorded topic (absolute names)."""

    stamps_ns: NDArray[np.int64]
    log_ns: dict[str, NDArray[np.int64]]
    keep: dict[str, NDArray[np.bool_]]
    values: dict[str, TopicValues]


def _recording(signals: LoopSignals, names: Sequence[str], prefix: str, *, wall_clock: bool,
               start_ns: int, latency_ms: Mapping[str, float] | None, latency_ramp_ms: float,
               sim_speedup: float, drop_samples: Sequence[int],
               drop_messages: Mapping[str, Sequence[int]] | None) -> _Recording:
    values = loop_topic_values(signals)
    n = signals.time_s.size
    rel_ns = np.rint(signals.time_s * 1e9).astype(np.int64)
    stamps = rel_ns + (start_ns if wall_clock else 0)
    log_base = stamps if wall_clock else start_ns + np.rint(rel_ns / sim_speedup).astype(
        np.int64)
    latency = {**default_latency_ms(), **(latency_ms or {})}
    ramp = latency_ramp_ms * (np.arange(n) % 100) / 100.0
    keep = np.ones(n, dtype=bool)
    keep[list(drop_samples)] = False
    log_ns: dict[str, NDArray[np.int64]] = {}
    kept: dict[str, NDArray[np.bool_]] = {}
    for name in names:
        topic_keep = keep.copy()
        topic_keep[list((drop_messages or {}).get(name, ()))] = False
        topic = f'{prefix}/{name}'
        log_ns[topic] = log_base + np.rint((latency.get(name, 0.0) + ramp) * 1e6).astype(
            np.int64)
        kept[topic] = topic_keep
    return _Recording(stamps, log_ns, kept,
                      {f'{prefix}/{name}': values[name] for name in names})


def _window(values: TopicValues, lo: int, hi: int) -> TopicValues:
    return TopicValues(values.msgtype, values.names,
                       {k: v[lo:hi] for k, v in values.fields.items()})


def write_loop_bag(path: str | Path, signals: LoopSignals, *, storage: str = 'mcap',
                   metadata: Mapping[str, MetadataValue] | None = None,
                   wall_clock: bool = True, start_ns: int = WALL_START_NS,
                   latency_ms: Mapping[str, float] | None = None,
                   latency_ramp_ms: float = 0.0, sim_speedup: float = 5.0,
                   drop_samples: Sequence[int] = (),
                   drop_messages: Mapping[str, Sequence[int]] | None = None,
                   topics: Sequence[str] | None = None, namespace: str = NAMESPACE,
                   fast: bool = False, window_samples: int = 20_000,
                   **writer_options: Any) -> dict[str, int]:
    """Record ``signals`` as the graph would, into a new bag at ``path``.

    Messages are serialised ``window_samples`` samples at a time, so hours of samples
    need no more memory than their signals.

    Parameters
    ----------
    wall_clock : bool
        Stamps are wall time from ``start_ns`` (real-time mode); otherwise sim time
        from 0 while log times advance ``sim_speedup`` times slower (lock-step mode).
    latency_ms : mapping, optional
        Log time - stamp per topic (relative name); default :func:`default_latency_ms`.
    latency_ramp_ms : float
        Extra latency ``latency_ramp_ms * (k % 100) / 100`` of sample k.
    drop_samples : sequence of int
        Samples missing from every topic (dropped encoder samples).
    drop_messages : mapping, optional
        Per topic (relative name), samples whose message is missing there only.
    topics : sequence of str, optional
        Relative names of the topics to record (default: all loop topics).
    writer_options
        Passed to :class:`~cip_ros.bags.writer.BagWriter` (``compression``...).

    Returns
    -------
    dict of str to int
        Messages written per absolute topic name.
    """
    names = list(topics) if topics is not None else [t.name for t in LOOP_TOPICS]
    rec = _recording(signals, names, namespace.rstrip('/'), wall_clock=wall_clock,
                     start_ns=start_ns, latency_ms=latency_ms, latency_ramp_ms=latency_ramp_ms,
                     sim_speedup=sim_speedup, drop_samples=drop_samples,
                     drop_messages=drop_messages)
    with BagWriter(path, storage=storage, **writer_options) as bag:
        if metadata:
            bag.set_metadata(metadata)
        for topic, values in rec.values.items():
            bag.add_topic(topic, values.msgtype, 'reliable')
        return _write_samples(bag, rec, window_samples, fast)


def _write_samples(bag: BagWriter, rec: _Recording, window_samples: int,
                   fast: bool) -> dict[str, int]:
    """Every kept sample, sample by sample, topic by topic; messages per topic."""
    counts = dict.fromkeys(rec.values, 0)
    n = rec.stamps_ns.size
    for lo in range(0, n, window_samples):
        hi = min(n, lo + window_samples)
        order = [(topic, serialize_topic(_window(values, lo, hi), rec.stamps_ns[lo:hi],
                                         fast=fast), rec.log_ns[topic], rec.keep[topic])
                 for topic, values in rec.values.items()]
        for k in range(lo, hi):
            for topic, messages, log_ns, keep in order:
                if keep[k]:
                    bag.write(topic, int(log_ns[k]), messages[k - lo])
                    counts[topic] += 1
    return counts
