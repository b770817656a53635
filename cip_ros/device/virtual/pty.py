"""The virtual device on a pseudo-terminal: the 1 kHz loop on its own clock.

:class:`VirtualRig` opens the pty, runs a :class:`~cip_ros.device.virtual.model.DeviceCore`
to absolute deadlines of ``time.monotonic_ns``, counts its late ticks, injects the
:class:`~cip_ros.device.virtual.faults.Faults` asked for and writes the trace, one line per
tick, that tests read to judge stops and excursions on the device's own clock.

A hand may act on the rig while it runs, by lines on a control descriptor (``virtual_rig
--control`` reads them from stdin): ``press neg|pos`` and ``release neg|pos`` (an end-stop
switch), ``driver-fault on|off`` (the driver's fault input) and ``reset`` (the device
boots again, as on a watchdog reset; so does :attr:`VirtualRig.reset_requested`).
"""

from __future__ import annotations

from collections import deque
import errno
import os
import random
import select
import sys
import time
import tty
from typing import TextIO

from cip_ros.core.errors import CipError
from cip_ros.core.records import PlantState
from cip_ros.device.codec import FrameBuffer
from cip_ros.device.virtual.faults import ByteCorrupter, Faults
from cip_ros.device.virtual.model import (
    DeviceCore,
    LATE_TICK_NS,
    TRACE_FLUSH_TICKS,
    TX_BUFFER_BYTES,
)


