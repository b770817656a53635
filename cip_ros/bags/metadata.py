"""rosbag2's bag metadata (``metadata.yaml``, schema version 9) and the run metadata values.

The layout follows rosbag2_storage's ``yaml.hpp`` (``convert<BagMetadata>::encode``) key
by key: ``version``, ``storage_identifier``, ``duration``, ``starting_time``,
``message_count``, ``topics_with_message_count`` (``topic_metadata``: ``name``, ``type``,
``serialization_format``, ``offered_qos_profiles`` as a YAML sequence,
``type_description_hash``; and ``message_count``), ``compression_format``,
``compression_mode``, ``relative_file_paths``, ``files``, ``custom_data`` and
``ros_distro``. Storage files are named as rosbag2's ``SequentialWriter`` names them:
``<bag folder name>_0.mcap`` or ``<bag folder name>_0.db3``.

Run metadata (controller, alpha, scenario, mode, ``time_base``...) lives in
``custom_data`` as strings (numbers, booleans and null as JSON), and typed in the
sidecar ``run.yaml`` that is written as soon as it is set.

Both files are read here, for the analysis and for repair alike:
:func:`read_metadata_document` parses one, :func:`read_bag_info` checks a bag's
metadata.yaml, :func:`run_metadata` merges the run metadata of the two.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
from typing import Any

import yaml

from cip_ros.bags.errors import BagError
from cip_ros.core import config
from cip_ros.core.errors import ConfigError

METADATA_VERSION = 9
"""rosbag2 metadata schema version written (rosbag2_storage ``BagMetadata::version``)."""

METADATA_FILE = 'metadata.yaml'
METADATA_SIDECAR = 'run.yaml'
"""Typed run metadata, written beside the storage file as soon as it is set."""

ROS_DISTRO = 'kilted'
"""``ros_distro`` of the bags written: the distribution the graph runs (rosbag2 stores
``$ROS_DISTRO``)."""

STORAGE_EXTENSIONS = {'mcap': '.mcap', 'sqlite3': '.db3'}
"""Storage identifier to the extension of its files."""

TIME_BASE_KEY = 'time_base'
TIME_BASES = ('sim', 'wall')
"""Values of the run metadata key ``time_base``: the clock of the messages' stamps and of
the recorder's log times (``sim``: the simulation clock of ``/clock``; ``wall``: the
system clock)."""

UNKNOWN_START_NS = 2**63 - 1
"""``starting_time`` of a bag without messages (rosbag2 leaves the maximum)."""

INFINITE_DURATION = {'sec': 9223372036, 'nsec': 854775807}
"""rmw's ``RMW_DURATION_INFINITE`` as rosbag2 writes it in a QoS profile."""

MetadataValue = str | int | float | bool | None

INFO_LISTS = ('relative_file_paths', 'topics_with_message_count', 'files')
"""Entries of ``rosbag2_bagfile_information`` that are lists when present."""

_LOADER: Any = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)

_QOS_PRESETS: dict[str, tuple[str, str, int]] = {
    # name: (reliability, durability, keep_last depth)
    'reliable': ('reliable', 'volatile', 10),
    'best_effort': ('best_effort', 'volatile', 10),
    'sensor_data': ('best_effort', 'volatile', 5),
    'transient_local': ('reliable', 'transient_local', 1),
}


def storage_file_name(bag_name: str, storage: str) -> str:
    """Name of a bag's first storage file: ``<bag_name>_0.mcap`` or ``<bag_name>_0.db3``.

    rosbag2's ``SequentialWriter::format_storage_uri`` appends ``_<index>`` to the folder
    name and the storage plugin its extension.
    """
    return f'{bag_name}_0{STORAGE_EXTENSIONS[storage]}'


# -- QoS -----------------------------------------------------------------------------------

