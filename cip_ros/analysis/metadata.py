"""A bag's metadata as the analysis reads it: the run metadata and the time base.

metadata.yaml and run.yaml are read by :mod:`cip_ros.bags.metadata`; its
:func:`read_bag_info` and :func:`run_metadata` are importable from here too.

The *time base* says which clock the stamps and the log times of a bag run on, and so
whether latencies (log time - stamp) mean anything. It comes from the run metadata:

``time_base`` (``sim`` or ``wall``)
    Set by the recorder: the clock of the stamps and of its log times alike (in
    lock-step it records with the sim time of ``/clock``).
``mode`` (``lockstep`` or ``realtime``), for bags without ``time_base``
    Lock-step stamps are sim time, real-time stamps wall time; the log times of such
    bags are wall time (the recorder took ``time.time_ns()``).
neither
    The heuristic: stamps are wall time when the median |log time - stamp| of the
    first :data:`HEURISTIC_SAMPLES` messages of ``encoder/counts`` (or of the first
    stamped loop topic) is at most :data:`WALL_TIME_THRESHOLD_S`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
import logging

import numpy as np
from numpy.typing import NDArray

from cip_ros.bags.metadata import (
    MetadataValue,
    read_bag_info,
    run_metadata,
    TIME_BASE_KEY,
    TIME_BASES,
)
from cip_ros.core.stats import percentile
from cip_ros.graph.topics import ENCODER_COUNTS, NAMESPACE

__all__ = ['declared_time_base', 'guess_time_base', 'HEURISTIC_SAMPLES', 'loop_namespace',
           'read_bag_info', 'run_metadata', 'TimeBase', 'WALL_TIME_THRESHOLD_S']

_LOG = logging.getLogger(__name__)

WALL_TIME_THRESHOLD_S = 1.0
"""Stamps count as wall time when the median |log time - stamp| is below this (s)."""

HEURISTIC_SAMPLES = 10_000
"""Messages the time-base heuristic looks at (the first ones in storage order)."""


@dataclass(frozen=True)
class TimeBase:
    """The clocks of a bag's stamps and log times.

    Attributes
    ----------
    stamps_wall : bool
        Stamps are wall-clock time, so log time - stamp is a latency.
    log_wall : bool
        Log times are wall-clock time (commands per second of log time are a wall rate).
    source : str
        ``time_base``, ``mode`` or ``heuristic``: where this was read.
    """

    stamps_wall: bool
    log_wall: bool
    source: str


def declared_time_base(metadata: Mapping[str, MetadataValue]) -> TimeBase | None:
    """The time base the run metadata declares (``time_base``, else ``mode``), or None."""
    value = metadata.get(TIME_BASE_KEY)
    if value is not None:
        if value in TIME_BASES:
            wall = value == 'wall'
            return TimeBase(stamps_wall=wall, log_wall=wall, source=TIME_BASE_KEY)
        _LOG.warning('run metadata %s = %r is not one of %s; ignored', TIME_BASE_KEY, value,
                     ', '.join(TIME_BASES))
    mode = metadata.get('mode')
    if mode in ('realtime', 'lockstep'):
        return TimeBase(stamps_wall=mode == 'realtime', log_wall=True, source='mode')
    return None


def guess_time_base(log_ns: NDArray[np.int64], stamp_ns: NDArray[np.int64]) -> TimeBase:
    """The heuristic: wall time when the median |log time - stamp| <= the threshold."""
    if log_ns.size == 0:
        return TimeBase(stamps_wall=False, log_wall=True, source='heuristic')
    offset_s = np.abs(log_ns - stamp_ns) * 1e-9
    wall = bool(percentile(offset_s, 50.0) <= WALL_TIME_THRESHOLD_S)
    return TimeBase(stamps_wall=wall, log_wall=True, source='heuristic')


def loop_namespace(topics: Iterable[str], metadata: Mapping[str, MetadataValue]) -> str:
    """Namespace of the loop topics: metadata ``namespace``, else where encoder/counts is."""
    configured = metadata.get('namespace')
    if isinstance(configured, str) and configured.startswith('/'):
        return configured
    suffix = '/' + ENCODER_COUNTS.name
    for name in topics:
        if name.endswith(suffix):
            return name[:-len(suffix)] or '/'
    return NAMESPACE
