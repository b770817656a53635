"""A ROS-free rosbag2 writer for raw CDR messages that bounds the loss after a SIGKILL.

rosbags' MCAP storage keeps a chunk in memory until it reaches 1 MiB (a fixed size, no
option) and its sqlite3 storage keeps one transaction open until ``close()``, so a killed
recorder loses seconds of data (MCAP) or everything (sqlite3). ``BagWriter`` closes the
pending chunk (or commits) whenever ``flush_period_s`` of log time or of wall-clock time
has passed since the last flush, and hands the bytes to the OS. A kill then loses at most
about one flush period; :func:`cip_ros.bags.repair.repair_bag` turns what is left into a
complete bag.

Run metadata (controller, alpha, scenario, mode...) goes into ``custom_data`` of
rosbag2's ``metadata.yaml`` (string values, as rosbag2 stores them) and, typed and
written at once, into the sidecar ``run.yaml`` that survives a kill.

Example
-------
    with BagWriter('/tmp/run1') as bag:
        bag.set_metadata({'controller': 'smc', 'alpha': 0.7, 'scenario': 'stabilization'})
        bag.add_topic('/cip/command', 'geometry_msgs/msg/AccelStamped', qos='reliable')
        bag.write('/cip/command', log_time_ns, cdr_bytes)
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
import json
import logging
import math
import os
from pathlib import Path
import sqlite3
import threading
import time
from types import TracebackType
from typing import Literal

from rosbags.interfaces import Connection, Qos
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from rosbags.typesys.store import Typestore
import yaml

from cip_ros.bags.errors import BagError

_LOG = logging.getLogger(__name__)

STORAGES = ('mcap', 'sqlite3')
"""Storage plugins a bag can be written with."""

METADATA_SIDECAR = 'run.yaml'
"""Typed run metadata, written beside the storage file as soon as it is set."""

TYPESTORE_DISTRO = Stores.ROS2_KILTED
"""The message definitions registered in new bags: the distribution the graph runs."""

DEFAULT_FLUSH_PERIOD_S = 0.25

MetadataValue = str | int | float | bool | None

_QOS_PRESETS: dict[str, tuple[str, str, int]] = {
    # name: (reliability, durability, keep_last depth)
    'reliable': ('reliable', 'volatile', 10),
    'best_effort': ('best_effort', 'volatile', 10),
    'sensor_data': ('best_effort', 'volatile', 5),
    'transient_local': ('reliable', 'transient_local', 1),
}


@lru_cache(maxsize=1)
def ros_typestore() -> Typestore:
    """The rosbags typestore of :data:`TYPESTORE_DISTRO` (built once)."""
    return get_typestore(TYPESTORE_DISTRO)


def qos_profile_yaml(*, reliability: str = 'reliable', durability: str = 'volatile',
                     history: str = 'keep_last', depth: int = 10,
                     avoid_ros_namespace_conventions: bool = False) -> str:
    """One offered QoS profile as rosbag2 (metadata version 9) writes it.

    Parameters
    ----------
    reliability, durability, history : str
        Lower-case policy names as rclpy's enums spell them
        (``QoSReliabilityPolicy.RELIABLE.name.lower()``).
    depth : int
        History depth (messages).
    avoid_ros_namespace_conventions : bool
        As in rclpy's ``QoSProfile``.

    Returns
    -------
    str
        YAML text accepted by :meth:`BagWriter.add_topic`.
    """
    infinite = {'sec': 9223372036, 'nsec': 854775807}  # rosbag2's "infinite" duration
    profile = {'history': history, 'depth': int(depth), 'reliability': reliability,
               'durability': durability, 'deadline': infinite, 'lifespan': infinite,
               'liveliness': 'automatic', 'liveliness_lease_duration': infinite,
               'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions)}
    return yaml.safe_dump([profile], sort_keys=False)


def parse_qos_text(qos: str | None) -> list[Qos]:
    """Offered QoS profiles from a preset name or rosbag2's YAML text.

    Parameters
    ----------
    qos : str or None
        ``None`` or ``''`` (no profile recorded), one of ``reliable``, ``best_effort``,
        ``sensor_data``, ``transient_local``, or the YAML list rosbag2 stores in
        ``offered_qos_profiles`` (metadata version 8 or 9).

    Raises
    ------
    BagError
        If the text is neither a preset nor a valid profile list.
    """
    if qos is None or not qos.strip():
        return []
    preset = _QOS_PRESETS.get(qos.strip())
    text = qos if preset is None else qos_profile_yaml(
        reliability=preset[0], durability=preset[1], depth=preset[2])
    try:
        return parse_qos(text)
    except (ReaderError, KeyError, TypeError, ValueError, AttributeError) as err:
        msg = (f'QoS {qos!r} is neither a preset ({", ".join(_QOS_PRESETS)}) nor a rosbag2 '
               f'offered_qos_profiles list: {err!r}')
        raise BagError(msg) from err


def encode_metadata_value(value: MetadataValue) -> str:
    """A metadata value as the string rosbag2's ``custom_data`` holds.

    Strings stay as they are; numbers, booleans and ``None`` become JSON
    (``0.7``, ``true``, ``null``) so :func:`decode_metadata_value` restores them.
    """
    if isinstance(value, str):
        return value
    if isinstance(value, float) and not math.isfinite(value):
        msg = f'metadata value {value!r} is not a finite number'
        raise BagError(msg)
    if value is None or isinstance(value, (bool, int, float)):
        return json.dumps(value)
    msg = f'metadata value {value!r} is a {type(value).__name__}; use str, int, float or bool'
    raise BagError(msg)


def decode_metadata_value(text: str) -> MetadataValue:
    """Inverse of :func:`encode_metadata_value` (a string reading as a number is a number)."""
    try:
        value = json.loads(text)
    except ValueError:
        return text
    if value is None or isinstance(value, (bool, int, float)):
        return value
    return text


class BagWriter:
    """Write raw CDR messages into a rosbag2 folder (MCAP or sqlite3), durably.

    Parameters
    ----------
    path : str or Path
        The bag folder to create; it must not exist.
    storage : {'mcap', 'sqlite3'}
        Storage plugin (rosbag2's default is MCAP).
    flush_period_s : float
        Close the pending MCAP chunk (commit the sqlite3 transaction) once this much log
        time or wall-clock time has passed since the last flush (s). A SIGKILL loses at
        most about this much data. Must be > 0.
    typestore : Typestore, optional
        Where message definitions come from (default: :func:`ros_typestore`).

    Raises
    ------
    BagError
        If the path exists, the storage is unknown, or the installed rosbags lacks the
        storage internals this writer flushes through.

    Notes
    -----
    The storage file is created by :meth:`open` (called by ``__enter__``). All methods
    take one lock, so subscription callbacks of a multi-threaded executor and a flush
    timer may call them concurrently.
    """

    def __init__(self, path: str | Path, *, storage: str = 'mcap',
                 flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
                 typestore: Typestore | None = None) -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            msg = f'bag storage {storage!r} is not one of {", ".join(STORAGES)}'
            raise BagError(msg)
        if not (isinstance(flush_period_s, (int, float)) and math.isfinite(flush_period_s)
                and flush_period_s > 0.0):
            msg = f'flush_period_s = {flush_period_s!r} must be a finite number > 0'
            raise BagError(msg)
        if self.path.exists():
            msg = f'bag path {self.path} exists already; BagWriter only creates new bags'
            raise BagError(msg)
        self.storage = storage
        self.flush_period_s = float(flush_period_s)
        self._flush_period_ns = int(self.flush_period_s * 1e9)
        self._typestore = typestore if typestore is not None else ros_typestore()
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        try:
            self._writer = Writer(self.path, version=Writer.VERSION_LATEST,
                                  storage_plugin=plugin)
        except WriterError as err:
            msg = f'cannot create bag {self.path}: {err}'
            raise BagError(msg) from err
        self._lock = threading.RLock()
        self._connections: dict[str, Connection] = {}
        self._counts: dict[str, int] = {}
        self._metadata: dict[str, MetadataValue] = {}
        self._is_open = False
        self._closed = False
        self._pending = 0
        self._pending_first_log_ns = 0
        self._last_flush_wall = time.monotonic()
        self.flush_count = 0
        """How many times a chunk was closed or a transaction committed."""

    # -- lifecycle ---------------------------------------------------------------------

    def open(self) -> None:
        """Create the folder and the storage file.

        Raises
        ------
        BagError
            If the folder cannot be created or was opened before.
        """
        with self._lock:
            if self._is_open or self._closed:
                msg = f'bag {self.path} was opened before; a BagWriter opens once'
                raise BagError(msg)
            try:
                self._writer.open()
            except (WriterError, OSError) as err:
                msg = f'cannot create bag {self.path}: {err}'
                raise BagError(msg) from err
            storage = self._writer.storage
            if not isinstance(storage, (McapWriter, Sqlite3Writer)) or (
                    isinstance(storage, McapWriter) and not hasattr(storage, 'close_chunk')):
                self._writer.abort()
                msg = (f'the installed rosbags ({type(storage).__name__}) lacks the storage '
                       f'internals BagWriter flushes through; pin rosbags 0.11')
                raise BagError(msg)
            self._is_open = True
            self._last_flush_wall = time.monotonic()
            if self._metadata:
                self._write_sidecar()

    def close(self) -> None:
        """Flush, write the index (MCAP summary or sqlite3 metadata) and metadata.yaml.

        Closing twice is harmless.
        """
        with self._lock:
            if self._closed:
                return
            if not self._is_open:
                self._closed = True
                return
            try:
                self._writer.close()
            except (WriterError, OSError) as err:
                msg = f'cannot close bag {self.path}: {err}'
                raise BagError(msg) from err
            finally:
                self._closed = True
                self._is_open = False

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
            If the bag is not open, the topic exists, or the type is unknown.
        """
        with self._lock:
            self._check_open()
            if not isinstance(name, str) or not name.startswith('/'):
                msg = f'topic name {name!r} must be an absolute name starting with /'
                raise BagError(msg)
            if name in self._connections:
                msg = f'topic {name} was added to bag {self.path} before'
                raise BagError(msg)
            profiles = parse_qos_text(qos)
            if (msgdef is None) != (type_hash is None):
                msg = f'topic {name}: give both msgdef and type_hash, or neither'
                raise BagError(msg)
            if msgdef is None and msgtype not in self._typestore.fielddefs:
                msg = (f'topic {name}: message type {msgtype!r} is not in the '
                       f'{TYPESTORE_DISTRO.value} typestore')
                raise BagError(msg)
            try:
                if msgdef is not None:
                    conn = self._writer.add_connection(name, msgtype, msgdef=msgdef,
                                                       rihs01=type_hash,
                                                       offered_qos_profiles=profiles)
                else:
                    conn = self._writer.add_connection(name, msgtype, typestore=self._typestore,
                                                       offered_qos_profiles=profiles)
            except (WriterError, KeyError, ValueError) as err:
                msg = f'cannot add topic {name} ({msgtype}) to bag {self.path}: {err}'
                raise BagError(msg) from err
            self._connections[name] = conn
            self._counts[name] = 0
            # Topics and definitions must reach the file before any message does, or a
            # killed sqlite3 bag would hold messages of unknown topics.
            self.flush()

    def set_metadata(self, mapping: Mapping[str, MetadataValue]) -> None:
        """Merge run metadata (controller type, alpha, scenario, mode...).

        Values are str, int, float, bool or None. They go to ``custom_data`` of
        metadata.yaml at close and, at once, to the sidecar ``run.yaml``.

        Raises
        ------
        BagError
            On a non-string key or an unsupported value.
        """
        with self._lock:
            if self._closed:
                msg = f'bag {self.path} is closed; set metadata before close()'
                raise BagError(msg)
            for key, value in mapping.items():
                if not isinstance(key, str) or not key:
                    msg = f'metadata key {key!r} must be a non-empty string'
                    raise BagError(msg)
                text = encode_metadata_value(value)
                try:
                    self._writer.set_custom_data(key, text)
                except WriterError as err:
                    msg = f'metadata {key} = {value!r} rejected: {err}'
                    raise BagError(msg) from err
                self._metadata[key] = value
            if self._is_open:
                self._write_sidecar()

    @property
    def metadata(self) -> dict[str, MetadataValue]:
        """The run metadata set so far (a copy)."""
        return dict(self._metadata)

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written per topic so far (a copy)."""
        return dict(self._counts)

    @property
    def topics(self) -> tuple[str, ...]:
        """Registered topic names, in the order they were added."""
        return tuple(self._connections)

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
            On an unknown topic, non-bytes data, a bad time or a closed bag.
        """
        with self._lock:
            conn = self._connections.get(topic)
            if conn is None:
                self._check_open()
                known = ', '.join(self._connections) or 'none'
                msg = (f'topic {topic!r} was never added to bag {self.path} (known: {known}); '
                       f'call add_topic() first')
                raise BagError(msg)
            if not isinstance(data, (bytes, bytearray, memoryview)):
                msg = (f'message data for {topic} is a {type(data).__name__}; BagWriter takes '
                       f'serialised CDR bytes (bytes, bytearray or memoryview)')
                raise BagError(msg)
            if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int) or \
                    not 0 <= log_time_ns < 2**63:
                msg = f'log_time_ns = {log_time_ns!r} for {topic} must be an int in [0, 2**63)'
                raise BagError(msg)
            if not self._is_open:
                self._check_open()
            try:
                self._write_whole(conn, log_time_ns,
                                  memoryview(data) if isinstance(data, bytearray) else data)
            except (WriterError, OSError, sqlite3.Error) as err:
                msg = f'cannot write to bag {self.path}: {err}'
                raise BagError(msg) from err
            self._counts[topic] += 1
            if self._pending == 0:
                self._pending_first_log_ns = log_time_ns
            self._pending += 1
            if abs(log_time_ns - self._pending_first_log_ns) >= self._flush_period_ns or \
                    time.monotonic() - self._last_flush_wall >= self.flush_period_s:
                self.flush()

    def flush(self) -> None:
        """Close the pending MCAP chunk (or commit) and hand the bytes to the OS.

        ``write`` calls this on its own; a recorder may also call it from a timer so a
        quiet graph does not leave messages in memory.
        """
        with self._lock:
            self._check_open()
            storage = self._writer.storage
            try:
                if isinstance(storage, McapWriter):
                    if storage.chunk.msgs:
                        storage.close_chunk()
                    storage.bio.flush()
                elif isinstance(storage, Sqlite3Writer):
                    storage.conn.commit()
            except (OSError, ValueError, sqlite3.Error) as err:
                msg = f'cannot flush bag {self.path}: {err}'
                raise BagError(msg) from err
            self._pending = 0
            self._last_flush_wall = time.monotonic()
            self.flush_count += 1

    # -- helpers -----------------------------------------------------------------------

    def _write_whole(self, conn: Connection, log_time_ns: int, data: bytes | memoryview) -> None:
        """Write one message, or none of it, whatever interrupts the write.

        rosbags' MCAP writer indexes a message before it writes the record into the
        pending chunk. An exception in between, such as the KeyboardInterrupt a SIGINT
        raises in whatever callback is running, would leave an index entry past the
        chunk's records, and readers that trust the index fail on that chunk. Here
        the partial message is taken out again before the exception goes on.
        """
        storage = self._writer.storage
        if not isinstance(storage, McapWriter):
            self._writer.write(conn, log_time_ns, data)  # sqlite3: one INSERT, atomic
            return
        chunk = storage.chunk
        start = chunk.bio.tell()
        indexed = len(chunk.msgs[conn.id])
        try:
            self._writer.write(conn, log_time_ns, data)
        except BaseException:
            # A record is op (1 byte) + length (8) + channel, sequence, two times (22)
            # + data. A whole one stays, as does a chunk rosbags closed meanwhile.
            size = data.nbytes if isinstance(data, memoryview) else len(data)
            entries = chunk.msgs[conn.id]
            if storage.chunk is chunk and chunk.bio.tell() != start + 31 + size:
                if len(entries) > indexed:  # counted and indexed, but not (all) written
                    del entries[indexed:]
                    storage.channel_stats[conn.id] -= 1
                chunk.bio.truncate(start)
                chunk.bio.seek(start)
            raise

    def _check_open(self) -> None:
        if self._closed:
            msg = f'bag {self.path} is closed'
            raise BagError(msg)
        if not self._is_open:
            msg = f'bag {self.path} is not open; use it as a context manager or call open()'
            raise BagError(msg)

    def _write_sidecar(self) -> None:
        target = self.path / METADATA_SIDECAR
        tmp = target.with_suffix('.yaml.tmp')
        text = yaml.safe_dump({'custom_data': self._metadata}, sort_keys=True)
        try:
            tmp.write_text(text, encoding='utf-8')
            os.replace(tmp, target)
        except OSError as err:
            msg = f'cannot write run metadata {target}: {err}'
            raise BagError(msg) from err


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
        return store.hash_rihs01(msgtype)
    except Exception as err:  # rosbags raises several parser errors
        msg = f'cannot parse the definition of {msgtype}: {err}'
        raise BagError(msg) from err
