"""The host end of the device link: a serial port (pyserial) with a reader thread.

``SerialLink`` opens the port exclusively, flushes what the port buffered before, and
starts a reader thread that reads whatever is available, splits the stream on 0x00
(:class:`~cip_ros.device.codec.FrameBuffer`), decodes every frame and hands
``(host_rx_ns, message)`` to a callback or a bounded queue. Trouble is never raised in
the thread: a bad frame is counted by its class; a lost port (read error, closed
device), a silent device (no STATE for ``stale_after_ms``) and a CRC storm (at least
``storm_errors`` bad frames within ``storm_window_ms``) are reported as
:class:`LinkEvent` items in the same stream, in order with the messages.

Every frame the link drops is counted under its reason (:data:`DROP_REASONS`), and the
first drop of each reason is reported as a ``dropped`` event: the frames that fail the
decoding order (spec 2) and, once the CRC has passed and the header can be trusted, the
device frames that break its sequence (spec 7.4): a duplicate, a reordered frame, a
STATE whose ``t_us`` is earlier than the previous one. Frames never seen are counted as
lost from the gaps they leave. A sequence that starts again near 0 is reported as a
``restart`` event before its first frame (a device reset, if that frame has POWER_ON).

``send`` numbers every frame with the link's own sequence counter (one per direction,
as the protocol says) and returns the number and the host time of the write, which a
caller needs to match the ACK or NAK and to feed the clock mapping.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
import logging
import os
import select
import threading
import time
from typing import Any, NamedTuple

import serial  # type: ignore[import-untyped]

from cip_ros.core.scheduling import LOOP_THREADS
from cip_ros.device.codec import decode_payload, encode, FrameBuffer, STATE_FAST, unframe
from cip_ros.device.errors import (
    CrcError,
    FieldError,
    LengthError,
    LinkError,
    ProtocolError,
    UnknownTypeError,
    VersionError,
)
from cip_ros.device.protocol import (
    diff_u32,
    MAX_ENCODED_BYTES,
    Message,
    PROTOCOL_VERSION,
    State,
    wrap_u32,
)
from cip_ros.device.sequence import SequenceTracker

ClockNs = Callable[[], int]
READ_CHUNK = 65536
"""Most bytes one read of the port's descriptor takes (a STATE frame is 47)."""
_LOG = logging.getLogger(__name__)
RESTART_BELOW = 1000
"""A device sequence that jumps back to below this (1 s of STATEs) starts again (7.4)."""
DROP_REASONS = ('framing', 'too_long', 'crc', 'version', 'unknown_type', 'length', 'field',
                'duplicate', 'reordered', 'time_reversed')
"""Why the link drops a frame, in the decoding order (spec 2) and then the sequence (7.4)."""


class LinkEvent(NamedTuple):
    """Something the reader thread noticed about the link itself."""

    kind: str
    """``lost`` (the thread ends), ``stale``, ``resumed``, ``crc_storm``, ``version``,
    ``dropped`` (the first frame dropped for a reason), ``restart`` (the device's
    sequence started again)."""
    detail: str


Item = tuple[int, Message | LinkEvent]
"""``(host_rx_ns, message or event)``."""


class LinkCounters(NamedTuple):
    """Counters of a link since it was opened."""

    bytes_rx: int
    frames_rx: int
    states_rx: int
    crc_errors: int
    framing_errors: int
    version_errors: int
    unknown_types: int
    length_errors: int
    field_errors: int
    overlong: int
    stale_partials: int
    seq_gaps: int
    frames_lost: int
    duplicates: int
    reordered: int
    queue_dropped: int
    frames_tx: int
    bytes_tx: int
    write_errors: int
    callback_errors: int
    tx_dropped: int
    """Frames not written (whole or in part) because the transmit buffer was full."""
    time_reversed: int
    """STATEs dropped because their ``t_us`` was earlier than the previous STATE's."""
    seq_restarts: int
    """Times the device's sequence started again near 0."""

    @property
    def bad_frames(self) -> int:
        """Frames refused by the decoder, of every class."""
        return (self.crc_errors + self.framing_errors + self.version_errors +
                self.unknown_types + self.length_errors + self.field_errors + self.overlong)

    def dropped(self) -> dict[str, int]:
        """Frames dropped, by reason (:data:`DROP_REASONS`), and ``gap``: frames never seen."""
        return {'framing': self.framing_errors, 'too_long': self.overlong,
                'crc': self.crc_errors, 'version': self.version_errors,
                'unknown_type': self.unknown_types, 'length': self.length_errors,
                'field': self.field_errors, 'duplicate': self.duplicates,
                'reordered': self.reordered, 'time_reversed': self.time_reversed,
                'gap': self.frames_lost}


