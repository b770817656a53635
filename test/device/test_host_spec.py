"""The host follows docs/device_protocol.md to the letter: what it drops, counts and does.

A session's link is opened on a bare pseudo-terminal whose device end the test writes
frame by frame, so each case is exactly the stream a second device implementation sent:
a too-long frame and a run of garbage (spec 2), duplicated, reordered and time-reversed
frames and a frame of an unknown type (7.4), a device reset (7.4), the loop's status bits
(7.3). Each is checked in the session's diagnostics and log, as the bridge shows them.
The lost-steps check is checked against closed forms (like with like, spec 6.3), and the
specification's own text for the lines that text 1.1 settled.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import inspect
import logging
import os
from pathlib import Path
import time
import tty

import pytest

from cip_ros.core.config import from_flat
from cip_ros.device import codec
from cip_ros.device import protocol as p
from cip_ros.device.checks import LOST_STEPS_M, LostStepsCheck, RateTracker
from cip_ros.device.link import DROP_REASONS, SerialLink
from cip_ros.device.protocol import Fault, Status
from cip_ros.device.sequence import SequenceTracker
from cip_ros.device.session import RigSession

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 10.0
CONFIGURED = int(Status.CONFIGURED)


class Pty:
    """The device end of a pty, written by the test."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def session() -> Iterator[tuple[RigSession, Pty]]:
    device = Pty()
    made = RigSession(from_flat({'mode': 'realtime', 'rig.port': device.path,
                                 'rig.lost_after_s': 5.0}))
    made.link.open()
    device.write(b'\x00')
    yield made, device
    made.close()
    device.close()


def _state(seq: int, t_us: int, status: int = CONFIGURED, faults: int = 0,
           steps: int = 0) -> bytes:
    return codec.encode(p.State(seq, p.wrap_u32(t_us), 0, 0, steps, 0, 0, 0, 0, status,
                                faults, 0, 0))


def _pump_until(session: RigSession, done: Callable[[], bool]) -> None:
    deadline = time.monotonic() + WAIT_S
    while not done():
        assert time.monotonic() < deadline, 'the session did not get there in time'
        time.sleep(0.005)
        session.pump()


def _events(session: RigSession) -> list[tuple[int, str]]:
    out = list(session.events)
    session.events.clear()
    return out


# -- spec 2: too long is a framing error, shown as such ------------------------------------

def test_a_too_long_frame_and_garbage_are_framing_errors_in_the_diagnostics(
        session: tuple[RigSession, Pty]) -> None:
    s, device = session
    long_payload = bytes([1, 0x81]) + (2).to_bytes(4, 'little') + bytes(range(1, 145))
    assert len(long_payload) == 150
    too_long = codec.frame_payload(long_payload)  # valid COBS and CRC, 153 bytes
    garbage = bytes(1 + (k * 37) % 255 for k in range(300)) + b'\x00'
    device.write(_state(1, 1000) + too_long + _state(3, 3000) + garbage + _state(5, 5000))
    _pump_until(s, lambda: s.counters['states'] == 3)
    values = dict(s.values())
    assert values['dropped_too_long'] == 2
    assert values['framing_errors'] == 2  # a too-long frame is a framing error (spec 2)
    assert values['dropped_framing'] == values['dropped_crc'] == 0
    assert values['frames_lost'] == 2  # frames 2 and 4: their seq could not be trusted
    assert any('dropped_too_long' in text for _, text in _events(s))


def test_too_long_frames_count_towards_a_crc_storm() -> None:
    device = Pty()
    link = SerialLink(device.path, stale_after_ms=0.0, storm_errors=3)
    link.open()
    try:
        device.write(b'\x00' + (b'\x07' * 200 + b'\x00') * 3)
        deadline = time.monotonic() + WAIT_S
        kinds: list[str] = []
        while 'crc_storm' not in kinds and time.monotonic() < deadline:
            item = link.get(0.05)
            if item is not None and hasattr(item[1], 'kind'):
                kinds.append(item[1].kind)  # type: ignore[union-attr]
        assert 'crc_storm' in kinds
        assert link.counters().dropped()['too_long'] == 3
    finally:
        link.close()
        device.close()


