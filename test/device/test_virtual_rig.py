"""The virtual device: its state machine tick by tick, then the executable over a real pty.

The tick-level tests drive ``DeviceCore`` directly and check it against closed forms
of docs/device_protocol.md (ramp lengths, the timeout bound, integrated step rates).
The pty tests run ``python -m cip_ros.tools.virtual_rig`` as a process and talk to
it through ``SerialLink`` with a small host written here. Their timing checks use
the device's own clock (exact) wherever they can; checks on host time have margins of
a second or more, because the machine is shared and not real-time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import math
import os
from pathlib import Path
import random
import select
import signal
import subprocess
import sys
import time

from graph_tools import note_retry, retries_left
import pytest

from cip_ros.core.config import Config
from cip_ros.core.records import PlantState
from cip_ros.device import codec
from cip_ros.device import protocol as p
from cip_ros.device.errors import LinkError
from cip_ros.device.link import LinkEvent, SerialLink
from cip_ros.device.protocol import DeviceMode, Fault, NakReason, Status
from cip_ros.device.sequence import Unwrapper
from cip_ros.device.virtual.faults import ByteCorrupter
from cip_ros.device.virtual.model import (
    DeviceCore,
    MAX_ACCEL_STEPS_S2,
    MAX_COMMAND_TIMEOUT_US,
    MAX_RATE_MILLISTEPS_S,
    MIN_COMMAND_TIMEOUT_US,
    Reported,
)

STEPS_PER_M = 80_000  # the default rig: steps and cart counts per metre are equal
REPORTED = Reported(80_000, 1024, STEPS_PER_M)


# -- tick by tick ---------------------------------------------------------------------------

class Bench:
    """A DeviceCore and a host that hands it frames between ticks."""

    def __init__(self, x0_m: float = 0.0, **kwargs: object) -> None:
        self.core = DeviceCore(Config(), PlantState(x0_m, 0.0, 0.0, 0.0), REPORTED,
                               **kwargs)  # type: ignore[arg-type]
        self.seq = 0
        self.state: p.State | None = None

    def send(self, message: p.Message, *, rx_before_us: int = 500,
             version: int = p.PROTOCOL_VERSION) -> int:
        seq = self.seq
        self.seq += 1
        self.raw(codec.encode(message, seq, version=version)[:-1], rx_before_us)
        return seq

    def raw(self, frame: bytes, rx_before_us: int = 500) -> None:
        self.core.receive(frame, self.core.t_us - rx_before_us)

    def tick(self) -> tuple[list[p.Message], p.State]:
        out = [codec.decode(f[:-1], version=self.core.version) for f in self.core.tick()]
        state = out[-1]
        assert isinstance(state, p.State)
        self.state = state
        return out[:-1], state

    def reply(self, message: p.Message) -> p.Message:
        seq = self.send(message)
        replies, _ = self.tick()
        assert len(replies) == 1
        assert replies[0].request_seq == seq  # type: ignore[union-attr]
        return replies[0]

    def configure(self, *, max_rate: int = 80_000_000, accel: int = 1_600_000,
                  decel: int = 1_600_000, timeout_us: int = 20_000, mode: int = 0) -> None:
        ack = self.reply(p.Configure(0, max_rate, accel, decel, timeout_us, mode))
        assert isinstance(ack, p.Ack), ack

    def arm(self) -> None:
        if self.state is None:
            self.tick()
        assert self.state is not None
        ack = self.reply(p.Arm(0, self.state.t_us))
        assert isinstance(ack, p.Ack), ack

    def command(self, rate: int, valid_us: int = 1_000_000) -> p.State:
        assert self.state is not None
        self.send(p.Command(0, rate, p.wrap_u32(self.state.t_us + valid_us), self.state.seq))
        return self.tick()[1]


def test_power_on_stream() -> None:
    bench = Bench(x0_m=0.036)
    states = [bench.tick()[1] for _ in range(5)]
    assert [s.seq for s in states] == [0, 1, 2, 3, 4]
    assert [s.t_us for s in states] == [0, 1000, 2000, 3000, 4000]
    for s in states:
        assert (s.mode, s.status, s.faults, s.rate_millisteps_s) == (
            DeviceMode.DISARMED, 0, Fault.POWER_ON, 0)
        assert s.cart_counts == round(0.036 * 80_000) and s.steps_total == 0


def test_identify_and_config_ranges() -> None:
    bench = Bench()
    identity = bench.reply(p.Identify(0))
    assert isinstance(identity, p.Identity)
    assert (identity.tick_us, identity.cart_counts_per_m, identity.pendulum_counts_per_rev,
            identity.steps_per_m) == (1000, 80_000, 1024, 80_000)
    good = dict(max_rate=80_000_000, accel=1_600_000, decel=1_600_000, timeout_us=20_000,
                mode=0)
    cases = [  # (field changed, value, payload offset, limit named)
        ('max_rate', 0, 6, 1), ('max_rate', MAX_RATE_MILLISTEPS_S + 1, 6,
                                MAX_RATE_MILLISTEPS_S),
        ('accel', MAX_ACCEL_STEPS_S2 + 1, 10, MAX_ACCEL_STEPS_S2), ('decel', 0, 14, 1),
        ('timeout_us', MIN_COMMAND_TIMEOUT_US - 1, 18, MIN_COMMAND_TIMEOUT_US),
        ('timeout_us', MAX_COMMAND_TIMEOUT_US + 1, 18, MAX_COMMAND_TIMEOUT_US),
        ('mode', 2, 22, 0b11),
    ]
    for name, value, offset, limit in cases:
        values = dict(good, **{name: value})
        nak = bench.reply(p.Configure(0, values['max_rate'], values['accel'], values['decel'],
                                      values['timeout_us'], values['mode']))
        assert isinstance(nak, p.Nak), (name, value)
        assert (nak.request_type, nak.reason, nak.field_offset, nak.detail) == (
            p.MessageType.CONFIG, NakReason.BAD_VALUE, offset, limit), (name, value)
        assert not bench.state.status & Status.CONFIGURED  # type: ignore[union-attr]
    seq = bench.send(p.Configure(0, 80_000_000, 1_600_000, 1_600_000, 20_000, 1),
                     rx_before_us=300)
    replies, state = bench.tick()
    assert replies == [p.Ack(replies[0].seq, seq, p.MessageType.CONFIG, state.t_us - 300)]
    assert state.status & Status.CONFIGURED


def test_arm_rules() -> None:
    bench = Bench()
    bench.tick()
    assert bench.state is not None
    nak = bench.reply(p.Arm(0, bench.state.t_us))
    assert isinstance(nak, p.Nak) and nak.reason == NakReason.NOT_CONFIGURED
    bench.configure()
    t_state = bench.state.t_us
    for _ in range(50):
        bench.tick()
    nak = bench.reply(p.Arm(0, t_state))  # 50.5 ms old at its arrival
    assert isinstance(nak, p.Nak) and nak.reason == NakReason.STALE_STATE
    assert nak.detail == 50_500
    nak = bench.reply(p.Arm(0, bench.state.t_us + 5000))  # from the future
    assert isinstance(nak, p.Nak) and nak.reason == NakReason.STALE_STATE
    assert nak.detail == p.wrap_u32(-4500)
    bench.arm()
    assert bench.state.mode == DeviceMode.ARMED
    assert bench.state.faults == 0  # POWER_ON cleared by the ARM
    assert bench.state.status & Status.OUTPUTS_ENABLED
    for request in (p.Arm(0, bench.state.t_us), p.Configure(0, 1, 1, 1, 2000, 0)):
        nak = bench.reply(request)
        assert isinstance(nak, p.Nak) and nak.reason == NakReason.BAD_STATE
        assert nak.detail == DeviceMode.ARMED


def test_rate_slews_at_the_acceleration_limit_and_is_clamped() -> None:
    bench = Bench()
    bench.configure(max_rate=10_000_000, accel=100_000)
    bench.arm()
    steps_exact = 0.0
    rates = []
    for k in range(120):
        state = bench.command(1_000_000 if k < 20 else 25_000_000)
        rates.append(state.rate_millisteps_s)
        assert abs(state.steps_total - steps_exact) <= 0.5 + 1e-9
        steps_exact += state.rate_millisteps_s * 1e-6  # this tick's rate for 1 ms
        limited = bool(state.status & Status.ACCEL_LIMITED)
        assert limited == (k < 9 or 20 <= k < 109), k
        assert bool(state.status & Status.RATE_LIMITED) == (k >= 20)
    # 100 k millisteps/s per tick: 10 ticks to 1 k steps/s, then 90 more to the clamp.
    assert rates[:10] == [100_000 * (k + 1) for k in range(10)]
    assert rates[19] == 1_000_000
    assert rates[20:110] == [1_000_000 + 100_000 * (k + 1) for k in range(90)]
    assert rates[110:] == [10_000_000] * 10


def test_steps_and_counts_follow_the_integrated_rate() -> None:
    bench = Bench(x0_m=0.1)
    bench.configure()
    bench.arm()
    rate_integral = 0.0
    first = bench.state
    assert first is not None
    for k in range(300):
        state = bench.command(int(30_000_000 * math.sin(k / 40.0)))
        assert abs(state.steps_total - first.steps_total - rate_integral) <= 1.0
        # Cart counts and steps both 80000 per metre: counts = x0 + steps, +-1 rounding.
        assert abs(state.cart_counts - (8000 + state.steps_total)) <= 1
        rate_integral += state.rate_millisteps_s * 1e-6


def test_command_timeout_ramps_to_rest_within_the_bound() -> None:
    bench = Bench()
    timeout_us, decel = 5000, 200_000
    bench.configure(decel=decel, timeout_us=timeout_us)
    bench.arm()
    rate = 1_000_000
    for _ in range(3):
        last = bench.command(rate)
    rx_last = last.command_rx_us
    states = [bench.tick()[1] for _ in range(15)]
    ramp = [s for s in states if s.mode == DeviceMode.RAMPING]
    stopped = next(s for s in states if s.mode == DeviceMode.DISARMED)
    # The first tick at or after rx + timeout starts the ramp.
    assert ramp[0].t_us == 1000 * math.ceil((rx_last + timeout_us) / 1000)
    assert [s.rate_millisteps_s for s in ramp] == [rate - decel * (n + 1) for n in range(4)]
    assert stopped.t_us == ramp[0].t_us + 1000 * (math.ceil(rate / decel) - 1)
    bound = rx_last + timeout_us + 1000 + 1000 * math.ceil(rate / decel)
    assert stopped.t_us <= bound
    assert stopped.rate_millisteps_s == 0 and not stopped.status & Status.OUTPUTS_ENABLED
    assert stopped.faults == Fault.COMMAND_TIMEOUT
    after = bench.command(rate)  # no longer armed: not applied
    assert after.rate_millisteps_s == 0 and after.command_seq == last.command_seq
    assert after.commands_dropped == last.commands_dropped + 1


def test_arm_without_commands_times_out() -> None:
    bench = Bench()
    bench.configure(timeout_us=3000)
    bench.arm()
    armed_at = bench.state.t_us  # type: ignore[union-attr]
    states = [bench.tick()[1] for _ in range(5)]
    timed_out = next(s for s in states if s.faults & Fault.COMMAND_TIMEOUT)
    assert timed_out.t_us == armed_at + 3000
    assert timed_out.mode == DeviceMode.DISARMED  # at rest: the ramp ends at once


def test_expiry_staleness_order_and_supersession() -> None:
    bench = Bench()
    bench.configure(timeout_us=50_000)
    bench.arm()
    sent_for = bench.state.t_us  # type: ignore[union-attr]
    applied = bench.command(500_000, valid_us=2000)  # expires long before the timeout
    assert applied.command_seq == bench.seq - 1 and applied.status & Status.COMMAND_APPLIED
    expired = bench.tick()[1]
    assert expired.t_us == sent_for + 2000 and expired.faults & Fault.COMMAND_TIMEOUT
    assert expired.mode == DeviceMode.DISARMED  # 500 k is within one tick's deceleration
    bench2 = Bench()
    bench2.configure()
    bench2.arm()
    s0 = bench2.command(100_000)
    assert bench2.state is not None
    # Expired on arrival: arrives 500 us before the tick, expired 1 us before that.
    bench2.send(p.Command(0, 900_000, p.wrap_u32(bench2.state.t_us + 499), 0))
    _, s1 = bench2.tick()
    assert s1.status & Status.COMMAND_STALE and s1.command_seq == s0.command_seq
    old = s0.command_seq - 1  # the ARM's: not newer than the reference
    bench2.raw(codec.encode(p.Command(old, 700_000, 10**9, 0))[:-1])  # older than the last
    first = bench2.send(p.Command(0, 200_000, 10**9, 0))
    newest = bench2.send(p.Command(0, 300_000, 10**9, 0))
    _, s2 = bench2.tick()
    assert s2.command_seq == newest != first
    assert s2.commands_dropped == s1.commands_dropped + 2  # the old one, the superseded one
    assert s2.rate_millisteps_s == 300_000


def test_end_stop_stop_mode_and_direction_block() -> None:
    bench = Bench(x0_m=0.499)
    bench.configure(mode=p.EndStopMode.STOP)
    bench.arm()
    rate = 4_000_000  # 4000 steps/s = 5 cm/s: 1 mm takes 20 ticks
    hit = None
    for _ in range(100):
        state = bench.command(rate)
        if state.faults & Fault.END_STOP:
            hit = state
            break
    assert hit is not None
    assert hit.mode == DeviceMode.DISARMED and hit.rate_millisteps_s == 0
    assert hit.status & Status.END_STOP_POS
    x_hit = hit.cart_counts / 80_000
    assert 0.5 - 1 / 80_000 <= x_hit <= 0.5 + rate * 1e-6 / 80_000 + 1 / 80_000
    for _ in range(20):  # the host keeps asking: nothing moves
        state = bench.command(rate)
    assert state.cart_counts == hit.cart_counts and state.rate_millisteps_s == 0
    assert state.commands_dropped >= hit.commands_dropped + 20
    bench.arm()  # allowed on the switch, which blocks motion towards it
    blocked = bench.command(rate)
    assert blocked.status & Status.DIRECTION_BLOCKED and blocked.rate_millisteps_s == 0
    away = [bench.command(-rate) for _ in range(3)]
    assert away[-1].rate_millisteps_s == -rate and away[-1].mode == DeviceMode.ARMED
    assert away[-1].cart_counts < hit.cart_counts


def test_end_stop_ramp_mode_overshoots_by_the_braking_distance() -> None:
    bench = Bench(x0_m=0.49)
    decel = 400_000  # steps/s^2
    bench.configure(decel=decel, mode=p.EndStopMode.RAMP)
    bench.arm()
    rate = 16_000_000  # 16 k steps/s = 0.2 m/s
    states = []
    for _ in range(300):
        states.append(bench.command(rate))
        if states[-1].mode == DeviceMode.DISARMED:
            break
    assert states[-1].mode == DeviceMode.DISARMED and states[-1].faults & Fault.END_STOP
    assert any(s.mode == DeviceMode.RAMPING for s in states)
    v = rate / 1000.0  # steps/s
    braking = v * v / (2 * decel)  # steps
    overshoot = states[-1].steps_total + 0.49 * 80_000 - 0.5 * 80_000
    assert 0.5 * braking < overshoot <= braking + 2 * v * 1e-3 + 1


def test_disarm_ramps_and_driver_fault_disables() -> None:
    bench = Bench()
    bench.configure(decel=1_000_000)
    ack = bench.reply(p.Disarm(0))
    assert isinstance(ack, p.Ack) and bench.state.mode == DeviceMode.DISARMED  # type: ignore
    bench.arm()
    for _ in range(10):
        bench.command(3_500_000)
    bench.send(p.Disarm(0))
    _, state = bench.tick()
    assert state.mode == DeviceMode.RAMPING and state.rate_millisteps_s == 2_500_000
    rates = [bench.command(3_500_000).rate_millisteps_s for _ in range(3)]
    assert rates == [1_500_000, 500_000, 0] and bench.state.mode == DeviceMode.DISARMED  # type: ignore
    bench.arm()
    for _ in range(3):
        bench.command(3_000_000)
    bench.core.driver_fault_input = True
    fault = bench.command(3_000_000)
    assert fault.mode == DeviceMode.FAULT and fault.rate_millisteps_s == 0
    assert fault.status & Status.DRIVER_FAULT and fault.faults & Fault.DRIVER_FAULT
    assert not fault.status & Status.OUTPUTS_ENABLED
    nak = bench.reply(p.Arm(0, fault.t_us))
    assert isinstance(nak, p.Nak) and nak.reason == NakReason.FAULT_ACTIVE
    assert nak.detail == Status.DRIVER_FAULT
    bench.core.driver_fault_input = False
    assert bench.tick()[1].mode == DeviceMode.DISARMED
    bench.arm()
    assert bench.state.faults == 0  # type: ignore[union-attr]


def test_receive_errors() -> None:
    bench = Bench()
    seq = bench.send(p.Ping(0), version=2)
    replies, state = bench.tick()
    assert replies == [p.Nak(replies[0].seq, seq, p.MessageType.PING, NakReason.WRONG_VERSION,
                             0, 1)]
    bench.raw(codec.frame_payload(bytes([1, 0x07, 9, 0, 0, 0]))[:-1])
    bench.raw(codec.encode(state)[:-1])  # a device-to-host type
    bench.raw(codec.frame_payload(codec.encode_payload(p.Command(4, 1, 2, 3)) + b'\x00')[:-1])
    replies, _ = bench.tick()
    assert [(r.request_seq, r.request_type, r.reason, r.detail) for r in replies] == [  # type: ignore
        (9, 7, NakReason.UNKNOWN_TYPE, 7),
        (state.seq, 0x81, NakReason.UNKNOWN_TYPE, 0x81),
        (4, p.MessageType.COMMAND, NakReason.BAD_LENGTH, 18)]
    good = codec.encode(p.Ping(5))[:-1]
    bench.raw(good[:4] + bytes([good[4] ^ 0x20]) + good[5:])  # CRC error: no reply
    bench.raw(b'\x05\x01')  # COBS error
    replies, state = bench.tick()
    assert replies == [] and state.rx_errors == 2
    for _ in range(20):
        bench.send(p.Ping(0))
    replies, state = bench.tick()
    assert len(replies) == 16 and state.rx_errors == 2 + 4  # the queue holds 16


def test_device_time_wraps_without_a_hitch() -> None:
    bench = Bench(start_us=2**32 - 4000, cart_count_offset=2**31 - 5)
    bench.configure(timeout_us=6000)
    bench.arm()
    unwrap = Unwrapper()
    counts = Unwrapper(signed=True)
    times = []
    for _ in range(3):
        state = bench.command(80_000_000)
        times.append(unwrap.update(state.t_us))
        counts.update(state.cart_counts)
    last_rx = state.command_rx_us
    while bench.state.mode != DeviceMode.DISARMED:  # type: ignore[union-attr]
        _, state = bench.tick()
        times.append(unwrap.update(state.t_us))
        counts.update(state.cart_counts)
    assert state.t_us < 100_000 and times == sorted(times)
    assert all(b - a == 1000 for a, b in zip(times, times[1:], strict=False))
    timed_out = p.diff_u32(state.t_us, last_rx)
    assert 6000 <= timed_out <= 6000 + 1000 + 1000 * math.ceil(80_000_000 / 1_600_000)
    assert state.cart_counts < 0 < counts.value  # the i32 wrapped; the unwrapped did not


def test_byte_corrupter_hits_bytes_at_its_rate() -> None:
    corrupter = ByteCorrupter(0.01, random.Random(1))
    frame = codec.encode(p.State(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    changed = 0
    for _ in range(2000):
        out = corrupter.apply(frame)
        assert len(out) == len(frame)
        changed += sum(a != b for a, b in zip(out, frame, strict=True))
    n = 2000 * len(frame)
    assert changed == corrupter.corrupted
    assert abs(changed - 0.01 * n) < 5 * math.sqrt(n * 0.01 * 0.99)  # binomial, 5 sigma
    assert ByteCorrupter(0.0, random.Random(1)).apply(frame) == frame


def test_other_version_device() -> None:
    bench = Bench(version=2)
    seq = bench.send(p.Identify(0), version=2)
    replies, state = bench.tick()
    assert isinstance(replies[0], p.Identity) and replies[0].request_seq == seq
    seq = bench.send(p.Identify(0), version=1)
    out = bench.core.tick()
    assert out[0] == codec.encode(p.Nak(2, seq, p.MessageType.IDENTIFY,
                                        NakReason.WRONG_VERSION, 0, 2), version=2)


# -- the executable over a pty ------------------------------------------------------------------

STARTUP_S = 120.0  # importing numpy/scipy/control on a loaded 2-core machine
WAIT_S = 10.0
ARM_STATE_WITHIN_US = 10_000
"""An ARM names a STATE the host holds at most this long after the device sent it: the
device accepts one up to p.ARM_MAX_AGE_US (50 ms) old when the ARM arrives."""
CLOCK_STATES = 20
"""STATEs seen before the host trusts its estimate of the link's latency."""


