"""The cip_ros device protocol, version 1: message types, field layouts, constants, limits.

``docs/device_protocol.md`` is the specification; this module holds the same facts in
the form the codec and the virtual device read. Every payload starts with the header
(version u8, type u8, sequence number u32) and continues with the fields of its type,
little-endian and packed, in the order of :data:`LAYOUTS`. A test checks the tables of
the specification against these layouts.

Units are integers throughout so that the firmware needs no floating point in its
tick: time in microseconds, step rates in millisteps per second, accelerations in
steps per second squared. With the 1 ms tick an acceleration of A steps/s^2 changes
the rate by exactly A millisteps/s per tick.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

PROTOCOL_VERSION = 1
"""The version this package speaks (header byte 0 of every frame)."""

HEADER_BYTES = 6
"""Version (u8), type (u8), sequence number (u32)."""
CRC_BYTES = 2
"""CRC-16 trailer after the payload, little-endian."""
MAX_PAYLOAD_BYTES = 124
"""Largest payload (header + fields) a receiver must accept; v1 uses at most 63."""
MAX_DECODED_BYTES = MAX_PAYLOAD_BYTES + CRC_BYTES
"""Largest COBS-decoded frame (payload + CRC)."""
MAX_ENCODED_BYTES = MAX_DECODED_BYTES + 1
"""Largest COBS-encoded frame, without its 0x00 delimiter (one overhead byte below 254)."""
MIN_DECODED_BYTES = HEADER_BYTES + CRC_BYTES
"""Shortest valid decoded frame: a header and the CRC."""
DELIMITER = 0x00
"""Frame delimiter on the wire."""

CRC_NAME = 'CRC-16/IBM-3740'
"""The CRC of every frame (also known as CRC-16/CCITT-FALSE; ``crc.Crc16.IBM_3740``)."""
CRC_POLYNOMIAL = 0x1021
CRC_INIT = 0xFFFF
CRC_REFIN = False
CRC_REFOUT = False
CRC_XOROUT = 0x0000
CRC_CHECK = 0x29B1
"""CRC of the ASCII bytes ``123456789`` under this configuration."""

TICK_US = 1000
"""The device's fixed sample period in protocol version 1 (us): STATE at 1 kHz."""
ARM_MAX_AGE_US = 50_000
"""ARM must name a STATE at most this old (device time, us), else STALE_STATE."""
SEQ_MODULUS = 1 << 32
"""Sequence numbers and device times are unsigned 32-bit and wrap."""
COUNT_MODULUS = 1 << 32
"""Encoder counts and total steps are signed 32-bit two's complement and wrap."""


class MessageType(enum.IntEnum):
    """Header byte 1. Host to device below 0x80, device to host from 0x80."""

    COMMAND = 0x01
    IDENTIFY = 0x02
    CONFIG = 0x03
    ARM = 0x04
    DISARM = 0x05
    PING = 0x06
    STATE = 0x81
    IDENTITY = 0x82
    ACK = 0x83
    NAK = 0x84


REQUEST_TYPES = frozenset({MessageType.IDENTIFY, MessageType.CONFIG, MessageType.ARM,
                           MessageType.DISARM, MessageType.PING})
"""Host messages answered by exactly one ACK, NAK or (for IDENTIFY) IDENTITY."""
HOST_TYPES = REQUEST_TYPES | {MessageType.COMMAND}
DEVICE_TYPES = frozenset({MessageType.STATE, MessageType.IDENTITY, MessageType.ACK,
                          MessageType.NAK})


class DeviceMode(enum.IntEnum):
    """STATE ``mode``: the device's state machine."""

    DISARMED = 0
    """Outputs disabled, rate 0; COMMANDs are not applied; ARM is accepted."""
    ARMED = 1
    """Outputs enabled; each tick applies the newest valid COMMAND within the limits."""
    RAMPING = 2
    """Outputs enabled, decelerating to rest at the deceleration limit, then DISARMED."""
    FAULT = 3
    """Outputs disabled while the driver's fault input is active; ARM is refused."""


