"""A chunked MCAP storage file (``ros2`` profile) that knows which bytes reached the OS.

Records are serialised with the ``mcap`` library's record classes; messages and message
indexes, the per-message work, are packed here. The file is written through one
unbuffered descriptor, every write whole or raising ``OSError``, so after each
:meth:`McapStorage.flush` the file ends on a record boundary (``durable_size``) and the
messages behind that boundary are exactly the ones counted in ``durable_counts``.

Layout (MCAP spec, mcap.dev/spec): magic, Header; Schema and Channel records in the data
section as topics are added; one Chunk (optionally zstd-compressed) and its Message Index
records per flush; at :meth:`McapStorage.finish` a Metadata record ``rosbag2`` (the
``serialized_metadata`` rosbag2 embeds), Data End, the summary (schemas, channels,
statistics, chunk indexes, metadata index, summary offsets), Footer, magic.

After a failed write :meth:`McapStorage.discard_pending` truncates the torn bytes away.
:meth:`McapStorage.finish` then writes the summary, or, when that does not fit, an empty
summary (Data End and a Footer without summary: readers scan the file), or leaves the file
at its last record boundary for ``repair``.
"""

from __future__ import annotations

from array import array
from collections.abc import Mapping
import os
from pathlib import Path
import struct
import sys
import zlib

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
import zstandard

MAGIC = b'\x89MCAP0\r\n'
PROFILE = 'ros2'
LIBRARY = 'cip_ros'
COMPRESSIONS = ('none', 'zstd')
DEFAULT_ZSTD_LEVEL = 1
"""zstd level of compressed chunks (rosbag2's ``zstd_fast`` preset uses the fastest)."""

_MESSAGE_HEADER = struct.Struct('<BQHIQQ')  # opcode, length, channel, sequence, log, publish
_CHUNK_HEADER = struct.Struct('<BQQQQI')  # opcode, length, start, end, size, crc
_INDEX_HEADER = struct.Struct('<BQHI')  # opcode, length, channel, records length

FINISHED_INDEXED = 'indexed'
FINISHED_UNINDEXED = 'unindexed'
FINISHED_TORN = 'torn'