@pytest.fixture(scope='module')
def rig_factory() -> Iterator[Callable[..., tuple[subprocess.Popen[str], str]]]:
    procs: list[subprocess.Popen[str]] = []

    def start(*args: str) -> tuple[subprocess.Popen[str], str]:
        proc = subprocess.Popen([sys.executable, '-m', 'cip_ros.tools.virtual_rig', *args],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], STARTUP_S)
        assert ready, 'virtual_rig printed no path'
        path = proc.stdout.readline().strip()
        assert path, proc.stderr.read() if proc.stderr else ''
        return proc, path

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


class Host:
    """A minimal host: the link, the newest STATE, requests with their replies."""

    def __init__(self, path: str, *, stale_after_ms: float = 1000.0) -> None:
        self.link = SerialLink(path, stale_after_ms=stale_after_ms)
        self.link.open()
        self.state: p.State | None = None
        self.state_rx_ns = 0
        self.events: list[LinkEvent] = []
        self.replies: list[p.Message] = []
        self.answered: dict[int, int] = {}  # COMMAND seq -> t_us of the STATE it answered
        self.device_us = Unwrapper()  # the STATEs' t_us
        self.states_seen = 0
        self.least_lag_us = math.inf  # rx - t_us of the promptest STATE: the link's latency

    def close(self) -> None:
        self.link.close()

    def poll(self, timeout_s: float = 0.05) -> p.Message | None:
        item = self.link.get(timeout_s)
        if item is None:
            return None
        rx_ns, message = item
        if isinstance(message, LinkEvent):
            self.events.append(message)
            return None
        if isinstance(message, p.State):
            self.state, self.state_rx_ns = message, rx_ns
            self.states_seen += 1
            lag_us = rx_ns // 1000 - self.device_us.update(message.t_us)
            self.least_lag_us = min(self.least_lag_us, lag_us)
        else:
            self.replies.append(message)
        return message

    def next_state(self) -> p.State:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            message = self.poll()
            if isinstance(message, p.State):
                return message
        raise AssertionError('no STATE')

    def fresh_state(self) -> p.State:
        self.link.drain()
        return self.next_state()

    def request(self, message: p.Message) -> p.Message:
        sent = self.link.send(message)
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            self.poll()
            for reply in self.replies:
                if getattr(reply, 'request_seq', None) == sent.seq:
                    self.replies.remove(reply)
                    return reply
        raise AssertionError(f'no reply to {message}')

    def configure(self, timeout_us: int = 100_000, mode: int = 0) -> None:
        reply = self.request(p.Configure(0, 84_000_000, 1_680_000, 1_680_000, timeout_us,
                                         mode))
        assert isinstance(reply, p.Ack), reply

    def state_age_us(self, state: p.State) -> float:
        """How long ago the device sent ``state``, on the device's clock, as of now.

        Device and host read the machine's monotonic clock, so a STATE's rx - t_us is the
        link's latency plus the time the STATE waited (the device late, the pty or the
        reader behind); the least one seen is the latency alone.
        """
        now_us = time.monotonic_ns() // 1000
        return now_us - self.least_lag_us - self.device_us.nearest(state.t_us)

    def young_state(self) -> p.State:
        """The next STATE at most ARM_STATE_WITHIN_US old, the link's latency known."""
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            state = self.next_state()
            if self.states_seen >= CLOCK_STATES and \
                    self.state_age_us(state) <= ARM_STATE_WITHIN_US:
                return state
        raise AssertionError(f'no STATE younger than {ARM_STATE_WITHIN_US} us in {WAIT_S} s')

    def retry(self, reason: str) -> None:
        """Try once more, noted with ``reason`` (graph_tools.note_retry), if the test may."""
        assert retries_left() > 0, f'{reason}, and this test has no retry left'
        note_retry(reason)

    def arm(self) -> p.Ack:
        """ARM naming a young STATE (young_state), so that it arrives in time.

        Only an ARM held up on its way (this process or the device not running for tens
        of milliseconds) is refused as stale; it is sent once more through the retry
        accounting, as often as the test may retry.
        """
        while True:
            reply = self.request(p.Arm(0, self.young_state().t_us))
            if isinstance(reply, p.Ack):
                return reply
            assert isinstance(reply, p.Nak) and reply.reason == NakReason.STALE_STATE, reply
            age = reply.detail - (1 << 32) if reply.detail >= 1 << 31 else reply.detail
            self.retry(f'ARM refused: the STATE it named was {age} us old at its arrival '
                       f'(at most {p.ARM_MAX_AGE_US} us)')

    def drive(self, rate: Callable[[p.State], int], until: Callable[[p.State], bool],
              timeout_us: int = 100_000, limit_s: float = 20.0,
              rearm_after_a_pause: bool = False) -> list[p.State]:
        """Answer every STATE with a COMMAND until ``until`` holds.

        ``rearm_after_a_pause``: when the device timed out because this process did not
        run for ``timeout_us`` (the machine is shared), arm it again, once, as a retry of
        the test (``retry``); for tests whose subject is not the timeout.
        """
        states: list[p.State] = []
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            message = self.poll()
            if not isinstance(message, p.State):
                continue
            states.append(message)
            if until(message):
                return states
            if rearm_after_a_pause and message.mode == DeviceMode.DISARMED and \
                    message.faults & Fault.COMMAND_TIMEOUT and message.rate_millisteps_s == 0:
                self.retry(f'the device timed out after a pause of this host (rx errors '
                           f'{message.rx_errors}): armed again')
                rearm_after_a_pause = False
                self.arm()
                continue
            sent = self.link.send(p.Command(0, rate(message),
                                            p.wrap_u32(message.t_us + timeout_us), message.seq))
            self.answered[sent.seq] = message.t_us
        last = states[-1] if states else None
        raise AssertionError(f'drive did not finish in {limit_s:g} s: {len(states)} STATEs, '
                             f'the last {last}')

    def latencies_us(self, states: list[p.State]) -> list[int]:
        """Sample latch -> COMMAND arrival, per spec section 7.6 (device clock)."""
        out = []
        for s in states:
            t_answered = self.answered.get(s.command_seq)
            if s.status & Status.COMMAND_APPLIED and t_answered is not None:
                out.append(p.diff_u32(s.command_rx_us, t_answered))
        return out