class VirtualRig:
    """The pty and the 1 kHz loop around a :class:`DeviceCore`."""

    def __init__(self, core: DeviceCore, faults: Faults, seed: int | None = None, *,
                 trace: TextIO | None = None, lift_to: PlantState | None = None,
                 control: int | None = None) -> None:
        self.core = core
        self.trace = trace
        """One CSV line per tick goes here (``TRACE_HEADER``)."""
        self.lift_to = lift_to
        """Where ``lift_requested`` puts the pendulum (the hand lifts it from hanging)."""
        self.lift_requested = False
        self.faults = faults
        self.rng = random.Random(seed)
        self.corrupt_tx = ByteCorrupter(faults.corrupt_tx, self.rng)
        self.corrupt_rx = ByteCorrupter(faults.corrupt_rx, self.rng)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing: bytes pass unchanged
        os.set_blocking(self.master, False)
        self.slave_path = os.ttyname(self.slave)
        self.stop_requested = False
        self.reset_requested = False
        """The device resets at its next tick (a watchdog reset)."""
        self.control = control
        self._control_text = ''
        self.late_ticks = 0
        self.frames_tx = 0
        self.frames_dropped = 0
        self.frames_rx = 0
        self.tx_overflow = 0
        self._tx = bytearray(b'\x00')  # a lone delimiter at boot ends any partial frame
        self._delayed: deque[tuple[int, bytes]] = deque()
        self._rx_buffer = FrameBuffer(synced=True)
        self._too_long = 0
        self._start_us = core.t_us

    def close(self) -> None:
        """Close both ends of the pty (the host sees the device vanish)."""
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def _queue_tx(self, frame: bytes, now_ns: int, elapsed_s: float) -> None:
        f = self.faults
        if f.stall_ms > 0.0 and f.stall_at_s <= elapsed_s < f.stall_at_s + f.stall_ms / 1e3:
            self.frames_dropped += 1
            return
        if f.drop_tx > 0.0 and self.rng.random() < f.drop_tx:
            self.frames_dropped += 1
            return
        frame = self.corrupt_tx.apply(frame)
        if f.delay_ms > 0.0:
            self._delayed.append((now_ns + int(f.delay_ms * 1e6), frame))
        else:
            self._append_tx(frame)

    def _append_tx(self, frame: bytes) -> None:
        if len(self._tx) + len(frame) > TX_BUFFER_BYTES:
            self.tx_overflow += 1  # the host is not reading: drop this frame whole
            return
        self._tx += frame
        self.frames_tx += 1

    def _flush(self, now_ns: int) -> None:
        while self._delayed and self._delayed[0][0] <= now_ns:
            self._append_tx(self._delayed.popleft()[1])
        while self._tx:
            try:
                n = os.write(self.master, self._tx)
            except BlockingIOError:
                return
            except OSError as err:
                if err.errno in (errno.EIO, errno.EAGAIN):
                    return
                raise
            del self._tx[:n]

    def _hand(self) -> None:
        """Read the control lines that have come (never blocks); each acts on the rig."""
        if self.control is None:
            return
        try:
            data = os.read(self.control, 4096)
        except (BlockingIOError, InterruptedError):
            return
        if not data:
            self.control = None  # its writer has gone
            return
        self._control_text += data.decode('ascii', 'replace')
        *lines, self._control_text = self._control_text.split('\n')
        for line in lines:
            if line.strip():
                try:
                    self.act(line)
                except CipError as err:  # a typo of the hand must not stop the device
                    print(f'virtual_rig: {err}', file=sys.stderr, flush=True)

    def act(self, line: str) -> None:
        """One hand action (the module docstring lists them); CipError for another line."""
        core = self.core
        words = line.split()
        match words:
            case ['press' | 'release' as verb, 'neg' | 'pos' as side]:
                setattr(core, f'hand_{side}', verb == 'press')
            case ['driver-fault', 'on' | 'off' as how]:
                core.hand_driver_fault = how == 'on'
            case ['reset']:
                self.reset_requested = True
            case _:
                raise CipError(f'control line {line!r} is not press|release neg|pos, '
                               f'driver-fault on|off or reset')

    def _device_us(self, now_ns: int, start_ns: int) -> int:
        """Device time at host time ``now_ns`` (the device's crystal, with its drift)."""
        scale = 1.0 + self.faults.clock_drift_ppm * 1e-6
        return self._start_us + int((now_ns - start_ns) * scale / 1000.0)

    def _read(self, now_ns: int, start_ns: int) -> None:
        """Take everything the host has written so far (never blocks)."""
        rx_us = self._device_us(now_ns, start_ns)
        f = self.faults
        while True:
            try:
                data = os.read(self.master, 4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:
                if err.errno == errno.EIO:  # no host has the slave open
                    return
                raise
            if not data:
                return
            frames = self._rx_buffer.feed(data)
            while self._too_long < self._rx_buffer.overlong:
                self._too_long += 1
                self.core.receive_too_long()
            for frame in frames:
                if f.drop_rx > 0.0 and self.rng.random() < f.drop_rx:
                    continue
                self.frames_rx += 1
                self.core.receive(self.corrupt_rx.apply(frame), rx_us)

    def run(self) -> None:
        """The loop: ticks at absolute deadlines, reads between them, until stopped."""
        f = self.faults
        core = self.core
        period_ns = 1e6 / (1.0 + f.clock_drift_ppm * 1e-6)
        start_ns = time.monotonic_ns()
        first_tick = core.tick_index
        self._start_us = core.t_us
        begin_ns = start_ns
        reset_at = f.reset_at_s
        while not self.stop_requested:
            now = time.monotonic_ns()
            elapsed_s = (now - begin_ns) / 1e9
            if 0.0 <= f.disconnect_after_s <= elapsed_s:
                return
            deadline = start_ns + int((core.tick_index - first_tick) * period_ns)
            if now >= deadline:
                if self.reset_requested or 0.0 <= reset_at <= elapsed_s:
                    # A reboot: the device clock and the link start again from this tick.
                    self.reset_requested, reset_at = False, -1.0
                    core.reset()
                    start_ns, first_tick, self._start_us = deadline, core.tick_index, core.t_us
                    self._tx[:] = b'\x00'
                    self._delayed.clear()
                    self._rx_buffer = FrameBuffer(synced=True)
                    self._too_long = 0
                self._read(now, start_ns)  # a late loop still hears the host every tick
                core.late = now - deadline > LATE_TICK_NS
                self.late_ticks += core.late
                core.driver_fault_input = core.hand_driver_fault or (
                    0.0 <= f.driver_fault_at_s <= elapsed_s and not
                    0.0 <= f.driver_fault_clear_at_s <= elapsed_s)
                if self.lift_requested:
                    self.lift_requested = False
                    core.hold(self.lift_to)
                for frame in core.tick():
                    self._queue_tx(frame, now, elapsed_s)
                self._flush(now)
                if self.trace is not None:
                    self.trace.write(core.trace_row())
                    if core.tick_index % TRACE_FLUSH_TICKS == 0:
                        self.trace.flush()
                continue
            wake = deadline
            if self._delayed:
                wake = min(wake, self._delayed[0][0])
            writers = [self.master] if self._tx else []
            readers = [self.master] if self.control is None else [self.master, self.control]
            try:
                readable, writable, _ = select.select(readers, writers, [],
                                                      max(0.0, (wake - now) / 1e9))
            except InterruptedError:
                continue
            now = time.monotonic_ns()
            if self.control is not None and self.control in readable:
                self._hand()
            if self.master in readable:
                self._read(now, start_ns)
            if writable or self._delayed:
                self._flush(now)
