"""Vectorised decoding of the graph's fixed-layout CDR messages (ROS-free).

rosbags' generic deserialiser builds one Python object per message (about 2 us each),
too slow for the ~800,000 messages of a 100 s run. The loop's messages have a layout
that never changes within a topic (same frame_id, same joint names, same array
lengths), so messages of equal byte length are stacked into one ``(n, length)`` uint8
matrix, the layout is parsed once from the first row, every row is checked to share its
structural bytes (string and sequence lengths, the strings themselves), and stamps and
float64 arrays are read as column views. Rows that differ go through the per-message
parser :func:`parse_message`.

Alignment follows CDR (XCDR1) as ROS 2 writes it: offsets are relative to the end of the
4-byte encapsulation header, an empty float64 sequence is not padded, padding bytes may
hold garbage (Fast-CDR does not clear them) and the buffer may carry trailing bytes:
rclpy 9 serialises ``JointState`` with an empty ``velocity``/``effort`` into 8 bytes more
than its content, which rosbags 0.11's deserialiser rejects ("CDR message size
mismatch"); this decoder accepts up to :data:`MAX_TRAILING_BYTES`.
"""

from __future__ import annotations

from dataclasses import dataclass
import struct

import numpy as np
from numpy.typing import NDArray

from cip_ros.core.errors import MessageError

JOINT_STATE = 'sensor_msgs/msg/JointState'
ACCEL_STAMPED = 'geometry_msgs/msg/AccelStamped'
DECODABLE_TYPES = (JOINT_STATE, ACCEL_STAMPED)
"""Types whose values are decoded; other types keep stamps and log times only."""

JOINT_STATE_FIELDS = ('position', 'velocity', 'effort')
ACCEL_FIELDS = ('linear', 'angular')
AXES = ('x', 'y', 'z')
MAX_TRAILING_BYTES = 15
"""Bytes after the content that are tolerated (alignment padding of the sender)."""

_ENCAPSULATION = {b'\x00\x00': '>', b'\x00\x01': '<'}


@dataclass(frozen=True)
class ParsedMessage:
    """One message's stamp, values and layout.

    Attributes
    ----------
    stamp_ns : int
        ``header.stamp`` in ns.
    names : tuple of str
        Column names: joint names (JointState) or x, y, z (AccelStamped).
    values : dict of str to tuple of float
        Field name to its numbers (empty fields are left out).
    offsets : dict of str to tuple of (int, int)
        Field name to (byte offset of the first float64, count) in the buffer.
    structural : tuple of (int, int)
        Byte ranges [start, stop) that fix the layout (lengths, strings, the
        encapsulation header); every message with equal bytes there has equal offsets.
    byte_order : str
        ``'<'`` (CDR_LE) or ``'>'`` (CDR_BE).
    """

    stamp_ns: int
    names: tuple[str, ...]
    values: dict[str, tuple[float, ...]]
    offsets: dict[str, tuple[int, int]]
    structural: tuple[tuple[int, int], ...]
    byte_order: str


