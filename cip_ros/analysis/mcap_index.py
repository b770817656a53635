"""The fast MCAP route: the summary's chunk index, then messages a span of chunks at a time.

:func:`read_summary` reads the footer and the summary section only (schemas, channels,
statistics, chunk indexes; spec: mcap.dev/spec). :func:`iter_batches` then reads
consecutive chunks with their message index records, at least ``batch_bytes`` of message
records at a time, inflates zstd chunks, and locates every wanted message through the
message indexes as numpy gathers: no Python work per message. Memory is bounded by the
span, whatever the file's length.

Files this route cannot read (no summary, chunks without message indexes, an unknown
chunk compression) raise :class:`UnindexedError`: the caller takes rosbags' reader.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from io import FileIO
from pathlib import Path
import struct
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray
import zstandard

from cip_ros.analysis.decoding import FIELDS, gather, RawMessages
from cip_ros.bags.errors import BagError

MAGIC = b'\x89MCAP0\r\n'
_FOOTER_SIZE = 37  # Footer record (29 bytes) and the closing magic


class UnindexedError(Exception):
    """The MCAP file lacks what the fast route needs; use the generic reader."""


@dataclass(frozen=True)
class Chunk:
    """A chunk as the summary's Chunk Index record describes it (offsets in the file)."""

    start: int
    end: int
    """End of the chunk's message index records."""
    index_offsets: Mapping[int, int]
    empty: bool
    compression: str
    uncompressed_size: int


@dataclass(frozen=True)
class Summary:
    """What an MCAP summary says: channels, their schemas, counts and chunks."""

    topics: Mapping[int, str]
    """Channel id to topic name."""
    schemas: Mapping[int, tuple[str, str, str]]
    """Channel id to (message type, schema encoding, definition text)."""
    counts: Mapping[int, int] | None
    """Channel id to messages (the Statistics record), None without one."""
    chunks: list[Chunk]


def _u16(buf: bytes, pos: int) -> int:
    return int.from_bytes(buf[pos:pos + 2], 'little')


def _u32(buf: bytes, pos: int) -> int:
    return int.from_bytes(buf[pos:pos + 4], 'little')


def _u64(buf: bytes, pos: int) -> int:
    return int.from_bytes(buf[pos:pos + 8], 'little')


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    size = _u32(buf, pos)
    return buf[pos + 4:pos + 4 + size].decode('utf-8'), pos + 4 + size


def _summary_bytes(stream: BinaryIO, size: int) -> tuple[bytes, int]:
    """The summary section and its file offset."""
    if size < 8 + _FOOTER_SIZE:
        raise UnindexedError('file too short for an MCAP footer')
    stream.seek(0)
    if stream.read(8) != MAGIC:
        raise UnindexedError('no MCAP magic at the start')
    stream.seek(size - _FOOTER_SIZE)
    footer = stream.read(_FOOTER_SIZE)
    if footer[-8:] != MAGIC or footer[0] != 0x02:
        raise UnindexedError('no footer record')
    summary_start = _u64(footer, 9)
    if not summary_start or not 8 <= summary_start <= size - _FOOTER_SIZE:
        raise UnindexedError('no summary section')
    stream.seek(summary_start)
    return stream.read(size - _FOOTER_SIZE - summary_start), summary_start


def _chunk_index(buf: bytes, body: int) -> Chunk:
    message_start, message_end = _u64(buf, body), _u64(buf, body + 8)
    start, length = _u64(buf, body + 16), _u64(buf, body + 24)
    map_size = _u32(buf, body + 32)
    offsets = {_u16(buf, entry): _u64(buf, entry + 2)
               for entry in range(body + 36, body + 36 + map_size, 10)}
    pos = body + 36 + map_size
    index_length = _u64(buf, pos)
    compression, pos = _string(buf, pos + 8)
    uncompressed = _u64(buf, pos + 8)
    return Chunk(start=start, end=start + length + index_length, index_offsets=offsets,
                 empty=message_start > message_end, compression=compression,
                 uncompressed_size=uncompressed)


def read_summary(path: Path) -> Summary:
    """Channels, schemas, statistics and chunk indexes of an MCAP file.

    Raises
    ------
    UnindexedError
        If the file has no summary or its chunks lack what the fast route needs.
    BagError
        If the file cannot be read.
    """
    try:
        with path.open('rb') as stream:
            buf, _ = _summary_bytes(stream, path.stat().st_size)
    except OSError as err:
        msg = f'cannot read {path}: {err}'
        raise BagError(msg) from err
    schema_of: dict[int, tuple[str, str, str]] = {}
    channels: dict[int, tuple[str, int]] = {}
    counts: dict[int, int] | None = None
    chunks: list[Chunk] = []
    pos = 0
    while pos + 9 <= len(buf):
        opcode, length, body = buf[pos], _u64(buf, pos + 1), pos + 9
        if opcode == 0x03:  # Schema
            name, at = _string(buf, body + 2)
            encoding, at = _string(buf, at)
            size = _u32(buf, at)
            schema_of[_u16(buf, body)] = (name, encoding,
                                          buf[at + 4:at + 4 + size].decode('utf-8', 'replace'))
        elif opcode == 0x04:  # Channel
            topic, _ = _string(buf, body + 4)
            channels[_u16(buf, body)] = (topic, _u16(buf, body + 2))
        elif opcode == 0x0B:  # Statistics
            counts = {_u16(buf, e): _u64(buf, e + 2) for e in range(
                body + 46, body + 46 + _u32(buf, body + 42), 10)}
        elif opcode == 0x08:  # Chunk Index
            chunks.append(_chunk_index(buf, body))
        pos = body + length
    _check_chunks(chunks)
    return Summary(topics={cid: topic for cid, (topic, _) in channels.items()},
                   schemas={cid: schema_of.get(sid, ('', '', ''))
                            for cid, (_, sid) in channels.items()},
                   counts=counts, chunks=sorted(chunks, key=lambda c: c.start))


