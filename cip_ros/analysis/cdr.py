"""Vectorised decoding of the graph's fixed-layout CDR messages (ROS-free).

rosbags' generic deserialiser builds one Python object per message, too slow for the
loop topics of a long run. The loop's messages have a layout that never changes within a
topic (same frame_id, same joint names, same array lengths), so messages of equal byte
length are stacked into one ``(n, length)`` uint8 matrix, the layout is parsed once from
the first row, every row is checked to share its structural bytes (string and sequence
lengths, the strings themselves), and stamps and float64 arrays are read as column views.
Rows that differ go through the per-message parser
:func:`cip_ros.graph.wire.parse_message`, which also describes the CDR layout rules.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cip_ros.core.errors import MessageError
from cip_ros.graph.wire import DECODABLE_TYPES, parse_message, ParsedMessage

__all__ = ['DECODABLE_TYPES', 'decode_rows', 'DecodedBlock', 'leading_stamps_ns',
           'stack_messages']


def leading_stamps_ns(rows: NDArray[np.uint8]) -> NDArray[np.int64]:
    """:func:`~cip_ros.graph.wire.leading_stamp_ns` of each row of an ``(n, k)`` matrix, k >= 12.

    Raises
    ------
    MessageError
        If a row is shorter than a stamp or its encapsulation is not CDR.
    """
    if rows.ndim != 2 or rows.shape[1] < 12:
        msg = f'stamped CDR messages need at least 12 bytes, got rows of shape {rows.shape}'
        raise MessageError(msg)
    little = rows[:, 1] == 1
    if np.any(rows[:, 0] != 0) or np.any(rows[:, 1] > 1):
        bad = int(np.flatnonzero((rows[:, 0] != 0) | (rows[:, 1] > 1))[0])
        msg = f'not a stamped CDR message (header {bytes(rows[bad, :4])!r})'
        raise MessageError(msg)
    if bool(little.all()):
        return _stamps(rows, '<')
    stamps = _stamps(rows, '>')
    if little.any():
        stamps[little] = _stamps(rows[little], '<')
    return stamps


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


def decode_rows(rows: NDArray[np.uint8], msgtype: str,
                fields: Collection[str] | None = None
                ) -> list[tuple[NDArray[np.intp], DecodedBlock]]:
    """Decode an ``(n, length)`` matrix of equal-length messages of one type.

    Rows sharing the first row's layout are decoded as column views; the others one by
    one with :func:`parse_message`. ``fields`` (e.g. ``('position',)``) limits the
    fields returned; every row's layout is checked all the same.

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
    values: dict[str, NDArray[np.float64]] = {}
    for field, (offset, count) in template.offsets.items():
        if fields is not None and field not in fields:
            continue
        raw = np.ascontiguousarray(good[:, offset:offset + 8 * count])
        values[field] = raw.view(template.byte_order + 'f8').astype(np.float64, copy=False)
    blocks = [(np.arange(rows.shape[0], dtype=np.intp) if everyone else np.flatnonzero(same),
               DecodedBlock(_stamps(good, template.byte_order), template.names, values))]
    for index in np.flatnonzero(~same):
        blocks.append((np.array([index], dtype=np.intp),
                       _block_of(parse_message(rows[index].tobytes(), msgtype), fields)))
    return blocks


def _block_of(parsed: ParsedMessage, fields: Collection[str] | None) -> DecodedBlock:
    return DecodedBlock(np.array([parsed.stamp_ns], dtype=np.int64), parsed.names,
                        {k: np.array([v], dtype=np.float64) for k, v in parsed.values.items()
                         if fields is None or k in fields})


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