class _Cursor:
    """Sequential CDR reader that records which bytes define the layout."""

    def __init__(self, buf: bytes, msgtype: str) -> None:
        self.buf = buf
        self.msgtype = msgtype
        order = _ENCAPSULATION.get(bytes(buf[:2]))
        if len(buf) < 4 or order is None:
            msg = (f'{msgtype}: not a CDR message (encapsulation {bytes(buf[:4])!r}, '
                   f'{len(buf)} bytes)')
            raise MessageError(msg)
        self.order = order
        self.pos = 4
        self.structural: list[tuple[int, int]] = [(0, 4)]

    def _need(self, size: int) -> None:
        if self.pos + size > len(self.buf):
            msg = (f'{self.msgtype}: message of {len(self.buf)} bytes ends inside a field at '
                   f'byte {self.pos} (needs {size} more)')
            raise MessageError(msg)

    def align(self, size: int) -> None:
        self.pos += (-(self.pos - 4)) % size

    def uint32(self, structural: bool = True) -> int:
        self.align(4)
        self._need(4)
        (value,) = struct.unpack_from(self.order + 'I', self.buf, self.pos)
        if structural:
            self.structural.append((self.pos, self.pos + 4))
        self.pos += 4
        return int(value)

    def string(self) -> str:
        size = self.uint32()
        self._need(size)
        raw = bytes(self.buf[self.pos:self.pos + size])
        if size == 0 or raw[-1] != 0:
            msg = f'{self.msgtype}: string at byte {self.pos} is not NUL-terminated'
            raise MessageError(msg)
        self.structural.append((self.pos, self.pos + size))
        self.pos += size
        return raw[:-1].decode('utf-8', errors='replace')

    def stamp_ns(self) -> int:
        self.align(4)
        self._need(8)
        sec, nanosec = struct.unpack_from(self.order + 'iI', self.buf, self.pos)
        self.pos += 8
        return int(sec) * 1_000_000_000 + int(nanosec)

    def float64s(self, count: int) -> tuple[int, tuple[float, ...]]:
        if count == 0:
            return self.pos, ()
        self.align(8)
        self._need(8 * count)
        offset = self.pos
        values = struct.unpack_from(f'{self.order}{count}d', self.buf, offset)
        self.pos += 8 * count
        return offset, tuple(float(v) for v in values)

    def finish(self) -> None:
        trailing = len(self.buf) - self.pos
        if trailing > MAX_TRAILING_BYTES:
            msg = (f'{self.msgtype}: {trailing} bytes after the content (at most '
                   f'{MAX_TRAILING_BYTES} padding bytes expected); wrong message type?')
            raise MessageError(msg)


def parse_message(buf: bytes | memoryview, msgtype: str) -> ParsedMessage:
    """Decode one JointState or AccelStamped CDR message field by field.

    Raises
    ------
    MessageError
        If the bytes are not a well-formed message of ``msgtype``.
    """
    data = bytes(buf)
    cur = _Cursor(data, msgtype)
    stamp = cur.stamp_ns()
    cur.string()  # frame_id
    values: dict[str, tuple[float, ...]] = {}
    offsets: dict[str, tuple[int, int]] = {}
    if msgtype == JOINT_STATE:
        count = cur.uint32()
        if count > len(data):
            msg = f'{msgtype}: {count} joint names cannot fit in {len(data)} bytes'
            raise MessageError(msg)
        names = tuple(cur.string() for _ in range(count))
        for field in JOINT_STATE_FIELDS:
            size = cur.uint32()
            if size > len(data) // 8:
                msg = f'{msgtype}: {field} of {size} numbers cannot fit in {len(data)} bytes'
                raise MessageError(msg)
            offset, numbers = cur.float64s(size)
            if size:
                values[field] = numbers
                offsets[field] = (offset, size)
    elif msgtype == ACCEL_STAMPED:
        names = AXES
        offset, numbers = cur.float64s(6)
        values = {'linear': numbers[:3], 'angular': numbers[3:]}
        offsets = {'linear': (offset, 3), 'angular': (offset + 24, 3)}
    else:
        msg = f'no decoder for {msgtype}; decodable: {", ".join(DECODABLE_TYPES)}'
        raise MessageError(msg)
    cur.finish()
    return ParsedMessage(stamp, names, values, offsets, tuple(cur.structural), cur.order)


def leading_stamp_ns(buf: bytes | memoryview) -> int:
    """The first ``builtin_interfaces/Time`` of a message (``header.stamp``, ``clock``).

    Raises
    ------
    MessageError
        If the buffer is shorter than a stamp or not CDR.
    """
    order = _ENCAPSULATION.get(bytes(buf[:2]))
    if order is None or len(buf) < 12:
        msg = f'not a stamped CDR message ({len(buf)} bytes, header {bytes(buf[:4])!r})'
        raise MessageError(msg)
    sec, nanosec = struct.unpack_from(order + 'iI', buf, 4)
    return int(sec) * 1_000_000_000 + int(nanosec)


