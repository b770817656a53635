"""One rig session on the host, ROS-free: connect, arm, stream samples, command, disarm.

:class:`RigSession` is what the ``rig_bridge`` node adapts to topics and lifecycle
transitions (docs/rig.md). It owns the :class:`~cip_ros.device.link.SerialLink`; the
link's reader thread only appends ``(host_rx_ns, item)`` to a queue and calls ``wake``
(the node hands that to its executor), and everything else, the session's state
included, runs in the caller's thread: :meth:`pump` in the executor, and the blocking
steps of the transitions (:meth:`connect`, :meth:`arm`, :meth:`disarm`), which read the
queue themselves. No state is shared with the reader thread but the queue.

- ``connect`` (configure): open the port exclusively, IDENTIFY (retried every 100 ms),
  refuse a device of another protocol version, tick or resolution, send CONFIG
  (:func:`~cip_ros.device.checks.device_limits`) and wait for a CONFIGURED STATE.
- ``arm`` (activate): ARM on a fresh, fault-free STATE (spec 7.2); refused by a faulted
  device. The device disarms itself on its command timeout when no command follows:
  the first stepper command re-arms it (``rig.rearm`` decides whether it may after
  commands had flowed; either way only from rest).
- ``pump``: every queued item; each STATE becomes a :class:`Sample` stamped with its
  latch time on the host's wall clock (``DeviceClock``), its counts unwrapped.
- ``command``: one COMMAND for a stepper command, answering the sample it was computed
  from, checked first (:class:`~cip_ros.device.checks.CommandCheck`).
- ``disarm``: DISARM, then wait for a STATE with the outputs off.

A lost device (read error, no STATE for ``rig.lost_after_s``, a CRC storm, another
protocol version), a driver fault or an end stop hit while streaming set
:attr:`failure`; the caller then takes its error path. The cart stops on the device's
own command timeout whatever the host does.

A device reset (its sequence back near 0 with POWER_ON, spec 7.4) is not a failure: the
device boots disarmed and unconfigured, so the session stops streaming and sets
:attr:`reset`; the caller then runs the handshake again (:meth:`reconnect`, spec 7.1)
and leaves arming to the operator. Every frame the link drops is counted by its reason
and the first of each is logged; the status bits of 7.3 (the device's limits acted, a
COMMAND arrived expired) are counted, logged once per ARM and warned about, not stopped
on: the device has already enforced its limit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
import logging
import math
import threading
import time
from typing import Any, NamedTuple

from cip_ros.core.config import Config
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.safety import TELL_S
from cip_ros.core.stats import LatencyHistogram
from cip_ros.device.checks import (
    check_identity,
    CommandCheck,
    device_limits,
    DirectionCheck,
    firmware_text,
    LostStepsCheck,
    RateTracker,
)
from cip_ros.device.clock import DeviceClock
from cip_ros.device.errors import DeviceError, LinkError
from cip_ros.device.link import LinkEvent, SerialLink
from cip_ros.device.protocol import (
    Ack,
    Arm,
    Command,
    DeviceMode,
    diff_u32,
    Disarm,
    Fault,
    Identify,
    Identity,
    Message,
    MessageType,
    Nak,
    NakReason,
    State,
    Status,
    TICK_US,
    wrap_u32,
)
from cip_ros.device.sequence import Unwrapper

_LOG = logging.getLogger(__name__)

RETRY_S = 0.1
"""A request unanswered for this long is sent again with a new seq (spec 7.3)."""
FRESH_S = 0.005
"""ARM only on a STATE received within this long (spec 7.2)."""
SAMPLES_KEPT = 512
"""Samples remembered for commands and positions to name (0.5 s at 1 kHz)."""
COMMANDS_KEPT = 256
"""COMMANDs remembered until a STATE reports them applied."""
FUTILE_REARMS = 3
"""Re-ARMs in a row that end in the device's idle timeout before the session stops
re-arming and waits for the operator (the loop cannot answer a fresh STATE in time)."""
LOOP_FLAGS = (Status.RATE_LIMITED, Status.ACCEL_LIMITED, Status.DIRECTION_BLOCKED,
              Status.COMMAND_STALE, Status.LATE_TICK)
"""Status bits counted as faults of the loop (spec 7.3) or of the device's timing."""
LOOP_FLAG_MEANINGS = {
    'RATE_LIMITED': "the device clamped a rate: the host's rate limit is above the device's",
    'ACCEL_LIMITED': "the device limited a rate change: the host's acceleration limit is "
                     "above the device's",
    'DIRECTION_BLOCKED': 'the loop commanded towards an active end stop',
    'COMMAND_STALE': 'a COMMAND reached the device after it had expired: the host answers '
                     'too late',
    'LATE_TICK': "the device started a tick late (its own timing, not the loop's)"}
