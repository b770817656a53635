"""A bag's metadata: rosbag2's metadata.yaml, the run metadata and the time base.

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
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
import yaml

from cip_ros.bags.errors import BagError
from cip_ros.bags.metadata import (
    decode_metadata_value,
    METADATA_FILE,
    METADATA_SIDECAR,
    MetadataValue,
    TIME_BASE_KEY,
    TIME_BASES,
)
from cip_ros.core import config
from cip_ros.core.errors import ConfigError
from cip_ros.core.stats import percentile
from cip_ros.graph.topics import ENCODER_COUNTS, NAMESPACE

_LOG = logging.getLogger(__name__)

WALL_TIME_THRESHOLD_S = 1.0
"""Stamps count as wall time when the median |log time - stamp| is below this (s)."""

HEURISTIC_SAMPLES = 10_000
"""Messages the time-base heuristic looks at (the first ones in storage order)."""

_LOADER: Any = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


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


def read_yaml(path: Path) -> Any:
    """Parsed YAML of ``path`` (a bag's metadata.yaml or run.yaml).

    Raises
    ------
    BagError
        If it cannot be read, is not UTF-8 or not YAML (one line naming the file and why).
    """
    what = 'run metadata' if path.name == METADATA_SIDECAR else 'bag metadata'
    try:
        return config.read_yaml(path, what, _LOADER)
    except ConfigError as err:
        raise BagError(str(err)) from err


LISTS = ('relative_file_paths', 'topics_with_message_count', 'files')
"""Entries of rosbag2_bagfile_information that are lists when present."""


def read_bag_info(bag: Path) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of a bag's metadata.yaml.

    Raises
    ------
    BagError
        If the folder or its metadata.yaml is missing or unreadable.
    """
    if not bag.is_dir():
        what = 'does not exist' if not bag.exists() else 'is not a folder'
        msg = f'bag {bag} {what}; a rosbag2 bag is a folder with metadata.yaml'
        raise BagError(msg)
    meta = bag / METADATA_FILE
    if not meta.is_file():
        storage = sorted(p.name for p in bag.iterdir() if p.suffix in ('.mcap', '.db3'))
        hint = (f'; it holds {", ".join(storage)}: a recording that was killed, or stopped '
                f'by a full disk? run `repair {bag}` first') if storage else ''
        msg = f'{bag} is not a rosbag2 bag: no metadata.yaml{hint}'
        raise BagError(msg)
    document = read_yaml(meta)
    info = document.get('rosbag2_bagfile_information') if isinstance(document, dict) else None
    if not isinstance(info, dict):
        msg = f'{meta} has no rosbag2_bagfile_information mapping'
        raise BagError(msg)
    for key in LISTS:
        if info.get(key) is not None and not isinstance(info[key], list):
            msg = (f'{meta}: rosbag2_bagfile_information.{key} must be a list, not '
                   f'{type(info[key]).__name__}')
            raise BagError(msg)
    custom = info.get('custom_data')
    if custom is not None and not isinstance(custom, dict):
        msg = f'{meta}: custom_data must be a mapping, not {type(custom).__name__}'
        raise BagError(msg)
    return info


def run_metadata(bag: Path, info: Mapping[str, Any] | None = None) -> dict[str, MetadataValue]:
    """Run metadata: metadata.yaml ``custom_data``, overridden by the typed ``run.yaml``."""
    info = read_bag_info(bag) if info is None else info
    result: dict[str, MetadataValue] = {}
    custom = info.get('custom_data') or {}
    if isinstance(custom, dict):
        result.update({str(k): decode_metadata_value(str(v)) for k, v in custom.items()})
    sidecar = bag / METADATA_SIDECAR
    if sidecar.exists():
        document = read_yaml(sidecar)
        typed = document.get('custom_data') if isinstance(document, dict) else None
        if document is not None and not isinstance(typed, dict):
            msg = f'run metadata {sidecar} must hold a custom_data mapping'
            raise BagError(msg)
        if isinstance(typed, dict):
            result.update({str(k): v for k, v in typed.items()
                           if v is None or isinstance(v, (str, int, float, bool))})
    return result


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
