r"""Frames of the device protocol: COBS framing, CRC-16, encode and decode of every type.

A frame on the wire is ``COBS(payload + crc16_le(payload)) + b'\\x00'``. The CRC is
CRC-16/IBM-3740 (CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor),
computed with the standard library's ``binascii.crc_hqx`` (the same CRC, in C); the tests
compare it with crcmod's ``crc-ccitt-false`` and with the spec's bitwise definition.

Decoding checks, in this order, and raises the first failure: COBS
(:class:`FramingError`), size bounds (:class:`FramingError`), CRC (:class:`CrcError`),
version (:class:`VersionError`), type (:class:`UnknownTypeError`), length for the type
(:class:`LengthError`), field values (:class:`FieldError`). The C codec keeps the same
order, so both name the same error for every invalid vector.
"""

from __future__ import annotations

from binascii import crc_hqx
from collections.abc import Callable
import struct
from typing import NamedTuple

from cobs import cobs  # type: ignore[import-untyped]

from cip_ros.device.errors import (
    CrcError,
    FieldError,
    FramingError,
    LengthError,
    ProtocolError,
    UnknownTypeError,
    VersionError,
)
from cip_ros.device.protocol import (
    CRC_BYTES,
    CRC_INIT,
    DELIMITER,
    Field,
    HEADER_BYTES,
    LAYOUTS,
    MAX_DECODED_BYTES,
    MAX_ENCODED_BYTES,
    Message,
    MESSAGE_CLASSES,
    MessageType,
    MIN_DECODED_BYTES,
    PROTOCOL_VERSION,
)