@pytest.fixture(scope='module')
def main_rig(rig_factory: Callable[..., tuple[subprocess.Popen[str], str]]) -> str:
    _, path = rig_factory('--initial', '0.3,0,0,0')
    return path


def test_identify_config_arm_and_stream(main_rig: str) -> None:
    host = Host(main_rig)
    try:
        with pytest.raises(LinkError, match='cannot open'):
            SerialLink(main_rig).open()  # the port is held exclusively
        identity = host.request(p.Identify(0))
        assert isinstance(identity, p.Identity)
        config = Config()
        assert (identity.cart_counts_per_m, identity.pendulum_counts_per_rev,
                identity.steps_per_m, identity.tick_us) == (
            config.encoder.cart_counts_per_m, config.encoder.pendulum_counts_per_rev,
            config.stepper.microsteps_per_m, 1000)
        nak = host.request(p.Configure(0, 84_000_000, 1_680_000, 1_680_000, 100, 0))
        assert isinstance(nak, p.Nak) and (nak.reason, nak.field_offset) == (
            NakReason.BAD_VALUE, 18)
        state = host.fresh_state()
        if not state.status & Status.CONFIGURED:
            nak = host.request(p.Arm(0, state.t_us))
            assert isinstance(nak, p.Nak) and nak.reason == NakReason.NOT_CONFIGURED
        host.configure()
        nak = host.request(p.Arm(0, p.wrap_u32(host.fresh_state().t_us - 200_000)))
        assert isinstance(nak, p.Nak) and nak.reason == NakReason.STALE_STATE
        start = host.fresh_state()
        start_ns = host.state_rx_ns
        gaps_before = host.link.counters().seq_gaps
        times = [start.t_us]
        seqs = [start.seq]
        while len(times) < 1000:
            state = host.next_state()
            times.append(state.t_us)
            seqs.append(state.seq)
        elapsed_s = (host.state_rx_ns - start_ns) / 1e9
        assert all(p.diff_u32(b, a) == 1000 for a, b in zip(times, times[1:], strict=False))
        assert all(p.diff_u32(b, a) == 1 for a, b in zip(seqs, seqs[1:], strict=False))
        assert host.link.counters().seq_gaps == gaps_before
        # ~1 kHz on the host clock too; wide bounds for a loaded machine.
        assert 0.4 < 999 / 1000 / elapsed_s < 2.5
        assert host.link.counters().bad_frames == 0
    finally:
        host.close()


