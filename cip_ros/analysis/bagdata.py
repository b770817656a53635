"""Load a recorded run (a rosbag2 folder) into numpy arrays per topic (ROS-free).

``load_run`` opens the bag with rosbags' ``AnyReader`` (which checks the metadata, the
storage files and the message definitions) and then takes the raw messages by the
fastest route the bag allows:

``mcap``
    Chunks are located through the MCAP summary and their messages through the
    per-chunk message indexes, all as numpy gathers: no Python work per message.
``sqlite3``
    One ``SELECT`` over the messages table.
``anyreader``
    rosbags' own message iterator (about 2.4 us per message): compressed bags, MCAP
    files without indexes, and the reference the fast routes are tested against.

Values of ``JointState`` and ``AccelStamped`` are decoded by :mod:`cip_ros.analysis.cdr`;
other types (``/diagnostics``, ``/clock``) keep their log times and leading stamps.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
import logging
from pathlib import Path
import sqlite3
import struct
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import ReaderError
import yaml

from cip_ros.analysis.cdr import (
    DECODABLE_TYPES,
    decode_rows,
    DecodedBlock,
    leading_stamp_ns,
    stack_messages,
)
from cip_ros.bags.errors import BagError
from cip_ros.bags.writer import decode_metadata_value, METADATA_SIDECAR, MetadataValue
from cip_ros.core.errors import MessageError
from cip_ros.topics import ENCODER_COUNTS, NAMESPACE, Topic

if sys.version_info >= (3, 14):  # pragma: no cover
    from compression import zstd
else:
    from backports import zstd

_LOG = logging.getLogger(__name__)

READERS = ('auto', 'anyreader')
WALL_TIME_THRESHOLD_S = 1.0
"""Stamps count as wall time when the median |log time - stamp| is below this (s)."""

_STAMPED_FIRST_FIELDS = ('std_msgs/msg/Header', 'builtin_interfaces/msg/Time')
_MCAP_MAGIC = b'\x89MCAP0\r\n'


@dataclass(frozen=True)
class TopicSeries:
    """Every message of one topic, sorted by log time.

    Attributes
    ----------
    topic, msgtype : str
    log_time_ns : (n,) int64
        Receive time the recorder stored (rosbag2's timestamp), ns.
    stamp_ns : (n,) int64 or None
        ``header.stamp`` (the stamp of the encoder sample the message derives from), ns;
        None for types without a leading stamp.
    names : tuple of str
        Column names of ``fields``: joint names, or x, y, z for accelerations.
    fields : dict of str to (n, len(names)) float64
        ``position``/``velocity``/``effort`` (JointState, in the topic's units) or
        ``linear``/``angular`` (AccelStamped, m/s^2 and rad/s^2); NaN where a message
        lacks the entry. Fields empty in every message are left out.
    """

    topic: str
    msgtype: str
    log_time_ns: NDArray[np.int64]
    stamp_ns: NDArray[np.int64] | None
    names: tuple[str, ...] = ()
    fields: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)

    @property
    def count(self) -> int:
        """Number of messages."""
        return int(self.log_time_ns.size)

    def column(self, field_name: str, name: str) -> NDArray[np.float64]:
        """One column, e.g. ``column('position', 'cart')`` or ``column('linear', 'x')``.

        Raises
        ------
        BagError
            If the field or the name is not in this topic.
        """
        values = self.fields.get(field_name)
        if values is None:
            msg = (f'{self.topic} ({self.msgtype}) has no {field_name!r} values; it has '
                   f'{", ".join(self.fields) or "none"}')
            raise BagError(msg)
        if name not in self.names:
            msg = f'{self.topic} has no column {name!r}; names are {list(self.names)}'
            raise BagError(msg)
        return values[:, self.names.index(name)]


@dataclass(frozen=True)
class RunData:
    """One recorded run.

    Attributes
    ----------
    path : Path
        The bag folder.
    name : str
        Label of the run: metadata ``label`` if set, else the folder name.
    metadata : dict
        Run metadata (``custom_data`` of metadata.yaml, typed values of run.yaml).
    storage : str
        ``mcap`` or ``sqlite3``.
    reader : str
        Route the messages took: ``mcap``, ``sqlite3`` or ``anyreader``.
    namespace : str
        Namespace of the loop topics (``/cip``).
    topics : dict of str to TopicSeries
    stamps_are_wall_time : bool
        Stamps are wall-clock time (real-time mode), so latencies are meaningful.
    time_origin_ns : int
        Stamp of t = 0 on the run's time axis: 0 for sim time, the first loop stamp for
        wall time.
    """

    path: Path
    name: str
    metadata: Mapping[str, MetadataValue]
    storage: str
    reader: str
    namespace: str
    topics: Mapping[str, TopicSeries]
    stamps_are_wall_time: bool
    time_origin_ns: int

    def topic_name(self, topic: Topic | str) -> str:
        """Absolute name of a loop topic (``Topic`` or name relative to the namespace)."""
        name = topic.name if isinstance(topic, Topic) else topic
        return name if name.startswith('/') else f'{self.namespace.rstrip("/")}/{name}'

    def has(self, topic: Topic | str) -> bool:
        """Whether the bag holds at least one message of ``topic``."""
        series = self.topics.get(self.topic_name(topic))
        return series is not None and series.count > 0

    def series(self, topic: Topic | str) -> TopicSeries:
        """Messages of ``topic``.

        Raises
        ------
        BagError
            If the bag does not record the topic.
        """
        name = self.topic_name(topic)
        series = self.topics.get(name)
        if series is None:
            msg = (f'bag {self.path} has no topic {name}; it records '
                   f'{", ".join(sorted(self.topics)) or "nothing"}')
            raise BagError(msg)
        return series

    def time_s(self, topic: Topic | str) -> NDArray[np.float64]:
        """Stamps of ``topic`` on the run's time axis (s)."""
        series = self.series(topic)
        if series.stamp_ns is None:
            msg = f'{series.topic} ({series.msgtype}) carries no stamp'
            raise BagError(msg)
        return ((series.stamp_ns - self.time_origin_ns) * 1e-9).astype(np.float64)


class _Collector:
    """Raw messages of one topic, gathered as (log times, equal-length rows) blocks."""

    def __init__(self, topic: str, msgtype: str, stamped: bool) -> None:
        self.topic = topic
        self.msgtype = msgtype
        self.stamped = stamped
        self.blocks: list[tuple[NDArray[np.int64], NDArray[np.uint8]]] = []

    def add_rows(self, log_ns: NDArray[np.int64], rows: NDArray[np.uint8]) -> None:
        if log_ns.size:
            self.blocks.append((log_ns, rows))

    def add_messages(self, log_ns: list[int], messages: list[bytes]) -> None:
        times = np.asarray(log_ns, dtype=np.int64)
        for index, rows in stack_messages(messages):
            self.add_rows(times[index], rows)

    def series(self) -> TopicSeries:
        by_length: dict[int, list[tuple[NDArray[np.int64], NDArray[np.uint8]]]] = {}
        for log_ns, rows in self.blocks:
            by_length.setdefault(rows.shape[1], []).append((log_ns, rows))
        parts: list[tuple[NDArray[np.int64], DecodedBlock | NDArray[np.int64] | None]] = []
        for blocks in by_length.values():
            log_ns = np.concatenate([b[0] for b in blocks])
            rows = blocks[0][1] if len(blocks) == 1 else np.concatenate([b[1] for b in blocks])
            try:
                if self.msgtype in DECODABLE_TYPES:
                    for index, block in decode_rows(rows, self.msgtype):
                        parts.append((log_ns[index], block))
                elif self.stamped:
                    stamps = np.array([leading_stamp_ns(r.tobytes()) for r in rows],
                                      dtype=np.int64)
                    parts.append((log_ns, stamps))
                else:
                    parts.append((log_ns, None))
            except MessageError as err:
                msg = f'cannot decode {self.topic} ({self.msgtype}): {err}'
                raise BagError(msg) from err
        return _assemble(self.topic, self.msgtype, parts, self.stamped)


def _assemble(topic: str, msgtype: str,
              parts: list[tuple[NDArray[np.int64], DecodedBlock | NDArray[np.int64] | None]],
              stamped: bool) -> TopicSeries:
    if not parts:
        empty = np.zeros(0, dtype=np.int64)
        return TopicSeries(topic, msgtype, empty, empty.copy() if stamped else None)
    log_ns = np.concatenate([p[0] for p in parts])
    order = np.argsort(log_ns, kind='stable')
    decoded = [p[1] for p in parts if isinstance(p[1], DecodedBlock)]
    if not decoded:
        if stamped:
            stamps = np.concatenate([p[1] for p in parts if isinstance(p[1], np.ndarray)])
            return TopicSeries(topic, msgtype, log_ns[order], stamps[order])
        return TopicSeries(topic, msgtype, log_ns[order], None)
    names: list[str] = []
    field_names: list[str] = []
    for block in decoded:
        for name in block.names:
            if name not in names:
                names.append(name)
        for key, values in block.fields.items():
            if key not in field_names:
                field_names.append(key)
            for i in range(len(block.names), values.shape[1]):
                extra = f'#{i}'
                if extra not in names:
                    names.append(extra)
    total = log_ns.size
    stamps = np.empty(total, dtype=np.int64)
    fields = {key: np.full((total, len(names)), np.nan) for key in field_names}
    start = 0
    for _, part in parts:
        assert isinstance(part, DecodedBlock)
        block = part
        n = block.stamp_ns.size
        stamps[start:start + n] = block.stamp_ns
        block_names = list(block.names)
        for key, values in block.fields.items():
            cols = [names.index(block_names[i] if i < len(block_names) else f'#{i}')
                    for i in range(values.shape[1])]
            if cols == list(range(len(cols))):
                fields[key][start:start + n, :len(cols)] = values
            else:
                fields[key][start:start + n][:, cols] = values
        start += n
    return TopicSeries(topic, msgtype, log_ns[order], stamps[order], tuple(names),
                       {key: values[order] for key, values in fields.items()})


# -- metadata ------------------------------------------------------------------------------

def _read_yaml(path: Path) -> Any:
    try:
        return yaml.safe_load(path.read_text(encoding='utf-8'))
    except (OSError, yaml.YAMLError) as err:
        msg = f'cannot read {path}: {err}'
        raise BagError(msg) from err


def read_bag_info(bag: Path) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of a bag's metadata.yaml.

    Raises
    ------
    BagError
        If the folder or its metadata.yaml is missing or unreadable.
    """
    if not bag.is_dir():
        what = 'does not exist' if not bag.exists() else 'is not a folder'
        msg = f'bag {bag} {what}; a rosbag2 bag is a folder with metadata.yaml'
        raise BagError(msg)
    meta = bag / 'metadata.yaml'
    if not meta.is_file():
        storage = sorted(p.name for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))
        hint = (f'; it holds {", ".join(storage)}: a recording that was killed? run '
                f'`repair {bag}` first') if storage else ''
        msg = f'{bag} is not a rosbag2 bag: no metadata.yaml{hint}'
        raise BagError(msg)
    document = _read_yaml(meta)
    info = document.get('rosbag2_bagfile_information') if isinstance(document, dict) else None
    if not isinstance(info, dict):
        msg = f'{meta} has no rosbag2_bagfile_information mapping'
        raise BagError(msg)
    return info


def run_metadata(bag: Path, info: Mapping[str, Any] | None = None) -> dict[str, MetadataValue]:
    """Run metadata: metadata.yaml ``custom_data``, overridden by the typed ``run.yaml``."""
    info = read_bag_info(bag) if info is None else info
    result: dict[str, MetadataValue] = {}
    custom = info.get('custom_data') or {}
    if isinstance(custom, dict):
        result.update({str(k): decode_metadata_value(str(v)) for k, v in custom.items()})
    sidecar = bag / METADATA_SIDECAR
    if sidecar.is_file():
        document = _read_yaml(sidecar)
        typed = document.get('custom_data') if isinstance(document, dict) else None
        if isinstance(typed, dict):
            result.update({str(k): v for k, v in typed.items()
                           if v is None or isinstance(v, (str, int, float, bool))})
    return result


# -- fast MCAP route -----------------------------------------------------------------------

class _UnindexedError(Exception):
    """The MCAP file lacks what the fast route needs; use the generic reader."""


def _u64(buf: bytes, pos: int) -> int:
    return int.from_bytes(buf[pos:pos + 8], 'little')


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    size = int.from_bytes(buf[pos:pos + 4], 'little')
    return buf[pos + 4:pos + 4 + size].decode('utf-8'), pos + 4 + size


def _mcap_summary(buf: bytes) -> tuple[dict[int, str], list[dict[str, Any]]]:
    """Channels (id -> topic) and chunk indexes of an MCAP file (spec: mcap.dev/spec)."""
    if len(buf) < 8 + 37 or buf[:8] != _MCAP_MAGIC or buf[-8:] != _MCAP_MAGIC:
        raise _UnindexedError('no MCAP magic at both ends')
    footer = len(buf) - 37
    if buf[footer] != 0x02:
        raise _UnindexedError('no footer record')
    summary_start = _u64(buf, footer + 9)
    summary_offset_start = _u64(buf, footer + 17)
    if not summary_start:
        raise _UnindexedError('no summary section')
    end = summary_offset_start or footer
    channels: dict[int, str] = {}
    chunks: list[dict[str, Any]] = []
    pos = summary_start
    while pos < end:
        opcode = buf[pos]
        length = _u64(buf, pos + 1)
        body = pos + 9
        if opcode == 0x04:  # Channel
            channel_id = int.from_bytes(buf[body:body + 2], 'little')
            topic, _ = _string(buf, body + 4)
            channels[channel_id] = topic
        elif opcode == 0x08:  # Chunk Index
            message_start, message_end = _u64(buf, body), _u64(buf, body + 8)
            chunk_start = _u64(buf, body + 16)
            map_size = int.from_bytes(buf[body + 32:body + 36], 'little')
            index_offsets: dict[int, int] = {}
            for entry in range(body + 36, body + 36 + map_size, 10):
                index_offsets[int.from_bytes(buf[entry:entry + 2], 'little')] = \
                    _u64(buf, entry + 2)
            chunks.append({'start': chunk_start, 'index_offsets': index_offsets,
                           'empty': message_start > message_end})
        pos = body + length
    if not chunks:
        raise _UnindexedError('no chunk index')
    return channels, chunks


def _gather(data: NDArray[np.uint8], starts: NDArray[np.intp],
            size: int) -> NDArray[np.uint8]:
    """Rows ``data[s:s + size]`` for every ``s`` in ``starts`` as an (n, size) copy."""
    if size == 0:
        return np.zeros((starts.size, 0), dtype=np.uint8)
    windows = np.lib.stride_tricks.sliding_window_view(data, size)
    return windows[starts]


def _read_mcap(path: Path, collectors: Mapping[str, _Collector]) -> None:
    try:
        buf = path.read_bytes()
    except OSError as err:
        msg = f'cannot read {path}: {err}'
        raise BagError(msg) from err
    channels, chunks = _mcap_summary(buf)
    wanted = {cid for cid, topic in channels.items() if topic in collectors}
    # Message records are gathered per channel in one go, from the file itself
    # (uncompressed chunks) or from the decompressed chunks laid end to end.
    inflated: list[bytes] = []
    inflated_size = 0
    found: dict[tuple[int, int], list[tuple[NDArray[np.int64], NDArray[np.intp]]]] = {}
    for chunk in chunks:
        start = chunk['start']
        if buf[start] != 0x06:
            raise _UnindexedError(f'chunk index points at opcode {buf[start]:#x}')
        body = start + 9
        uncompressed_size = _u64(buf, body + 16)
        compression, pos = _string(buf, body + 28)
        records_size = _u64(buf, pos)
        records_start = pos + 8
        if compression == 'zstd':
            records = zstd.decompress(buf[records_start:records_start + records_size])
            source, base = 1, inflated_size
            inflated.append(records)
            inflated_size += len(records)
            size = len(records)
        elif compression:
            raise _UnindexedError(f'chunk compression {compression!r}')
        else:
            source, base = 0, records_start
            size = min(records_size, len(buf) - records_start)
        if size != uncompressed_size:
            msg = f'{path}: chunk at byte {start} holds {size} of {uncompressed_size} bytes'
            raise BagError(msg)
        if not chunk['index_offsets']:
            if chunk['empty']:
                continue  # schema and channel records only (rosbags' last chunk)
            raise _UnindexedError('chunk without message indexes')
        for cid, offset in chunk['index_offsets'].items():
            if cid not in wanted:
                continue
            if buf[offset] != 0x07:
                raise _UnindexedError(f'message index at byte {offset} has opcode '
                                      f'{buf[offset]:#x}')
            count = int.from_bytes(buf[offset + 11:offset + 15], 'little') // 16
            if count:
                pairs = np.frombuffer(buf, dtype='<u8', count=2 * count,
                                      offset=offset + 15).reshape(count, 2)
                found.setdefault((cid, source), []).append(
                    (pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.intp) + base))
    arrays = (np.frombuffer(buf, dtype=np.uint8),
              np.frombuffer(b''.join(inflated), dtype=np.uint8))
    for (cid, source), pieces in found.items():
        data = arrays[source]
        log_ns = np.concatenate([p[0] for p in pieces])
        rec = np.concatenate([p[1] for p in pieces])
        if rec.size and int(rec.max()) + 31 > data.size:
            msg = f'{path}: message index of channel {cid} points past the chunk data'
            raise BagError(msg)
        header = _gather(data, rec, 11)
        lengths = np.ascontiguousarray(header[:, 1:9]).view('<u8')[:, 0].astype(np.intp)
        channel = np.ascontiguousarray(header[:, 9:11]).view('<u2')[:, 0]
        if np.any(header[:, 0] != 0x05) or np.any(channel != cid):
            msg = f'{path}: message index of channel {cid} points at other records'
            raise BagError(msg)
        sizes = lengths - 22
        if np.any(rec + 9 + lengths > data.size) or np.any(sizes < 0):
            msg = f'{path}: a message record of channel {cid} overruns its chunk'
            raise BagError(msg)
        collector = collectors[channels[cid]]
        for size_value in np.unique(sizes):
            sel = np.flatnonzero(sizes == size_value)
            begin = rec[sel] + 9 + 22
            rows = _gather(data, begin, int(size_value))
            collector.add_rows(log_ns[sel], rows)


# -- sqlite3 route -------------------------------------------------------------------------

def _read_sqlite(path: Path, collectors: Mapping[str, _Collector]) -> None:
    try:
        conn = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
    except sqlite3.Error as err:
        msg = f'cannot open {path}: {err}'
        raise BagError(msg) from err
    try:
        topic_of = {int(i): str(n) for i, n in conn.execute('SELECT id, name FROM topics')}
        times: dict[int, list[int]] = {i: [] for i in topic_of}
        datas: dict[int, list[bytes]] = {i: [] for i in topic_of}
        for topic_id, stamp, data in conn.execute(
                'SELECT topic_id, timestamp, data FROM messages ORDER BY id'):
            times[topic_id].append(stamp)
            datas[topic_id].append(data)
    except (sqlite3.Error, KeyError) as err:
        msg = f'cannot read messages of {path}: {err!r}'
        raise BagError(msg) from err
    finally:
        conn.close()
    for topic_id, topic in topic_of.items():
        if topic in collectors:
            collectors[topic].add_messages(times[topic_id], datas[topic_id])


# -- loading -------------------------------------------------------------------------------

def _leading_type(reader: AnyReader, msgtype: str) -> str | None:
    try:
        fields = reader.typestore.fielddefs[msgtype][1]
    except KeyError:
        return None
    if not fields:
        return None
    kind = fields[0][1]
    return kind[1] if isinstance(kind[1], str) else None


def _namespace(topics: Iterable[str], metadata: Mapping[str, MetadataValue]) -> str:
    configured = metadata.get('namespace')
    if isinstance(configured, str) and configured.startswith('/'):
        return configured
    suffix = '/' + ENCODER_COUNTS.name
    for name in topics:
        if name.endswith(suffix):
            return name[:-len(suffix)] or '/'
    return NAMESPACE


def load_run(bag_path: str | Path, *, reader: str = 'auto') -> RunData:
    """Read a bag into numpy arrays per topic.

    Parameters
    ----------
    bag_path : str or Path
        The rosbag2 folder.
    reader : {'auto', 'anyreader'}
        ``auto`` takes the fast MCAP/sqlite3 route where the bag allows it;
        ``anyreader`` forces rosbags' message iterator.

    Returns
    -------
    RunData

    Raises
    ------
    BagError
        If the path is no readable bag or a message cannot be decoded.
    """
    if reader not in READERS:
        msg = f'reader = {reader!r} is not one of {", ".join(READERS)}'
        raise BagError(msg)
    path = Path(bag_path)
    info = read_bag_info(path)
    metadata = run_metadata(path, info)
    storage = str(info.get('storage_identifier', ''))
    compression = str(info.get('compression_mode') or '').lower()
    try:
        with AnyReader([path]) as any_reader:
            collectors = {
                conn.topic: _Collector(conn.topic, conn.msgtype,
                                       _leading_type(any_reader, conn.msgtype)
                                       in _STAMPED_FIRST_FIELDS)
                for conn in any_reader.connections}
            files = [path / Path(f).name for f in info.get('relative_file_paths') or []]
            route = 'anyreader'
            if reader == 'auto' and compression in ('', 'none') and storage == 'sqlite3':
                for file in files:
                    _read_sqlite(file, collectors)
                route = 'sqlite3'
            elif reader == 'auto' and compression in ('', 'none') and storage == 'mcap':
                try:
                    for file in files:
                        _read_mcap(file, collectors)
                    route = 'mcap'
                except _UnindexedError as why:
                    _LOG.info('%s: generic reader (%s)', path, why)
                    for collector in collectors.values():
                        collector.blocks.clear()
            if route == 'anyreader':
                _read_generic(any_reader, collectors)
    except (AnyReaderError, ReaderError, struct.error, IndexError, ValueError) as err:
        if isinstance(err, BagError):
            raise
        msg = f'cannot read bag {path}: {err}'
        raise BagError(msg) from err
    except FileNotFoundError as err:
        msg = f'cannot read bag {path}: {err}'
        raise BagError(msg) from err
    topics = {name: c.series() for name, c in collectors.items()}
    namespace = _namespace(topics, metadata)
    wall, origin = _time_axis(topics, namespace)
    label = metadata.get('label')
    return RunData(path=path, name=str(label) if label else path.name, metadata=metadata,
                   storage=storage, reader=route, namespace=namespace, topics=topics,
                   stamps_are_wall_time=wall, time_origin_ns=origin)


def _read_generic(any_reader: AnyReader, collectors: Mapping[str, _Collector]) -> None:
    times: dict[str, list[int]] = {name: [] for name in collectors}
    datas: dict[str, list[bytes]] = {name: [] for name in collectors}
    for conn, log_ns, raw in any_reader.messages():
        times[conn.topic].append(log_ns)
        datas[conn.topic].append(bytes(raw))
    for name, collector in collectors.items():
        collector.add_messages(times[name], datas[name])


def _time_axis(topics: Mapping[str, TopicSeries], namespace: str) -> tuple[bool, int]:
    prefix = namespace.rstrip('/') + '/'
    loop = [s for name, s in topics.items()
            if name.startswith(prefix) and s.stamp_ns is not None and s.count]
    if not loop:
        return False, 0
    encoder = topics.get(prefix + ENCODER_COUNTS.name)
    reference = encoder if encoder is not None and encoder.count else loop[0]
    assert reference.stamp_ns is not None
    offset_s = np.abs(reference.log_time_ns - reference.stamp_ns) * 1e-9
    wall = bool(np.median(offset_s) <= WALL_TIME_THRESHOLD_S)
    if not wall:
        return False, 0
    return True, int(min(int(s.stamp_ns.min()) for s in loop if s.stamp_ns is not None))