"""What each status bit of LOOP_FLAGS says about the loop, for its log line (spec 7.3)."""
STOPPED_STATUS = Status.END_STOP_NEG | Status.END_STOP_POS | Status.DRIVER_FAULT
COUNTERS = ('commands_sent', 'commands_applied', 'commands_refused', 'commands_not_armed',
            'commands_duplicate', 'commands_expired', 'arms', 'rearms', 'arm_refusals',
            'device_timeouts', 'idle_timeouts', 'rx_errors', 'commands_dropped', 'states',
            'lost_steps', 'device_resets')
"""The session's counters (its diagnostics, in this order)."""
WARN_COUNTERS = ('commands_refused', 'commands_not_armed', 'commands_expired',
                 'device_timeouts', 'RATE_LIMITED',
                 'ACCEL_LIMITED', 'DIRECTION_BLOCKED', 'COMMAND_STALE', 'lost_steps',
                 'device_resets', 'dropped_unknown_type', 'dropped_duplicate',
                 'dropped_reordered', 'dropped_time_reversed')
"""Counters whose growth between two reports is a warning (the device's LATE_TICK is
counted and reported, but it is the device's timing, not the loop's; CRC and framing
errors are the line's noise, which the counters and the storm watch cover)."""
DEVICE_BUG_DROPS = frozenset({'unknown_type', 'duplicate', 'reordered', 'time_reversed',
                              'version', 'length', 'field'})
"""Drop reasons that a healthy device and line never cause: logged as warnings."""
# Plain ints for the per-STATE path: ``int & IntFlag`` builds a flag object each time,
# a few microseconds per test on a 1 kHz stream.
_CONFIGURED = int(Status.CONFIGURED)
_OUTPUTS_ENABLED = int(Status.OUTPUTS_ENABLED)
_ARMED = int(DeviceMode.ARMED)


class Sample(NamedTuple):
    """One encoder sample of the device, for ``encoder/counts``."""

    stamp_ns: int
    """Latch time on the host's wall clock (ns)."""
    cart_counts: int
    pendulum_counts: int
    """Counts, unwrapped from the device's 32 bits."""


class _Latched(NamedTuple):
    stamp_ns: int
    seq: int
    t_us: int
    steps: int


def flag_names(value: int, kind: type[Status] | type[Fault]) -> str:
    """``END_STOP|POWER_ON`` for a bit field, ``none`` for 0."""
    names = [f.name for f in kind if value & f and f.name]
    return '|'.join(names) if names else 'none'


def nak_text(nak: Nak) -> str:
    """A NAK in words: reason, detail, field."""
    try:
        reason = NakReason(nak.reason).name
    except ValueError:
        reason = f'reason {nak.reason}'
    field = f', field at offset {nak.field_offset}' if nak.field_offset else ''
    return f'NAK {reason} (detail {nak.detail}{field})'


class LatencyWindow:
    """Sample latch -> COMMAND arrival on the device clock (spec 7.6), per report period."""

    def __init__(self) -> None:
        # 10 us bins up to 20 ms, 1.6 % wide beyond: a few thousand bins, so that a report
        # (percentiles, reset) stays cheap beside the loop it runs between.
        self.histogram = LatencyHistogram(bin_ns=10_000, max_ns=20_000_000, octave_bins=64)
        self.late = 0
        self.total = 0

    def add(self, latency_us: int) -> None:
        """One applied COMMAND's latency (us)."""
        self.histogram.add(latency_us * 1000)
        self.late += latency_us >= TICK_US
        self.total += 1

    def values(self) -> list[tuple[str, Any]]:
        """Median, p99 and late share since the last call, then start again."""
        h = self.histogram
        median_ns, p99_ns = h.percentiles_ns(50, 99)
        out: list[tuple[str, Any]] = [
            ('device_latency_median_ms', median_ns * 1e-6),
            ('device_latency_p99_ms', p99_ns * 1e-6),
            ('device_latency_max_ms', h.largest_ns * 1e-6 if h.count else math.nan),
            ('commands_late', self.late), ('commands_measured', h.count)]
        h.reset()
        self.late = 0
        return out


