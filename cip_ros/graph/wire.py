"""The loop messages on the wire: CDR read and written without message objects (ROS-free).

At 1 kHz on every hop, rclpy's message classes cost more than the nodes' own work: a
received ``JointState`` becomes eight Python objects (message, header, stamp, lists), and
publishing one serialises it field by field. The loop's messages have a layout that never
changes within a topic (same frame_id, joint names and array lengths), so:

- :class:`LayoutReader` parses a topic's first message field by field
  (:func:`parse_message`), remembers its layout, and reads every later message that has
  the same structural bytes (lengths and strings) with one ``struct`` call at the
  remembered offsets. A message of another layout is parsed in full and becomes the
  remembered one, so any well-formed message is read correctly, from any publisher.
- :class:`Template` holds one serialised message and patches a new stamp and values into
  a copy of it at their offsets: the bytes rosbags' ``serialize_cdr`` makes of that
  message.

Alignment follows CDR (XCDR1) as ROS 2 writes it: offsets are relative to the end of the
4-byte encapsulation header, and an empty sequence has no elements, so nothing aligns
them. Messages from other senders may hold garbage in their padding and carry bytes
after the content; the parser accepts up to :data:`MAX_TRAILING_BYTES`. rclpy's
``serialize_message`` does both: its buffer is uninitialised, and rmw_fastrtps'
``rmw_serialize`` (rmw_fastrtps_cpp/src/rmw_serialize.cpp) returns as many bytes as
rosidl_typesupport_fastrtps' ``get_serialized_size`` estimates, which counts an 8-byte
alignment of an empty float64 sequence's elements that Fast-CDR does not write (as
Fast-DDS-Gen's generated size does, eProsima/Fast-DDS-Gen#17): a ``JointState`` with an
empty ``velocity`` or ``effort`` gains 4 to 12 bytes. rosbags'
``Typestore.deserialize_cdr`` rejects more than 3 ("CDR message size mismatch"), so
:class:`Template` writes :func:`canonical_cdr`: the content only, padding zeroed, as
rosbags' ``serialize_cdr`` makes it and as long as a typed publisher sends it
(docs/bags.md, "Message bytes").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import math
import struct

from cip_ros.core.errors import MessageError
from cip_ros.core.health import HealthReport

JOINT_STATE = 'sensor_msgs/msg/JointState'
ACCEL_STAMPED = 'geometry_msgs/msg/AccelStamped'
DECODABLE_TYPES = (JOINT_STATE, ACCEL_STAMPED)
"""Types whose values are decoded; other types keep stamps and log times only."""

JOINT_STATE_FIELDS = ('position', 'velocity', 'effort')
ACCEL_FIELDS = ('linear', 'angular')
AXES = ('x', 'y', 'z')
MAX_TRAILING_BYTES = 15
"""Bytes after the content that are tolerated (rclpy's ``serialize_message`` adds up to
12 to a JointState: module docstring)."""

_ENCAPSULATION = {b'\x00\x00': '>', b'\x00\x01': '<'}
_STAMP = {'<': struct.Struct('<iI'), '>': struct.Struct('>iI')}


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
    size : int
        Bytes up to the end of the last field, the encapsulation header included (any
        after it are the sender's: module docstring).
    padding : tuple of (int, int)
        Byte ranges [start, stop) of alignment padding inside the content.
    """

    stamp_ns: int
    names: tuple[str, ...]
    values: dict[str, tuple[float, ...]]
    offsets: dict[str, tuple[int, int]]
    structural: tuple[tuple[int, int], ...]
    byte_order: str
    size: int
    padding: tuple[tuple[int, int], ...]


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
        self.padding: list[tuple[int, int]] = []

    def _need(self, size: int) -> None:
        if self.pos + size > len(self.buf):
            msg = (f'{self.msgtype}: message of {len(self.buf)} bytes ends inside a field at '
                   f'byte {self.pos} (needs {size} more)')
            raise MessageError(msg)

    def align(self, size: int) -> None:
        skip = (-(self.pos - 4)) % size
        if skip:
            self.padding.append((self.pos, self.pos + skip))
            self.pos += skip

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
        sec, nanosec = _STAMP[self.order].unpack_from(self.buf, self.pos)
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
    return ParsedMessage(stamp, names, values, offsets, tuple(cur.structural), cur.order,
                         cur.pos, tuple(cur.padding))