class Status(enum.IntFlag):
    """STATE ``status``: conditions of this tick (not latched)."""

    OUTPUTS_ENABLED = 1 << 0
    CONFIGURED = 1 << 1
    END_STOP_NEG = 1 << 2
    END_STOP_POS = 1 << 3
    DRIVER_FAULT = 1 << 4
    COMMAND_APPLIED = 1 << 5
    RATE_LIMITED = 1 << 6
    ACCEL_LIMITED = 1 << 7
    DIRECTION_BLOCKED = 1 << 8
    COMMAND_STALE = 1 << 9
    LATE_TICK = 1 << 10


class Fault(enum.IntFlag):
    """STATE ``faults``: latched events, cleared only by an accepted ARM."""

    COMMAND_TIMEOUT = 1 << 0
    END_STOP = 1 << 1
    DRIVER_FAULT = 1 << 2
    POWER_ON = 1 << 3


class EndStopMode(enum.IntEnum):
    """CONFIG ``end_stop_mode``: what the device does when the cart reaches an end stop."""

    STOP = 0
    """Rate 0 at once, outputs disabled (DISARMED), END_STOP latched."""
    RAMP = 1
    """RAMPING at the deceleration limit, then DISARMED, END_STOP latched."""


class NakReason(enum.IntEnum):
    """NAK ``reason``; ``detail`` and ``field_offset`` as the specification says."""

    UNKNOWN_TYPE = 1
    WRONG_VERSION = 2
    BAD_LENGTH = 3
    BAD_VALUE = 4
    BAD_STATE = 5
    FAULT_ACTIVE = 6
    NOT_CONFIGURED = 7
    STALE_STATE = 8


class Field(NamedTuple):
    """One field of a payload after the header."""

    name: str
    code: str
    """``struct`` code: B/H/I unsigned 8/16/32, b/h/i signed, 16s a 16-byte string."""
    unit: str
    description: str


_U8, _U16, _U32, _I32, _STR16 = 'B', 'H', 'I', 'i', '16s'