def _check_chunks(chunks: list[Chunk]) -> None:
    if not chunks:
        raise UnindexedError('no chunk index')
    for chunk in chunks:
        if chunk.compression not in ('', 'zstd'):
            raise UnindexedError(f'chunk compression {chunk.compression!r}')
        if not chunk.index_offsets and not chunk.empty:
            raise UnindexedError('chunk without message indexes')


def spans(chunks: list[Chunk], batch_bytes: int) -> Iterator[list[Chunk]]:
    """Consecutive chunks holding at least ``batch_bytes`` of message records each."""
    group: list[Chunk] = []
    size = 0
    for chunk in chunks:
        if chunk.empty and not chunk.index_offsets:
            continue  # schema and channel records only (rosbags' last chunk)
        group.append(chunk)
        size += chunk.uncompressed_size
        if size >= batch_bytes:
            yield group
            group, size = [], 0
    if group:
        yield group


class _Span:
    """The bytes of consecutive chunks, and the message records the indexes point at.

    ``buffers`` (the file's bytes, the inflated records of zstd chunks) are reused from
    span to span, a larger one replacing one that is too small: what is handed on is
    copied out of them. Reusing them keeps the allocator from fragmenting the heap with
    large blocks of every size.
    """

    def __init__(self, path: Path, stream: FileIO, group: list[Chunk], first_ordinal: int,
                 buffers: list[bytearray], decompressor: zstandard.ZstdDecompressor) -> None:
        self.path = path
        self.start = group[0].start
        size = group[-1].end - self.start
        inflated = sum(c.uncompressed_size for c in group if c.compression == 'zstd')
        for i, need in enumerate((size, inflated)):
            if len(buffers[i]) < need:
                buffers[i] = bytearray(need + need // 4)
        stream.seek(self.start)
        view = memoryview(buffers[0])[:size]
        got = stream.readinto(view)
        self.buf = view[:got]
        self.data = np.frombuffer(buffers[0], dtype=np.uint8, count=got)
        self._inflated = memoryview(buffers[1])[:inflated]
        self.inflated = np.frombuffer(buffers[1], dtype=np.uint8, count=inflated)
        self.inflated_size = 0
        self.decompressor = decompressor
        self.group = group
        self.first_ordinal = first_ordinal

    def records(self, chunk: Chunk) -> tuple[int, int]:
        """(source, offset of the records in it): 0 is the span, 1 the inflated bytes."""
        at = chunk.start - self.start
        if at + 9 > len(self.buf) or self.buf[at] != 0x06:
            msg = (f'{self.path}: the summary points at no chunk at byte {chunk.start}; '
                   f'`repair` rebuilds the file')
            raise BagError(msg)
        body = at + 9
        head = bytes(self.buf[body:body + 40])
        uncompressed_size = _u64(head, 16)
        compression_size = _u32(head, 28)
        compression = bytes(self.buf[body + 32:body + 32 + compression_size]).decode()
        pos = body + 32 + compression_size
        size, first = _u64(bytes(self.buf[pos:pos + 8]), 0), pos + 8
        if compression == 'zstd':
            records = self.decompressor.decompress(self.buf[first:first + size],
                                                   max_output_size=uncompressed_size)
            source, base, found = 1, self.inflated_size, len(records)
            if base + found > len(self._inflated):
                msg = f'{self.path}: chunk at byte {chunk.start} inflates past its size'
                raise BagError(msg)
            self._inflated[base:base + found] = records
            self.inflated_size += found
        else:
            source, base, found = 0, first, min(size, len(self.buf) - first)
        if found != uncompressed_size:
            msg = (f'{self.path}: chunk at byte {chunk.start} holds {found} of '
                   f'{uncompressed_size} bytes')
            raise BagError(msg)
        return source, base

    def index(self, offset: int) -> NDArray[np.uint64]:
        """(log time, offset in the chunk's records) pairs of one message index record."""
        at = offset - self.start
        if at + 15 > len(self.buf) or self.buf[at] != 0x07:
            msg = f'{self.path}: message index at byte {offset} is no message index'
            raise BagError(msg)
        count = _u32(bytes(self.buf[at + 11:at + 15]), 0) // 16
        pairs: NDArray[np.uint64] = self.data[at + 15:at + 15 + 16 * count].view('<u8')
        return pairs


def _span_messages(span: _Span, wanted: Mapping[int, tuple[str, str]]
                   ) -> dict[str, list[RawMessages]]:
    found: dict[tuple[int, int], list[tuple[NDArray[np.uint64], int, int]]] = {}
    for ordinal, chunk in enumerate(span.group, start=span.first_ordinal):
        source, base = span.records(chunk)
        for cid, offset in chunk.index_offsets.items():
            if cid in wanted:
                entries = span.index(offset)
                if entries.size:
                    found.setdefault((cid, source), []).append((entries, base, ordinal))
    arrays = (span.data, span.inflated)
    batch: dict[str, list[RawMessages]] = {}
    for (cid, source), pieces in found.items():
        pairs: NDArray[np.int64] = np.concatenate([p[0] for p in pieces]).reshape(
            -1, 2).astype(np.int64)
        counts = [p[0].size // 2 for p in pieces]
        rel: NDArray[np.int64] = pairs[:, 1]
        rec = (rel + np.repeat([p[1] for p in pieces], counts)).astype(np.intp)
        ordinals = np.asarray([p[2] for p in pieces], dtype=np.int64)
        seq: NDArray[np.int64] = rel + np.repeat(ordinals << 32, counts)
        topic, mode = wanted[cid]
        batch.setdefault(topic, []).extend(_messages_of_channel(
            span.path, cid, arrays[source], pairs[:, 0], rec, seq, mode))
    return batch


def _messages_of_channel(path: Path, cid: int, data: NDArray[np.uint8],
                         log_ns: NDArray[np.int64], rec: NDArray[np.intp],
                         seq: NDArray[np.int64], mode: str) -> Iterator[RawMessages]:
    """Check the records the index points at and copy out what ``mode`` needs.

    Every record of a channel usually has one length: then a single gather takes the
    record headers with the first 12 message bytes (stamps) or the whole messages.
    """
    if not rec.size:
        return
    if int(rec.max()) + 31 > data.size:
        msg = f'{path}: message index of channel {cid} points past the chunk data'
        raise BagError(msg)
    first = int.from_bytes(data[rec[0] + 1:rec[0] + 9].tobytes(), 'little')
    want = 12 if mode != FIELDS else first - 22
    if 0 <= want <= first - 22 and int(rec.max()) + 31 + want <= data.size:
        block = gather(data, rec, 31 + want)
        expected = np.frombuffer(struct.pack('<BQH', 0x05, first, cid), dtype=np.uint8)
        if bool(np.all(block[:, :11] == expected)):
            yield RawMessages(log_ns, seq, data, rec + 31, first - 22, block[:, 31:])
            return
    yield from _mixed_lengths(path, cid, data, log_ns, rec, seq)


def _mixed_lengths(path: Path, cid: int, data: NDArray[np.uint8], log_ns: NDArray[np.int64],
                   rec: NDArray[np.intp], seq: NDArray[np.int64]) -> Iterator[RawMessages]:
    """Records of several lengths: check each header, group by message length."""
    header = gather(data, rec, 11)
    lengths = np.ascontiguousarray(header[:, 1:9]).view('<u8')[:, 0].astype(np.intp)
    channel = np.ascontiguousarray(header[:, 9:11]).view('<u2')[:, 0]
    if np.any(header[:, 0] != 0x05) or np.any(channel != cid):
        msg = f'{path}: message index of channel {cid} points at other records'
        raise BagError(msg)
    sizes = lengths - 22
    if np.any(rec + 9 + lengths > data.size) or np.any(sizes < 0):
        msg = f'{path}: a message record of channel {cid} overruns its chunk'
        raise BagError(msg)
    for size in np.unique(sizes):
        sel = np.flatnonzero(sizes == size)
        yield RawMessages(log_ns[sel], seq[sel], data, rec[sel] + 31, int(size))


def iter_batches(path: Path, summary: Summary, wanted: Mapping[int, tuple[str, str]],
                 batch_bytes: int, first_ordinal: int = 0
                 ) -> Iterator[dict[str, list[RawMessages]]]:
    """Raw messages of the ``wanted`` channels (id -> (topic, request mode)), a span a batch.

    The batches share one buffer: each is valid until the next is taken.

    Raises
    ------
    BagError
        If the file cannot be read or its index disagrees with its records.
    """
    ordinal = first_ordinal
    buffers = [bytearray(), bytearray()]
    decompressor = zstandard.ZstdDecompressor()
    try:
        with FileIO(path, 'rb') as stream:
            for group in spans(summary.chunks, batch_bytes):
                span = _Span(path, stream, group, ordinal, buffers, decompressor)
                ordinal += len(group)
                yield _span_messages(span, wanted)
    except OSError as err:
        msg = f'cannot read {path}: {err}'
        raise BagError(msg) from err
