"""The records of a run's topics, and decoded messages gathered into them (ROS-free).

:class:`TopicInfo` is a topic as the bag's index lists it, :class:`TopicSeries` every
message of one topic as numpy arrays; the functions read them from any
:class:`MessageSource` (a :class:`~cip_ros.analysis.model.RunData`). The run model and
the loading both import this module, and it imports neither.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from cip_ros.analysis.cdr import DecodedBlock
from cip_ros.analysis.decoding import Batch, decode_raw, Part, TopicRequest
from cip_ros.bags.errors import BagError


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
class TopicInfo:
    """A topic as the bag's index lists it.

    Attributes
    ----------
    name, msgtype : str
    count : int
        Messages of the topic (the storage file's statistics, else metadata.yaml).
    stamped : bool
        The type's first field is a ``std_msgs/Header`` or a ``builtin_interfaces/Time``.
    """

    name: str
    msgtype: str
    count: int
    stamped: bool


class MessageSource(Protocol):
    """What the functions here read: a topic index and the raw messages in batches."""

    @property
    def catalogue(self) -> Mapping[str, TopicInfo]:
        """Every topic of the bag."""

    def batches(self, requests: Mapping[str, TopicRequest]) -> Iterator[Batch]:
        """Raw messages of the requested topics in storage order, a bounded amount at a time."""


def iter_decoded(source: MessageSource, requests: Mapping[str, TopicRequest]
                 ) -> Iterator[dict[str, list[Part]]]:
    """Decoded parts of the requested topics, one storage batch at a time.

    Raises
    ------
    BagError
        If the bag cannot be read or a message cannot be decoded.
    """
    for batch in source.batches(requests):
        decoded: dict[str, list[Part]] = {}
        for topic, raws in batch.items():
            info = source.catalogue[topic]
            for raw in raws:
                decoded.setdefault(topic, []).extend(
                    decode_raw(raw, topic, info.msgtype, info.stamped, requests[topic]))
        yield decoded


def iter_parts(source: MessageSource, requests: Mapping[str, TopicRequest]
               ) -> Iterator[tuple[str, Part]]:
    """Decoded parts of the requested topics, in storage order batch by batch.

    Raises
    ------
    BagError
        If the bag cannot be read or a message cannot be decoded.
    """
    for decoded in iter_decoded(source, requests):
        for topic, parts in decoded.items():
            for part in parts:
                yield topic, part


def read_series(source: MessageSource, info: TopicInfo) -> TopicSeries:
    """Every message of one topic, decoded, sorted by log time (then storage order).

    Raises
    ------
    BagError
        If the bag cannot be read or a message cannot be decoded.
    """
    parts = [part for _, part in iter_parts(source, {info.name: TopicRequest('fields')})]
    return assemble_series(info, parts)


def assemble_series(info: TopicInfo, parts: list[Part]) -> TopicSeries:
    """One :class:`TopicSeries` of decoded parts (names and fields merged, NaN-filled)."""
    empty = np.zeros(0, dtype=np.int64)
    if not parts:
        return TopicSeries(info.name, info.msgtype, empty, empty.copy() if info.stamped
                           else None)
    log_ns = np.concatenate([p.log_ns for p in parts])
    order = np.lexsort((np.concatenate([p.seq for p in parts]), log_ns))
    blocks = [p.block for p in parts if p.block is not None]
    stamps = None if not info.stamped else np.concatenate(
        [p.stamp_ns if p.stamp_ns is not None else empty for p in parts])
    if not blocks or len(blocks) != len(parts):
        return TopicSeries(info.name, info.msgtype, log_ns[order],
                           None if stamps is None else stamps[order])
    names, fields = _merged_fields(blocks, int(log_ns.size))
    assert stamps is not None
    return TopicSeries(info.name, info.msgtype, log_ns[order], stamps[order], tuple(names),
                       {key: values[order] for key, values in fields.items()})


def _merged_fields(blocks: list[DecodedBlock], total: int
                   ) -> tuple[list[str], dict[str, NDArray[np.float64]]]:
    """Union of the blocks' names (extra entries as ``#i``) and their fields, stacked."""
    names: list[str] = []
    keys: list[str] = []
    for block in blocks:
        names.extend(n for n in block.names if n not in names)
        for key, values in block.fields.items():
            if key not in keys:
                keys.append(key)
            names.extend(f'#{i}' for i in range(len(block.names), values.shape[1])
                         if f'#{i}' not in names)
    fields = {key: np.full((total, len(names)), np.nan) for key in keys}
    start = 0
    for block in blocks:
        n = block.stamp_ns.size
        for key, values in block.fields.items():
            cols = [names.index(block.names[i] if i < len(block.names) else f'#{i}')
                    for i in range(values.shape[1])]
            fields[key][start:start + n, cols] = values
        start += n
    return names, fields
