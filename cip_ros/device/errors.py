"""Errors of the device package: why a frame was refused, why a port cannot be used.

A frame is checked in a fixed order (COBS, size, CRC, version, type, length, fields)
and the first check that fails names the error, so the Python and C codecs agree on
the class of every invalid vector in ``test/data/device_protocol_vectors.txt``.
"""

from __future__ import annotations

from cip_ros.core.errors import CipError, MessageError


class ProtocolError(MessageError):
    """A frame of the device protocol cannot be decoded or encoded."""


class FramingError(ProtocolError):
    """Not a frame: invalid COBS, or shorter or longer than the protocol allows."""


class CrcError(ProtocolError):
    """The CRC-16 of the payload does not match its trailer."""


class VersionError(ProtocolError):
    """The frame's protocol version is not the one this codec speaks.

    ``seq`` and ``message_type`` are the header's, which every version keeps in place,
    so a receiver can name the refused frame in a NAK.
    """

    def __init__(self, message: str, version: int, message_type: int, seq: int) -> None:
        super().__init__(message)
        self.version = version
        self.message_type = message_type
        self.seq = seq


class UnknownTypeError(ProtocolError):
    """The header's message type is not one of the protocol's."""

    def __init__(self, message: str, message_type: int, seq: int) -> None:
        super().__init__(message)
        self.message_type = message_type
        self.seq = seq


class LengthError(ProtocolError):
    """The payload length is not the one its message type has."""

    def __init__(self, message: str, message_type: int, seq: int, expected: int) -> None:
        super().__init__(message)
        self.message_type = message_type
        self.seq = seq
        self.expected = expected


class FieldError(ProtocolError):
    """A field holds a value its type cannot carry (out of range, not ASCII)."""


class LinkError(CipError, OSError):
    """A serial port cannot be opened, written or configured."""


class CalibrationError(CipError, RuntimeError):
    """No encoder calibration now: no sample has come yet, or the joint is not still."""


class DeviceError(CipError, RuntimeError):
    """The device cannot be used: refused, faulted, lost or of another kind than configured.

    The message says what happened and names the values and parameters involved.
    """


ERROR_CLASSES: dict[str, type[ProtocolError]] = {
    cls.__name__: cls
    for cls in (FramingError, CrcError, VersionError, UnknownTypeError, LengthError, FieldError)
}
"""The error classes named in the vector file, by name."""