def qos_profile_yaml(*, reliability: str = 'reliable', durability: str = 'volatile',
                     history: str = 'keep_last', depth: int = 10,
                     avoid_ros_namespace_conventions: bool = False) -> str:
    """One offered QoS profile as rosbag2 (metadata version 9) writes it.

    Parameters
    ----------
    reliability, durability, history : str
        Lower-case policy names as rclpy's enums spell them
        (``QoSReliabilityPolicy.RELIABLE.name.lower()``).
    depth : int
        History depth (messages).
    avoid_ros_namespace_conventions : bool
        As in rclpy's ``QoSProfile``.

    Returns
    -------
    str
        YAML text accepted by :meth:`cip_ros.bags.writer.BagWriter.add_topic`.
    """
    profile = {'history': history, 'depth': int(depth), 'reliability': reliability,
               'durability': durability, 'deadline': dict(INFINITE_DURATION),
               'lifespan': dict(INFINITE_DURATION), 'liveliness': 'automatic',
               'liveliness_lease_duration': dict(INFINITE_DURATION),
               'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions)}
    return yaml.safe_dump([profile], sort_keys=False)


def parse_qos_profiles(qos: str | None) -> list[dict[str, Any]]:
    """Offered QoS profiles, as version-9 mappings, from a preset name or rosbag2's YAML.

    Parameters
    ----------
    qos : str or None
        ``None`` or ``''`` (no profile recorded), one of ``reliable``, ``best_effort``,
        ``sensor_data``, ``transient_local``, or the YAML list rosbag2 stores in
        ``offered_qos_profiles`` (metadata version 8, with numbers, or 9, with names).

    Raises
    ------
    BagError
        If the text is neither a preset nor a valid profile list.
    """
    from rosbags.rosbag2 import ReaderError
    from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos

    if qos is None or not qos.strip():
        return []
    preset = _QOS_PRESETS.get(qos.strip())
    text = qos if preset is None else qos_profile_yaml(
        reliability=preset[0], durability=preset[1], depth=preset[2])
    try:
        profiles: list[dict[str, Any]] = [dict(p) for p in dump_qos_v9(parse_qos(text))]
    except (ReaderError, KeyError, TypeError, ValueError, AttributeError) as err:
        msg = (f'QoS {qos!r} is neither a preset ({", ".join(_QOS_PRESETS)}) nor a rosbag2 '
               f'offered_qos_profiles list: {err!r}')
        raise BagError(msg) from err
    return profiles


def qos_profiles_text(profiles: Sequence[Mapping[str, Any]]) -> str:
    """The YAML sequence a storage file holds for a topic's profiles (``[]`` for none).

    rosbag2 writes ``serialize_rclcpp_qos_vector(profiles, 9)`` into the MCAP channel
    metadata and the sqlite3 ``topics`` table: the version-9 sequence as YAML text.
    """
    if not profiles:
        return '[]'
    return yaml.safe_dump([dict(p) for p in profiles], sort_keys=False).strip()


# -- run metadata values -------------------------------------------------------------------

def encode_metadata_value(value: MetadataValue) -> str:
    """A metadata value as the string rosbag2's ``custom_data`` holds.

    Strings stay as they are; numbers, booleans and ``None`` become JSON
    (``0.7``, ``true``, ``null``) so :func:`decode_metadata_value` restores them.

    Raises
    ------
    BagError
        If the value is not a str, int, float, bool or None, or is not finite.
    """
    if isinstance(value, str):
        return value
    if isinstance(value, float) and not math.isfinite(value):
        msg = f'metadata value {value!r} is not a finite number'
        raise BagError(msg)
    if value is None or isinstance(value, (bool, int, float)):
        return json.dumps(value)
    msg = f'metadata value {value!r} is a {type(value).__name__}; use str, int, float or bool'
    raise BagError(msg)


def decode_metadata_value(text: str) -> MetadataValue:
    """Inverse of :func:`encode_metadata_value` (a string reading as a number is a number)."""
    try:
        value = json.loads(text)
    except ValueError:
        return text
    if value is None or isinstance(value, (bool, int, float)):
        return value
    return text


# -- metadata.yaml -------------------------------------------------------------------------

@dataclass(frozen=True)
class TopicEntry:
    """One topic of ``topics_with_message_count``.

    Attributes
    ----------
    name, msgtype : str
        Topic name and ROS 2 type (``pkg/msg/Type``).
    type_hash : str
        RIHS01 type description hash.
    offered_qos : list of dict
        Version-9 QoS profiles (see :func:`parse_qos_profiles`).
    message_count : int
        Messages of the topic in the storage file.
    serialization_format : str
        ``cdr``.
    """

    name: str
    msgtype: str
    type_hash: str
    offered_qos: list[dict[str, Any]] = field(default_factory=list)
    message_count: int = 0
    serialization_format: str = 'cdr'


def bagfile_information(*, storage: str, file_name: str, topics: Iterable[TopicEntry],
                        start_ns: int | None, end_ns: int | None,
                        custom_data: Mapping[str, str], compression_format: str = '',
                        compression_mode: str = '') -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of a one-file bag.

    Parameters
    ----------
    storage : {'mcap', 'sqlite3'}
    file_name : str
        The storage file, relative to the bag folder.
    topics : iterable of TopicEntry
    start_ns, end_ns : int or None
        First and last log time of the messages (None for a bag without messages).
    custom_data : mapping of str to str
    compression_format, compression_mode : str
        rosbag2_compression's file or message compression (``''``: none; MCAP chunk
        compression is internal to the storage file and leaves both empty).
    """
    entries = list(topics)
    count = sum(t.message_count for t in entries)
    if start_ns is None or end_ns is None:
        start, duration = UNKNOWN_START_NS, 0
    else:
        start, duration = int(start_ns), max(0, int(end_ns) - int(start_ns))
    return {
        'version': METADATA_VERSION,
        'storage_identifier': storage,
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': t.name, 'type': t.msgtype,
                                'serialization_format': t.serialization_format,
                                'offered_qos_profiles': [dict(p) for p in t.offered_qos],
                                'type_description_hash': t.type_hash},
             'message_count': t.message_count}
            for t in entries],
        'compression_format': compression_format,
        'compression_mode': compression_mode,
        'relative_file_paths': [file_name],
        'files': [{'path': file_name,
                   'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration},
                   'message_count': count}],
        'custom_data': dict(custom_data),
        'ros_distro': ROS_DISTRO,
    }


def information_text(info: Mapping[str, Any]) -> str:
    """``rosbag2_bagfile_information`` as the YAML rosbag2 embeds in its storage files."""
    return yaml.safe_dump(dict(info), sort_keys=False)


def write_metadata_file(bag: Path, info: Mapping[str, Any]) -> None:
    """Write ``metadata.yaml`` atomically (a temporary file, then a rename).

    Raises
    ------
    OSError
        If it cannot be written; no partial metadata.yaml is left behind.
    """
    text = yaml.safe_dump({'rosbag2_bagfile_information': dict(info)}, sort_keys=False)
    _write_atomically(bag / METADATA_FILE, text)


def parse_run_description(text: str) -> dict[str, Any]:
    """The run description of ``recorder.metadata_json``; ConfigError if it is no object."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f'recorder.metadata_json = {text!r} is not JSON: {err}') from err
    if not isinstance(value, Mapping):
        raise ConfigError(f'recorder.metadata_json = {text!r} must be a JSON object')
    return dict(value)


