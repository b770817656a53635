"""The streaming analysis against a straightforward whole-array reference, and time bases.

The reference reads every message with rosbags' ``AnyReader`` and its deserialiser (not
this package's decoder), sorts each topic by stamp and computes every figure on whole
arrays, with :func:`cip_ros.core.metrics.compute_metrics` and nearest-rank percentiles
written out here. The streaming route (small batches, so that a run spans many slices)
must agree to 1e-12.
"""

from __future__ import annotations

from dataclasses import asdict
import functools
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from cip_ros.analysis import analyze_run, load_run, RunAnalysis
from cip_ros.analysis.figures import MinMaxDecimator
from cip_ros.analysis.stamp_order import StampMerger, StampOrderError
from cip_ros.bags.errors import BagError
from cip_ros.bags.writer import BagWriter, ros_typestore
from cip_ros.core.metrics import compute_metrics
from cip_ros.graph.topics import LOOP_TOPICS
from cip_ros.testing.synthetic import (
    loop_topic_values,
    LoopSignals,
    serialize_topic,
    WALL_START_NS,
)

RATE_HZ = 500.0
N = 10_000  # 20 s
DOWNSTREAM = ('joint_states', 'state_estimate', 'command', 'stepper/command',
              'stepper/applied_acceleration', 'disturbance', 'ground_truth/state')


def _signals() -> LoopSignals:
    t = np.arange(N) / RATE_HZ
    x = 0.05 * np.exp(-0.1 * t) * np.sin(1.3 * t) + 0.002 * np.sin(40 * t)
    theta = 0.03 * np.exp(-0.3 * t) * np.cos(2.1 * t)
    u = -0.4 * np.sin(0.7 * t) * np.exp(-0.05 * t)
    d = np.where((t > 6.0) & (t < 9.0), 0.05, 0.0)
    return LoopSignals.make(t, x, theta, u, d, estimate_offset_m=0.001)


