"""``virtual_rig``: the device of ``docs/device_protocol.md``, simulated, on a pseudo-terminal.

It opens a pseudo-terminal, prints the path a host should open (the slave, or the
symlink of ``--link``) on one flushed line of stdout, and then is the device: a 1 kHz
loop on its own clock that samples the encoders of a simulated rig
(``CartPendulumPlant`` with the quantisation of ``Encoders``), streams STATE, applies
COMMANDs within its limits, and keeps the device's safety: the command timeout with its
ramp to rest, the end stops, ARM/DISARM, IDENTIFY, CONFIG and PING, all as the
specification says. It is written from the specification and shares only the codec
with the host side, so that a host tested against it is tested against the spec.

Faults are injected on request (``--seed`` makes them reproducible): frames dropped
or bytes corrupted in either direction, an added delay, a stall of the transmitter, a
disconnect, a driver fault; the IDENTITY it reports (resolutions) and the protocol
version of its frames can be set wrong on purpose. The loop sleeps to absolute
deadlines of ``time.monotonic_ns`` and counts its late ticks. SIGINT and SIGTERM end
it cleanly (exit code 0); a bad option exits with code 2.

A hand sets the initial conditions, as on the paper's rig: ``--hold`` keeps the
pendulum still at its initial state until the host's first COMMAND is applied (a host
that takes seconds to start finds it where the scenario puts it); ``--hang`` lets it
hang at rest until SIGUSR1, when the hand lifts it to the initial state and holds it
there the same way (the calibration of an encoder zeroed hanging, docs/rig.md); a
SIGUSR1 while the pendulum balances tilts it back to its initial angle, a disturbance.
``--trace`` writes what the device did at every tick, with the true state, to a CSV
file that a test reads to check stops and excursions on the device's own clock.

Examples
--------
    virtual_rig                                   # prints /dev/pts/N
    virtual_rig --link /tmp/cip_rig --scenario stabilization
    virtual_rig --corrupt 1e-3 --drop 0.01 --seed 7 --stall 2.0,30
    virtual_rig --hold --trace /tmp/rig_trace.csv
    virtual_rig --hang --pendulum-zeroed-hanging      # kill -USR1 <pid> lifts it
"""

from __future__ import annotations

import argparse
from collections import deque
from dataclasses import dataclass
import errno
import math
import os
from pathlib import Path
import random
import select
import signal
import sys
import time
import tty
from types import FrameType
from typing import TextIO

from cip_ros.core.config import Config, load_config
from cip_ros.core.errors import CipError
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import PlantState
from cip_ros.core.scenarios import config_dir, get_scenario
from cip_ros.core.sensors import Encoders
from cip_ros.device.codec import decode, encode, FrameBuffer
from cip_ros.device.errors import (
    LengthError,
    ProtocolError,
    UnknownTypeError,
    VersionError,
)
from cip_ros.device.protocol import (
    Ack,
    Arm,
    ARM_MAX_AGE_US,
    Command,
    Configure,
    DEFAULT_ACCEL_STEPS_S2,
    DEFAULT_COMMAND_TIMEOUT_US,
    DEFAULT_DECEL_STEPS_S2,
    DEFAULT_END_STOP_MODE,
    DEFAULT_MAX_RATE_MILLISTEPS_S,
    DeviceMode,
    diff_u32,
    Disarm,
    Fault,
    field_offsets,
    Identify,
    Identity,
    Message,
    MESSAGE_TYPES,
    MessageType,
    Nak,
    NakReason,
    Ping,
    PROTOCOL_VERSION,
    State,
    Status,
    TICK_US,
    wrap_i32,
    wrap_u32,
)
from cip_ros.device.trace import HEADER as TRACE_HEADER

FIRMWARE_ID = 'cip-virtual-rig'
FIRMWARE_VERSION = (0 << 16) | (1 << 8) | 0
MAX_RATE_MILLISTEPS_S = 400_000_000
"""Largest step rate the virtual generator makes: 400 k steps/s (5 m/s at 80000/m)."""
MAX_ACCEL_STEPS_S2 = 16_000_000
"""Largest acceleration CONFIG accepts: 200 m/s^2 at 80000 steps/m."""
MIN_COMMAND_TIMEOUT_US = 2 * TICK_US
MAX_COMMAND_TIMEOUT_US = 1_000_000
END_STOP_MODES = 0b11
LATE_TICK_NS = 500_000
"""A tick that starts more than half a period after its deadline counts as late."""
RX_QUEUE_FRAMES = 16
"""Frames queued for one tick; more are dropped and counted in ``rx_errors``."""
TX_BUFFER_BYTES = 1024
"""Outgoing bytes held while the host does not read (about 20 STATEs, like a small
USB FIFO); further frames are dropped whole, so a host that opens late gets little
stale data."""