def test_an_encoded_frame_of_127_bytes_is_valid_and_128_too_long() -> None:
    def frame(size: int) -> bytes:
        for salt in range(1, 255):  # no 0x00 in the payload nor its CRC: one COBS byte
            payload = bytes([1, 0x81, salt, 1, 1, 1]) + bytes([salt]) * (size - 6)
            wire = codec.frame_payload(payload)
            if len(wire) == size + 4:
                return wire
        raise AssertionError(size)
    longest, over = frame(p.MAX_PAYLOAD_BYTES), frame(p.MAX_PAYLOAD_BYTES + 1)
    assert len(longest) - 1 == p.MAX_ENCODED_BYTES == 127 and len(over) - 1 == 128
    buffer = codec.FrameBuffer(synced=True)
    assert buffer.feed(longest) == [longest[:-1]] and buffer.overlong == 0
    assert len(codec.unframe(longest[:-1])) == p.MAX_PAYLOAD_BYTES  # steps 1-3 pass
    assert buffer.feed(over) == [] and buffer.overlong == 1


# -- spec 7.4: what the link drops, by reason ---------------------------------------------

def test_duplicated_reordered_time_reversed_and_unknown_frames_are_dropped_and_logged(
        session: tuple[RigSession, Pty]) -> None:
    s, device = session
    unknown = codec.frame_payload(bytes([1, 0x07]) + (6).to_bytes(4, 'little'))
    device.write(_state(1, 1000) + _state(2, 2000) + _state(2, 2000) + _state(1, 1000) +
                 _state(3, 3000) + _state(4, 3000 - 5000) + _state(5, 4000) + unknown +
                 _state(7, 5000))
    _pump_until(s, lambda: (s.state is not None and s.state.seq == 7))
    values = dict(s.values())
    assert s.counters['states'] == 5  # 1, 2, 3, 5, 7: the second 2, 1 and 4 dropped
    for reason in ('duplicate', 'reordered', 'time_reversed', 'unknown_type'):
        assert values[f'dropped_{reason}'] == 1, reason
    assert values['frames_lost'] == 0 and values['seq_gaps'] == 0  # the unknown one counted
    warnings = [text for level, text in _events(s) if level == logging.WARNING]
    for reason in ('duplicate', 'reordered', 'time_reversed', 'unknown_type'):
        assert sum(f'dropped_{reason}' in w for w in warnings) == 1, (reason, warnings)
    grown = s.grown()
    assert {'dropped_duplicate', 'dropped_reordered', 'dropped_time_reversed',
            'dropped_unknown_type'} <= set(grown)
    assert set(DROP_REASONS) == {k.removeprefix('dropped_') for k in values
                                 if k.startswith('dropped_')}


def test_the_sequence_tracker_names_each_kind() -> None:
    track = SequenceTracker(restart_below=1000)
    kinds = []
    for seq in (5000, 5001, 5003, 5003, 5002, 3, 4):
        track.update(seq)
        kinds.append(track.kind)
    assert kinds == ['first', 'next', 'gap', 'duplicate', 'reordered', 'restart', 'next']


# -- spec 7.4: a device reset -------------------------------------------------------------

def test_a_device_reset_stops_the_stream_without_a_failure(
        session: tuple[RigSession, Pty]) -> None:
    s, device = session
    s.streaming = True
    device.write(b''.join(_state(5000 + k, 7_000_000 + 1000 * k, steps=900) for k in range(5)))
    _pump_until(s, lambda: s.counters['states'] == 5)
    device.write(_state(0, 0, status=0, faults=int(Fault.POWER_ON)) + _state(1, 1000, status=0,
                                                                            faults=8))
    _pump_until(s, lambda: s.counters['states'] == 7)
    assert s.failure is None
    assert s.reset is not None and 'reset' in s.reset and 'POWER_ON' in s.reset
    assert not s.streaming and s.counters['device_resets'] == 1
    assert s._steps.value == 0  # the device's counts start again from its power-on zero
    assert any(level == logging.WARNING and 'spec 7.1 again' in text
               for level, text in _events(s))
    assert 'device_resets' in s.grown()


def test_a_sequence_back_to_zero_without_power_on_is_a_failure(
        session: tuple[RigSession, Pty]) -> None:
    s, device = session
    device.write(b''.join(_state(5000 + k, 7_000_000 + 1000 * k) for k in range(3)) +
                 _state(0, 0))
    _pump_until(s, lambda: s.failure is not None)
    assert 'without POWER_ON' in (s.failure or '') and s.reset is None


# -- spec 7.3: the loop's status bits --------------------------------------------------------

