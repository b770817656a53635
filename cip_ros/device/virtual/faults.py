"""Faults the virtual device injects on request, reproducible with a seed.

Frames dropped or bytes corrupted in either direction, an added delay, a stall of the
transmitter, a disconnect, a driver fault, a drifting clock (:class:`Faults`); the
IDENTITY it reports and the protocol version of its frames can be set wrong on purpose
(:class:`cip_ros.device.virtual.model.Reported`, the core's options), and so can each
rule of the specification a conformance check looks at (:class:`Deviations`): a device
that breaks one is what ``rig_check`` must name.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import random


class ByteCorrupter:
    """Corrupts each byte with probability ``p`` (geometric gaps: cheap per frame)."""

    def __init__(self, p: float, rng: random.Random) -> None:
        self.p = p
        self.rng = rng
        self.corrupted = 0
        self._skip = self._gap()

    def _gap(self) -> int:
        if self.p <= 0.0:
            return -1
        if self.p >= 1.0:
            return 0
        u = self.rng.random()
        return int(math.log(1.0 - u) / math.log(1.0 - self.p))

    def apply(self, frame: bytes) -> bytes:
        """The frame with its corrupted bytes (each xored with a non-zero value)."""
        if self._skip < 0 or self._skip >= len(frame):
            if self._skip >= 0:
                self._skip -= len(frame)
            return frame
        data = bytearray(frame)
        at = self._skip
        while at < len(data):
            data[at] ^= self.rng.randrange(1, 256)
            self.corrupted += 1
            at += 1 + self._gap()
        self._skip = at - len(data)
        return bytes(data)


@dataclass(frozen=True)
class Faults:
    """Options that inject faults."""

    drop_tx: float = 0.0
    drop_rx: float = 0.0
    corrupt_tx: float = 0.0
    corrupt_rx: float = 0.0
    delay_ms: float = 0.0
    stall_at_s: float = -1.0
    stall_ms: float = 0.0
    disconnect_after_s: float = -1.0
    driver_fault_at_s: float = -1.0
    driver_fault_clear_at_s: float = -1.0
    clock_drift_ppm: float = 0.0
    reset_at_s: float = -1.0
    """The device resets (a watchdog) at this time."""


@dataclass(frozen=True)
class Deviations:
    """Rules of docs/device_protocol.md the device breaks on purpose (none by default)."""

    report_tick_us: int = 1000
    """IDENTITY's ``tick_us`` (the device still ticks every 1000 us)."""
    accept_any_config: bool = False
    """CONFIG is taken without the range checks of 6.6."""
    arm_unchecked: bool = False
    """ARM is accepted whatever the age of the STATE it names (6.6)."""
    late_commands: bool = False
    """A COMMAND takes effect one tick after the tick it is due at (6.2)."""
    no_command_stale: bool = False
    """An expired COMMAND is applied, without COMMAND_STALE (6.4)."""
    no_timeout_ramp: bool = False
    """The command timeout stops the rate at once instead of ramping (6.5)."""
    no_command_timeout: bool = False
    """No command timeout: the last rate is held for ever (6.5)."""
    ignore_disarm: bool = False
    """DISARM is ACKed and ignored (6.6)."""
    uncounted_rx_errors: bool = False
    """Frames dropped at steps 1-3 are not counted in ``rx_errors`` (6.8)."""
    swap_end_stops: bool = False
    """The end-stop switches are reported on each other's side (5.2)."""
    reverse_time_at_tick: int = -1
    """The STATE of this tick carries a ``t_us`` 5 ms before its tick (3, 7.4)."""
