"""Host side of the device link: unwrapping, sequence tracking, clock mapping, SerialLink.

The clock mapping is checked against a synthetic device clock with a known offset,
drift and latencies; the link against a bare pseudo-terminal written by the test.
Waits poll for a condition with a generous deadline; nothing asserts a speed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import os
import subprocess
import sys
import time
import tty

from cobs import cobs
import numpy as np
import pytest

from cip_ros.device import codec
from cip_ros.device import protocol as p
from cip_ros.device.clock import DeviceClock, MAX_DRIFT_PPM
from cip_ros.device.errors import LinkError
from cip_ros.device.link import Item, LinkEvent, SerialLink
from cip_ros.device.sequence import SequenceTracker, Unwrapper

WAIT_S = 10.0  # generous: the machine is shared


# -- unwrapping and sequences ------------------------------------------------------------

@pytest.mark.parametrize('signed', [False, True])
def test_unwrapper_follows_the_true_value_across_wraps(signed: bool) -> None:
    rng = np.random.default_rng(1)
    true = -(1 << 31) + 5 if signed else (1 << 32) - 50_000
    unwrap = Unwrapper(signed=signed)
    for _ in range(5000):
        true += int(rng.integers(-(1 << 20), 1 << 24))
        raw = p.wrap_i32(true) if signed else p.wrap_u32(true)
        if not unwrap.started:
            unwrap.update(raw)
            offset = true - unwrap.value
            continue
        assert unwrap.update(raw) + offset == true
    assert abs(true) > 1 << 33  # it did wrap, several times


def test_unwrapper_starts_at_the_first_value_and_resets() -> None:
    unwrap = Unwrapper(signed=True)
    assert unwrap.update(p.wrap_i32(-5)) == -5
    assert unwrap.update(p.wrap_i32(-2**31)) == -2**31
    assert unwrap.update(2**31 - 1) == -2**31 - 1  # one count back across the wrap
    assert unwrap.nearest(2**31 - 3) == -2**31 - 3
    assert unwrap.value == -2**31 - 1
    unwrap.reset()
    assert unwrap.update(7) == 7


def test_sequence_tracker_counts_gaps_duplicates_and_wrap() -> None:
    track = SequenceTracker()
    seqs = [2**32 - 3, 2**32 - 2, 2**32 - 1, 0, 1, 4, 4, 3, 5, 9, 10]
    lost = [track.update(s) for s in seqs]
    assert lost == [0, 0, 0, 0, 0, 2, 0, 0, 0, 3, 0]
    assert (track.gaps, track.lost, track.duplicates, track.reordered) == (2, 5, 1, 1)
    assert track.last == 10
    track.update(5000)
    assert track.update(0) == 0  # far back to near 0: the device restarted
    assert track.restarts == 1 and track.last == 0
    assert track.update(1) == 0 and track.gaps == 3


# -- clock mapping ----------------------------------------------------------------------------

def _synthetic(clock: DeviceClock, *, seconds: float, offset_ns: int, drift_ppm: float,
               up_min_us: float, down_min_us: float, start_us: int,
               stall: tuple[float, float] | None = None,
               lower: bool = True) -> Callable[[int], float]:
    """Feed STATEs (and COMMAND arrivals) of a device clock; return the true mapping."""
    rng = np.random.default_rng(4)

    def true_host_ns(x_us: int) -> float:
        return offset_ns + 1000.0 * (x_us - start_us) * (1.0 + drift_ppm * 1e-6)

    for k in range(int(seconds * 1000)):
        x = start_us + 1000 * k
        jitter = rng.exponential(80.0)
        if stall and stall[0] <= k / 1000 < stall[1]:
            jitter += 5000.0
        rx = true_host_ns(x) + 1000.0 * (up_min_us + jitter)
        clock.add_device_to_host(p.wrap_u32(x), int(rx))
        if lower:
            sent = rx + 1000.0 * rng.exponential(100.0)
            arrival_us = (sent - offset_ns) / (1000.0 * (1.0 + drift_ppm * 1e-6)) + start_us \
                + down_min_us + rng.exponential(60.0)
            clock.add_host_to_device(int(sent), p.wrap_u32(int(arrival_us)))
    return true_host_ns


def test_a_late_first_block_does_not_tilt_the_early_mapping() -> None:
    """The first 30 STATEs are read 100 ms late, in one burst (a backlog at start-up).

    Their block's minimum lies 100 ms above the offset and the next block's does not: a
    line through the two would have a slope of -3 ms per ms, and stamps mapped by it would
    fall ever further into the past. A crystal drifts by ppm: the slope is bounded by
    MAX_DRIFT_PPM, and every STATE after the burst maps within 1 ms of its true time.
    """
    clock = DeviceClock()
    start = 5 * clock.block_us - 30_000  # the burst fills the first block exactly
    offset_ns = 7_000_000_000

    def true_host_ns(x_us: int) -> int:
        return offset_ns + 1000 * (x_us - start)

    burst_rx = true_host_ns(start + 29_000) + 100_000_000
    errors = []
    for k in range(1500):
        x = start + 1000 * k
        rx = burst_rx + 1000 * k if k < 30 else true_host_ns(x) + 150_000
        clock.add_device_to_host(p.wrap_u32(x), rx)
        if k >= 30:
            errors.append(clock.to_host_ns(p.wrap_u32(x)) - true_host_ns(x))
    assert max(abs(e) for e in errors) < 1_000_000, (min(errors), max(errors))
    assert abs(clock.estimate().drift_ppm) <= MAX_DRIFT_PPM


@pytest.mark.parametrize('drift_ppm', [-80.0, 0.0, 35.0])
def test_clock_with_both_directions_brackets_the_truth(drift_ppm: float) -> None:
    clock = DeviceClock()
    start = 2**32 - 1_500_000  # wraps 1.5 s in
    true = _synthetic(clock, seconds=4.0, offset_ns=123_456_789_000, drift_ppm=drift_ppm,
                      up_min_us=150.0, down_min_us=150.0, start_us=start)
    estimate = clock.estimate()
    assert estimate.drift_ppm == pytest.approx(drift_ppm, abs=2.0)
    # Half the gap between the envelopes: about the minimum one-way latency (150 us).
    assert 100_000 < estimate.uncertainty_ns < 250_000
    for k in (3000, 3500, 3999):
        x = start + 1000 * k
        error = clock.to_host_ns(p.wrap_u32(x)) - true(x)
        assert abs(error) <= estimate.uncertainty_ns + 30_000, (k, error)
        assert abs(error) < 40_000  # symmetric latencies: the midpoint is close


def test_clock_with_upper_samples_only_is_late_by_the_minimum_latency() -> None:
    clock = DeviceClock()
    true = _synthetic(clock, seconds=3.0, offset_ns=-5_000_000_000, drift_ppm=20.0,
                      up_min_us=300.0, down_min_us=0.0, start_us=0, lower=False)
    estimate = clock.estimate()
    assert np.isnan(estimate.uncertainty_ns)
    x = 2_999_000
    late_ns = clock.to_host_ns(x) - true(x)
    assert 280_000 < late_ns < 340_000


def test_clock_ignores_a_stall() -> None:
    clean, stalled = DeviceClock(), DeviceClock()
    kwargs: dict[str, float] = dict(seconds=3.0, offset_ns=0, drift_ppm=50.0,
                                    up_min_us=100.0, down_min_us=100.0, start_us=0)
    _synthetic(clean, **kwargs)  # type: ignore[arg-type]
    true = _synthetic(stalled, stall=(1.0, 1.3), **kwargs)  # type: ignore[arg-type]
    x = 2_999_000
    assert abs(stalled.to_host_ns(x) - true(x)) < 40_000
    assert stalled.estimate().drift_ppm == pytest.approx(50.0, abs=3.0)


def test_clock_needs_a_sample_and_validates() -> None:
    clock = DeviceClock()
    with pytest.raises(ValueError, match='no device time sample'):
        clock.to_host_ns(0)
    with pytest.raises(ValueError, match='window_blocks'):
        DeviceClock(window_blocks=1)
    clock.add_device_to_host(1000, 5_000_000)
    assert clock.to_host_ns(2000) == 6_000_000  # one sample: offset only, no drift


# -- the link over a bare pseudo-terminal ------------------------------------------------------

class Pty:
    """The device end of a pty, written by the test."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def read(self) -> bytes:
        os.set_blocking(self.master, False)
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b''

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def pty() -> Iterator[Pty]:
    device = Pty()
    yield device
    device.close()