_DELIMITER = bytes([DELIMITER])
_FIELD_RANGES = {
    'B': (0, 0xFF), 'H': (0, 0xFFFF), 'I': (0, 0xFFFF_FFFF),
    'b': (-0x80, 0x7F), 'h': (-0x8000, 0x7FFF), 'i': (-0x8000_0000, 0x7FFF_FFFF),
}


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/IBM-3740 of ``data`` (fast path, ``binascii.crc_hqx``)."""
    return crc_hqx(data, CRC_INIT)


class _Layout(NamedTuple):
    message_type: MessageType
    cls: type[Message]
    packer: struct.Struct  # version, type, seq, fields
    unpacker: struct.Struct  # seq, fields (version and type skipped as pad bytes)
    fields: tuple[Field, ...]
    text_index: int  # index in the message tuple of a char[16] field, or -1


def _layout(message_type: MessageType) -> _Layout:
    fields = LAYOUTS[message_type]
    codes = ''.join(f.code for f in fields)
    text = [i + 1 for i, f in enumerate(fields) if f.code == '16s']
    return _Layout(message_type, MESSAGE_CLASSES[message_type], struct.Struct('<BBI' + codes),
                   struct.Struct('<xxI' + codes), fields, text[0] if text else -1)


_BY_TYPE: dict[int, _Layout] = {int(t): _layout(t) for t in MessageType}
_BY_CLASS: dict[type, _Layout] = {lay.cls: lay for lay in _BY_TYPE.values()}


def _text_to_bytes(name: str, value: object) -> bytes:
    if isinstance(value, str) and len(value) <= 16 and \
            all(' ' <= c <= '~' for c in value):
        return value.encode('ascii')
    raise FieldError(f'{name} = {value!r} must be a str of at most 16 printable ASCII '
                     f'characters')


def _bytes_to_text(name: str, raw: bytes) -> str:
    text = raw.rstrip(b'\x00')
    if not all(0x20 <= b <= 0x7E for b in text):
        raise FieldError(f'{name} = {raw!r} is not printable ASCII padded with NUL bytes')
    return text.decode('ascii')


def _field_error(layout: _Layout, message: Message, seq: int | None,
                 version: int) -> ProtocolError:
    """Name the first field of ``message`` its type cannot carry."""
    values: list[tuple[str, str, object]] = [
        ('version', 'B', version), ('seq', 'I', message[0] if seq is None else seq)]
    values += [(f.name, f.code, message[i + 1]) for i, f in enumerate(layout.fields)]
    for name, code, value in values:
        if code == '16s':
            continue
        low, high = _FIELD_RANGES[code]
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            return FieldError(f'{layout.message_type.name}.{name} = {value!r} is not an '
                              f'integer in [{low}, {high}]')
    return FieldError(f'{layout.message_type.name}: cannot encode {message!r}')


def encode_payload(message: Message, seq: int | None = None, *,
                   version: int = PROTOCOL_VERSION) -> bytes:
    """The payload (header and fields) of ``message``; ``seq`` replaces ``message.seq``."""
    layout = _BY_CLASS.get(type(message))
    if layout is None:
        raise ProtocolError(f'{message!r} is not a message of the device protocol')
    try:
        if layout.text_index >= 0:
            values = list(message)
            i = layout.text_index
            values[i] = _text_to_bytes(layout.fields[i - 1].name, values[i])
            if seq is not None:
                values[0] = seq
            return layout.packer.pack(version, layout.message_type, *values)
        if seq is None:
            return layout.packer.pack(version, layout.message_type, *message)
        return layout.packer.pack(version, layout.message_type, seq, *message[1:])
    except struct.error as err:
        raise _field_error(layout, message, seq, version) from err


def frame_payload(payload: bytes | bytearray) -> bytes:
    """Wire frame of a payload: COBS of payload and CRC (little-endian), then 0x00."""
    encoded: bytes = cobs.encode(payload + crc_hqx(payload, CRC_INIT).to_bytes(2, 'little'))
    return encoded + _DELIMITER


def encode(message: Message, seq: int | None = None, *,
           version: int = PROTOCOL_VERSION) -> bytes:
    """Wire frame of ``message`` including the trailing 0x00 delimiter.

    Parameters
    ----------
    message : Message
        Any message; its ``seq`` is used unless ``seq`` is given.
    seq : int, optional
        Sequence number to send instead of ``message.seq`` (a link's own counter).
    version : int
        Header version byte (a test device may claim another version).

    Raises
    ------
    FieldError
        A field is out of the range of its type, naming the field, value and range.
    """
    return frame_payload(encode_payload(message, seq, version=version))


def unframe(frame: bytes | bytearray | memoryview) -> bytes:
    """COBS-decode one frame (the bytes between delimiters) and check its size and CRC.

    Returns the payload without the CRC.
    """
    if len(frame) > MAX_ENCODED_BYTES:
        raise FramingError(f'frame of {len(frame)} bytes exceeds the maximum of '
                           f'{MAX_ENCODED_BYTES} encoded bytes')
    try:
        raw: bytes = cobs.decode(frame)
    except cobs.DecodeError as err:
        raise FramingError(f'invalid COBS frame: {err}') from err
    n = len(raw)
    if n < MIN_DECODED_BYTES:
        raise FramingError(f'decoded frame of {n} bytes is shorter than the minimum of '
                           f'{MIN_DECODED_BYTES} (header and CRC)')
    if n > MAX_DECODED_BYTES:
        raise FramingError(f'decoded frame of {n} bytes exceeds the maximum of '
                           f'{MAX_DECODED_BYTES}')
    payload = raw[:-CRC_BYTES]
    expected = crc_hqx(payload, CRC_INIT)
    got = raw[-2] | raw[-1] << 8
    if got != expected:
        raise CrcError(f'CRC 0x{got:04X} does not match 0x{expected:04X} of the '
                       f'{n - CRC_BYTES}-byte payload')
    return payload


def decode_payload(payload: bytes, *, version: int = PROTOCOL_VERSION) -> Message:
    """Decode a CRC-checked payload (header and fields) into its message."""
    seq = int.from_bytes(payload[2:HEADER_BYTES], 'little')
    got_version, message_type = payload[0], payload[1]
    if got_version != version:
        raise VersionError(f'frame of type 0x{message_type:02X} seq {seq} has protocol '
                           f'version {got_version}; this end speaks {version}',
                           got_version, message_type, seq)
    layout = _BY_TYPE.get(message_type)
    if layout is None:
        raise UnknownTypeError(f'unknown message type 0x{message_type:02X} (seq {seq})',
                               message_type, seq)
    if len(payload) != layout.packer.size:
        raise LengthError(f'{layout.message_type.name} payload of {len(payload)} bytes; the '
                          f'type has {layout.packer.size}', message_type, seq,
                          layout.packer.size)
    values = layout.unpacker.unpack(payload)
    if layout.text_index >= 0:
        i = layout.text_index
        text = _bytes_to_text(layout.fields[i - 1].name, values[i])
        values = values[:i] + (text,) + values[i + 1:]
    return layout.cls._make(values)


def decode(frame: bytes | bytearray | memoryview, *, version: int = PROTOCOL_VERSION) -> Message:
    """Decode one frame (COBS bytes between delimiters, without the 0x00).

    Raises
    ------
    ProtocolError
        Its subclass names the first check that failed (see the module docstring).
    """
    payload = unframe(frame)
    # The common case inline: one STATE per millisecond.
    if payload[0] == version and payload[1] == 0x81 and len(payload) == _STATE_SIZE:
        return _STATE_MAKE(_STATE_UNPACK(payload))
    return decode_payload(payload, version=version)


_STATE_LAYOUT = _BY_TYPE[MessageType.STATE]
_STATE_SIZE = _STATE_LAYOUT.packer.size
_STATE_UNPACK = _STATE_LAYOUT.unpacker.unpack
_STATE_MAKE = _STATE_LAYOUT.cls._make


class FastLayout(NamedTuple):
    """One type's payload size, unpacker and constructor, for a receiver's own fast path."""

    size: int
    unpack: Callable[[bytes], tuple[object, ...]]
    make: Callable[[tuple[object, ...]], Message]


STATE_FAST = FastLayout(_STATE_SIZE, _STATE_UNPACK, _STATE_MAKE)
"""The STATE's layout: a receiver that has checked the CRC decodes the 1 kHz stream with it."""


def payload_size(message_type: MessageType) -> int:
    """Payload length of a message type (bytes)."""
    return _BY_TYPE[message_type].packer.size


class FrameBuffer:
    """Splits a byte stream into frames on 0x00 and resynchronises after trouble.

    ``feed`` returns the complete frames (without the delimiter). Empty frames (two
    delimiters in a row) are skipped. A frame longer than ``MAX_ENCODED_BYTES`` is
    dropped up to the next delimiter and counted in ``overlong``. After :meth:`resync`
    (and at start unless ``synced``) the bytes before the next delimiter may be the
    stale tail of a frame whose start was missed: they are returned as a frame only if
    ``accept`` says so (default: :func:`frame_is_valid`), else dropped and counted in
    ``stale_partials``.
    """

    _SYNCED, _STALE, _OVERLONG = 0, 1, 2

    def __init__(self, *, synced: bool = False,
                 accept: Callable[[bytes], bool] | None = None) -> None:
        self._pending = bytearray()
        self._mode = self._SYNCED if synced else self._STALE
        self._accept = accept or frame_is_valid
        self._dropped = False  # resync dropped pending bytes
        self.overlong = 0
        self.stale_partials = 0

    def resync(self) -> None:
        """Forget the pending bytes and treat the stream up to the next delimiter as stale."""
        self._dropped = self._dropped or bool(self._pending)
        self._pending.clear()
        self._mode = self._STALE

    @property
    def pending_bytes(self) -> int:
        """Bytes held after the last delimiter."""
        return len(self._pending)

    def feed(self, data: bytes | bytearray) -> list[bytes]:
        """Append received bytes; return every frame they complete."""
        frames: list[bytes] = []
        pending = self._pending
        start, end = 0, len(data)
        while start < end:
            at = data.find(_DELIMITER, start)
            if at < 0:
                if self._mode != self._OVERLONG:
                    pending += data[start:]
                    if len(pending) > MAX_ENCODED_BYTES:
                        if self._mode == self._STALE:
                            self.stale_partials += 1
                            self._dropped = False
                        else:
                            self.overlong += 1
                        pending.clear()
                        self._mode = self._OVERLONG
                break
            if self._mode == self._OVERLONG:
                self._mode = self._SYNCED
                start = at + 1
                continue
            if pending:
                pending += data[start:at]
                frame = bytes(pending)
                pending.clear()
            else:
                frame = bytes(data[start:at])
            if self._mode == self._STALE:
                self._mode = self._SYNCED
                rejected = bool(frame) and not self._accept(frame)
                if rejected or self._dropped:
                    self.stale_partials += 1
                if rejected:
                    frame = b''
                self._dropped = False
            if len(frame) > MAX_ENCODED_BYTES:
                self.overlong += 1
            elif frame:
                frames.append(frame)
            start = at + 1
        return frames


def frame_is_valid(frame: bytes) -> bool:
    """The frame passes COBS, the size bounds and the CRC (steps 1-3 of decoding)."""
    try:
        unframe(frame)
    except ProtocolError:
        return False
    return True
