"""ROS-free rosbag2 recording and repair for the cip_ros graph.

``BagWriter`` writes raw CDR bytes into a bag laid out as rosbag2 lays it out
(``<name>_0.mcap`` or ``<name>_0.db3``, metadata.yaml of schema version 9), durably
(chunks written, or transactions committed, every ``flush_period_s``) and safely on a
full disk (a failed state instead of an exception, a metadata.yaml that never claims
more than the file holds). ``repair_bag`` rebuilds a complete bag from a killed or
failed recording. The repair names are imported lazily so a recorder does not load
``mcap``'s reader.
"""

from __future__ import annotations

from typing import Any

from cip_ros.bags.metadata import (
    METADATA_FILE,
    METADATA_SIDECAR,
    MetadataValue,
    qos_profile_yaml,
    ROS_DISTRO,
    storage_file_name,
    TIME_BASE_KEY,
    TIME_BASES,
)
from cip_ros.bags.writer import BagFailure, BagWriter, COMPRESSIONS, ros_typestore, STORAGES

__all__ = ['BagFailure', 'BagWriter', 'COMPRESSIONS', 'METADATA_FILE', 'METADATA_SIDECAR',
           'MetadataValue', 'qos_profile_yaml', 'RepairReport', 'repair_bag', 'ROS_DISTRO',
           'ros_typestore', 'storage_file_name', 'STORAGES', 'TIME_BASE_KEY', 'TIME_BASES']


def __getattr__(name: str) -> Any:
    if name in ('RepairReport', 'repair_bag'):
        from cip_ros.bags import repair
        return getattr(repair, name)
    msg = f'module {__name__!r} has no attribute {name!r}'
    raise AttributeError(msg)