STATES_REMEMBERED = 512
"""STATEs whose ``t_us`` the trace can name for a COMMAND's ``state_seq``."""
TRACE_FLUSH_TICKS = 20
"""The trace file is flushed this often (ticks), so a reader follows it live."""

_STEP_UNITS = 1_000_000  # accumulator units per step: rate (mstep/s) x 1 ms = 1e-6 step


@dataclass(frozen=True)
class Reported:
    """What IDENTITY says about the rig (may be set wrong on purpose)."""

    cart_counts_per_m: int
    pendulum_counts_per_rev: int
    steps_per_m: int


class DeviceCore:
    """The device's state machine and its simulated rig, one tick at a time.

    Frames received between ticks are queued with their arrival time and handled at
    the next tick, in arrival order, before that tick's STATE (specification,
    "Tick"). ``tick`` returns the frames to send: the replies, then the STATE.

    Parameters
    ----------
    config : Config
        The simulated rig (plant, encoders, stepper).
    initial : PlantState
        The rig's state at the first tick (the cart at rest).
    reported : Reported
        Resolutions IDENTITY reports.
    start_us : int
        Device time of the first tick (us), to exercise the 32-bit wrap.
    cart_count_offset, pendulum_count_offset : int
        Added to the counts (power-on position of the encoders).
    end_stop_m : float, optional
        The end-stop switches are active at ``|x| >= end_stop_m`` (default:
        ``config.safety.end_stop_m``).
    version : int
        Protocol version of the frames it sends and accepts.
    """

    def __init__(self, config: Config, initial: PlantState, reported: Reported, *,
                 start_us: int = 0, cart_count_offset: int = 0,
                 pendulum_count_offset: int = 0, end_stop_m: float | None = None,
                 version: int = PROTOCOL_VERSION) -> None:
        self.config = config
        self.plant = CartPendulumPlant(config.plant, config.stepper, TICK_US * 1e-6,
                                       initial._replace(cart_velocity_m_s=0.0))
        self.held = False
        """The hand holds the pendulum (``hold``): the plant stands still."""
        self.latched = self.plant.state
        """The true state latched at the last tick."""
        self.last_status = 0
        self.command_state_t_us = 0
        """``t_us`` of the STATE the applied COMMAND answers (its ``state_seq``), 0 if unknown."""
        self._state_times: dict[int, int] = {}  # seq of a recent STATE -> its t_us
        self.encoders = Encoders(config.encoder)
        self.reported = reported
        self.version = version
        self.end_stop_m = config.safety.end_stop_m if end_stop_m is None else end_stop_m
        self.cart_count_offset = cart_count_offset
        self.pendulum_count_offset = pendulum_count_offset
        self.tick_index = 0
        self.t_us = wrap_u32(start_us)
        self.tx_seq = 0
        self.mode = DeviceMode.DISARMED
        self.configured = False
        self.max_rate = DEFAULT_MAX_RATE_MILLISTEPS_S
        self.accel = DEFAULT_ACCEL_STEPS_S2
        self.decel = DEFAULT_DECEL_STEPS_S2
        self.command_timeout_us = DEFAULT_COMMAND_TIMEOUT_US
        self.end_stop_mode = int(DEFAULT_END_STOP_MODE)
        self.faults = int(Fault.POWER_ON)
        self.rate = 0  # millisteps/s from this tick to the next
        self.target = 0  # rate of the command in force
        self.step_accumulator = 0  # 1e-6 steps
        self.steps_total = 0
        self.command_seq = 0
        self.command_rx_us = 0
        self.reference_seq = 0  # a COMMAND must be newer than this (the ARM's seq)
        self.deadline_us = 0
        self.rx_errors = 0
        self.commands_dropped = 0
        self.driver_fault_input = False
        self.late = False
        self._rx: deque[tuple[int, bytes]] = deque()

    # -- receive path --------------------------------------------------------------

    def receive(self, frame: bytes, rx_us: int) -> None:
        """Queue one frame (COBS bytes without the delimiter) that arrived at ``rx_us``."""
        if len(self._rx) >= RX_QUEUE_FRAMES:
            self.rx_errors = (self.rx_errors + 1) & 0xFFFF
            return
        self._rx.append((wrap_u32(rx_us), frame))

    def _nak(self, seq: int, message_type: int, reason: NakReason, detail: int = 0,
             field_offset: int = 0) -> bytes:
        return self._send(Nak(0, seq, message_type & 0xFF, reason, field_offset,
                              wrap_u32(detail)))

    def _send(self, message: Message) -> bytes:
        frame = encode(message, self.tx_seq, version=self.version)
        self.tx_seq = wrap_u32(self.tx_seq + 1)
        return frame

    def _handle(self, frame: bytes, rx_us: int, out: list[bytes]) -> Command | None:
        """One received frame: a reply goes to ``out``; a valid COMMAND is returned."""
        try:
            message = decode(frame, version=self.version)
        except VersionError as err:
            out.append(self._nak(err.seq, err.message_type, NakReason.WRONG_VERSION,
                                 self.version))
            return None
        except UnknownTypeError as err:
            out.append(self._nak(err.seq, err.message_type, NakReason.UNKNOWN_TYPE,
                                 err.message_type))
            return None
        except LengthError as err:
            if err.message_type & 0x80:  # a device-to-host type is unknown here
                out.append(self._nak(err.seq, err.message_type, NakReason.UNKNOWN_TYPE,
                                     err.message_type))
            else:
                out.append(self._nak(err.seq, err.message_type, NakReason.BAD_LENGTH,
                                     err.expected))
            return None
        except ProtocolError:  # COBS, size bounds, CRC: nothing in it can be trusted
            self.rx_errors = (self.rx_errors + 1) & 0xFFFF
            return None
        if isinstance(message, Command):
            return message
        if isinstance(message, Identify):
            r = self.reported
            out.append(self._send(Identity(
                0, message.seq, FIRMWARE_ID, FIRMWARE_VERSION, TICK_US, r.cart_counts_per_m,
                r.pendulum_counts_per_rev, r.steps_per_m, MAX_RATE_MILLISTEPS_S,
                MAX_ACCEL_STEPS_S2, MIN_COMMAND_TIMEOUT_US, MAX_COMMAND_TIMEOUT_US,
                END_STOP_MODES)))
        elif isinstance(message, Configure):
            out.append(self._configure(message, rx_us))
        elif isinstance(message, Arm):
            out.append(self._arm(message, rx_us))
        elif isinstance(message, Disarm):
            if self.mode == DeviceMode.ARMED:
                self.mode = DeviceMode.RAMPING if self.rate else DeviceMode.DISARMED
            out.append(self._send(Ack(0, message.seq, MessageType.DISARM, rx_us)))
        elif isinstance(message, Ping):
            out.append(self._send(Ack(0, message.seq, MessageType.PING, rx_us)))
        else:  # a device-to-host type: not one the device accepts
            code = int(MESSAGE_TYPES[type(message)])
            out.append(self._nak(message.seq, code, NakReason.UNKNOWN_TYPE, code))
        return None

    def _configure(self, c: Configure, rx_us: int) -> bytes:
        t = MessageType.CONFIG
        if self.mode in (DeviceMode.ARMED, DeviceMode.RAMPING):
            return self._nak(c.seq, t, NakReason.BAD_STATE, self.mode)
        at = field_offsets(t)
        checks = (
            ('max_rate_millisteps_s', c.max_rate_millisteps_s, 1, MAX_RATE_MILLISTEPS_S),
            ('accel_steps_s2', c.accel_steps_s2, 1, MAX_ACCEL_STEPS_S2),
            ('decel_steps_s2', c.decel_steps_s2, 1, MAX_ACCEL_STEPS_S2),
            ('command_timeout_us', c.command_timeout_us, MIN_COMMAND_TIMEOUT_US,
             MAX_COMMAND_TIMEOUT_US),
        )
        for name, value, low, high in checks:
            if value < low:
                return self._nak(c.seq, t, NakReason.BAD_VALUE, low, at[name])
            if value > high:
                return self._nak(c.seq, t, NakReason.BAD_VALUE, high, at[name])
        if c.end_stop_mode > 7 or not END_STOP_MODES >> c.end_stop_mode & 1:
            return self._nak(c.seq, t, NakReason.BAD_VALUE, END_STOP_MODES,
                             at['end_stop_mode'])
        self.max_rate = c.max_rate_millisteps_s
        self.accel = c.accel_steps_s2
        self.decel = c.decel_steps_s2
        self.command_timeout_us = c.command_timeout_us
        self.end_stop_mode = c.end_stop_mode
        self.configured = True
        return self._send(Ack(0, c.seq, t, rx_us))

    def _arm(self, a: Arm, rx_us: int) -> bytes:
        t = MessageType.ARM
        if self.mode in (DeviceMode.ARMED, DeviceMode.RAMPING):
            return self._nak(a.seq, t, NakReason.BAD_STATE, self.mode)
        if self.mode == DeviceMode.FAULT or self.driver_fault_input:
            return self._nak(a.seq, t, NakReason.FAULT_ACTIVE, int(Status.DRIVER_FAULT))
        if not self.configured:
            return self._nak(a.seq, t, NakReason.NOT_CONFIGURED)
        age = diff_u32(rx_us, a.state_t_us)
        if not 0 <= age <= ARM_MAX_AGE_US:
            return self._nak(a.seq, t, NakReason.STALE_STATE, age)
        self.mode = DeviceMode.ARMED
        self.faults = 0
        self.rate = self.target = 0
        self.reference_seq = a.seq
        self.deadline_us = wrap_u32(self.t_us + self.command_timeout_us)
        return self._send(Ack(0, a.seq, t, rx_us))

    # -- the tick ------------------------------------------------------------------

    def tick(self) -> list[bytes]:
        """Run the tick at ``t_us``; return the frames to send (replies, then STATE).

        The steps of the specification's tick ("The tick"), in order: latch (1), the
        received frames (2), the driver fault, the command in force or its timeout and
        the end stops (3-5), the rate to the next tick (6), the frames (7), the step
        generator (8).
        """
        t_k = self.t_us
        state = self.plant.state
        cart, pendulum = self.encoders.read(state)
        x = state.cart_position_m
        neg = x <= -self.end_stop_m
        pos = x >= self.end_stop_m
        steps_at_k = self.steps_total
        out: list[bytes] = []
        command, command_rx, status = self._take_frames(out)
        status |= self._safety(command, command_rx, t_k, neg, pos)
        status |= self._next_rate(neg, pos)
        status |= self._conditions(neg, pos)
        self.latched = state
        self.last_status = status
        self._state_times[self.tx_seq] = t_k
        self._state_times.pop(wrap_u32(self.tx_seq - STATES_REMEMBERED), None)
        out.append(self._send(State(
            0, t_k, wrap_i32(cart + self.cart_count_offset),
            wrap_i32(pendulum + self.pendulum_count_offset), wrap_i32(steps_at_k), self.rate,
            self.command_seq, self.command_rx_us, self.mode, status, self.faults,
            self.rx_errors, self.commands_dropped)))
        self._step(status)
        self.tick_index += 1
        self.t_us = wrap_u32(t_k + TICK_US)
        return out

    def _drop_command(self) -> None:
        self.commands_dropped = (self.commands_dropped + 1) & 0xFFFF

    def _take_frames(self, out: list[bytes]) -> tuple[Command | None, int, int]:
        """Step 2: the received frames in arrival order; the newest valid COMMAND wins."""
        command: Command | None = None
        command_rx = 0
        status = 0
        while self._rx:
            rx_us, frame = self._rx.popleft()
            got = self._handle(frame, rx_us, out)
            if got is None:
                continue
            if self.mode != DeviceMode.ARMED or diff_u32(got.seq, self.reference_seq) <= 0:
                self._drop_command()
                continue
            if diff_u32(got.expires_us, rx_us) <= 0:
                self._drop_command()
                status |= Status.COMMAND_STALE
                continue
            if command is not None:
                self._drop_command()
            command, command_rx = got, rx_us
            self.reference_seq = got.seq
        return command, command_rx, status

    def _safety(self, command: Command | None, command_rx: int, t_k: int, neg: bool,
                pos: bool) -> int:
        """Steps 3-5: driver fault, the command in force or its timeout, end stops."""
        status = 0
        if self.driver_fault_input:
            status |= Status.DRIVER_FAULT
            if self.mode != DeviceMode.FAULT:
                self.faults |= Fault.DRIVER_FAULT
                self.mode = DeviceMode.FAULT
                self.rate = self.target = 0
        elif self.mode == DeviceMode.FAULT:
            self.mode = DeviceMode.DISARMED
        if command is not None and self.mode != DeviceMode.ARMED:
            self._drop_command()
            command = None
        if self.mode == DeviceMode.ARMED:
            if command is not None:
                self.command_seq = command.seq
                self.command_rx_us = command_rx
                self.command_state_t_us = self._state_times.get(command.state_seq, 0)
                self.target = command.rate_millisteps_s
                expires = command.expires_us
                latest = wrap_u32(command_rx + self.command_timeout_us)
                self.deadline_us = expires if diff_u32(expires, latest) < 0 else latest
                status |= Status.COMMAND_APPLIED
            elif diff_u32(t_k, self.deadline_us) >= 0:
                self.faults |= Fault.COMMAND_TIMEOUT
                self.mode = DeviceMode.RAMPING
        if self.mode in (DeviceMode.ARMED, DeviceMode.RAMPING) and (
                (neg and self.rate < 0) or (pos and self.rate > 0)):
            self.faults |= Fault.END_STOP
            if self.end_stop_mode == 0:
                self.rate = 0
                self.mode = DeviceMode.DISARMED
            else:
                self.mode = DeviceMode.RAMPING
        return status

    def _next_rate(self, neg: bool, pos: bool) -> int:
        """Step 6: the rate from this tick to the next, within the limits or on the ramp."""
        status = 0
        if self.mode == DeviceMode.ARMED:
            target = self.target
            if target > self.max_rate:
                target = self.max_rate
                status |= Status.RATE_LIMITED
            elif target < -self.max_rate:
                target = -self.max_rate
                status |= Status.RATE_LIMITED
            if (neg and target < 0) or (pos and target > 0):
                target = 0
                status |= Status.DIRECTION_BLOCKED
            delta = target - self.rate
            if delta > self.accel:
                self.rate += self.accel
                status |= Status.ACCEL_LIMITED
            elif delta < -self.accel:
                self.rate -= self.accel
                status |= Status.ACCEL_LIMITED
            else:
                self.rate = target
        elif self.mode == DeviceMode.RAMPING:
            if abs(self.rate) <= self.decel:
                self.rate = 0
                self.mode = DeviceMode.DISARMED
            else:
                self.rate -= self.decel if self.rate > 0 else -self.decel
        else:
            self.rate = 0
        return status

    def _conditions(self, neg: bool, pos: bool) -> int:
        """The status bits that describe the device rather than this tick's command."""
        status = 0
        if self.mode in (DeviceMode.ARMED, DeviceMode.RAMPING):
            status |= Status.OUTPUTS_ENABLED
        if self.configured:
            status |= Status.CONFIGURED
        if neg:
            status |= Status.END_STOP_NEG
        if pos:
            status |= Status.END_STOP_POS
        if self.late:
            status |= Status.LATE_TICK
        return status

    def _step(self, status: int) -> None:
        """Step 8: the steps over the coming tick, and the rig moved by them.

        A held pendulum (the hand of ``hold``) stays where it is, and with it the cart,
        until a COMMAND is applied or the rate leaves 0.
        """
        self.step_accumulator += self.rate
        self.steps_total = (self.step_accumulator + _STEP_UNITS // 2) // _STEP_UNITS
        if self.held and (status & Status.COMMAND_APPLIED or self.rate):
            self.held = False
        if not self.held:
            self.plant.advance(self.rate / 1000.0, self.steps_total)

    # -- the hand ------------------------------------------------------------------

    def hold(self, pendulum: PlantState | None = None) -> None:
        """The hand holds the pendulum still until the next applied COMMAND lets it go.

        With ``pendulum``, the hand first sets the pendulum to that angle (its
        ``pendulum_angle_rad``; the other fields are ignored), at rest, with the cart
        where it is: a pendulum lifted from hanging to its start angle by hand.
        """
        if pendulum is not None:
            x = self.plant.state.cart_position_m
            home = x - self.steps_total * self.plant.m_per_microstep
            plant = CartPendulumPlant(self.config.plant, self.config.stepper, TICK_US * 1e-6,
                                      PlantState(home, self.rate / 1000.0 *
                                                 self.plant.m_per_microstep,
                                                 pendulum.pendulum_angle_rad, 0.0))
            plant.total_microsteps = self.steps_total
            plant.sample = self.plant.sample
            self.plant = plant
        self.held = True

    def trace_row(self) -> str:
        """One line of the trace (``cip_ros.device.trace``) for the last tick."""
        s = self.latched
        return (f'{self.tick_index - 1},{wrap_u32(self.t_us - TICK_US)},'
                f'{s.cart_position_m:.7f},{s.cart_velocity_m_s:.6f},'
                f'{s.pendulum_angle_rad:.6f},{s.pendulum_rate_rad_s:.6f},{self.rate},'
                f'{self.steps_total},{int(self.mode)},{self.last_status},{self.faults},'
                f'{self.command_seq},{self.command_rx_us},{self.command_state_t_us}\n')


# -- fault injection and the pty loop -------------------------------------------------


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


class VirtualRig:
    """The pty and the 1 kHz loop around a :class:`DeviceCore`."""

    def __init__(self, core: DeviceCore, faults: Faults, seed: int | None = None, *,
                 trace: TextIO | None = None, lift_to: PlantState | None = None) -> None:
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
        self.late_ticks = 0
        self.frames_tx = 0
        self.frames_dropped = 0
        self.frames_rx = 0
        self.tx_overflow = 0
        self._tx = bytearray(b'\x00')  # a lone delimiter at boot ends any partial frame
        self._delayed: deque[tuple[int, bytes]] = deque()
        self._rx_buffer = FrameBuffer(synced=True)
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
            for frame in self._rx_buffer.feed(data):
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
        while not self.stop_requested:
            now = time.monotonic_ns()
            elapsed_s = (now - start_ns) / 1e9
            if 0.0 <= f.disconnect_after_s <= elapsed_s:
                return
            deadline = start_ns + int((core.tick_index - first_tick) * period_ns)
            if now >= deadline:
                self._read(now, start_ns)  # a late loop still hears the host every tick
                core.late = now - deadline > LATE_TICK_NS
                self.late_ticks += core.late
                core.driver_fault_input = (0.0 <= f.driver_fault_at_s <= elapsed_s and not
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
            try:
                readable, writable, _ = select.select([self.master], writers, [],
                                                      max(0.0, (wake - now) / 1e9))
            except InterruptedError:
                continue
            now = time.monotonic_ns()
            if readable:
                self._read(now, start_ns)
            if writable or self._delayed:
                self._flush(now)


# -- command line ---------------------------------------------------------------------


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f'{text} is not a probability in [0, 1]')
    return value


def _non_negative(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f'{text} must be a finite number >= 0')
    return value


def _stall(text: str) -> tuple[float, float]:
    parts = text.split(',')
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f'--stall {text!r} must be AT_S,FOR_MS')
    at, ms = (_non_negative(p) for p in parts)
    return at, ms


