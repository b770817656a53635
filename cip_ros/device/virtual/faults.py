"""Faults the virtual device injects on request, reproducible with a seed.

Frames dropped or bytes corrupted in either direction, an added delay, a stall of the
transmitter, a disconnect, a driver fault, a drifting clock (:class:`Faults`); the
IDENTITY it reports and the protocol version of its frames can be set wrong on purpose
(:class:`cip_ros.device.virtual.model.Reported`, the core's options).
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