def _state(seq: int, t_us: int) -> p.State:
    return p.State(seq, t_us, 1, 2, 3, 4, 0, 0, 0, 0, 8, 0, 0)


def _collect(link: SerialLink, until: Callable[[list[Item]], bool]) -> list[Item]:
    items: list[Item] = []
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and not until(items):
        item = link.get(0.05)
        if item is not None:
            items.append(item)
    return items


def _messages(items: list[Item]) -> list[object]:
    return [m for _, m in items if not isinstance(m, LinkEvent)]


def test_link_decodes_counts_and_resyncs(pty: Pty) -> None:
    link = SerialLink(pty.path, stale_after_ms=0.0)
    pty.write(b'\x13\x37' + codec.encode(_state(0, 0)))  # buffered before open: flushed
    link.open()
    try:
        assert pty.read() == b'\x00'  # the lone delimiter that ends a previous partial
        frames = [codec.encode(_state(s, 1000 * s)) for s in range(1, 11)]
        decoded = bytearray(codec.unframe(frames[3][:-1]))
        decoded += codec.crc16(decoded).to_bytes(2, 'little')
        decoded[12] ^= 0x40  # a payload bit: the CRC no longer matches
        bad_crc = cobs.encode(bytes(decoded)) + b'\x00'
        stream = (frames[0][7:] + frames[1] + frames[2] + bytes(bad_crc) +  # a tail first
                  b'\x01' * 200 + b'\x00' + frames[4] + frames[6] + frames[7] +
                  b'\x05\x01\x00' + frames[8] + frames[9])
        for at in range(0, len(stream), 37):
            pty.write(stream[at:at + 37])
        items = _collect(link, lambda got: len(_messages(got)) >= 7)
        assert [m.seq for m in _messages(items)] == [2, 3, 5, 7, 8, 9, 10]  # type: ignore
        c = link.counters()
        assert c.stale_partials == 1  # frame 1's tail after the open
        assert (c.crc_errors, c.overlong, c.framing_errors) == (1, 1, 1)
        assert (c.seq_gaps, c.frames_lost) == (2, 2)  # 4 (bad CRC) and 6 (never sent)
        assert c.states_rx == c.frames_rx == 7
        assert all(rx > 0 for rx, _ in items)
    finally:
        link.close()
    assert not link.is_open