LAYOUTS: dict[MessageType, tuple[Field, ...]] = {
    MessageType.COMMAND: (
        Field('rate_millisteps_s', _I32, 'millisteps/s', 'step rate to run at, signed'),
        Field('expires_us', _U32, 'us (device time)', 'do not hold this rate at or after '
              'this device time'),
        Field('state_seq', _U32, '', 'seq of the STATE this command answers'),
    ),
    MessageType.IDENTIFY: (),
    MessageType.CONFIG: (
        Field('max_rate_millisteps_s', _U32, 'millisteps/s', 'largest absolute step rate'),
        Field('accel_steps_s2', _U32, 'steps/s^2', 'largest rate change while ARMED'),
        Field('decel_steps_s2', _U32, 'steps/s^2', 'rate change of the stop ramp'),
        Field('command_timeout_us', _U32, 'us', 'longest a COMMAND is held'),
        Field('end_stop_mode', _U8, '', 'EndStopMode: 0 STOP, 1 RAMP'),
    ),
    MessageType.ARM: (
        Field('state_t_us', _U32, 'us (device time)', 't_us of the STATE the host '
              'checked before arming'),
    ),
    MessageType.DISARM: (),
    MessageType.PING: (),
    MessageType.STATE: (
        Field('t_us', _U32, 'us (device time)', 'time of the sample (tick)'),
        Field('cart_counts', _I32, 'counts', 'cart encoder, wraps'),
        Field('pendulum_counts', _I32, 'counts', 'pendulum encoder, wraps'),
        Field('steps_total', _I32, 'steps', 'steps issued up to t_us, signed, wraps'),
        Field('rate_millisteps_s', _I32, 'millisteps/s', 'step rate from t_us to the next '
              'tick'),
        Field('command_seq', _U32, '', 'seq of the last COMMAND applied (0: none)'),
        Field('command_rx_us', _U32, 'us (device time)', 'arrival time of that COMMAND'),
        Field('mode', _U8, '', 'DeviceMode'),
        Field('status', _U16, '', 'Status bits of this tick'),
        Field('faults', _U16, '', 'Fault bits latched since the last accepted ARM'),
        Field('rx_errors', _U16, 'frames', 'frames the device dropped (COBS, CRC, length '
              'bounds), wraps'),
        Field('commands_dropped', _U16, 'commands', 'COMMANDs received but not applied, '
              'wraps'),
    ),
    MessageType.IDENTITY: (
        Field('request_seq', _U32, '', 'seq of the IDENTIFY answered'),
        Field('firmware_id', _STR16, '', 'ASCII name, NUL-padded'),
        Field('firmware_version', _U32, '', 'major * 65536 + minor * 256 + patch'),
        Field('tick_us', _U32, 'us', 'sample period (1000 in v1)'),
        Field('cart_counts_per_m', _U32, 'counts/m', 'cart encoder resolution'),
        Field('pendulum_counts_per_rev', _U32, 'counts/rev', 'pendulum encoder resolution'),
        Field('steps_per_m', _U32, 'steps/m', 'driver steps (microsteps) per metre of cart '
              'travel'),
        Field('max_rate_millisteps_s', _U32, 'millisteps/s', 'largest rate CONFIG accepts'),
        Field('max_accel_steps_s2', _U32, 'steps/s^2', 'largest accel/decel CONFIG accepts'),
        Field('min_command_timeout_us', _U32, 'us', 'shortest command timeout CONFIG '
              'accepts'),
        Field('max_command_timeout_us', _U32, 'us', 'longest command timeout CONFIG '
              'accepts'),
        Field('end_stop_modes', _U8, '', 'bit m set: EndStopMode m supported'),
    ),
    MessageType.ACK: (
        Field('request_seq', _U32, '', 'seq of the request answered'),
        Field('request_type', _U8, '', 'type of the request answered'),
        Field('rx_us', _U32, 'us (device time)', 'arrival time of the request'),
    ),
    MessageType.NAK: (
        Field('request_seq', _U32, '', 'seq of the frame refused'),
        Field('request_type', _U8, '', 'type of the frame refused'),
        Field('reason', _U8, '', 'NakReason'),
        Field('field_offset', _U8, 'bytes', 'BAD_VALUE: payload offset of the field, else 0'),
        Field('detail', _U32, '', 'what the reason names (see the NAK table)'),
    ),
}


class Command(NamedTuple):
    """Host to device, one per STATE: the step rate to run at from the next tick."""

    seq: int
    rate_millisteps_s: int
    expires_us: int
    state_seq: int


class Identify(NamedTuple):
    """Host to device: ask for the IDENTITY."""

    seq: int


class Configure(NamedTuple):
    """Host to device: the limits and timeouts (CONFIG), accepted only when not moving."""

    seq: int
    max_rate_millisteps_s: int
    accel_steps_s2: int
    decel_steps_s2: int
    command_timeout_us: int
    end_stop_mode: int


class Arm(NamedTuple):
    """Host to device: enable the outputs, naming the fresh STATE that allowed it."""

    seq: int
    state_t_us: int


class Disarm(NamedTuple):
    """Host to device: ramp to rest at the deceleration limit, then disable the outputs."""

    seq: int


class Ping(NamedTuple):
    """Host to device: answered by an ACK carrying the arrival time."""

    seq: int


class State(NamedTuple):
    """Device to host at every tick, unasked."""

    seq: int
    t_us: int
    cart_counts: int
    pendulum_counts: int
    steps_total: int
    rate_millisteps_s: int
    command_seq: int
    command_rx_us: int
    mode: int
    status: int
    faults: int
    rx_errors: int
    commands_dropped: int


