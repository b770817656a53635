"""From the raw messages a storage route hands out to stamps and values (ROS-free).

Every route (MCAP, sqlite3, rosbags' reader) yields batches: per topic, messages of one
byte length as :class:`RawMessages` (the bytes of message ``i`` are
``data[starts[i]:starts[i] + size]``). :func:`decode_raw` turns them into
:class:`Part` objects, reading only what a :class:`TopicRequest` asks for: the log
times, the leading stamps (12 bytes a message), or the decoded fields of
``JointState``/``AccelStamped`` (:mod:`cip_ros.analysis.cdr`).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cip_ros.analysis.cdr import (
    DECODABLE_TYPES,
    decode_rows,
    DecodedBlock,
    leading_stamps_ns,
    stack_messages,
)
from cip_ros.bags.errors import BagError
from cip_ros.core.errors import MessageError

LOG_TIMES = 'log'
STAMPS = 'stamps'
FIELDS = 'fields'
MODES = (LOG_TIMES, STAMPS, FIELDS)

STAMPED_FIRST_FIELDS = ('std_msgs/msg/Header', 'builtin_interfaces/msg/Time')
"""Types whose first field carries the message's stamp."""


@dataclass(frozen=True)
class TopicRequest:
    """What a reader wants of one topic.

    Attributes
    ----------
    mode : {'log', 'stamps', 'fields'}
        Log times only; log times and stamps; or those and the decoded fields.
    fields : tuple of str, optional
        With ``fields``: the fields to decode (e.g. ``('position',)``); None for all.
    """

    mode: str = FIELDS
    fields: tuple[str, ...] | None = None


@dataclass(frozen=True)
class RawMessages:
    """Messages of one topic and one byte length, as a route found them.

    Attributes
    ----------
    log_ns : (n,) int64
        Log times.
    seq : (n,) int64
        Storage order (increasing through the file).
    data : (m,) uint8
        Bytes holding the messages.
    starts : (n,) intp
        Offset of each message in ``data``.
    size : int
        Bytes of each message.
    rows : (n, k) uint8, optional
        The first ``k`` bytes of each message, already copied out (``k`` is ``size``, or
        at least 12 where only stamps were asked for).
    """

    log_ns: NDArray[np.int64]
    seq: NDArray[np.int64]
    data: NDArray[np.uint8]
    starts: NDArray[np.intp]
    size: int
    rows: NDArray[np.uint8] | None = None


@dataclass(frozen=True)
class Part:
    """Decoded messages of one topic (storage order).

    Attributes
    ----------
    log_ns, seq : (n,) int64
    stamp_ns : (n,) int64 or None
        Leading stamps; None for types without one or when not asked for.
    block : DecodedBlock or None
        Decoded fields (``fields`` requests of decodable types).
    """

    log_ns: NDArray[np.int64]
    seq: NDArray[np.int64]
    stamp_ns: NDArray[np.int64] | None
    block: DecodedBlock | None = None


Batch = Mapping[str, list[RawMessages]]
"""One read of a route: raw messages per topic."""


def gather(data: NDArray[np.uint8], starts: NDArray[np.intp], size: int) -> NDArray[np.uint8]:
    """Rows ``data[s:s + size]`` for every ``s`` in ``starts`` as an (n, size) copy."""
    if size == 0 or starts.size == 0:
        return np.zeros((starts.size, size), dtype=np.uint8)
    windows = np.lib.stride_tricks.sliding_window_view(data, size)
    return windows[starts]


def raw_from_bytes(log_ns: list[int], seq: list[int],
                   messages: list[bytes]) -> Iterator[RawMessages]:
    """Messages given one by one, grouped by length."""
    times = np.asarray(log_ns, dtype=np.int64)
    order = np.asarray(seq, dtype=np.int64)
    for index, rows in stack_messages(messages):
        size = rows.shape[1]
        yield RawMessages(times[index], order[index], rows.reshape(-1),
                          np.arange(index.size, dtype=np.intp) * size, size, rows)


def decode_raw(raw: RawMessages, topic: str, msgtype: str, stamped: bool,
               request: TopicRequest) -> list[Part]:
    """What ``request`` asks of ``raw``.

    Raises
    ------
    BagError
        If a message cannot be decoded as ``msgtype``.
    """
    if request.mode == LOG_TIMES or not stamped:
        return [Part(raw.log_ns, raw.seq, None)]
    try:
        if request.mode == FIELDS and msgtype in DECODABLE_TYPES:
            rows = raw.rows if raw.rows is not None and raw.rows.shape[1] == raw.size else \
                gather(raw.data, raw.starts, raw.size)
            return [Part(raw.log_ns[index], raw.seq[index], block.stamp_ns, block)
                    for index, block in decode_rows(rows, msgtype, request.fields)]
        head = raw.rows[:, :12] if raw.rows is not None and raw.rows.shape[1] >= 12 else \
            gather(raw.data, raw.starts, min(raw.size, 12))
        return [Part(raw.log_ns, raw.seq, leading_stamps_ns(head))]
    except MessageError as err:
        msg = f'cannot decode {topic} ({msgtype}): {err}'
        raise BagError(msg) from err