def test_commands_move_the_cart_and_the_timeout_stops_it(main_rig: str) -> None:
    host = Host(main_rig)
    try:
        host.configure(timeout_us=100_000)
        host.arm()
        start = host.fresh_state().steps_total
        rate = -20_000_000  # -0.25 m/s
        states = host.drive(lambda s: rate, lambda s: s.steps_total < start - 6000)
        # Steps issued between STATEs equal the rate held in between (1 ms), +-1 step.
        for a, b in zip(states, states[1:], strict=False):
            if p.diff_u32(b.seq, a.seq) == 1 and b.t_us - a.t_us == 1000:
                assert abs((b.steps_total - a.steps_total) - a.rate_millisteps_s * 1e-6) <= 1
        first, last = states[0], states[-1]
        moved = last.steps_total - first.steps_total
        assert moved < -5000
        assert abs((last.cart_counts - first.cart_counts) - moved) <= 2
        # Now silence: the device's timeout ramps the cart to rest, outputs off.
        sent_ns = time.monotonic_ns()
        last_command_rx = last.command_rx_us
        deadline = time.monotonic() + WAIT_S
        stopped = None
        while time.monotonic() < deadline:
            message = host.poll()
            if isinstance(message, p.State):
                last_command_rx = message.command_rx_us
                if message.mode == DeviceMode.DISARMED:
                    stopped = message
                    break
        assert stopped is not None
        waited_s = (time.monotonic_ns() - sent_ns) / 1e9
        v_m_s, a_m_s2 = abs(rate) / 1000 / STEPS_PER_M, 1_680_000 / STEPS_PER_M
        assert waited_s < 0.1 + v_m_s / a_m_s2 + 2.0  # host clock: generous margin
        in_device_us = p.diff_u32(stopped.t_us, last_command_rx)  # device clock: exact
        assert 100_000 <= in_device_us <= 100_000 + 1000 + 1000 * math.ceil(
            abs(rate) / 1_680_000)
        assert stopped.faults & Fault.COMMAND_TIMEOUT
        assert stopped.rate_millisteps_s == 0 and not stopped.status & Status.OUTPUTS_ENABLED
        later = host.next_state()
        assert later.steps_total == stopped.steps_total
    finally:
        host.close()


