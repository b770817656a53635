"""The virtual device's logic: the device of docs/device_protocol.md over a simulated rig.

:class:`DeviceCore` is the device's state machine, one tick at a time: it samples the
encoders of a simulated rig (``CartPendulumPlant`` with the quantisation of
``Encoders``), streams STATE, applies COMMANDs within its limits, and keeps the device's
safety: the command timeout with its ramp to rest, the end stops, ARM/DISARM, IDENTIFY,
CONFIG and PING, all as the specification says. It is written from the specification and
shares only the codec with the host side, so that a host tested against it is tested
against the spec. ROS-free; :mod:`cip_ros.device.virtual.pty` runs it on a pseudo-terminal.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from cip_ros.core.config import Config
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import PlantState
from cip_ros.core.sensors import Encoders
from cip_ros.device.codec import decode, encode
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
from cip_ros.device.virtual.faults import Deviations

SPEC = Deviations()
"""A device that keeps every rule."""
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
    deviations : Deviations
        Rules of the specification it breaks on purpose (for a conformance check).
    lost_step_share : float
        Share of the issued steps the motor loses (0: it follows every step).
    """

    def __init__(self, config: Config, initial: PlantState, reported: Reported, *,
                 start_us: int = 0, cart_count_offset: int = 0,
                 pendulum_count_offset: int = 0, end_stop_m: float | None = None,
                 version: int = PROTOCOL_VERSION, deviations: Deviations = SPEC,
                 lost_step_share: float = 0.0) -> None:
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
        self.deviations = deviations
        self.lost_step_share = lost_step_share
        self.tick_index = 0
        self.boot_us = wrap_u32(start_us)
        self.motor_steps = 0
        """Steps the motor made (the cart's), from the start: the issued ones less the lost."""
        self._lost = 0.0  # steps lost, the fraction not yet a whole step
        self.hand_neg = self.hand_pos = False
        """A hand presses the negative / positive end-stop switch."""
        self.hand_driver_fault = False
        """A hand holds the driver's fault input active."""
        self.resets = 0
        self._boot()

    def _boot(self) -> None:
        """The device's own state at power-on (section 6.1): the rig is not the device's."""
        self.t_us = self.boot_us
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
        self._late_command: tuple[Command | None, int] = (None, 0)

    def reset(self) -> None:
        """The device boots again (a watchdog reset): the rig stays where it is.

        Its state starts over as at power-on (6.1): DISARMED, not configured, POWER_ON,
        sequence, device time and steps from the start, and its incremental encoders count
        from 0 where the cart and the pendulum are now.
        """
        cart, pendulum = self.encoders.read(self.plant.state)
        self.cart_count_offset, self.pendulum_count_offset = -cart, -pendulum
        self.resets += 1
        self._state_times.clear()
        self._boot()

    def receive_too_long(self) -> None:
        """The receiver dropped a too-long frame (6.8: ``rx_errors`` + 1)."""
        self._rx_error()

    def _rx_error(self) -> None:
        if not self.deviations.uncounted_rx_errors:
            self.rx_errors = (self.rx_errors + 1) & 0xFFFF

    # -- receive path --------------------------------------------------------------

    def receive(self, frame: bytes, rx_us: int) -> None:
        """Queue one frame (COBS bytes without the delimiter) that arrived at ``rx_us``."""
        if len(self._rx) >= RX_QUEUE_FRAMES:
            self._rx_error()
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
            self._rx_error()
            return None
        if isinstance(message, Command):
            return message
        if isinstance(message, Identify):
            r = self.reported
            out.append(self._send(Identity(
                0, message.seq, FIRMWARE_ID, FIRMWARE_VERSION, self.deviations.report_tick_us,
                r.cart_counts_per_m,
                r.pendulum_counts_per_rev, r.steps_per_m, MAX_RATE_MILLISTEPS_S,
                MAX_ACCEL_STEPS_S2, MIN_COMMAND_TIMEOUT_US, MAX_COMMAND_TIMEOUT_US,
                END_STOP_MODES)))
        elif isinstance(message, Configure):
            out.append(self._configure(message, rx_us))
        elif isinstance(message, Arm):
            out.append(self._arm(message, rx_us))
        elif isinstance(message, Disarm):
            if self.mode == DeviceMode.ARMED and not self.deviations.ignore_disarm:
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
            if self.deviations.accept_any_config:
                break
            if value < low:
                return self._nak(c.seq, t, NakReason.BAD_VALUE, low, at[name])
            if value > high:
                return self._nak(c.seq, t, NakReason.BAD_VALUE, high, at[name])
        if not self.deviations.accept_any_config and (
                c.end_stop_mode > 7 or not END_STOP_MODES >> c.end_stop_mode & 1):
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
        if not 0 <= age <= ARM_MAX_AGE_US and not self.deviations.arm_unchecked:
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
        neg = x <= -self.end_stop_m or self.hand_neg
        pos = x >= self.end_stop_m or self.hand_pos
        if self.deviations.swap_end_stops:
            neg, pos = pos, neg
        steps_at_k = self.steps_total
        out: list[bytes] = []
        command, command_rx, status = self._take_frames(out)
        if self.deviations.late_commands:
            (command, command_rx), self._late_command = self._late_command, (command,
                                                                            command_rx)
        status |= self._safety(command, command_rx, t_k, neg, pos)
        status |= self._next_rate(neg, pos)
        status |= self._conditions(neg, pos)
        self.latched = state
        self.last_status = status
        self._state_times[self.tx_seq] = t_k
        self._state_times.pop(wrap_u32(self.tx_seq - STATES_REMEMBERED), None)
        reported_t = t_k if self.tick_index != self.deviations.reverse_time_at_tick else \
            wrap_u32(t_k - 5 * TICK_US)
        out.append(self._send(State(
            0, reported_t, wrap_i32(cart + self.cart_count_offset),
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
            # One reference (6.4): the last ARM accepted or COMMAND applied.
            if self.mode != DeviceMode.ARMED or diff_u32(got.seq, self.reference_seq) <= 0:
                self._drop_command()
                continue
            if diff_u32(got.expires_us, rx_us) <= 0 and not self.deviations.no_command_stale:
                self._drop_command()
                status |= Status.COMMAND_STALE
                continue
            if command is not None:
                self._drop_command()  # one of the two is not the newest
                if diff_u32(got.seq, command.seq) <= 0:
                    continue
            command, command_rx = got, rx_us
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
                self.command_seq = self.reference_seq = command.seq
                self.command_rx_us = command_rx
                self.command_state_t_us = self._state_times.get(command.state_seq, 0)
                self.target = command.rate_millisteps_s
                expires = command.expires_us
                latest = wrap_u32(command_rx + self.command_timeout_us)
                self.deadline_us = expires if diff_u32(expires, latest) < 0 else latest
                status |= Status.COMMAND_APPLIED
            elif diff_u32(t_k, self.deadline_us) >= 0 and \
                    not self.deviations.no_command_timeout:
                self.faults |= Fault.COMMAND_TIMEOUT
                self.mode = DeviceMode.RAMPING
                if self.deviations.no_timeout_ramp:
                    self.mode = DeviceMode.DISARMED
                    self.rate = 0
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
        previous = self.steps_total
        self.step_accumulator += self.rate
        self.steps_total = (self.step_accumulator + _STEP_UNITS // 2) // _STEP_UNITS
        moved = self.steps_total - previous
        rate_hz = self.rate / 1000.0
        if self.lost_step_share and moved:
            self._lost += abs(moved) * self.lost_step_share
            lost = int(self._lost)
            self._lost -= lost
            moved -= lost if moved > 0 else -lost
            rate_hz *= 1.0 - self.lost_step_share
        self.motor_steps += moved
        if self.held and (status & Status.COMMAND_APPLIED or self.rate):
            self.held = False
        if not self.held:
            self.plant.advance(rate_hz, self.motor_steps)

    # -- the hand ------------------------------------------------------------------

    def hold(self, pendulum: PlantState | None = None) -> None:
        """The hand holds the pendulum still until the next applied COMMAND lets it go.

        With ``pendulum``, the hand first sets the pendulum to that angle (its
        ``pendulum_angle_rad``; the other fields are ignored), at rest, with the cart
        where it is: a pendulum lifted from hanging to its start angle by hand.
        """
        if pendulum is not None:
            x = self.plant.state.cart_position_m
            home = x - self.motor_steps * self.plant.m_per_microstep
            plant = CartPendulumPlant(self.config.plant, self.config.stepper, TICK_US * 1e-6,
                                      PlantState(home, self.rate / 1000.0 *
                                                 self.plant.m_per_microstep,
                                                 pendulum.pendulum_angle_rad, 0.0))
            plant.total_microsteps = self.motor_steps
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
