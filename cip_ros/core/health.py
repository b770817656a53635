"""The health a node reports on /diagnostics, as a ROS-free record."""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple


class Health(IntEnum):
    """Level of a node's health report (the values of diagnostic_msgs/DiagnosticStatus)."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


class HealthReport(NamedTuple):
    """What one node reports on /diagnostics: a level, a summary and key-value pairs."""

    name: str
    level: Health
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...]

    def value(self, key: str) -> str:
        """The value reported under ``key``."""
        for k, v in self.values:
            if k == key:
                return v
        raise KeyError(f'{self.name} reports no {key!r}; it reports '
                       f'{", ".join(k for k, _ in self.values)}')