def test_end_stop_stops_the_cart_whatever_the_host_says(main_rig: str) -> None:
    host = Host(main_rig)
    try:
        host.configure(timeout_us=100_000, mode=p.EndStopMode.STOP)
        host.arm()
        rate = 40_000_000  # +0.5 m/s, towards the end stop at +0.5 m
        states = host.drive(lambda s: rate, lambda s: bool(s.faults & Fault.END_STOP),
                            rearm_after_a_pause=True)
        hit = states[-1]
        assert hit.mode == DeviceMode.DISARMED and hit.status & Status.END_STOP_POS
        after = host.drive(lambda s: rate, lambda s: p.diff_u32(s.t_us, hit.t_us) >= 100_000)
        end = after[-1]
        assert end.cart_counts == hit.cart_counts and end.steps_total == hit.steps_total
        assert p.wrap_u32(end.commands_dropped - hit.commands_dropped) >= 50
        assert 0.5 <= end.cart_counts / 80_000 <= 0.5 + 0.5 * 0.001 + 2 / 80_000
        host.arm()  # on the switch: allowed, but not towards it
        blocked = host.drive(lambda s: rate, lambda s: bool(s.status & Status.DIRECTION_BLOCKED))
        assert blocked[-1].rate_millisteps_s == 0
        away = host.drive(lambda s: -rate, lambda s: s.cart_counts < hit.cart_counts - 800)
        assert away[-1].mode == DeviceMode.ARMED
        ack = host.request(p.Disarm(0))
        assert isinstance(ack, p.Ack)
        ramp = host.drive(lambda s: -rate, lambda s: s.mode == DeviceMode.DISARMED)
        assert any(s.mode == DeviceMode.RAMPING for s in ramp)
        assert ramp[-1].rate_millisteps_s == 0
    finally:
        host.close()