def _state(text: str) -> PlantState:
    parts = text.split(',')
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f'--initial {text!r} must be 4 finite numbers '
                                         f'x,x_dot,theta,theta_dot (m, m/s, rad, rad/s)')
    return PlantState(*values)


def _fault_options(p: argparse.ArgumentParser) -> None:
    """The options that inject faults."""
    p.add_argument('--seed', type=int, help='seed of the injected faults')
    p.add_argument('--drop', type=_probability, default=0.0,
                   help='probability that a frame it sends is dropped')
    p.add_argument('--drop-rx', type=_probability, default=0.0,
                   help='probability that a frame it receives is dropped')
    p.add_argument('--corrupt', type=_probability, default=0.0,
                   help='probability that a byte it sends is corrupted')
    p.add_argument('--corrupt-rx', type=_probability, default=0.0,
                   help='probability that a byte it receives is corrupted')
    p.add_argument('--delay-ms', type=_non_negative, default=0.0,
                   help='hold every frame it sends for this long (ms)')
    p.add_argument('--stall', type=_stall, metavar='AT_S,FOR_MS',
                   help='send nothing for FOR_MS ms from AT_S s on (its loop keeps running)')
    p.add_argument('--disconnect-after', type=_non_negative, metavar='S',
                   help='close the pty and exit after S seconds')
    p.add_argument('--driver-fault-at', type=_non_negative, metavar='S',
                   help='the driver reports a fault from S seconds on (0: from the start)')
    p.add_argument('--driver-fault-clear-at', type=_non_negative, metavar='S',
                   help='the driver fault clears at S seconds')
    p.add_argument('--clock-drift-ppm', type=float, default=0.0,
                   help='the device crystal runs this much fast (ppm)')


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``virtual_rig``."""
    p = argparse.ArgumentParser(prog='virtual_rig', description=__doc__.splitlines()[0])
    p.add_argument('--link', help='create a symlink to the pty slave at this path')
    p.add_argument('--config', help='ROS parameters file of the simulated rig (default: '
                   'config/cip_ros.yaml)')
    start = p.add_mutually_exclusive_group()
    start.add_argument('--scenario', default='stabilization',
                       help='initial state from this scenario (default: stabilization)')
    start.add_argument('--initial', type=_state, help='initial state x,x_dot,theta,theta_dot '
                       '(the cart starts at rest whatever x_dot says)')
    p.add_argument('--end-stop-m', type=_non_negative,
                   help='|x| of the end-stop switches (m, default: safety.end_stop_m)')
    p.add_argument('--start-time-us', type=int, default=0,
                   help='device time of the first tick (us), e.g. 4294000000 to wrap soon')
    p.add_argument('--cart-count-offset', type=int, default=0,
                   help='added to the cart counts (power-on position of the encoder)')
    p.add_argument('--pendulum-count-offset', type=int, default=0,
                   help='added to the pendulum counts')
    p.add_argument('--report-cart-counts-per-m', type=int,
                   help='cart resolution IDENTITY reports (default: the simulated one)')
    p.add_argument('--report-pendulum-counts-per-rev', type=int,
                   help='pendulum resolution IDENTITY reports (default: the simulated one)')
    p.add_argument('--report-steps-per-m', type=int,
                   help='steps per metre IDENTITY reports (default: the simulated one)')
    p.add_argument('--protocol-version', type=int, default=PROTOCOL_VERSION,
                   help=f'version byte of its frames; frames of another are NAKed '
                   f'(default {PROTOCOL_VERSION})')
    _fault_options(p)
    p.add_argument('--hold', action='store_true',
                   help='a hand holds the pendulum still at its initial state until the first '
                   'COMMAND after an ARM is applied (the cart at rest meanwhile)')
    p.add_argument('--hang', action='store_true',
                   help='the pendulum hangs at rest until SIGUSR1 (which, in any case, sets it '
                   'to its initial angle by hand and holds it there until the next COMMAND '
                   'is applied)')
    p.add_argument('--pendulum-zeroed-hanging', action='store_true',
                   help='the pendulum encoder was zeroed while the pendulum hung: it reads 0 '
                   'hanging, half a revolution upright (added to --pendulum-count-offset)')
    p.add_argument('--trace', metavar='PATH',
                   help='write one CSV line per tick: the true state, rate, mode, faults')
    p.add_argument('--stats', action='store_true', help='print counters to stderr at exit')
    return p


def _resolution(name: str, value: float) -> int:
    rounded = round(value)
    if rounded <= 0 or rounded > 0xFFFF_FFFF:
        raise CipError(f'{name} = {value:g} does not fit a u32 of the IDENTITY')
    return int(rounded)


def _reported(args: argparse.Namespace, config: Config) -> Reported:
    """The resolutions IDENTITY reports: the simulated ones unless an option says else."""
    def reported_or(value: int | None, name: str, simulated: float) -> int:
        return _resolution(name, simulated) if value is None else value

    reported = Reported(
        reported_or(args.report_cart_counts_per_m, 'encoder.cart_counts_per_m',
                    config.encoder.cart_counts_per_m),
        reported_or(args.report_pendulum_counts_per_rev, 'encoder.pendulum_counts_per_rev',
                    config.encoder.pendulum_counts_per_rev),
        reported_or(args.report_steps_per_m, 'stepper.microsteps_per_m',
                    config.stepper.microsteps_per_m))
    for name, value in (('--report-cart-counts-per-m', reported.cart_counts_per_m),
                        ('--report-pendulum-counts-per-rev', reported.pendulum_counts_per_rev),
                        ('--report-steps-per-m', reported.steps_per_m)):
        if not 0 < value <= 0xFFFF_FFFF:
            raise CipError(f'{name} = {value} must be within [1, 4294967295]')
    return reported


def build_core(args: argparse.Namespace) -> tuple[DeviceCore, PlantState]:
    """The device of the parsed options, and where a lift puts the pendulum.

    Raises
    ------
    CipError
        An option or the configuration file is invalid (the message names it).
    """
    config = load_config(args.config or config_dir() / 'cip_ros.yaml')
    initial = args.initial if args.initial is not None else \
        get_scenario(args.scenario).initial_state
    reported = _reported(args, config)
    if not (math.isfinite(args.clock_drift_ppm) and abs(args.clock_drift_ppm) <= 1e4):
        raise CipError(f'--clock-drift-ppm = {args.clock_drift_ppm} must be finite and '
                       f'within +-10000')
    if not 0 <= args.protocol_version <= 255:
        raise CipError(f'--protocol-version = {args.protocol_version} must be within '
                       f'[0, 255]')
    if args.hold and args.hang:
        raise CipError('--hold and --hang exclude each other (--hang holds the pendulum '
                       'once it is lifted)')
    offset = args.pendulum_count_offset
    if args.pendulum_zeroed_hanging:
        # Hanging is half a revolution from upright: an encoder zeroed there reads 0.
        offset -= round(config.encoder.pendulum_counts_per_rev / 2.0)
    start = initial._replace(pendulum_angle_rad=math.pi, pendulum_rate_rad_s=0.0) \
        if args.hang else initial
    core = DeviceCore(config, start, reported, start_us=args.start_time_us,
                      cart_count_offset=args.cart_count_offset,
                      pendulum_count_offset=offset, end_stop_m=args.end_stop_m,
                      version=args.protocol_version)
    if args.hold:
        core.hold()
    return core, initial


def _faults(args: argparse.Namespace) -> Faults:
    stall_at, stall_ms = args.stall if args.stall else (-1.0, 0.0)
    return Faults(
        drop_tx=args.drop, drop_rx=args.drop_rx, corrupt_tx=args.corrupt,
        corrupt_rx=args.corrupt_rx, delay_ms=args.delay_ms, stall_at_s=stall_at,
        stall_ms=stall_ms,
        disconnect_after_s=-1.0 if args.disconnect_after is None else args.disconnect_after,
        driver_fault_at_s=-1.0 if args.driver_fault_at is None else args.driver_fault_at,
        driver_fault_clear_at_s=-1.0 if args.driver_fault_clear_at is None
        else args.driver_fault_clear_at,
        clock_drift_ppm=args.clock_drift_ppm)


def _serve(rig: VirtualRig, link: Path | None) -> None:
    """Print the path, run until stopped; SIGUSR1 lifts a hanging pendulum."""
    def stop(signum: int, frame: FrameType | None) -> None:
        rig.stop_requested = True

    def lift(signum: int, frame: FrameType | None) -> None:
        rig.lift_requested = rig.lift_to is not None

    handlers = {signal.SIGINT: stop, signal.SIGTERM: stop, signal.SIGUSR1: lift}
    previous = {s: signal.signal(s, h) for s, h in handlers.items()}
    try:
        print(link if link is not None else rig.slave_path, flush=True)
        rig.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        rig.close()
        if rig.trace is not None:
            rig.trace.close()
        if link is not None:
            try:
                link.unlink()
            except OSError:
                pass


def main(argv: list[str] | None = None) -> int:
    """Run the virtual device until SIGINT/SIGTERM or the disconnect time."""
    args = build_parser().parse_args(argv)
    try:
        core, initial = build_core(args)
    except CipError as err:
        print(f'virtual_rig: error: {err}', file=sys.stderr)
        return 2
    link = Path(args.link) if args.link else None
    try:
        trace = open(args.trace, 'w', encoding='ascii') if args.trace else None
    except OSError as err:
        print(f'virtual_rig: error: cannot write --trace {args.trace}: {err}', file=sys.stderr)
        return 2
    if trace is not None:
        trace.write(TRACE_HEADER)
    rig = VirtualRig(core, _faults(args), args.seed, trace=trace, lift_to=initial)
    try:
        if link is not None:
            if link.is_symlink():
                link.unlink()
            link.symlink_to(rig.slave_path)
    except OSError as err:
        rig.close()
        print(f'virtual_rig: error: cannot create --link {link}: {err}', file=sys.stderr)
        return 2
    _serve(rig, link)
    if args.stats:
        print(f'virtual_rig: ticks {core.tick_index} late {rig.late_ticks} frames_tx '
              f'{rig.frames_tx} dropped {rig.frames_dropped} tx_overflow {rig.tx_overflow} '
              f'corrupted {rig.corrupt_tx.corrupted} frames_rx {rig.frames_rx} rx_errors '
              f'{core.rx_errors} commands_dropped {core.commands_dropped}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