class RigSession:
    """The host end of one connection to the device (see the module docstring).

    Parameters
    ----------
    config : Config
        ``rig.*`` (port, timeouts), ``stepper.*`` and ``encoder.*`` (limits, resolutions).
    open_serial : callable, optional
        Passed to :class:`SerialLink` (tests).
    """

    def __init__(self, config: Config, *,
                 open_serial: Callable[[str, int, float, float], Any] | None = None) -> None:
        rig = config.rig
        self.config = config
        self.limits = device_limits(config)
        self.link = SerialLink(rig.port, baudrate=rig.baud_rate, on_item=self._put,
                               stale_after_ms=rig.lost_after_s * 1e3,
                               version=rig.protocol_version, open_serial=open_serial)
        self.wake: Callable[[], None] | None = None
        """Called in the reader thread when items wait and no wake is pending."""
        self._items: deque[tuple[int, Message | LinkEvent]] = deque()
        self._ready = threading.Condition()
        self._wake_pending = False
        self.clock = DeviceClock()
        self.identity: Identity | None = None
        self.state: State | None = None
        self.state_rx_ns = 0
        self.failure: str | None = None
        self.streaming = False
        """Samples are made and commands sent (the node is active)."""
        stepper, tick_s = config.stepper, TICK_US * 1e-6
        self.checks = CommandCheck(stepper.max_velocity_m_s, stepper.microsteps_per_m, tick_s)
        self.direction = DirectionCheck(stepper.microsteps_per_m, rig.direction_check_m)
        self.tracker = RateTracker(stepper.microsteps_per_m, stepper.max_acceleration_m_s2,
                                   tick_s)
        self.steps_check = LostStepsCheck(stepper.microsteps_per_m)
        self.latency = LatencyWindow()
        self.events: deque[tuple[int, str]] = deque(maxlen=64)
        """(logging level, text) of what happened, for the node to log."""
        self._replies: dict[int, Message] = {}
        self._requests: dict[int, int] = {}  # seq -> host_tx_ns of requests in flight
        self._sent: dict[int, tuple[int, int]] = {}  # COMMAND seq -> (state t_us, host_tx_ns)
        self._samples: deque[_Latched] = deque(maxlen=SAMPLES_KEPT)
        self._cart, self._pendulum = Unwrapper(signed=True), Unwrapper(signed=True)
        self._steps = Unwrapper(signed=True)
        self._last_stamp_ns = 0
        self._last_command: _Latched | None = None
        self._last_command_stamp_ns = -1
        self._arming: int | None = None  # seq of the ARM in flight
        self._arming_since_ns = 0
        self._arm_after_ns = 0
        self._applied_since_arm = 0
        # Whether the last ARM was the loop's (not the operator's); re-ARMs in a row that
        # ended in an idle timeout.
        self._rearmed, self._futile_rearms, self._stopped_ns = False, 0, 0
        self.stopped: str | None = None
        """Why the device stopped the cart on its own (its command timeout), until armed."""
        self.held: str | None = None
        """Why the session no longer re-arms by itself (FUTILE_REARMS), until :meth:`arm`."""
        self._accel_per_tick = self.limits.accel_steps_s2  # millisteps/s per tick
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.flag_counts = {f.name: 0 for f in LOOP_FLAGS if f.name}
        self._flags_logged = 0  # LOOP_FLAGS bits logged since the last ARM
        self.reset: str | None = None
        """Set when the device reset (spec 7.4): the caller runs :meth:`reconnect`."""
        self._restarted = False  # the link saw the device's sequence start again
        self._rereferenced = 0
        self._reported: dict[str, int] = {}
        self._device_rx_errors: int | None = None
        self._device_dropped: int | None = None

    # -- the reader thread's side --------------------------------------------------

    def _put(self, rx_ns: int, item: Message | LinkEvent) -> None:
        with self._ready:
            self._items.append((rx_ns, item))
            self._ready.notify()
        wake = self.wake
        if wake is not None and not self._wake_pending:
            self._wake_pending = True
            wake()

    # -- connecting, arming, disarming (blocking, bounded) ---------------------------

    def connect(self) -> Identity:
        """Open, IDENTIFY, check, CONFIG; raise DeviceError (closed again) on any refusal."""
        rig = self.config.rig
        try:
            self.link.open()
        except LinkError as err:
            raise DeviceError(f'rig.port = {rig.port}: {err}') from err
        try:
            identity = self._handshake()
        except DeviceError:
            self.close()
            raise
        state = self.state
        assert state is not None
        if state.faults:
            self.events.append((logging.INFO, f'device faults latched before this session: '
                                              f'{flag_names(state.faults, Fault)}'))
        return identity

    def _handshake(self) -> Identity:
        """Steps 3-5 of spec 7.1: IDENTIFY, check, CONFIG, a CONFIGURED STATE."""
        reply = self._request(Identify(0), 'an IDENTITY')
        if not isinstance(reply, Identity):
            raise DeviceError(f'the device answered IDENTIFY with {self._reply_text(reply)}')
        check_identity(reply, self.config, self.limits)
        self.identity = identity = reply
        reply = self._request(self.limits, 'the answer to CONFIG')
        if not isinstance(reply, Ack):
            raise DeviceError(f'the device refused CONFIG {tuple(self.limits[1:])}: '
                              f'{self._reply_text(reply)}')
        after = self.state_rx_ns
        self._wait(lambda: self.state is not None and self.state_rx_ns > after and bool(
            self.state.status & Status.CONFIGURED), 'a STATE with CONFIGURED set')
        return identity

    def reconnect(self) -> tuple[bool, str]:
        """After a device reset: spec 7.1 again on the open port; (done, what it left).

        A lone delimiter ends whatever partial frame the device holds, then IDENTIFY, the
        checks and CONFIG as at configure. The device stays disarmed: arming again is the
        operator's act, and its encoders count from a new zero, so the calibration's cart
        and pendulum zeros no longer hold.
        """
        reset = self.reset
        try:
            self.link.send_raw(b'\x00')
            identity = self._handshake()
        except (LinkError, DeviceError) as err:
            return False, f'handshake after a device reset: {err}'
        self.reset = None
        outcome = (f'handshake again after {reset}: {identity.firmware_id} '
                   f'{firmware_text(identity)} configured, disarmed; the encoder zeros '
                   f'moved with the reset: calibrate, then activate to arm again')
        self.events.append((logging.WARNING, outcome))
        return True, outcome

    def arm(self) -> None:
        """ARM on a fresh, fault-free STATE; raise DeviceError when refused."""
        for _ in range(3):  # a STALE_STATE answer is retried with a fresher STATE
            state = self._fresh_state()
            problem = arm_problem(state)
            if problem is not None:
                raise DeviceError(f'not arming: {problem}')
            reply = self._request(Arm(0, state.t_us), 'the answer to ARM')
            if isinstance(reply, Nak) and reply.reason == NakReason.BAD_STATE:
                # An earlier try was accepted and its ACK lost: the STATE tells the truth.
                self._wait(lambda: self.state_rx_ns > self.link.clock_ns() - 2_000_000,
                           'a STATE after the ARM')
                if self.state is not None and self.state.mode == DeviceMode.ARMED:
                    reply = Ack(0, reply.request_seq, MessageType.ARM, 0)
            if isinstance(reply, Ack):
                self._armed(rearm=False)
                return
            if not (isinstance(reply, Nak) and reply.reason == NakReason.STALE_STATE):
                raise DeviceError(f'the device refused ARM: {self._reply_text(reply)}')
        raise DeviceError('the device refused ARM three times as stale: the host answers '
                          'its STATEs too late')

    def disarm(self, wait: bool = True) -> None:
        """DISARM; with ``wait``, until a STATE shows the outputs off (DeviceError if not)."""
        self.streaming = False
        reply = self._request(Disarm(0), 'the answer to DISARM')
        if not isinstance(reply, Ack):
            raise DeviceError(f'the device refused DISARM: {self._reply_text(reply)}')
        if wait:
            after = self.state_rx_ns
            ramp_s = self.limits.max_rate_millisteps_s / self.limits.decel_steps_s2 * 1e-3
            self._wait(lambda: self.state_rx_ns > after and self.state is not None and not (
                self.state.status & Status.OUTPUTS_ENABLED), 'a STATE with the outputs off',
                timeout_s=ramp_s + self.config.rig.reply_timeout_s)

    def disarm_best_effort(self) -> None:
        """Send DISARM without waiting for anything; never raises."""
        self.streaming = False
        try:
            if self.link.is_open:
                self.link.send(Disarm(0))
        except (LinkError, MessageError):
            pass

    def close(self) -> None:
        """Close the link (idempotent)."""
        self.streaming = False
        self.link.close()

    def _request(self, message: Message, what: str) -> Message:
        """Send a request, again every RETRY_S with a new seq, until it is answered."""
        deadline = time.monotonic() + self.config.rig.reply_timeout_s
        replies = self._replies
        replies.clear()
        tries: list[int] = []

        def answered() -> bool:
            return any(seq in replies for seq in tries)
        while True:
            sent = self._send(message)
            tries.append(sent)
            self._requests[sent] = self.link.clock_ns()
            retry = min(deadline, time.monotonic() + RETRY_S)
            try:
                self._wait(answered, what, until=retry)
                # The first answer of any try: a late ACK of an earlier one counts (a later
                # try is then refused as BAD_STATE, spec 7.3).
                reply = next(replies[seq] for seq in tries if seq in replies)
                replies.clear()
                return reply
            except TimeoutError:
                if time.monotonic() >= deadline:
                    raise DeviceError(f'no answer from the device on {self.config.rig.port} '
                                      f'within rig.reply_timeout_s = '
                                      f'{self.config.rig.reply_timeout_s:g} s: waited for '
                                      f'{what}') from None

    def _fresh_state(self) -> State:
        after = self.link.clock_ns()
        self._wait(lambda: self.state_rx_ns > after, 'a fresh STATE')
        assert self.state is not None
        return self.state

    def _wait(self, done: Callable[[], bool], what: str, *, timeout_s: float | None = None,
              until: float | None = None) -> None:
        """Handle items until ``done()``; TimeoutError at ``until``, else DeviceError."""
        limit = until if until is not None else time.monotonic() + (
            timeout_s if timeout_s is not None else self.config.rig.reply_timeout_s)
        while not done():
            if self.failure is not None:
                raise DeviceError(self.failure)
            left = limit - time.monotonic()
            if left <= 0.0:
                if until is not None:
                    raise TimeoutError(what)
                raise DeviceError(f'no {what} from the device on {self.config.rig.port} '
                                  f'within {timeout_s or self.config.rig.reply_timeout_s:g} s')
            with self._ready:
                self._ready.wait_for(lambda: bool(self._items), timeout=min(left, 0.01))
            self.pump()
        if self.failure is not None:
            raise DeviceError(self.failure)

    def _send(self, message: Message) -> int:
        try:
            return self.link.send(message).seq
        except LinkError as err:
            self._fail(f'the device on {self.config.rig.port} is lost: {err}')
            raise DeviceError(self.failure or str(err)) from err

    def _reply_text(self, reply: Message) -> str:
        return nak_text(reply) if isinstance(reply, Nak) else type(reply).__name__

    # -- the stream ----------------------------------------------------------------

    def pump(self) -> list[Sample]:
        """Handle every queued item (the executor's thread); the samples to publish."""
        self._wake_pending = False
        if self._arming is not None and self.link.clock_ns() - self._arming_since_ns > \
                self.config.rig.reply_timeout_s * 1e9:
            self._arming = None
            self.counters['arm_refusals'] += 1
            self.events.append((logging.WARNING, 'no answer to ARM within '
                                                 'rig.reply_timeout_s: the next command '
                                                 'tries again'))
        samples = []
        items = self._items
        while items:
            rx_ns, item = items.popleft()
            if isinstance(item, State):
                sample = self._on_state(rx_ns, item)
                if sample is not None:
                    samples.append(sample)
            elif isinstance(item, LinkEvent):
                self._on_event(item)
            elif isinstance(item, (Ack, Nak, Identity)):
                self._on_reply(rx_ns, item)
        return samples

    def _on_event(self, event: LinkEvent) -> None:
        rig = self.config.rig
        if event.kind == 'lost':
            self._fail(f'the device on {rig.port} is lost: {event.detail}')
        elif event.kind == 'stale':
            self._fail(f'the device on {rig.port} is lost: {event.detail} (rig.lost_after_s = '
                       f'{rig.lost_after_s:g} s)')
        elif event.kind == 'crc_storm':
            self._fail(f'the link to {rig.port} is unusable: {event.detail}')
        elif event.kind == 'version':
            self._fail(f'the device speaks another protocol version: {event.detail} '
                       f'(rig.protocol_version = {rig.protocol_version})')
        elif event.kind == 'restart':
            self._restarted = True
        elif event.kind == 'dropped':
            reason = event.detail.split(':', 1)[0]
            level = logging.WARNING if reason in DEVICE_BUG_DROPS else logging.INFO
            self.events.append((level, f'the link dropped a frame, counted in '
                                       f'dropped_{reason}: {event.detail}'))

    def _on_reply(self, rx_ns: int, reply: Ack | Nak | Identity) -> None:
        seq = reply.request_seq
        sent_ns = self._requests.pop(seq, None)
        if isinstance(reply, Ack) and sent_ns is not None:
            self.clock.add_host_to_device(sent_ns, reply.rx_us)
        if seq == self._arming:
            self._arming = None
            if isinstance(reply, Ack):
                self._armed(rearm=True)
            else:
                self.counters['arm_refusals'] += 1
                self._arm_after_ns = self.link.clock_ns() + int(RETRY_S * 1e9)
                self.events.append((logging.WARNING, f'the device refused ARM: '
                                                     f'{self._reply_text(reply)}'))
            return
        if sent_ns is not None:
            self._replies[seq] = reply

    def _armed(self, rearm: bool) -> None:
        self.counters['rearms' if rearm else 'arms'] += 1
        self._applied_since_arm = 0
        self._rearmed = rearm
        self.stopped = None
        if not rearm:  # the operator's ARM: the session may re-arm again
            self._futile_rearms = 0
            self.held = None
        self._flags_logged = 0
        self.checks.restart()
        self.tracker.restart()
        self.steps_check.restart()
        self._last_command = None

    def _device_reset(self, s: State) -> None:
        """The device booted again (spec 7.4): forget its old counts, clock and commands."""
        self.counters['device_resets'] += 1
        self.reset = (f'the device reset (STATE seq {s.seq}, faults '
                      f'{flag_names(s.faults, Fault)}): it is disarmed and unconfigured')
        self.streaming = False
        self.events.append((logging.WARNING, f'{self.reset}; the loop stops, the bridge runs '
                                             f'spec 7.1 again'))
        for unwrapper in (self._cart, self._pendulum, self._steps):
            unwrapper.reset()
        self.clock.reset()
        self._samples.clear()
        self._sent.clear()
        self._requests.clear()
        self._arming = None
        self._last_command = None
        self.stopped = None
        self._device_rx_errors = self._device_dropped = None
        self.checks.restart()
        self.tracker.restart()
        self.direction.restart()
        self.steps_check.restart()

    def _on_state(self, rx_ns: int, s: State) -> Sample | None:
        """A STATE: the clock, the counters, mode and faults, latency, the sample."""
        previous = self.state
        # A reset within its first frames may not jump back far enough for the link to
        # see it; its STATE still says POWER_ON and no CONFIG.
        forgot = previous is not None and bool(previous.status & _CONFIGURED) and \
            not s.status & _CONFIGURED
        if self._restarted or forgot:
            self._restarted = False
            if s.faults & Fault.POWER_ON:
                self._device_reset(s)
                previous = None
            elif forgot:
                self._fail(f'the device lost its CONFIG without a reset (STATE seq {s.seq}, '
                           f'faults {flag_names(s.faults, Fault)}): configure it again')
            else:
                self._fail(f'the device sequence started again at STATE seq {s.seq} without '
                           f'POWER_ON: not a reset (spec 7.4), the stream cannot be trusted')
        self.state, self.state_rx_ns = s, rx_ns
        self.counters['states'] += 1
        self.clock.add_device_to_host(s.t_us, rx_ns)
        cart = self._cart.update(s.cart_counts)
        pendulum = self._pendulum.update(s.pendulum_counts)
        steps = self._steps.update(s.steps_total)
        self._count_device(s)
        if previous is not None:
            self._mode_change(previous, s)
        if s.command_seq in self._sent:
            state_t_us, tx_ns = self._sent.pop(s.command_seq)
            self.latency.add(diff_u32(s.command_rx_us, state_t_us))
            self.clock.add_host_to_device(tx_ns, s.command_rx_us)
            self.counters['commands_applied'] += 1
            self._applied_since_arm += 1
            self._futile_rearms = 0
        if not s.status & _OUTPUTS_ENABLED:
            self.direction.restart()
            self.steps_check.restart()
        # Device time -> the link's monotonic clock -> the wall clock the loop stamps on;
        # never later than the frame's arrival, always after the previous sample.
        wall = time.time_ns() - time.monotonic_ns()
        stamp = min(self.clock.to_host_ns(s.t_us), rx_ns) + wall
        stamp = max(stamp, self._last_stamp_ns + 1)
        self._last_stamp_ns = stamp
        self._samples.append(_Latched(stamp, s.seq, s.t_us, steps))
        if not self.streaming:
            return None
        return Sample(stamp, cart, pendulum)

    def _count_device(self, s: State) -> None:
        if self._device_rx_errors is not None and self._device_dropped is not None:
            self.counters['rx_errors'] += (s.rx_errors - self._device_rx_errors) & 0xFFFF
            self.counters['commands_dropped'] += (s.commands_dropped -
                                                  self._device_dropped) & 0xFFFF
        self._device_rx_errors, self._device_dropped = s.rx_errors, s.commands_dropped
        status = s.status
        if status & 0x07C0:  # any of LOOP_FLAGS
            for flag in LOOP_FLAGS:
                if status & flag and flag.name:
                    self.flag_counts[flag.name] += 1
                    if not self._flags_logged & flag:
                        self._flags_logged |= flag
                        self.events.append((
                            logging.INFO if flag == Status.LATE_TICK else logging.WARNING,
                            f'STATE seq {s.seq} shows {flag.name}: '
                            f'{LOOP_FLAG_MEANINGS[flag.name]} (counted; logged once per '
                            f'ARM)'))

    def _mode_change(self, previous: State, s: State) -> None:
        new = s.faults & ~previous.faults
        if not new and s.mode == previous.mode:
            return
        if new & Fault.DRIVER_FAULT:
            self._fail('the stepper driver reports a fault: the device disabled the outputs')
        if new & Fault.END_STOP:
            side = 'positive' if s.status & Status.END_STOP_POS else 'negative'
            self._fail(f'the cart reached the {side} end stop: the device stopped it '
                       f'(rig.end_stop_mode = {self.config.rig.end_stop_mode})')
        if new & Fault.COMMAND_TIMEOUT:
            self._timed_out(s)
        if previous.mode != s.mode:
            self.events.append((logging.INFO, f'device mode {DeviceMode(s.mode).name}'))

    def _timed_out(self, s: State) -> None:
        """The device's command timeout: after an ARM (idle) or after commands flowed."""
        timeout = self.config.rig.command_timeout_s
        if self._applied_since_arm == 0:
            self.counters['idle_timeouts'] += 1
            if self._rearmed:
                self._futile_rearms += 1
            if self._futile_rearms >= FUTILE_REARMS and self.held is None:
                self.held = (f'{self._futile_rearms} re-ARMs in a row saw no command arrive '
                             f'within rig.command_timeout_s = {timeout:g} s: the loop '
                             f'cannot answer a fresh STATE in time (a busy host?); not '
                             f'arming again until the operator does (deactivate, activate)')
                self.events.append((logging.ERROR, self.held))
            elif self.held is None:
                self.events.append((logging.INFO, 'no command within rig.command_timeout_s of '
                                                  'the ARM: the device disarmed itself; the '
                                                  'first stepper command arms it again'))
            return
        self.counters['device_timeouts'] += 1
        self._stopped_ns = self.link.clock_ns()
        self.stopped = (f'the stepper commands stopped for rig.command_timeout_s = '
                        f'{timeout:g} s: the device ramps the cart to rest from '
                        f'{abs(s.rate_millisteps_s) / 1e3:.0f} steps/s')
        self.events.append((logging.WARNING, self.stopped))

    def _fail(self, reason: str) -> None:
        if self.failure is None:
            self.failure = reason
            self.streaming = False

    # -- commands and positions ----------------------------------------------------

    def _latched(self, stamp_ns: int) -> _Latched | None:
        for entry in reversed(self._samples):
            if entry.stamp_ns == stamp_ns:
                return entry
            if entry.stamp_ns < stamp_ns:
                return None
        return None

    def command(self, stamp_ns: int, rate_hz: float, total_microsteps: int) -> str | None:
        """One COMMAND for the stepper command of sample ``stamp_ns``; None or why not."""
        if not self.streaming:
            return 'the bridge is not active'
        if stamp_ns == self._last_command_stamp_ns:
            self.counters['commands_duplicate'] += 1  # a resent sample's command
            return None
        # A command answers the sample it was computed from; one that names no recent
        # sample (the stepper driver's own stop ramp) answers the newest.
        sample = self._latched(stamp_ns) or (self._samples[-1] if self._samples else None)
        if sample is None:
            return 'no sample has come from the device yet'
        if self._expired(sample):  # the device would refuse it as COMMAND_STALE (7.3)
            self.counters['commands_expired'] += 1
            return None
        armed = self._device_armed()
        if not armed:  # a new ARM starts a new reference for the totals
            self.checks.restart()
            self.tracker.restart()
            self._last_command = None
        last = self._last_command
        ticks = diff_u32(sample.t_us, last.t_us) // TICK_US if last is not None else 1
        try:
            self.checks.check(rate_hz, total_microsteps, ticks)
        except MessageError as err:
            self.counters['commands_refused'] += 1
            return str(err)
        if not armed:
            refusal = self._rearm(round(rate_hz * 1000.0))
            if refusal is not None:
                self.counters['commands_not_armed'] += 1
                return refusal
        state = self.state
        assert state is not None
        rate = round(1000.0 * self.tracker.rate_hz(
            rate_hz, total_microsteps, diff_u32(state.t_us, sample.t_us) // TICK_US,
            self._steps.value, state.rate_millisteps_s))
        if self.tracker.rereferenced != self._rereferenced:
            self._rereferenced = self.tracker.rereferenced
            self.events.append((logging.INFO, f"the device ran {self.tracker.error_steps:+.0f} "
                                              f"steps from the stepper driver's totals (a host "
                                              f'stall while it held a rate): the totals are '
                                              f'followed from here; no step was lost'))
        timeout_us = self.limits.command_timeout_us
        try:
            sent = self.link.send(Command(0, rate, wrap_u32(sample.t_us + timeout_us),
                                          sample.seq))
        except LinkError as err:
            self._fail(f'the device on {self.config.rig.port} is lost: {err}')
            return self.failure
        self._sent[sent.seq] = (sample.t_us, sent.host_tx_ns)
        self._sent.pop(wrap_u32(sent.seq - COMMANDS_KEPT), None)
        self._last_command = sample
        self._last_command_stamp_ns = stamp_ns
        self.counters['commands_sent'] += 1
        return None

    def _expired(self, sample: _Latched) -> bool:
        """Whether a COMMAND answering ``sample`` would arrive after its expiry."""
        state = self.state
        assert state is not None
        age_us = diff_u32(state.t_us, sample.t_us) + \
            (self.link.clock_ns() - self.state_rx_ns) // 1000
        return age_us >= self.limits.command_timeout_us

    @property
    def following(self) -> bool:
        """Whether the device follows the loop's commands now (``device/armed``).

        Streaming, without a failure, and neither stopped on its own nor held.
        """
        return self.streaming and self.failure is None and self.stopped is None and \
            self.held is None

    def _device_armed(self) -> bool:
        state = self.state
        return self._arming is not None or (state is not None and state.mode == _ARMED)

    def _rearm(self, rate_millisteps_s: int) -> str | None:
        """Send ARM before the command when the device may be armed again; else why not."""
        state, now = self.state, self.link.clock_ns()
        assert state is not None
        # Idle: no command was applied since the last ARM, so the loop is only starting.
        idle = self._applied_since_arm == 0
        if self.held is not None:
            return f'the device is not armed: {self.held}'
        if not (self.config.rig.rearm or idle):
            return 'the device stopped on its command timeout and rig.rearm = false'
        problem = arm_problem(state)
        if problem is None and now - self.state_rx_ns > FRESH_S * 1e9:
            problem = f'the newest STATE is {(now - self.state_rx_ns) * 1e-6:.1f} ms old'
        if problem is None and self.stopped is not None and \
                now - self._stopped_ns < TELL_S * 1e9:
            problem = (f'the device stopped the cart {(now - self._stopped_ns) * 1e-6:.0f} ms '
                       f'ago; the loop is told first (device/armed false)')
        if problem is None and now < self._arm_after_ns:
            problem = 'the device refused the last ARM less than 0.1 s ago'
        if problem is None and not idle and abs(rate_millisteps_s) > self._accel_per_tick:
            problem = (f'the device stopped the cart on its own; the loop asks for '
                       f'{abs(rate_millisteps_s) / 1e3:.0f} steps/s, and the device is armed '
                       f'again only from rest')
        if problem is not None:
            return f'the device is not armed: {problem}'
        self._arming = self._send(Arm(0, state.t_us))
        self._arming_since_ns = now
        return None

    def position_sample(self, stamp_ns: int, position_m: float) -> str | None:
        """A calibrated cart position of sample ``stamp_ns``; the direction check's verdict."""
        sample = self._latched(stamp_ns)
        if sample is None or not self.streaming:
            return None
        lost = self.steps_check.sample(position_m, sample.steps)
        if lost is not None:
            self.counters['lost_steps'] += 1
            self.events.append((logging.WARNING, lost))
        reason = self.direction.sample(position_m, sample.steps)
        if reason is not None:
            self._fail(reason)
        return reason

    # -- diagnostics ---------------------------------------------------------------

    def _drops(self) -> dict[str, int]:
        return {f'dropped_{k}': v for k, v in self.link.counters().dropped().items()
                if k != 'gap'}

    def grown(self) -> list[str]:
        """The warning counters that grew since the last call."""
        current = {**self.counters, **self.flag_counts, **self._drops()}
        grown = [k for k in WARN_COUNTERS if current[k] > self._reported.get(k, 0)]
        self._reported = {k: current[k] for k in WARN_COUNTERS}
        return grown

    def hardware_id(self) -> str:
        """The device's identity: firmware name and version, protocol version."""
        identity = self.identity
        if identity is None:
            return 'none'
        return (f'{identity.firmware_id} {firmware_text(identity)}, protocol '
                f'{self.config.rig.protocol_version}, {self.config.rig.port}')

    def values(self) -> list[tuple[str, Any]]:
        """Key-value pairs for /diagnostics (starts a new latency window)."""
        link = self.link.counters()
        state = self.state
        estimate = self.clock.estimate() if self.clock.ready else None
        out: list[tuple[str, Any]] = [
            ('port', self.config.rig.port),
            ('device_mode', DeviceMode(state.mode).name if state else 'n/a'),
            ('device_faults', flag_names(state.faults, Fault) if state else 'n/a'),
            ('device_status', flag_names(state.status, Status) if state else 'n/a'),
            ('frames_rx', link.frames_rx), ('frames_tx', link.frames_tx),
            # A too-long frame is a framing error of its own kind (spec 2).
            ('crc_errors', link.crc_errors),
            ('framing_errors', link.framing_errors + link.overlong),
            *((f'dropped_{k}', v) for k, v in link.dropped().items() if k != 'gap'),
            ('frames_tx_dropped', link.tx_dropped),
            ('seq_gaps', link.seq_gaps), ('frames_lost', link.frames_lost),
            ('seq_restarts', link.seq_restarts),
            *self.counters.items(), *self.flag_counts.items(),
            ('direction_checks_passed', self.direction.windows),
            ('steps_error_mm', self.steps_check.error_m * 1e3),
            ('position_error_steps', self.tracker.error_steps),
            ('position_rereferenced', self.tracker.rereferenced),
            *self.latency.values()]
        if estimate is not None:
            out += [('clock_drift_ppm', estimate.drift_ppm),
                    ('clock_uncertainty_us', estimate.uncertainty_ns * 1e-3)]
        return out


