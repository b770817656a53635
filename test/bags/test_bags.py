"""BagWriter and repair: read-back by rosbags and by mcap, durability under SIGKILL."""

from __future__ import annotations

from pathlib import Path
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from typing import Any

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader
import yaml

from cip_ros.analysis import load_run
from cip_ros.bags.errors import BagError
from cip_ros.bags.repair import repair_bag
from cip_ros.bags.writer import BagWriter, MetadataValue, qos_profile_yaml, ros_typestore
from cip_ros.testing.synthetic import accel_stamped_cdr, joint_state_cdr
from cip_ros.tools import repair

ROOT = Path(__file__).resolve().parents[2]
JS = 'sensor_msgs/msg/JointState'
AS = 'geometry_msgs/msg/AccelStamped'


def _messages(n: int) -> list[tuple[str, str, int, bytes]]:
    """Samples of three topics: (topic, type, log time ns, CDR bytes)."""
    out = []
    for k in range(n):
        stamp = 1_000_000 * k
        log = 1_700_000_000_000_000_000 + stamp + 300_000
        out.append(('/cip/joint_states', JS, log,
                    joint_state_cdr(stamp, ['cart', 'pendulum'], [0.001 * k, -0.002 * k])))
        out.append(('/cip/state_estimate', JS, log + 1000,
                    joint_state_cdr(stamp, ['cart', 'pendulum'], [0.001 * k, 0.5],
                                    [0.1, -0.1 * k], frame_id='base')))
        out.append(('/cip/command', AS, log + 2000, accel_stamped_cdr(stamp, (0.01 * k, 0, 0))))
    return out


def _write(path: Path, messages: list[tuple[str, str, int, bytes]], **options: object) -> None:
    with BagWriter(path, **options) as bag:  # type: ignore[arg-type]
        for topic, msgtype in dict.fromkeys((m[0], m[1]) for m in messages):
            bag.add_topic(topic, msgtype, 'reliable')
        for topic, _, log, data in messages:
            bag.write(topic, log, data)