def test_faulty_driver_wrong_resolution_wraps_and_link(
        rig_factory: Callable[..., tuple[subprocess.Popen[str], str]], tmp_path: Path) -> None:
    link = tmp_path / 'rig'
    proc, path = rig_factory('--delay-ms', '3', '--driver-fault-at', '0',
                             '--driver-fault-clear-at', '1.5',
                             '--report-cart-counts-per-m', '40000', '--start-time-us',
                             str(2**32 - 1_200_000), '--cart-count-offset', str(2**31 - 100),
                             '--initial', '0,0,0,0', '--link', str(link))
    assert path == str(link) and link.is_symlink()
    host = Host(path)
    try:
        identity = host.request(p.Identify(0))
        assert isinstance(identity, p.Identity) and identity.cart_counts_per_m == 40_000
        host.configure()  # accepted in FAULT
        state = host.fresh_state()
        assert state.mode == DeviceMode.FAULT and state.status & Status.DRIVER_FAULT
        nak = host.request(p.Arm(0, state.t_us))
        assert isinstance(nak, p.Nak) and nak.reason == NakReason.FAULT_ACTIVE
        times, counts = Unwrapper(), Unwrapper(signed=True)
        raw_times = []
        while True:
            state = host.next_state()
            raw_times.append(state.t_us)
            times.update(state.t_us)
            counts.update(state.cart_counts)
            if state.mode == DeviceMode.DISARMED:
                break
        assert state.faults & Fault.DRIVER_FAULT  # latched until an ARM
        assert host.arm().request_type == p.MessageType.ARM
        states = host.drive(lambda s: 8_000_000, lambda s: s.steps_total > 1200)
        for s in states:
            counts.update(s.cart_counts)
            times.update(s.t_us)
            raw_times.append(s.t_us)
        assert states[-1].faults == 0
        latencies = host.latencies_us(states)
        assert len(latencies) > 100 and min(latencies) >= 3000  # the device's added delay
        assert min(raw_times) < 1_000_000 < 2**32 - 1_000_000 < max(raw_times)  # t_us wrapped
        assert states[-1].cart_counts < 0 < 2**31 < counts.value  # the i32 wrapped
        assert times.value > 2**32
    finally:
        host.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    assert not link.exists() and not link.is_symlink()


