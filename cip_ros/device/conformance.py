"""The device conformance kit: docs/device_protocol.md checked against a device, ROS-free.

``rig_check`` (cip_ros.tools.rig_check) runs :func:`run_checks` against a lab's own
device on its serial port before any pendulum is attached. A :class:`Probe` is the host:
a :class:`~cip_ros.device.link.SerialLink` whose reader thread keeps every STATE and
reply and, while a check wants it, answers each STATE with a COMMAND at once, as the
bridge does. The checks walk the specification: framing, header and sequence of every
device frame, IDENTITY, CONFIG accepted and refused, the 1 kHz stream and its clock, ARM
refused and accepted, COMMAND timing and expiry, the command timeout and its ramp,
DISARM, the receive-error counters against frames broken on purpose, request retries, a
host that goes silent, and (with an operator) the end stops and the driver fault.

Each check yields one :class:`Check`: PASS or FAIL with the section and what was seen,
or SKIP with the reason. The outputs are enabled only by the checks that need them,
and only with a :class:`Plan` that gives the cart travel they may use (positive steps,
then back to where the cart started); without it those checks are skipped. Judgements
that need timing use the device's own clock (``t_us``, ``rx_us``, ``command_rx_us``);
waits on the host's clock only bound a check that is already failing.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
from dataclasses import dataclass
import math
import statistics
import threading
import time
from typing import Any, NamedTuple, Protocol

from cobs import cobs  # type: ignore[import-untyped]

from cip_ros.core.config import Config
from cip_ros.device.checks import firmware_text, resolution_mismatches
from cip_ros.device.codec import crc16, encode, encode_payload, frame_payload
from cip_ros.device.errors import LinkError
from cip_ros.device.link import LinkCounters, LinkEvent, SerialLink
from cip_ros.device.protocol import (
    Ack,
    Arm,
    ARM_MAX_AGE_US,
    Command,
    Configure,
    DeviceMode,
    diff_u32,
    Disarm,
    Fault,
    field_offsets,
    Identify,
    Identity,
    MAX_ENCODED_BYTES,
    Message,
    MessageType,
    Nak,
    NakReason,
    payload_bytes,
    Ping,
    PROTOCOL_VERSION,
    State,
    Status,
    TICK_US,
    wrap_i32,
    wrap_u32,
)
from cip_ros.device.sequence import Unwrapper

PASS, FAIL, SKIP = 'PASS', 'FAIL', 'SKIP'
REPLY_S = 0.1
"""A request unanswered for this long is sent again with a new seq (spec 7.3)."""
CHECK_TIMEOUT_US = 100_000
"""The command timeout the kit configures (within the device's range): long enough that
a host thread paused by its machine does not stop a motion check."""
SPEED_M_S = 0.05
"""The fastest the motion checks move the cart (m/s)."""
TRAVEL_PER_SPEED_S = 0.3
"""Distance budget of a motion check per m/s of speed (s): the speed is at most the
travel given over this, so that an excursion and its stop fit in half the travel."""
CLOCK_BLOCK_US = 100_000
"""Device time per block of the clock check's lower envelope (us)."""
MAX_DRIFT_PPM = 20_000.0
"""The device clock against the host's, at most (spec 8: beyond any crystal or RC)."""
LOST_STEPS_SHARE = 0.05
"""The cart counts may differ by this share of the steps' travel (a belt's give)."""
MAX_LATENCY_US = TICK_US
"""The median sample -> COMMAND arrival must be within a tick (spec 7.6)."""
PINGS = 20
"""Requests of the reply check, each answered within REPLY_S."""
SILENT_S = 0.3
"""How long the host goes silent (s), more than the kit's command timeout."""
SETTLE_US = 20 * TICK_US
"""Device time after which a frame sent has had its effect in the STATEs the host reads
(the transfer both ways and a late host thread, within the kit's command timeout)."""


class Check(NamedTuple):
    """One line of the report."""

    section: str
    title: str
    verdict: str
    """PASS, FAIL or SKIP."""
    seen: str

    def line(self) -> str:
        """``PASS  6.5   title: seen``."""
        return f'{self.verdict}  {self.section:<5} {self.title}: {self.seen}'


class Operator(Protocol):
    """Who answers the kit's questions and does what it asks (a person, or a test)."""

    def confirm(self, question: str) -> bool:
        """Yes or no to ``question``."""

    def tell(self, instruction: str) -> None:
        """Ask for an action on the rig (press a switch); the kit then watches for it."""


@dataclass(frozen=True)
class Plan:
    """What the kit may do and what it compares with."""

    expected: Config
    """Resolutions IDENTITY must report (``encoder.*``, ``stepper.microsteps_per_m``) and
    the host's limits for CONFIG (``stepper.*``)."""
    travel_m: float | None = None
    """Cart travel the motion checks may use; None: the outputs stay off."""
    interactive: bool = False
    """Ask the operator to press the end stops and trigger the driver fault."""
    operator_wait_s: float = 30.0
    """How long each operator action is waited for (s)."""


class CheckError(Exception):
    """A check's FAIL, with what was seen."""


class SkipError(Exception):
    """A check that cannot run here, with the reason."""


class DeviceLostError(Exception):
    """The port failed: the run ends."""


class Probe:
    """The host end: the link, every STATE and reply kept, COMMANDs from the reader thread.

    ``answer`` is called in the reader thread for each STATE while set; a rate it returns
    (millisteps/s) is sent at once as the COMMAND answering that STATE.
    """

    def __init__(self, port: str, *,
                 open_serial: Callable[[str, int, float, float], Any] | None = None) -> None:
        self.port = port
        self._open_serial = open_serial
        self.cond = threading.Condition()
        self.states: list[tuple[int, int, State]] = []
        """(link generation, host rx ns, STATE)."""
        self.replies: list[Message] = []
        self.events: list[LinkEvent] = []
        self.answer: Callable[[State], int | None] | None = None
        self.validity_us = CHECK_TIMEOUT_US
        self.commands: dict[int, tuple[int, int, int]] = {}
        """COMMAND seq -> (state seq, state t_us, expires_us)."""
        self.generation = 0
        self._closed: list[LinkCounters] = []
        self.link = self._new_link()

    def _new_link(self) -> SerialLink:
        return SerialLink(self.port, on_item=self._on_item, stale_after_ms=0.0,
                          open_serial=self._open_serial)

    def open(self) -> None:
        """Open the port (LinkError if it cannot be)."""
        self.link.open()

    def close(self) -> None:
        """Close the port (its counters are kept)."""
        if self.link.is_open:
            self._closed.append(self.link.counters())
        self.link.close()

    def reopen(self) -> None:
        """Open the port again after :meth:`close`, as a new host would (spec 7.1)."""
        self.close()
        self.generation += 1
        with self.cond:  # the new link numbers its frames from 0 again (spec 3)
            self.replies.clear()
            self.commands.clear()
        self.link = self._new_link()
        self.open()

    def counters(self) -> dict[str, int]:
        """The link counters summed over every opening of the port."""
        total: dict[str, int] = {}
        for c in (*self._closed, self.link.counters()):
            for name, value in c._asdict().items():
                total[name] = total.get(name, 0) + value
        return total

    def drops(self) -> dict[str, int]:
        """Frames the host dropped, by reason, over every opening of the port."""
        total: dict[str, int] = {}
        for c in (*self._closed, self.link.counters()):
            for name, value in c.dropped().items():
                total[name] = total.get(name, 0) + value
        return total

    def _on_item(self, rx_ns: int, item: Message | LinkEvent) -> None:
        if isinstance(item, State):
            answer = self.answer
            rate = answer(item) if answer is not None else None
            if rate is not None:
                with contextlib.suppress(LinkError):
                    self.command(item, rate)
        with self.cond:
            if isinstance(item, State):
                self.states.append((self.generation, rx_ns, item))
            elif isinstance(item, LinkEvent):
                self.events.append(item)
            else:
                self.replies.append(item)
            self.cond.notify_all()

    def lost(self) -> str | None:
        """Why the port failed, or None."""
        return self.link.lost_reason

    def command(self, state: State, rate: int, expires_us: int | None = None) -> int:
        """A COMMAND answering ``state``; its seq."""
        expires = wrap_u32(state.t_us + self.validity_us) if expires_us is None else expires_us
        seq = self.link.next_seq()
        self.commands[seq] = (state.seq, state.t_us, expires)
        return self.link.send(Command(0, rate, expires, state.seq)).seq

    def send(self, message: Message) -> int:
        """Send a frame with the link's next seq; its seq (DeviceLostError if the port failed)."""
        try:
            return self.link.send(message).seq
        except LinkError as err:
            raise DeviceLostError(str(err)) from err

    def send_raw(self, data: bytes) -> None:
        """Write bytes as they are (DeviceLostError if the port failed)."""
        try:
            self.link.send_raw(data)
        except LinkError as err:
            raise DeviceLostError(str(err)) from err

    def replies_to(self, seq: int) -> list[Message]:
        """Every reply naming request ``seq`` so far."""
        with self.cond:
            return [r for r in self.replies if getattr(r, 'request_seq', None) == seq]

    def wait_reply(self, seq: int, timeout_s: float = REPLY_S) -> Message | None:
        """The first reply naming request ``seq``, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for r in self.replies:
                    if getattr(r, 'request_seq', None) == seq:
                        return r
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None
                self.cond.wait(left)

    def request(self, message: Message, what: str, tries: int = 5) -> Message:
        """Send a request, again with a new seq after REPLY_S (7.3); its first reply."""
        sent: list[int] = []
        for _ in range(tries):
            sent.append(self.send(message))
            deadline = time.monotonic() + REPLY_S
            while time.monotonic() < deadline:
                for seq in sent:
                    reply = self.wait_reply(seq, 0.0)
                    if reply is not None:
                        return reply
                self._check_lost()
                with self.cond:
                    self.cond.wait(0.005)
        raise CheckError(f'no answer to {what} in {tries} tries of {REPLY_S * 1e3:g} ms')

    def _check_lost(self) -> None:
        if self.lost() is not None:
            raise DeviceLostError(self.lost() or '')

    def index(self) -> int:
        """How many STATEs have come so far."""
        with self.cond:
            return len(self.states)

    def newest(self) -> State:
        """The newest STATE (waits for the first)."""
        with self.cond:
            if self.states:
                return self.states[-1][2]
        return self.fresh()

    def fresh(self) -> State:
        """The next STATE to arrive."""
        return self.wait_state(lambda s: True, 1.0)

    def wait_state(self, check: Callable[[State], object], timeout_s: float,
                   after: int | None = None, what: str = 'such a STATE') -> State:
        """The first STATE from index ``after`` (default: the next) that passes ``check``."""
        start = self.index() if after is None else after
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for _, _, s in self.states[start:]:
                    if check(s):
                        return s
                start = max(start, len(self.states))
                left = deadline - time.monotonic()
                if self.lost() is not None:
                    raise DeviceLostError(self.lost() or '')
                if left <= 0.0:
                    last = self.states[-1][2] if self.states else None
                    raise CheckError(f'no {what} within {timeout_s:g} s (last STATE: '
                                      f'{_state_text(last)})')
                self.cond.wait(min(left, 0.05))

    def states_since(self, index: int) -> list[State]:
        """The STATEs from ``index`` on."""
        with self.cond:
            return [s for _, _, s in self.states[index:]]


def _state_text(s: State | None) -> str:
    if s is None:
        return 'none'
    return (f'seq {s.seq}, t_us {s.t_us}, {DeviceMode(s.mode).name if s.mode <= 3 else s.mode}'
            f', rate {s.rate_millisteps_s}, status {_flags(s.status, Status)}, faults '
            f'{_flags(s.faults, Fault)}')


def _flags(value: int, kind: type[Status] | type[Fault]) -> str:
    names = [f.name for f in kind if value & f and f.name]
    return '|'.join(names) if names else 'none'


def _nak_text(reply: Message | None) -> str:
    if reply is None:
        return 'no answer'
    if isinstance(reply, Nak):
        try:
            reason = NakReason(reply.reason).name
        except ValueError:
            reason = f'reason {reply.reason}'
        return (f'NAK {reason} (field_offset {reply.field_offset}, detail '
                f'{reply.detail})')
    if isinstance(reply, Ack):
        return f'ACK of type 0x{reply.request_type:02X}'
    return type(reply).__name__


class Kit:
    """The checks, run in the order of the specification (see the module docstring)."""

    def __init__(self, probe: Probe, plan: Plan, operator: Operator) -> None:
        self.probe = probe
        self.plan = plan
        self.operator = operator
        self.results: list[Check] = []
        self.identity: Identity | None = None
        self.limits: Configure | None = None
        self.start_steps: int | None = None
        self.rate = 0
        """The motion checks' step rate (millisteps/s), from the travel and IDENTITY."""
        self.broken_sent = 0
        """Frames this host broke on purpose that the device must count in rx_errors."""
        self.first: State | None = None
        self.moving: list[State] = []
        """The STATEs of the COMMAND timing check, for 6.3 and 7.6."""

    # -- running ---------------------------------------------------------------------

    def check(self, section: str, title: str, body: Callable[[], str]) -> bool:
        """Run one check; its line in :attr:`results`; whether it passed."""
        try:
            verdict, seen = PASS, body()
        except CheckError as err:
            verdict, seen = FAIL, str(err)
        except SkipError as err:
            verdict, seen = SKIP, str(err)
        self.results.append(Check(section, title, verdict, seen))
        return verdict == PASS

    def skip(self, section: str, title: str, why: str) -> None:
        """A check that is not run."""
        self.results.append(Check(section, title, SKIP, why))

    @property
    def outputs(self) -> bool:
        """The plan lets the checks enable the outputs and move the cart."""
        return self.plan.travel_m is not None

    def need_outputs(self) -> None:
        """SkipError unless the outputs may be enabled."""
        if not self.outputs:
            raise SkipError('needs the outputs enabled and cart travel (--travel-mm)')

    def run(self) -> list[Check]:
        """Every check; the report sorted by section. Long because it is the list."""
        steps: list[tuple[str, str, Callable[[], str], bool]] = [
            ('5.1', 'the device at rest, disarmed, before any host acted', self.at_rest,
             True),
            ('4', 'IDENTITY answers IDENTIFY with fields in range', self.identify, True),
            ('6.6', 'ARM refused before any CONFIG (NOT_CONFIGURED)', self.arm_unconfigured,
             False),
            ('6.6', 'CONFIG out of range refused (BAD_VALUE, field and limit)',
             self.config_refused, False),
            ('6.6', 'CONFIG in range accepted, CONFIGURED in the next STATE',
             self.config_accepted, True),
            ('6.6', 'ARM refused on a stale or future STATE (STALE_STATE)', self.arm_stale,
             False),
            ('6.5', 'an ARM without COMMANDs times out (COMMAND_TIMEOUT)', self.idle_timeout,
             False),
            ('7.2', 'ARM on a fresh STATE, the first COMMAND at once', self.arm_fresh, False),
            ('6.4', 'an expired COMMAND is dropped with COMMAND_STALE', self.command_stale,
             False),
            ('6.4', 'a duplicated COMMAND is dropped', self.command_duplicate, False),
            ('6.4', 'a COMMAND takes effect at the next tick', self.command_timing, False),
            ('6.3', 'steps follow the rate, the cart encoder follows the steps',
             self.steps_follow, False),
            ('7.6', 'sample -> COMMAND arrival within a tick (device clock)', self.latency,
             False),
            ('6.5', 'the command timeout ramps to rest, COMMAND_TIMEOUT latched',
             self.timeout_ramp, False),
            ('6.6', 'DISARM ramps to rest; ACKed in every mode', self.disarm, False),
            ('6.8', 'frames broken at steps 1-3 are dropped and counted in rx_errors',
             self.rx_errors, False),
            ('6.8', 'frames refused after the CRC are NAKed with the reason',
             self.refused_frames, False),
            ('6.4', 'a COMMAND while DISARMED is counted in commands_dropped',
             self.dropped_disarmed, False),
            ('7.3', 'each request answered once; a retry with a new seq', self.requests,
             False),
            ('7.5', 'a host that goes silent', self.silent_host, False),
            ('5.2', 'the end-stop switches (the operator presses them)', self.end_stops,
             False),
            ('6.1', 'the driver fault (the operator triggers it)', self.driver_fault, False)]
        for n, (section, title, body, needed) in enumerate(steps):
            try:
                passed = self.check(section, title, body)
            except DeviceLostError as err:
                self.results.append(Check(section, title, FAIL, f'the device was lost: {err}'))
                for later in steps[n + 1:]:
                    self.skip(later[0], later[1], 'the device was lost')
                break
            if needed and not passed:
                for later in steps[n + 1:]:
                    self.skip(later[0], later[1], f'needs {section} "{title}" to pass')
                break
        self.probe.answer = None
        self.whole_run()
        return sorted(self.results, key=lambda c: tuple(int(p) for p in c.section.split('.')))

    # -- 5, 4, 6.6: the device as found, IDENTITY, CONFIG -----------------------------

    def at_rest(self) -> str:
        """5.1, 5.2: the first STATE: DISARMED, outputs off, no switch, no driver fault."""
        probe = self.probe
        try:
            first = probe.wait_state(lambda s: True, 1.0, after=0, what='STATE')
        except CheckError:
            version = [e.detail for e in probe.events if e.kind == 'version']
            if version:
                raise CheckError(f'no STATE of protocol version {PROTOCOL_VERSION}: '
                                  f'{version[0]} (7.1: stop and say which)') from None
            raise
        time.sleep(0.3)  # a stream to judge (6.2, 8 are judged over the whole run)
        self.first = first
        problems = []
        if first.mode != DeviceMode.DISARMED:
            problems.append(f'mode {DeviceMode(first.mode).name}')
        active = first.status & (Status.OUTPUTS_ENABLED | Status.END_STOP_NEG |
                                 Status.END_STOP_POS | Status.DRIVER_FAULT)
        if active:
            problems.append(f'status {_flags(active, Status)}')
        if problems:
            raise CheckError(f'{", ".join(problems)} in the first STATE (seq {first.seq}): '
                              f'the checks need a disarmed, fault-free device with both '
                              f'switches released')
        return (f'DISARMED, faults {_flags(first.faults, Fault)}, '
                f'{"configured" if first.status & Status.CONFIGURED else "not configured"}')

    def identify(self) -> str:
        """4: IDENTITY names its IDENTIFY; tick, resolutions and limits in range."""
        reply = self.probe.request(Identify(0), 'IDENTIFY')
        if not isinstance(reply, Identity):
            raise CheckError(f'IDENTIFY answered with {_nak_text(reply)}')
        self.identity = i = reply
        problems = identity_problems(i, self.plan.expected)
        text = (f'{i.firmware_id!r} {firmware_text(i)}, tick {i.tick_us} us, '
                f'{i.cart_counts_per_m} counts/m, {i.pendulum_counts_per_rev} counts/rev, '
                f'{i.steps_per_m} steps/m')
        if problems:
            raise CheckError(f'{text}: {"; ".join(problems)}')
        self.limits = kit_limits(i, self.plan.expected)
        if self.plan.travel_m is not None:
            speed = min(SPEED_M_S, self.plan.travel_m / TRAVEL_PER_SPEED_S)
            self.rate = max(1, round(speed * i.steps_per_m * 1000.0))
        return (f'{text}, rate <= {i.max_rate_millisteps_s} mstep/s, accel <= '
                f'{i.max_accel_steps_s2} steps/s^2, timeout {i.min_command_timeout_us} to '
                f'{i.max_command_timeout_us} us, end-stop modes {i.end_stop_modes:#x}')

    def arm_unconfigured(self) -> str:
        """6.6: an ARM before any CONFIG is NAKed NOT_CONFIGURED."""
        first = self.first
        assert first is not None
        if first.status & Status.CONFIGURED:
            raise SkipError('the device was configured by an earlier host (CONFIG holds until '
                          'it resets)')
        reply = self.probe.request(Arm(0, self.probe.fresh().t_us), 'ARM')
        if not (isinstance(reply, Nak) and reply.reason == NakReason.NOT_CONFIGURED):
            self.stop_outputs()
            raise CheckError(f'ARM before CONFIG answered with {_nak_text(reply)}, not NAK '
                              f'NOT_CONFIGURED')
        return 'NAK NOT_CONFIGURED'

    def config_refused(self) -> str:
        """6.6: each field out of range is named by NAK BAD_VALUE with its limit."""
        i, limits = self.identity, self.limits
        assert i is not None and limits is not None
        offsets = field_offsets(MessageType.CONFIG)
        cases = config_cases(i, limits)
        wrong = []
        for name, value, limit in cases:
            bad = limits._replace(**{name: value})
            reply = self.probe.request(bad, f'CONFIG with {name} = {value}')
            if not (isinstance(reply, Nak) and reply.reason == NakReason.BAD_VALUE and
                    reply.field_offset == offsets[name] and reply.detail == limit):
                wrong.append(f'{name} = {value}: {_nak_text(reply)}, not NAK BAD_VALUE at '
                             f'offset {offsets[name]} with detail {limit}')
        both = limits._replace(max_rate_millisteps_s=0, command_timeout_us=0)
        reply = self.probe.request(both, 'CONFIG with two fields out of range')
        if not (isinstance(reply, Nak) and reply.field_offset == offsets['max_rate_millisteps_s']):
            wrong.append(f'two fields out of range: {_nak_text(reply)}, not the first in '
                         f'payload order (offset 6)')
        state = self.probe.fresh()
        first = self.first
        assert first is not None
        if state.status & Status.CONFIGURED and not first.status & Status.CONFIGURED:
            wrong.append('a refused CONFIG left the device CONFIGURED')
        if wrong:
            raise CheckError('; '.join(wrong))
        return f'{len(cases) + 1} CONFIGs, each NAK BAD_VALUE naming the field and its limit'

    def config_accepted(self) -> str:
        """6.6: the kit's CONFIG is ACKed and the next STATE is CONFIGURED."""
        limits = self.limits
        assert limits is not None
        before = self.probe.newest()
        reply = self.probe.request(limits, 'CONFIG')
        if not (isinstance(reply, Ack) and reply.request_type == MessageType.CONFIG):
            raise CheckError(f'CONFIG {tuple(limits[1:])} answered with {_nak_text(reply)}')
        if not -TICK_US <= diff_u32(reply.rx_us, before.t_us) <= 200_000:
            raise CheckError(f"ACK rx_us {reply.rx_us} is not near the STATEs' device time "
                              f'({before.t_us})')
        state = self.probe.wait_state(lambda s: bool(s.status & Status.CONFIGURED), 0.5,
                                      what='STATE with CONFIGURED')
        return (f'ACK, CONFIGURED from STATE seq {state.seq}; limits {tuple(limits[1:])}')

    # -- 6.6, 6.5, 7.2: ARM ---------------------------------------------------------------

    def arm_stale(self) -> str:
        """6.6: ARM naming a STATE 60 ms old, or one ahead, is NAKed STALE_STATE."""
        probe = self.probe
        wrong = []
        for label, shift, low, high in (
                ('60 ms old', -60_000, ARM_MAX_AGE_US + 1, 0x7FFF_FFFF),
                ('20 ms ahead', 20_000, 0x8000_0000, 0xFFFF_FFFF)):
            newest = probe.fresh()
            reply = probe.request(Arm(0, wrap_u32(newest.t_us + shift)), f'ARM ({label})')
            if not (isinstance(reply, Nak) and reply.reason == NakReason.STALE_STATE and
                    low <= reply.detail <= high):
                self.stop_outputs()
                wrong.append(f'ARM naming a STATE {label}: {_nak_text(reply)}')
        if wrong:
            raise CheckError('; '.join(wrong) + ' (expected NAK STALE_STATE with the age)')
        state = probe.fresh()
        if state.mode != DeviceMode.DISARMED:
            raise CheckError(f'after two refused ARMs: {_state_text(state)}')
        return 'NAK STALE_STATE for a STATE 60 ms old and one 20 ms ahead, still DISARMED'

    def arm(self, then: Callable[[State], int | None] | None = None) -> Ack:
        """ARM on a fresh STATE (again after a STALE_STATE: a late host thread), answering."""
        probe = self.probe
        for _ in range(5):
            state = probe.fresh()
            seq = probe.send(Arm(0, state.t_us))
            probe.answer = then
            reply = probe.wait_reply(seq, 0.5)
            if isinstance(reply, Ack):
                return reply
            probe.answer = None
            if not (isinstance(reply, Nak) and reply.reason == NakReason.STALE_STATE):
                raise CheckError(f'ARM on a fresh STATE answered with {_nak_text(reply)}')
        raise CheckError('ARM refused as STALE_STATE five times: this host answers too late')

    def idle_timeout(self) -> str:
        """6.5: ARM and no COMMAND: DISARMED with COMMAND_TIMEOUT after the timeout."""
        self.need_outputs()
        limits = self.limits
        assert limits is not None
        index = self.probe.index()
        self.arm()
        timeout = limits.command_timeout_us
        armed = self.probe.wait_state(lambda s: s.mode == DeviceMode.ARMED, 0.5, after=index,
                                      what='ARMED STATE')
        try:
            stop = self.probe.wait_state(lambda s: s.mode != DeviceMode.ARMED,
                                         2 * timeout * 1e-6 + 0.5, what='STATE after the ARM')
        except CheckError:
            self.stop_outputs()
            raise
        late = diff_u32(stop.t_us, armed.t_us) - timeout
        if stop.mode != DeviceMode.DISARMED or not stop.faults & Fault.COMMAND_TIMEOUT:
            raise CheckError(f'no COMMAND since the ARM: {_state_text(stop)} (DISARMED, '
                             f'COMMAND_TIMEOUT expected)')
        if not 0 <= late < TICK_US:
            raise CheckError(f"disarmed {late + timeout} us after the ARM's tick; the "
                              f'timeout is {timeout} us')
        return f"DISARMED with COMMAND_TIMEOUT {late + timeout} us after the ARM's tick"

    def arm_fresh(self) -> str:
        """7.2: ARM on a fresh STATE and a COMMAND right after it, before the ACK."""
        self.need_outputs()
        probe = self.probe
        state = probe.fresh()
        arm_seq = probe.send(Arm(0, state.t_us))
        command_seq = probe.command(state, 0)
        reply = probe.wait_reply(arm_seq, 0.5)
        if isinstance(reply, Nak) and reply.reason == NakReason.STALE_STATE:
            raise SkipError('this host sent the ARM too late (STALE_STATE): run again on a '
                          'quieter machine')
        if not isinstance(reply, Ack):
            raise CheckError(f'ARM answered with {_nak_text(reply)}')
        applied = probe.wait_state(lambda s: s.command_seq == command_seq, 0.5,
                                   what=f'STATE applying COMMAND seq {command_seq}')
        probe.answer = lambda s: 0
        if applied.mode != DeviceMode.ARMED or applied.faults or \
                not applied.status & Status.OUTPUTS_ENABLED:
            raise CheckError(f'after the ARM and its COMMAND: {_state_text(applied)} (ARMED, '
                              f'outputs on, faults cleared expected)')
        return (f'ACK; the COMMAND sent right after the ARM applied at STATE seq '
                f'{applied.seq}, ARMED, faults cleared')

    def ensure_armed(self) -> None:
        """ARMED at rate 0 and answering each STATE with a COMMAND."""
        newest = self.probe.newest()
        if newest.mode != DeviceMode.ARMED:
            self.arm(lambda s: 0)
        self.probe.answer = lambda s: 0
        self.probe.wait_state(lambda s: s.mode == DeviceMode.ARMED, 0.5)

    def stop_outputs(self) -> None:
        """DISARM and wait for the outputs off (the kit leaves the device as it found it)."""
        probe = self.probe
        probe.answer = None
        with contextlib.suppress(CheckError):
            probe.request(Disarm(0), 'DISARM')
            probe.wait_state(lambda s: not s.status & Status.OUTPUTS_ENABLED, 1.0)

    # -- 6.4: COMMAND -------------------------------------------------------------------

    def pause(self) -> State:
        """Stop answering; the first STATE after the COMMANDs in flight have landed."""
        probe = self.probe
        probe.answer = None
        mark = probe.fresh()
        return probe.wait_state(lambda s: diff_u32(s.t_us, mark.t_us) >= SETTLE_US, 1.0)

    def command_stale(self) -> str:
        """6.4: a COMMAND that expired before it arrived: COMMAND_STALE, dropped."""
        self.need_outputs()
        self.ensure_armed()
        probe = self.probe
        newest = self.pause()
        applied = newest.command_seq
        seq = probe.command(newest, 0, expires_us=wrap_u32(newest.t_us - TICK_US))
        try:
            seen = probe.wait_state(lambda s: bool(s.status & Status.COMMAND_STALE) or
                                    diff_u32(s.t_us, newest.t_us) > SETTLE_US, 0.5)
        finally:
            probe.answer = lambda s: 0
        if not seen.status & Status.COMMAND_STALE or seen.command_seq == seq:
            raise CheckError(f'a COMMAND expired 1 ms before its STATE: {_state_text(seen)}, '
                              f'command_seq {seen.command_seq} (COMMAND_STALE, not applied '
                              f'expected)')
        dropped = (seen.commands_dropped - newest.commands_dropped) & 0xFFFF
        if dropped < 1:
            raise CheckError('COMMAND_STALE shown but commands_dropped did not grow')
        return (f'COMMAND_STALE at STATE seq {seen.seq}, not applied (command_seq stays '
                f'{applied}), commands_dropped +{dropped}')

    def command_duplicate(self) -> str:
        """6.4: a COMMAND sent again with its seq is not newer: dropped."""
        self.need_outputs()
        self.ensure_armed()
        probe = self.probe
        newest = self.pause()
        last = newest.command_seq
        if last not in probe.commands:
            probe.answer = lambda s: 0
            raise CheckError(f'STATE seq {newest.seq} names COMMAND seq {last}, which this '
                              f'host did not send')
        state_seq, _, expires = probe.commands[last]
        probe.send_raw(encode(Command(last, 0, expires, state_seq)))
        try:
            after = probe.wait_state(lambda s: diff_u32(s.t_us, newest.t_us) >= SETTLE_US,
                                     0.5)
        finally:
            probe.answer = lambda s: 0
        between = [s for s in probe.states_since(0) if 0 < diff_u32(s.t_us, newest.t_us)
                   <= diff_u32(after.t_us, newest.t_us)]
        if any(s.status & Status.COMMAND_APPLIED for s in between):
            raise CheckError(f'COMMAND seq {last} sent again was applied again')
        dropped = (after.commands_dropped - newest.commands_dropped) & 0xFFFF
        if dropped != 1:
            raise CheckError(f'commands_dropped grew by {dropped}, not 1')
        return f'COMMAND seq {last} sent again: not applied, commands_dropped +1'

    def command_timing(self) -> str:
        """6.4: COMMANDs at speed, each applied at the first tick after its arrival."""
        self.need_outputs()
        self.ensure_armed()
        probe = self.probe
        start = probe.newest()
        rate = self.rate
        probe.answer = lambda s: rate
        index = probe.index()
        probe.wait_state(lambda s: s.rate_millisteps_s == rate, 1.0, what=f'rate {rate}')
        time.sleep(0.1)
        self.moving = states = probe.states_since(index)
        self.return_to(start.steps_total)
        applied = [s for s in states if s.status & Status.COMMAND_APPLIED and
                   s.command_seq in probe.commands]
        if not applied:
            raise CheckError('no COMMAND of this host was applied')
        problems = timing_problems(states, probe.commands, self.limits)
        if problems:
            raise CheckError('; '.join(problems[:3]))
        return (f'{len(applied)} COMMANDs at {rate} millisteps/s, each applied at the first '
                f'tick after its arrival; the rate slewed within accel_steps_s2')

    def steps_follow(self) -> str:
        """6.3: steps_total follows the rate within a step; the cart counts follow the steps."""
        if not self.moving:
            raise SkipError('needs the STATEs of the COMMAND timing check')
        problems = steps_problems(self.moving, self.identity)
        if problems:
            raise CheckError('; '.join(problems))
        moved = wrap_i32(self.moving[-1].steps_total - self.moving[0].steps_total)
        counted = wrap_i32(self.moving[-1].cart_counts - self.moving[0].cart_counts)
        return (f'{moved} steps at the rates reported, each tick within one step; the cart '
                f'encoder moved {counted} counts')

    def latency(self) -> str:
        """7.6: latch of STATE k -> arrival of its COMMAND, on the device clock."""
        commands = self.probe.commands
        latencies = sorted(diff_u32(s.command_rx_us, commands[s.command_seq][1])
                           for s in self.moving if s.status & Status.COMMAND_APPLIED and
                           s.command_seq in commands)
        if not latencies:
            raise SkipError('needs the COMMANDs of the COMMAND timing check')
        median = statistics.median(latencies)
        seen = (f'median {median:.0f} us, max {latencies[-1]} us over {len(latencies)} '
                f'COMMANDs (this host and the link both ways)')
        if median >= MAX_LATENCY_US:
            raise CheckError(f'{seen}: a COMMAND misses the next tick')
        return seen

    def return_to(self, steps: int) -> None:
        """Back to ``steps`` at no more than the check rate, then at rest (still ARMED)."""
        probe, rate = self.probe, self.rate
        gain = 20.0  # 1/s: settles in a fraction of a second at the device's acceleration

        def home(s: State) -> int:
            error = wrap_i32(steps - s.steps_total)
            return max(-rate, min(rate, round(gain * error * 1000.0)))
        probe.answer = home
        probe.wait_state(lambda s: abs(wrap_i32(steps - s.steps_total)) <= 1 and
                         abs(s.rate_millisteps_s) < 1000, 5.0, what='the cart back at its start')
        probe.answer = lambda s: 0

    # -- 6.5, 6.6: the timeout and DISARM ---------------------------------------------

    def timeout_ramp(self) -> str:
        """6.5: COMMANDs stop at speed: RAMPING at the deadline, DISARMED at rest."""
        self.need_outputs()
        self.ensure_armed()
        probe, limits, rate = self.probe, self.limits, self.rate
        assert limits is not None
        start = probe.newest()
        probe.answer = lambda s: rate
        probe.wait_state(lambda s: s.rate_millisteps_s == rate, 1.0, what=f'rate {rate}')
        time.sleep(0.02)
        probe.answer = None
        index = probe.index()
        wait_s = (limits.command_timeout_us + 2 * TICK_US) * 1e-6 + 0.5
        try:
            rest = probe.wait_state(lambda s: s.mode == DeviceMode.DISARMED, wait_s,
                                    what='DISARMED STATE after the COMMANDs stopped')
        except CheckError:
            self.stop_outputs()
            self.arm(lambda s: 0)
            self.return_to(start.steps_total)
            raise
        states = [s for s in probe.states_since(max(0, index - 50))
                  if diff_u32(s.t_us, rest.t_us) <= 0]
        try:
            return ramp_verdict(states, probe.commands, limits, 'timeout')
        finally:
            self.arm(lambda s: 0)
            self.return_to(start.steps_total)

    def disarm(self) -> str:
        """6.6: DISARM at speed ramps to rest; DISARM while DISARMED is ACKed."""
        self.need_outputs()
        self.ensure_armed()
        probe, limits, rate = self.probe, self.limits, self.rate
        assert limits is not None
        start = probe.newest()
        probe.answer = lambda s: rate
        probe.wait_state(lambda s: s.rate_millisteps_s == rate, 1.0, what=f'rate {rate}')
        index = probe.index()
        reply = probe.request(Disarm(0), 'DISARM')
        probe.answer = None
        if not isinstance(reply, Ack):
            raise CheckError(f'DISARM while moving answered with {_nak_text(reply)}')
        try:
            rest = probe.wait_state(lambda s: s.mode == DeviceMode.DISARMED, 1.0,
                                    what='DISARMED STATE after the DISARM')
        except CheckError:
            raise CheckError(f'DISARM ACKed, but the device did not stop: '
                              f'{_state_text(probe.newest())}') from None
        states = [s for s in probe.states_since(max(0, index - 5))
                  if diff_u32(s.t_us, rest.t_us) <= 0]
        seen = ramp_verdict(states, probe.commands, limits, 'disarm', disarm_rx=reply.rx_us)
        again = probe.request(Disarm(0), 'DISARM while DISARMED')
        if not isinstance(again, Ack):
            raise CheckError(f'DISARM while DISARMED answered with {_nak_text(again)}')
        self.arm(lambda s: 0)
        self.return_to(start.steps_total)
        self.stop_outputs()
        return f'{seen}; DISARM at rest ACKed'

    # -- 6.8: receive errors ------------------------------------------------------------

    def rx_errors(self) -> str:
        """Four frames broken on purpose, then a PING that the device must still answer."""
        probe = self.probe
        self.stop_outputs()
        before = probe.fresh()
        ping = encode_payload(Ping(0), 0x5A5A)
        bad_crc = bytearray(ping + crc16(ping).to_bytes(2, 'little'))
        bad_crc[-1] ^= 0xFF
        long_payload = bytes([PROTOCOL_VERSION, 0x06]) + bytes(range(1, 149))  # 150 bytes
        broken = [cobs.encode(bytes(bad_crc)) + b'\x00',  # CRC
                  b'\x05\x01\x02\x00',  # COBS: the code asks for more bytes than follow
                  frame_payload(long_payload),  # too long (valid COBS and CRC)
                  bytes(1 + (k * 37) % 255 for k in range(300)) + b'\x00']  # no delimiter
        assert len(broken[2]) > MAX_ENCODED_BYTES + 1
        for frame in broken:
            probe.send_raw(frame)
        self.broken_sent += len(broken)
        reply = probe.request(Ping(0), 'PING after the broken frames')
        if not isinstance(reply, Ack):
            raise CheckError(f'PING after the broken frames answered with {_nak_text(reply)}')
        after = probe.wait_state(lambda s: diff_u32(s.t_us, reply.rx_us) > 0, 0.5)
        grown = (after.rx_errors - before.rx_errors) & 0xFFFF
        answered = probe.replies_to(0x5A5A)
        if answered:
            raise CheckError(f'the frame with a bad CRC was answered: {_nak_text(answered[0])}')
        if grown != len(broken):
            raise CheckError(f'rx_errors grew by {grown} for {len(broken)} broken frames (bad '
                              f'CRC, bad COBS, a 150-byte payload, 300 bytes without 0x00)')
        return (f'rx_errors +{grown} for a bad CRC, bad COBS, a too-long frame and 300 bytes '
                f'without 0x00; none answered; the next PING ACKed')

    def refused_frames(self) -> str:
        """6.8: other version, unknown type, device type, wrong length: NAKed."""
        probe = self.probe
        before = probe.fresh()
        state_payload = encode_payload(State(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        ping = encode_payload(Ping(0))
        command = encode_payload(Command(0, 0, 0, 0))
        cases = [('a PING of version 2', bytes([2]) + ping[1:], NakReason.WRONG_VERSION,
                  PROTOCOL_VERSION, 0x06),
                 ('type 0x07', ping[:1] + b'\x07' + ping[2:], NakReason.UNKNOWN_TYPE, 7, 7),
                 ('a STATE (device-to-host)', state_payload, NakReason.UNKNOWN_TYPE, 0x81,
                  0x81),
                 ('a PING of 8 bytes', ping + b'\x00\x00', NakReason.BAD_LENGTH,
                  payload_bytes(MessageType.PING), 0x06),
                 ('a COMMAND of 17 bytes', command[:-1], NakReason.BAD_LENGTH,
                  payload_bytes(MessageType.COMMAND), 0x01)]
        wrong = []
        for n, (what, payload, reason, detail, kind) in enumerate(cases):
            seq = 0x7000_0000 + n
            probe.send_raw(frame_payload(payload[:2] + seq.to_bytes(4, 'little') + payload[6:]))
            reply = probe.wait_reply(seq, 0.5)
            if not (isinstance(reply, Nak) and reply.reason == reason and
                    reply.detail == detail and reply.request_type == kind):
                wrong.append(f'{what}: {_nak_text(reply)}, not NAK {reason.name} naming type '
                             f'0x{kind:02X} with detail {detail}')
        after = probe.fresh()
        if (after.rx_errors - before.rx_errors) & 0xFFFF:
            wrong.append('rx_errors grew: these frames passed the CRC')
        if wrong:
            raise CheckError('; '.join(wrong))
        return ('WRONG_VERSION, UNKNOWN_TYPE (0x07, a STATE), BAD_LENGTH (PING, COMMAND), '
                'each naming the frame; rx_errors unchanged')

    def dropped_disarmed(self) -> str:
        """6.4: a COMMAND while DISARMED is counted and not answered."""
        probe = self.probe
        before = probe.fresh()
        if before.mode != DeviceMode.DISARMED:
            raise CheckError(f'not DISARMED: {_state_text(before)}')
        seq = probe.command(before, 0)
        after = probe.wait_state(lambda s: diff_u32(s.t_us, before.t_us) >= SETTLE_US, 0.5)
        if after.command_seq == seq:
            raise CheckError(f'COMMAND seq {seq} was applied while DISARMED')
        dropped = (after.commands_dropped - before.commands_dropped) & 0xFFFF
        if dropped != 1 or probe.replies_to(seq):
            raise CheckError(f'commands_dropped grew by {dropped}, replies '
                              f'{len(probe.replies_to(seq))} (1 and none expected)')
        return 'commands_dropped +1, no reply'

    # -- 7.3, 7.5: requests, a silent host -------------------------------------------------

    def requests(self) -> str:
        """PINGs answered once each, a duplicated PING answered twice, retries of CONFIG, ARM."""
        probe, limits = self.probe, self.limits
        assert limits is not None
        unanswered = 0
        for _ in range(PINGS):
            reply = probe.wait_reply(probe.send(Ping(0)), REPLY_S)
            if not (isinstance(reply, Ack) and reply.request_type == MessageType.PING):
                unanswered += 1
        if unanswered:
            raise CheckError(f'{unanswered} of {PINGS} PINGs had no ACK within '
                              f'{REPLY_S * 1e3:g} ms')
        seq = probe.link.next_seq()
        frame = encode(Ping(0), seq)
        probe.send(Ping(0))
        probe.send_raw(frame)
        deadline = time.monotonic() + 0.5
        while len(probe.replies_to(seq)) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        if len(probe.replies_to(seq)) != 2:
            raise CheckError(f'a PING sent twice (seq {seq}) had {len(probe.replies_to(seq))} '
                              f'answers, not one per frame')
        for _ in range(2):  # a retry after a lost ACK, with a new seq: ACKed again
            reply = probe.request(limits, 'CONFIG')
            if not isinstance(reply, Ack):
                raise CheckError(f'CONFIG sent again answered with {_nak_text(reply)}')
        seen = (f'{PINGS} PINGs each ACKed once; a PING sent twice answered twice; CONFIG '
                f'sent again ACKed')
        if not self.outputs:
            return seen + '; ARM retry not tried (no outputs)'
        self.arm(lambda s: 0)
        again = probe.request(Arm(0, probe.fresh().t_us), 'ARM sent again')
        state = probe.fresh()
        self.stop_outputs()
        if not (isinstance(again, Nak) and again.reason == NakReason.BAD_STATE):
            raise CheckError(f'ARM sent again while ARMED answered with {_nak_text(again)}, '
                              f'not NAK BAD_STATE')
        if state.mode != DeviceMode.ARMED:
            raise CheckError(f'after the ARM retry: {_state_text(state)}')
        return seen + '; ARM sent again NAK BAD_STATE while the STATE says ARMED'

    def silent_host(self) -> str:
        """The host stops writing and reading; the device stops the cart and keeps ticking."""
        probe, limits = self.probe, self.limits
        assert limits is not None
        moving = self.outputs
        start = probe.newest()
        if moving:
            self.ensure_armed()
            rate = self.rate
            probe.answer = lambda s: rate
            probe.wait_state(lambda s: s.rate_millisteps_s == rate, 1.0, what=f'rate {rate}')
        before = probe.newest()
        probe.answer = None
        probe.close()
        time.sleep(SILENT_S)
        try:
            probe.reopen()
        except LinkError as err:
            raise DeviceLostError(f'the port could not be opened again: {err}') from err
        back = probe.wait_state(lambda s: True, 1.0, what='STATE after the port was opened '
                                'again')
        gone_us = diff_u32(back.t_us, before.t_us)
        problems = []
        if gone_us < (SILENT_S - 0.1) * 1e6:
            problems.append(f'device time advanced {gone_us} us while the host was silent for '
                            f'{SILENT_S:g} s')
        reply = probe.request(Ping(0), 'PING after the silence')
        if not isinstance(reply, Ack):
            problems.append(f'PING after the silence answered with {_nak_text(reply)}')
        if moving:
            if back.mode != DeviceMode.DISARMED or back.rate_millisteps_s or \
                    not back.faults & Fault.COMMAND_TIMEOUT:
                problems.append(f'after {SILENT_S:g} s without COMMANDs: {_state_text(back)} '
                                f'(DISARMED, rate 0, COMMAND_TIMEOUT expected)')
                self.stop_outputs()
            self.arm(lambda s: 0)
            self.return_to(start.steps_total)
            self.stop_outputs()
        if problems:
            raise CheckError('; '.join(problems))
        stopped = 'stopped the cart on its own timeout, ' if moving else ''
        return (f'silent {SILENT_S:g} s: the device {stopped}kept ticking ({gone_us} us of '
                f'device time) and answers the host that came back')

    # -- 5.2, 6.1: the operator ---------------------------------------------------------

    def end_stops(self) -> str:
        """5.2: each switch, pressed by the operator, on its own side."""
        if not self.plan.interactive:
            raise SkipError('needs an operator (--interactive)')
        probe, wait = self.probe, self.plan.operator_wait_s
        for side, bit, other in (('negative', Status.END_STOP_NEG, Status.END_STOP_POS),
                                 ('positive', Status.END_STOP_POS, Status.END_STOP_NEG)):
            self.operator.tell(f'press and hold the {side} end-stop switch')
            seen = probe.wait_state(lambda s: bool(s.status & (Status.END_STOP_NEG |
                                                               Status.END_STOP_POS)),
                                    wait, what='STATE with an end stop')
            if not seen.status & bit or seen.status & other:
                raise CheckError(f'the {side} switch pressed: status '
                                  f'{_flags(seen.status, Status)} (only {bit.name} expected)')
            self.operator.tell(f'release the {side} end-stop switch')
            probe.wait_state(lambda s: not s.status & (Status.END_STOP_NEG |
                                                       Status.END_STOP_POS), wait,
                             what='STATE with both switches released')
        return 'END_STOP_NEG and END_STOP_POS each on its own side, and clear again'

    def driver_fault(self) -> str:
        """6.1: the driver fault input: FAULT, ARM refused, DISARMED once cleared."""
        if not self.plan.interactive:
            raise SkipError('needs an operator (--interactive)')
        probe, wait = self.probe, self.plan.operator_wait_s
        self.operator.tell('make the stepper driver report a fault (its fault output) and '
                           'keep it so')
        fault = probe.wait_state(lambda s: bool(s.status & Status.DRIVER_FAULT), wait,
                                 what='STATE with DRIVER_FAULT')
        fault = probe.fresh()
        problems = []
        if fault.mode != DeviceMode.FAULT or not fault.faults & Fault.DRIVER_FAULT:
            problems.append(f'driver fault active: {_state_text(fault)} (mode FAULT, '
                            f'DRIVER_FAULT latched expected)')
        reply = probe.request(Arm(0, fault.t_us), 'ARM during the driver fault')
        if not (isinstance(reply, Nak) and reply.reason == NakReason.FAULT_ACTIVE):
            self.stop_outputs()
            problems.append(f'ARM during the fault answered with {_nak_text(reply)}')
        self.operator.tell('clear the driver fault')
        clear = probe.wait_state(lambda s: not s.status & Status.DRIVER_FAULT, wait,
                                 what='STATE without DRIVER_FAULT')
        clear = probe.fresh()
        if clear.mode != DeviceMode.DISARMED or not clear.faults & Fault.DRIVER_FAULT:
            problems.append(f'fault cleared: {_state_text(clear)} (DISARMED, DRIVER_FAULT '
                            f'still latched expected)')
        if problems:
            raise CheckError('; '.join(problems))
        return 'FAULT with DRIVER_FAULT latched, ARM NAK FAULT_ACTIVE, DISARMED once cleared'

    # -- the whole run: 2, 3, 6.1, 6.2, 6.8, 8 --------------------------------------------

    def whole_run(self) -> None:
        """Judged over every frame of the run. Long because it is the list."""
        probe = self.probe
        with probe.cond:
            states = list(probe.states)
            events = list(probe.events)
        drops = probe.drops()
        counters = probe.counters()
        frames = counters['frames_rx'] + sum(v for k, v in drops.items() if k != 'gap')
        self.results.append(_verdict(
            '2', 'framing and CRC of every device frame',
            [f'{drops[k]} {k.replace("_", " ")}' for k in ('framing', 'too_long', 'crc')
             if drops[k]], f'{frames} frames, each valid COBS, size and CRC'))
        self.results.append(_verdict(
            '3', 'header: version 1, known types, lengths, fields',
            [f'{drops[k]} {k.replace("_", " ")}' for k in ('version', 'unknown_type', 'length',
                                                           'field') if drops[k]],
            f'{counters["frames_rx"]} frames, each of version {PROTOCOL_VERSION}, a known '
            f'type of its length'))
        self.results.append(_verdict(
            '3', 'sequence numbers: +1 per frame',
            [f'{drops[k]} {k}' for k in ('duplicate', 'reordered') if drops[k]] +
            ([f'{drops["gap"]} frames lost in {counters["seq_gaps"]} gaps'] if drops['gap']
             else []), f'{counters["frames_rx"]} frames in order, none lost'))
        restarts = [e.detail for e in events if e.kind == 'restart']
        self.results.append(_verdict('6.1', 'no reset during the run', restarts,
                                     'the sequence never started again'))
        self.results.append(_verdict('6.2', 'the STATE stream: one per tick, t_us + 1000',
                                     stream_problems(states, drops),
                                     _stream_text(states)))
        self.results.append(_clock_verdict(states))
        rx_errors = _grown(states, 'rx_errors')
        self.results.append(_verdict(
            '6.8', "every frame of this host arrived intact (the device's rx_errors)",
            [f'rx_errors grew by {rx_errors}; this host broke {self.broken_sent} on purpose']
            if rx_errors != self.broken_sent else [],
            f'rx_errors grew by {rx_errors}, the {self.broken_sent} broken on purpose'))


def _verdict(section: str, title: str, problems: Sequence[str], fine: str) -> Check:
    if problems:
        return Check(section, title, FAIL, '; '.join(problems[:4]))
    return Check(section, title, PASS, fine)


def _segments(states: list[tuple[int, int, State]]) -> Iterator[list[tuple[int, State]]]:
    """The STATEs of each opening of the port, as (host rx ns, STATE)."""
    run: list[tuple[int, State]] = []
    generation = states[0][0] if states else 0
    for g, rx, s in states:
        if g != generation:
            yield run
            run, generation = [], g
        run.append((rx, s))
    if run:
        yield run


def stream_problems(states: list[tuple[int, int, State]], drops: dict[str, int]) -> list[str]:
    """What breaks 6.2 in the STATEs: a tick without STATE, a step of t_us other than 1000."""
    problems = []
    if drops.get('time_reversed'):
        problems.append(f'{drops["time_reversed"]} STATEs with a t_us before the previous '
                        f"STATE's")
    missing = steps = 0
    for run in _segments(states):
        for (_, a), (_, b) in zip(run, run[1:], strict=False):
            dt = diff_u32(b.t_us, a.t_us)
            if dt % TICK_US:
                steps += 1
                if steps == 1:
                    problems.append(f't_us stepped by {dt} us from STATE seq {a.seq} to '
                                    f'{b.seq}')
            elif dt > TICK_US:
                missing += dt // TICK_US - 1
    if missing:
        problems.append(f'{missing} ticks without a STATE')
    if not states:
        problems.append('no STATE')
    return problems


def _stream_text(states: list[tuple[int, int, State]]) -> str:
    late = sum(1 for _, _, s in states if s.status & Status.LATE_TICK)
    gaps = [(b[0] - a[0]) * 1e-6 for run in _segments(states) for a, b in zip(run, run[1:],
                                                                                strict=False)]
    worst = max(gaps, default=0.0)
    return (f'{len(states)} STATEs, t_us + 1000 each; {late} LATE_TICK; arrivals up to '
            f'{worst:.1f} ms apart on this host')


def _clock_verdict(states: list[tuple[int, int, State]]) -> Check:
    """Spec 8: the device clock runs at the host's rate within MAX_DRIFT_PPM."""
    title = 't_us in step with the host clock'
    blocks: dict[int, float] = {}
    device = Unwrapper()
    for _, rx, s in states:  # device time runs on while the port is closed
        x = device.update(s.t_us)
        key = x // CLOCK_BLOCK_US
        blocks[key] = min(blocks.get(key, math.inf), rx - 1000.0 * x)
    points = sorted((k * CLOCK_BLOCK_US, y) for k, y in blocks.items())
    if len(points) < 5:
        return Check('8', title, SKIP, f'{len(points)} blocks of {CLOCK_BLOCK_US // 1000} ms '
                     f'of device time, too few')
    slopes = [(points[j][1] - points[i][1]) / (points[j][0] - points[i][0])
              for i in range(len(points)) for j in range(i + 1, len(points))]
    ppm = statistics.median(slopes) * 1000.0
    span = (points[-1][0] - points[0][0]) * 1e-6
    seen = f'drift {ppm:+.0f} ppm over {span:.1f} s of device time'
    if abs(ppm) > MAX_DRIFT_PPM:
        return Check('8', title, FAIL, f'{seen}: beyond {MAX_DRIFT_PPM:g} ppm')
    return Check('8', title, PASS, seen)


def _grown(states: list[tuple[int, int, State]], field: str) -> int:
    """How much a 16-bit wrapping counter of the STATEs grew over the run."""
    total, last = 0, None
    for _, _, s in states:
        value = getattr(s, field)
        if last is not None:
            total += (value - last) & 0xFFFF
        last = value
    return total


def identity_problems(i: Identity, expected: Config) -> list[str]:
    """What in an IDENTITY breaks section 4, or differs from the host's configuration."""
    problems = []
    if i.tick_us != TICK_US:
        problems.append(f'tick_us = {i.tick_us}, protocol version 1 ticks every {TICK_US}')
    for name, value, parameter, wanted in resolution_mismatches(i, expected):
        problems.append(f'{name} = {value}, but {parameter} = {wanted:g}')
    if i.max_rate_millisteps_s < 1 or i.max_accel_steps_s2 < 1:
        problems.append(f'max_rate_millisteps_s = {i.max_rate_millisteps_s} and '
                        f'max_accel_steps_s2 = {i.max_accel_steps_s2} must be >= 1')
    if i.min_command_timeout_us < 2000 or i.max_command_timeout_us < i.min_command_timeout_us:
        problems.append(f'command timeouts {i.min_command_timeout_us} to '
                        f'{i.max_command_timeout_us} us: the least must be >= 2000 and <= '
                        f'the largest')
    if not i.end_stop_modes or i.end_stop_modes & ~0b11:
        problems.append(f'end_stop_modes = {i.end_stop_modes:#x}: bits 0 (STOP) and 1 (RAMP) '
                        f'are the modes of version 1, and one must be set')
    return problems


def kit_limits(i: Identity, expected: Config) -> Configure:
    """The CONFIG of the checks: the host's limits plus 5 % within the device's, STOP mode."""
    stepper = expected.stepper
    max_rate = min(i.max_rate_millisteps_s, math.ceil(1.05 * stepper.max_velocity_m_s *
                                                      i.steps_per_m * 1000.0))
    accel = min(i.max_accel_steps_s2, math.ceil(1.05 * stepper.max_acceleration_m_s2 *
                                                i.steps_per_m))
    timeout = max(i.min_command_timeout_us, min(i.max_command_timeout_us, CHECK_TIMEOUT_US))
    mode = 0 if i.end_stop_modes & 1 else 1
    return Configure(0, max(1, max_rate), max(1, accel), max(1, accel), timeout, mode)


def config_cases(i: Identity, limits: Configure) -> list[tuple[str, int, int]]:
    """(field, value out of range, the limit a NAK must name), in payload order."""
    cases: list[tuple[str, int, int]] = [('max_rate_millisteps_s', 0, 1)]
    if i.max_rate_millisteps_s < 0xFFFF_FFFF:
        cases.append(('max_rate_millisteps_s', i.max_rate_millisteps_s + 1,
                      i.max_rate_millisteps_s))
    for name in ('accel_steps_s2', 'decel_steps_s2'):
        cases.append((name, 0, 1))
        if i.max_accel_steps_s2 < 0xFFFF_FFFF:
            cases.append((name, i.max_accel_steps_s2 + 1, i.max_accel_steps_s2))
    cases.append(('command_timeout_us', i.min_command_timeout_us - 1, i.min_command_timeout_us))
    if i.max_command_timeout_us < 0xFFFF_FFFF:
        cases.append(('command_timeout_us', i.max_command_timeout_us + 1,
                      i.max_command_timeout_us))
    unsupported = next((m for m in range(8) if not i.end_stop_modes >> m & 1), None)
    if unsupported is not None:
        cases.append(('end_stop_mode', unsupported, i.end_stop_modes))
    return cases


def timing_problems(states: list[State], commands: dict[int, tuple[int, int, int]],
                    limits: Configure | None) -> list[str]:
    """COMMANDs applied later than the first tick after their arrival; slews beyond accel."""
    problems = []
    late = 0
    for s in states:
        if s.status & Status.COMMAND_APPLIED and s.command_seq in commands:
            after = diff_u32(s.t_us, s.command_rx_us)
            if after >= TICK_US:
                late += 1
                if late == 1:
                    problems.append(f'COMMAND seq {s.command_seq} arrived at {s.command_rx_us} '
                                    f'and took effect at the tick of {s.t_us}, {after} us '
                                    f'later: not the next tick')
    if late > 1:
        problems.append(f'{late} COMMANDs late in all')
    if limits is not None:
        for a, b in zip(states, states[1:], strict=False):
            if b.mode == DeviceMode.ARMED and diff_u32(b.t_us, a.t_us) == TICK_US and \
                    abs(b.rate_millisteps_s - a.rate_millisteps_s) > limits.accel_steps_s2:
                problems.append(f'the rate changed by {b.rate_millisteps_s - a.rate_millisteps_s}'
                                f' in a tick, more than accel_steps_s2 = '
                                f'{limits.accel_steps_s2}')
                break
    return problems


def steps_problems(states: list[State], identity: Identity | None) -> list[str]:
    """Spec 6.3: steps follow the rate; the cart encoder follows the steps."""
    problems: list[str] = []
    moved = counted = 0
    for a, b in zip(states, states[1:], strict=False):
        if diff_u32(b.t_us, a.t_us) != TICK_US:
            continue
        steps = wrap_i32(b.steps_total - a.steps_total)
        if abs(steps - a.rate_millisteps_s / 1e6) > 1.0 and not problems:
            problems.append(f'{steps} steps from t_us {a.t_us} to {b.t_us} at '
                            f'{a.rate_millisteps_s} millisteps/s (6.3: within one step)')
        moved += steps
        counted += wrap_i32(b.cart_counts - a.cart_counts)
    if identity is not None and moved:
        per_step = identity.cart_counts_per_m / identity.steps_per_m
        want = abs(moved) * per_step
        if abs(abs(counted) - want) > max(2.0, LOST_STEPS_SHARE * want):
            problems.append(f'the cart encoder moved {counted} counts for {moved} steps '
                            f'({want:.0f} counts at {identity.cart_counts_per_m} counts/m and '
                            f'{identity.steps_per_m} steps/m): lost steps')
    return problems


def ramp_verdict(states: list[State], commands: dict[int, tuple[int, int, int]],
                 limits: Configure, cause: str, disarm_rx: int | None = None) -> str:
    """Spec 6.5: RAMPING at the deadline (or the DISARM), decel per tick, DISARMED at rest."""
    decel = limits.decel_steps_s2
    rest = states[-1]
    first = next((k for k, s in enumerate(states) if s.mode != DeviceMode.ARMED), None)
    if first is None or first == 0:
        raise CheckError(f'no ARMED STATE before the stop: {_state_text(rest)}')
    r0 = states[first - 1].rate_millisteps_s
    ramp = states[first:]
    if not rest.mode == DeviceMode.DISARMED or rest.rate_millisteps_s or \
            rest.status & Status.OUTPUTS_ENABLED:
        raise CheckError(f'at the end of the stop: {_state_text(rest)}')
    if cause == 'timeout':
        if not rest.faults & Fault.COMMAND_TIMEOUT:
            raise CheckError(f'stopped without COMMAND_TIMEOUT: {_state_text(rest)}')
        last = states[first - 1]
        expires = commands.get(last.command_seq, (0, 0, wrap_u32(last.command_rx_us +
                                                                 limits.command_timeout_us)))[2]
        latest = wrap_u32(last.command_rx_us + limits.command_timeout_us)
        deadline = expires if diff_u32(expires, latest) < 0 else latest
        at = diff_u32(ramp[0].t_us, deadline)
        if not 0 <= at < TICK_US:
            raise CheckError(f'the stop began {at} us after the deadline {deadline} (the '
                              f'first tick at or after it expected)')
    elif disarm_rx is not None and diff_u32(ramp[0].t_us, disarm_rx) >= TICK_US:
        raise CheckError(f'the stop began at {ramp[0].t_us}, more than a tick after the DISARM '
                          f'arrived at {disarm_rx}')
    n = math.ceil(abs(r0) / decel)
    want = [int(math.copysign(max(abs(r0) - k * decel, 0), r0)) for k in range(1, n + 1)]
    got = [s.rate_millisteps_s for s in ramp]
    if got[:len(want)] != want or any(s.mode != DeviceMode.RAMPING for s in ramp[:n - 1]):
        raise CheckError(f'from {r0} millisteps/s at decel {decel}: rates {got[:8]}, modes '
                          f'{[DeviceMode(s.mode).name for s in ramp[:4]]} (expected '
                          f'{want[:8]}, RAMPING)')
    return f'from {r0} millisteps/s: RAMPING, -{decel} per tick for {n} ticks, DISARMED'


def run_checks(port: str, plan: Plan, operator: Operator, *,
               open_serial: Callable[[str, int, float, float], Any] | None = None,
               ) -> tuple[list[Check], Identity | None]:
    """Every check against the device on ``port``; the report and the IDENTITY."""
    probe = Probe(port, open_serial=open_serial)
    try:
        probe.open()
    except LinkError as err:
        return [Check('1', 'the port opens exclusively', FAIL, str(err))], None
    kit = Kit(probe, plan, operator)
    try:
        results = kit.run()
    finally:
        probe.answer = None
        if probe.link.is_open and kit.outputs:
            with contextlib.suppress(DeviceLostError, LinkError):
                probe.send(Disarm(0))
        probe.close()
    opened = Check('1', 'the port opens exclusively', PASS, port)
    return [opened, *results], kit.identity


def summary(results: Sequence[Check]) -> dict[str, int]:
    """How many checks passed, failed and were skipped."""
    return {v.lower(): sum(1 for c in results if c.verdict == v) for v in (PASS, FAIL, SKIP)}


def report_lines(results: Sequence[Check], port: str) -> list[str]:
    """The report: one line per check, then the summary line."""
    counts = summary(results)
    return [*(c.line() for c in results),
            f'rig_check {port}: {counts["pass"]} passed, {counts["fail"]} failed, '
            f'{counts["skip"]} skipped']

