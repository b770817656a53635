"""The data model of a recorded run: a bag handle and the series of its topics (ROS-free).

:class:`RunData` (made by :func:`cip_ros.analysis.loading.load_run`) holds what the
bag's metadata and index say: the run metadata, the topics with their types and message
counts, the namespace and the time base. Messages stay in the bag: the analysis streams
them (:meth:`RunData.batches`), and :meth:`RunData.series` reads one topic into a
:class:`~cip_ros.analysis.records.TopicSeries` of numpy arrays when asked.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from cip_ros.analysis.decoding import Batch, TopicRequest
from cip_ros.analysis.metadata import TimeBase
from cip_ros.analysis.records import iter_parts, read_series, TopicInfo, TopicSeries
from cip_ros.bags.errors import BagError
from cip_ros.bags.metadata import MetadataValue
from cip_ros.graph.topics import Topic


class MessageRoute(Protocol):
    """A way through a bag's storage files (see :mod:`cip_ros.analysis.loading`)."""

    name: str

    def batches(self, requests: Mapping[str, TopicRequest]) -> Iterator[Batch]:
        """Raw messages of the requested topics, a bounded amount at a time."""


class RunData:
    """One recorded run: metadata, topic index and time base; messages read on demand.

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
        Route the messages take: ``mcap``, ``sqlite3`` or ``anyreader``.
    namespace : str
        Namespace of the loop topics (``/cip``).
    catalogue : dict of str to TopicInfo
        Every topic of the bag.
    time_base : TimeBase
        Clocks of the stamps and log times, and where that was read.
    """

    def __init__(self, *, path: Path, name: str, metadata: Mapping[str, MetadataValue],
                 storage: str, route: MessageRoute, namespace: str,
                 catalogue: Mapping[str, TopicInfo], time_base: TimeBase) -> None:
        self.path = path
        self.name = name
        self.metadata = dict(metadata)
        self.storage = storage
        self.route = route
        self.namespace = namespace
        self.catalogue = dict(catalogue)
        self.time_base = time_base
        self._origin_ns: int | None = None

    @property
    def reader(self) -> str:
        """Route the messages take: ``mcap``, ``sqlite3`` or ``anyreader``."""
        return self.route.name

    @property
    def stamps_are_wall_time(self) -> bool:
        """Stamps are wall-clock time (real-time mode), so latencies are meaningful."""
        return self.time_base.stamps_wall

    @property
    def time_origin_ns(self) -> int:
        """Stamp of t = 0 on the run's time axis.

        0 for sim time; for wall time the earliest stamp of the topics under the
        namespace (found by reading their stamps once, unless the analysis did).
        """
        if not self.stamps_are_wall_time:
            return 0
        if self._origin_ns is None:
            self._origin_ns = self._earliest_loop_stamp()
        return self._origin_ns

    def set_time_origin(self, origin_ns: int) -> None:
        """Record the origin a full pass over the stamps found (by the analysis)."""
        self._origin_ns = int(origin_ns)

    def loop_topics(self) -> list[str]:
        """Stamped topics under the namespace that hold messages."""
        prefix = self.namespace.rstrip('/') + '/'
        return [t.name for t in self.catalogue.values()
                if t.name.startswith(prefix) and t.stamped and t.count]

    def topic_name(self, topic: Topic | str) -> str:
        """Absolute name of a loop topic (``Topic`` or name relative to the namespace)."""
        name = topic.name if isinstance(topic, Topic) else topic
        return name if name.startswith('/') else f'{self.namespace.rstrip("/")}/{name}'

    def has(self, topic: Topic | str) -> bool:
        """Whether the bag holds at least one message of ``topic``."""
        info = self.catalogue.get(self.topic_name(topic))
        return info is not None and info.count > 0

    def info(self, topic: Topic | str) -> TopicInfo:
        """Index entry of ``topic``.

        Raises
        ------
        BagError
            If the bag does not record the topic.
        """
        name = self.topic_name(topic)
        info = self.catalogue.get(name)
        if info is None:
            msg = (f'bag {self.path} has no topic {name}; it records '
                   f'{", ".join(sorted(self.catalogue)) or "nothing"}')
            raise BagError(msg)
        return info

    @property
    def topics(self) -> Mapping[str, TopicSeries]:
        """Every topic as a :class:`TopicSeries`, each read from the bag when accessed."""
        return _SeriesView(self)

    def series(self, topic: Topic | str) -> TopicSeries:
        """All messages of ``topic``, decoded (one pass over the bag for this topic).

        Raises
        ------
        BagError
            If the bag does not record the topic or a message cannot be decoded.
        """
        return read_series(self, self.info(topic))

    def time_s(self, topic: Topic | str) -> NDArray[np.float64]:
        """Stamps of ``topic`` on the run's time axis (s), in log-time order."""
        series = self.series(topic)
        if series.stamp_ns is None:
            msg = f'{series.topic} ({series.msgtype}) carries no stamp'
            raise BagError(msg)
        return ((series.stamp_ns - self.time_origin_ns) * 1e-9).astype(np.float64)

    def batches(self, requests: Mapping[str, TopicRequest]) -> Iterator[Batch]:
        """Raw messages of the requested topics in storage order, a bounded amount at a time.

        Raises
        ------
        BagError
            If a storage file cannot be read.
        """
        unknown = [name for name in requests if name not in self.catalogue]
        if unknown:
            msg = f'bag {self.path} has no topic {", ".join(unknown)}'
            raise BagError(msg)
        return self.route.batches(requests)

    def _earliest_loop_stamp(self) -> int:
        earliest: int | None = None
        for _, part in iter_parts(self, dict.fromkeys(self.loop_topics(),
                                                      TopicRequest('stamps'))):
            if part.stamp_ns is not None and part.stamp_ns.size:
                low = int(part.stamp_ns.min())
                earliest = low if earliest is None else min(earliest, low)
        return 0 if earliest is None else earliest


class _SeriesView(Mapping[str, TopicSeries]):
    """``RunData.topics``: names from the index, series read when looked up."""

    def __init__(self, run: RunData) -> None:
        self._run = run

    def __getitem__(self, name: str) -> TopicSeries:
        if name not in self._run.catalogue:
            raise KeyError(name)
        return self._run.series(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self._run.catalogue)

    def __len__(self) -> int:
        return len(self._run.catalogue)