def test_faults_are_counted_and_the_link_recovers(
        rig_factory: Callable[..., tuple[subprocess.Popen[str], str]]) -> None:
    proc, path = rig_factory('--corrupt', '0.0005', '--corrupt-rx', '0.002', '--drop', '0.01',
                             '--seed', '3', '--stall', '0.8,300', '--disconnect-after', '2.5',
                             '--stats')
    host = Host(path, stale_after_ms=100.0)
    try:
        deadline = time.monotonic() + 2.5 + WAIT_S
        while not any(e.kind == 'lost' for e in host.events):
            assert time.monotonic() < deadline, 'the disconnect was not reported'
            message = host.poll(0.2)
            if isinstance(message, p.State):
                host.link.send(p.Ping(0))  # the device sees corrupted bytes of these
        c = host.link.counters()
        kinds = [e.kind for e in host.events]
        assert c.crc_errors + c.framing_errors > 0  # corrupted bytes were counted...
        assert c.states_rx > 500  # ...and frames kept decoding around them
        assert c.seq_gaps > 0 and c.frames_lost >= 300  # drops, and the 300 ms stall
        assert 'stale' in kinds and 'resumed' in kinds
        assert kinds.index('stale') < kinds.index('resumed') < kinds.index('lost')
        assert host.state is not None and host.state.rx_errors > 0
    finally:
        host.close()
    assert proc.wait(timeout=30) == 0
    assert proc.stderr is not None
    stats = proc.stderr.read()
    assert 'corrupted' in stats and 'late' in stats