def write_sidecar(bag: Path, metadata: Mapping[str, MetadataValue]) -> None:
    """Write the typed run metadata ``run.yaml`` atomically.

    Raises
    ------
    OSError
        If it cannot be written.
    """
    _write_atomically(bag / METADATA_SIDECAR,
                      yaml.safe_dump({'custom_data': dict(metadata)}, sort_keys=True))


def _write_atomically(target: Path, text: str) -> None:
    tmp = target.with_name(target.name + '.tmp')
    try:
        tmp.write_text(text, encoding='utf-8')
        os.replace(tmp, target)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


# -- reading metadata.yaml and run.yaml ----------------------------------------------------

def read_metadata_document(path: Path) -> Any:
    """Parsed YAML of a bag's metadata.yaml or of its run.yaml.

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


def bag_info_of(document: Any, meta: Path) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of a parsed metadata.yaml, its shape checked.

    Parameters
    ----------
    document : Any
        What :func:`read_metadata_document` returned for ``meta``.
    meta : Path
        The metadata.yaml, named in the errors.

    Raises
    ------
    BagError
        If it is no mapping, an entry of :data:`INFO_LISTS` is no list, or
        ``custom_data`` is no mapping.
    """
    info = document.get('rosbag2_bagfile_information') if isinstance(document, dict) else None
    if not isinstance(info, dict):
        msg = f'{meta} has no rosbag2_bagfile_information mapping'
        raise BagError(msg)
    for key in INFO_LISTS:
        if info.get(key) is not None and not isinstance(info[key], list):
            msg = (f'{meta}: rosbag2_bagfile_information.{key} must be a list, not '
                   f'{type(info[key]).__name__}')
            raise BagError(msg)
    custom = info.get('custom_data')
    if custom is not None and not isinstance(custom, dict):
        msg = f'{meta}: custom_data must be a mapping, not {type(custom).__name__}'
        raise BagError(msg)
    return info


def read_bag_info(bag: Path) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of a bag's metadata.yaml.

    Raises
    ------
    BagError
        If the folder or its metadata.yaml is missing or unreadable, or of the wrong shape
        (:func:`bag_information`).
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
    return bag_info_of(read_metadata_document(meta), meta)


def custom_data_metadata(info: Mapping[str, Any]) -> dict[str, MetadataValue] | None:
    """Run metadata of metadata.yaml's ``custom_data``, decoded; None without that mapping."""
    custom = info.get('custom_data')
    if not isinstance(custom, dict):
        return None
    return {str(k): decode_metadata_value(str(v)) for k, v in custom.items()}


def sidecar_metadata(document: Any) -> dict[str, MetadataValue] | None:
    """Run metadata of a parsed run.yaml; None without a ``custom_data`` mapping.

    Values other than str, int, float, bool and None are left out.
    """
    typed = document.get('custom_data') if isinstance(document, dict) else None
    if not isinstance(typed, dict):
        return None
    return {str(k): v for k, v in typed.items()
            if v is None or isinstance(v, (str, int, float, bool))}


def run_metadata(bag: Path, info: Mapping[str, Any] | None = None) -> dict[str, MetadataValue]:
    """Run metadata: metadata.yaml ``custom_data``, overridden by the typed ``run.yaml``.

    Parameters
    ----------
    bag : Path
        The bag folder.
    info : mapping, optional
        Its ``rosbag2_bagfile_information`` when read already (else :func:`read_bag_info`).

    Raises
    ------
    BagError
        If a file cannot be read, or run.yaml holds something other than a
        ``custom_data`` mapping.
    """
    info = read_bag_info(bag) if info is None else info
    result = custom_data_metadata(info) or {}
    sidecar = bag / METADATA_SIDECAR
    if sidecar.exists():
        document = read_metadata_document(sidecar)
        typed = sidecar_metadata(document)
        if document is not None and typed is None:
            msg = f'run metadata {sidecar} must hold a custom_data mapping'
            raise BagError(msg)
        result.update(typed or {})
    return result
