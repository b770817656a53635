"""Bags as rosbag2 writes them, and a writer that survives a full disk.

metadata.yaml is checked key by key against rosbag2_storage's schema version 9
(``yaml.hpp``); failures are injected without root, by a storage file that takes only
so many bytes and by ``RLIMIT_FSIZE`` in a child process, and every outcome is read back
by rosbags and by the independent ``mcap`` reader.
"""

from __future__ import annotations

import errno
import json
import logging
import os
from pathlib import Path
import shutil
import sqlite3
import subprocess
import sys
import textwrap
from typing import Any
from unittest import mock

from mcap.reader import make_reader
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
import yaml

from cip_ros.analysis import analyze_run, load_run
from cip_ros.bags import writer as writer_module
from cip_ros.bags.errors import BagError
from cip_ros.bags.mcap_storage import StorageFile
from cip_ros.bags.repair import repair_bag
from cip_ros.bags.sqlite_storage import Sqlite3Storage
from cip_ros.bags.writer import BagFailure, BagWriter, qos_profile_yaml, ros_typestore
from cip_ros.testing.synthetic import accel_stamped_cdr, joint_state_cdr

ROOT = Path(__file__).resolve().parents[2]
JS = 'sensor_msgs/msg/JointState'
AS = 'geometry_msgs/msg/AccelStamped'
TOPICS = [('/cip/joint_states', JS), ('/cip/state_estimate', JS), ('/cip/command', AS)]

# rosbag2_storage yaml.hpp, convert<BagMetadata>::encode and the QoS encoding of
# rosbag2_storage qos.cpp for version 9: every key, its type and its nesting.
TIME = {'sec': int, 'nsec': int}
QOS_V9 = {'history': str, 'depth': int, 'reliability': str, 'durability': str,
          'deadline': TIME, 'lifespan': TIME, 'liveliness': str,
          'liveliness_lease_duration': TIME, 'avoid_ros_namespace_conventions': bool}
METADATA_V9 = {
    'version': int, 'storage_identifier': str,
    'duration': {'nanoseconds': int}, 'starting_time': {'nanoseconds_since_epoch': int},
    'message_count': int,
    'topics_with_message_count': [{
        'topic_metadata': {'name': str, 'type': str, 'serialization_format': str,
                           'offered_qos_profiles': [QOS_V9], 'type_description_hash': str},
        'message_count': int}],
    'compression_format': str, 'compression_mode': str, 'relative_file_paths': [str],
    'files': [{'path': str, 'starting_time': {'nanoseconds_since_epoch': int},
               'duration': {'nanoseconds': int}, 'message_count': int}],
    'custom_data': {str: str}, 'ros_distro': str,
}
RMW_NAMES = {'history': {'keep_last', 'keep_all', 'system_default', 'unknown'},
             'reliability': {'reliable', 'best_effort', 'system_default', 'best_available',
                             'unknown'},
             'durability': {'volatile', 'transient_local', 'system_default',
                            'best_available', 'unknown'},
             'liveliness': {'automatic', 'manual_by_topic', 'system_default',
                            'best_available', 'unknown'}}


def _conforms(value: Any, schema: Any, where: str = 'rosbag2_bagfile_information') -> None:
    if isinstance(schema, dict) and len(schema) == 1 and next(iter(schema)) is str:
        assert isinstance(value, dict), where
        for key, item in value.items():
            assert isinstance(key, str) and isinstance(item, str), (where, key, item)
    elif isinstance(schema, dict):
        assert isinstance(value, dict), where
        assert set(value) == set(schema), (where, set(value) ^ set(schema))
        for key, sub in schema.items():
            _conforms(value[key], sub, f'{where}.{key}')
    elif isinstance(schema, list):
        assert isinstance(value, list), where
        for i, item in enumerate(value):
            _conforms(item, schema[0], f'{where}[{i}]')
    else:
        assert type(value) is schema, (where, value, schema)  # bool is no int here


