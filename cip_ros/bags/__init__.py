"""ROS-free rosbag2 recording and repair for the cip_ros graph (built on rosbags).

``BagWriter`` writes raw CDR bytes durably (MCAP chunks closed, or sqlite3 commits,
every ``flush_period_s``); ``repair_bag`` rebuilds a complete bag from a killed
recording. The repair names are imported lazily so a recorder does not load ``mcap``.
"""

from __future__ import annotations

from typing import Any

from cip_ros.bags.writer import (
    BagWriter,
    METADATA_SIDECAR,
    MetadataValue,
    qos_profile_yaml,
    ros_typestore,
    STORAGES,
)

__all__ = ['BagWriter', 'METADATA_SIDECAR', 'MetadataValue', 'qos_profile_yaml',
           'RepairReport', 'repair_bag', 'ros_typestore', 'STORAGES']


def __getattr__(name: str) -> Any:
    if name in ('RepairReport', 'repair_bag'):
        from cip_ros.bags import repair
        return getattr(repair, name)
    msg = f'module {__name__!r} has no attribute {name!r}'
    raise AttributeError(msg)
