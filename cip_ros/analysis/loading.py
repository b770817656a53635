"""Open a recorded run (a rosbag2 folder) and stream its messages by the fastest route.

``load_run`` reads metadata.yaml, the run metadata and the storage index (the MCAP
summary, or the sqlite3 ``topics`` table) and picks the route the messages will take:

``mcap``
    Chunks located through the MCAP summary, a span of them at a time, and their
    messages through the per-chunk message indexes (:mod:`cip_ros.analysis.mcap_index`);
    zstd-compressed chunks included.
``sqlite3``
    One ``SELECT`` over the messages table, a block of rows at a time
    (:mod:`cip_ros.analysis.sqlite_route`).
``anyreader``
    rosbags' ``AnyReader``, one message at a time: bags compressed by
    rosbag2_compression, MCAP files without summary or message indexes, and the
    reference the fast routes are tested against.

Every route yields bounded batches in storage order, so memory does not grow with the
length of the bag; :mod:`cip_ros.analysis.records` decodes them and gathers one topic
into numpy arrays when asked.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
import logging
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cip_ros.analysis import mcap_index, sqlite_route
from cip_ros.analysis.decoding import (
    Batch,
    raw_from_bytes,
    RawMessages,
    STAMPED_FIRST_FIELDS,
    TopicRequest,
)
from cip_ros.analysis.metadata import (
    declared_time_base,
    guess_time_base,
    HEURISTIC_SAMPLES,
    loop_namespace,
    TimeBase,
)
from cip_ros.analysis.model import RunData
from cip_ros.analysis.records import iter_decoded, TopicInfo
from cip_ros.bags.errors import BagError
from cip_ros.bags.metadata import read_bag_info, run_metadata
from cip_ros.graph.topics import ENCODER_COUNTS

_LOG = logging.getLogger(__name__)

READERS = ('auto', 'anyreader')
DEFAULT_BATCH_BYTES = 16 << 20
"""Message bytes a route reads at a time (MCAP: a span of chunks; sqlite3: rows)."""

_KNOWN_FIRST_FIELDS = {
    'sensor_msgs/msg/JointState': 'std_msgs/msg/Header',
    'geometry_msgs/msg/AccelStamped': 'std_msgs/msg/Header',
    'diagnostic_msgs/msg/DiagnosticArray': 'std_msgs/msg/Header',
    'rosgraph_msgs/msg/Clock': 'builtin_interfaces/msg/Time',
}


# -- routes --------------------------------------------------------------------------------

class McapRoute:
    """Batches of the fast MCAP route."""

    name = 'mcap'

    def __init__(self, files: list[Path], summaries: list[mcap_index.Summary],
                 batch_bytes: int) -> None:
        self.files = files
        self.summaries = summaries
        self.batch_bytes = batch_bytes

    def batches(self, requests: Mapping[str, TopicRequest]) -> Iterator[Batch]:
        """Raw messages of the requested topics, a span of chunks at a time."""
        ordinal = 0
        for path, summary in zip(self.files, self.summaries, strict=True):
            wanted = {cid: (t, requests[t].mode) for cid, t in summary.topics.items()
                      if t in requests}
            yield from mcap_index.iter_batches(path, summary, wanted, self.batch_bytes,
                                               ordinal)
            ordinal += len(summary.chunks)


class SqliteRoute:
    """Batches of the fast sqlite3 route."""

    name = 'sqlite3'

    def __init__(self, files: list[Path], topics: list[dict[int, tuple[str, str, str, str]]],
                 batch_bytes: int) -> None:
        self.files = files
        self.topics = topics
        self.batch_rows = max(1000, batch_bytes // 512)

    def batches(self, requests: Mapping[str, TopicRequest]) -> Iterator[Batch]:
        """Raw messages of the requested topics, a block of rows at a time."""
        for path, topics in zip(self.files, self.topics, strict=True):
            wanted = {i: t[0] for i, t in topics.items() if t[0] in requests}
            yield from sqlite_route.iter_batches(path, wanted, self.batch_rows)


class AnyReaderRoute:
    """Batches of rosbags' ``AnyReader`` (one message at a time underneath)."""

    name = 'anyreader'

    def __init__(self, path: Path, batch_bytes: int) -> None:
        self.path = path
        self.batch_messages = max(1000, batch_bytes // 512)

    def batches(self, requests: Mapping[str, TopicRequest]) -> Iterator[Batch]:
        """Raw messages of the requested topics, ``batch_messages`` at a time."""
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag2 import ReaderError

        try:
            with AnyReader([self.path]) as reader:
                connections = [c for c in reader.connections if c.topic in requests]
                pending: dict[str, tuple[list[int], list[int], list[bytes]]] = {}
                for seq, (conn, log_ns, raw) in enumerate(reader.messages(connections)):
                    times, order, datas = pending.setdefault(conn.topic, ([], [], []))
                    times.append(log_ns)
                    order.append(seq)
                    datas.append(bytes(raw))
                    if seq % self.batch_messages == self.batch_messages - 1:
                        yield _batch_of(pending)
                        pending = {}
                if pending:
                    yield _batch_of(pending)
        except (AnyReaderError, ReaderError, ValueError, IndexError) as err:
            msg = f'cannot read bag {self.path}: {err}'
            raise BagError(msg) from err


def _batch_of(pending: Mapping[str, tuple[list[int], list[int], list[bytes]]]
              ) -> dict[str, list[RawMessages]]:
    return {topic: list(raw_from_bytes(*lists)) for topic, lists in pending.items()}


# -- the catalogue -------------------------------------------------------------------------

def first_field_type(msgtype: str, encoding: str, msgdef: str) -> str | None:
    """Type of a message type's first field, from its definition text (``ros2msg``)."""
    known = _KNOWN_FIRST_FIELDS.get(msgtype)
    if known is not None:
        return known
    if encoding != 'ros2msg':
        return None
    for line in msgdef.splitlines():
        text = line.split('#', 1)[0].strip()
        if not text or text.startswith('='):
            continue
        if '=' in text.split(maxsplit=1)[-1].split(maxsplit=1)[-1]:
            continue  # a constant, not a field
        kind = text.split()[0].split('[')[0]
        if kind == 'Header':
            return 'std_msgs/msg/Header'
        if kind.count('/') == 1:
            package, name = kind.split('/')
            return f'{package}/msg/{name}'
        return kind
    return None


def _metadata_counts(info: Mapping[str, Any]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for item in info.get('topics_with_message_count') or []:
        try:
            counts[str(item['topic_metadata']['name'])] = int(item['message_count'])
        except (KeyError, TypeError, ValueError):
            continue
    return counts


def _mcap_route(files: list[Path], counts: Mapping[str, int],
                batch_bytes: int) -> tuple[McapRoute, dict[str, TopicInfo]]:
    summaries = [mcap_index.read_summary(path) for path in files]
    catalogue: dict[str, TopicInfo] = {}
    totals: dict[str, int] = {}
    for summary in summaries:
        for cid, topic in summary.topics.items():
            msgtype, encoding, msgdef = summary.schemas[cid]
            count = summary.counts.get(cid, 0) if summary.counts is not None else \
                counts.get(topic, 0)
            totals[topic] = totals.get(topic, 0) + count
            catalogue[topic] = TopicInfo(topic, msgtype, totals[topic], first_field_type(
                msgtype, encoding, msgdef) in STAMPED_FIRST_FIELDS)
    return McapRoute(files, summaries, batch_bytes), catalogue


def _sqlite_route(files: list[Path], counts: Mapping[str, int],
                  batch_bytes: int) -> tuple[SqliteRoute, dict[str, TopicInfo]]:
    topics = [sqlite_route.read_topics(path) for path in files]
    catalogue = {name: TopicInfo(name, msgtype, counts.get(name, 0), first_field_type(
        msgtype, encoding, msgdef) in STAMPED_FIRST_FIELDS)
        for table in topics for name, msgtype, encoding, msgdef in table.values()}
    return SqliteRoute(files, topics, batch_bytes), catalogue


def _anyreader_route(path: Path, batch_bytes: int) -> tuple[AnyReaderRoute,
                                                            dict[str, TopicInfo]]:
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag2 import ReaderError

    try:
        with AnyReader([path]) as reader:
            counts: dict[str, int] = {}
            for conn in reader.connections:
                counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
            catalogue = {conn.topic: TopicInfo(conn.topic, conn.msgtype, counts[conn.topic],
                                               _typestore_first_field(reader, conn.msgtype)
                                               in STAMPED_FIRST_FIELDS)
                         for conn in reader.connections}
    except (AnyReaderError, ReaderError, ValueError, IndexError, KeyError) as err:
        msg = f'cannot read bag {path}: {err}'
        raise BagError(msg) from err
    return AnyReaderRoute(path, batch_bytes), catalogue


def _typestore_first_field(reader: Any, msgtype: str) -> str | None:
    try:
        fields = reader.typestore.fielddefs[msgtype][1]
    except KeyError:
        return None
    if not fields:
        return None
    kind = fields[0][1]
    return kind[1] if isinstance(kind[1], str) else None


def _choose_route(path: Path, info: Mapping[str, Any], reader: str,
                  batch_bytes: int) -> tuple[McapRoute | SqliteRoute | AnyReaderRoute,
                                             dict[str, TopicInfo]]:
    storage = str(info.get('storage_identifier', ''))
    compression = str(info.get('compression_mode') or '').lower()
    files = [path / Path(str(f)).name for f in info.get('relative_file_paths') or []]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        msg = f'cannot read bag {path}: metadata.yaml lists {", ".join(missing)}, not there'
        raise BagError(msg)
    if reader == 'auto' and compression in ('', 'none') and files:
        counts = _metadata_counts(info)
        if storage == 'sqlite3':
            return _sqlite_route(files, counts, batch_bytes)
        if storage == 'mcap':
            try:
                return _mcap_route(files, counts, batch_bytes)
            except mcap_index.UnindexedError as why:
                _LOG.info('%s: generic reader (%s)', path, why)
    return _anyreader_route(path, batch_bytes)


# -- loading -------------------------------------------------------------------------------

def load_run(bag_path: str | Path, *, reader: str = 'auto',
             batch_bytes: int = DEFAULT_BATCH_BYTES) -> RunData:
    """Open a bag: metadata, topic index and time base (messages are read on demand).

    Parameters
    ----------
    bag_path : str or Path
        The rosbag2 folder.
    reader : {'auto', 'anyreader'}
        ``auto`` takes the fast MCAP/sqlite3 route where the bag allows it;
        ``anyreader`` forces rosbags' message iterator.
    batch_bytes : int
        Message bytes read at a time (bounds the memory of a pass over the bag).

    Returns
    -------
    RunData

    Raises
    ------
    BagError
        If the path is no readable bag.
    """
    if reader not in READERS:
        msg = f'reader = {reader!r} is not one of {", ".join(READERS)}'
        raise BagError(msg)
    if isinstance(batch_bytes, bool) or not isinstance(batch_bytes, int) or batch_bytes < 1:
        msg = f'batch_bytes = {batch_bytes!r} must be a positive int'
        raise BagError(msg)
    path = Path(bag_path)
    info = read_bag_info(path)
    metadata = run_metadata(path, info)
    route, catalogue = _choose_route(path, info, reader, batch_bytes)
    namespace = loop_namespace(catalogue, metadata)
    label = metadata.get('label')
    run = RunData(path=path, name=str(label) if label else path.name, metadata=metadata,
                  storage=str(info.get('storage_identifier', '')), route=route,
                  namespace=namespace, catalogue=catalogue,
                  time_base=TimeBase(stamps_wall=False, log_wall=True, source='heuristic'))
    declared = declared_time_base(metadata)
    run.time_base = declared if declared is not None else _heuristic_time_base(run)
    return run


def _heuristic_time_base(run: RunData) -> TimeBase:
    """The time-base heuristic over the first messages of the reference topic."""
    loop = run.loop_topics()
    encoder = run.topic_name(ENCODER_COUNTS)
    if not loop:
        return TimeBase(stamps_wall=False, log_wall=True, source='heuristic')
    reference = encoder if encoder in loop else loop[0]
    logs: list[NDArray[np.int64]] = []
    stamps: list[NDArray[np.int64]] = []
    seqs: list[NDArray[np.int64]] = []
    for decoded in iter_decoded(run, {reference: TopicRequest('stamps')}):
        for part in decoded.get(reference, []):
            if part.stamp_ns is not None:
                logs.append(part.log_ns)
                stamps.append(part.stamp_ns)
                seqs.append(part.seq)
        if sum(s.size for s in seqs) >= HEURISTIC_SAMPLES:
            break
    if not logs:
        return TimeBase(stamps_wall=False, log_wall=True, source='heuristic')
    first = np.argsort(np.concatenate(seqs), kind='stable')[:HEURISTIC_SAMPLES]
    return guess_time_base(np.concatenate(logs)[first], np.concatenate(stamps)[first])
