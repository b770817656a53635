"""The reference firmware in C (``firmware/``): its unit tests, then the harness over a pty.

The C unit tests (codec against the golden vectors, fuzz, state machine, timeout and
ramp, step generator, end stops, counter wrap) are built with the system compiler in a
temporary directory, under AddressSanitizer and UBSan, and must all pass. The C codec
is then compared with the Python codec on random and corrupted frames. Last,
``cip_harness`` (the firmware core on a pseudo-terminal with a simulated rig) is
driven with ``SerialLink`` and the Python codec, as a host drives a real device, and
checked by the conformance kit of ``rig_check``.

Timing: the machine is shared (2 cores, load 4-5 from other work) and not real-time, so
the pty tests count frames and read the device's own clock in the STATE stream; every
wait on host time has a limit of seconds (``WAIT_S``) and only ends a test that is
already failing.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import contextlib
import dataclasses
import math
from pathlib import Path
import random
import re
import shutil
import subprocess
import threading
import time
from typing import Any

import pytest
import serial  # type: ignore[import-untyped]

from cip_ros.core.config import Config
from cip_ros.core.controllers import make_controller
from cip_ros.core.estimation import make_estimator
from cip_ros.core.plant import CartPendulumPlant
from cip_ros.core.records import EncoderCounts, PlantState
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import StepperDriver
from cip_ros.device import codec
from cip_ros.device import protocol as p
from cip_ros.device.conformance import PASS, Plan, run_checks, SKIP
from cip_ros.device.errors import ProtocolError
from cip_ros.device.link import LinkEvent, SerialLink
from cip_ros.device.protocol import DeviceMode, Fault, NakReason, Status

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / 'firmware'
VECTORS = ROOT / 'test' / 'data' / 'device_protocol_vectors.txt'
WAIT_S = 30.0
"""Longest wait for something the device does within milliseconds (a loaded machine)."""
EXCHANGES = 10_000
R_HALF = 40_000_000
"""0.5 m/s at 80000 steps/m, in millisteps/s."""
A_DEFAULT = 1_600_000
"""20 m/s^2 at 80000 steps/m, in steps/s^2 (millisteps/s per tick)."""


@pytest.fixture(scope='module')
def build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C tests, the harness and the codec tool, built out of tree."""
    if shutil.which('make') is None or shutil.which('cc') is None:
        pytest.fail('make and a C compiler (cc) are needed: apt-get install gcc make')
    out = tmp_path_factory.mktemp('firmware-build')
    done = subprocess.run(['make', '-C', str(FIRMWARE), f'BUILD={out}', '-j2', 'tests',
                           'harness', 'codec-tool'], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def test_c_unit_tests(build: Path) -> None:
    done = subprocess.run([str(build / 'cip_tests'), '--vectors', str(VECTORS)],
                          capture_output=True, text=True, timeout=300)
    report = done.stdout + done.stderr
    assert done.returncode == 0, report
    summary = re.search(r'^(\d+) passed, (\d+) failed$', done.stdout, re.MULTILINE)
    assert summary is not None, report
    assert int(summary.group(2)) == 0 and int(summary.group(1)) >= 40, report
    assert re.search(r'^vectors: (\d+) valid, (\d+) invalid$', done.stdout, re.MULTILINE)


# -- the C codec against the Python codec ---------------------------------------------------


def _random_message(rng: random.Random) -> p.Message:
    message_type = rng.choice(list(p.MessageType))
    values: list[object] = [rng.getrandbits(32)]
    for field in p.LAYOUTS[message_type]:
        if field.code == '16s':
            values.append(''.join(chr(rng.randrange(0x20, 0x7F))
                                  for _ in range(rng.randrange(17))))
            continue
        bits = {'B': 8, 'H': 16, 'I': 32, 'i': 32}[field.code]
        value = rng.getrandbits(bits)
        if rng.random() < 0.3:  # zero bytes exercise COBS
            value &= rng.choice((0xFF00FF00, 0x00FF00FF, 0xFF, 0)) & ((1 << bits) - 1)
        values.append(p.wrap_i32(value) if field.code == 'i' else value)
    return p.MESSAGE_CLASSES[message_type](*values)  # type: ignore[arg-type]


def _vector_fields(message: p.Message) -> str:
    message_type = p.MESSAGE_TYPES[type(message)]
    parts = [message_type.name, f'seq={message.seq}']
    for field, value in zip(p.LAYOUTS[message_type], message[1:], strict=True):
        if field.code == '16s':
            value = str(value).encode('ascii').ljust(16, b'\0').hex()
        parts.append(f'{field.name}={value}')
    return ' '.join(parts)


def _corrupt(frame: bytes, rng: random.Random) -> bytes:
    data = bytearray(frame)
    kind = rng.randrange(5)
    if kind == 0:
        for _ in range(rng.randrange(1, 4)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif kind == 1:
        data.insert(rng.randrange(len(data) + 1), rng.randrange(256))
    elif kind == 2:
        del data[rng.randrange(len(data))]
    elif kind == 3:
        data = data[:rng.randrange(len(data))]
    else:
        data = bytearray(rng.randbytes(rng.randrange(260)))
    return bytes(data)


def test_c_codec_agrees_with_python_codec(build: Path) -> None:
    rng = random.Random(20240611)
    messages = [_random_message(rng) for _ in range(2000)]
    frames = [codec.encode(m)[:-1] for m in messages]
    corrupted = [_corrupt(f, rng) for f in frames]
    lines = [f'D {f.hex()}' for f in frames + corrupted]
    lines += [f'E {_vector_fields(m)}' for m in messages]
    done = subprocess.run([str(build / 'cip_codec_tool')], input='\n'.join(lines) + '\n',
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    answers = done.stdout.splitlines()
    assert len(answers) == len(lines)
    decoded, encoded = answers[:2 * len(frames)], answers[2 * len(frames):]
    mismatches = []
    for frame, answer in zip(frames + corrupted, decoded, strict=True):
        try:
            want = 'OK ' + _vector_fields(codec.decode(frame))
        except ProtocolError as err:
            want = f'ERR {type(err).__name__}'
        if answer != want:
            mismatches.append((frame.hex(), answer, want))
    for message, answer in zip(messages, encoded, strict=True):
        if answer != codec.encode(message).hex():
            mismatches.append((repr(message), answer, codec.encode(message).hex()))
    assert not mismatches, mismatches[:5]
    # The corrupted set holds every error class the decoder can name.
    classes = {a.split()[1] for a in decoded if a.startswith('ERR')}
    assert {'FramingError', 'CrcError'} <= classes


# -- the harness over a pseudo-terminal ---------------------------------------------------


@dataclasses.dataclass
class Harness:
    """A running ``cip_harness`` and its pty path."""

    process: subprocess.Popen[str]
    path: str
    stats: dict[str, float] = dataclasses.field(default_factory=dict)


@contextlib.contextmanager
def harness(build: Path, *args: str) -> Iterator[Harness]:
    """Run the harness (at most 120 s) and parse its counters when it ends."""
    process = subprocess.Popen([str(build / 'cip_harness'), '--stats', '--duration', '120',
                                *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    try:
        assert process.stdout is not None
        path = process.stdout.readline().strip()
        assert path, process.communicate(timeout=10)[1]
        h = Harness(process, path)
        yield h
    finally:
        if process.poll() is None:
            process.terminate()
        _, err = process.communicate(timeout=10)
    assert process.returncode == 0, err
    match = re.search(r'cip_harness: (.*)$', err, re.MULTILINE)
    assert match is not None, err
    words = match.group(1).split()
    h.stats = {k: float(v) for k, v in zip(words[::2], words[1::2], strict=True)}


class Host:
    """A host on ``SerialLink``: STATEs kept, requests matched to their replies.

    ``answer`` is called in the link's reader thread for every STATE while set and may
    return a rate (millisteps/s) to COMMAND at once, answering that STATE.
    """

    def __init__(self, path: str, *, open_serial: Callable[..., Any] | None = None) -> None:
        self.states: list[p.State] = []
        self.replies: list[p.Message] = []
        self.events: list[LinkEvent] = []
        self.answer: Callable[[p.State], int | None] | None = None
        self.commands: dict[int, tuple[int, int]] = {}  # seq -> (state_seq, expires_us)
        self.validity_us = 20_000
        self._cond = threading.Condition()
        self.link = SerialLink(path, on_item=self._on_item, open_serial=open_serial)

    def _on_item(self, rx_ns: int, item: p.Message | LinkEvent) -> None:
        if isinstance(item, p.State):
            answer = self.answer
            rate = answer(item) if answer is not None else None
            if rate is not None:
                expires = p.wrap_u32(item.t_us + self.validity_us)
                sent = self.link.send(p.Command(0, rate, expires, item.seq))
                self.commands[sent.seq] = (item.seq, expires)
        with self._cond:
            if isinstance(item, p.State):
                self.states.append(item)
            elif isinstance(item, LinkEvent):
                self.events.append(item)
            else:
                self.replies.append(item)
            self._cond.notify_all()

    def wait_state(self, check: Callable[[p.State], object], after: int = 0) -> p.State:
        """The first STATE from index ``after`` on that passes ``check``."""
        deadline = time.monotonic() + WAIT_S
        with self._cond:
            while True:
                for s in self.states[after:]:
                    if check(s):
                        return s
                after = max(after, len(self.states))
                left = deadline - time.monotonic()
                assert left > 0, f'no such STATE within {WAIT_S} s; last {self.states[-1:]}'
                self._cond.wait(left)

    def request(self, message: p.Message, tries: int = 1) -> p.Message:
        """Send a request (retried after 100 ms, as 7.3 says) and return its reply."""
        for _ in range(tries):
            seq = self.link.send(message).seq
            deadline = time.monotonic() + (0.1 if tries > 1 else WAIT_S)
            with self._cond:
                while time.monotonic() < deadline:
                    for r in self.replies:
                        if getattr(r, 'request_seq', None) == seq:
                            return r
                    self._cond.wait(max(0.0, deadline - time.monotonic()))
        raise AssertionError(f'no reply to {message!r} after {tries} tries')

    def wait_reply(self, request_seq: int) -> p.Message:
        """The reply naming ``request_seq``."""
        deadline = time.monotonic() + WAIT_S
        with self._cond:
            while True:
                for r in self.replies:
                    if getattr(r, 'request_seq', None) == request_seq:
                        return r
                left = deadline - time.monotonic()
                assert left > 0, f'no reply to seq {request_seq} within {WAIT_S} s'
                self._cond.wait(left)

    def fresh_state(self) -> p.State:
        n = len(self.states)
        return self.wait_state(lambda s: True, after=n)

    def configure(self, *, accel: int = 16_000_000, decel: int = 16_000_000,
                  timeout_us: int = 20_000, end_stop_mode: int = 0) -> None:
        ack = self.request(p.Configure(0, 84_000_000, accel, decel, timeout_us,
                                       end_stop_mode))
        assert isinstance(ack, p.Ack) and ack.request_type == p.MessageType.CONFIG, ack

    def arm(self) -> p.Ack:
        """ARM on a fresh STATE, again on a newer one after a STALE_STATE (7.2).

        The device refuses a STATE older than 50 ms, which a late host thread sends.
        """
        for _ in range(10):
            reply = self.request(p.Arm(0, self.fresh_state().t_us))
            if not (isinstance(reply, p.Nak) and reply.reason == NakReason.STALE_STATE):
                break
        assert isinstance(reply, p.Ack) and reply.request_type == p.MessageType.ARM, reply
        return reply

    def index(self) -> int:
        with self._cond:
            return len(self.states)


def _identify(host: Host) -> None:
    identity = host.request(p.Identify(0))
    assert isinstance(identity, p.Identity), identity
    assert identity.firmware_id == 'cip-fw-harness'
    assert (identity.tick_us, identity.cart_counts_per_m, identity.pendulum_counts_per_rev,
            identity.steps_per_m) == (1000, 80_000, 1024, 80_000)
    assert identity.min_command_timeout_us >= 2000
    assert host.link.counters().version_errors == 0


def test_harness_balances_over_10000_exchanges(build: Path) -> None:
    """IDENTIFY, CONFIG, ARM, 10000 STATE/COMMAND exchanges closing the loop, DISARM.

    The host is the project's own loop (estimator, controller, stepper driver of
    ``Config()``) answering every STATE from the link's reader thread. (A host that
    falls behind answers a backlog of STATEs at once; beyond the device's 16-frame queue
    those COMMANDs are dropped and counted in ``rx_errors``, which is not a CRC error,
    so the device side is checked with the harness's own count of bad frames.) The pendulum is
    held at 0.05 rad until ARM (the paper's clamp), then the controller balances it
    through the firmware. The STATE stream must have no gap and no CRC error, the host's
    frames none at the device, the pendulum counts must follow the Python plant fed with
    the reported rates, and steps issued must match the cart encoder.
    """
    theta0 = 0.05
    with harness(build, '--initial', f'0,0,{theta0},0', '--clamp') as h:
        config = Config()
        encoders = Encoders(config.encoder)
        estimator = make_estimator(config.model, config.estimator, config.encoder,
                                   config.dt_s)
        controller = make_controller(config.controller.controller_type, config.model,
                                     config.controller, config.dt_s)
        stepper = StepperDriver(config.stepper, config.dt_s)
        applied = [0.0]
        sent = [0]

        def control(state: p.State) -> int | None:
            if state.mode != DeviceMode.ARMED or sent[0] >= EXCHANGES:
                return None
            positions = encoders.to_positions(EncoderCounts(state.cart_counts,
                                                            state.pendulum_counts))
            estimate = estimator.update(positions, applied[0])
            out = stepper.command(controller.step(estimate).acceleration_m_s2)
            applied[0] = out.applied_acceleration_m_s2
            sent[0] += 1
            return round(out.step_rate_hz * 1000.0)

        host = Host(h.path)
        # A long command timeout: the host is a Python thread on a shared machine that
        # may not run for tens of milliseconds (the device would rightly stop the cart).
        host.validity_us = 200_000
        with host.link:
            _identify(host)
            host.configure(timeout_us=200_000)
            before = host.link.counters()
            host.answer = control
            ack = host.arm()
            assert isinstance(ack, p.Ack)
            host.wait_state(lambda s: sent[0] >= EXCHANGES)
            host.answer = None
            disarm = host.request(p.Disarm(0))
            assert isinstance(disarm, p.Ack), disarm
            final = host.wait_state(lambda s: s.mode == DeviceMode.DISARMED,
                                    after=host.index())
            after = host.link.counters()
    states = host.states
    for name in ('seq_gaps', 'frames_lost', 'crc_errors', 'framing_errors', 'overlong',
                 'duplicates', 'reordered', 'version_errors', 'length_errors'):
        assert getattr(after, name) == getattr(before, name), (name, before, after)
    assert after.frames_tx >= EXCHANGES + 4 and after.write_errors == 0
    # The device side: every host frame arrived, in order and intact.
    assert h.stats['host_seq_gaps'] == 0 and h.stats['host_bad_frames'] == 0, h.stats
    assert h.stats['host_frames'] == after.frames_tx, h.stats
    armed = [s for s in states if s.mode == DeviceMode.ARMED]
    assert len(armed) >= EXCHANGES
    assert all(s.faults == 0 for s in armed)
    # Every COMMAND is accounted for: applied at a tick, dropped as not the newest of its
    # tick (6.4), or beyond the receive queue (rx_errors; no frame was corrupted).
    applied_ticks = sum(1 for s in states if s.status & Status.COMMAND_APPLIED)
    assert applied_ticks + final.commands_dropped + final.rx_errors == EXCHANGES
    # One step per count (80000 of each per metre), cart started at 0: they agree exactly.
    assert all(s.cart_counts == s.steps_total for s in states)
    # Balanced: the last 5 s within 3 counts (0.018 rad) of upright, the cart off the stops.
    tail = armed[-5000:]
    assert max(abs(s.pendulum_counts) for s in tail) <= 3
    assert max(abs(s.cart_counts) for s in armed) < 0.5 * 80_000
    # The harness's pendulum is the Python plant, replayed with the reported rates.
    first = next(i for i, s in enumerate(states) if s.mode == DeviceMode.ARMED)
    plant_params = dataclasses.replace(config.plant,
                                       inertia_kg_m2=0.188 * 0.34**2 / 3.0)
    plant = CartPendulumPlant(plant_params, config.stepper, 1e-3,
                              PlantState(0.0, 0.0, theta0, 0.0))
    differ = 0
    replayed = 0
    for prev, s in zip(states[first - 1:], states[first:], strict=False):
        if p.diff_u32(s.t_us, prev.t_us) != 1000:
            break  # a lost STATE (none is expected): the replay cannot go on
        differ += encoders.read(plant.state).pendulum_counts != s.pendulum_counts
        plant.advance(s.rate_millisteps_s / 1000.0, s.steps_total)
        replayed += 1
    assert replayed >= EXCHANGES and differ == 0, (replayed, differ)


def _rates_answer(rate: list[int | None],
                  for_us: int | None = None) -> Callable[[p.State], int | None]:
    """An ``answer`` for ``Host``: ``rate[0]`` to ARMED STATEs (None: silent).

    With ``for_us``, only for that long of device time after the first ARMED STATE.
    """
    first: list[int] = []

    def answer(state: p.State) -> int | None:
        if state.mode != DeviceMode.ARMED or rate[0] is None:
            return None
        if for_us is not None:
            if not first:
                first.append(state.t_us)
            if p.diff_u32(state.t_us, first[0]) >= for_us:
                return None
        return rate[0]
    return answer


def test_harness_command_timeout_and_end_stop(build: Path) -> None:
    """The host stops commanding a moving cart; later the cart runs into an end stop.

    The timeout is checked against the closed forms of 6.5 from what the STATE stream
    reports (the last COMMAND's arrival, the rate when the ramp began), so a host
    thread that is late on the shared machine changes the numbers, not the verdict.
    """
    with harness(build, '--pendulum', 'fixed', '--end-stop-m', '0.1') as h:
        host = Host(h.path)
        rate: list[int | None] = [R_HALF]
        with host.link:
            host.configure(accel=A_DEFAULT, decel=A_DEFAULT, timeout_us=20_000)
            # 0.5 m/s is reached after 25 ticks at 20 m/s^2; 60 ms of COMMANDs, then none.
            host.answer = _rates_answer(rate, for_us=60_000)
            host.arm()
            start = host.index()
            rest = host.wait_state(lambda s: s.mode == DeviceMode.DISARMED, after=start)
            stopped_at = host.states.index(rest)
            host.wait_state(lambda s: True, after=stopped_at + 20)
            states = host.states[start:stopped_at + 20]

            # The timeout: the first tick at or after the last COMMAND's deadline.
            last_applied = max(s.command_seq for s in states)
            _, expires = host.commands[last_applied]
            rx_last = next(s.command_rx_us for s in states if s.command_seq == last_applied)
            deadline = min(p.wrap_u32(rx_last + 20_000), expires,
                           key=lambda t: p.diff_u32(t, rx_last))
            ramp = [s for s in states if s.mode == DeviceMode.RAMPING]
            assert ramp, states[-30:]
            assert 0 <= p.diff_u32(ramp[0].t_us, deadline) < 1000
            assert ramp[0].faults & Fault.COMMAND_TIMEOUT
            # The ramp: from the rate r0 of the last ARMED tick, decel per tick, to 0.
            r0 = states[states.index(ramp[0]) - 1].rate_millisteps_s
            assert r0 >= 10 * A_DEFAULT  # the cart was moving (>= 0.2 m/s)
            n = math.ceil(r0 / A_DEFAULT)
            assert [s.rate_millisteps_s for s in ramp + [rest]] == [
                max(r0 - k * A_DEFAULT, 0) for k in range(1, n + 1)]
            assert [p.diff_u32(s.t_us, ramp[0].t_us) for s in ramp + [rest]] == [
                1000 * k for k in range(n)]  # one STATE per tick, none lost
            assert rest.mode == DeviceMode.DISARMED
            assert not rest.status & Status.OUTPUTS_ENABLED
            bound = p.wrap_u32(rx_last + 20_000 + 1000 + n * 1000)  # 6.5
            assert p.diff_u32(rest.t_us, bound) <= 0
            after_rest = states[states.index(rest):]
            assert len({s.cart_counts for s in after_rest}) == 1  # the cart is at rest
            assert all(s.steps_total == s.cart_counts for s in states)
            assert 0 < rest.cart_counts < 0.1 * 80_000

            # End stop at +0.1 m, STOP mode: rate 0 and DISARMED at the first tick on it.
            host.configure(accel=A_DEFAULT, decel=A_DEFAULT, timeout_us=200_000)
            host.validity_us = 200_000
            host.answer = _rates_answer(rate)
            host.arm()
            hit = host.wait_state(lambda s: s.faults & Fault.END_STOP, after=host.index())
            i = host.states.index(hit)
            before = host.states[i - 1]
            assert hit.status & Status.END_STOP_POS and before.rate_millisteps_s > 0
            assert not before.status & Status.END_STOP_POS
            assert (hit.mode, hit.rate_millisteps_s) == (DeviceMode.DISARMED, 0)
            assert hit.cart_counts >= 0.1 * 80_000
            # On the switch: ARM is accepted, motion into it blocked, away allowed.
            host.arm()
            blocked = host.wait_state(lambda s: s.status & Status.DIRECTION_BLOCKED,
                                      after=host.index())
            assert blocked.rate_millisteps_s == 0 and blocked.mode == DeviceMode.ARMED
            rate[0] = -R_HALF
            host.wait_state(lambda s: not s.status & Status.END_STOP_POS and
                            s.rate_millisteps_s < 0, after=host.index())
            rate[0] = None
            host.request(p.Disarm(0))
    assert h.stats['host_seq_gaps'] == 0 and h.stats['host_bad_frames'] == 0, h.stats


def test_harness_refuses_version_2_and_resynchronises(build: Path) -> None:
    """A version-2 frame is NAKed; random bytes into the pty; the link recovers."""
    ports: list[Any] = []

    def open_serial(port: str, baudrate: int, timeout_s: float, write_timeout_s: float) -> Any:
        ports.append(serial.Serial(port=port, baudrate=baudrate, timeout=timeout_s,
                                   write_timeout=write_timeout_s, exclusive=True))
        return ports[-1]

    rng = random.Random(7)
    with harness(build, '--pendulum', 'fixed') as h:
        host = Host(h.path, open_serial=open_serial)
        with host.link:
            _identify(host)
            ports[0].write(codec.encode(p.Ping(0), seq=4242, version=2))
            nak = host.wait_reply(4242)
            assert isinstance(nak, p.Nak), nak
            assert (nak.request_type, nak.reason, nak.detail, nak.field_offset) == (
                p.MessageType.PING, NakReason.WRONG_VERSION, 1, 0)
            errors_before = host.fresh_state().rx_errors
            # 4 kB of noise with about one 0x00 in 40 bytes, and long runs without one.
            noise = bytearray(rng.randbytes(4096))
            for k in range(len(noise)):
                if noise[k] == 0 or rng.random() < 0.025:
                    noise[k] = 0 if k < 3000 else 0x55
            ports[0].write(bytes(noise))
            ping = host.request(p.Ping(0), tries=5)
            assert isinstance(ping, p.Ack) and ping.request_type == p.MessageType.PING
            errors_after = host.fresh_state().rx_errors
            assert p.wrap_u32(errors_after - errors_before) & 0xFFFF >= 20
            # After the resynchronisation commands are applied again.
            host.configure(timeout_us=200_000)
            host.validity_us = 200_000
            host.answer = _rates_answer([1_000_000])
            host.arm()
            start = host.index()
            host.wait_state(lambda s: True, after=start + 300)
            host.answer = None
            window = host.states[start:start + 300]
            assert all(s.mode == DeviceMode.ARMED for s in window)
            assert sum(1 for s in window if s.status & Status.COMMAND_APPLIED) >= 200
            counters = host.link.counters()
            assert counters.crc_errors == counters.framing_errors == counters.seq_gaps == 0


def test_harness_driver_fault_and_stall(build: Path) -> None:
    """A driver fault stops the cart at once; so does the timeout behind a stall.

    A stalled transmitter leaves the host without STATEs, so it sends no COMMANDs, and
    the device's own command timeout stops the cart.
    """
    with harness(build, '--pendulum', 'fixed', '--driver-fault-at', '1.0',
                 '--driver-fault-clear-at', '2.0', '--stall', '3.5,200') as h:
        host = Host(h.path)
        rate: list[int | None] = [R_HALF // 4]
        host.validity_us = 100_000  # shorter than the stall, longer than a late host
        with host.link:
            host.configure(timeout_us=100_000)
            host.answer = _rates_answer(rate)
            host.arm()
            moving = host.wait_state(lambda s: s.rate_millisteps_s == R_HALF // 4)
            assert moving.mode == DeviceMode.ARMED
            fault = host.wait_state(lambda s: s.mode == DeviceMode.FAULT)
            assert fault.rate_millisteps_s == 0 and fault.faults & Fault.DRIVER_FAULT
            assert fault.status & Status.DRIVER_FAULT
            assert not fault.status & Status.OUTPUTS_ENABLED
            nak = host.request(p.Arm(0, host.fresh_state().t_us))
            assert isinstance(nak, p.Nak) and nak.reason == NakReason.FAULT_ACTIVE, nak
            clear = host.wait_state(lambda s: s.mode == DeviceMode.DISARMED,
                                    after=host.states.index(fault))
            assert clear.faults & Fault.DRIVER_FAULT  # latched until the next ARM
            rate[0] = R_HALF // 8
            host.arm()
            stall = host.wait_state(lambda s: s.mode == DeviceMode.DISARMED,
                                    after=host.index())
            before = host.states[host.states.index(stall) - 1]
        events = [e.kind for e in host.events]
    # The STATEs sent during the stall were lost: the host saw a gap and went stale, and
    # the first STATE after it shows the device already stopped by its own timeout.
    assert 'stale' in events and 'resumed' in events, events
    assert p.diff_u32(stall.seq, before.seq) > 100
    assert stall.faults & Fault.COMMAND_TIMEOUT
    assert before.mode == DeviceMode.ARMED and stall.rate_millisteps_s == 0
    assert h.stats['tx_discarded_bytes'] > 0



class _NoOperator:
    """rig_check without a person: it confirms, and is never asked to act (no --interactive)."""

    def confirm(self, question: str) -> bool:
        return True

    def tell(self, instruction: str) -> None:
        raise AssertionError(f'asked without --interactive: {instruction}')


def test_rig_check_passes_against_the_harness(build: Path) -> None:
    """The conformance kit of docs/device_protocol.md against the C firmware, motion included.

    The two checks that need an operator are the only ones skipped.
    """
    with harness(build, '--pendulum', 'fixed') as h:
        results, identity = run_checks(h.path, Plan(Config(), 0.02), _NoOperator())
    report = '\n'.join(c.line() for c in results)
    assert identity is not None and identity.firmware_id == 'cip-fw-harness'
    assert all(c.verdict == PASS for c in results if c.section not in ('5.2', '6.1')), report
    skipped = [(c.section, c.verdict) for c in results if c.verdict == SKIP]
    assert skipped == [('5.2', SKIP), ('6.1', SKIP)], report
    assert len(results) >= 30