def _write_scrambled(path: Path, *, storage: str = 'mcap', late_s: float = 0.0,
                     sim_time: bool = False, metadata: dict[str, Any] | None = None,
                     seed: int = 3, with_clock: bool = False) -> None:
    """A loop bag recorded in arrival order, stamps out of order in the file.

    Per-message jitter of up to 30 ms reorders the stamps; some samples are dropped
    everywhere, some on one topic; with ``late_s`` a block of encoder messages arrives
    that much late.
    """
    rng = np.random.default_rng(seed)
    signals = _signals()
    values = loop_topic_values(signals)
    rel = np.rint(signals.time_s * 1e9).astype(np.int64)
    stamps = rel if sim_time else rel + WALL_START_NS
    dropped = set(rng.choice(N, 40, replace=False).tolist())
    records: list[tuple[int, int, str, bytes]] = []
    for i, topic in enumerate(LOOP_TOPICS):
        messages = serialize_topic(values[topic.name], stamps, fast=True)
        latency = (i + 1) * 100_000 + rng.integers(0, 30_000_000, N)
        log = stamps + latency
        if late_s and topic.name == 'encoder/counts':
            log[3000:3200] += int(late_s * 1e9)
        lost = set(rng.choice(N, 15, replace=False).tolist()) if topic.name in (
            'command', 'state_estimate', 'stepper/command') else set()
        for k in range(N):
            if k not in dropped and k not in lost:
                records.append((int(log[k]), len(records), f'/cip/{topic.name}', messages[k]))
    if with_clock:
        store = ros_typestore()
        clock = store.types['rosgraph_msgs/msg/Clock']
        time_type = store.types['builtin_interfaces/msg/Time']
        for k in range(0, N, 50):
            data = store.serialize_cdr(clock(clock=time_type(sec=int(stamps[k] // 10**9),
                                                             nanosec=int(stamps[k] % 10**9))),
                                       'rosgraph_msgs/msg/Clock')
            records.append((int(stamps[k]), len(records), '/clock', bytes(data)))
    records.sort()
    with BagWriter(path, storage=storage, flush_period_s=0.1) as bag:
        bag.set_metadata({'sample_rate_hz': RATE_HZ, **(metadata or {})})
        for topic in LOOP_TOPICS:
            bag.add_topic(f'/cip/{topic.name}', topic.msgtype, 'reliable')
        if with_clock:
            bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for log_ns, _, topic_name, data in records:
            bag.write(topic_name, log_ns, data)


# -- the reference -------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _read_reference(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Every message by rosbags, per topic sorted by (stamp, log time, storage order)."""
    rows: dict[str, list[tuple[int, int, int, float, float]]] = {}
    with AnyReader([path]) as reader:
        for order, (conn, log_ns, raw) in enumerate(reader.messages()):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype == 'rosgraph_msgs/msg/Clock':
                continue
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec  # type: ignore
            if conn.msgtype == 'geometry_msgs/msg/AccelStamped':
                a, b = msg.accel.linear.x, math.nan  # type: ignore[attr-defined]
            else:
                names = list(msg.name)  # type: ignore[attr-defined]
                position = list(msg.position)  # type: ignore[attr-defined]
                a = position[names.index('cart')] if 'cart' in names else math.nan
                b = position[names.index('pendulum')] if 'pendulum' in names else math.nan
            rows.setdefault(conn.topic, []).append((stamp, log_ns, order, a, b))
    out = {}
    for topic, items in rows.items():
        array = np.array(items, dtype=object)
        stamp = np.array([r[0] for r in items], dtype=np.int64)
        log = np.array([r[1] for r in items], dtype=np.int64)
        order = np.lexsort((np.array([r[2] for r in items]), log, stamp))
        out[topic] = {'stamp': stamp[order], 'log': log[order],
                      'a': np.array(array[order, 3], dtype=float),
                      'b': np.array(array[order, 4], dtype=float)}
    return out


def _nearest_rank(values: np.ndarray, q: float) -> float:
    ordered = np.sort(values)
    return float(ordered[max(0, math.ceil(q / 100.0 * ordered.size) - 1)])


def _in(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (t >= lo - 1e-9) & (t <= hi + 1e-9)


def _reference(path: Path, window: tuple[float | None, float | None] = (None, None), *,
               wall: bool = True, log_wall: bool = True) -> dict[str, Any]:
    topics = _read_reference(path)
    origin = min(int(v['stamp'].min()) for v in topics.values()) if wall else 0

    def t_of(name: str) -> np.ndarray:
        return (topics[f'/cip/{name}']['stamp'] - origin) * 1e-9

    state, cmd = topics['/cip/ground_truth/state'], topics['/cip/command']
    t, t_cmd = t_of('ground_truth/state'), t_of('command')
    held = np.searchsorted(t_cmd, t + 1e-9, side='right') - 1
    u = np.where(held >= 0, cmd['a'][np.clip(held, 0, None)], 0.0)
    metrics = compute_metrics(t, state['a'], state['b'], u, start_s=window[0],
                              end_s=window[1])
    lo, hi = metrics.start_s, metrics.end_s
    enc = np.unique(topics['/cip/encoder/counts']['stamp'])
    enc = enc[_in((enc - origin) * 1e-9, lo, hi)]
    gaps = np.diff((enc - origin) * 1e-9)
    period = 1.0 / RATE_HZ
    result: dict[str, Any] = {
        'metrics': asdict(metrics), 'sample_period_s': period,
        'encoder_samples': int(enc.size),
        'dropped_samples': int(np.clip(np.rint(gaps / period) - 1, 0, None).sum()),
        'largest_gap_s': float(gaps.max()),
        'completeness': [{'topic': f'/cip/{name}',
                          'received': int(_in(t_of(name), lo, hi).sum()),
                          'missing': int((~np.isin(enc, topics[f'/cip/{name}']['stamp'])).sum())}
                         for name in DOWNSTREAM],
    }
    whole = int(math.floor(hi - lo + 1e-9))
    inside = t_cmd[(t_cmd >= lo) & (t_cmd < lo + whole)]
    counts = np.bincount(np.floor(inside - lo).astype(np.intp), minlength=whole)[:whole]
    result['command_rate_median_hz'] = _nearest_rank(counts, 50.0)
    result['command_rate_min_hz'] = float(counts.min())
    span = (int(cmd['log'].max()) - int(cmd['log'].min())) * 1e-9
    result['command_rate_wall_hz'] = (cmd['log'].size - 1) / span if log_wall else math.nan
    latency = []
    for topic in LOOP_TOPICS if wall else ():
        series = topics[f'/cip/{topic.name}']
        age_ms = (series['log'] - series['stamp'])[_in(t_of(topic.name), lo, hi)] * 1e-6
        latency.append({'topic': f'/cip/{topic.name}', 'samples': int(age_ms.size),
                        'median_ms': _nearest_rank(age_ms, 50.0),
                        'p99_ms': _nearest_rank(age_ms, 99.0), 'max_ms': float(age_ms.max())})
    result['latency'] = latency
    return result


def _assert_close(got: Any, want: Any, where: str = '') -> None:
    if isinstance(want, dict):
        for key, value in want.items():
            _assert_close(got[key], value, f'{where}.{key}')
    elif isinstance(want, list):
        assert len(got) == len(want), where
        for i, (a, b) in enumerate(zip(got, want, strict=True)):
            _assert_close(a, b, f'{where}[{i}]')
    elif isinstance(want, float) and where.endswith(('median_ms', 'p99_ms')):
        # Latency percentiles come from a histogram (bounded memory): the value rounded
        # down to 1 us below 100 ms, to 1/1024 of itself above.
        assert 0.0 <= want - got < max(1e-3, want / 1024), where
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=1e-12, abs=1e-15, nan_ok=True), where
    else:
        assert got == want, where


def _streamed(path: Path, window: tuple[float | None, float | None] = (None, None),
              **options: Any) -> RunAnalysis:
    return analyze_run(load_run(path, batch_bytes=40_000, **options), window=window)


# -- the comparison ------------------------------------------------------------------------

@pytest.fixture(scope='module')
def scrambled(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('scrambled')
    paths = {'mcap': root / 'mcap', 'sqlite3': root / 'sqlite3', 'late': root / 'late'}
    meta = {'mode': 'realtime', 'time_base': 'wall'}
    _write_scrambled(paths['mcap'], metadata=meta)
    _write_scrambled(paths['sqlite3'], storage='sqlite3', metadata=meta)
    _write_scrambled(paths['late'], late_s=3.0, metadata=meta, seed=4)
    return paths


@pytest.mark.parametrize('key', ['mcap', 'sqlite3'])
@pytest.mark.parametrize('window', [(None, None), (2.5, 14.25), (7.0, None), (None, 3.3)])
def test_streaming_equals_the_whole_array_reference(scrambled: dict[str, Path], key: str,
                                                    window: tuple[float | None, float | None]
                                                    ) -> None:
    path = scrambled[key]
    got = _streamed(path, window)
    assert got.stamps_are_wall_time
    _assert_close(asdict(got), _reference(path, window))
    assert got.end_to_end is not None and got.end_to_end.topic == '/cip/stepper/command'


@pytest.mark.parametrize('key', ['mcap', 'sqlite3'])
def test_the_indices_do_not_depend_on_how_the_bag_is_sliced(scrambled: dict[str, Path],
                                                            key: str) -> None:
    """The same bag read in slices of 20 kB, 40 kB, 333 kB and whole: the same floats.

    A recorder closes its chunks when its timer says, so two recordings of the same
    lock-step run differ in where chunks begin; their indices must not.
    """
    path = scrambled[key]
    runs = [analyze_run(load_run(path, batch_bytes=size)).metrics
            for size in (20_000, 40_000, 333_333, 1 << 30)]
    assert all(m == runs[0] for m in runs[1:]), [m.iae_x for m in runs]


def test_stamps_later_than_the_holdback_are_read_again_in_one_piece(
        scrambled: dict[str, Path], caplog: pytest.LogCaptureFixture) -> None:
    path = scrambled['late']
    with caplog.at_level(logging.WARNING, logger='cip_ros.analysis'):
        got = _streamed(path)
    assert 'reading it again in one piece' in caplog.text
    _assert_close(asdict(got), _reference(path))


def test_the_generic_reader_and_compressed_chunks_give_the_same_analysis(
        scrambled: dict[str, Path]) -> None:
    path = scrambled['mcap']
    reference = _reference(path)
    generic = _streamed(path, reader='anyreader')
    _assert_close(asdict(generic), reference)
    copy = path.with_name('zstd_copy')  # the same messages in the same order, compressed
    with BagWriter(copy, compression='zstd', flush_period_s=0.1) as bag:
        bag.set_metadata({'mode': 'realtime', 'time_base': 'wall', 'sample_rate_hz': RATE_HZ})
        with AnyReader([path]) as reader:
            for conn in reader.connections:
                bag.add_topic(conn.topic, conn.msgtype, 'reliable')
            for conn, log_ns, raw in reader.messages():
                bag.write(conn.topic, log_ns, raw)
    packed = load_run(copy, batch_bytes=40_000)
    assert packed.reader == 'mcap'
    _assert_close(asdict(analyze_run(packed)), reference)


def test_the_merger_releases_in_stamp_order_and_refuses_what_comes_too_late() -> None:
    merger = StampMerger({'a': 0, 'b': 1}, holdback_ns=10, idle_ns=1000)
    merger.add('a', np.array([5, 1, 3]), np.array([100, 101, 102]), np.arange(3),
               np.zeros((3, 0)))
    merger.add('b', np.array([2, 30]), np.array([103, 104]), np.arange(2), np.ones((2, 1)))
    piece = merger.release()  # frontier min(5, 30) - 10: nothing below it yet
    assert piece is not None and piece.frontier_ns == -5
    assert all(s.count == 0 for s in piece.samples.values())
    assert merger.release() is None  # the frontier has not moved
    merger.add('a', np.array([40, 35]), np.array([105, 106]), np.arange(3, 5), np.zeros((2, 0)))
    piece = merger.release()  # frontier min(40, 30) - 10 = 20
    assert piece is not None and piece.frontier_ns == 20
    assert piece.samples['a'].stamp_ns.tolist() == [1, 3, 5]
    assert piece.samples['b'].stamp_ns.tolist() == [2]
    with pytest.raises(StampOrderError):
        merger.add('b', np.array([19]), np.array([107]), np.array([9]), np.ones((1, 1)))
    rest = merger.finish()
    assert rest.samples['a'].stamp_ns.tolist() == [35, 40]
    assert rest.samples['b'].stamp_ns.tolist() == [30]


# -- time bases ----------------------------------------------------------------------------

def test_sim_time_log_times_give_no_latency_and_no_wall_rate(tmp_path: Path) -> None:
    # What the recorder writes in lock-step: stamps and log times on the sim clock,
    # /clock recorded as well.
    path = tmp_path / 'sim'
    _write_scrambled(path, sim_time=True, metadata={'mode': 'lockstep', 'time_base': 'sim'},
                     with_clock=True)
    run = load_run(path, batch_bytes=40_000)
    assert (run.time_base.stamps_wall, run.time_base.log_wall) == (False, False)
    assert run.time_base.source == 'time_base' and run.time_origin_ns == 0
    clock = run.series('/clock')
    assert clock.stamp_ns is not None and clock.count == N // 50
    assert np.array_equal(clock.stamp_ns, clock.log_time_ns)
    got = analyze_run(run)
    assert got.latency == () and got.end_to_end is None and not got.stamps_are_wall_time
    assert math.isnan(got.command_rate_wall_hz)
    _assert_close(asdict(got), _reference(path, wall=False, log_wall=False))


def test_the_time_base_comes_from_metadata_before_the_heuristic(tmp_path: Path) -> None:
    # Wall-clock stamps whose log times look like sim time to the heuristic (a huge
    # log - stamp): the metadata decides, the heuristic only serves bags without it.
    t = np.arange(400) / RATE_HZ
    values = loop_topic_values(LoopSignals.make(t, 0.01, 0.0, 0.1))
    stamps = np.rint(t * 1e9).astype(np.int64) + WALL_START_NS
    for key, meta, wall in (('declared', {'time_base': 'wall'}, True),
                            ('mode', {'mode': 'realtime'}, True),
                            ('lockstep', {'mode': 'lockstep'}, False),
                            ('guessed', {}, False)):
        path = tmp_path / key
        with BagWriter(path) as bag:
            bag.set_metadata(meta)
            for topic in LOOP_TOPICS:
                name = f'/cip/{topic.name}'
                bag.add_topic(name, topic.msgtype)
                for k, data in enumerate(serialize_topic(values[topic.name], stamps,
                                                         fast=True)):
                    bag.write(name, int(stamps[k]) + 5 * 10**9, data)  # 5 s behind
        run = load_run(path)
        assert run.stamps_are_wall_time is wall, key
        assert run.time_base.source == {'declared': 'time_base', 'guessed': 'heuristic'}.get(
            key, 'mode')
        result = analyze_run(run)
        assert (len(result.latency) == 8) is wall
        if wall:
            assert result.latency[0].median_ms == pytest.approx(5000.0)


# -- figures -------------------------------------------------------------------------------

def test_min_max_decimation_keeps_every_bins_extremes() -> None:
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.uniform(1e-4, 2e-3, 200_000))
    y = rng.normal(size=t.size)
    y[123_456] = 25.0  # a spike
    y[7] = np.nan
    decimator = MinMaxDecimator(500)
    for lo in range(0, t.size, 7_919):
        decimator.add(t[lo:lo + 7_919], y[lo:lo + 7_919])
    dt, dy = decimator.points()
    assert dt.size <= 4 * 500 and np.all(np.diff(dt) >= 0)
    assert dy.max() == 25.0 and dy.min() == np.nanmin(y)
    # Against bins computed directly: the final width is a power-of-two multiple of the
    # first one, so every output point is its bin's min or max.
    width = decimator._width
    index = np.floor((t - t[0]) / width).astype(int)
    good = ~np.isnan(y)
    for b in np.unique(index[good])[::37]:
        inside = good & (index == b)
        points = dy[(dt >= t[inside].min()) & (dt <= t[inside].max())]
        assert points.max() == y[inside].max() and points.min() == y[inside].min()
    small = MinMaxDecimator(500)
    small.add(t[:800], y[:800])
    st, sy = small.points()
    assert np.array_equal(st, t[:800][good[:800]])  # short runs are drawn as they are


@pytest.mark.parametrize('compressed', [False, True])
def test_bags_written_by_rosbags_take_the_fast_route(tmp_path: Path, compressed: bool) -> None:
    # rosbags' own MCAP writer keeps schemas and channels inside the chunks and closes
    # with a chunk of definitions only; its zstd mode compresses the chunks.
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    t = np.arange(3000) / RATE_HZ
    values = loop_topic_values(LoopSignals.make(t, 0.02 * np.sin(t), 0.01, -0.2))
    stamps = np.rint(t * 1e9).astype(np.int64) + WALL_START_NS
    path = tmp_path / 'rosbags'
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compressed:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    store = ros_typestore()
    with writer:
        writer.set_custom_data('mode', 'realtime')
        for topic in LOOP_TOPICS:
            conn = writer.add_connection(f'/cip/{topic.name}', topic.msgtype, typestore=store)
            for k, data in enumerate(serialize_topic(values[topic.name], stamps, fast=True)):
                writer.write(conn, int(stamps[k]) + 200_000, data)
    fast, generic = load_run(path, batch_bytes=20_000), load_run(path, reader='anyreader')
    assert fast.reader == 'mcap' and generic.reader == 'anyreader'
    for name in fast.catalogue:
        a, b = fast.series(name), generic.series(name)
        assert a.stamp_ns is not None and b.stamp_ns is not None
        assert np.array_equal(a.stamp_ns, b.stamp_ns) and a.count == 3000
        assert all(np.array_equal(a.fields[k], b.fields[k]) for k in b.fields)
    _assert_close(asdict(analyze_run(fast)), asdict(analyze_run(generic)))


def test_a_stamped_message_too_short_for_its_stamp_is_a_bag_error(tmp_path: Path) -> None:
    for declared in (True, False):
        path = tmp_path / f'short_{declared}'
        with BagWriter(path) as bag:
            if declared:
                bag.set_metadata({'mode': 'realtime'})
            bag.add_topic('/cip/encoder/counts', 'sensor_msgs/msg/JointState')
            for k in range(10):
                bag.write('/cip/encoder/counts', k, b'\x00\x01\x00\x00\x07\x00\x00\x00')
        for reader in ('auto', 'anyreader'):
            with pytest.raises(BagError, match='cannot decode /cip/encoder/counts'):
                # Without a declared time base the heuristic reads the stamps at once.
                load_run(path, reader=reader).series('encoder/counts')
