"""The rig bridge's ROS-free side: its checks, the calibration, and a session over a real pty.

The checks are tested against closed forms (the CONFIG the spec's rule 7.3 gives, the
reach of a rate limit) and against an independent producer of commands, the core's
``StepperDriver``. The session tests run the virtual device's own loop
(``VirtualRig``) in a thread of the test process on a pseudo-terminal of its own, and
check what the session says against the device's own state (its plant, its counters):
counts and steps across the 32-bit wrap, stamps, the idle timeout and re-arm, the
refusals, a lost port, an end stop. Waits poll with deadlines of seconds, generous for
a shared two-core machine; ``rig.lost_after_s`` is 1 s here for the same reason.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import contextlib
import math
import time

import numpy as np
import pytest
from rig_tools import STEPS_PER_M, ThreadRig

from cip_ros.core.config import Config, EncoderConfig, from_flat, StepperConfig
from cip_ros.core.errors import MessageError
from cip_ros.core.health import Health
from cip_ros.core.records import EncoderCounts, PlantState
from cip_ros.core.safety import TELL_S
from cip_ros.core.sensors import Encoders
from cip_ros.core.stepper import StepperDriver
from cip_ros.core.zeroing import CountsWindow
from cip_ros.device import protocol as p
from cip_ros.device.checks import (
    check_identity,
    CommandCheck,
    device_limits,
    DirectionCheck,
    RateTracker,
)
from cip_ros.device.errors import CalibrationError, DeviceError
from cip_ros.device.protocol import DeviceMode, Fault, Status
from cip_ros.device.session import (
    arm_problem,
    bridge_status,
    FUTILE_REARMS,
    RigSession,
    Sample,
)
from cip_ros.device.virtual import Faults, Reported

WAIT_S = 10.0


# -- checks -------------------------------------------------------------------------------

def test_device_limits_follow_the_rule_of_the_spec() -> None:
    limits = device_limits(Config())
    # 7.3: max_rate = ceil(1.05 v_max steps/m 1000), accel = decel = ceil(1.05 a_max steps/m)
    assert limits == p.Configure(0, 84_000_000, 1_680_000, 1_680_000, 20_000, 0)
    config = from_flat({'stepper.max_velocity_m_s': 0.5, 'stepper.max_acceleration_m_s2': 3.3,
                        'rig.command_timeout_s': 0.05, 'rig.end_stop_mode': 'ramp'})
    assert device_limits(config) == p.Configure(0, 42_000_000, math.ceil(1.05 * 3.3 * 80_000),
                                                math.ceil(1.05 * 3.3 * 80_000), 50_000, 1)


def _identity(**changes: int) -> p.Identity:
    fields = dict(seq=0, request_seq=0, firmware_id='test', firmware_version=0x010203,
                  tick_us=1000, cart_counts_per_m=80_000, pendulum_counts_per_rev=1024,
                  steps_per_m=80_000, max_rate_millisteps_s=400_000_000,
                  max_accel_steps_s2=16_000_000, min_command_timeout_us=2000,
                  max_command_timeout_us=1_000_000, end_stop_modes=0b11)
    fields.update(changes)
    return p.Identity(**fields)  # type: ignore[arg-type]


def test_identity_mismatches_are_named_with_both_values() -> None:
    config = Config()
    limits = device_limits(config)
    check_identity(_identity(), config, limits)
    cases = [
        (dict(cart_counts_per_m=40_000), 'cart_counts_per_m = 40000, but '
         'encoder.cart_counts_per_m = 80000'),
        (dict(pendulum_counts_per_rev=2048), 'pendulum_counts_per_rev = 2048, but '
         'encoder.pendulum_counts_per_rev = 1024'),
        (dict(steps_per_m=160_000), 'steps_per_m = 160000, but stepper.microsteps_per_m'),
        (dict(tick_us=500), 'ticks every 500 us'),
        (dict(max_rate_millisteps_s=80_000_000), 'max_rate_millisteps_s = 84000000'),
        (dict(end_stop_modes=0b10), 'rig.end_stop_mode = stop'),
        (dict(max_command_timeout_us=10_000), 'rig.command_timeout_s = 0.02 s is outside'),
    ]
    for change, text in cases:
        with pytest.raises(DeviceError, match='firmware 1.2.3') as err:
            check_identity(_identity(**change), config, limits)
        assert text in str(err.value)
    slow = from_flat({'sample_rate_hz': 500.0})
    with pytest.raises(DeviceError, match='sample_rate_hz = 500 needs 2000 us'):
        check_identity(_identity(), slow, device_limits(slow))


def test_command_check_takes_the_stepper_driver_and_refuses_the_unreachable() -> None:
    stepper = StepperConfig()
    check = CommandCheck(stepper.max_velocity_m_s, stepper.microsteps_per_m, 0.001)
    driver = StepperDriver(stepper, 0.001)
    for k in range(3000):  # full acceleration both ways, into the rate limit and back
        command = driver.command(25.0 if (k // 600) % 2 == 0 else -25.0)
        check.check(command.step_rate_hz, command.total_microsteps, 1)
    assert check.refused == 0 and abs(driver.velocity_m_s) == pytest.approx(1.0)
    last = check.last_total
    assert last is not None
    # 1 m/s at 80000 steps/m is 80 steps per 1 ms tick, plus one of rounding.
    check.check(0.0, last + 81, 1)
    with pytest.raises(MessageError, match='at most 81 are reachable in 1 tick'):
        check.check(0.0, last + 81 + 82, 1)
    check.check(0.0, last + 81 + 3 * 80 + 1, 3)  # three ticks since the previous command
    with pytest.raises(MessageError, match='beyond the limit'):
        check.check(80_000.1, last, 1)
    assert check.refused == 2


def test_direction_check_names_the_sign_and_the_scale() -> None:
    check = DirectionCheck(STEPS_PER_M, 0.005)
    for steps in range(0, 2000, 10):  # 25 mm, the position following the steps
        assert check.sample(steps / STEPS_PER_M + 0.1, steps) is None
    assert check.windows == 4  # the first pair starts the first window (+5 mm each)
    check.restart()
    reasons = [check.sample(-steps / STEPS_PER_M, steps) for steps in range(0, 800, 10)]
    found = [r for r in reasons if r is not None]
    assert len(found) == 1 and 'encoder.cart_sign is wrong' in found[0]
    assert reasons.index(found[0]) == 40  # exactly when the steps had moved 5 mm
    check.restart()
    reasons = [check.sample(0.2 * steps / STEPS_PER_M, steps) for steps in range(0, 800, 10)]
    assert any(r and 'steps are lost' in r for r in reasons)
    check.restart()  # a calibration moves the position at once: a new window, no fault
    assert check.sample(0.0, 0) is None
    assert check.sample(-0.036, 1) is None
    assert all(check.sample(-0.036 + s / STEPS_PER_M, s) is None for s in range(1, 800, 10))


def _device_following(tracker: RateTracker | None, miss: float, seed: int = 2) -> list[float]:
    """A device that applies each command at the next tick, unless it missed that tick.

    The host is the core's StepperDriver (an independent producer of totals). Returns,
    per tick, the device's position minus the host's total one tick late, minus the offset
    of the first command (steps).
    """
    rng = np.random.default_rng(seed)
    driver = StepperDriver(StepperConfig(), 0.001)
    position = 1000.0  # the device's steps, from its own zero
    rate = 0.0  # steps/s from this tick to the next
    errors: list[float] = []
    plan: list[int] = []
    pending: float | None = None
    offset: float | None = None
    for k in range(5000):
        # STATE k: position and rate latched now; the host answers it.
        out = driver.command(5.0 * math.sin(2 * math.pi * 2.0 * k * 0.001))
        sent = out.step_rate_hz if tracker is None else tracker.rate_hz(
            out.step_rate_hz, out.total_microsteps, 0, round(position), round(rate * 1000))
        plan.append(out.total_microsteps)
        on_time = rng.random() >= miss
        arriving = sent if on_time else None
        position += rate * 0.001  # to t_k+1
        if arriving is not None:
            rate = arriving
        elif pending is not None:
            rate = pending  # the late one of the tick before, at last
        pending = None if on_time else sent
        if k >= 1:  # position at t_k+1 against the total of sample k-1
            if offset is None:
                offset = position - plan[k - 1]
            errors.append(position - plan[k - 1] - offset)
    return errors


def test_the_rate_tracker_keeps_the_device_on_the_totals_when_commands_miss() -> None:
    stepper = StepperConfig()
    exact = _device_following(None, 0.0)
    assert max(abs(e) for e in exact) < 2.0  # in time every tick: the rates are the totals
    adrift = _device_following(None, 0.3)
    tracked = _device_following(RateTracker(stepper.microsteps_per_m,
                                            stepper.max_acceleration_m_s2, 0.001), 0.3)
    assert max(abs(e) for e in adrift) > 20.0  # a third of the commands late: it drifts
    assert max(abs(e) for e in tracked) < 6.0  # tracked: within a few steps of the plan
    tracker = RateTracker(stepper.microsteps_per_m, stepper.max_acceleration_m_s2, 0.001)
    assert tracker.rate_hz(1000.0, 0, 0, 0, 0) == 1000.0  # the first fixes the offset
    # 1000 steps behind (a stall): not chased, the offset moves.
    assert tracker.rate_hz(1000.0, 1001, 0, 0, 1_000_000) == 1000.0
    assert tracker.rereferenced == 1


def test_calibration_windows_refuse_until_still_and_zero_the_encoders() -> None:
    window = CountsWindow()
    with pytest.raises(CalibrationError, match='no encoder sample'):
        window.zero_cart(0.0)
    stamp = 0
    for k in range(300):  # 0.3 s of a swinging pendulum
        stamp += 1_000_000
        window.add(stamp, EncoderCounts(2880, 512 + round(20 * math.sin(k / 30))))
    with pytest.raises(CalibrationError, match='only 0.30 s of samples'):
        window.zero_cart(0.0)
    for k in range(300):
        stamp += 1_000_000
        window.add(stamp, EncoderCounts(2880, 512 + round(20 * math.sin(k / 30))))
    assert window.zero_cart(0.0).value == 2880.0
    with pytest.raises(CalibrationError, match='pendulum is not still'):
        window.zero_pendulum_hanging(1024.0, 0.0)
    # An encoder zeroed hanging: it reads 0 hanging, still, with one count of flicker.
    for k in range(600):
        stamp += 1_000_000
        window.add(stamp, EncoderCounts(2880, k % 2))
    result = window.zero_pendulum_hanging(1024.0, 0.0)
    assert result.parameter == 'encoder.pendulum_upright_counts'
    assert result.value == pytest.approx(512.5) and 'pendulum_sign' in result.message
    # Independent check with the core's encoder model: upright now reads theta ~ 0.
    encoders = Encoders(EncoderConfig(pendulum_upright_counts=result.value))
    truth = Encoders(EncoderConfig())  # the simulated hardware, zeroed upright
    upright = truth.read(PlantState(0.0, 0.0, 0.0, 0.0))
    hanging = EncoderCounts(0, 0)
    assert abs(encoders.to_positions(EncoderCounts(0, upright[1] - 512)).pendulum_angle_rad
               - (-0.5 * 2 * math.pi / 1024)) < 1e-12
    assert abs(abs(encoders.to_positions(hanging).pendulum_angle_rad) - math.pi) < 0.01


# -- a session over a pty -----------------------------------------------------------------

@pytest.fixture
def rigs() -> Iterator[Callable[..., ThreadRig]]:
    made: list[ThreadRig] = []

    def make(*args: object, **kwargs: object) -> ThreadRig:
        made.append(ThreadRig(*args, **kwargs))  # type: ignore[arg-type]
        return made[-1]
    yield make
    for rig in made:
        rig.close()


@contextlib.contextmanager
def _streaming(path: str) -> Iterator[RigSession]:
    """A session connected, armed and streaming; closed at the end."""
    session = _session(path)
    try:
        session.connect()
        session.arm()
        session.streaming = True
        yield session
    finally:
        session.close()


def _session(path: str, **params: object) -> RigSession:
    return RigSession(from_flat({'mode': 'realtime', 'rig.port': path, 'rig.lost_after_s': 1.0,
                                 'rig.reply_timeout_s': 2.0, **params}))


class Loop:
    """Pumps a session as an executor would and answers samples like the stepper driver."""

    def __init__(self, session: RigSession, accel: Callable[[Sample], float]) -> None:
        self.session = session
        self.accel = accel
        self.driver = StepperDriver(StepperConfig(), 0.001)
        self.samples: list[Sample] = []
        self.rx_wall: list[int] = []
        self.refusals: list[str] = []

    def run(self, until: Callable[[], bool], limit_s: float = WAIT_S,
            commanding: bool = True) -> None:
        deadline = time.monotonic() + limit_s
        while not until():
            assert time.monotonic() < deadline, \
                f'the session did not get there in time: {self.session.counters}, ' \
                f'refusals {self.refusals[-1:]}'
            time.sleep(0.0002)
            for sample in self.session.pump():
                self.samples.append(sample)
                self.rx_wall.append(time.time_ns())
                if commanding:
                    out = self.driver.command(self.accel(sample))
                    why = self.session.command(sample.stamp_ns, out.step_rate_hz,
                                               out.total_microsteps)
                    if why is not None:
                        self.refusals.append(why)
            assert self.session.failure is None or not commanding, self.session.failure


def test_session_streams_unwrapped_counts_and_commands_the_cart(
        rigs: Callable[..., ThreadRig]) -> None:
    # The cart starts at 2880 counts, 2000 below the i32 wrap; device time wraps in 0.5 s.
    rig = rigs(start_us=2**32 - 500_000, cart_count_offset=2**31 - 2880 - 2000)
    # The device shares this process with the test: a pause of the test's thread must
    # not stop the cart here (a timeout of 100 ms, not the default 20 ms).
    session = _session(rig.path, **{'rig.command_timeout_s': 0.1})
    try:
        identity = session.connect()
        assert identity.firmware_id == 'cip-virtual-rig'
        assert 'cip-virtual-rig firmware 0.1.0, protocol 1' in session.hardware_id()
        session.arm()
        session.streaming = True
        loop = Loop(session, lambda s: 2.0)  # 2 m/s^2 towards +x
        core = rig.core
        loop.run(lambda: core.steps_total > 4000)  # 50 mm: the i32 cart counts wrap
        state = session.state
        assert state is not None and state.cart_counts < 0  # wrapped on the wire ...
        last = loop.samples[-1]
        assert last.cart_counts > 2**31  # ... not once unwrapped
        # Counts are the device's own: its encoder model of the true position plus offset.
        true_counts = Encoders(EncoderConfig()).read(core.latched)[0] + 2**31 - 2880 - 2000
        assert abs(last.cart_counts - true_counts) <= 80 * 20  # samples in flight, 1 m/s max
        stamps = [s.stamp_ns for s in loop.samples]
        assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
        assert all(s <= rx for s, rx in zip(stamps, loop.rx_wall, strict=True))
        assert all(b - a < 0.05e9 for a, b in zip(stamps, stamps[1:], strict=False))
        assert session.counters['commands_applied'] > 0
        values = dict(session.values())
        assert values['device_mode'] == 'ARMED' and values['crc_errors'] == 0
        assert 0.0 < values['device_latency_median_ms'] < 50.0
        session.disarm(wait=True)
        assert session.state is not None and not session.state.status & Status.OUTPUTS_ENABLED
    finally:
        session.close()


def test_idle_timeout_rearms_on_the_first_command_only_from_rest_after_motion(
        rigs: Callable[..., ThreadRig]) -> None:
    rig = rigs()
    with _streaming(rig.path) as session:
        loop = Loop(session, lambda s: 0.0)
        # No command within the timeout: the device disarms itself (an idle timeout).
        loop.run(lambda: session.counters['idle_timeouts'] == 1, commanding=False)
        assert rig.core.held and rig.core.steps_total == 0
        loop.accel = lambda s: 5.0
        loop.run(lambda: rig.core.steps_total > 2000)
        assert session.counters['rearms'] == 1 and not rig.core.held  # the hand let go
        assert loop.refusals == []
        # The commands stop while the cart moves: the device ramps it to rest by itself.
        loop.run(lambda: session.state is not None and session.state.mode ==
                 DeviceMode.DISARMED, commanding=False)
        assert session.counters['device_timeouts'] == 1
        assert session.state is not None and session.state.faults & Fault.COMMAND_TIMEOUT
        # The loop is told at once (device/armed false; the bridge says ERROR).
        assert session.stopped is not None and 'ramps the cart to rest' in session.stopped
        assert not session.following
        level, message, _ = bridge_status(session, 'active', None, None)
        assert level is Health.ERROR and session.stopped in message
        # The loop asks to go on at speed: no re-arm, the reason says why (for TELL_S
        # after the stop: that the loop is being told).
        loop.run(lambda: len(loop.refusals) > 3 and 'only from rest' in loop.refusals[-1])
        told = [r for r in loop.refusals if 'the loop is told first' in r]
        assert all('armed again only from rest' in r for r in loop.refusals[len(told):])
        assert session.state.mode == DeviceMode.DISARMED
        assert session.link.clock_ns() - session._stopped_ns >= TELL_S * 1e9
        # From rest it re-arms.
        loop.driver = StepperDriver(StepperConfig(), 0.001)
        loop.accel = lambda s: 0.5
        before = rig.core.steps_total
        loop.run(lambda: rig.core.steps_total > before + 10)
        assert session.counters['rearms'] == 2
        assert session.stopped is None and session.following


def test_a_command_that_would_arrive_expired_is_not_sent(
        rigs: Callable[..., ThreadRig]) -> None:
    rig = rigs()
    with _streaming(rig.path) as session:
        samples: list[Sample] = []
        deadline = time.monotonic() + WAIT_S
        while session.counters['commands_expired'] < 20:
            assert time.monotonic() < deadline
            time.sleep(0.0002)
            samples += session.pump()
            if len(samples) > 30:  # 30 ms late: after rig.command_timeout_s = 20 ms
                assert session.command(samples[-31].stamp_ns, 0.0, 0) is None
        assert session.counters['commands_sent'] == 0
        assert session.flag_counts['COMMAND_STALE'] == 0  # the device saw none expire
        assert 'commands_expired' in session.grown()


def test_a_loop_that_cannot_answer_in_time_stops_rearming_and_waits_for_the_operator(
        rigs: Callable[..., ThreadRig]) -> None:
    # STATEs reach the host 30 ms after their latch: every COMMAND arrives expired, and
    # every ARM (on a 30 ms old STATE, within its 50 ms) is accepted.
    rig = rigs(faults=Faults(delay_ms=30.0))
    with _streaming(rig.path) as session:
        loop = Loop(session, lambda s: 0.0)
        loop.run(lambda: session.held is not None)
        assert session.counters['rearms'] == FUTILE_REARMS
        assert session.counters['commands_applied'] == 0
        assert session.flag_counts['COMMAND_STALE'] > 0
        assert f'{FUTILE_REARMS} re-ARMs in a row' in session.held
        assert any(level >= 40 and text == session.held for level, text in session.events)
        assert not session.following
        assert bridge_status(session, 'active', None, None)[0] is Health.ERROR
        refused = len(loop.refusals)
        loop.run(lambda: len(loop.refusals) > refused + 20)
        assert session.counters['rearms'] == FUTILE_REARMS  # no ARM since
        assert all(session.held in r for r in loop.refusals[refused:])
        session.arm()  # the operator's
        assert session.held is None and session.following


def test_refusals_name_the_problem(rigs: Callable[..., ThreadRig]) -> None:
    wrong = rigs(reported=Reported(40_000, 1024, STEPS_PER_M))
    session = _session(wrong.path)
    with pytest.raises(DeviceError, match='cart_counts_per_m = 40000, but '
                                          'encoder.cart_counts_per_m = 80000'):
        session.connect()
    assert not session.link.is_open  # closed again
    other = rigs(version=2)
    session = _session(other.path)
    with pytest.raises(DeviceError, match='another protocol version.*has protocol version 2; '
                                          r'this end speaks 1 \(rig.protocol_version = 1\)'):
        session.connect()
    with pytest.raises(DeviceError, match='rig.port = /dev/nonexistent'):
        _session('/dev/nonexistent').connect()
    faulty = rigs(faults=Faults(driver_fault_at_s=0.0))
    session = _session(faulty.path)
    try:
        session.connect()
        with pytest.raises(DeviceError, match='not arming: the device is FAULT'):
            session.arm()
    finally:
        session.close()
    state = p.State(0, 0, 0, 0, 0, 0, 0, 0, DeviceMode.DISARMED,
                    Status.CONFIGURED | Status.END_STOP_POS, 0, 0, 0)
    assert arm_problem(state) == 'the device reports END_STOP_POS'


def test_an_end_stop_and_a_lost_port_are_failures(rigs: Callable[..., ThreadRig]) -> None:
    rig = rigs(PlantState(0.0, 0.0, 0.0, 0.0), end_stop_m=0.02, hold=False)
    session = _session(rig.path)
    try:
        session.connect()
        session.arm()
        session.streaming = True
        loop = Loop(session, lambda s: 5.0)
        with pytest.raises(AssertionError, match='positive end stop'):
            loop.run(lambda: False)
        assert rig.core.mode == DeviceMode.DISARMED and rig.core.faults & Fault.END_STOP
        assert rig.core.plant.state.cart_position_m == pytest.approx(0.02, abs=0.002)
    finally:
        session.close()
    rig = rigs()
    session = _session(rig.path)
    try:
        session.connect()
        rig.close()  # the device is unplugged
        deadline = time.monotonic() + WAIT_S
        while session.failure is None and time.monotonic() < deadline:
            time.sleep(0.01)
            session.pump()
        assert session.failure is not None and 'is lost' in session.failure
        assert session.failure.startswith(f'the device on {rig.path} is lost')
    finally:
        session.close()