def test_other_protocol_version_is_reported(
        rig_factory: Callable[..., tuple[subprocess.Popen[str], str]]) -> None:
    proc, path = rig_factory('--protocol-version', '2')
    host = Host(path)
    try:
        deadline = time.monotonic() + WAIT_S
        while not any(e.kind == 'version' for e in host.events) and \
                time.monotonic() < deadline:
            assert host.poll() is None  # nothing decodes
        version = [e for e in host.events if e.kind == 'version']
        assert version, host.events
        assert 'protocol version 2' in version[0].detail
        assert host.link.counters().version_errors > 0
    finally:
        host.close()
    v2 = SerialLink(path, version=2, stale_after_ms=0.0)
    v2.open()
    try:
        sent = v2.send(p.Identify(0))
        deadline = time.monotonic() + WAIT_S
        identity = None
        while identity is None and time.monotonic() < deadline:
            item = v2.get(0.05)
            if item and isinstance(item[1], p.Identity) and item[1].request_seq == sent.seq:
                identity = item[1]
        assert identity is not None
    finally:
        v2.close()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 0


def test_bad_options_exit_2() -> None:
    out = subprocess.run([sys.executable, '-m', 'cip_ros.tools.virtual_rig', '--scenario',
                          'nonexistent'], capture_output=True, text=True, timeout=STARTUP_S)
    assert out.returncode == 2
    assert "scenario 'nonexistent' is not defined" in out.stderr
    assert 'Traceback' not in out.stderr
    assert os.path.sep not in out.stdout