def canonical_cdr(buf: bytes | memoryview, msgtype: str) -> bytes:
    """A JointState or AccelStamped message without trailing bytes, its padding zeroed.

    The bytes rosbags' ``serialize_cdr`` makes of the same message, as long as what a
    typed publisher puts on the wire (rmw_fastrtps sends the length Fast-CDR wrote);
    rosbags' ``deserialize_cdr`` reads it where it rejects the bytes of rclpy's
    ``serialize_message`` (module docstring).

    Raises
    ------
    MessageError
        If the bytes are not a well-formed message of ``msgtype``.
    """
    parsed = parse_message(buf, msgtype)
    data = bytearray(buf[:parsed.size])
    for start, stop in parsed.padding:
        data[start:stop] = bytes(stop - start)
    return bytes(data)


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
    sec, nanosec = _STAMP[order].unpack_from(buf, 4)
    return int(sec) * 1_000_000_000 + int(nanosec)


def _merged(ranges: tuple[tuple[int, int], ...]) -> tuple[tuple[int, int], ...]:
    """Adjacent byte ranges joined into one (fewer comparisons per message)."""
    merged: list[list[int]] = []
    for start, stop in sorted(ranges):
        if merged and start <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], stop)
        else:
            merged.append([start, stop])
    return tuple((a, b) for a, b in merged)


@dataclass(frozen=True)
class _Layout:
    """A remembered layout: its size, structural bytes and the numbers' reader."""

    size: int
    checks: tuple[tuple[int, int, bytes], ...]
    stamp: struct.Struct
    numbers: struct.Struct
    offset: int
    """Byte offset of the first number ``numbers`` reads."""


def _spaced(order: str, spans: list[tuple[int, int]]) -> struct.Struct:
    """A struct for the ``spans`` (offset, count) of float64s, in order, skipping the gaps."""
    fmt, pos = order, spans[0][0]
    for offset, count in spans:
        fmt += f'{offset - pos}x{count}d'
        pos = offset + 8 * count
    return struct.Struct(fmt)


class LayoutReader:
    """Reads the stamp and chosen numbers of one topic's messages at remembered offsets.

    ``fields``: for a JointState the fields (``'position'``, ``'velocity'``, in message
    order) to read, each with exactly ``len(names)`` entries; for an AccelStamped
    ``('linear',)`` (x, y, z). ``names``: the joint names a JointState must carry, in
    order. ``what`` names the input in errors. :meth:`read` returns the stamp (ns) and the
    numbers, field after field, or raises MessageError naming what is wrong.
    """

    def __init__(self, msgtype: str, fields: tuple[str, ...], what: str,
                 names: tuple[str, ...] = ()) -> None:
        if msgtype not in DECODABLE_TYPES:
            raise ValueError(f'no reader for {msgtype}; readable: {", ".join(DECODABLE_TYPES)}')
        self.msgtype, self.fields, self.what, self.names = msgtype, fields, what, names
        self._layout: _Layout | None = None
        self.layouts_learned = 0
        """Layouts parsed in full so far (1 for a topic whose layout never changes)."""

    def read(self, data: bytes) -> tuple[int, tuple[float, ...]]:
        """Stamp (ns) and the numbers of ``fields``; all numbers are finite."""
        layout = self._layout
        if layout is None or len(data) != layout.size:
            layout = self._learn(data)
        else:
            for start, stop, ref in layout.checks:
                if data[start:stop] != ref:
                    layout = self._learn(data)
                    break
        numbers: tuple[float, ...] = layout.numbers.unpack_from(data, layout.offset)
        if not all(map(math.isfinite, numbers)):
            raise MessageError(f'{self.what}: {self._describe(numbers)} is not finite')
        sec, nanosec = layout.stamp.unpack_from(data, 4)
        return sec * 1_000_000_000 + nanosec, numbers

    def _describe(self, numbers: tuple[float, ...]) -> str:
        size = len(self.names) if self.msgtype == JOINT_STATE else 3
        return ', '.join(f'{field} {list(numbers[i * size:(i + 1) * size])}'
                         for i, field in enumerate(self.fields))

    def _learn(self, data: bytes) -> _Layout:
        try:
            parsed = parse_message(data, self.msgtype)
        except MessageError as err:
            raise MessageError(f'{self.what}: {err}') from err
        wanted = 3
        if self.msgtype == JOINT_STATE:
            wanted = len(self.names)
            if parsed.names != self.names:
                raise MessageError(f'{self.what}: joint names {list(parsed.names)} are not '
                                   f'{list(self.names)}')
        spans = []
        for field in self.fields:
            offset, count = parsed.offsets.get(field, (0, 0))
            if count != wanted:
                raise MessageError(f'{self.what}: {field} has {count} entries, needs {wanted}')
            spans.append((offset, count))
        checks = tuple((a, b, bytes(data[a:b])) for a, b in _merged(parsed.structural))
        self._layout = _Layout(len(data), checks, _STAMP[parsed.byte_order],
                               _spaced(parsed.byte_order, spans), spans[0][0])
        self.layouts_learned += 1
        return self._layout