def _messages(n: int) -> list[tuple[str, int, bytes]]:
    out = []
    for k in range(n):
        stamp = 1_000_000 * k
        log = 1_700_000_000_000_000_000 + stamp + 300_000
        out.append((TOPICS[0][0], log, joint_state_cdr(stamp, ['cart', 'pendulum'],
                                                       [0.001 * k, 0.0])))
        out.append((TOPICS[1][0], log + 1000, joint_state_cdr(stamp, ['cart', 'pendulum'],
                                                              [0.001 * k, 0.5], [0.1, 0.2])))
        out.append((TOPICS[2][0], log + 2000, accel_stamped_cdr(stamp, (0.01 * k, 0, 0))))
    return out


def _info(bag: Path) -> dict[str, Any]:
    info: dict[str, Any] = yaml.safe_load((bag / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']
    return info


def _listed(bag: Path) -> dict[str, int]:
    """Messages per topic metadata.yaml claims."""
    return {t['topic_metadata']['name']: t['message_count']
            for t in _info(bag)['topics_with_message_count']}


def _claimed(bag: Path) -> dict[str, int]:
    """Messages per topic of :data:`TOPICS` metadata.yaml claims (0 for one not listed)."""
    return {**{name: 0 for name, _ in TOPICS}, **_listed(bag)}


def _rosbags_counts(bag: Path) -> dict[str, int]:
    counts = {name: 0 for name, _ in TOPICS}
    with AnyReader([bag]) as reader:
        for conn, _, _ in reader.messages():
            counts[conn.topic] += 1
    return counts


def _mcap_counts(path: Path) -> dict[str, int]:
    counts = {name: 0 for name, _ in TOPICS}
    with path.open('rb') as stream:
        for _, channel, _ in make_reader(stream).iter_messages():
            counts[channel.topic] += 1
    return counts


def _sqlite_counts(path: Path) -> dict[str, int]:
    conn = sqlite3.connect(path)
    try:
        names = dict(conn.execute('SELECT id, name FROM topics'))
        counts = {name: 0 for name, _ in TOPICS}
        for topic_id, count in conn.execute(
                'SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id'):
            counts[names[topic_id]] = count
        return counts
    finally:
        conn.close()


# -- rosbag2's layout ----------------------------------------------------------------------

@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_metadata_yaml_follows_rosbag2_schema_version_9(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / 'run'
    messages = _messages(200)
    with BagWriter(bag, storage=storage) as writer:
        writer.set_metadata({'mode': 'lockstep', 'time_base': 'sim', 'alpha': 0.7})
        writer.add_topic(TOPICS[0][0], JS, 'sensor_data')
        writer.add_topic(TOPICS[1][0], JS, qos_profile_yaml(durability='transient_local',
                                                            depth=1000))
        writer.add_topic(TOPICS[2][0], AS)  # no QoS recorded
        for topic, log, data in messages:
            writer.write(topic, log, data)
    info = _info(bag)
    _conforms(info, METADATA_V9)
    assert info['version'] == 9 and info['ros_distro'] == 'kilted'
    assert info['storage_identifier'] == storage
    name = f'run_0.{"mcap" if storage == "mcap" else "db3"}'
    assert info['relative_file_paths'] == [name] and info['files'][0]['path'] == name
    assert (info['compression_format'], info['compression_mode']) == ('', '')
    logs = [log for _, log, _ in messages]
    assert info['starting_time']['nanoseconds_since_epoch'] == min(logs)
    assert info['duration']['nanoseconds'] == max(logs) - min(logs)
    assert info['message_count'] == info['files'][0]['message_count'] == len(messages)
    assert info['files'][0]['starting_time'] == info['starting_time']
    assert _claimed(bag) == _rosbags_counts(bag) == {name: 200 for name, _ in TOPICS}
    assert info['custom_data'] == {'mode': 'lockstep', 'time_base': 'sim', 'alpha': '0.7'}
    store = ros_typestore()
    qos = {}
    for item in info['topics_with_message_count']:
        meta = item['topic_metadata']
        assert meta['serialization_format'] == 'cdr'
        assert meta['type_description_hash'] == store.hash_rihs01(meta['type'])
        qos[meta['name']] = meta['offered_qos_profiles']
        for profile in meta['offered_qos_profiles']:
            for policy, names in RMW_NAMES.items():
                assert profile[policy] in names, (policy, profile[policy])
    assert qos[TOPICS[0][0]][0]['reliability'] == 'best_effort'
    assert qos[TOPICS[1][0]][0]['durability'] == 'transient_local'
    assert qos[TOPICS[1][0]][0]['depth'] == 1000 and qos[TOPICS[2][0]] == []


def test_mcap_embeds_what_rosbag2_embeds(tmp_path: Path) -> None:
    bag = tmp_path / 'run'
    with BagWriter(bag) as writer:
        for topic, msgtype in TOPICS:
            writer.add_topic(topic, msgtype, 'reliable')
        for topic, log, data in _messages(50):
            writer.write(topic, log, data)
    with (bag / 'run_0.mcap').open('rb') as stream:
        reader = make_reader(stream)
        header = reader.get_header()
        summary = reader.get_summary()
        records = list(reader.iter_metadata())
    assert header.profile == 'ros2' and summary is not None
    assert {c.topic: c.message_encoding for c in summary.channels.values()} == \
        {t: 'cdr' for t, _ in TOPICS}
    for channel in summary.channels.values():
        assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
        assert yaml.safe_load(channel.metadata['offered_qos_profiles'])[0]['depth'] == 10
    assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
    ((record),) = records
    assert record.name == 'rosbag2'
    assert yaml.safe_load(record.metadata['serialized_metadata']) == _info(bag)


def test_sqlite3_tables_are_rosbag2s(tmp_path: Path) -> None:
    bag = tmp_path / 'run'
    with BagWriter(bag, storage='sqlite3') as writer:
        writer.add_topic(TOPICS[2][0], AS, 'reliable')
        writer.write(TOPICS[2][0], 5, accel_stamped_cdr(0))
    conn = sqlite3.connect(bag / 'run_0.db3')
    try:
        assert list(conn.execute('SELECT schema_version, ros_distro FROM schema')) == \
            [(4, 'kilted')]
        ((version, text),) = conn.execute('SELECT metadata_version, metadata FROM metadata')
        ((_, name, msgtype, fmt, qos, type_hash),) = conn.execute('SELECT * FROM topics')
    finally:
        conn.close()
    assert version == 9 and yaml.safe_load(text) == _info(bag)
    assert (name, msgtype, fmt) == (TOPICS[2][0], AS, 'cdr')
    assert yaml.safe_load(qos)[0]['reliability'] == 'reliable'
    assert type_hash == ros_typestore().hash_rihs01(AS)


def test_zstd_chunks_are_read_by_every_reader(tmp_path: Path) -> None:
    messages = _messages(600)
    sizes = {}
    for compression in ('none', 'zstd'):
        with BagWriter(tmp_path / compression, compression=compression) as writer:
            for topic, msgtype in TOPICS:
                writer.add_topic(topic, msgtype, 'reliable')
            for topic, log, data in messages:
                writer.write(topic, log, data)
        sizes[compression] = (tmp_path / compression / f'{compression}_0.mcap').stat().st_size
    assert sizes['zstd'] < 0.6 * sizes['none']
    with (tmp_path / 'zstd' / 'zstd_0.mcap').open('rb') as stream:
        summary = make_reader(stream).get_summary()
        assert summary is not None
        assert {c.compression for c in summary.chunk_indexes} == {'zstd'}
    assert _rosbags_counts(tmp_path / 'zstd') == _mcap_counts(
        tmp_path / 'zstd' / 'zstd_0.mcap') == {name: 600 for name, _ in TOPICS}
    plain, packed = load_run(tmp_path / 'none'), load_run(tmp_path / 'zstd')
    assert packed.reader == 'mcap'
    for name, _ in TOPICS:
        a, b = plain.series(name), packed.series(name)
        assert a.stamp_ns is not None and b.stamp_ns is not None
        assert np.array_equal(a.log_time_ns, b.log_time_ns)
        assert np.array_equal(a.stamp_ns, b.stamp_ns)
        assert all(np.array_equal(a.fields[k], b.fields[k]) for k in a.fields)
    with pytest.raises(BagError, match='needs the mcap storage'):
        BagWriter(tmp_path / 'x', storage='sqlite3', compression='zstd')
    with pytest.raises(BagError, match="compression 'lz4'"):
        BagWriter(tmp_path / 'x', compression='lz4')


# -- start-up errors -----------------------------------------------------------------------

def _one_line(err: pytest.ExceptionInfo[BagError]) -> str:
    text = str(err.value)
    assert '\n' not in text and 'Traceback' not in text
    return text


def test_start_up_errors_are_one_clear_bag_error(tmp_path: Path) -> None:
    (tmp_path / 'exists').mkdir()
    with pytest.raises(BagError) as err:
        BagWriter(tmp_path / 'exists')
    assert 'exists already' in _one_line(err)
    (tmp_path / 'file').write_text('not a folder')
    writer = BagWriter(tmp_path / 'file' / 'bag')
    with pytest.raises(BagError) as err:
        writer.open()
    assert f'cannot create bag folder {tmp_path / "file" / "bag"}' in _one_line(err)
    writer = BagWriter('/proc/cip_bag_test')  # /proc takes no new folders, not even root's
    with pytest.raises(BagError) as err:
        writer.open()
    assert 'cannot create bag folder /proc/cip_bag_test' in _one_line(err)
    with pytest.raises(BagError) as err:
        BagWriter(str(tmp_path / 'nul\x00byte'))
    assert 'cannot use bag path' in _one_line(err)
    late = BagWriter(tmp_path / 'late')
    (tmp_path / 'late').mkdir()  # appeared between the check and open()
    with pytest.raises(BagError) as err:
        late.open()
    assert 'exists already' in _one_line(err)


OPEN_BAG = textwrap.dedent("""
    import sys
    from cip_ros.bags.errors import BagError
    from cip_ros.bags.writer import BagWriter
    try:
        BagWriter(sys.argv[1]).open()
    except BagError as err:
        print(f'BagError: {err}')
""")


def test_a_read_only_parent_is_a_bag_error(tmp_path: Path) -> None:
    """The writer opens a bag in a folder it may not write into, in a process of its own.

    Root writes into any folder (CAP_DAC_OVERRIDE), so as root that process runs without
    the capabilities that override file permissions (util-linux's setpriv).
    """
    parent = tmp_path / 'ro'
    parent.mkdir()
    parent.chmod(0o500)
    unprivileged = ['setpriv', '--bounding-set', '-dac_override,-dac_read_search'] \
        if os.geteuid() == 0 else []
    try:
        out = subprocess.run([*unprivileged, sys.executable, '-c', OPEN_BAG,
                              str(parent / 'bag')], capture_output=True, text=True,
                             timeout=120)
    finally:
        parent.chmod(0o700)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith('BagError: ') and 'Permission denied' in out.stdout, \
        out.stdout


# -- a full disk ---------------------------------------------------------------------------

def _disk_of(monkeypatch: pytest.MonkeyPatch, limit: int) -> None:
    """Storage files take ``limit`` bytes, then writes fail with ENOSPC.

    What fits of the buffer that overflows is written, as on a full file system.
    """
    real = StorageFile.write_all

    def write_all(self: StorageFile, data: bytes | bytearray | memoryview) -> None:
        view = memoryview(data).cast('B')
        room = limit - self.size
        if view.nbytes <= room:
            real(self, view)
            return
        if room > 0:
            real(self, view[:room])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(StorageFile, 'write_all', write_all)


def _record(bag: Path, storage: str, n: int = 2000,
            failures: list[BagFailure] | None = None) -> BagWriter:
    """A bag of ``n`` samples of TOPICS, flushed by log time only.

    The writer also flushes when ``flush_period_s`` of wall-clock time has passed; with
    the clock standing still, every recording of the same messages has the same chunks.
    """
    writer = BagWriter(bag, storage=storage, flush_period_s=0.05,
                       on_failure=None if failures is None else failures.append)
    with mock.patch.object(writer_module.time, 'monotonic', return_value=0.0), writer:
        for topic, msgtype in TOPICS:
            writer.add_topic(topic, msgtype, 'reliable')
        for topic, log, data in _messages(n):
            writer.write(topic, log, data)  # never raises for the disk
    return writer


def _held(counts: dict[str, int]) -> dict[str, int]:
    return {topic: n for topic, n in counts.items() if n}


def _check_consistent(bag: Path, writer: BagWriter) -> str:
    """Whatever the outcome, nothing claims more than the file holds; returns the outcome."""
    storage_file = writer.storage_path
    if not (bag / 'metadata.yaml').exists():
        assert writer.needs_repair
        report = repair_bag(bag, bag.with_name(bag.name + '_fixed'))
        assert _held(report.message_counts) == _held(writer.message_counts)
        assert not report.source_was_complete
        assert 'no metadata.yaml' in report.source_problems
        assert 'completed: no metadata.yaml' in report.summary()
        return 'repaired'
    assert not writer.needs_repair
    claimed = _claimed(bag)
    assert claimed == writer.message_counts == _rosbags_counts(bag)
    if storage_file.suffix == '.mcap':
        assert _mcap_counts(storage_file) == claimed
    else:
        assert _sqlite_counts(storage_file) == claimed
    run = load_run(bag)
    assert all(claimed[t] == 0 for t in claimed if t not in run.catalogue)
    assert {t: info.count for t, info in run.catalogue.items()} == \
        {t: run.series(t).count for t in run.catalogue} == \
        {t: n for t, n in claimed.items() if t in run.catalogue}
    report = repair_bag(bag, bag.with_name(bag.name + '_copy'))
    assert _held(report.message_counts) == _held(claimed)
    return 'indexed' if report.source_was_complete else 'unindexed'


def test_a_full_disk_stops_the_mcap_writer_and_leaves_a_consistent_bag(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    total = 2000 * 3
    reference = _record(tmp_path / 'reference', 'mcap')
    with reference.storage_path.open('rb') as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    ends = sorted(c.chunk_start_offset + c.chunk_length + c.message_index_length
                  for c in summary.chunk_indexes)
    limits = {
        'during the header': 300,
        'the tail does not fit': ends[3] + 20,
        'the summary does not fit': ends[10] + 200,
        'the summary fits': ends[20] + 30_000,
        'no failure': 10**9,
    }
    outcomes = {}
    for case, limit in limits.items():
        _disk_of(monkeypatch, limit)
        failures: list[BagFailure] = []
        bag = tmp_path / f'limit{limit}'
        writer = _record(bag, 'mcap', failures=failures)
        kept = sum(writer.message_counts.values())
        if limit == 10**9:
            assert not writer.failed and kept == total and failures == []
        else:
            assert writer.failed and writer.failure is not None, case
            assert writer.failure.errno == errno.ENOSPC
            assert failures == [writer.failure]  # reported once
            assert kept + writer.dropped_messages == total
            assert writer.failure.lost_messages <= writer.dropped_messages
        assert writer.storage_path.stat().st_size <= limit
        monkeypatch.undo()  # the readers and the repair have room
        outcomes[case] = _check_consistent(bag, writer)
    # Every way a close can end: a summary; a footer without one (the chunk that failed
    # was cut away, which freed some room); no footer at all (repair completes it).
    assert outcomes == {'during the header': 'unindexed', 'the tail does not fit': 'repaired',
                        'the summary does not fit': 'unindexed',
                        'the summary fits': 'indexed', 'no failure': 'indexed'}


def test_a_bag_without_room_for_metadata_yaml_is_left_for_repair(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_room(bag: Path, info: Any) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(writer_module, 'write_metadata_file', no_room)
    for storage in ('mcap', 'sqlite3'):
        bag = tmp_path / storage
        writer = _record(bag, storage, n=300)
        assert not writer.failed and writer.needs_repair
        assert not (bag / 'metadata.yaml').exists()
        with pytest.raises(BagError, match='no metadata.yaml.*repair'):
            load_run(bag)
        assert _check_consistent(bag, writer) == 'repaired'


def _io_error_once(monkeypatch: pytest.MonkeyPatch, storage: str, at_call: int) -> None:
    """The ``at_call``-th chunk write (sqlite3: transaction) fails with an I/O error, once.

    MCAP: the storage file's write raises ``OSError(EIO)``, nothing of it written (a bad
    sector, a USB disk that hiccups). sqlite3 never raises an ``OSError``: SQLite turns
    the failed write into ``SQLITE_IOERR_WRITE`` ("disk I/O error"), raised here in the
    committer's transaction, which SQLite has rolled back by then.
    """
    calls = [0]

    def failing() -> bool:
        calls[0] += 1
        return calls[0] == at_call

    if storage == 'mcap':
        real = StorageFile.write_all

        def write_all(self: StorageFile, data: bytes | bytearray | memoryview) -> None:
            if failing():
                raise OSError(errno.EIO, os.strerror(errno.EIO))
            real(self, data)
        monkeypatch.setattr(StorageFile, 'write_all', write_all)
        return
    real_commit = Sqlite3Storage._commit

    def commit(self: Sqlite3Storage, rows: list[tuple[int, int, bytes]]) -> None:
        if failing():
            err = sqlite3.OperationalError('disk I/O error')
            err.sqlite_errorname = 'SQLITE_IOERR_WRITE'  # type: ignore[attr-defined]
            raise err
        real_commit(self, rows)
    monkeypatch.setattr(Sqlite3Storage, '_commit', commit)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_an_io_error_stops_the_recording_and_the_bag_says_where_it_ends(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, storage: str) -> None:
    """EIO on one write: recording stops with the reason; what came before reads back."""
    _io_error_once(monkeypatch, storage, at_call=15)
    failures: list[BagFailure] = []
    bag = tmp_path / 'bag'
    writer = _record(bag, storage, failures=failures)
    monkeypatch.undo()
    assert writer.failed and writer.failure is not None and failures == [writer.failure]
    if storage == 'mcap':
        assert writer.failure.errno == errno.EIO
        assert writer.failure.reason == os.strerror(errno.EIO)
    else:
        assert writer.failure.sqlite_error == 'SQLITE_IOERR_WRITE'
        assert writer.failure.reason == 'disk I/O error'
    kept = sum(writer.message_counts.values())
    assert 0 < kept < 2000 * 3 and kept + writer.dropped_messages == 2000 * 3
    assert _check_consistent(bag, writer) == 'indexed'
    # Where it ends: the newest message read back, in the metadata in words and as a number.
    with AnyReader([bag]) as reader:
        stamps = [timestamp for _, timestamp, _ in reader.messages()]
    first, last = min(stamps), max(stamps)
    custom = _info(bag)['custom_data']
    assert custom['recording_stopped'] == (
        f'{writer.failure.reason} (during flush); the bag ends at log time {last} ns, '
        f'{(last - first) * 1e-9:.3f} s after its first message')
    assert json.loads(custom['recording_last_log_time_ns']) == last
    assert load_run(bag).metadata['recording_last_log_time_ns'] == last
    info = _info(bag)
    assert info['starting_time']['nanoseconds_since_epoch'] + info['duration']['nanoseconds'] \
        == last


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_folder_removed_underneath_the_writer_ends_the_recording_in_one_line(
        tmp_path: Path, storage: str, caplog: pytest.LogCaptureFixture) -> None:
    """Seen at the next flush (the descriptor would write on into a removed file).

    Without an ``on_failure`` callback the writer says so itself, in one ERROR.
    """
    bag = tmp_path / 'bag'
    writer = BagWriter(bag, storage=storage, flush_period_s=0.05)
    messages = _messages(1000)
    with mock.patch.object(writer_module.time, 'monotonic', return_value=0.0), writer, \
            caplog.at_level(logging.ERROR):
        for topic, msgtype in TOPICS:
            writer.add_topic(topic, msgtype, 'reliable')
        for k, (topic, log, data) in enumerate(messages):
            if k == len(messages) // 2:
                shutil.rmtree(bag)
            writer.write(topic, log, data)
    assert writer.failed and writer.failure is not None
    assert writer.failure.errno == errno.ENOENT
    assert writer.failure.reason == f'{writer.storage_path} was removed while recording'
    assert writer.removed and not writer.needs_repair and not bag.exists()
    assert writer.dropped_messages >= len(messages) // 2  # all since the removal
    assert sum(writer.message_counts.values()) + writer.dropped_messages == len(messages)
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and 'was removed while recording' in errors[0], errors


CHILD = textwrap.dedent("""
    import json, resource, signal, sys
    from cip_ros.testing.synthetic import accel_stamped_cdr, joint_state_cdr
    from cip_ros.bags.writer import BagWriter

    path, storage, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    js = joint_state_cdr(0, ['cart', 'pendulum'], [0.1, 0.2], [0.3, 0.4])
    acc = accel_stamped_cdr(0, (1.0, 0.0, 0.0))
    topics = [(f'/cip/t{i}', 'sensor_msgs/msg/JointState' if i % 2 else
               'geometry_msgs/msg/AccelStamped', js if i % 2 else acc) for i in range(8)]
    bag = BagWriter(path, storage=storage, flush_period_s=0.05)
    with bag:
        for name, msgtype, _ in topics:
            bag.add_topic(name, msgtype, 'reliable')
        for k in range(4000):  # 4 s at 1 kHz, 8 topics
            for name, _, data in topics:
                bag.write(name, 1_000_000_000 + k * 1_000_000, data)
    failure = bag.failure
    print(json.dumps({'errno': failure.errno if failure else None,
                      'sqlite_error': failure.sqlite_error if failure else None,
                      'reason': failure.reason if failure else None,
                      'counts': bag.message_counts, 'dropped': bag.dropped_messages,
                      'needs_repair': bag.needs_repair}))
""")


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_file_size_limit_ends_the_recording_cleanly(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / 'bag'
    done = subprocess.run([sys.executable, '-c', CHILD, str(bag), storage, '300000'],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if storage == 'mcap':
        assert result['errno'] == errno.EFBIG, result
    else:  # SQLite reports its own code, not the errno
        assert result['sqlite_error'] in ('SQLITE_FULL', 'SQLITE_IOERR_WRITE'), result
    counts = result['counts']
    assert 0 < sum(counts.values()) < 8 * 4000
    assert sum(counts.values()) + result['dropped'] == 8 * 4000
    assert not result['needs_repair']
    assert _listed(bag) == counts
    with AnyReader([bag]) as reader:
        seen: dict[str, int] = dict.fromkeys(counts, 0)
        for conn, _, _ in reader.messages():
            seen[conn.topic] += 1
    assert seen == counts
    storage_file = bag / f'bag_0.{"mcap" if storage == "mcap" else "db3"}'
    assert storage_file.stat().st_size <= 300000
    if storage == 'mcap':
        with storage_file.open('rb') as stream:
            mcap_seen: dict[str, int] = dict.fromkeys(counts, 0)
            for _, channel, _ in make_reader(stream).iter_messages():
                mcap_seen[channel.topic] += 1
        assert mcap_seen == counts
    else:
        conn = sqlite3.connect(storage_file)
        try:
            names = dict(conn.execute('SELECT id, name FROM topics'))
            stored = {names[t]: n for t, n in conn.execute(
                'SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id')}
        finally:
            conn.close()
        assert stored == {t: n for t, n in counts.items() if n}


def test_the_analysis_reads_a_bag_closed_after_a_failure(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from cip_ros.testing.synthetic import LoopSignals, write_loop_bag

    _disk_of(monkeypatch, 600_000)
    t = np.arange(4000) * 1e-3
    bag = tmp_path / 'run'
    counts = write_loop_bag(bag, LoopSignals.make(t, 0.01 * np.sin(t), 0.0, 0.1), fast=True,
                            metadata={'mode': 'realtime', 'sample_rate_hz': 1000.0},
                            flush_period_s=0.1)
    claimed = _claimed(bag)
    assert all(claimed[name] < counts[name] for name in counts)
    run = load_run(bag)
    result = analyze_run(run)
    # The window ends at the last ground-truth sample the bag kept: samples 0 .. n-1.
    kept = claimed['/cip/ground_truth/state']
    assert result.metrics.end_s == pytest.approx((kept - 1) * 1e-3, abs=1e-9)
    assert result.encoder_samples == kept <= claimed['/cip/encoder/counts']
    assert result.dropped_samples == 0