def test_the_loops_status_bits_are_logged_once_per_arm_and_warned(
        session: tuple[RigSession, Pty]) -> None:
    s, device = session
    stale = CONFIGURED | int(Status.COMMAND_STALE)
    device.write(b''.join(_state(k, 1000 * k, status=stale) for k in range(1, 4)))
    _pump_until(s, lambda: s.counters['states'] == 3)
    warnings = [text for level, text in _events(s) if level == logging.WARNING]
    assert sum('COMMAND_STALE' in w for w in warnings) == 1, warnings
    assert s.flag_counts['COMMAND_STALE'] == 3 and 'COMMAND_STALE' in s.grown()
    assert s.failure is None  # a warning of the loop, not a stop


# -- spec 6.3: lost steps, like with like ---------------------------------------------------

def test_the_lost_steps_check_is_silent_on_a_device_that_loses_none() -> None:
    check = LostStepsCheck(80_000)
    m = 1.0 / 80_000
    # The calibrated position is the device's counts: its steps plus a power-on offset,
    # rounded to a count, with a re-zeroing by a calibration service half way.
    offset = 0.0625
    for k in range(4000):
        steps = round(3000 * (1 - (1 - k / 2000) ** 2)) if k < 2000 else 3000 - (k - 2000)
        if k == 2500:
            offset -= 0.0985  # zero_cart: the position jumps, the steps do not
        position = round((offset + steps * m) * 80_000) / 80_000
        assert check.sample(position, steps + 123_456) is None, k
    assert check.reports == 0 and abs(check.error_m) < 2 * m


def test_the_lost_steps_check_warns_on_a_device_that_loses_steps() -> None:
    check = LostStepsCheck(80_000)
    reasons = [check.sample(0.9 * steps / 80_000, steps) for steps in range(0, 4000, 8)]
    found = [r for r in reasons if r is not None]
    assert found and 'lost steps' in found[0] and 'since the ARM' in found[0]
    # 10 % lost: the first report once the cart is LOST_STEPS_M behind, 20 mm of steps.
    first = reasons.index(found[0]) * 8 / 80_000
    assert first == pytest.approx(LOST_STEPS_M / 0.1, abs=2e-4)
    check.restart()  # a new ARM: a new offset
    assert check.sample(0.5, 0) is None and check.sample(0.5 + 1e-5, 1) is None


def test_the_rate_tracker_follows_the_totals_again_after_a_stall() -> None:
    """A stall moves the reference once; the device then follows the totals from there.

    Were the reference moved the wrong way, every later command would look like a stall,
    go uncorrected, and late commands would walk the device off the stepper driver's
    totals, which its re-referencing to the encoder reports as lost steps.
    """
    tracker = RateTracker(80_000, 20.0, 0.001)
    assert tracker.rate_hz(1000.0, 0, 0, 0, 0) == 1000.0  # the first fixes the offset
    tracker.rate_hz(1000.0, 1001, 0, 0, 1_000_000)  # 1000 steps off: a host stall
    assert tracker.rereferenced == 1
    for k in range(1, 50):  # the device at 1000 steps/s, the totals likewise
        assert tracker.rate_hz(1000.0, 1001 + k, 0, 1 + k, 1_000_000) == 1000.0
    assert tracker.rereferenced == 1 and abs(tracker.error_steps) <= 1.0


# -- the specification's text -------------------------------------------------------------

def test_the_text_settles_the_lines_read_two_ways() -> None:
    spec = (ROOT / 'docs' / 'device_protocol.md').read_text()
    assert 'Text 1.1 of protocol version 1' in spec
    assert 'an encoded frame of exactly 127 bytes is valid' in spec
    assert 'a 128th byte without a delimiter' in spec and 'collected 127 bytes' not in spec
    assert "both sequence numbers' references" not in spec and 'one COMMAND reference' in spec
    assert 'without waiting for the ACK' in spec
    assert 'does not stop on them' in spec.replace('\n', ' ').replace('  ', ' ')
    assert 'no STATE for 50 ms' not in spec and '`rig.lost_after_s`, 100 ms by default' in spec
    notes = spec[spec.index('## 11 Design notes'):]
    assert 'Measured' not in notes and ' us' not in notes.replace('us ', '')
    for page in ('docs/device_protocol.md', 'docs/rig.md'):
        text = (ROOT / page).read_text()
        assert '/work/' not in text and '../shared' not in text, page
    assert p.PROTOCOL_VERSION == 1  # the wire did not change
    default = inspect.signature(SerialLink).parameters['stale_after_ms'].default
    assert default == 100.0


def test_bring_up_starts_with_rig_check() -> None:
    rig = (ROOT / 'docs' / 'rig.md').read_text()
    checklist = rig[rig.index('## Bring-up checklist'):]
    assert checklist.index('rig_check') < checklist.index('2. **The port.**')