class Identity(NamedTuple):
    """Device to host: the answer to IDENTIFY."""

    seq: int
    request_seq: int
    firmware_id: str
    firmware_version: int
    tick_us: int
    cart_counts_per_m: int
    pendulum_counts_per_rev: int
    steps_per_m: int
    max_rate_millisteps_s: int
    max_accel_steps_s2: int
    min_command_timeout_us: int
    max_command_timeout_us: int
    end_stop_modes: int


class Ack(NamedTuple):
    """Device to host: a request was accepted."""

    seq: int
    request_seq: int
    request_type: int
    rx_us: int


class Nak(NamedTuple):
    """Device to host: a request (or a malformed COMMAND) was refused."""

    seq: int
    request_seq: int
    request_type: int
    reason: int
    field_offset: int
    detail: int


Message = Command | Identify | Configure | Arm | Disarm | Ping | State | Identity | Ack | Nak
"""Any decoded message."""

MESSAGE_CLASSES: dict[MessageType, type[Message]] = {
    MessageType.COMMAND: Command,
    MessageType.IDENTIFY: Identify,
    MessageType.CONFIG: Configure,
    MessageType.ARM: Arm,
    MessageType.DISARM: Disarm,
    MessageType.PING: Ping,
    MessageType.STATE: State,
    MessageType.IDENTITY: Identity,
    MessageType.ACK: Ack,
    MessageType.NAK: Nak,
}
MESSAGE_TYPES: dict[type[Message], MessageType] = {c: t for t, c in MESSAGE_CLASSES.items()}

FIELD_SIZES = {_U8: 1, _U16: 2, _U32: 4, _I32: 4, _STR16: 16}
FIELD_TYPE_NAMES = {_U8: 'u8', _U16: 'u16', _U32: 'u32', _I32: 'i32', _STR16: 'char[16]'}


def payload_bytes(message_type: MessageType) -> int:
    """Payload length of a type: header plus its fields."""
    return HEADER_BYTES + sum(FIELD_SIZES[f.code] for f in LAYOUTS[message_type])


def field_offsets(message_type: MessageType) -> dict[str, int]:
    """Payload byte offset of every field of a type (the header's fields included)."""
    offsets = {'version': 0, 'type': 1, 'seq': 2}
    at = HEADER_BYTES
    for f in LAYOUTS[message_type]:
        offsets[f.name] = at
        at += FIELD_SIZES[f.code]
    return offsets


def _check_layouts() -> None:
    for message_type, cls in MESSAGE_CLASSES.items():
        names = ('seq',) + tuple(f.name for f in LAYOUTS[message_type])
        if cls._fields != names:
            raise AssertionError(f'{cls.__name__} fields {cls._fields} != layout {names}')
        if payload_bytes(message_type) > MAX_PAYLOAD_BYTES:
            raise AssertionError(f'{message_type.name} exceeds {MAX_PAYLOAD_BYTES} bytes')


_check_layouts()


# Defaults of the device after power-on (the CONFIG it starts with), for the paper's rig:
# 80000 steps/m, 1 m/s, 20 m/s^2, 20 ms command timeout.
DEFAULT_MAX_RATE_MILLISTEPS_S = 80_000_000
DEFAULT_ACCEL_STEPS_S2 = 1_600_000
DEFAULT_DECEL_STEPS_S2 = 1_600_000
DEFAULT_COMMAND_TIMEOUT_US = 20_000
DEFAULT_END_STOP_MODE = EndStopMode.STOP


def wrap_u32(value: int) -> int:
    """``value`` modulo 2^32 (a sequence number or a device time)."""
    return value & 0xFFFF_FFFF


def wrap_i32(value: int) -> int:
    """``value`` as a signed 32-bit two's complement (counts, steps)."""
    value &= 0xFFFF_FFFF
    return value - (1 << 32) if value & 0x8000_0000 else value


def diff_u32(newer: int, older: int) -> int:
    """Signed difference ``newer - older`` of two wrapping 32-bit values, in [-2^31, 2^31)."""
    return wrap_i32(newer - older)