def test_link_send_numbers_frames(pty: Pty) -> None:
    with SerialLink(pty.path, stale_after_ms=0.0) as link:
        sent = [link.send(p.Ping(999)), link.send(p.Command(0, -5, 100, 7))]
        assert [s.seq for s in sent] == [0, 1]
        assert link.next_seq() == 2
        data = b''
        deadline = time.monotonic() + WAIT_S
        while data.count(0) < 3 and time.monotonic() < deadline:
            data += pty.read()
        frames = codec.FrameBuffer(synced=True).feed(data)
        assert [codec.decode(f) for f in frames] == [p.Ping(0), p.Command(1, -5, 100, 7)]
        assert link.counters().frames_tx == 2


def test_link_open_is_exclusive_and_errors_are_clear(pty: Pty) -> None:
    with SerialLink(pty.path, stale_after_ms=0.0):
        with pytest.raises(LinkError, match='cannot open serial port'):
            SerialLink(pty.path).open()
    with pytest.raises(LinkError, match='/nonexistent/tty'):
        SerialLink('/nonexistent/tty').open()
    link = SerialLink(pty.path)
    with pytest.raises(LinkError, match='not open'):
        link.send(p.Ping(0))


def test_link_reports_stale_resumed_storm_and_lost(pty: Pty) -> None:
    link = SerialLink(pty.path, stale_after_ms=30.0, storm_errors=5, storm_window_ms=500.0)
    link.open()
    try:
        pty.write(b'\x00' + codec.encode(_state(1, 1000)))
        items = _collect(link, lambda got: any(
            isinstance(m, LinkEvent) and m.kind == 'stale' for _, m in got))
        kinds = [m.kind if isinstance(m, LinkEvent) else 'state' for _, m in items]
        assert kinds[:2] == ['state', 'stale']
        pty.write(codec.encode(_state(2, 2000)))
        items = _collect(link, lambda got: any(
            isinstance(m, LinkEvent) and m.kind == 'resumed' for _, m in got))
        assert [m.kind for _, m in items if isinstance(m, LinkEvent)][-1] == 'resumed'
        pty.write(b'\x01\x02\x03\x00' * 6)  # six bad frames
        items = _collect(link, lambda got: any(
            isinstance(m, LinkEvent) and m.kind == 'crc_storm' for _, m in got))
        assert any(isinstance(m, LinkEvent) and m.kind == 'crc_storm' for _, m in items)
        pty.write(codec.encode(_state(3, 3000), version=2))
        items = _collect(link, lambda got: any(
            isinstance(m, LinkEvent) and m.kind == 'version' for _, m in got))
        assert any(isinstance(m, LinkEvent) and 'protocol version 2' in m.detail
                   for _, m in items)
        pty.close()  # the device vanishes
        items = _collect(link, lambda got: any(
            isinstance(m, LinkEvent) and m.kind == 'lost' for _, m in got))
        lost = [m for _, m in items if isinstance(m, LinkEvent) and m.kind == 'lost']
        assert lost and link.lost_reason is not None and pty.path in lost[0].detail
        deadline = time.monotonic() + WAIT_S
        while link.is_open and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not link.is_open  # the reader thread ended, nothing was raised
    finally:
        link.close()