class Sent(NamedTuple):
    """What ``send`` wrote."""

    seq: int
    host_tx_ns: int


def _open_serial(port: str, baudrate: int, timeout_s: float,
                 write_timeout_s: float) -> Any:
    return serial.Serial(port=port, baudrate=baudrate, timeout=timeout_s,
                         write_timeout=write_timeout_s, exclusive=True)


class SerialLink:
    """A serial port speaking the device protocol, read by a thread.

    Parameters
    ----------
    port : str
        Device path (``/dev/ttyACM0``, a pseudo-terminal's slave, ...).
    baudrate : int
        Line rate; ignored by USB CDC ACM devices and pseudo-terminals.
    clock_ns : callable
        The host clock that stamps received frames and writes (default monotonic).
    on_item : callable, optional
        Called in the reader thread with ``(host_rx_ns, item)``; without it items go
        to a queue read with :meth:`get`.
    queue_size : int
        Items kept when nobody reads; the oldest are dropped and counted.
    stale_after_ms : float
        Report ``stale`` when no STATE has arrived for this long (0: never).
    storm_errors, storm_window_ms : int, float
        Report ``crc_storm`` when this many bad frames arrive within the window.
    read_timeout_s : float
        Longest blocking read; bounds how late ``stale`` is noticed and ``close`` waits.
    write_timeout_s : float
        For a port object without a file descriptor (an ``open_serial`` of a test): a write
        that cannot complete within this raises :class:`LinkError`. A real port is written
        without waiting; a frame that does not fit is dropped and counted.
    open_serial : callable, optional
        ``(port, baudrate, timeout_s, write_timeout_s) -> serial.Serial``-like object.
    """

    def __init__(self, port: str, *, baudrate: int = 1_000_000,
                 clock_ns: ClockNs = time.monotonic_ns,
                 on_item: Callable[[int, Message | LinkEvent], None] | None = None,
                 queue_size: int = 8192, stale_after_ms: float = 100.0,
                 storm_errors: int = 20, storm_window_ms: float = 100.0,
                 read_timeout_s: float = 0.005, write_timeout_s: float = 0.05,
                 version: int = PROTOCOL_VERSION,
                 open_serial: Callable[[str, int, float, float], Any] | None = None) -> None:
        if queue_size <= 0:
            raise ValueError(f'queue_size = {queue_size} must be > 0')
        if stale_after_ms < 0.0 or storm_window_ms <= 0.0 or storm_errors <= 0:
            raise ValueError(f'stale_after_ms = {stale_after_ms} must be >= 0, '
                             f'storm_window_ms = {storm_window_ms} > 0 and storm_errors = '
                             f'{storm_errors} > 0')
        self.port = port
        self.baudrate = baudrate
        self.clock_ns = clock_ns
        self._on_item = on_item
        self._stale_ns = int(stale_after_ms * 1e6)
        self._storm_errors = storm_errors
        self._storm_ns = int(storm_window_ms * 1e6)
        self._read_timeout_s = read_timeout_s
        self._write_timeout_s = write_timeout_s
        self._version = version
        self._open = open_serial or _open_serial
        self._serial: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._items: deque[Item] = deque(maxlen=queue_size)
        self._ready = threading.Condition()
        self._write_lock = threading.Lock()
        self._tx_seq = 0
        self.lost_reason: str | None = None
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._bytes_rx = self._frames_rx = self._states_rx = 0
        self._crc = self._framing = self._version_err = self._unknown = 0
        self._length = self._field = self._queue_dropped = 0
        self._frames_tx = self._bytes_tx = self._write_errors = self._callback_errors = 0
        self._tx_dropped = self._time_reversed = 0
        self._buffer = FrameBuffer()
        self._overlong_seen = 0
        self._sequence = SequenceTracker(RESTART_BELOW)
        self._last_t_us: int | None = None
        self._reported_drops: set[str] = set()
        self._error_times: deque[int] = deque()
        self._storm = False
        self._last_state_ns = 0
        self._stale = False

    # -- lifecycle -----------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """The port is open and the reader thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def open(self) -> None:
        """Open the port exclusively, flush it, start the reader thread.

        Raises
        ------
        LinkError
            The port does not exist, is held by another process, or cannot be set up.
        """
        if self._serial is not None:
            raise LinkError(f'{self.port} is already open')
        try:
            port = self._open(self.port, self.baudrate, self._read_timeout_s,
                              self._write_timeout_s)
            port.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as err:
            raise LinkError(f'cannot open serial port {self.port}: {err}') from err
        self._serial = port
        self._reset_counters()
        self.lost_reason = None
        self._stop.clear()
        self._last_state_ns = self.clock_ns()
        try:  # a lone delimiter ends whatever a previous host left in the device's buffer
            self._write_raw(b'\x00')
        except LinkError:
            self._serial = None
            port.close()
            raise
        self._thread = threading.Thread(target=self._run, name=f'serial-link {self.port}',
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the reader thread and close the port (idempotent)."""
        self._stop.set()
        port = self._serial
        if port is not None:
            try:
                port.cancel_read()
            except (serial.SerialException, OSError, AttributeError):
                pass
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass
        self._serial = None
        with self._ready:
            self._ready.notify_all()

    def __enter__(self) -> SerialLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writing -------------------------------------------------------------------

    def next_seq(self) -> int:
        """The sequence number the next ``send`` will use."""
        return self._tx_seq

    def send(self, message: Message) -> Sent:
        """Encode ``message`` with the link's next sequence number and write it.

        Raises
        ------
        LinkError
            The port is closed, or the write failed or timed out.
        FieldError
            A field is out of its type's range (nothing is written).
        """
        with self._write_lock:
            seq = self._tx_seq
            frame = encode(message, seq, version=self._version)
            sent_ns = self._write_raw(frame)
            self._tx_seq = wrap_u32(seq + 1)
            self._frames_tx += 1
        return Sent(seq, sent_ns)

    def send_raw(self, data: bytes) -> int:
        """Write bytes as they are (a conformance check's malformed frames); the host time.

        Raises
        ------
        LinkError
            The port is closed, or the write failed.
        """
        with self._write_lock:
            return self._write_raw(data)

    def _write_raw(self, data: bytes) -> int:
        port = self._serial
        if port is None:
            raise LinkError(f'serial port {self.port} is not open')
        fd = getattr(port, 'fd', None)
        try:
            now = self.clock_ns()
            if isinstance(fd, int):
                self._write_fd(fd, data)
            else:
                port.write(data)
                self._bytes_tx += len(data)
        except (serial.SerialException, serial.SerialTimeoutException, OSError) as err:
            self._write_errors += 1
            raise LinkError(f'write to {self.port} failed: {err}') from err
        return now

    def _write_fd(self, fd: int, data: bytes) -> None:
        """Write to the port's non-blocking descriptor; a frame that does not fit is dropped.

        Not pyserial's ``write``: with a write timeout it raises for a frame it wrote whole
        when the process was descheduled meanwhile
        (https://github.com/pyserial/pyserial/issues/281), and a loop must never wait on
        a write (docs/device_protocol.md, 1): a full transmit buffer means the frame is
        dropped (``tx_dropped``), as the device drops its own.
        """
        try:
            written = os.write(fd, data)
        except BlockingIOError:
            self._tx_dropped += 1
            return
        if written < len(data):  # the rest once more, then give up on it
            try:
                written += os.write(fd, data[written:])
            except BlockingIOError:
                pass
            if written < len(data):
                self._tx_dropped += 1
        self._bytes_tx += written

    # -- reading -------------------------------------------------------------------

    def get(self, timeout_s: float | None = None) -> Item | None:
        """The oldest item, waiting up to ``timeout_s``; None on timeout or when closed."""
        with self._ready:
            if not self._items:
                if not self.is_open and timeout_s is None:
                    return None
                self._ready.wait_for(lambda: bool(self._items) or not self.is_open,
                                     timeout=timeout_s)
            return self._items.popleft() if self._items else None

    def drain(self) -> list[Item]:
        """Every queued item, oldest first."""
        with self._ready:
            items = list(self._items)
            self._items.clear()
        return items

    def _emit(self, rx_ns: int, item: Message | LinkEvent) -> None:
        if self._on_item is not None:
            try:
                self._on_item(rx_ns, item)
            except Exception:  # the reader thread must survive its callback
                self._callback_errors += 1
                if self._callback_errors == 1:
                    _LOG.exception('serial link %s: the item callback raised; items still '
                                   'flow, further errors are only counted', self.port)
            return
        with self._ready:
            if len(self._items) == self._items.maxlen:
                self._queue_dropped += 1
            self._items.append((rx_ns, item))
            self._ready.notify()

    def _run(self) -> None:
        # A STATE waits in this thread before the loop sees it: it runs at the loop's
        # scheduling (the process's real-time set-up, when there is one).
        tid = threading.get_native_id()
        LOOP_THREADS.join(f'the serial reader of {self.port}')
        try:
            self._read_loop()
        finally:
            LOOP_THREADS.forget(tid)

    def _read_loop(self) -> None:
        port = self._serial
        fd = getattr(port, 'fd', None)
        abort = getattr(port, 'pipe_abort_read_r', None)
        fds = (fd, abort) if isinstance(fd, int) and isinstance(abort, int) else None
        while not self._stop.is_set():
            try:
                if fds is not None:
                    data = self._read_fd(*fds)
                    now = self.clock_ns()
                else:
                    waiting = port.in_waiting
                    data = port.read(waiting or 1)
                    now = self.clock_ns()
                    if data and not waiting:
                        more = port.in_waiting
                        if more:
                            data += port.read(more)
            except (serial.SerialException, OSError, TypeError, AttributeError) as err:
                if not self._stop.is_set():
                    self.lost_reason = f'read from {self.port} failed: {err}'
                    self._emit(self.clock_ns(), LinkEvent('lost', self.lost_reason))
                break
            if data:
                self._bytes_rx += len(data)
                frames = self._buffer.feed(data)
                while self._overlong_seen < self._buffer.overlong:
                    self._overlong_seen += 1
                    self._bad_frame(now, 'too_long', 'a frame reached '
                                    f'{MAX_ENCODED_BYTES + 1} bytes without a delimiter')
                for frame in frames:
                    self._frame(now, frame)
            self._watch(now)
        with self._ready:
            self._ready.notify_all()

    def _read_fd(self, fd: int, abort: int) -> bytes:
        """What the port's non-blocking descriptor holds, waiting up to the read timeout.

        pyserial's ``read`` does the same with more work per call (a timeout object, a
        size check, and ``in_waiting`` to size it), which a 1 kHz stream pays on every
        frame. Its abort pipe is watched too, so ``close`` ends the wait at once.
        """
        readable, _, _ = select.select([fd, abort], [], [], self._read_timeout_s)
        if not readable:
            return b''
        if abort in readable:
            os.read(abort, 1000)
            return b''
        try:
            data = os.read(fd, READ_CHUNK)
        except BlockingIOError:
            return b''
        if not data:  # readable without data: the other end has gone
            raise serial.SerialException('device reports readiness to read but returned no '
                                         'data (device disconnected?)')
        return data

    def _frame(self, now: int, frame: bytes) -> None:
        try:
            payload = unframe(frame)
        except ProtocolError as err:  # steps 1-3: nothing in it can be trusted, not its seq
            self._bad_frame(now, 'crc' if isinstance(err, CrcError) else 'framing', str(err))
            return
        # The CRC passed: the header (bytes 0-5 in every version) names the frame (spec 2).
        seq = int.from_bytes(payload[2:6], 'little')
        sequence = self._sequence
        previous = sequence.last
        sequence.update(seq)
        kind = sequence.kind
        if kind is SequenceTracker.DUPLICATE or kind is SequenceTracker.REORDERED:
            self._drop(now, kind, f'a {kind} device frame (seq {seq}, newest {previous})')
            return
        if kind is SequenceTracker.RESTART:
            self._last_t_us = None
            self._emit(now, LinkEvent('restart', f'the device sequence went back from '
                                      f'{previous} to {seq}'))
        try:
            if payload[0] == self._version and payload[1] == 0x81 and \
                    len(payload) == STATE_FAST.size:
                message: Message = STATE_FAST.make(STATE_FAST.unpack(payload))
            else:
                message = decode_payload(payload, version=self._version)
        except ProtocolError as err:
            self._bad_frame(now, _reason(err), str(err))
            if isinstance(err, VersionError) and self._version_err == 1:
                self._emit(now, LinkEvent('version', str(err)))
            return
        if type(message) is State:
            last_t = self._last_t_us
            if last_t is not None and diff_u32(message.t_us, last_t) < 0:
                self._time_reversed += 1
                self._drop(now, 'time_reversed', f'STATE seq {seq} has t_us {message.t_us}, '
                           f'{diff_u32(last_t, message.t_us)} us before the previous STATE')
                return
            self._last_t_us = message.t_us
            self._states_rx += 1
            self._last_state_ns = now
            if self._stale:
                self._stale = False
                self._emit(now, LinkEvent('resumed', 'STATE frames arrive again'))
        self._frames_rx += 1
        self._emit(now, message)

    def _drop(self, now: int, reason: str, detail: str) -> None:
        """A dropped frame, reported once per reason (the counters count every one)."""
        if reason not in self._reported_drops:
            self._reported_drops.add(reason)
            self._emit(now, LinkEvent('dropped', f'{reason}: {detail}; further ones are '
                                      f'only counted'))

    def _bad_frame(self, now: int, reason: str, detail: str) -> None:
        if reason == 'crc':
            self._crc += 1
        elif reason == 'framing':
            self._framing += 1
        elif reason == 'version':
            self._version_err += 1
        elif reason == 'unknown_type':
            self._unknown += 1
        elif reason == 'length':
            self._length += 1
        elif reason == 'field':
            self._field += 1
        self._drop(now, reason, detail)
        times = self._error_times
        times.append(now)
        while times and now - times[0] > self._storm_ns:
            times.popleft()
        if len(times) >= self._storm_errors and not self._storm:
            self._storm = True
            self._emit(now, LinkEvent('crc_storm', f'{len(times)} bad frames within '
                                      f'{self._storm_ns / 1e6:g} ms, last: {detail}'))

    def _watch(self, now: int) -> None:
        if self._storm:
            times = self._error_times
            while times and now - times[0] > self._storm_ns:
                times.popleft()
            if not times:
                self._storm = False
        if self._stale_ns and not self._stale and now - self._last_state_ns > self._stale_ns:
            self._stale = True
            self._emit(now, LinkEvent('stale', f'no STATE for '
                                      f'{(now - self._last_state_ns) / 1e6:.1f} ms'))

    def counters(self) -> LinkCounters:
        """A snapshot of the counters."""
        seq = self._sequence
        return LinkCounters(
            self._bytes_rx, self._frames_rx, self._states_rx, self._crc, self._framing,
            self._version_err, self._unknown, self._length, self._field,
            self._buffer.overlong, self._buffer.stale_partials, seq.gaps, seq.lost,
            seq.duplicates, seq.reordered, self._queue_dropped, self._frames_tx,
            self._bytes_tx, self._write_errors, self._callback_errors, self._tx_dropped,
            self._time_reversed, seq.restarts)


def _reason(err: ProtocolError) -> str:
    """The drop reason of a frame that failed a step after the CRC (spec 2, steps 4-7)."""
    if isinstance(err, VersionError):
        return 'version'
    if isinstance(err, UnknownTypeError):
        return 'unknown_type'
    if isinstance(err, LengthError):
        return 'length'
    if isinstance(err, FieldError):
        return 'field'
    return 'framing'