class Template:
    """One serialised message whose stamp and numbers are patched per sample.

    ``serialized``: the message serialised (e.g. by rclpy's ``serialize_message``), with
    the frame_id, joint names and array lengths every message of the topic carries; the
    template keeps its :func:`canonical_cdr` bytes. ``fields``: the fields :meth:`fill`
    writes, in order (JointState: ``'position'``, ``'velocity'``; AccelStamped:
    ``'linear'`` writes x only, y and z stay as serialised).
    """

    def __init__(self, serialized: bytes, msgtype: str, fields: tuple[str, ...]) -> None:
        canonical = canonical_cdr(serialized, msgtype)
        parsed = parse_message(canonical, msgtype)
        self._buf = bytearray(canonical)
        self._stamp = _STAMP[parsed.byte_order]
        self.names = parsed.names
        spans = []
        for field in fields:
            if field not in parsed.offsets:
                raise ValueError(f'{msgtype} template has no {field} values to fill')
            offset, count = parsed.offsets[field]
            spans.append((offset, 1 if msgtype == ACCEL_STAMPED else count))
        order = parsed.byte_order
        # One struct per span: packing across a gap would overwrite what lies between
        # (the next sequence's length).
        self._spans = tuple((offset, struct.Struct(f'{order}{count}d'), start, start + count)
                            for (offset, count), start in zip(
                                spans, _starts([count for _, count in spans]), strict=True))
        self.count = sum(count for _, count in spans)
        """How many numbers :meth:`fill` takes."""

    def fill(self, stamp_ns: int, *numbers: float) -> bytes:
        """The message with ``header.stamp`` = ``stamp_ns`` and ``numbers`` filled in."""
        buf = self._buf
        self._stamp.pack_into(buf, 4, *divmod(stamp_ns, 1_000_000_000))
        for offset, packer, start, stop in self._spans:
            packer.pack_into(buf, offset, *numbers[start:stop])
        return bytes(buf)


def _starts(counts: list[int]) -> list[int]:
    """Where each of consecutive runs of ``counts`` numbers starts."""
    starts, total = [], 0
    for count in counts:
        starts.append(total)
        total += count
    return starts


class StampTemplate:
    """A serialised message that starts with a stamp (rosgraph_msgs/Clock): patch it."""

    def __init__(self, serialized: bytes) -> None:
        order = _ENCAPSULATION.get(bytes(serialized[:2]))
        if order is None or len(serialized) < 12:
            raise ValueError(f'not a stamped CDR message: {bytes(serialized[:12])!r}')
        self._buf = bytearray(serialized)
        self._stamp = _STAMP[order]

    def fill(self, stamp_ns: int) -> bytes:
        """The message with its leading stamp = ``stamp_ns``."""
        self._stamp.pack_into(self._buf, 4, *divmod(stamp_ns, 1_000_000_000))
        return bytes(self._buf)


_U32 = struct.Struct('<I')
_DIAGNOSTIC_HEAD = struct.Struct('<iII')  # stamp sec, nanosec, frame_id length (1: "")
_PADDING = (b'', b'\x00\x00\x00', b'\x00\x00', b'\x00')  # by length % 4


def diagnostic_array_cdr(stamp_ns: int, reports: Sequence[HealthReport]) -> bytes:
    """``reports`` as one serialised diagnostic_msgs/DiagnosticArray (little-endian CDR).

    The message a node publishes once a period, built without message objects: for a
    report of forty values this takes 31 us, rclpy's message objects and their
    conversion 76 us and rosbags' ``serialize_cdr`` (the same bytes) 81 us, and the
    report runs between two loop samples. An empty frame_id, level as one octet, strings
    as UTF-8, padding bytes zero. Offsets count the 4-byte encapsulation header, so CDR's
    4-byte alignment of the body is ``size % 4``.
    """
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    parts = [b'\x00\x01\x00\x00', _DIAGNOSTIC_HEAD.pack(sec, nanosec, 1),
             b'\x00\x00\x00\x00',  # frame_id's NUL, padded to 4
             _U32.pack(len(reports))]
    size = 20  # bytes so far, the encapsulation header included
    for report in reports:
        parts.append(bytes((int(report.level),)))
        size += 1
        for text in (report.name, report.message, report.hardware_id):
            size = _string(parts, size, text)
        padding = _PADDING[size % 4]
        parts += (padding, _U32.pack(len(report.values)))
        size += len(padding) + 4
        for key, value in report.values:
            size = _string(parts, size, key)
            size = _string(parts, size, value)
    return b''.join(parts)


def _string(parts: list[bytes], size: int, text: str) -> int:
    """Append a CDR string (aligned length, UTF-8, NUL) at offset ``size``; the new size."""
    data = text.encode()
    padding = _PADDING[size % 4]
    parts += (padding, _U32.pack(len(data) + 1), data, b'\x00')
    return size + len(padding) + 5 + len(data)