def _read_rosbags(path: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_every_message_reads_back_with_rosbags(tmp_path: Path, storage: str) -> None:
    messages = _messages(700)
    _write(tmp_path / 'bag', messages, storage=storage)
    got = _read_rosbags(tmp_path / 'bag')
    assert len(got) == len(messages) == 2100
    assert sorted(got) == sorted((m[0], m[2], m[3]) for m in messages)
    with AnyReader([tmp_path / 'bag']) as reader:
        counts = {topic: info.msgcount for topic, info in reader.topics.items()}
        conn = next(c for c in reader.connections if c.topic == '/cip/command')
        msg = reader.deserialize(next(r for c, _, r in reader.messages([conn])), AS)
    assert counts == {'/cip/joint_states': 700, '/cip/state_estimate': 700, '/cip/command': 700}
    assert msg.accel.linear.x == 0.0  # type: ignore[attr-defined]
    suffix = '.mcap' if storage == 'mcap' else '.db3'
    # rosbag2's SequentialWriter names the first file <folder name>_0.<extension>.
    assert [p.name for p in (tmp_path / 'bag').iterdir() if p.suffix in ('.mcap', '.db3')] \
        == [f'bag_0{suffix}']


def test_mcap_reads_back_with_the_independent_mcap_reader(tmp_path: Path) -> None:
    messages = _messages(400)
    _write(tmp_path / 'bag', messages)
    store = ros_typestore()
    expected = {(m[0], m[2]): store.deserialize_cdr(m[3], m[1]) for m in messages}
    seen = 0
    with (tmp_path / 'bag' / 'bag_0.mcap').open('rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(messages)
        for _, channel, message, decoded in reader.iter_decoded_messages():
            want = expected[(channel.topic, message.log_time)]
            if channel.topic == '/cip/command':
                assert decoded.accel.linear.x == want.accel.linear.x  # type: ignore[attr-defined]
            else:
                assert list(decoded.position) == list(want.position)  # type: ignore[attr-defined]
                assert list(decoded.name) == list(want.name)  # type: ignore[attr-defined]
                assert decoded.header.stamp.nanosec == \
                    want.header.stamp.nanosec  # type: ignore[attr-defined]
            seen += 1
    assert seen == len(messages)


def test_metadata_round_trips_through_custom_data_and_sidecar(tmp_path: Path) -> None:
    meta: dict[str, MetadataValue] = {
        'controller_type': 'smc', 'alpha': 0.7, 'scenario': 'stabilization', 'mode': 'lockstep',
        'sample_rate_hz': 1000, 'lock_step': True, 'note': None}
    with BagWriter(tmp_path / 'bag') as bag:
        bag.set_metadata(meta)
        bag.add_topic('/cip/command', AS)
        bag.write('/cip/command', 5, accel_stamped_cdr(0))
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    custom = info['rosbag2_bagfile_information']['custom_data']
    assert custom == {'controller_type': 'smc', 'alpha': '0.7', 'scenario': 'stabilization',
                      'mode': 'lockstep', 'sample_rate_hz': '1000', 'lock_step': 'true',
                      'note': 'null'}
    assert yaml.safe_load((tmp_path / 'bag' / 'run.yaml').read_text())['custom_data'] == meta
    assert load_run(tmp_path / 'bag').metadata == meta
    (tmp_path / 'bag' / 'run.yaml').unlink()  # custom_data alone restores the types
    assert load_run(tmp_path / 'bag').metadata == meta


def test_offered_qos_is_recorded(tmp_path: Path) -> None:
    with BagWriter(tmp_path / 'bag', storage='sqlite3') as bag:
        bag.add_topic('/cip/encoder/counts', JS, 'sensor_data')
        bag.add_topic('/cip/command', AS, qos_profile_yaml(durability='transient_local',
                                                            depth=3))
        bag.add_topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')
    with Reader(tmp_path / 'bag') as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}  # type: ignore
    assert qos['/cip/encoder/counts'][0].reliability == QosReliability.BEST_EFFORT
    assert qos['/cip/command'][0].durability == QosDurability.TRANSIENT_LOCAL
    assert qos['/cip/command'][0].depth == 3
    assert qos['/diagnostics'] == []


def test_bad_inputs_raise_clear_bag_errors(tmp_path: Path) -> None:
    (tmp_path / 'exists').mkdir()
    with pytest.raises(BagError, match='exists already'):
        BagWriter(tmp_path / 'exists')
    with pytest.raises(BagError, match='storage'):
        BagWriter(tmp_path / 'x', storage='rosbag1')
    with pytest.raises(BagError, match='flush_period_s'):
        BagWriter(tmp_path / 'x', flush_period_s=0.0)
    with BagWriter(tmp_path / 'bag') as bag:
        bag.add_topic('/cip/command', AS)
        with pytest.raises(BagError, match=r"'/cip/nope' was never added.*add_topic"):
            bag.write('/cip/nope', 1, b'\x00\x01\x00\x00')
        with pytest.raises(BagError, match='serialised CDR bytes'):
            bag.write('/cip/command', 1, 'not bytes')  # type: ignore[arg-type]
        with pytest.raises(BagError, match='log_time_ns'):
            bag.write('/cip/command', -1, b'')
        with pytest.raises(BagError, match='added to bag .* before'):
            bag.add_topic('/cip/command', AS)
        with pytest.raises(BagError, match='not in the ros2_kilted typestore'):
            bag.add_topic('/cip/odd', 'cip_msgs/msg/Nothing')
        with pytest.raises(BagError, match='QoS'):
            bag.add_topic('/cip/other', AS, 'fastest please')
        with pytest.raises(BagError, match='metadata value'):
            bag.set_metadata({'gains': [1, 2]})  # type: ignore[dict-item]
        bag.write('/cip/command', 1, bytearray(accel_stamped_cdr(0)))
    assert isinstance(BagError('x'), OSError)
    with pytest.raises(BagError, match='closed'):
        bag.write('/cip/command', 2, accel_stamped_cdr(0))


def test_chunks_reach_the_disk_every_flush_period(tmp_path: Path) -> None:
    """An open writer's file already holds all but the last flush period (by log time)."""
    bag = BagWriter(tmp_path / 'bag', flush_period_s=0.25)
    bag.open()
    bag.add_topic('/cip/command', AS)
    data = accel_stamped_cdr(0)
    for k in range(1000):  # 1 s of log time at 1 kHz
        bag.write('/cip/command', 1_000_000 * k, data)
    assert bag.flush_count == 3  # at 0.25, 0.5 and 0.75 s of log time
    shutil.copytree(tmp_path / 'bag', tmp_path / 'copy')  # what a SIGKILL would leave
    report = repair_bag(tmp_path / 'copy', tmp_path / 'fixed')
    bag.close()
    recovered = report.message_counts['/cip/command']
    assert 750 <= recovered < 1000
    assert report.last_log_time_ns is not None and report.last_log_time_ns >= 0.75e9 - 1e6
    assert len(_read_rosbags(tmp_path / 'fixed')) == recovered


def test_repair_of_an_intact_bag_copies_everything(tmp_path: Path) -> None:
    messages = _messages(300)
    for storage in ('mcap', 'sqlite3'):
        _write(tmp_path / storage, messages, storage=storage)
        report = repair_bag(tmp_path / storage, tmp_path / f'{storage}_copy')
        assert report.source_was_complete
        assert report.total_messages == len(messages)
        assert sorted(_read_rosbags(tmp_path / f'{storage}_copy')) == \
            sorted(_read_rosbags(tmp_path / storage))


def test_repair_tolerates_a_torn_mcap_tail_anywhere(tmp_path: Path) -> None:
    messages = _messages(1500)
    _write(tmp_path / 'bag', messages, flush_period_s=0.1)
    whole = (tmp_path / 'bag' / 'bag_0.mcap').read_bytes()
    previous = -1
    for i, fraction in enumerate((0.2, 0.5, 0.77, 0.999)):
        torn = tmp_path / f'torn{i}'
        torn.mkdir()
        (torn / 'torn.mcap').write_bytes(whole[:int(len(whole) * fraction)])
        report = repair_bag(torn, tmp_path / f'fixed{i}')
        assert not report.source_was_complete and report.discarded_bytes > 0
        assert previous <= report.total_messages <= len(messages)
        previous = report.total_messages
        assert len(_read_rosbags(tmp_path / f'fixed{i}')) == report.total_messages
    assert previous > 0.9 * len(messages)


def test_repair_cli_reports_counts_and_rejects_a_folder_without_a_bag(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write(tmp_path / 'bag', _messages(10))
    assert repair.main([str(tmp_path / 'bag')]) == 0
    out = capsys.readouterr().out
    assert '/cip/command' in out and '10' in out and 'total' in out
    assert (tmp_path / 'bag_repaired' / 'metadata.yaml').is_file()
    (tmp_path / 'empty').mkdir()
    (tmp_path / 'empty' / 'notes.txt').write_text('hello')
    assert repair.main([str(tmp_path / 'empty'), str(tmp_path / 'out')]) == 2
    assert 'no .mcap or .db3' in capsys.readouterr().err
    assert repair.main([str(tmp_path / 'missing')]) == 2
    assert 'does not exist' in capsys.readouterr().err
    assert repair.main([str(tmp_path / 'bag'), str(tmp_path / 'bag')]) == 2
    assert 'exists already' in capsys.readouterr().err


CHILD = textwrap.dedent("""
    import signal, struct, sys, time
    from cip_ros.testing.synthetic import accel_stamped_cdr, joint_state_cdr
    from cip_ros.bags.writer import BagWriter

    path, storage = sys.argv[1], sys.argv[2]
    js = joint_state_cdr(0, ['cart', 'pendulum'], [0.1, 0.2], [0.3, 0.4])
    acc = accel_stamped_cdr(0, (1.0, 0.0, 0.0))
    topics = [(f'/cip/t{i}', 'sensor_msgs/msg/JointState' if i % 2 else
               'geometry_msgs/msg/AccelStamped', js if i % 2 else acc) for i in range(8)]
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))  # like rclpy: end the loop
    written = 0
    with BagWriter(path, storage=storage) as bag:
        for name, msgtype, _ in topics:
            bag.add_topic(name, msgtype, 'reliable')
        print('ready', flush=True)
        next_tick = time.monotonic()
        k = 0
        while not stop:
            for name, _, template in topics:
                data = bytearray(template)
                struct.pack_into('<iI', data, 4, k // 1000, (k % 1000) * 1000000)
                bag.write(name, time.time_ns(), data)
                written += 1
            k += 1
            if k % 50 == 0:  # what was written so far, for the parent to compare
                print(time.time_ns(), flush=True)
            next_tick += 0.001
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    print('written', written, flush=True)
""")


def _start(path: Path, storage: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, '-c', CHILD, str(path), storage], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)


def _wait_ready(*procs: subprocess.Popen[str]) -> None:
    for proc in procs:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == 'ready'


def _sample_indices(path: Path) -> dict[str, np.ndarray]:
    run = load_run(path)
    return {name: np.sort(s.stamp_ns // 1_000_000) for name, s in run.topics.items()
            if s.stamp_ns is not None}


def test_sigkill_loses_at_most_half_a_second_and_sigterm_loses_nothing(tmp_path: Path) -> None:
    killed = {storage: _start(tmp_path / f'killed_{storage}', storage)
              for storage in ('mcap', 'sqlite3')}
    term = _start(tmp_path / 'terminated', 'mcap')
    _wait_ready(term, *killed.values())
    time.sleep(0.5)
    term.send_signal(signal.SIGTERM)
    time.sleep(1.5)
    for proc in killed.values():
        proc.send_signal(signal.SIGKILL)
    last_written_ns = {}
    for storage, proc in killed.items():
        out, _ = proc.communicate(timeout=10)
        last_written_ns[storage] = int(out.split()[-1])
    out, _ = term.communicate(timeout=10)
    assert term.returncode == 0

    # SIGTERM: the loop ends, the writer closes, the bag is complete as it is.
    written = int(out.split()[-1])
    assert (tmp_path / 'terminated' / 'metadata.yaml').is_file()
    assert len(_read_rosbags(tmp_path / 'terminated')) == written > 8 * 300

    for storage, proc in killed.items():
        assert proc.returncode == -signal.SIGKILL
        src = tmp_path / f'killed_{storage}'
        assert not (src / 'metadata.yaml').exists()
        report = repair_bag(src)
        assert report.storage == storage
        assert report.last_log_time_ns is not None
        # Lost: what the child reported written but the repaired bag lacks (log time).
        lost_s = (last_written_ns[storage] - report.last_log_time_ns) * 1e-9
        assert lost_s <= 0.5, f'{storage}: lost the last {lost_s:.3f} s'
        recovered = _read_rosbags(report.destination)
        assert len(recovered) == report.total_messages > 8 * 750
        assert set(report.message_counts) == {f'/cip/t{i}' for i in range(8)}
        for name, index in _sample_indices(report.destination).items():
            # Every sample up to the last recovered one is there: nothing torn out.
            assert np.array_equal(index, np.arange(index.size)), name


class _Interrupting(bytearray):
    """A pending chunk whose next append takes ``part`` bytes, then raises KeyboardInterrupt."""

    armed = False
    part = 0

    def __iadd__(self, other: Any) -> _Interrupting:
        if type(self).armed:
            type(self).armed = False
            super().__iadd__(bytes(other)[:type(self).part])
            raise KeyboardInterrupt
        super().__iadd__(other)
        return self


class _InterruptingIndex(list):  # type: ignore[type-arg]
    """Message index entries whose next extend raises after the record went in."""

    armed = False

    def extend(self, values: Any) -> None:
        if type(self).armed:
            type(self).armed = False
            raise KeyboardInterrupt
        super().extend(values)


@pytest.mark.parametrize('where', ['before_record', 'inside_record', 'before_index'])
def test_an_interrupted_write_leaves_a_bag_every_reader_reads(tmp_path: Path,
                                                              where: str) -> None:
    # A SIGINT raises KeyboardInterrupt in whatever bytecode runs, here in the middle of
    # adding a message to the pending chunk: before its record, halfway through it, or
    # between the record and its index entry.
    messages = _messages(300)
    path = tmp_path / 'bag'
    bag = BagWriter(path, storage='mcap', flush_period_s=10.0)
    lost = None
    with bag:
        for topic, msgtype, _, _ in messages[:3]:
            bag.add_topic(topic, msgtype, 'reliable')
        storage = bag._mcap
        assert storage is not None
        storage._pending = _Interrupting()
        storage._pending_index = {cid: _InterruptingIndex() for cid in (1, 2, 3)}
        _Interrupting.part = 20 if where == 'inside_record' else 0
        for i, (topic, _, t, data) in enumerate(messages):
            if i == 400:
                if where == 'before_index':
                    _InterruptingIndex.armed = True
                else:
                    _Interrupting.armed = True
            try:
                bag.write(topic, t, data)
            except KeyboardInterrupt:
                lost = (topic, t, data)
    assert lost is not None
    kept = [(m[0], m[2], m[3]) for m in messages if (m[0], m[2], m[3]) != lost]
    assert sorted(_read_rosbags(path)) == sorted(kept)
    run = load_run(path)  # the fast path, which trusts the chunk index
    assert sum(info.count for info in run.catalogue.values()) == len(kept) == 899
    assert sum(series.count for series in run.topics.values()) == 899
    with (path / 'bag_0.mcap').open('rb') as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == 899