def test_link_callback_and_bounded_queue(pty: Pty) -> None:
    got: list[Item] = []
    with SerialLink(pty.path, stale_after_ms=0.0, on_item=lambda t, m: got.append((t, m))):
        pty.write(b'\x00' + b''.join(codec.encode(_state(s, 0)) for s in range(5)))
        deadline = time.monotonic() + WAIT_S
        while len(got) < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert [m.seq for _, m in got] == [0, 1, 2, 3, 4]  # type: ignore[union-attr]
    with SerialLink(pty.path, stale_after_ms=0.0, queue_size=3) as link:
        pty.write(b'\x00' + b''.join(codec.encode(_state(s, 0)) for s in range(10)))
        deadline = time.monotonic() + WAIT_S
        while link.counters().frames_rx < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [m.seq for _, m in link.drain()] == [7, 8, 9]  # type: ignore[union-attr]
        assert link.counters().queue_dropped == 7


def test_a_raising_callback_does_not_stop_the_reader(pty: Pty,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    seen: list[int] = []

    def callback(rx_ns: int, message: object) -> None:
        assert isinstance(message, p.State)
        seen.append(message.seq)
        raise RuntimeError('callback bug')

    with SerialLink(pty.path, stale_after_ms=0.0, on_item=callback) as link:
        pty.write(b'\x00' + b''.join(codec.encode(_state(s, 0)) for s in range(4)))
        deadline = time.monotonic() + WAIT_S
        while len(seen) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert seen == [0, 1, 2, 3] and link.is_open
        assert link.counters().callback_errors == 4
    assert [r.levelname for r in caplog.records] == ['ERROR']  # once, then only counted
    assert 'callback raised' in caplog.text


def test_device_package_does_not_import_rclpy() -> None:
    code = ('import sys, importlib, pkgutil, cip_ros.device as d\n'
            'names = [m.name for m in pkgutil.iter_modules(d.__path__)]\n'
            'for name in names:\n'
            '    importlib.import_module("cip_ros.device." + name)\n'
            'assert "rclpy" not in sys.modules, "rclpy imported"\n'
            'print(len(names))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, timeout=300)
    assert int(out.stdout) >= 7
