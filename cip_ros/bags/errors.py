"""The error of the bag package."""

from __future__ import annotations

from cip_ros.core.errors import CipError


class BagError(CipError, OSError):
    """A bag cannot be read, written or repaired."""
