"""Domain exceptions of the cip_ros core.

Every exception subclasses a builtin so callers that only know Python's own
hierarchy still catch them (python-control does the same with
``ControlArgument(TypeError)``).
"""

from __future__ import annotations


class CipError(Exception):
    """Base class of every error raised on purpose by cip_ros."""


class ConfigError(CipError, ValueError):
    """A configuration value is missing, of the wrong type or out of range.

    The message names the parameter, the value and the limit.
    """


class DesignError(CipError, ValueError):
    """A controller or estimator cannot be designed from the given model."""


class MessageError(CipError, ValueError):
    """An incoming sample (measurement, command) is malformed or non-finite."""
