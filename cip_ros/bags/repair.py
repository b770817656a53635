"""Rebuild a complete, readable rosbag2 bag from what a killed or failed recorder left.

A SIGKILL leaves no metadata.yaml, a torn MCAP tail or an open sqlite3 transaction; a
full disk may leave an MCAP file without summary (its footer names none) or without
footer, and no metadata.yaml.

MCAP is read with ``mcap``'s non-seeking ``StreamReader`` (it never looks for the
footer or the summary) and stops at the first record that is cut short; every message of
the complete chunks before it is kept. An sqlite3 file is copied with its hot journal, so
SQLite rolls the unfinished transaction back and every committed message stays. Either
way the messages are written into a new bag ``DST`` with
:class:`~cip_ros.bags.writer.BagWriter`, with the topics' definitions and QoS profiles
and the run metadata of the sidecar ``run.yaml``. The report lists what the source
lacked (:attr:`RepairReport.source_problems`).

Command line::

    repair SRC [DST]     # DST defaults to SRC_repaired
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
import logging
from pathlib import Path
import shutil
import sqlite3
import struct
import tempfile
from typing import Any

from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.stream_reader import breakup_chunk, StreamReader
import yaml

from cip_ros.bags.errors import BagError
from cip_ros.bags.metadata import (
    custom_data_metadata,
    METADATA_FILE,
    METADATA_SIDECAR,
    MetadataValue,
    read_metadata_document,
    sidecar_metadata,
)
from cip_ros.bags.writer import BagWriter, type_hash_of
from cip_ros.core.errors import ConfigError
from cip_ros.core.paths import check_output_folder

_LOG = logging.getLogger(__name__)

SQLITE_COMPANIONS = ('-journal', '-wal', '-shm')
"""Files SQLite keeps beside a database; a hot journal must travel with it."""


@dataclass(frozen=True)
class RepairReport:
    """What :func:`repair_bag` recovered.

    Attributes
    ----------
    source, destination : Path
    storage : str
        ``mcap`` or ``sqlite3`` (the destination uses the source's storage).
    message_counts : dict of str to int
        Messages recovered per topic (topics without messages included).
    source_was_complete : bool
        The source had a metadata.yaml matching an intact, indexed storage file.
    discarded_bytes : int
        Bytes at the end of the MCAP file that held no complete chunk (0 for sqlite3).
    first_log_time_ns, last_log_time_ns : int or None
        Range of the recovered messages' log times.
    metadata : dict
        Run metadata carried over (from run.yaml or metadata.yaml ``custom_data``).
    source_problems : tuple of str
        What the source lacked, one phrase each (empty for a complete source).
    """

    source: Path
    destination: Path
    storage: str
    message_counts: dict[str, int]
    source_was_complete: bool
    discarded_bytes: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    metadata: dict[str, MetadataValue] = field(default_factory=dict)
    source_problems: tuple[str, ...] = ()

    @property
    def total_messages(self) -> int:
        """Messages recovered over all topics."""
        return sum(self.message_counts.values())

    def summary(self) -> str:
        """Human-readable lines: one per topic and a total."""
        width = max([len(t) for t in self.message_counts] + [5])
        lines = [f'repaired {self.source} -> {self.destination} ({self.storage})']
        for topic, count in self.message_counts.items():
            lines.append(f'  {topic:<{width}}  {count:>9d}')
        lines.append(f'  {"total":<{width}}  {self.total_messages:>9d}')
        if self.first_log_time_ns is not None and self.last_log_time_ns is not None:
            span = (self.last_log_time_ns - self.first_log_time_ns) * 1e-9
            lines.append(f'  log time span {span:.3f} s')
        if self.source_was_complete:
            lines.append('  the source was complete; copied as it is')
        for problem in self.source_problems:
            lines.append(f'  completed: {problem}')
        return '\n'.join(lines)


@dataclass
class _Stats:
    counts: dict[str, int] = field(default_factory=dict)
    first_ns: int | None = None
    last_ns: int | None = None

    def seen(self, topic: str, log_ns: int) -> None:
        self.counts[topic] += 1
        self.first_ns = log_ns if self.first_ns is None else min(self.first_ns, log_ns)
        self.last_ns = log_ns if self.last_ns is None else max(self.last_ns, log_ns)


def find_storage_file(src: Path) -> tuple[Path, str]:
    """The storage file of a bag folder (or the file itself) and its storage id.

    Raises
    ------
    BagError
        If ``src`` is neither an .mcap/.db3 file nor a folder holding exactly one.
    """
    if src.is_file():
        if src.suffix in ('.mcap', '.db3'):
            return src, 'mcap' if src.suffix == '.mcap' else 'sqlite3'
        msg = f'{src} is not a bag: expected a folder, an .mcap or a .db3 file'
        raise BagError(msg)
    if not src.is_dir():
        msg = f'bag {src} does not exist'
        raise BagError(msg)
    files = sorted(p for p in src.iterdir() if p.suffix in ('.mcap', '.db3') and p.is_file())
    if not files:
        msg = f'{src} is no bag: it holds no .mcap or .db3 storage file'
        raise BagError(msg)
    if len(files) > 1:
        msg = (f'{src} holds {len(files)} storage files ({", ".join(p.name for p in files)}); '
               f'repair one at a time by naming the file')
        raise BagError(msg)
    return files[0], 'mcap' if files[0].suffix == '.mcap' else 'sqlite3'


def _read_source_yaml(path: Path) -> tuple[Any, str | None]:
    """The parsed YAML of a source's metadata file, or None and the problem in one line.

    A damaged metadata file is what repair completes, not a reason to stop.
    """
    try:
        return read_metadata_document(path), None
    except BagError as err:
        return None, str(err)


@dataclass(frozen=True)
class _MetadataYaml:
    """A source's metadata.yaml, parsed once for everything repair takes from it.

    Attributes
    ----------
    present : bool
        The folder holds a metadata.yaml.
    document : Any
        Its parsed YAML (None when absent or unreadable).
    problem : str or None
        Why it could not be read.
    """

    present: bool
    document: Any = None
    problem: str | None = None

    @classmethod
    def read(cls, folder: Path) -> _MetadataYaml:
        """The metadata.yaml of ``folder``, whatever state it is in."""
        path = folder / METADATA_FILE
        if not path.exists():
            return cls(present=False)
        document, problem = _read_source_yaml(path)
        return cls(present=True, document=document, problem=problem)

    @property
    def info(self) -> dict[str, Any]:
        """Its rosbag2_bagfile_information, or {}."""
        if not isinstance(self.document, dict):
            return {}
        info = self.document.get('rosbag2_bagfile_information')
        return info if isinstance(info, dict) else {}


def _source_metadata(folder: Path, meta_yaml: _MetadataYaml
                     ) -> tuple[dict[str, MetadataValue], list[str]]:
    """Run metadata of the sidecar run.yaml, else of metadata.yaml custom_data.

    Also returns, as a source problem, why a run.yaml that is there could not be used.
    """
    sidecar = folder / METADATA_SIDECAR
    unusable = None
    if sidecar.exists():
        document, problem = _read_source_yaml(sidecar)
        typed = sidecar_metadata(document)
        if typed is not None:
            return typed, []
        unusable = f'an unusable {METADATA_SIDECAR} ({problem or "no custom_data mapping"})'
    metadata = custom_data_metadata(meta_yaml.info)
    if metadata is not None:
        return metadata, [f'{unusable}: the run metadata of metadata.yaml taken instead'] \
            if unusable else []
    return {}, [f'{unusable}: no run metadata carried over'] if unusable else []


def _source_qos(meta_yaml: _MetadataYaml) -> dict[str, str]:
    """Offered QoS text per topic from a surviving metadata.yaml (sqlite3 keeps its own)."""
    try:
        result: dict[str, str] = {}
        for item in meta_yaml.info.get('topics_with_message_count') or []:
            meta = item['topic_metadata']
            qos = meta.get('offered_qos_profiles')
            result[meta['name']] = qos if isinstance(qos, str) else yaml.safe_dump(qos or [])
        return result
    except (yaml.YAMLError, AttributeError, KeyError, TypeError):
        return {}


def _mcap_records(path: Path) -> Iterator[tuple[Any, int]]:
    """Records of an MCAP file and the byte offset after each; stops at a torn record."""
    with path.open('rb') as stream:
        reader = StreamReader(stream, emit_chunks=True, validate_crcs=True,
                              record_size_limit=1 << 30)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, struct.error, EOFError, ValueError) as err:
                _LOG.info('%s: stream ends at a torn record: %r', path, err)
                return
            yield record, stream.tell()


class _McapCopy:
    """Copies the schemas, channels and messages of MCAP records into a new bag."""

    def __init__(self, storage_file: Path, writer: BagWriter, qos: dict[str, str],
                 stats: _Stats) -> None:
        self.storage_file = storage_file
        self.writer = writer
        self.qos = qos
        self.stats = stats
        self.schemas: dict[int, Schema] = {}
        self.topics: dict[int, str] = {}

    def take(self, record: Any) -> None:
        """One record outside a chunk or out of one."""
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channel(record)
        elif isinstance(record, Message):
            topic = self.topics.get(record.channel_id)
            if topic is None:
                msg = f'{self.storage_file}: message of unknown channel {record.channel_id}'
                raise BagError(msg)
            self.writer.write(topic, record.log_time, record.data)
            self.stats.seen(topic, record.log_time)

    def chunk(self, record: Chunk) -> bool:
        """Copy a chunk's records; False when it is damaged (the stream ends there)."""
        if record.compression == '' and len(record.data) != record.uncompressed_size:
            return False  # cut short
        try:
            inner = breakup_chunk(record, validate_crc=True)
        except UnsupportedCompressionError as err:
            msg = f'{self.storage_file}: chunk compression {record.compression!r}: {err}'
            raise BagError(msg) from err
        except (McapError, struct.error, EOFError, ValueError) as err:
            _LOG.info('%s: dropping a damaged chunk: %r', self.storage_file, err)
            return False
        for item in inner:
            self.take(item)
        return True

    def channel(self, channel: Channel) -> None:
        """Add a channel's topic with its schema's definition and its QoS."""
        if channel.id in self.topics:
            return
        schema = self.schemas.get(channel.schema_id)
        if schema is None:
            msg = f'{self.storage_file}: channel {channel.topic} refers to unknown schema'
            raise BagError(msg)
        msgdef = schema.data.decode('utf-8')
        offered = self.qos.get(channel.topic)
        if offered is None:
            offered = channel.metadata.get('offered_qos_profiles') or None
        type_hash = channel.metadata.get('topic_type_hash') or None
        if type_hash is None and schema.encoding == 'ros2msg':
            try:
                type_hash = type_hash_of(schema.name, msgdef)
            except BagError:
                type_hash = None
        if type_hash is None:
            self.writer.add_topic(channel.topic, schema.name, offered)
        else:
            self.writer.add_topic(channel.topic, schema.name, offered, msgdef=msgdef,
                                  type_hash=type_hash)
        self.topics[channel.id] = channel.topic
        self.stats.counts[channel.topic] = 0


def _repair_mcap(storage_file: Path, writer: BagWriter, qos: dict[str, str],
                 stats: _Stats) -> tuple[list[str], int]:
    """Copy every message of the complete chunks; return what the file lacked, bytes lost."""
    copy = _McapCopy(storage_file, writer, qos, stats)
    good_end = 0
    footer: Footer | None = None
    for record, end in _mcap_records(storage_file):
        if isinstance(record, Chunk):
            if not copy.chunk(record):
                break
        elif isinstance(record, Footer):
            footer = record
        elif not isinstance(record, DataEnd):
            copy.take(record)
        good_end = end
    if footer is None:
        lost = max(0, storage_file.stat().st_size - good_end)
        return [f'{storage_file.name} had no footer (a torn tail of {lost} bytes '
                f'discarded)'], lost
    if not footer.summary_start:
        return [f'{storage_file.name} had no summary (no index)'], 0
    return [], 0


def _repair_sqlite(storage_file: Path, writer: BagWriter, stats: _Stats) -> list[str]:
    """Copy every committed message; return what the file lacked."""
    problems = []
    with tempfile.TemporaryDirectory(prefix='cip_repair_') as tmp:
        copy = Path(tmp) / storage_file.name
        shutil.copy2(storage_file, copy)
        for suffix in SQLITE_COMPANIONS:
            companion = storage_file.with_name(storage_file.name + suffix)
            if companion.exists():
                shutil.copy2(companion, copy.with_name(copy.name + suffix))
                if suffix == '-journal':
                    problems.append(f'{storage_file.name} had an unfinished transaction '
                                    f'(rolled back)')
        try:
            conn = sqlite3.connect(str(copy))  # opening rolls a hot journal back
            try:
                names = _copy_sqlite_topics(conn, writer, stats)
                for topic_id, log_ns, data in conn.execute(
                        'SELECT topic_id, timestamp, data FROM messages ORDER BY id'):
                    topic = names.get(int(topic_id))
                    if topic is not None:
                        writer.write(topic, int(log_ns), bytes(data))
                        stats.seen(topic, int(log_ns))
            finally:
                conn.close()
        except sqlite3.Error as err:
            msg = f'cannot read sqlite3 bag file {storage_file}: {err}'
            raise BagError(msg) from err
    return problems


def _copy_sqlite_topics(conn: sqlite3.Connection, writer: BagWriter,
                        stats: _Stats) -> dict[int, str]:
    """Add the database's topics to ``writer``; returns topic id -> name."""
    definitions = {str(t): (str(e), str(d), str(h)) for t, e, d, h in conn.execute(
        'SELECT topic_type, encoding, encoded_message_definition, '
        'type_description_hash FROM message_definitions')}
    names: dict[int, str] = {}
    for topic_id, name, msgtype, qos in conn.execute(
            'SELECT id, name, type, offered_qos_profiles FROM topics ORDER BY id'):
        encoding, msgdef, type_hash = definitions.get(msgtype, ('', '', ''))
        if encoding == 'ros2msg' and msgdef and type_hash:
            writer.add_topic(name, msgtype, qos or None, msgdef=msgdef, type_hash=type_hash)
        else:
            writer.add_topic(name, msgtype, qos or None)
        names[int(topic_id)] = str(name)
        stats.counts[str(name)] = 0
    return names


def _metadata_problems(meta_yaml: _MetadataYaml, counts: dict[str, int]) -> list[str]:
    """How a source's metadata.yaml disagrees with the messages recovered."""
    if not meta_yaml.present:
        return ['no metadata.yaml']
    if meta_yaml.problem is not None:
        return [f'an unreadable metadata.yaml ({meta_yaml.problem})']
    try:
        info = (meta_yaml.document or {}).get('rosbag2_bagfile_information') or {}
        claimed = {str(item['topic_metadata']['name']): int(item['message_count'])
                   for item in info.get('topics_with_message_count') or []}
    except (AttributeError, KeyError, TypeError, ValueError) as err:
        return [f'an unreadable metadata.yaml ({type(err).__name__}: {err})']
    return [f'metadata.yaml claimed {claimed.get(topic, 0)} messages of {topic}, the file '
            f'holds {count}' for topic, count in counts.items()
            if claimed.get(topic, 0) != count]


def default_destination(src: Path) -> Path:
    """``SRC_repaired`` beside the source folder."""
    folder = src if src.is_dir() else src.parent
    return folder.with_name(folder.name + '_repaired')


def repair_bag(src: str | Path, dst: str | Path | None = None) -> RepairReport:
    """Rebuild a complete bag from a (possibly killed) recording.

    Parameters
    ----------
    src : str or Path
        The bag folder (or its .mcap/.db3 file) as a killed recorder left it; an intact
        bag is copied as it is.
    dst : str or Path, optional
        New bag folder to create (default: ``SRC_repaired``); it must not exist.

    Returns
    -------
    RepairReport

    Raises
    ------
    BagError
        If ``src`` holds no bag, ``dst`` exists, or the storage file cannot be read.
    """
    source = Path(src)
    storage_file, storage = find_storage_file(source)
    destination = Path(dst) if dst is not None else default_destination(source)
    if destination.exists() or destination.is_symlink():
        msg = f'repair destination {destination} exists already; name a new folder'
        raise BagError(msg)
    try:
        check_output_folder(destination, 'repair destination')
    except ConfigError as err:
        raise BagError(str(err)) from err
    folder = storage_file.parent
    meta_yaml = _MetadataYaml.read(folder)
    metadata, lost = _source_metadata(folder, meta_yaml)
    stats = _Stats()
    try:
        with BagWriter(destination, storage=storage) as writer:
            if metadata:
                writer.set_metadata(metadata)
            if storage == 'mcap':
                problems, discarded = _repair_mcap(storage_file, writer,
                                                   _source_qos(meta_yaml), stats)
            else:
                problems, discarded = _repair_sqlite(storage_file, writer, stats), 0
    except BagError:
        shutil.rmtree(destination, ignore_errors=True)
        raise
    if storage == 'mcap' and not stats.counts and discarded:
        shutil.rmtree(destination, ignore_errors=True)
        msg = (f'{storage_file} holds no complete MCAP chunk: the recorder was killed before '
               f'its first flush, nothing to recover')
        raise BagError(msg)
    problems = _metadata_problems(meta_yaml, stats.counts) + lost + problems
    return RepairReport(
        source=source, destination=destination, storage=storage,
        message_counts=dict(stats.counts), source_was_complete=not problems,
        discarded_bytes=discarded, first_log_time_ns=stats.first_ns,
        last_log_time_ns=stats.last_ns, metadata=metadata, source_problems=tuple(problems))