def bridge_status(session: RigSession | None, lifecycle: str, device_error: str | None,
                  after_reset: str | None) -> tuple[Health, str, list[tuple[str, Any]]]:
    """The bridge's health: level, message, values.

    ERROR after a device error or while the device does not follow the loop
    (:attr:`RigSession.stopped`, :attr:`RigSession.held`); WARN when limits acted or
    commands were refused since the last report (:meth:`RigSession.grown`).
    """
    values: list[tuple[str, Any]] = [('lifecycle_state', lifecycle),
                                     *(session.values() if session is not None else ())]
    if device_error is not None:
        return Health.ERROR, device_error, values
    if session is None:
        return Health.OK, 'unconfigured: no device', values
    if lifecycle != 'active':
        return (Health.WARN, f'inactive: {after_reset}', values) if after_reset \
            else (Health.OK, 'inactive: connected, the device disarmed', values)
    stopped = session.held or session.stopped
    if stopped is not None:
        return Health.ERROR, f'active, the device does not follow the loop: {stopped}', values
    mode = dict(values).get('device_mode', 'n/a')
    grown = session.grown()
    if grown:
        return Health.WARN, f'active, device {mode}; since the last report: ' \
                            f'{", ".join(grown)}', values
    return Health.OK, f'active, device {mode}', values


def arm_problem(state: State) -> str | None:
    """Why a STATE does not allow an ARM (spec 7.2), or None."""
    if state.mode != DeviceMode.DISARMED:
        return f'the device is {DeviceMode(state.mode).name}, not DISARMED'
    if not state.status & Status.CONFIGURED:
        return 'the device is not configured'
    if state.status & STOPPED_STATUS:
        return f'the device reports {flag_names(state.status & STOPPED_STATUS, Status)}'
    return None