@dataclass(frozen=True)
class DecodedBlock:
    """Messages of one layout, decoded.

    Attributes
    ----------
    stamp_ns : (n,) int64
    names : tuple of str
        Column names of every field.
    fields : dict of str to (n, k) float64
        ``k`` may be smaller than ``len(names)`` (e.g. a JointState velocity of fewer
        entries than names); empty fields are left out.
    """

    stamp_ns: NDArray[np.int64]
    names: tuple[str, ...]
    fields: dict[str, NDArray[np.float64]]


def _columns(ranges: tuple[tuple[int, int], ...]) -> NDArray[np.intp]:
    if not ranges:
        return np.zeros(0, dtype=np.intp)
    return np.concatenate([np.arange(a, b, dtype=np.intp) for a, b in ranges])


def _stamps(rows: NDArray[np.uint8], order: str) -> NDArray[np.int64]:
    sec = np.ascontiguousarray(rows[:, 4:8]).view(order + 'i4')[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(rows[:, 8:12]).view(order + 'u4')[:, 0].astype(np.int64)
    return sec * 1_000_000_000 + nsec


def decode_rows(rows: NDArray[np.uint8],
                msgtype: str) -> list[tuple[NDArray[np.intp], DecodedBlock]]:
    """Decode an ``(n, length)`` matrix of equal-length messages of one type.

    Rows sharing the first row's layout are decoded as column views; the others one by
    one with :func:`parse_message`.

    Returns
    -------
    list of (indices, DecodedBlock)
        The rows (indices into ``rows``) each block holds, in row order.

    Raises
    ------
    MessageError
        If a message is malformed.
    """
    if rows.ndim != 2 or rows.dtype != np.uint8:
        msg = f'rows must be a 2-D uint8 matrix, got {rows.dtype} {rows.shape}'
        raise MessageError(msg)
    if rows.shape[0] == 0:
        return []
    template = parse_message(rows[0].tobytes(), msgtype)
    cols = _columns(template.structural)
    same = np.all(rows[:, cols] == rows[0, cols], axis=1)
    everyone = bool(same.all())
    good = rows if everyone else rows[same]
    fields: dict[str, NDArray[np.float64]] = {}
    for field, (offset, count) in template.offsets.items():
        raw = np.ascontiguousarray(good[:, offset:offset + 8 * count])
        fields[field] = raw.view(template.byte_order + 'f8').astype(np.float64, copy=False)
    blocks = [(np.arange(rows.shape[0], dtype=np.intp) if everyone else np.flatnonzero(same),
               DecodedBlock(_stamps(good, template.byte_order), template.names, fields))]
    for index in np.flatnonzero(~same):
        blocks.append((np.array([index], dtype=np.intp),
                       _block_of(parse_message(rows[index].tobytes(), msgtype))))
    return blocks


def _block_of(parsed: ParsedMessage) -> DecodedBlock:
    return DecodedBlock(np.array([parsed.stamp_ns], dtype=np.int64), parsed.names,
                        {k: np.array([v], dtype=np.float64) for k, v in parsed.values.items()})


def stack_messages(messages: list[bytes]) -> list[tuple[NDArray[np.intp], NDArray[np.uint8]]]:
    """Group byte strings by length into ``(indices, (n, length) uint8 matrix)`` pairs."""
    if not messages:
        return []
    lengths = np.fromiter(map(len, messages), dtype=np.intp, count=len(messages))
    groups = []
    for length in np.unique(lengths):
        index = np.flatnonzero(lengths == length)
        if index.size == len(messages):
            joined = b''.join(messages)
        else:
            joined = b''.join([messages[i] for i in index])
        rows = np.frombuffer(joined, dtype=np.uint8).reshape(index.size, int(length))
        groups.append((index, rows))
    return groups