class StorageFile:
    """An unbuffered, append-only file whose writes are whole or raise ``OSError``.

    ``os.write`` may write part of a buffer (a full disk, a file size limit); the rest
    is retried until it goes or the system call fails.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        self.size = 0
        """Bytes written so far (the offset of the next write)."""

    def write_all(self, data: bytes | bytearray | memoryview) -> None:
        """Append ``data``; on ``OSError`` part of it may be in the file (see ``size``)."""
        view = memoryview(data).cast('B')
        while view.nbytes:
            written = os.write(self._fd, view)
            self.size += written
            view = view[written:]

    def truncate(self, size: int) -> None:
        """Cut the file back to ``size`` bytes (frees the space of the bytes after it)."""
        os.ftruncate(self._fd, size)
        os.lseek(self._fd, size, os.SEEK_SET)
        self.size = size

    def close(self) -> None:
        """Close the descriptor (harmless twice)."""
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


def _uint64_le(values: list[int]) -> bytes:
    packed = array('Q', values)
    if sys.byteorder != 'little':  # pragma: no cover
        packed.byteswap()
    return packed.tobytes()


def _record(record: Header | Schema | Channel | Metadata | DataEnd | Footer | ChunkIndex
            ) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    data: bytes = builder.end()  # type: ignore[no-untyped-call]
    return data


class McapStorage:
    """Write one MCAP file of the ``ros2`` profile.

    Parameters
    ----------
    path : Path
        The file to create; it must not exist.
    compression : {'none', 'zstd'}
        Chunk compression.
    zstd_level : int
        zstd compression level of the chunks.

    Raises
    ------
    OSError
        If the file cannot be created or its header not written.
    ValueError
        On an unknown compression.
    """

    def __init__(self, path: Path, *, compression: str = 'none',
                 zstd_level: int = DEFAULT_ZSTD_LEVEL) -> None:
        if compression not in COMPRESSIONS:
            msg = f'compression {compression!r} is not one of {", ".join(COMPRESSIONS)}'
            raise ValueError(msg)
        self.compression = compression
        self._compressor = (zstandard.ZstdCompressor(level=zstd_level)
                            if compression == 'zstd' else None)
        self.file = StorageFile(path)
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        # The summary's chunk indexes, one per chunk for the life of the file, kept as
        # their serialised records (about 170 bytes each; the record objects take 900).
        self._chunk_indexes = bytearray()
        self._chunk_count = 0
        self._pending = bytearray()
        self._pending_index: dict[int, list[int]] = {}
        self.durable_counts: dict[int, int] = {}
        """Messages per channel in the complete chunks of the file."""
        self.durable_start_ns: int | None = None
        self.durable_end_ns: int | None = None
        self.durable_size = 0
        """End of the last complete record: what the file holds if nothing else goes."""
        try:
            self._append(MAGIC + _record(Header(profile=PROFILE, library=LIBRARY)))
        except OSError:
            self.file.close()
            raise

    # -- definitions ---------------------------------------------------------------------

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Write a Schema record (``ros2msg`` definition); returns its id.

        Raises
        ------
        OSError
            If the record cannot be written (the file is cut back to the last boundary).
        """
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._append(_record(schema))
        self._schemas[schema.id] = schema
        return schema.id

    def add_channel(self, topic: str, schema_id: int, metadata: Mapping[str, str],
                    message_encoding: str = 'cdr') -> int:
        """Write a Channel record; returns its id.

        Raises
        ------
        OSError
            If the record cannot be written (the file is cut back to the last boundary).
        """
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata))
        self._append(_record(channel))
        self._channels[channel.id] = channel
        self.durable_counts[channel.id] = 0
        return channel.id

    # -- messages ------------------------------------------------------------------------

    @property
    def pending_messages(self) -> int:
        """Messages written since the last flush (in memory)."""
        return sum(len(entries) for entries in self._pending_index.values()) // 2

    def pending_counts(self) -> dict[int, int]:
        """Messages per channel since the last flush."""
        return {cid: len(entries) // 2 for cid, entries in self._pending_index.items()}

    def write(self, channel_id: int, log_time_ns: int, data: bytes | memoryview) -> None:
        """Add one message to the pending chunk, or nothing of it.

        An exception raised in the middle (a ``KeyboardInterrupt`` from SIGINT lands in
        whatever bytecode runs) takes the partial record and its index entry out again,
        so the chunk never holds an entry without its record.
        """
        record = _MESSAGE_HEADER.pack(Opcode.MESSAGE, 22 + len(data), channel_id, 0,
                                      log_time_ns, log_time_ns) + data
        pending = self._pending
        entries = self._pending_index.setdefault(channel_id, [])
        start, count = len(pending), len(entries)
        try:
            pending += record
            entries.extend((log_time_ns, start))
        except BaseException:
            del pending[start:]
            del entries[count:]
            raise

    def flush(self) -> bool:
        """Write the pending messages as one chunk and its message indexes.

        Returns
        -------
        bool
            Whether a chunk was written (False when nothing was pending).

        Raises
        ------
        OSError
            If the chunk cannot be written; the pending messages stay pending and the
            file may end in a torn chunk until :meth:`discard_pending`.
        """
        if not self._pending:
            return False
        index = {cid: entries for cid, entries in self._pending_index.items() if entries}
        logs = [entries[0::2] for entries in index.values()]
        start_ns = min(min(t) for t in logs)
        end_ns = max(max(t) for t in logs)
        data = bytes(self._pending)
        stored = self._compressor.compress(data) if self._compressor is not None else data
        compression = 'zstd' if self._compressor is not None else ''
        body_size = 8 * 3 + 4 + 4 + len(compression) + 8 + len(stored)
        chunk = b''.join((_CHUNK_HEADER.pack(Opcode.CHUNK, body_size, start_ns, end_ns,
                                             len(data), zlib.crc32(data)),
                          struct.pack('<I', len(compression)), compression.encode(),
                          struct.pack('<Q', len(stored)), stored))
        chunk_start = self.file.size
        offsets: dict[int, int] = {}
        parts = [chunk]
        position = chunk_start + len(chunk)
        for cid, entries in index.items():
            pairs = _uint64_le(entries)
            record = _INDEX_HEADER.pack(Opcode.MESSAGE_INDEX, 6 + len(pairs), cid,
                                        len(pairs)) + pairs
            offsets[cid] = position
            position += len(record)
            parts.append(record)
        self._append(b''.join(parts), keep_torn=True)
        self._chunk_indexes += _record(ChunkIndex(
            message_start_time=start_ns, message_end_time=end_ns,
            chunk_start_offset=chunk_start, chunk_length=len(chunk),
            message_index_offsets=offsets, message_index_length=position - chunk_start -
            len(chunk), compression=compression, compressed_size=len(stored),
            uncompressed_size=len(data)))
        self._chunk_count += 1
        for cid, entries in index.items():
            self.durable_counts[cid] = self.durable_counts.get(cid, 0) + len(entries) // 2
        self.durable_start_ns = start_ns if self.durable_start_ns is None else min(
            self.durable_start_ns, start_ns)
        self.durable_end_ns = end_ns if self.durable_end_ns is None else max(
            self.durable_end_ns, end_ns)
        self._clear_pending()
        return True

    def discard_pending(self) -> int:
        """Drop the pending messages and cut the file back to ``durable_size``.

        Returns
        -------
        int
            Messages dropped.

        Raises
        ------
        OSError
            If the file cannot be truncated.
        """
        dropped = self.pending_messages
        self._clear_pending()
        if self.file.size != self.durable_size:
            self.file.truncate(self.durable_size)
        return dropped

    # -- the end -------------------------------------------------------------------------

    def finish(self, metadata: Mapping[str, str] | None = None) -> str:
        """Write the pending chunk, the metadata record and the summary; close the file.

        Parameters
        ----------
        metadata : mapping, optional
            Key-value pairs of the ``rosbag2`` metadata record (``serialized_metadata``).

        Returns
        -------
        str
            ``indexed`` (complete file with summary), ``unindexed`` (complete file whose
            footer names no summary: readers scan it) or ``torn`` (the file ends after its
            last complete chunk, without footer: ``repair`` completes it). The last two
            happen when the disk takes no more bytes.
        """
        try:
            return self._finish(metadata)
        finally:
            self.file.close()

    def _finish(self, metadata: Mapping[str, str] | None) -> str:
        try:
            try:
                self.flush()
            except OSError:
                self.discard_pending()
                raise
            self._write_summary(metadata)
            return FINISHED_INDEXED
        except OSError:
            pass
        try:
            self.file.truncate(self.durable_size)
            self.file.write_all(_record(DataEnd(data_section_crc=0)) + _record(
                Footer(summary_start=0, summary_offset_start=0, summary_crc=0)) + MAGIC)
            return FINISHED_UNINDEXED
        except OSError:
            pass
        try:
            self.file.truncate(self.durable_size)
        except OSError:
            pass
        return FINISHED_TORN

    def close(self) -> None:
        """Close the file without writing anything more."""
        self.file.close()

    def _write_summary(self, metadata: Mapping[str, str] | None) -> None:
        data_end = bytearray()
        metadata_indexes: list[MetadataIndex] = []
        if metadata is not None:
            record = _record(Metadata(name='rosbag2', metadata=dict(metadata)))
            metadata_indexes.append(MetadataIndex(offset=self.file.size, length=len(record),
                                                  name='rosbag2'))
            data_end += record
        data_end += _record(DataEnd(data_section_crc=0))
        summary_start = self.file.size + len(data_end)
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list[Schema] | list[Channel] | list[Statistics] |
                  list[MetadataIndex] | bytearray) -> None:
            begin = builder.count
            if isinstance(records, bytearray):  # records already serialised
                builder.write(records)
            else:
                for item in records:
                    item.write(builder)
            if records:
                offsets.append(SummaryOffset(group_opcode=opcode,
                                             group_start=summary_start + begin,
                                             group_length=builder.count - begin))

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [self._statistics(len(metadata_indexes))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, metadata_indexes)
        offset_start = summary_start + builder.count
        for item in offsets:
            item.write(builder)
        summary = builder.end()  # type: ignore[no-untyped-call]
        crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 20, summary_start,
                                     offset_start), zlib.crc32(summary))
        footer = _record(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                                summary_crc=crc))
        self.file.write_all(bytes(data_end) + summary + footer + MAGIC)
        self.durable_size = self.file.size

    def _statistics(self, metadata_count: int) -> Statistics:
        total = sum(self.durable_counts.values())
        return Statistics(
            message_count=total, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=metadata_count, chunk_count=self._chunk_count,
            message_start_time=self.durable_start_ns or 0,
            message_end_time=self.durable_end_ns or 0,
            channel_message_counts=dict(sorted(self.durable_counts.items())))

    def _append(self, data: bytes, *, keep_torn: bool = False) -> None:
        """Write whole records; without ``keep_torn`` a failure cuts the file back."""
        if self.file.size != self.durable_size:
            self.file.truncate(self.durable_size)
        try:
            self.file.write_all(data)
        except OSError:
            if not keep_torn:
                try:
                    self.file.truncate(self.durable_size)
                except OSError:
                    pass
            raise
        self.durable_size = self.file.size

    def _clear_pending(self) -> None:
        self._pending = bytearray()
        self._pending_index = {}
