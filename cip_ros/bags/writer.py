"""A ROS-free rosbag2 writer for raw CDR messages: bounded loss on a kill, safe on a full disk.

``BagWriter`` writes a rosbag2 folder as rosbag2 itself lays it out: ``<name>_0.mcap``
(or ``<name>_0.db3``) and ``metadata.yaml`` of schema version 9 with ``ros_distro:
kilted`` (see :mod:`cip_ros.bags.metadata`). Message definitions and their RIHS01 hashes
come from rosbags' typestore.

Durability: the pending MCAP chunk is written (the sqlite3 transaction committed) whenever
``flush_period_s`` of log time or of wall-clock time has passed since the last flush, so a
SIGKILL loses at most about one flush period; :func:`cip_ros.bags.repair.repair_bag`
turns what is left into a complete bag.

Failure: an ``OSError`` (ENOSPC, EFBIG, EIO...) or an sqlite3 error while writing puts the
writer in the *failed* state instead of raising: the messages of the flush that failed
are dropped, the file is cut back to its last complete chunk or transaction, later
``write`` calls only count what they drop, and :attr:`BagWriter.failure` says why.
``close()`` then leaves a metadata.yaml whose counts are what the storage file holds and
whose ``custom_data`` says why and where the recording ends (``recording_stopped``: the
reason and the last log time the file holds; ``recording_last_log_time_ns``), or, when
even that cannot be written, no metadata.yaml and a file ``repair`` completes
(:attr:`BagWriter.needs_repair`). A storage file removed underneath the writer (its
folder deleted) is a failure too, seen at the next flush (``ENOENT``): the descriptor would
write on into a file nobody can read; nothing is left to complete at close
(:attr:`BagWriter.removed`). Errors of the caller (an unknown topic, bytes that are
not bytes) raise :class:`~cip_ros.bags.errors.BagError` as before.

Run metadata (controller, alpha, scenario, mode, time_base...) goes into ``custom_data``
of metadata.yaml and, typed and at once, into the sidecar ``run.yaml``.

Example
-------
    with BagWriter('/tmp/run1') as bag:
        bag.set_metadata({'controller': 'smc', 'alpha': 0.7, 'time_base': 'wall'})
        bag.add_topic('/cip/command', 'geometry_msgs/msg/AccelStamped', qos='reliable')
        bag.write('/cip/command', log_time_ns, cdr_bytes)
        if bag.failed:
            report(bag.failure)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
import errno
from functools import lru_cache
import logging
import math
from pathlib import Path
import sqlite3
import threading
import time
from types import TracebackType
from typing import Any, Literal

from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from rosbags.typesys.store import Typestore

from cip_ros.bags.errors import BagError
from cip_ros.bags.mcap_storage import (
    COMPRESSIONS,
    FINISHED_TORN,
    FINISHED_UNINDEXED,
    McapStorage,
)
from cip_ros.bags.metadata import (
    bagfile_information,
    decode_metadata_value,
    encode_metadata_value,
    information_text,
    METADATA_SIDECAR,
    MetadataValue,
    parse_qos_profiles,
    qos_profile_yaml,
    qos_profiles_text,
    storage_file_name,
    TopicEntry,
    write_metadata_file,
    write_sidecar,
)
from cip_ros.bags.sqlite_storage import Sqlite3Storage

__all__ = ['BagFailure', 'BagWriter', 'COMPRESSIONS', 'decode_metadata_value',
           'DEFAULT_FLUSH_PERIOD_S', 'encode_metadata_value', 'METADATA_SIDECAR',
           'MetadataValue', 'qos_profile_yaml', 'ros_typestore', 'STORAGES', 'type_hash_of',
           'TYPESTORE_DISTRO']

_LOG = logging.getLogger(__name__)

STORAGES = ('mcap', 'sqlite3')
"""Storage plugins a bag can be written with."""

TYPESTORE_DISTRO = Stores.ROS2_KILTED
"""The message definitions registered in new bags: the distribution the graph runs."""

DEFAULT_FLUSH_PERIOD_S = 0.25

_STORAGE_ERRORS = (OSError, sqlite3.Error)


@lru_cache(maxsize=1)
def ros_typestore() -> Typestore:
    """The rosbags typestore of :data:`TYPESTORE_DISTRO` (built once)."""
    return get_typestore(TYPESTORE_DISTRO)


@dataclass(frozen=True)
class BagFailure:
    """Why a bag stopped taking messages.

    Attributes
    ----------
    reason : str
        The error as the OS or SQLite reported it.
    errno : int or None
        ``errno`` of the ``OSError`` (``errno.ENOSPC``, ``errno.EFBIG``...), None for an
        SQLite error.
    sqlite_error : str or None
        SQLite's name of its error (``SQLITE_FULL``, ``SQLITE_IOERR_WRITE``...; SQLite
        does not pass the OS errno on), None for an ``OSError``.
    during : str
        ``add_topic``, ``flush`` or ``close``.
    lost_messages : int
        Messages of the flush that failed (written to the bag, then dropped with it).
    """

    reason: str
    errno: int | None
    during: str
    lost_messages: int
    sqlite_error: str | None = None

    def __str__(self) -> str:
        return f'{self.reason} (during {self.during}; {self.lost_messages} messages lost)'


@dataclass
class _Topic:
    name: str
    msgtype: str
    type_hash: str
    offered_qos: list[dict[str, Any]]
    storage_id: int
    dropped: int = 0


class BagWriter:
    """Write raw CDR messages into a rosbag2 folder (MCAP or sqlite3).

    Parameters
    ----------
    path : str or Path
        The bag folder to create; it must not exist.
    storage : {'mcap', 'sqlite3'}
        Storage plugin (rosbag2's default is MCAP).
    flush_period_s : float
        Write the pending MCAP chunk (commit the sqlite3 transaction) once this much log
        time or wall-clock time has passed since the last flush (s). A SIGKILL loses at
        most about this much data. Must be > 0.
    compression : {'none', 'zstd'}
        Compression of the MCAP chunks: ``zstd`` compresses each chunk as it is flushed,
        at zstd level 1 (rosbag2's ``zstd_fast`` preset). The compression is MCAP's own,
        inside the file, so metadata.yaml's ``compression_format`` stays empty. sqlite3
        bags have no chunks and take only ``none``. Sizes and CPU time are in
        docs/benchmarks.md (``benchmarks/bench_bag_writer.py``).
    typestore : Typestore, optional
        Where message definitions come from (default: :func:`ros_typestore`).
    on_failure : callable, optional
        Called once, with the :class:`BagFailure`, when the writer enters the failed
        state: from the thread that wrote, with the writer's lock held (it may read the
        writer; an exception it raises is logged, not passed on). Without it the writer
        logs the failure as one ERROR itself.

    Raises
    ------
    BagError
        If the path exists or cannot be inspected, or an option is invalid.

    Notes
    -----
    The folder and the storage file are created by :meth:`open` (called by
    ``__enter__``). All methods take one lock, so subscription callbacks of a
    multi-threaded executor and a flush timer may call them concurrently.
    """

    def __init__(self, path: str | Path, *, storage: str = 'mcap',
                 flush_period_s: float = DEFAULT_FLUSH_PERIOD_S, compression: str = 'none',
                 typestore: Typestore | None = None,
                 on_failure: Callable[[BagFailure], None] | None = None) -> None:
        self.path = Path(path)
        _check_options(storage, compression, flush_period_s)
        if _exists(self.path):
            msg = f'bag path {self.path} exists already; a bag is only written to a new path'
            raise BagError(msg)
        self.storage = storage
        self.compression = compression
        self.flush_period_s = float(flush_period_s)
        self._flush_period_ns = int(self.flush_period_s * 1e9)
        self._typestore = typestore
        self._on_failure = on_failure
        self._lock = threading.RLock()
        self._topics: dict[str, _Topic] = {}
        self._schema_ids: dict[str, int] = {}
        self._metadata: dict[str, MetadataValue] = {}
        self._mcap: McapStorage | None = None
        self._sqlite: Sqlite3Storage | None = None
        self._state = 'new'
        self._pending_first_log_ns: int | None = None
        self._last_flush_wall = time.monotonic()
        self.failure: BagFailure | None = None
        """Why the bag stopped taking messages; None while it works."""
        self.needs_repair = False
        """After close: no metadata.yaml could be written; ``repair`` completes the bag."""
        self.flush_count = 0
        """How many chunks were written or transactions committed."""
        self.removed = False
        """The storage file was removed while recording (the failure says so): nothing is
        left to complete at close."""

    # -- lifecycle ---------------------------------------------------------------------

    @property
    def storage_path(self) -> Path:
        """The storage file: ``<path>/<name>_0.mcap`` or ``<path>/<name>_0.db3``."""
        return self.path / storage_file_name(self.path.name, self.storage)

    def open(self) -> None:
        """Create the folder and the storage file.

        Raises
        ------
        BagError
            If the folder or the file cannot be created, or the writer was opened before.
        """
        with self._lock:
            if self._state != 'new':
                msg = f'bag {self.path} was opened before; a BagWriter opens once'
                raise BagError(msg)
            try:
                self.path.mkdir(parents=True)
            except FileExistsError as err:
                msg = f'bag path {self.path} exists already; a bag is only written to a new path'
                raise BagError(msg) from err
            except (OSError, ValueError) as err:
                msg = f'cannot create bag folder {self.path}: {_why(err)}'
                raise BagError(msg) from err
            try:
                if self.storage == 'mcap':
                    self._mcap = McapStorage(self.storage_path, compression=self.compression)
                else:
                    self._sqlite = Sqlite3Storage(self.storage_path)
                if self._metadata:
                    write_sidecar(self.path, self._metadata)
            except _STORAGE_ERRORS as err:
                self._remove_new_folder()
                msg = f'cannot create bag {self.storage_path}: {_why(err)}'
                raise BagError(msg) from err
            self._state = 'open'
            self._last_flush_wall = time.monotonic()

    def close(self) -> None:
        """Write what is pending, the index and metadata.yaml; closing twice is harmless.

        On a full disk the bag is closed as far as it goes (see the module notes): check
        :attr:`failed` and :attr:`needs_repair` afterwards. Never raises for that.
        """
        with self._lock:
            if self._state == 'closed':
                return
            was_open, self._state = self._state == 'open', 'closed'
            if not was_open:
                return
            if self.failure is None:
                self._flush_storage('close')
            if self._mcap is not None:
                self._close_mcap(self._mcap)
            elif self._sqlite is not None:
                self._close_sqlite(self._sqlite)

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> Literal[False]:
        # Close even on an exception: the recorder's data up to the error is worth keeping.
        self.close()
        return False

    # -- topics and metadata -----------------------------------------------------------

    def add_topic(self, name: str, msgtype: str, qos: str | None = None, *,
                  msgdef: str | None = None, type_hash: str | None = None) -> None:
        """Register a topic before writing to it.

        Parameters
        ----------
        name : str
            Absolute topic name, e.g. ``/cip/command``.
        msgtype : str
            ROS 2 type, e.g. ``sensor_msgs/msg/JointState``; its definition comes from the
            typestore unless ``msgdef`` and ``type_hash`` are given.
        qos : str, optional
            Offered QoS: a preset (``reliable``, ``best_effort``, ``sensor_data``,
            ``transient_local``) or rosbag2's YAML text (see :func:`qos_profile_yaml`).
        msgdef, type_hash : str, optional
            Message definition text (``ros2msg``) and its RIHS01 hash, to copy a topic
            whose type the typestore does not know (used by the repair).

        Raises
        ------
        BagError
            If the bag is not open, the topic exists, or the type is unknown. A storage
            error puts the writer in the failed state instead.
        """
        with self._lock:
            self._check_open()
            self._check_new_topic(name, msgdef, type_hash)
            profiles = parse_qos_profiles(qos)
            msgdef, type_hash = self._definition(name, msgtype, msgdef, type_hash)
            topic = _Topic(name, msgtype, type_hash, profiles, 0)
            if self.failure is None:
                try:
                    topic.storage_id = self._register(topic, msgdef)
                except _STORAGE_ERRORS as err:
                    self._fail(err, 'add_topic')
            self._topics[name] = topic

    def set_metadata(self, mapping: Mapping[str, MetadataValue]) -> None:
        """Merge run metadata (controller type, alpha, scenario, mode, time_base...).

        Values are str, int, float, bool or None. They go to ``custom_data`` of
        metadata.yaml at close and, at once, to the sidecar ``run.yaml``.

        Raises
        ------
        BagError
            On a non-string key, an unsupported value, a closed bag, or when run.yaml
            cannot be written.
        """
        with self._lock:
            if self._state == 'closed':
                msg = f'bag {self.path} is closed; set metadata before close()'
                raise BagError(msg)
            for key, value in mapping.items():
                if not isinstance(key, str) or not key:
                    msg = f'metadata key {key!r} must be a non-empty string'
                    raise BagError(msg)
                encode_metadata_value(value)
                self._metadata[key] = value
            if self._state == 'open':
                try:
                    write_sidecar(self.path, self._metadata)
                except OSError as err:
                    msg = f'cannot write run metadata {self.path / METADATA_SIDECAR}: {err}'
                    raise BagError(msg) from err

    @property
    def metadata(self) -> dict[str, MetadataValue]:
        """The run metadata set so far (a copy)."""
        return dict(self._metadata)

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages in the bag per topic: written and not lost (after close: the file's)."""
        with self._lock:
            durable, pending = self._storage_counts()
            return {name: durable.get(t.storage_id, 0) + pending.get(t.storage_id, 0)
                    for name, t in self._topics.items()}

    @property
    def dropped_counts(self) -> dict[str, int]:
        """Messages per topic lost to a storage failure (pending ones and later writes)."""
        with self._lock:
            return {name: t.dropped for name, t in self._topics.items()}

    @property
    def dropped_messages(self) -> int:
        """Messages lost to a storage failure, all topics."""
        return sum(self.dropped_counts.values())

    @property
    def failed(self) -> bool:
        """Whether a storage error stopped the recording (see :attr:`failure`)."""
        return self.failure is not None

    @property
    def topics(self) -> tuple[str, ...]:
        """Registered topic names, in the order they were added."""
        return tuple(self._topics)

    # -- writing -----------------------------------------------------------------------

    def write(self, topic: str, log_time_ns: int, data: bytes | bytearray | memoryview) -> None:
        """Append one message as raw CDR bytes.

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`add_topic`.
        log_time_ns : int
            Receive time (ns since the epoch, or sim time), rosbag2's message timestamp.
        data : bytes, bytearray or memoryview
            The serialised message, as rclpy's raw subscriptions deliver it.

        Raises
        ------
        BagError
            On an unknown topic, non-bytes data, a bad time or a closed bag. After a
            storage failure messages are counted as dropped, without an exception.
        """
        with self._lock:
            entry = self._topics.get(topic)
            if entry is None:
                self._check_open()
                known = ', '.join(self._topics) or 'none'
                msg = (f'topic {topic!r} was never added to bag {self.path} (known: {known}); '
                       f'call add_topic() first')
                raise BagError(msg)
            _check_message(topic, log_time_ns, data)
            self._check_open()
            if self.failure is not None:
                entry.dropped += 1
                return
            if not isinstance(data, bytes):
                data = bytes(data)
            if self._mcap is not None:
                self._mcap.write(entry.storage_id, log_time_ns, data)
            elif self._sqlite is not None:
                self._sqlite.write(entry.storage_id, log_time_ns, data)
            if self._pending_first_log_ns is None:
                self._pending_first_log_ns = log_time_ns
            if abs(log_time_ns - self._pending_first_log_ns) >= self._flush_period_ns or \
                    time.monotonic() - self._last_flush_wall >= self.flush_period_s:
                self._flush_storage('flush')

    def flush(self) -> None:
        """Write the pending MCAP chunk (or commit) and hand the bytes to the OS.

        ``write`` calls this on its own; a recorder may also call it from a timer so a
        quiet graph does not leave messages in memory. Does nothing after a failure.

        Raises
        ------
        BagError
            If the bag is not open.
        """
        with self._lock:
            self._check_open()
            if self.failure is None:
                self._flush_storage('flush')

    # -- helpers -----------------------------------------------------------------------

    def _flush_storage(self, during: str) -> None:
        if self._removed_underneath(during):
            return
        try:
            if self._mcap is not None:
                written = self._mcap.flush()
            elif self._sqlite is not None:
                written = self._sqlite.flush()
            else:
                written = False
        except _STORAGE_ERRORS as err:
            self._fail(err, during)
            return
        self._pending_first_log_ns = None
        self._last_flush_wall = time.monotonic()
        if written:
            self.flush_count += 1

    def _removed_underneath(self, during: str) -> bool:
        """Whether the storage file is gone (its folder removed): then the recording fails.

        The writer's descriptor still writes into the removed file, where nothing can read
        it and its space is freed only at close: a stat per flush sees it.
        """
        try:
            there = self.storage_path.exists()
        except OSError:
            there = True  # cannot tell (a permission): the writes say whether it works
        if not there and not self.removed:
            self.removed = True
            self._fail(FileNotFoundError(errno.ENOENT, f'{self.storage_path} was removed '
                                         f'while recording'), during)
        return not there

    def _fail(self, err: BaseException, during: str) -> None:
        """Enter the failed state: drop the pending messages, cut the file back."""
        pending = self._pending_by_topic()
        try:
            if self._mcap is not None:
                self._mcap.discard_pending()
            elif self._sqlite is not None:
                self._sqlite.discard_pending()
        except OSError as cut:
            _LOG.error('bag %s: cannot cut the storage file back: %s', self.path, cut)
        for name, count in pending.items():
            self._topics[name].dropped += count
        self.failure = BagFailure(
            reason=_why(err), during=during, lost_messages=sum(pending.values()),
            errno=err.errno if isinstance(err, OSError) else None,
            sqlite_error=getattr(err, 'sqlite_errorname', None) if isinstance(
                err, sqlite3.Error) else None)
        # metadata.yaml says why the recording ends and where (custom_data): the last
        # log time the bag holds, also as a number.
        last_ns, where = self._where_it_ends()
        self._metadata['recording_stopped'] = f'{self.failure.reason} (during {during}); {where}'
        self._metadata['recording_last_log_time_ns'] = last_ns
        if self._on_failure is None:  # else the callback reports it: one line, not two
            _LOG.error('bag %s stopped recording: %s', self.path, self.failure)
        else:
            try:
                self._on_failure(self.failure)
            except Exception:  # a reporting callback must not end the recording
                _LOG.exception('bag %s: on_failure callback raised', self.path)

    def _where_it_ends(self) -> tuple[int | None, str]:
        """The last log time the storage file holds (ns; None: no message), and in words."""
        storage = self._mcap if self._mcap is not None else self._sqlite
        if storage is None or storage.durable_start_ns is None or \
                storage.durable_end_ns is None:
            return None, 'the bag holds no messages'
        start, end = storage.durable_start_ns, storage.durable_end_ns
        return end, (f'the bag ends at log time {end} ns, {(end - start) * 1e-9:.3f} s after '
                     f'its first message')

    def _register(self, topic: _Topic, msgdef: str) -> int:
        qos_text = qos_profiles_text(topic.offered_qos)
        schema_id = self._schema_ids.get(topic.msgtype)
        if self._mcap is not None:
            if schema_id is None:
                schema_id = self._mcap.add_schema(topic.msgtype, 'ros2msg', msgdef.encode())
                self._schema_ids[topic.msgtype] = schema_id
            return self._mcap.add_channel(topic.name, schema_id, {
                'offered_qos_profiles': qos_text, 'topic_type_hash': topic.type_hash})
        assert self._sqlite is not None
        if schema_id is None:
            self._sqlite.add_definition(topic.msgtype, 'ros2msg', msgdef, topic.type_hash)
            self._schema_ids[topic.msgtype] = len(self._schema_ids) + 1
        return self._sqlite.add_topic(topic.name, topic.msgtype, qos_text, topic.type_hash)

    def _definition(self, name: str, msgtype: str, msgdef: str | None,
                    type_hash: str | None) -> tuple[str, str]:
        if msgdef is not None and type_hash is not None:
            return msgdef, type_hash
        store = self._typestore if self._typestore is not None else ros_typestore()
        if msgtype not in store.fielddefs:
            msg = (f'topic {name}: message type {msgtype!r} is not in the '
                   f'{TYPESTORE_DISTRO.value} typestore')
            raise BagError(msg)
        text, _ = store.generate_msgdef(msgtype, ros_version=2)
        return str(text), str(store.hash_rihs01(msgtype))

    def _check_new_topic(self, name: str, msgdef: str | None, type_hash: str | None) -> None:
        if not isinstance(name, str) or not name.startswith('/'):
            msg = f'topic name {name!r} must be an absolute name starting with /'
            raise BagError(msg)
        if name in self._topics:
            msg = f'topic {name} was added to bag {self.path} before'
            raise BagError(msg)
        if (msgdef is None) != (type_hash is None):
            msg = f'topic {name}: give both msgdef and type_hash, or neither'
            raise BagError(msg)

    def _storage_counts(self) -> tuple[dict[int, int], dict[int, int]]:
        storage = self._mcap if self._mcap is not None else self._sqlite
        if storage is None:
            return {}, {}
        return dict(storage.durable_counts), storage.pending_counts()

    def _pending_by_topic(self) -> dict[str, int]:
        _, pending = self._storage_counts()
        return {name: pending[t.storage_id] for name, t in self._topics.items()
                if pending.get(t.storage_id)}

    def _information(self, counts: Mapping[int, int], start_ns: int | None,
                     end_ns: int | None) -> dict[str, Any]:
        # Topics the storage file holds: one whose registration failed is not in it.
        entries = [TopicEntry(name=t.name, msgtype=t.msgtype, type_hash=t.type_hash,
                              offered_qos=t.offered_qos,
                              message_count=counts.get(t.storage_id, 0))
                   for t in self._topics.values() if t.storage_id]
        custom = {k: encode_metadata_value(v) for k, v in self._metadata.items()}
        return bagfile_information(storage=self.storage, file_name=self.storage_path.name,
                                   topics=entries, start_ns=start_ns, end_ns=end_ns,
                                   custom_data=custom)

    def _close_mcap(self, storage: McapStorage) -> None:
        info = self._information(storage.durable_counts, storage.durable_start_ns,
                                 storage.durable_end_ns)
        outcome = storage.finish({'serialized_metadata': information_text(info)})
        if outcome == FINISHED_TORN:
            self._incomplete(f'{self.storage_path.name} has no footer')
            return
        if outcome == FINISHED_UNINDEXED:
            _LOG.error('bag %s: no room for the MCAP summary; readers scan the file, '
                       '`repair` rebuilds the index', self.path)
        self._write_metadata(info)

    def _close_sqlite(self, storage: Sqlite3Storage) -> None:
        error = storage.settle()  # the last flush's transaction
        if error is not None and self.failure is None:
            self._fail(error, 'close')
        counts = dict(storage.durable_counts)
        if self.failure is not None:
            try:
                counts = {**{t.storage_id: 0 for t in self._topics.values()},
                          **storage.stored_counts()}
            except sqlite3.Error as err:
                _LOG.error('bag %s: cannot count the stored messages: %s', self.path, err)
        info = self._information(counts, storage.durable_start_ns, storage.durable_end_ns)
        storage.finish(information_text(info))
        self._write_metadata(info)

    def _write_metadata(self, info: Mapping[str, Any]) -> None:
        try:
            write_metadata_file(self.path, info)
        except OSError as err:
            self._incomplete(f'metadata.yaml cannot be written ({_why(err)})')

    def _incomplete(self, what: str) -> None:
        if self.removed or not self.storage_path.exists():
            if not self.removed:  # removed after the last flush: not said before
                self.removed = True
                _LOG.error('bag %s was removed while recording; nothing of it is left',
                           self.path)
            return  # nothing to repair
        self.needs_repair = True
        _LOG.error('bag %s is incomplete: %s; `repair %s` completes it', self.path, what,
                   self.path)

    def _check_open(self) -> None:
        if self._state == 'closed':
            msg = f'bag {self.path} is closed'
            raise BagError(msg)
        if self._state != 'open':
            msg = f'bag {self.path} is not open; use it as a context manager or call open()'
            raise BagError(msg)

    def _remove_new_folder(self) -> None:
        for child in self.path.iterdir():
            try:
                child.unlink()
            except OSError:
                pass
        try:
            self.path.rmdir()
        except OSError:
            pass


def _check_options(storage: str, compression: str, flush_period_s: float) -> None:
    if storage not in STORAGES:
        msg = f'bag storage {storage!r} is not one of {", ".join(STORAGES)}'
        raise BagError(msg)
    if compression not in COMPRESSIONS:
        msg = f'bag compression {compression!r} is not one of {", ".join(COMPRESSIONS)}'
        raise BagError(msg)
    if compression != 'none' and storage != 'mcap':
        msg = (f'bag compression {compression!r} needs the mcap storage (chunk compression); '
               f'{storage} bags are written uncompressed')
        raise BagError(msg)
    if isinstance(flush_period_s, bool) or not (
            isinstance(flush_period_s, (int, float)) and math.isfinite(flush_period_s)
            and flush_period_s > 0.0):
        msg = f'flush_period_s = {flush_period_s!r} must be a finite number > 0'
        raise BagError(msg)


def _exists(path: Path) -> bool:
    if '\x00' in str(path):
        msg = f'cannot use bag path {str(path)!r}: it holds a NUL byte'
        raise BagError(msg)
    try:
        return path.exists()
    except (OSError, ValueError) as err:
        msg = f'cannot use bag path {path}: {_why(err)}'
        raise BagError(msg) from err


def _check_message(topic: str, log_time_ns: int, data: object) -> None:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        msg = (f'message data for {topic} is a {type(data).__name__}; BagWriter takes '
               f'serialised CDR bytes (bytes, bytearray or memoryview)')
        raise BagError(msg)
    if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int) or \
            not 0 <= log_time_ns < 2**63:
        msg = f'log_time_ns = {log_time_ns!r} for {topic} must be an int in [0, 2**63)'
        raise BagError(msg)


def _why(err: BaseException) -> str:
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    return str(err) or type(err).__name__


def type_hash_of(msgtype: str, msgdef: str) -> str:
    """RIHS01 hash of a ``ros2msg`` definition as rosbag2 stores it (for copying topics).

    Raises
    ------
    BagError
        If the definition does not parse.
    """
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(get_types_from_msg(msgdef, msgtype))
        return str(store.hash_rihs01(msgtype))
    except Exception as err:  # rosbags raises several parser errors
        msg = f'cannot parse the definition of {msgtype}: {err}'
        raise BagError(msg) from err
